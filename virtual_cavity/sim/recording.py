"""Runs as rosbag2 bags: the series of a run <-> the messages of the topic contract.

The in-process engine writes, through :class:`BagSink`, exactly the messages that the ROS 2
nodes publish (same topics, types, frame_ids and stamps; log time = simulated time of the
sample), so that every tool downstream reads either engine's bag.  :func:`series_from_bag`
rebuilds the series of a run from a bag alone (``vcav report``).

Messages of step k (stamp t_k = k Ts in integer ns): /cavity/probe, /cavity/detuning,
/cavity/forward, /cavity/reflected, /cavity/detuning_parts, /llrf/drive, and, when
``k % rate_divider == 0``, /tuner/piezo; /clock every ``clock_every`` steps.  /cavity/status
as the time master publishes it: ``running`` at t = 0 before the first step, ``finished
<status>[: <reason>]`` (the run status record's) at the time of the last step recorded, after it.
"""
from __future__ import annotations

import ast
import json
import math
import queue
import re
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import yaml

from virtual_cavity import __version__
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import LockstepError, ts_ns_of
from virtual_cavity.sim.config import to_sections
from virtual_cavity.sim.progress import Progress
from virtual_cavity.sim.series import Series
from virtual_cavity.storage.bag import (
    BagError,
    BagWriter,
    bag_info,
    decode_vector3_stamped,
    qos_profile_yaml,
    read_raw_messages,
)
from virtual_cavity.wire.cdr import clock_layout, decode_string, encode_string
from virtual_cavity.wire.cdr import vector3_stamped_layout as v3

#: default /clock period in steps (as the cavity node's clock_every)
CLOCK_EVERY = 100
#: topics recorded, in the order of one step
RECORDED_TOPICS = (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.DRIVE,
                   T.PIEZO, T.CLOCK)
#: the topics for analysis only (no controller reads them): a recording may leave them out
ANALYSIS_TOPICS = (T.FORWARD, T.REFLECTED, T.DETUNING_PARTS)


def recording_topics(analysis: bool = True, roles=('llrf', 'tuner'),
                     clock_every: int = CLOCK_EVERY) -> tuple[str, ...]:
    """The topics a run records, in the order of one step: every one of RECORDED_TOPICS, less
    the analysis topics (``analysis`` False), the answers of controller roles the run does not
    have, and /clock when it is not published (``clock_every`` 0)."""
    drop = set() if analysis else set(ANALYSIS_TOPICS)
    if 'llrf' not in roles:
        drop.add(T.DRIVE)
    if 'tuner' not in roles:
        drop.add(T.PIEZO)
    if not clock_every:
        drop.add(T.CLOCK)
    return tuple(t for t in RECORDED_TOPICS if t not in drop)


def ts_ns(ts_s: float) -> int:
    """The sample period in integer nanoseconds (stamps are k * ts_ns exactly)."""
    return int(round(ts_s * 1e9))


def bag_ts_ns(path, info=None) -> int:
    """The sample period [ns] of a run recording: its provenance's ts_s, else the spacing of
    the first two /cavity/probe stamps (BagError when neither is there)."""
    info = info or bag_info(path)
    ts = info['metadata'].get('run_provenance', {}).get('ts_s')
    try:
        return ts_ns_of(float(ts))
    except (TypeError, ValueError, LockstepError):
        pass
    stamps = []
    for _topic, _typ, t, _raw in read_raw_messages(path, [T.PROBE]):
        stamps.append(t)
        if len(stamps) == 2:
            return stamps[1] - stamps[0]
    raise BagError(f'{path}: cannot tell the sample period (no run_provenance ts_s and fewer '
                   'than two /cavity/probe messages)')


def steps_of(path, topics) -> Iterator[tuple[int, dict[str, bytes]]]:
    """(log time, {topic: CDR bytes}) per log time, in time order (one step of a run)."""
    cur_t, cur = None, {}
    for topic, _typ, t, raw in read_raw_messages(path, list(topics)):
        if t != cur_t:
            if cur:
                yield cur_t, cur
            cur_t, cur = t, {}
        cur[topic] = raw          # a repeated message of one topic and time: the last one
    if cur:
        yield cur_t, cur


def provenance(sc, engine: str) -> dict[str, str]:
    """Run provenance for the bag's metadata: scenario files, resolved parameters, seed..."""

    files = {}
    for src in sc.sources:
        p = Path(src)
        if p.is_file():
            files[str(p)] = p.read_text()
    return {
        'package': 'virtual_cavity', 'version': __version__, 'engine': engine,
        'scenario': sc.name, 'description': sc.description, 'seed': str(sc.run.seed),
        'ts_s': repr(sc.plant.ts_s),
        'scenario_files': json.dumps(files),
        'resolved_parameters': yaml.safe_dump(to_sections(sc), sort_keys=False),
    }


def add_status_topic(writer) -> None:
    """Add /cavity/status to a bag writer with its QoS (reliable, transient local, depth 1)."""
    writer.add_topic(T.STATUS, T.TYPES[T.STATUS],
                     qos_profile_yaml(depth=1, durability='transient_local'))


#: blocks a background BagSink holds before write_block waits for the writer (bounded memory)
QUEUE_BLOCKS = 4


def prepare_recording(sc, bag_dir, run_dir, engine: str = 'distributed',
                      provenance_record: dict[str, str] | None = None):
    """The files of a recording made by a process of a run: removes an old ``bag_dir``, writes
    the run_provenance record (of ``sc``, or ``provenance_record``) to
    ``run_dir/provenance.json`` and removes ``run_dir/abort_reason.txt`` (where the
    orchestrator writes why it stops a failed run).  Returns ``(provenance file, abort file)``."""
    bag_dir, run_dir = Path(bag_dir), Path(run_dir)
    if bag_dir.exists():
        shutil.rmtree(bag_dir)
    prov = dict(provenance_record) if provenance_record is not None else provenance(sc, engine)
    prov_file = run_dir / 'provenance.json'
    prov_file.write_text(json.dumps(prov, indent=1))
    abort = run_dir / 'abort_reason.txt'
    abort.unlink(missing_ok=True)
    return prov_file, abort


class BagSink:
    """Write blocks of a run's series into a bag directory, as the ROS 2 nodes publish them.

    ``background=True`` (the default): :meth:`write_block` copies the block and returns; a
    writer thread encodes and writes it (the encoding and the chunk layout are compiled and
    release the GIL, so the writing runs on the other core beside the simulation).  At most
    ``QUEUE_BLOCKS`` blocks wait; a full queue makes :meth:`write_block` wait for the writer.
    An error of the writer is raised by the next :meth:`write_block` or by :meth:`close`.
    :meth:`close` writes every block handed over before it finalises the bag.
    """

    def __init__(self, bag_dir, sc, engine: str = 'inprocess', clock_every: int = CLOCK_EVERY,
                 background: bool = True, compression: str | None = None,
                 topics=None, rate_divider: int | None = None,
                 provenance_record: dict[str, str] | None = None, extra_topics=(),
                 ts_s: float | None = None, queue_blocks: int = QUEUE_BLOCKS):
        """``topics``: the recorded topics (default RECORDED_TOPICS; see
        :func:`recording_topics`), /cavity/probe always among them; ``compression``: chunk
        compression (None, 'zstd', 'lz4'); ``rate_divider``: the tuner's (default the
        scenario's); ``provenance_record``: the run_provenance record (default built from
        ``sc``); ``extra_topics``: ``(name, type)`` of topics written message by message with
        :meth:`write_message` (after the table topics).  ``sc`` may be None (a recording of
        recorded messages, :meth:`write_messages`: a replay) when ``provenance_record``,
        ``rate_divider`` and ``ts_s`` [s] are given; ``queue_blocks``: the blocks that may wait
        for the writer thread (0: any number, for :meth:`write_block_view`, whose blocks hold
        no copy: the real-time loop, which must never wait for the writer)."""
        self.sc = sc
        self.div = sc.tuner.rate_divider if rate_divider is None else int(rate_divider)
        self.clock_every = clock_every
        self.dt_ns = ts_ns(sc.plant.ts_s if ts_s is None else ts_s)
        wanted = RECORDED_TOPICS if topics is None else tuple(topics)
        bad = [t for t in wanted if t not in RECORDED_TOPICS]
        if bad or T.PROBE not in wanted:
            raise BagError(f'{bag_dir}: recorded topics {list(wanted)}: must be among '
                           f'{", ".join(RECORDED_TOPICS)}, with {T.PROBE}')
        self.topics = tuple(t for t in RECORDED_TOPICS if t in wanted)
        name = sc.name if sc is not None else (provenance_record or {}).get('scenario', '')
        self.writer = BagWriter(bag_dir, metadata={'scenario': name, 'engine': engine},
                                compression=compression)
        qos = qos_profile_yaml(depth=T.QOS_DEPTH)
        for topic in self.topics:
            self.writer.add_topic(topic, T.TYPES[topic], qos)
        add_status_topic(self.writer)
        for topic, typ in extra_topics:
            self.writer.add_topic(topic, typ, qos)
        self.writer.write_metadata('run_provenance', provenance_record
                                   if provenance_record is not None else provenance(sc, engine))
        self.counts = {t: 0 for t in self.topics}
        self.counts[T.STATUS] = 0
        self.counts.update({t: 0 for t, _ in extra_topics})
        self.write_message(T.STATUS, encode_string(T.STATUS_RUNNING), 0)
        self._queue = None
        self._error: BaseException | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(0, int(queue_blocks)))
            self._thread = threading.Thread(target=self._drain, name='bag-writer', daemon=True)
            self._thread.start()

    def _drain(self) -> None:
        """The writer thread: write the queued blocks until the end marker (None)."""
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is None:
                try:
                    item[0](*item[1])
                except BaseException as e:     # raised again in the caller's thread
                    self._error = e

    def write_message(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        """Write one message of an extra topic now (thread-safe beside the writer thread).  A
        topic of the contract not given in ``extra_topics`` is added at its first message
        (parameter events, controller events: a run without any has no such topic)."""
        if topic not in self.counts:
            self.writer.add_topic(topic, T.TYPES[topic], qos_profile_yaml(depth=T.QOS_DEPTH))
            self.counts[topic] = 0
        self.writer.write(topic, cdr, log_time_ns)
        self.counts[topic] += 1

    def _raise_writer_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise BagError(f'{self.writer.path}: the bag writer failed: {err}') from err

    def write_block(self, ser: Series, k0: int) -> None:
        """Write samples k0 .. k0 + len(ser) - 1 of the run (in the background: their values
        are copied into the table the writer thread encodes; ``ser`` may then be reused)."""
        table = self._table(ser, k0)
        if table is None:
            return
        if self._queue is None:
            self._write_table(*table)
            return
        self._raise_writer_error()
        self._queue.put((self._write_table, table))

    def write_block_view(self, ser: Series, k0: int) -> None:
        """As :meth:`write_block`, but ``ser``'s arrays are views whose values stay unchanged
        until :meth:`close` (the steps of a preallocated run series that are final): the
        table is built in the writer thread, the caller only queues the views (the real-time
        loop: a few microseconds, no copy, no wait with ``queue_blocks`` 0)."""
        if self._queue is None:
            self.write_block(ser, k0)
            return
        self._raise_writer_error()
        self._queue.put((self._write_view, (ser, k0)))

    def _write_view(self, ser: Series, k0: int) -> None:
        table = self._table(ser, k0)
        if table is not None:
            self._write_table(*table)

    def write_messages(self, topics, payloads, log_times_ns) -> None:
        """Write serialised messages of the recorded topics as they are (``topics[i]``,
        ``payloads[i]`` CDR bytes, ``log_times_ns[i]``), in this order: the messages of a
        replay (recorded ones and live answers).  In the background like :meth:`write_block`
        (the lists are the sink's after the call)."""
        if not payloads:
            return
        if self._queue is None:
            self._write_raw(topics, payloads, log_times_ns)
            return
        self._raise_writer_error()
        self._queue.put((self._write_raw, (topics, payloads, log_times_ns)))

    def _write_raw(self, topics, payloads, log_times_ns) -> None:
        self.writer.write_many(topics, payloads, log_times_ns)
        c = self.counts
        for t in topics:
            c[t] += 1

    #: the float64 rows of a block's table, in this order (see _columns)
    _ROWS = ('probe_i', 'probe_q', 'detuning', 'forward_i', 'forward_q', 'reflected_i',
             'reflected_q', 'lorentz', 'microphonics', 'piezo_hz', 'drive_i', 'drive_q',
             'piezo_v')

    def _table(self, ser: Series, k0: int):
        """(values (13, n), stamps [ns], /tuner/piezo rows, /clock rows) of a block, or None."""
        d = ser.data
        n = len(d['probe'])
        if n == 0:
            return None
        vals = np.empty((len(self._ROWS), n))
        for i, (field, part) in enumerate((('probe', 'real'), ('probe', 'imag'),
                                           ('detuning_hz', None), ('forward', 'real'),
                                           ('forward', 'imag'), ('reflected', 'real'),
                                           ('reflected', 'imag'), ('lorentz_hz', None),
                                           ('microphonics_hz', None), ('piezo_hz', None),
                                           ('drive', 'real'), ('drive', 'imag'),
                                           ('piezo_v', None))):
            a = d[field]
            vals[i] = a if part is None else getattr(a, part)
        k = np.arange(k0, k0 + n, dtype=np.int64)
        piezo = (k % self.div) == 0
        clock = (k % self.clock_every) == 0 if self.clock_every else np.zeros(n, dtype=bool)
        return vals, k * self.dt_ns, piezo, clock

    def _columns(self, piezo, clock):
        """The columns of :meth:`BagWriter.write_stamped_table` for a block's table."""
        row = {name: i for i, name in enumerate(self._ROWS)}
        columns = [
            (T.PROBE, v3('probe'), (row['probe_i'], row['probe_q'], -1), None),
            (T.DETUNING, v3('detuning'), (row['detuning'], -1, -1), None),
            (T.FORWARD, v3('forward'), (row['forward_i'], row['forward_q'], -1), None),
            (T.REFLECTED, v3('reflected'), (row['reflected_i'], row['reflected_q'], -1), None),
            (T.DETUNING_PARTS, v3('detuning_parts'),
             (row['lorentz'], row['microphonics'], row['piezo_hz']), None),
            (T.DRIVE, v3('drive'), (row['drive_i'], row['drive_q'], -1), None),
            (T.PIEZO, v3('piezo'), (row['piezo_v'], -1, -1), piezo),
            (T.CLOCK, clock_layout(), (), clock),
        ]
        return [c for c in columns if c[0] in self.topics]

    def _write_table(self, vals, t, piezo, clock) -> None:
        """Write one block's table: a row per step, its messages in the order /cavity/probe,
        /cavity/detuning, /cavity/forward, /cavity/reflected, /cavity/detuning_parts,
        /llrf/drive, /tuner/piezo (steps ``k % rate_divider == 0``), /clock (steps
        ``k % clock_every == 0``), all stamped and logged at t_k = k Ts."""
        self.writer.write_stamped_table(self._columns(piezo, clock), vals, t)
        n = len(t)
        c = self.counts
        for topic in self.topics:
            c[topic] += (int(np.count_nonzero(piezo)) if topic == T.PIEZO else
                         int(np.count_nonzero(clock)) if topic == T.CLOCK else n)

    def close(self, status: str, reason: str = '', stopped_at_s: float | None = None,
              extra: dict[str, str] | None = None) -> None:
        """Write every block handed over, record the run status and finalise the bag (summary,
        statistics, metadata.yaml).  Raises BagError if the writer thread failed (the bag is
        finalised first, with the blocks written before the failure)."""
        if self.writer.closed:
            return
        if self._queue is not None:
            self._queue.put(None)
            self._thread.join()
            self._queue = None
            if self._error is not None:
                status, reason = 'failed', f'the bag writer failed: {self._error}'
        steps = self.counts[T.PROBE]
        self.write_message(T.STATUS, encode_string(T.finished_text(status, reason)),
                           max(steps - 1, 0) * self.dt_ns)
        rec = {'status': status, 'reason': reason,
               'stopped_at_s': '' if stopped_at_s is None else repr(stopped_at_s),
               'message_counts': json.dumps(self.counts),
               # every step is written whole: as the recorder_node's count of complete steps
               'steps_recorded': str(self.counts[T.PROBE])}
        if extra:
            rec.update({k: str(v) for k, v in extra.items()})
        self.writer.write_metadata('run_status', rec)
        self.writer.close()
        self._raise_writer_error()


def complete_steps(bag_path) -> int:
    """Steps 0 .. n-1 of which a run recording holds every per-step message: n.

    A recording is written step by step, so a bag cut off (a killed time master, then
    ``vcav bag recover``) ends inside at most one step: n is the least count of the per-step
    topics it records (/cavity/probe, and /cavity/detuning ... /llrf/drive where recorded).
    """
    topics = bag_info(bag_path)['topics']
    per_step = [t for t in RECORDED_TOPICS if t not in (T.PIEZO, T.CLOCK)]
    counts = [topics[t]['count'] for t in per_step if t in topics]
    return min(counts) if counts else 0


class BlockFeed:
    """Hands the steps of a series filled step by step (a node's run) to a :class:`BagSink`,
    in blocks of ``block_steps``; a BagError comes out as ``error_cls('recording: ...')``."""

    def __init__(self, sink: BagSink, ser: Series, block_steps: int, error_cls=BagError,
                 views: bool = False):
        self.sink, self.ser, self.block_steps, self.error_cls = sink, ser, int(block_steps), error_cls
        self.views = bool(views)
        #: steps handed to the sink (0 .. steps - 1)
        self.steps = 0

    def due(self, k: int) -> bool:
        """A block is ready at step k (the steps below k are final)."""
        return k - self.steps >= self.block_steps

    def feed(self, upto: int) -> None:
        """Hand the steps ``steps .. upto - 1`` (their values final) to the sink (as views,
        when ``views`` was set: the series is not written again before the sink closes)."""
        if upto <= self.steps:
            return
        k0 = self.steps
        write = self.sink.write_block_view if self.views else self.sink.write_block
        try:
            write(Series(self.ser.ts_s, {f: a[k0:upto] for f, a in self.ser.data.items()}), k0)
        except BagError as e:
            raise self.error_cls(f'recording: {e}') from None
        self.steps = upto


class MessageFeed:
    """Hands the messages of a node's steps (a replay: recorded messages and live answers,
    step by step) to a :class:`BagSink`, in blocks of ``block_steps`` steps; the interface of
    :class:`BlockFeed` (a BagError comes out as ``error_cls('recording: ...')``)."""

    def __init__(self, sink: BagSink, block_steps: int, error_cls=BagError):
        self.sink, self.block_steps, self.error_cls = sink, int(block_steps), error_cls
        #: steps handed to the sink
        self.steps = 0
        self._held = 0
        self._topics: list[str] = []
        self._payloads: list[bytes] = []
        self._times: list[int] = []

    def add(self, messages, log_time_ns: int, whole_step: bool = True) -> None:
        """Hold the messages ``[(topic, bytes), ...]`` logged at ``log_time_ns`` (one step
        of the run when ``whole_step``; else messages off the step grid)."""
        for topic, data in messages:
            self._topics.append(topic)
            self._payloads.append(data)
            self._times.append(log_time_ns)
        self._held += bool(whole_step)

    def due(self, k: int) -> bool:
        """A block of steps is held."""
        return self._held >= self.block_steps

    def feed(self, upto: int) -> None:
        """Hand every message held (the steps before ``upto``) to the sink."""
        if not self._payloads:
            return
        topics, payloads, times = self._topics, self._payloads, self._times
        self._topics, self._payloads, self._times = [], [], []
        try:
            self.sink.write_messages(topics, payloads, times)
        except BagError as e:
            raise self.error_cls(f'recording: {e}') from None
        self.steps += self._held
        self._held = 0


#: the text of a controller's event for an applied ``ros2 param set`` (common_node)
_APPLIED = re.compile(r'^parameters set: (?P<items>.*); applied from step k=(?P<k>\d+) ')
_ITEM = re.compile(r'(?P<name>[A-Za-z_][\w.]*) = (?P<value>.*?) \(was .*?\)(?:, |$)')


def parameter_changes(bag_path) -> dict[str, list[tuple[int, dict[str, object]]]]:
    """The parameter sets a recording holds, by controller role: ``{'llrf': [(k, {name:
    value}), ...], 'tuner': [...]}``, each applied from step k (read from the controllers'
    events topics, which say the step; /parameter_events has no step)."""
    topics = {topic: role for role, topic in T.EVENTS.items()}
    out: dict[str, list] = {}
    present = [t for t in topics if t in bag_info(bag_path)['topics']]
    for topic, _typ, _t, raw in read_raw_messages(bag_path, present):
        m = _APPLIED.match(decode_string(raw))
        if m is None:
            continue
        values = {}
        for it in _ITEM.finditer(m.group('items')):
            try:
                values[it.group('name')] = ast.literal_eval(it.group('value'))
            except (ValueError, SyntaxError):
                raise BagError(f'{bag_path}: {topic}: cannot read the value of '
                               f'{it.group("name")!r} in {decode_string(raw)!r}') from None
        out.setdefault(topics[topic], []).append((int(m.group('k')), values))
    return out


def write_series_bag(bag_dir, sc, ser: Series, status: str = 'completed', reason: str = '',
                     engine: str = 'inprocess') -> Path:
    """Write a whole series as a bag (convenience around :class:`BagSink`)."""
    sink = BagSink(bag_dir, sc, engine)
    try:
        sink.write_block(ser, 0)
    finally:
        sink.close(status, reason)
    return Path(bag_dir)


def recorded_microphonics(bag_path: str, ts_s: float) -> np.ndarray:
    """The microphonics part [Hz] of a recorded run, one value per sample (checks Ts): the
    disturbance that ``microphonics.source: bag`` replays."""
    ser = series_from_bag(bag_path)
    if abs(ser.ts_s - ts_s) > 1e-12 * ts_s:
        raise BagError(f'{bag_path}: recorded with Ts = {ser.ts_s} s, this run uses {ts_s} s')
    return ser.microphonics_hz.copy()


def series_from_bag(path, progress: bool = False) -> Series:
    """Rebuild the series of a run from its bag: one row per /cavity/probe sample.

    /tuner/piezo (sent every rate_divider samples) is held between its samples, as the plant
    holds it.  Raises :class:`BagError` for anything that is not a readable run bag.
    ``progress``: show the messages read and the rows built (``sim.progress``; about 10 us
    per message).
    """
    info = bag_info(path)
    prov = info['metadata'].get('run_provenance', {})
    try:
        ts = float(prov['ts_s'])
    except (KeyError, ValueError):
        ts = None
    real_time = T.PIEZO_APPLIED in info['topics']
    rows: dict[str, dict[int, tuple]] = {t: {} for t in RECORDED_TOPICS if t != T.CLOCK}
    if real_time:
        # a real-time recording: /tuner/piezo holds the answers as they came; the piezo
        # command in force is that of the applications (virtual_cavity.ros.realtime_loop)
        del rows[T.PIEZO]
        rows[T.PIEZO_APPLIED] = {}
    total = sum(info['topics'].get(t, {}).get('count', 0) for t in rows)
    every = 10_000
    with Progress(total, f'reading {path}', 'message', enabled=progress) as bar:
        for i, (topic, _typ, t_ns, raw) in enumerate(read_raw_messages(path, [t for t in rows])):
            try:
                sec, nsec, _frame, x, y, z = decode_vector3_stamped(raw)
            except ValueError as e:
                raise BagError(f'{path}: message on {topic} at {t_ns} ns cannot be decoded: '
                               f'{e}') from None
            rows[topic][sec * 1_000_000_000 + nsec] = (x, y, z)
            if i % every == every - 1:
                bar.update(every)
        bar.update_to(total)
    stamps = sorted(rows[T.PROBE])
    if not stamps:
        raise BagError(f'{path}: no /cavity/probe messages: not a run recording')
    n = len(stamps)
    if ts is None:
        ts = (stamps[1] - stamps[0]) / 1e9 if n > 1 else 1e-5
    ser = Series.empty(n, ts)
    d = ser.data
    d['t_s'][:] = np.array(stamps, dtype=np.int64) / 1e9
    last_pv = 0.0
    bar = Progress(n, f'building the series of {path}', 'row', enabled=progress)
    for i, s in enumerate(stamps):
        if i % every == 0:
            bar.update_to(i)
        x, y, _ = rows[T.PROBE][s]
        d['probe'][i] = complex(x, y)
        for topic, key in ((T.FORWARD, 'forward'), (T.REFLECTED, 'reflected'), (T.DRIVE, 'drive')):
            r = rows[topic].get(s)
            d[key][i] = complex(r[0], r[1]) if r else complex(math.nan, math.nan)
        r = rows[T.DETUNING].get(s)
        d['detuning_hz'][i] = r[0] if r else math.nan
        r = rows[T.DETUNING_PARTS].get(s)
        if r:
            d['lorentz_hz'][i], d['microphonics_hz'][i], d['piezo_hz'][i] = r
        else:       # not recorded (a recording without the analysis topics)
            d['lorentz_hz'][i] = d['microphonics_hz'][i] = d['piezo_hz'][i] = math.nan
        r = rows[T.PIEZO_APPLIED if real_time else T.PIEZO].get(s)
        if r:
            last_pv = r[0]
        d['piezo_v'][i] = last_pv
    bar.update_to(n)
    bar.close()
    return ser


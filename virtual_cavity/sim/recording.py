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
from typing import NamedTuple

import numpy as np
import yaml

from virtual_cavity import __version__
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import LockstepError, ts_ns_of
from virtual_cavity.sim.config import to_sections
from virtual_cavity.sim.progress import Progress
from virtual_cavity.sim.series import MEASURED_OF, Series
from virtual_cavity.storage.columns import read_vector3_columns
from virtual_cavity.storage.bag import (
    DEFAULT_CHUNK_SIZE,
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
RECORDED_TOPICS = (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS,
                   T.TRUTH_PROBE, T.TRUTH_FORWARD, T.DRIVE, T.PIEZO, T.CLOCK)
#: the topics for analysis only (no controller reads them): a recording may leave them out
ANALYSIS_TOPICS = (T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.TRUTH_PROBE, T.TRUTH_FORWARD)
#: the plant's truth beside the measured contract topics (not recorded with an ideal chain,
#: whose contract topics carry the truth)
TRUTH_TOPICS = (T.TRUTH_PROBE, T.TRUTH_FORWARD)
#: the run_provenance key of the static detuning [Hz] (repr of the float): the true detuning
#: of a recording with a measurement chain is ((offset + Lorentz) + microphonics) + piezo
STATIC_DETUNING_KEY = 'static_detuning_hz'


def ideal_measurement(sc) -> bool:
    """True when the run's controllers get the truth (``measurement.ideal``, or no scenario)."""
    return sc is None or bool(sc.plant.measurement.ideal)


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
    prov = {
        'package': 'virtual_cavity', 'version': __version__, 'engine': engine,
        'scenario': sc.name, 'description': sc.description, 'seed': str(sc.run.seed),
        'ts_s': repr(sc.plant.ts_s),
        'scenario_files': json.dumps(files),
        'resolved_parameters': yaml.safe_dump(to_sections(sc), sort_keys=False),
    }
    if not ideal_measurement(sc):
        # local: the plant (numba, scipy.linalg: 0.2 s) only for writing; a reader needs none
        from virtual_cavity.model.plant import static_detuning_hz
        prov[STATIC_DETUNING_KEY] = repr(static_detuning_hz(sc.plant))
    return prov


def add_status_topic(writer) -> None:
    """Add /cavity/status to a bag writer with its QoS (reliable, transient local, depth 1)."""
    writer.add_topic(T.STATUS, T.TYPES[T.STATUS],
                     qos_profile_yaml(depth=1, durability='transient_local'))


#: the chunk size [bytes] of a run recorded in-process: 4 MiB (about 60 ms of a 100 kHz run)
#: instead of the 256 KiB of a node's recording, which ends a chunk every 4 ms of such a run;
#: a chunk costs about 90 us of the writer's Python beside its bytes (0.24 us per step)
RUN_CHUNK_SIZE = 4 << 20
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
                 ts_s: float | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 direct_io: bool = False, queue_blocks: int = QUEUE_BLOCKS):
        """``topics``: the recorded topics (default RECORDED_TOPICS; see
        :func:`recording_topics`), /cavity/probe always among them; ``compression``: chunk
        compression (None, 'zstd', 'lz4'); ``rate_divider``: the tuner's (default the
        scenario's); ``provenance_record``: the run_provenance record (default built from
        ``sc``); ``extra_topics``: ``(name, type)`` of topics written message by message with
        :meth:`write_message` (after the table topics).  ``sc`` may be None (a recording of
        recorded messages, :meth:`write_messages`: a replay) when ``provenance_record``,
        ``rate_divider`` and ``ts_s`` [s] are given.  ``chunk_size`` [bytes]: the MCAP chunks'
        (:data:`RUN_CHUNK_SIZE` for a run in-process at many times real time); ``direct_io``:
        the file written around the page cache (:class:`BagWriter`); ``queue_blocks``: the
        blocks that may wait for the writer thread (0: any number, for
        :meth:`write_block_view`, whose blocks hold no copy)."""
        self.sc = sc
        self.div = sc.tuner.rate_divider if rate_divider is None else int(rate_divider)
        self.clock_every = clock_every
        self.dt_ns = ts_ns(sc.plant.ts_s if ts_s is None else ts_s)
        wanted = RECORDED_TOPICS if topics is None else tuple(topics)
        bad = [t for t in wanted if t not in RECORDED_TOPICS]
        if bad or T.PROBE not in wanted:
            raise BagError(f'{bag_dir}: recorded topics {list(wanted)}: must be among '
                           f'{", ".join(RECORDED_TOPICS)}, with {T.PROBE}')
        if sc is not None and ideal_measurement(sc):
            wanted = tuple(t for t in wanted if t not in TRUTH_TOPICS)
        self.topics = tuple(t for t in RECORDED_TOPICS if t in wanted)
        name = sc.name if sc is not None else (provenance_record or {}).get('scenario', '')
        self.writer = BagWriter(bag_dir, metadata={'scenario': name, 'engine': engine},
                                compression=compression, chunk_size=chunk_size,
                                direct_io=direct_io)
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

    #: the float64 rows of a block's table, in this order (see _columns): (name, series
    #: field, part); the contract topics carry the measurement, the truth topics the truth
    _ROWS = (('probe_i', 'probe_measured', 'real'), ('probe_q', 'probe_measured', 'imag'),
             ('detuning', 'detuning_estimate_hz', None),
             ('half_bandwidth', 'half_bandwidth_estimate_hz', None),
             ('forward_i', 'forward_measured', 'real'), ('forward_q', 'forward_measured', 'imag'),
             ('reflected_i', 'reflected_measured', 'real'),
             ('reflected_q', 'reflected_measured', 'imag'),
             ('lorentz', 'lorentz_hz', None), ('microphonics', 'microphonics_hz', None),
             ('piezo_hz', 'piezo_hz', None),
             ('truth_probe_i', 'probe', 'real'), ('truth_probe_q', 'probe', 'imag'),
             ('truth_forward_i', 'forward', 'real'), ('truth_forward_q', 'forward', 'imag'),
             ('drive_i', 'drive', 'real'), ('drive_q', 'drive', 'imag'),
             ('piezo_v', 'piezo_v', None))

    def _table(self, ser: Series, k0: int):
        """(values (rows, n), stamps [ns], /tuner/piezo rows, /clock rows) of a block, or None."""
        d = ser.data
        n = len(d['probe'])
        if n == 0:
            return None
        vals = np.empty((len(self._ROWS), n))
        for i, (_name, field, part) in enumerate(self._ROWS):
            a = d[field]
            vals[i] = a if part is None else getattr(a, part)
        k = np.arange(k0, k0 + n, dtype=np.int64)
        piezo = (k % self.div) == 0
        clock = (k % self.clock_every) == 0 if self.clock_every else np.zeros(n, dtype=bool)
        return vals, k * self.dt_ns, piezo, clock

    def _columns(self, piezo, clock):
        """The columns of :meth:`BagWriter.write_stamped_table` for a block's table."""
        row = {r[0]: i for i, r in enumerate(self._ROWS)}
        columns = [
            (T.PROBE, v3('probe'), (row['probe_i'], row['probe_q'], -1), None),
            (T.DETUNING, v3('detuning'), (row['detuning'], row['half_bandwidth'], -1), None),
            (T.FORWARD, v3('forward'), (row['forward_i'], row['forward_q'], -1), None),
            (T.REFLECTED, v3('reflected'), (row['reflected_i'], row['reflected_q'], -1), None),
            (T.DETUNING_PARTS, v3('detuning_parts'),
             (row['lorentz'], row['microphonics'], row['piezo_hz']), None),
            (T.TRUTH_PROBE, v3('truth_probe'), (row['truth_probe_i'], row['truth_probe_q'], -1),
             None),
            (T.TRUTH_FORWARD, v3('truth_forward'),
             (row['truth_forward_i'], row['truth_forward_q'], -1), None),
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


def write_trace_bag(bag_dir, microphonics_hz, ts_s: float, name: str = 'trace') -> Path:
    """A measured detuning trace [Hz per sample, at ``ts_s`` s] as a recording that
    ``microphonics.source: bag`` and a cryomodule's ``shared_bag_path`` /
    ``microphonics_bag_paths`` replay: /cavity/probe (zeros: the rows) and
    /cavity/detuning_parts (the trace as its microphonics part, Lorentz and piezo 0), its
    provenance the sample time and ``name``.  The trace is replayed at the run's sample time,
    which must be ``ts_s``: resample it first (a single cavity refuses a recording of another
    sample time).  :func:`recorded_microphonics` reads the trace back bit for bit."""
    trace = np.asarray(microphonics_hz, dtype=float)
    if trace.ndim != 1 or len(trace) < 1 or not np.all(np.isfinite(trace)):
        raise ValueError('microphonics_hz: one finite value per sample expected')
    ser = Series.empty(len(trace), float(ts_s))
    ser.data['t_s'][:] = np.arange(len(trace)) * float(ts_s)
    ser.data['microphonics_hz'][:] = trace
    prov = {'package': 'virtual_cavity', 'version': __version__, 'engine': 'trace',
            'scenario': name, 'ts_s': repr(float(ts_s))}
    sink = BagSink(bag_dir, None, 'trace', background=False, topics=(T.PROBE, T.DETUNING_PARTS),
                   rate_divider=1, provenance_record=prov, ts_s=float(ts_s))
    try:
        sink.write_block(ser, 0)
    finally:
        sink.close('completed', '')
    return Path(bag_dir)


def recorded_microphonics(bag_path: str, ts_s: float) -> np.ndarray:
    """The microphonics part [Hz] of a recorded run, one value per sample (checks Ts): the
    disturbance that ``microphonics.source: bag`` replays."""
    ser = series_from_bag(bag_path)
    if abs(ser.ts_s - ts_s) > 1e-12 * ts_s:
        raise BagError(f'{bag_path}: recorded with Ts = {ser.ts_s} s, this run uses {ts_s} s')
    return ser.microphonics_hz.copy()


def _static_detuning(path, prov: dict) -> float:
    """The static detuning [Hz] of a recording with a measurement chain (its provenance;
    NaN, the true detuning unknown, for a recording without any run_provenance)."""
    if not prov:
        return math.nan
    try:
        return float(prov[STATIC_DETUNING_KEY])
    except (KeyError, ValueError):
        raise BagError(f'{path}: the recording has {T.TRUTH_PROBE} but no '
                       f'{STATIC_DETUNING_KEY} in its run_provenance: the true detuning '
                       'cannot be formed') from None


#: the run_provenance keys of a cryomodule cavity's recording: the resolved cryomodule file
#: (its text) and the cavity's index; its static offset then carries the shared disturbance
CRYOMODULE_KEY, CRYOMODULE_CAVITY_KEY = 'cryomodule_file', 'cryomodule_cavity'


def _offsets(path, prov: dict, n: int):
    """The static offset of each of ``n`` samples [Hz]: :func:`_static_detuning`, and for a
    cavity of a cryomodule (its provenance names it) plus its weight x the shared disturbance,
    recomputed from the cryomodule file as the run computed it (an array then)."""
    offset = _static_detuning(path, prov)
    if CRYOMODULE_KEY not in prov:
        return offset
    # local: a cryomodule's recording only (vcav report of one cavity loads no engine)
    from virtual_cavity.sim.cryomodule_shared import cavity_offsets
    try:
        return cavity_offsets(prov[CRYOMODULE_KEY], int(prov[CRYOMODULE_CAVITY_KEY]), offset, n,
                              read=recorded_microphonics)
    except (KeyError, ValueError, BagError) as e:
        raise BagError(f'{path}: the cryomodule of its run_provenance: {e}') from None


class SeriesTopic(NamedTuple):
    """Where the vector of a Vector3Stamped topic goes in a run's series (one table entry).

    ``complex``: the complex field x + i y; ``x``, ``y``, ``z``: real fields; ``held``: a
    sample without a message of this topic keeps the value of the last one (0.0 before the
    first: a command the plant holds), else NaN (not recorded).
    """
    topic: str
    complex: str | None = None
    x: str | None = None
    y: str | None = None
    z: str | None = None
    held: bool = False


#: the series fields a run recording holds, by topic (read by :func:`series_from_bag`); a
#: new per-step Vector3Stamped topic is one more entry.  /cavity/probe gives the rows.  The
#: contract topics carry the measurement; the truth (probe, forward) is on the truth topics
#: where the chain is not ideal, and the rest of it is formed from them (:func:`_truth`).
SERIES_TOPICS = (
    SeriesTopic(T.PROBE, complex='probe_measured'),
    SeriesTopic(T.DETUNING, x='detuning_estimate_hz', y='half_bandwidth_estimate_hz'),
    SeriesTopic(T.FORWARD, complex='forward_measured'),
    SeriesTopic(T.REFLECTED, complex='reflected_measured'),
    SeriesTopic(T.DETUNING_PARTS, x='lorentz_hz', y='microphonics_hz', z='piezo_hz'),
    SeriesTopic(T.TRUTH_PROBE, complex='probe'),
    SeriesTopic(T.TRUTH_FORWARD, complex='forward'),
    SeriesTopic(T.DRIVE, complex='drive'),
    SeriesTopic(T.PIEZO, x='piezo_v', held=True),
)


def _increasing(a: np.ndarray) -> bool:
    """``a`` increases strictly (a recording's stamps, written step by step)."""
    return len(a) < 2 or bool(np.all(a[1:] > a[:-1]))


def _distinct(stamps: np.ndarray) -> np.ndarray:
    """The distinct stamps, sorted (``np.unique``; without its sort when they increase)."""
    return stamps if _increasing(stamps) else np.unique(stamps)


def _last_per_stamp(stamps: np.ndarray):
    """(the distinct stamps, sorted; the index of the last message of each) of a topic."""
    if _increasing(stamps):
        return stamps, np.arange(len(stamps))
    rev = stamps[::-1]
    uniq, first_in_rev = np.unique(rev, return_index=True)
    return uniq, len(stamps) - 1 - first_in_rev


def _fill_fields(d, entry: SeriesTopic, cols, stamps: np.ndarray) -> None:
    """Set the series fields of one table entry from its topic's columns at the rows
    ``stamps`` (the last message of a stamp wins, as a dict keyed by stamp)."""
    if np.array_equal(cols.stamp_ns, stamps):      # a message at every row: copies
        for field, values in ((entry.x, cols.x), (entry.y, cols.y), (entry.z, cols.z)):
            if field is not None:
                d[field][:] = values
        if entry.complex is not None:
            d[entry.complex].real[:] = cols.x
            d[entry.complex].imag[:] = cols.y
        return
    uniq, last = _last_per_stamp(cols.stamp_ns)
    pos = np.searchsorted(uniq, stamps)
    found = pos < len(uniq)
    found[found] = uniq[pos[found]] == stamps[found]
    src = np.where(found, last[np.minimum(pos, max(len(last) - 1, 0))], -1) if len(last) \
        else np.full(len(stamps), -1)
    if entry.held and len(src):       # each row: the message of the last row that had one
        row = np.maximum.accumulate(np.where(found, np.arange(len(src)), -1))
        src = np.where(row >= 0, src[row], -1)
    for field, comp in ((entry.x, cols.x), (entry.y, cols.y), (entry.z, cols.z),
                        (entry.complex, None)):
        if field is None:
            continue
        parts = ((d[field].real, cols.x), (d[field].imag, cols.y)) if comp is None \
            else ((d[field], comp),)
        for target, values in parts:
            target[:] = 0.0 if entry.held else math.nan
            hit = src >= 0
            target[hit] = values[src[hit]]


def series_from_bag(path, progress: bool = False, compiled: bool = True) -> Series:
    """Rebuild the series of a run from its bag: one row per /cavity/probe sample.

    The fields are those of :data:`SERIES_TOPICS`, read as columns by the compiled reader
    (:func:`virtual_cavity.storage.columns.read_vector3_columns`; ``compiled`` False: the
    general path, mcap and a Python object per message).  /tuner/piezo (sent every
    rate_divider samples) is held between its samples, as the plant holds it; in a real-time
    recording the held piezo command is /cavity/piezo_applied's.  Raises :class:`BagError` for
    anything that is not a readable run bag.  ``progress``: show the messages read.  The result
    is bit for bit that of :func:`series_from_bag_general` (the tests' oracle).
    """
    info = bag_info(path)
    prov = info['metadata'].get('run_provenance', {})
    try:
        ts = float(prov['ts_s'])
    except (KeyError, ValueError):
        ts = None
    real_time = T.PIEZO_APPLIED in info['topics']
    table = [e._replace(topic=T.PIEZO_APPLIED) if real_time and e.topic == T.PIEZO else e
             for e in SERIES_TOPICS]
    topics = [e.topic for e in table]
    total = sum(info['topics'].get(t, {}).get('count', 0) for t in topics)
    with Progress(total, f'reading {path}', 'message', enabled=progress) as bar:
        cols = read_vector3_columns(path, topics, compiled=compiled, progress=bar.update)
        bar.update_to(total)
    stamps = _distinct(cols[T.PROBE].stamp_ns)
    if not len(stamps):
        raise BagError(f'{path}: no /cavity/probe messages: not a run recording')
    n = len(stamps)
    if ts is None:
        ts = (int(stamps[1]) - int(stamps[0])) / 1e9 if n > 1 else 1e-5
    ser = Series.empty(n, ts)
    ser.data['t_s'][:] = stamps / 1e9
    for entry in table:
        _fill_fields(ser.data, entry, cols[entry.topic], stamps)
    _truth(path, ser.data, prov, len(cols[T.TRUTH_PROBE].stamp_ns) > 0)
    return ser


def _truth(path, d, prov: dict, truth: bool) -> None:
    """The truth fields of a series read from a recording (as :func:`series_from_bag_general`
    forms them): with truth topics, the reflected wave and the detuning as the plant forms
    them (``stepcore.sample_into``, ``update_detuning``); without, the measured fields where
    the chain was ideal (they are the truth), NaN where it was not (the truth unknown)."""
    if truth:
        offset = _offsets(path, prov, len(d['t_s']))
        d['reflected'][:] = d['probe'] - d['forward']     # part by part, as complex(a - b, ...)
        d['detuning_hz'][:] = offset + d['lorentz_hz'] + d['microphonics_hz'] + d['piezo_hz']
    elif STATIC_DETUNING_KEY in prov:
        for key in MEASURED_OF:
            d[key][:] = math.nan
    else:
        for key, measured in MEASURED_OF.items():
            d[key][:] = d[measured]


def series_from_bag_general(path, progress: bool = False) -> Series:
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
    for t in TRUTH_TOPICS:          # recorded only with a measurement chain
        if t not in info['topics']:
            del rows[t]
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
    truth = bool(rows.get(T.TRUTH_PROBE))
    offsets = np.broadcast_to(_offsets(path, prov, n) if truth else 0.0, (n,))
    last_pv = 0.0
    nan2 = (math.nan, math.nan, math.nan)
    bar = Progress(n, f'building the series of {path}', 'row', enabled=progress)
    for i, s in enumerate(stamps):
        if i % every == 0:
            bar.update_to(i)
        x, y, _ = rows[T.PROBE][s]
        d['probe_measured'][i] = complex(x, y)
        for topic, key in ((T.FORWARD, 'forward_measured'), (T.REFLECTED, 'reflected_measured'),
                           (T.DRIVE, 'drive')):
            r = rows[topic].get(s)
            d[key][i] = complex(r[0], r[1]) if r else complex(math.nan, math.nan)
        r = rows[T.DETUNING].get(s)
        d['detuning_estimate_hz'][i], d['half_bandwidth_estimate_hz'][i] = (
            (r[0], r[1]) if r else (math.nan, math.nan))
        r = rows[T.DETUNING_PARTS].get(s)
        if r:
            d['lorentz_hz'][i], d['microphonics_hz'][i], d['piezo_hz'][i] = r
        else:       # not recorded (a recording without the analysis topics)
            d['lorentz_hz'][i] = d['microphonics_hz'][i] = d['piezo_hz'][i] = math.nan
        if truth:
            v = rows[T.TRUTH_PROBE].get(s, nan2)
            f = rows[T.TRUTH_FORWARD].get(s, nan2)
            d['probe'][i] = complex(v[0], v[1])
            d['forward'][i] = complex(f[0], f[1])
            # as the plant forms them (stepcore.sample_into, update_detuning)
            d['reflected'][i] = complex(v[0] - f[0], v[1] - f[1])
            lor, mic, pz = r if r else nan2
            d['detuning_hz'][i] = float(offsets[i]) + lor + mic + pz
        r = rows[T.PIEZO_APPLIED if real_time else T.PIEZO].get(s)
        if r:
            last_pv = r[0]
        d['piezo_v'][i] = last_pv
    if not truth:
        if STATIC_DETUNING_KEY in prov:
            # a measurement chain without its truth topics recorded (--bag-topics control):
            # the truth is unknown, not the measurement
            for key in MEASURED_OF:
                d[key][:] = math.nan
        else:
            # an ideal chain (or a recording of an older version): the contract topics are
            # the truth
            for key, measured in MEASURED_OF.items():
                d[key][:] = d[measured]
    bar.update_to(n)
    bar.close()
    return ser


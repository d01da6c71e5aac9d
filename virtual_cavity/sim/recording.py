"""Runs as rosbag2 bags: the series of a run <-> the messages of the topic contract.

The in-process engine writes, through :class:`BagSink`, exactly the messages that the ROS 2
nodes publish (same topics, types, frame_ids and stamps; log time = simulated time of the
sample), so that every tool downstream reads either engine's bag.  :func:`series_from_bag`
rebuilds the series of a run from a bag alone (``vcav report``).

Messages of step k (stamp t_k = k Ts in integer ns): /cavity/probe, /cavity/detuning,
/cavity/forward, /cavity/reflected, /cavity/detuning_parts, /llrf/drive, and, when
``k % rate_divider == 0``, /tuner/piezo; /clock every ``clock_every`` steps.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import yaml

from virtual_cavity import __version__
from virtual_cavity.lockstep import topics as T
from virtual_cavity.storage.bag import (BagError, BagWriter, bag_info, decode_vector3_stamped, qos_profile_yaml,
                  read_raw_messages)
from virtual_cavity.sim.series import Series

#: default /clock period in steps (as the cavity node's clock_every)
CLOCK_EVERY = 100
#: topics recorded, in the order of one step
RECORDED_TOPICS = (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.DRIVE,
                   T.PIEZO, T.CLOCK)


def ts_ns(ts_s: float) -> int:
    """The sample period in integer nanoseconds (stamps are k * ts_ns exactly)."""
    return int(round(ts_s * 1e9))


def provenance(sc, engine: str) -> dict[str, str]:
    """Run provenance for the bag's metadata: scenario files, resolved parameters, seed..."""
    from virtual_cavity.sim.config import to_sections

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


class BagSink:
    """Write blocks of a run's series into a bag directory, as the ROS 2 nodes publish them."""

    def __init__(self, bag_dir, sc, engine: str = 'inprocess', clock_every: int = CLOCK_EVERY):
        self.sc = sc
        self.div = sc.tuner.rate_divider
        self.clock_every = clock_every
        self.dt_ns = ts_ns(sc.plant.ts_s)
        self.writer = BagWriter(bag_dir, metadata={'scenario': sc.name, 'engine': engine})
        qos = qos_profile_yaml(depth=T.QOS_DEPTH)
        for topic in RECORDED_TOPICS:
            self.writer.add_topic(topic, T.TYPES[topic], qos)
        self.writer.write_metadata('run_provenance', provenance(sc, engine))
        self.counts = {t: 0 for t in RECORDED_TOPICS}

    def write_block(self, ser: Series, k0: int) -> None:
        """Write samples k0 .. k0 + len(ser) - 1 of the run.

        One :meth:`BagWriter.write_table` call: a row per step, its messages in the order
        /cavity/probe, /cavity/detuning, /cavity/forward, /cavity/reflected,
        /cavity/detuning_parts, /llrf/drive, /tuner/piezo (steps ``k % rate_divider == 0``),
        /clock (steps ``k % clock_every == 0``), all stamped and logged at t_k = k Ts.
        """
        from virtual_cavity.wire.cdr import encode_clock_array, encode_vector3_stamped_array
        d = ser.data
        n = len(d['probe'])
        if n == 0:
            return
        k = np.arange(k0, k0 + n, dtype=np.int64)
        t = k * self.dt_ns
        sec, nsec = np.divmod(t, 1_000_000_000)
        probe, fwd, refl, drive = d['probe'], d['forward'], d['reflected'], d['drive']
        enc = encode_vector3_stamped_array
        topics = [T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.DRIVE]
        payloads = [
            enc(sec, nsec, 'probe', probe.real, probe.imag, 0.0),
            enc(sec, nsec, 'detuning', d['detuning_hz'], 0.0, 0.0),
            enc(sec, nsec, 'forward', fwd.real, fwd.imag, 0.0),
            enc(sec, nsec, 'reflected', refl.real, refl.imag, 0.0),
            enc(sec, nsec, 'detuning_parts', d['lorentz_hz'], d['microphonics_hz'],
                d['piezo_hz']),
            enc(sec, nsec, 'drive', drive.real, drive.imag, 0.0),
        ]
        present = [None] * len(topics)
        c = self.counts
        piezo = (k % self.div) == 0
        if piezo.any():
            topics.append(T.PIEZO)
            payloads.append(enc(sec[piezo], nsec[piezo], 'piezo', d['piezo_v'][piezo], 0.0, 0.0))
            present.append(piezo)
        clock = (k % self.clock_every) == 0 if self.clock_every else np.zeros(n, dtype=bool)
        if clock.any():
            topics.append(T.CLOCK)
            payloads.append(encode_clock_array(sec[clock], nsec[clock]))
            present.append(clock)
        self.writer.write_table(topics, payloads, t, present)
        for topic in (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.DRIVE):
            c[topic] += n
        c[T.PIEZO] += int(np.count_nonzero(piezo))
        c[T.CLOCK] += int(np.count_nonzero(clock))

    def close(self, status: str, reason: str = '', stopped_at_s: float | None = None,
              extra: dict[str, str] | None = None) -> None:
        """Record the run status and finalise the bag (summary, statistics, metadata.yaml)."""
        if self.writer.closed:
            return
        rec = {'status': status, 'reason': reason,
               'stopped_at_s': '' if stopped_at_s is None else repr(stopped_at_s),
               'message_counts': json.dumps(self.counts),
               # every step is written whole: as the recorder_node's count of complete steps
               'steps_recorded': str(self.counts[T.PROBE])}
        if extra:
            rec.update({k: str(v) for k, v in extra.items()})
        self.writer.write_metadata('run_status', rec)
        self.writer.close()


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


def series_from_bag(path) -> Series:
    """Rebuild the series of a run from its bag: one row per /cavity/probe sample.

    /tuner/piezo (sent every rate_divider samples) is held between its samples, as the plant
    holds it.  Raises :class:`BagError` for anything that is not a readable run bag.
    """
    info = bag_info(path)
    prov = info['metadata'].get('run_provenance', {})
    try:
        ts = float(prov['ts_s'])
    except (KeyError, ValueError):
        ts = None
    rows: dict[str, dict[int, tuple]] = {t: {} for t in RECORDED_TOPICS if t != T.CLOCK}
    for topic, _typ, t_ns, raw in read_raw_messages(path, [t for t in rows]):
        try:
            sec, nsec, _frame, x, y, z = decode_vector3_stamped(raw)
        except ValueError as e:
            raise BagError(f'{path}: message on {topic} at {t_ns} ns cannot be decoded: {e}') from None
        rows[topic][sec * 1_000_000_000 + nsec] = (x, y, z)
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
    for i, s in enumerate(stamps):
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
        r = rows[T.PIEZO].get(s)
        if r:
            last_pv = r[0]
        d['piezo_v'][i] = last_pv
    return ser


"""Benchmark: bag write rate (messages/s, us/message) and recording cost per simulated step.

Message paths, on the same pre-encoded geometry_msgs/msg/Vector3Stamped CDR payloads (7 topics,
round robin, 256 KiB chunks, no compression):

* ``previous write()``: what ``BagWriter.write`` did before it had its own chunk writer -- the
  same validation, lock and counters around ``mcap.writer.Writer.add_message`` (reproduced here
  so that one run shows both);
* ``BagWriter.write``: one call per message (the old-style single write, current code);
* ``BagWriter.write_many``: one call for all messages;
* ``BagWriter.write_table``: numpy table, one column per topic (the fast path).

Then ``BagSink.write_block`` on a 20000-step series of scenario 5 (7 messages per step, /clock
every 100 steps), current code and the previous per-message ``write_block`` on the previous
write path, in us per simulated step, next to the simulation's own cost per step.
"""
import argparse
import operator
import os
import shutil
import tempfile
import threading
import time
from types import SimpleNamespace

import numpy as np

from virtual_cavity.storage import bag as B
from virtual_cavity.storage import layout, mcap_writer
from virtual_cavity.storage import msgdefs
from virtual_cavity.wire import cdr
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.recording import CLOCK_EVERY, RECORDED_TOPICS, BagSink, ts_ns


class PreviousWriter:
    """The message path of BagWriter before this change: validation + mcap's Writer."""

    def __init__(self, path, chunk_size=B.DEFAULT_CHUNK_SIZE):
        from mcap.writer import CompressionType, Writer
        os.makedirs(path)
        self._sink = mcap_writer._UnbufferedFile(os.path.join(path, 'previous.mcap'))
        self._writer = Writer(self._sink, chunk_size=chunk_size,
                              compression=CompressionType.NONE, enable_crcs=True)
        self._writer.start(profile='ros2', library='benchmark')
        self._add_message = self._writer.add_message
        self._lock = threading.Lock()
        self._channel_ids, self._counts = {}, [0]
        self._t_min, self._t_max, self._closed = layout._U64_MAX, -1, False
        self._schema_ids = {}

    def add_topic(self, name, msg_type, *_args, **_kw):
        typ = msgdefs.normalize_type(msg_type)
        if typ not in self._schema_ids:
            self._schema_ids[typ] = self._writer.register_schema(
                typ, 'ros2msg', msgdefs.full_definition(typ).encode())
        cid = self._writer.register_channel(name, 'cdr', self._schema_ids[typ], {})
        self._channel_ids[name] = cid
        self._counts.append(0)

    def write(self, topic, cdr_bytes, log_time_ns, publish_time_ns=None):
        try:
            cid = self._channel_ids[topic]
        except (KeyError, TypeError):
            raise B.BagError('not added') from None
        try:
            log_time_ns = operator.index(log_time_ns)
            publish_time_ns = log_time_ns if publish_time_ns is None \
                else operator.index(publish_time_ns)
        except TypeError:
            raise B.BagError('timestamps must be integers') from None
        if not (0 <= log_time_ns <= layout._U64_MAX and 0 <= publish_time_ns <= layout._U64_MAX):
            raise B.BagError('range')
        if type(cdr_bytes) is not bytes:
            cdr_bytes = bytes(cdr_bytes)
        with self._lock:
            if self._closed:
                raise B.BagError('closed')
            self._add_message(cid, log_time_ns, cdr_bytes, publish_time_ns)
            self._counts[cid] += 1
            if log_time_ns < self._t_min:
                self._t_min = log_time_ns
            if log_time_ns > self._t_max:
                self._t_max = log_time_ns

    def close(self):
        self._closed = True
        self._writer.finish()
        self._sink.close(sync=False)


def previous_write_block(sink, writer, ser, k0):
    """BagSink.write_block before this change: one encode + write() per message
    (``sink``: div, clock_every, dt_ns)."""
    w, enc, d = writer.write, cdr.encode_vector3_stamped, ser.data
    probe, fwd, refl, drive = (d['probe'].tolist(), d['forward'].tolist(),
                               d['reflected'].tolist(), d['drive'].tolist())
    det, lor, mic, pz, pv = (d['detuning_hz'].tolist(), d['lorentz_hz'].tolist(),
                             d['microphonics_hz'].tolist(), d['piezo_hz'].tolist(),
                             d['piezo_v'].tolist())
    div, ce, dt = sink.div, sink.clock_every, sink.dt_ns
    for i in range(len(probe)):
        k = k0 + i
        t = k * dt
        sec, nsec = divmod(t, 1_000_000_000)
        v = probe[i]
        w(T.PROBE, enc(sec, nsec, 'probe', v.real, v.imag, 0.0), t)
        w(T.DETUNING, enc(sec, nsec, 'detuning', det[i], 0.0, 0.0), t)
        v = fwd[i]
        w(T.FORWARD, enc(sec, nsec, 'forward', v.real, v.imag, 0.0), t)
        v = refl[i]
        w(T.REFLECTED, enc(sec, nsec, 'reflected', v.real, v.imag, 0.0), t)
        w(T.DETUNING_PARTS, enc(sec, nsec, 'detuning_parts', lor[i], mic[i], pz[i]), t)
        v = drive[i]
        w(T.DRIVE, enc(sec, nsec, 'drive', v.real, v.imag, 0.0), t)
        if k % div == 0:
            w(T.PIEZO, enc(sec, nsec, 'piezo', pv[i], 0.0, 0.0), t)
        if ce and k % ce == 0:
            w(T.CLOCK, cdr.encode_clock(sec, nsec), t)


def best_of(repeat, setup, run, teardown):
    best = float('inf')
    for r in range(repeat):
        state = setup(r)
        t0 = time.perf_counter()
        run(state)
        best = min(best, time.perf_counter() - t0)
        teardown(state)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--messages', type=int, default=140_000, help='messages per path')
    ap.add_argument('--duration', type=float, default=0.2,
                    help='simulated seconds of the BagSink series (default 0.2 = 20000 steps)')
    ap.add_argument('--repeat', type=int, default=5, help='best of N (default 5)')
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix='bag_write_rate_')
    try:
        run_benchmarks(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_benchmarks(args, tmp):
    topics = [f'/t{j}' for j in range(7)]
    frames = ['probe', 'detuning', 'forward', 'reflected', 'detuning_parts', 'drive', 'piezo']
    rows = args.messages // len(topics)
    n = rows * len(topics)
    t = np.arange(rows, dtype=np.int64) * 10_000
    sec, nsec = np.divmod(t, 1_000_000_000)
    x = np.linspace(-1.0, 1.0, rows)
    columns = [cdr.encode_vector3_stamped_array(sec, nsec, f, x, -x, 0.0) for f in frames]
    flat_topics = topics * rows
    flat_payloads = [bytes(columns[j][i]) for i in range(rows) for j in range(len(topics))]
    flat_times = np.repeat(t, len(topics)).tolist()
    size = sum(len(p) for p in flat_payloads[:7]) / 7
    counter = iter(range(1_000_000))

    def new_writer(_r):
        w = B.BagWriter(os.path.join(tmp, f'w{next(counter)}'))
        for tp in topics:
            w.add_topic(tp, B.VECTOR3_STAMPED)
        return w

    def old_writer(_r):
        w = PreviousWriter(os.path.join(tmp, f'w{next(counter)}'))
        for tp in topics:
            w.add_topic(tp, B.VECTOR3_STAMPED)
        return w

    def single(w):
        write = w.write
        for tp, p, tt in zip(flat_topics, flat_payloads, flat_times):
            write(tp, p, tt)

    def close(w):
        w.close()

    results = [
        ('previous write() (mcap Writer.add_message)', best_of(args.repeat, old_writer, single,
                                                               close)),
        ('BagWriter.write, one call per message', best_of(args.repeat, new_writer, single,
                                                          close)),
        ('BagWriter.write_many', best_of(args.repeat, new_writer,
                                         lambda w: w.write_many(flat_topics, flat_payloads,
                                                                flat_times), close)),
        ('BagWriter.write_table', best_of(args.repeat, new_writer,
                                          lambda w: w.write_table(topics, columns, t), close)),
    ]
    print(f'{n} pre-encoded Vector3Stamped messages ({size:.0f} bytes CDR), 7 topics, '
          f'{B.DEFAULT_CHUNK_SIZE // 1024} KiB chunks, best of {args.repeat}:')
    for label, sec_total in results:
        print(f'  {label:44s} {n / sec_total:12,.0f} msg/s  {sec_total / n * 1e6:7.3f} us/msg')

    sc = load_scenario(5)
    sim = float('inf')
    for _ in range(3):          # best of 3: the first run includes warm-up
        t0 = time.perf_counter()
        ser = run_inprocess(sc, args.duration).series
        sim = min(sim, (time.perf_counter() - t0) / len(ser))
    steps = len(ser)

    def new_sink(_r):       # in the caller's thread: the writer's whole cost is timed
        return BagSink(os.path.join(tmp, f's{next(counter)}'), sc, background=False)

    params = SimpleNamespace(div=sc.tuner.rate_divider, clock_every=CLOCK_EVERY,
                             dt_ns=ts_ns(sc.plant.ts_s))

    def old_sink(_r):
        w = PreviousWriter(os.path.join(tmp, f'p{next(counter)}'))
        for tp in RECORDED_TOPICS:
            w.add_topic(tp, T.TYPES[tp])
        return w

    per_step_new = best_of(args.repeat, new_sink, lambda s: s.write_block(ser, 0),
                           lambda s: s.close('completed')) / steps
    per_step_old = best_of(args.repeat, old_sink,
                           lambda w: previous_write_block(params, w, ser, 0), close) / steps
    probe = BagSink(os.path.join(tmp, f's{next(counter)}'), sc)
    probe.write_block(ser, 0)
    probe.close('completed')
    per_step_msgs = sum(probe.counts.values()) / steps
    print(f'\nBagSink.write_block, scenario 5, {steps} steps ({per_step_msgs:.2f} messages per '
          f'step, encoding included), best of {args.repeat}:')
    print(f'  previous (encode + write() per message)    {per_step_old * 1e6:7.2f} us/step  '
          f'{per_step_old / per_step_msgs * 1e6:6.3f} us/msg')
    print(f'  current (compiled write_stamped_table)      {per_step_new * 1e6:7.2f} us/step  '
          f'{per_step_new / per_step_msgs * 1e6:6.3f} us/msg')
    print(f'  simulation (run_inprocess, best of 3)       {sim * 1e6:7.2f} us/step')


if __name__ == '__main__':
    main()

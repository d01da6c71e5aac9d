"""Tests of virtual_cavity.sim.bag_process: the real-time mode's bag writer in a process of its
own, reading the run's series from shared memory."""
import os
import signal
import time

import pytest

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.bag_process import BagProcess, shared_series
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.recording import BagSink, BlockFeed
from virtual_cavity.sim.series import FIELDS
from virtual_cavity.storage.bag import BagError, read_raw_messages
from virtual_cavity.wire.cdr import Vector3StampedCodec

EXTRA = ((T.PIEZO, T.TYPES[T.PIEZO]), (T.PIEZO_APPLIED, T.TYPES[T.PIEZO_APPLIED]))


@pytest.fixture(scope='module')
def run():
    sc = load_scenario('realtime')
    return sc, run_inprocess(sc, 0.02).series


def _answers(n, every):
    """Messages as the real-time loop hands them over: an answer and its application."""
    enc = Vector3StampedCodec('piezo').encode
    topics, payloads, times = [], [], []
    for k in range(0, n, every):
        topics += [T.PIEZO, T.PIEZO_APPLIED]
        payloads += [enc(0, k, 0.001 * k, 0.0, 0.0), enc(0, k + 3, 0.001 * k, float(k), 3e-5)]
        times += [k * 10_000, (k + 3) * 10_000]
    return topics, payloads, times


def test_shared_series_is_one_file_two_processes_can_map(tmp_path):
    ser, path, _mm = shared_series(1001, 1e-5, None)
    try:
        other, _p, _mm2 = shared_series(1001, 1e-5, path)
        ser.probe[3] = 1 + 2j
        ser.piezo_v[1000] = -0.5
        assert other.probe[3] == 1 + 2j and other.piezo_v[1000] == -0.5
        assert set(ser.data) == set(FIELDS) and len(other) == 1001
        assert ser.probe.dtype == complex and ser.t_s.dtype == float
        for a in ser.data.values():         # aligned fields, no overlap
            assert a.ctypes.data % 64 == 0
        starts = sorted((a.ctypes.data, a.nbytes) for a in ser.data.values())
        assert all(s0 + n0 <= s1 for (s0, n0), (s1, _n1) in zip(starts, starts[1:]))
    finally:
        os.unlink(path)


def test_the_process_writes_the_bytes_of_a_bag_sink(tmp_path, run):
    # the same steps and messages through BagProcess and through a BagSink in this process:
    # the same MCAP file, byte for byte, and the same counts
    sc, res = run
    n = len(res)
    topics, payloads, times = _answers(n, 100)
    bp = BagProcess(n, tmp_path / 'p' / 'bag', sc, engine='real-time', extra_topics=EXTRA)
    bp.wait_ready()
    feed = BlockFeed(bp, bp.series, 300, views=True)
    for k in range(0, n, 37):               # the loop's blocks of 37 steps, fed every 300
        e = min(n, k + 37)
        for f in FIELDS:
            bp.series.data[f][k:e] = res.data[f][k:e]
        if feed.due(e):
            feed.feed(e)
    feed.feed(n)
    bp.write_messages(topics, payloads, times)
    bp.close('completed', 'note', None, {'real_time': '{}'})
    ref = BagSink(tmp_path / 's' / 'bag', sc, 'real-time', background=False, extra_topics=EXTRA)
    ref.write_block(res, 0)
    ref.write_messages(topics, payloads, times)
    ref.close('completed', 'note', None, {'real_time': '{}'})
    assert bp.counts == ref.counts
    assert bp.counts[T.PROBE] == n and bp.counts[T.PIEZO_APPLIED] == len(times) // 2
    a = (tmp_path / 'p' / 'bag' / 'bag_0.mcap').read_bytes()
    b = (tmp_path / 's' / 'bag' / 'bag_0.mcap').read_bytes()
    assert a == b
    assert bp.proc.wait(10) == 0


def test_a_bag_directory_that_cannot_be_used_is_a_bag_error_naming_it(tmp_path, run):
    sc, _res = run
    used = tmp_path / 'used'
    used.mkdir()
    (used / 'x').write_text('something')
    bp = BagProcess(10, used, sc, engine='real-time')
    with pytest.raises(BagError, match='used'):
        bp.wait_ready()
    assert bp.proc.wait(10) == 0


def test_the_loop_never_waits_for_a_stopped_writer_and_nothing_is_lost(tmp_path, run):
    # the child stopped (SIGSTOP: a descheduled writer on a loaded machine) while the loop
    # hands over 2 MB of messages, more than the pipe holds: each call returns at once; after
    # SIGCONT the close writes every message.  SIGINT and SIGTERM do not end the child.
    sc, _res = run
    n = 200_000
    topics, payloads, times = _answers(n, 10)        # 40 000 messages
    bp = BagProcess(n, tmp_path / 'a', sc, engine='real-time', extra_topics=EXTRA)
    bp.wait_ready()
    os.kill(bp.proc.pid, signal.SIGSTOP)
    try:
        worst = 0.0
        for i in range(0, len(times), 400):
            t0 = time.perf_counter()
            bp.write_messages(topics[i:i + 400], payloads[i:i + 400], times[i:i + 400])
            worst = max(worst, time.perf_counter() - t0)
        assert len(bp._backlog) > 0          # more than the pipe took: kept for later
        assert worst < 1.0                   # a blocked write would wait for the SIGCONT
        os.kill(bp.proc.pid, signal.SIGINT)
        os.kill(bp.proc.pid, signal.SIGTERM)
    finally:
        os.kill(bp.proc.pid, signal.SIGCONT)
    bp.close('completed')
    assert bp.counts[T.PIEZO] == bp.counts[T.PIEZO_APPLIED] == len(times) // 2
    got = [t for _topic, _typ, t, _raw in read_raw_messages(tmp_path / 'a', [T.PIEZO_APPLIED])]
    assert got == times[1::2]


def test_a_dead_writer_fails_the_next_write_and_the_close(tmp_path, run):
    sc, _res = run
    bp = BagProcess(100, tmp_path / 'a', sc, engine='real-time')
    bp.wait_ready()
    bp.proc.kill()
    bp.proc.wait(10)
    with pytest.raises(BagError, match='exit code'):
        bp.write_block_view(bp.series.truncated(10), 0)
    with pytest.raises(BagError, match='ended'):
        bp.close('completed')


"""A run recording keeps its content whatever its chunking and file path: the messages (topic,
log time, publish time, bytes) of ``vcav run``'s way of writing (RUN_CHUNK_SIZE chunks,
O_DIRECT) equal those of a node's (256 KiB chunks, page cache) and those of the per-message
path (``BagWriter.write`` of ``encode_vector3_stamped``), truth topics included; rosbags and
mcap read them.  And the direct-I/O file itself: the bytes of ordinary writes, whatever the
sizes of the writes, with flush() between, and where the file system refuses O_DIRECT."""
import errno
import os
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.recording import (CLOCK_EVERY, RUN_CHUNK_SIZE, BagSink,
                                          add_status_topic, ts_ns)
from virtual_cavity.sim.series import Series
from virtual_cavity.storage import directio
from virtual_cavity.storage.bag import DEFAULT_CHUNK_SIZE, BagWriter, qos_profile_yaml
from virtual_cavity.wire.cdr import encode_clock, encode_string, encode_vector3_stamped

DIV = 3          # the tuner's rate divider of the recordings here


def _series(n: int, seed: int = 2) -> Series:
    rng = np.random.default_rng(seed)
    ser = Series.empty(n, 1e-5)
    for v in ser.data.values():
        v[:] = rng.normal(size=n) if v.dtype.kind == 'f' else \
            rng.normal(size=n) + 1j * rng.normal(size=n)
    ser.data['probe'][7] = complex(np.nan, -0.0)
    return ser


def _sink(path, ser, **kw) -> None:
    sink = BagSink(path, None, rate_divider=DIV, provenance_record={'scenario': 'x'},
                   ts_s=ser.ts_s, **kw)
    for k in range(0, len(ser), 4000):             # blocks, as a run hands them over
        sink.write_block(Series(ser.ts_s, {f: a[k:k + 4000] for f, a in ser.data.items()}), k)
    sink.close('completed')


def _per_message(path, ser) -> None:
    """The same recording message by message, each encoded on its own (the reference)."""
    d, dt = ser.data, ts_ns(ser.ts_s)

    def v3(frame, x, y=0.0, z=0.0):
        return lambda k, t: encode_vector3_stamped(t // 10 ** 9, t % 10 ** 9, frame,
                                                   float(x[k]), float(y if np.isscalar(y)
                                                                      else y[k]),
                                                   float(z if np.isscalar(z) else z[k]))
    c = lambda a: (a.real, a.imag)      # noqa: E731
    per_step = [
        (T.PROBE, v3('probe', *c(d['probe_measured']))),
        (T.DETUNING, v3('detuning', d['detuning_estimate_hz'], d['half_bandwidth_estimate_hz'])),
        (T.FORWARD, v3('forward', *c(d['forward_measured']))),
        (T.REFLECTED, v3('reflected', *c(d['reflected_measured']))),
        (T.DETUNING_PARTS, v3('detuning_parts', d['lorentz_hz'], d['microphonics_hz'],
                              d['piezo_hz'])),
        (T.TRUTH_PROBE, v3('truth_probe', *c(d['probe']))),
        (T.TRUTH_FORWARD, v3('truth_forward', *c(d['forward']))),
        (T.DRIVE, v3('drive', *c(d['drive']))),
    ]
    with BagWriter(path, metadata={'scenario': 'x', 'engine': 'inprocess'}) as w:
        qos = qos_profile_yaml(depth=T.QOS_DEPTH)
        for topic in [t for t, _ in per_step] + [T.PIEZO, T.CLOCK]:
            w.add_topic(topic, T.TYPES[topic], qos)
        add_status_topic(w)
        w.write(T.STATUS, encode_string(T.STATUS_RUNNING), 0)
        piezo = v3('piezo', d['piezo_v'])
        for k in range(len(ser)):
            t = k * dt
            for topic, enc in per_step:
                w.write(topic, enc(k, t), t)
            if k % DIV == 0:
                w.write(T.PIEZO, piezo(k, t), t)
            if k % CLOCK_EVERY == 0:
                w.write(T.CLOCK, encode_clock(t // 10 ** 9, t % 10 ** 9), t)
        w.write(T.STATUS, encode_string(T.finished_text('completed', '')), (len(ser) - 1) * dt)


def _messages(bag: Path):
    """(topic, log time, publish time, bytes) of every message, in file order (mcap)."""
    (mcap_file,) = bag.glob('*.mcap')
    with open(mcap_file, 'rb') as f:
        return [(ch.topic, m.log_time, m.publish_time, bytes(m.data))
                for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.slow
def test_the_run_recording_keeps_every_message_whatever_its_chunks(tmp_path):
    ser = _series(20_000)
    _sink(tmp_path / 'run' / 'bag', ser, chunk_size=RUN_CHUNK_SIZE, direct_io=True)
    _sink(tmp_path / 'node' / 'bag', ser, chunk_size=DEFAULT_CHUNK_SIZE)
    _sink(tmp_path / 'small' / 'bag', ser, chunk_size=4096, direct_io=True)
    _per_message(tmp_path / 'ref' / 'bag', ser)
    ref = _messages(tmp_path / 'ref' / 'bag')
    assert len(ref) == 20_000 * 8 + 20_000 // DIV + 1 + 20_000 // CLOCK_EVERY + 2
    for name in ('run', 'node', 'small'):
        got = _messages(tmp_path / name / 'bag')
        # the status topic is registered after the table topics in both; the order of the
        # messages in the file is the order they were written
        assert got == ref, name


@pytest.mark.slow
def test_rosbags_reads_the_run_recording(tmp_path):
    ser = _series(3_000, seed=5)
    bag = tmp_path / 'run' / 'bag'
    _sink(bag, ser, chunk_size=RUN_CHUNK_SIZE, direct_io=True)
    store = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, list] = {}
    with AnyReader([bag], default_typestore=store) as r:
        for con, t, raw in r.messages():
            got.setdefault(con.topic, []).append((t, r.deserialize(raw, con.msgtype)))
    probe = got[T.PROBE]
    assert [t for t, _ in probe] == [k * 10_000 for k in range(3_000)]
    assert np.array_equal([m.vector.x for _, m in probe], ser.probe_measured.real,
                          equal_nan=True)
    truth = got[T.TRUTH_FORWARD]
    assert np.array_equal([m.vector.y for _, m in truth], ser.forward.imag)
    assert [m.header.stamp.nanosec for _, m in truth[:3]] == [0, 10_000, 20_000]
    assert [m.vector.x for _, m in got[T.PIEZO]] == list(ser.piezo_v[::DIV])
    assert got[T.STATUS][-1][1].data == T.finished_text('completed', '')


def _writes(rng, total: int):
    """Buffers of random sizes (a few of exactly a stage buffer and more) adding up to total."""
    out, left = [], total
    while left:
        n = int(min(left, rng.choice([1, 31, 4095, 4096, 70_000, directio.STAGE_BYTES,
                                      directio.STAGE_BYTES + 17])))
        out.append(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        left -= n
    return out


@pytest.mark.parametrize('refused', [False, True])
def test_the_direct_file_holds_the_bytes_of_ordinary_writes(tmp_path, monkeypatch, refused):
    rng = np.random.default_rng(3)
    parts = _writes(rng, 3 * directio.STAGE_BYTES + 12_345)
    f = directio.open_direct(tmp_path / 'd.bin')
    if f is None:
        pytest.skip('no O_DIRECT on this file system')
    if refused:                             # the file system refuses O_DIRECT at the write
        real = os.pwrite

        def pwrite(fd, data, offset):
            if fd == f._dfd:
                raise OSError(errno.EINVAL, 'Invalid argument')
            return real(fd, data, offset)
        monkeypatch.setattr(directio.os, 'pwrite', pwrite)
    expected = b''.join(parts)
    done = 0
    for i, p in enumerate(parts):
        (f.write if i % 2 else f.writev)(p if i % 2 else (p[:5], p[5:]))
        done += len(p)
        assert f.tell() == done
        if i == 3:
            f.flush()           # what a killed process would leave: every byte so far
            assert (tmp_path / 'd.bin').read_bytes() == expected[:done]
    f.close()
    assert f.direct is not refused
    assert (tmp_path / 'd.bin').read_bytes() == expected


def test_the_direct_file_raises_the_error_of_its_thread(tmp_path, monkeypatch):
    f = directio.open_direct(tmp_path / 'e.bin')
    if f is None:
        pytest.skip('no O_DIRECT on this file system')

    def full(fd, data, offset):
        raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(directio.os, 'pwrite', full)
    with pytest.raises(OSError, match='No space'):
        for _ in range(4):
            f.write(bytes(directio.STAGE_BYTES))
        f.flush()
    with pytest.raises(OSError, match='No space'):
        f.close()

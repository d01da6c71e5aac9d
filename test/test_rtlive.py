"""The live view written by the real-time block's compiled call (virtual_cavity.sim.rtlive)
against the Python live view (ros/realtime_loop.LiveView): the same messages, byte for byte,
at the same steps, in the same order, queued for the same publishers."""
import numpy as np
import pytest

pytest.importorskip('rclpy')
pytestmark = pytest.mark.ros

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.ros.realtime_loop import (LIVE_VECTOR_SOURCES, MONITOR_SOURCES,  # noqa: E402
                                             LiveView)
from virtual_cavity.ros.rt_publish import (C_CTL, C_DATA, C_HDR, C_PUB, C_SLOTS, DROPPED,  # noqa: E402
                                           HEAD, SLOT_BYTES, queue_only)
from virtual_cavity.sim.config import load_scenario  # noqa: E402
from virtual_cavity.sim.realtime import HeldPiezoLoop  # noqa: E402
from virtual_cavity.sim.rtblock import BlockCall  # noqa: E402
from virtual_cavity.sim.rtlive import LiveTable, live_view  # noqa: E402
from virtual_cavity.sim.series import Series  # noqa: E402
from virtual_cavity.wire.cdr import (Vector3StampedCodec, clock_layout,  # noqa: E402
                                     encode_float64_array, vector3_stamped_layout)

TS_NS = 10_000
PUBS = ('probe', 'forward', 'reflected', 'parts', 'clock', 'monitor')


class _Queue:
    """The publishing queue's arrays and a C sender's table per publisher (no thread)."""

    def __init__(self, slots=256):
        self.hdr = np.zeros((slots, 2), np.int64)
        self.data = np.zeros((slots, SLOT_BYTES), np.uint8)
        self.ctl = np.zeros(8, np.int64)
        self.tables = []
        for i in range(len(PUBS)):
            t = np.zeros(8, np.int64)
            t[C_HDR], t[C_DATA], t[C_CTL] = self.hdr.ctypes.data, self.data.ctypes.data, \
                self.ctl.ctypes.data
            t[C_SLOTS], t[C_PUB] = slots, i
            self.tables.append(t)

    def messages(self):
        return [(PUBS[self.hdr[i, 0]], self.data[i, :self.hdr[i, 1]].tobytes())
                for i in range(self.ctl[HEAD])]


def _series(n):
    sc = load_scenario(5)
    loop = HeldPiezoLoop(sc, n)
    ser = Series.empty(n, sc.plant.ts_s)
    call = BlockCall(loop, ser)
    for k in range(0, n, 10):
        call(k, 10, 0.003 * (k // 50))
    return ser


def _tables(q, ser, clock_every, mon, phase):
    d = ser.data
    fids = [T.FRAME_IDS[t] for t in (T.PROBE, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS)]
    assert [T.CAVITY_SAMPLE_TOPICS[i] for i, _f in LIVE_VECTOR_SOURCES] == [
        T.PROBE, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS]
    srcs = [fl for _i, fl in LIVE_VECTOR_SOURCES]
    monitors = []
    for i, (fid, fl) in enumerate(zip(fids, srcs)):
        lay = vector3_stamped_layout(fid)
        monitors.append((q.tables[i].ctypes.data, lay.template, lay.sec_offset,
                         lay.nanosec_offset,
                         [(lay.field_offsets[f], d[nm], part) for f, (nm, part) in enumerate(fl)]))
    tmpl = encode_float64_array((0.0,) * len(MONITOR_SOURCES))
    m0 = len(tmpl) - 8 * len(MONITOR_SOURCES)
    monitors.append((q.tables[5].ctypes.data, tmpl, -1, -1,
                     [(m0 + 8 * f, None if nm is None else d[nm], part)
                      for f, (nm, part) in enumerate(MONITOR_SOURCES)]))
    clock = (q.tables[4].ctypes.data, clock_layout(), clock_every) if clock_every else None
    table = LiveTable(queue_only.address, TS_NS, clock, monitors, mon, phase)
    got = []

    def send(name):
        return lambda b: got.append((name, bytes(b)))
    py = LiveView(send('clock'), tuple((send(nm), Vector3StampedCodec(fid).encode)
                                        for nm, fid in zip(PUBS[:4], fids)),
                  clock_every, mon, TS_NS, monitor=send('monitor'), phase=phase)
    return table, py, got


@pytest.mark.parametrize('clock_every,mon,phase', [(100, 100, 0), (100, 100, 30), (0, 50, 10),
                                                   (70, 0, 0)])
def test_the_compiled_live_view_queues_the_python_live_views_bytes(clock_every, mon, phase):
    n = 1500
    ser = _series(n)
    q = _Queue()
    table, py, got = _tables(q, ser, clock_every, mon, phase)
    rng = np.random.default_rng(4)
    k = 0
    while k < n:                             # blocks of 10 steps, and catch-up blocks of 20-40
        m = min(10 * int(rng.choice([1, 1, 1, 2, 4])), n - k)
        assert live_view(table.lv, k, m) == 0
        py.publish(k, k + m, ser.data)
        k += m
    assert q.messages() == got and len(got) > 20
    assert len({b for _n, b in got}) == len(got)       # stamps / values differ: real checks


def test_a_full_queue_counts_what_it_drops():
    ser = _series(400)
    q = _Queue(slots=4)
    table, _py, _got = _tables(q, ser, 0, 100, 0)
    lost = sum(live_view(table.lv, k, 10) for k in range(0, 400, 10))
    assert q.ctl[HEAD] == 4 and lost == 4 * 5 - 4 and q.ctl[DROPPED] == lost

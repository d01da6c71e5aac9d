"""The cryomodule's real-time loop (ros/rt_blocks.BlockLoop) with the cavities' real
blocks (one compiled call over all of them) and stand-ins for their ROS 2 parts: each cavity's
series equals its own block calls under the answers applied to it, the samples and the live
views noted and sent when due (the monitors staggered), a plant that stops ending the others
after the block, 'interrupted' naming it."""
import time
import types

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytestmark = pytest.mark.ros

from virtual_cavity.model.stepcore import HEALTHY  # noqa: E402
from virtual_cavity.ros.rt_blocks import BlockLoop  # noqa: E402
from virtual_cavity.ros.realtime_loop import LiveView, Outcome  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.realtime import HeldPiezoLoop, Pacing  # noqa: E402
from virtual_cavity.sim.rtblock import BlockCall  # noqa: E402
from virtual_cavity.sim.series import Series  # noqa: E402

BLOCK, DIV, MON = 10, 100, 100


class _Tuner:
    """A tuner link whose answers come at scripted steps: ``script[k] = v`` is taken at the
    block from step k; the samples noted are kept."""

    def __init__(self, script):
        self.script, self.hold, self.block = dict(script), 0.0, 0
        self.noted, self.applied = [], []

    def take_and_apply(self, k, now):
        if k not in self.script:
            return False
        self.hold = self.script[k]
        self.applied.append(k)
        return True

    def check_timeout(self, k, now):
        pass

    def publish_samples(self, k, k_end, det, hbw):
        self.noted += list(range(k + (-k) % DIV, k_end, DIV))

    def flush_bag(self):
        pass


class _Pacing(Pacing):
    """The module's pace without the wall clock: every block at once, one block a call (the
    monitors' samples are then those of the blocks of ``BLOCK`` steps)."""

    def wait_for(self, k):
        return time.monotonic()

    def steps_due(self, k, now):
        return BLOCK


def _run(i, sc, n, script, pacing, sent):
    loop = HeldPiezoLoop(sc, n)
    ser = Series.empty(n, sc.plant.ts_s)

    def send(tag):
        return lambda msg: sent.append((i, tag, msg))
    live = LiveView(send('clock'), tuple((send(t), lambda *a: a) for t in 'pfrd'), 0, MON,
                    10_000, phase=i * BLOCK)
    services = types.SimpleNamespace(poller=types.SimpleNamespace(t_next=float('inf')))
    cav = types.SimpleNamespace(services=services, rf_live=None,
                                node=types.SimpleNamespace(get_namespace=lambda: f'/cm1/cav{i}'))
    run = types.SimpleNamespace(
        cav=cav, block_call=BlockCall(loop, ser), has_tuner=True, tuner=_Tuner(script), div=DIV,
        pacing=pacing, feed=None, live=live, sender=types.SimpleNamespace(flush=lambda: None),
        ser=ser, detuning_hz=ser.detuning_estimate_hz, half_bw_hz=ser.half_bandwidth_estimate_hz,
        n=n, ts=sc.plant.ts_s, signals=[], cost=[0.0] * 4, k=0, blocks=0, plant_loop=loop)
    run.plant_stopped = lambda out, code, k: setattr(out, 'status', 'unstable') or setattr(
        out, 'stopped_at_s', (k - 1) * run.ts)
    return run


def _module(n, scripts):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': len(scripts)})
    scs = CM.cavity_scenarios(cms)
    pacing = _Pacing(scs[0].plant.ts_s, -(-n // BLOCK), BLOCK)
    pacing.start()
    sent = []
    runs = [_run(i, sc, n, s, pacing, sent) for i, (sc, s) in enumerate(zip(scs, scripts))]
    return scs, runs, sent


def test_each_cavity_runs_its_own_blocks_under_its_answers_and_sends_its_staggered_view():
    n = 1200
    scripts = [{200: 0.5, 700: -0.3}, {300: 1.0}, {}]
    scs, runs, sent = _module(n, scripts)
    outs = [Outcome() for _ in runs]
    BlockLoop(runs, compiled_io=False).loop(outs)
    assert all(o.status == 'completed' for o in outs) and [r.k for r in runs] == [n] * 3
    for i, (sc, r) in enumerate(zip(scs, runs)):
        own = HeldPiezoLoop(sc, n)
        ser = Series.empty(n, sc.plant.ts_s)
        call, hold = BlockCall(own, ser), 0.0
        for k in range(0, n, BLOCK):           # the answer taken at k acts from that block
            hold = scripts[i].get(k, hold)
            assert call(k, BLOCK, hold) == (BLOCK, HEALTHY)
        assert ser.equal(r.ser), f'cavity {i}'
        assert r.tuner.applied == sorted(scripts[i]) and r.tuner.noted == list(range(0, n, DIV))
        # the monitor of cavity i: the steps j with (j + 1 + 10 i) % 100 == 0
        mon = [m[1] // 10_000 for c, tag, m in sent if c == i and tag == 'p']   # (sec 0, nsec)
        want = [j for j in range(n) if (j + 1 + BLOCK * i) % MON == 0]
        assert mon == want and len(want) == len([m for c, t, m in sent if c == i and t == 'd'])
    assert not np.array_equal(runs[0].ser.piezo_v, runs[2].ser.piezo_v)


def test_a_plant_that_stops_ends_the_others_after_the_block():
    n = 1000
    scs, runs, _sent = _module(n, [{}, {300: float('nan')}, {}])
    outs = [Outcome() for _ in runs]
    BlockLoop(runs, compiled_io=False).loop(outs)
    assert outs[1].status == 'unstable' and 300 < runs[1].k < n
    last = runs[0].k
    assert 300 < last < n and runs[2].k == last and last % BLOCK == 0   # ended after that block
    for i in (0, 2):
        assert outs[i].status == 'interrupted'
        assert 'cavity 1 (/cm1/cav1) stopped: unstable' in outs[i].reason
        assert abs(outs[i].stopped_at_s - (last - 1) * runs[i].ts) < 1e-15

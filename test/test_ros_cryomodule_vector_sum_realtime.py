"""The vector_sum topology in real time with real processes: the cryomodule node running every
cavity's plant and the one vector-sum RF loop in one loop at wall-clock pace, a tuner_node per
cavity in its namespace /cm1/cav<i> over ROS 2 (docs/cryomodule.md "The vector sum in real
time").

The module's own ROS_DOMAIN_ID (131), discovery on LOCALHOST, every wait bounded
(run_timeout_s), every process stopped by pid and checked gone.
"""
import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep.protocol import n_steps  # noqa: E402
from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.realtime import replay_realtime  # noqa: E402
from virtual_cavity.sim.rtvsum_replay import replay_cavity, replay_vector_sum  # noqa: E402
from virtual_cavity.storage.bag import BagError  # noqa: E402

import ros_helpers as H  # noqa: E402

DURATION_S = 1.0
#: the real-time module's vector_sum settings (docs/cryomodule.md "The vector sum in real time")
VECTOR_SUM_RT = {'cryomodule.n_cavities': 2, **CM.VECTOR_SUM_REALTIME_SETTINGS}
#: the vector sum's amplitude from this time on [s] (after the 0.1 s ramp and its settling) ...
SETTLED_S = 0.3
#: ... within this of its set point [1] (in-process, 8 cavities: 1.8e-5 at most)
VS_TOLERANCE = 1e-3


@pytest.mark.parametrize('controllers,processes', [
    ('per_cavity', ['cav0_tuner_node', 'cav1_tuner_node', 'cryomodule']),
    ('one_node', ['controllers', 'cryomodule'])])
def test_two_cavities_vector_sum_in_real_time_the_sum_held_every_tuner_answering_bags_replay(
        tmp_path, controllers, processes):
    cms = CM.load_cryomodule('cryomodule_realtime', VECTOR_SUM_RT)
    pids = {}
    try:
        res = run_cryomodule_distributed(cms, DURATION_S, tmp_path, domain_id=131,
                                         env=H.env(131), run_timeout_s=120.0,
                                         on_started=pids.update, real_time=True, record=True,
                                         controllers=controllers)
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'
    # the processes: the cryomodule node and the tuners (a process each, or one serving both;
    # the one RF loop inside the cryomodule node, no llrf_node)
    assert sorted(pids) == processes
    assert res.status in ('completed', 'degraded'), res.reason
    n = n_steps(DURATION_S, cms.base.plant.ts_s)
    div = cms.base.tuner.rate_divider
    for i, r in enumerate(res.cavities):
        rt = r.lockstep['real_time']
        assert len(r.series) == n
        assert 0.95 < rt['real_time_factor'] < 1.05, rt['real_time_factor']
        ans = rt['answers']
        assert ans['published'] == -(-n // div)
        assert ans['applied'] > 0.9 * ans['published'], (i, ans)
        assert np.count_nonzero(r.series.piezo_v) > 0
    vs = res.vector_sum
    assert len(vs['probe_measured']) == n and np.all(np.isfinite(vs['drive']))
    # the sum is the calibrated sum of the cavities' measured probes (their own series), each
    # cavity driven by the one drive through its split (the amplifier of this file is ideal)
    cal, split = CM.calibration(cms), np.exp(1j * CM.split_phases_rad(cms.cm))
    again = sum(c * r.series.probe_measured for c, r in zip(cal, res.cavities))
    np.testing.assert_allclose(vs['probe_measured'], again, rtol=1e-12, atol=1e-6)
    for s, r in zip(split, res.cavities):
        np.testing.assert_allclose(r.series.drive, s * vs['drive'], rtol=1e-12, atol=0)
    # held near its set point after the ramp, though the cavities are not one by one
    k0 = int(SETTLED_S / cms.base.plant.ts_s)
    amp = np.abs(vs['probe_measured'][k0:]) / cms.base.llrf.setpoint_v
    assert np.max(np.abs(amp - 1.0)) < VS_TOLERANCE, np.max(np.abs(amp - 1.0))
    cav_amp = [np.mean(np.abs(r.series.probe[k0:])) / cms.base.llrf.setpoint_v
               for r in res.cavities]
    assert max(abs(a - 1.0) for a in cav_amp) > 10 * VS_TOLERANCE, cav_amp
    # each cavity's bag (a single cavity's real-time recording) replays with the whole module:
    # every cavity's series bit for bit from the schedules of applied answers
    bags = [tmp_path / 'bag' / f'cav{i}' for i in range(cms.n)]
    for i, (ser, rec, differ) in enumerate(replay_vector_sum(bags)):
        assert differ == [] and len(ser) == n, (i, differ)
        assert np.array_equal(ser.probe, res.cavities[i].series.probe)
    ser, _rec, differ = replay_cavity(bags[1])               # vcav replay bag/cav1
    assert differ == [] and np.array_equal(ser.detuning_hz, res.cavities[1].series.detuning_hz)
    with pytest.raises(BagError, match='a cavity of a vector_sum module'):
        replay_realtime(bags[1])                             # not as a cavity of its own
    assert not (tmp_path / 'bag' / 'vector_sum').exists()

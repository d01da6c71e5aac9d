"""The cryomodule in real time with real processes: the cryomodule node running every cavity's
plant and RF loop in one loop at wall-clock pace, a tuner_node per cavity in its namespace
/cm1/cav<i> over ROS 2 (docs/cryomodule.md "In real time").

The module's own ROS_DOMAIN_ID (184), discovery on LOCALHOST, every wait bounded
(run_timeout_s), every process stopped by pid and checked gone.
"""
import json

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
from virtual_cavity.storage.bag import bag_info  # noqa: E402

import ros_helpers as H  # noqa: E402

DOMAIN = 184
DURATION_S = 1.0


def test_two_cavities_in_real_time_every_tuner_answers_and_each_bag_replays_its_cavity(tmp_path):
    cms = CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': 2})
    pids = {}
    try:
        res = run_cryomodule_distributed(cms, DURATION_S, tmp_path, domain_id=DOMAIN,
                                         env=H.env(DOMAIN), run_timeout_s=180.0,
                                         on_started=pids.update, real_time=True, record=True)
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'
    # the processes: the cryomodule node and one tuner per cavity (the RF loops are inside)
    assert sorted(pids) == ['cav0_tuner_node', 'cav1_tuner_node', 'cryomodule']
    n = n_steps(DURATION_S, cms.base.plant.ts_s)
    div = cms.base.tuner.rate_divider
    assert div == 100                                   # the tuners at 1 kHz
    assert res.status in ('completed', 'degraded'), res.reason
    for i, r in enumerate(res.cavities):
        rt = r.lockstep['real_time']
        assert len(r.series) == n
        ans = rt['answers']
        # every sample went out, on the cavity's own topic, and its tuner answered
        assert ans['published'] == -(-n // div)
        assert ans['applied'] > 0, (i, ans)
        assert ans['applied'] + ans['stale'] + rt['missing'] == ans['published']
        # the answers reached the plant: the piezo command held is the last applied answer
        assert np.count_nonzero(r.series.piezo_v) > 0
        assert 0.95 < rt['real_time_factor'] < 1.05, rt['real_time_factor']
        assert rt['tuner_samples'].startswith("from the block's compiled call"), rt
        assert 'answers taken by a compiled call' in rt['tuner_samples'], rt
        summary = json.loads((tmp_path / 'distributed' / f'cav{i}' / 'cavity_run.json')
                             .read_text())
        assert summary['engine_mode'] == 'real-time'
    # the shared disturbance reached each plant at its weight: the true detuning less its
    # parts (Lorentz, microphonics, piezo) is the static offset, offset0 + w_i x shared[k]
    assert np.std(res.shared_hz) > 0.1
    for i, r in enumerate(res.cavities):
        s = r.series
        static = s.detuning_hz - s.lorentz_hz - s.microphonics_hz - s.piezo_hz
        np.testing.assert_allclose(static - static[0], res.weights[i] * res.shared_hz[:n],
                                   rtol=0, atol=1e-8)
    # each cavity's bag: a single cavity's real-time recording (its answers and applications
    # under the names outside its namespace) that replays the cavity bit for bit, its shared
    # disturbance re-formed from the module file in its provenance
    for i, r in enumerate(res.cavities):
        bag = tmp_path / 'bag' / f'cav{i}'
        topics = bag_info(bag)['topics']
        assert topics['/cavity/piezo_applied']['count'] == r.lockstep['real_time']['answers'][
            'applied']
        ser, rec, differ = replay_realtime(bag)
        assert differ == [] and len(ser) == n, (i, differ)
        assert np.array_equal(ser.detuning_hz, r.series.detuning_hz)

"""Replayed microphonics in a cryomodule over ROS 2 with real processes: a recording as the
shared disturbance and each cavity's own recording, the cryomodule node giving every cavity the
injection of the in-process engine, so that the lockstep is bit-identical to it; each cavity's
bag reads back with the replayed shared part in its true detuning.  And the same replay in
real time (the shared disturbance in each plant at its weight, a cavity's own recording as its
microphonics).

The module's own ROS_DOMAIN_IDs (31: lockstep, 32: real time, 33: the vector-sum lockstep),
discovery on LOCALHOST, every wait bounded (run_timeout_s), every process stopped by pid and
checked gone.
"""
import numpy as np
import pytest
from scipy.signal import lfilter

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep.protocol import n_steps  # noqa: E402
from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_engine import run_cryomodule  # noqa: E402
from virtual_cavity.sim.recording import series_from_bag, write_trace_bag  # noqa: E402
from virtual_cavity.storage.bag import BagError  # noqa: E402

import ros_helpers as H  # noqa: E402

TS = 1e-5


def _trace(n: int, seed: int, hz: float = 15.0, rms: float = 2.0) -> np.ndarray:
    """White noise through a resonance at ``hz`` (Q 20), ``rms`` [Hz]."""
    r = np.exp(-np.pi * hz / 20.0 * TS)
    x = lfilter([1.0], [1.0, -2.0 * r * np.cos(2 * np.pi * hz * TS), r * r],
                np.random.default_rng(seed).normal(size=n))
    return rms * x / np.std(x)


def _run(cms, duration, out, domain, **kw):
    pids = {}
    try:
        return run_cryomodule_distributed(cms, duration, out, domain_id=domain,
                                          env=H.env(domain), run_timeout_s=180.0,
                                          on_started=pids.update, **kw), pids
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'


def test_three_cavities_replaying_recordings_bit_identical_to_inprocess(tmp_path):
    shared = _trace(1500, 1)
    own = _trace(1500, 2, hz=40.0, rms=1.0)
    sp = str(write_trace_bag(tmp_path / 'shared', shared, TS))
    op = str(write_trace_bag(tmp_path / 'own', own, TS))
    cms = CM.load_cryomodule('cryomodule', {
        'cryomodule.n_cavities': 3, 'cryomodule.shared_source': 'bag',
        'cryomodule.shared_bag_path': sp, 'cryomodule.microphonics_bag_paths': ['', op, op]})
    res, _pids = _run(cms, 0.01, tmp_path / 'run', domain=31, record=True)
    ref = run_cryomodule(cms, 0.01)
    assert res.status == ref.status == 'completed'
    assert np.array_equal(res.shared_hz, ref.shared_hz)
    assert np.array_equal(res.shared_hz[1:], shared[1:1000])
    for c in range(3):
        a, b = res.cavities[c].series, ref.cavities[c].series
        assert len(a) == len(b) == 1000
        assert [f for f in b.data if not np.array_equal(a.data[f], b.data[f])] == [], c
    assert np.array_equal(res.cavities[1].series.microphonics_hz, own[:1000])
    # cavity 0 keeps its seeded model: not the recording
    assert not np.array_equal(res.cavities[0].series.microphonics_hz, own[:1000])
    # each cavity's bag: its true detuning formed with w_i x the replayed recording
    for c in range(3):
        back = series_from_bag(tmp_path / 'run' / 'bag' / f'cav{c}')
        assert np.array_equal(back.detuning_hz, ref.cavities[c].series.detuning_hz), c
    # the bag names the shared recording, it does not hold it: moved, the bag is refused
    (tmp_path / 'shared').rename(tmp_path / 'moved')
    with pytest.raises(BagError, match=f'shared_bag_path: no such bag: {sp}'):
        series_from_bag(tmp_path / 'run' / 'bag' / 'cav0')


def test_the_vector_sum_topology_replaying_recordings_bit_identical_to_inprocess(tmp_path):
    """One LLRF loop on the vector sum (its lane in the cryomodule node; the settings that
    complete, test_ros_cryomodule_vector_sum's): the recordings enter the cavities' plants as
    in per_cavity, the vector sum and its drive the in-process bits."""
    shared, own = _trace(1500, 5), _trace(1500, 6, hz=40.0, rms=1.0)
    sp = str(write_trace_bag(tmp_path / 'shared', shared, TS))
    op = str(write_trace_bag(tmp_path / 'own', own, TS))
    cms = CM.load_cryomodule('cryomodule', {
        'cryomodule.n_cavities': 3, 'cryomodule.topology': 'vector_sum',
        'cryomodule.shared_source': 'bag', 'cryomodule.shared_bag_path': sp,
        'cryomodule.microphonics_bag_paths': ['', op, ''], 'electrical.ql': 4.6e6,
        'electrical.pretune_field_v': 0.0, 'tuner_node.enable_s': 0.0,
        'tuner_node.feedforward': 'none'})
    res, _pids = _run(cms, 0.01, tmp_path / 'run', domain=33)
    ref = run_cryomodule(cms, 0.01)
    assert res.status == ref.status == 'completed'
    assert np.array_equal(res.cavities[1].series.microphonics_hz, own[:1000])
    for c in range(3):
        a, b = res.cavities[c].series, ref.cavities[c].series
        assert [f for f in b.data if not np.array_equal(a.data[f], b.data[f])] == [], c
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(res.vector_sum[key], ref.vector_sum[key]), key


def test_two_cavities_in_real_time_with_a_replayed_shared_disturbance(tmp_path):
    duration = 0.3
    cms = CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': 2})
    n = n_steps(duration, cms.base.plant.ts_s)
    shared, own = _trace(n, 3), _trace(n, 4, hz=40.0, rms=1.0)
    sp = str(write_trace_bag(tmp_path / 'shared', shared, TS))
    op = str(write_trace_bag(tmp_path / 'own', own, TS))
    cms = CM.load_cryomodule('cryomodule_realtime', {
        'cryomodule.n_cavities': 2, 'cryomodule.shared_source': 'bag',
        'cryomodule.shared_bag_path': sp, 'cryomodule.microphonics_bag_paths': ['', op]})
    res, pids = _run(cms, duration, tmp_path / 'run', domain=32, real_time=True)
    assert sorted(pids) == ['cav0_tuner_node', 'cav1_tuner_node', 'cryomodule']
    assert res.status in ('completed', 'degraded'), res.reason
    assert np.array_equal(res.shared_hz[1:], shared[1:n])
    # cavity 1's own microphonics is its recording, cavity 0's its model
    assert np.array_equal(res.cavities[1].series.microphonics_hz, own)
    assert not np.array_equal(res.cavities[0].series.microphonics_hz, own)
    # the plant's static offset followed the recording at each cavity's weight
    for i, r in enumerate(res.cavities):
        s = r.series
        assert len(s) == n
        static = s.detuning_hz - s.lorentz_hz - s.microphonics_hz - s.piezo_hz
        np.testing.assert_allclose(static - static[0], res.weights[i] * res.shared_hz[:n],
                                   rtol=0, atol=1e-8)

"""The vector_sum topology over ROS 2 with real processes: the cryomodule node (the one time
master, with the vector-sum lane), one ordinary llrf_node in /cm1/vector_sum fed the vector sum
as its probe, a tuner_node per cavity in /cm1/cav<i>, in lockstep, against the in-process
cryomodule of the same vector_sum file.

The module's own ROS_DOMAIN_ID (193), discovery on LOCALHOST, every wait bounded
(run_timeout_s, subprocess timeouts), every process stopped by pid and checked gone.
"""
import sys

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_engine import run_cryomodule  # noqa: E402

import ros_helpers as H  # noqa: E402

DOMAIN = 193
#: the vector_sum settings that complete in-process (docs/cryomodule.md "Two topologies": the
#: European XFEL's QL, the beam scenario's start-up)
VECTOR_SUM = CM.VECTOR_SUM_SETTINGS
#: a real amplifier for the module (plant.yaml's SSA: 1 MHz, 3.8 kW, one sample of latency),
#: so that the one amplifier's state and FIFO are exercised (the file's is ideal)
AMPLIFIER = {'amplifier.bandwidth_hz': 1.0e6, 'amplifier.saturation_power_w': 3800.0,
             'amplifier.latency_samples': 1}


def _run(cms, duration, out, **kw):
    pids = {}
    try:
        return run_cryomodule_distributed(cms, duration, out, domain_id=DOMAIN,
                                          env=H.env(DOMAIN), run_timeout_s=180.0,
                                          on_started=pids.update, **kw), pids
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'


def test_three_cavities_vector_sum_bit_identical_to_inprocess(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3, **VECTOR_SUM, **AMPLIFIER,
                                            'cryomodule.drive_split_phase_deg': [0, 10, -20]})
    res, pids = _run(cms, 0.01, tmp_path)
    ref = run_cryomodule(cms, duration_s=0.01)
    assert res.engine == 'distributed' and res.status == ref.status == 'completed'
    for c in range(3):
        a, b = res.cavities[c].series, ref.cavities[c].series
        assert len(a) == len(b) == 1000
        assert [f for f in b.data if not np.array_equal(a.data[f], b.data[f])] == [], \
            f'cavity {c}: fields differ'
        assert res.cavities[c].lockstep['rejected_examples'] == []
    for key in ('t_s', 'probe', 'probe_measured', 'drive', 'calibration'):
        assert np.array_equal(res.vector_sum[key], ref.vector_sum[key]), key
    assert np.all(np.isfinite(res.vector_sum['drive']))
    # the one amplifier is not a wire (its latency and low pass)
    assert not np.allclose(res.cavities[0].series.drive, res.vector_sum['drive'], rtol=1e-3)
    # one loop drives them all: each cavity's drive is the split of one amplified drive (the
    # split phases 0, 10, -20 deg), and the cavities differ (their QL, offsets, seeds)
    d = res.cavities
    assert np.allclose(d[1].series.drive, d[0].series.drive * np.exp(1j * np.radians(10)),
                       rtol=1e-12, atol=0.0)
    assert not np.array_equal(d[0].series.probe, d[1].series.probe)
    assert np.array_equal(res.shared_hz, ref.shared_hz) and np.any(res.shared_hz)
    # one LLRF node, in the vector-sum namespace, fed the vector sum; a tuner per cavity
    assert sorted(pids) == sorted(['cryomodule', 'vector_sum_llrf_node']
                                  + [f'cav{i}_tuner_node' for i in range(3)])
    logs = tmp_path / 'distributed' / 'logs'
    assert '/cm1/vector_sum/cavity/probe -> /cm1/vector_sum/llrf/drive' in H.read(
        logs / 'vector_sum_llrf_node.log')
    text = H.read(logs / 'cryomodule_node.log')
    assert '[cm1.vector_sum.vector_sum_node]: completed: 1000/1000 steps of the vector sum' \
        in text, text


def test_vcav_run_cryomodule_vector_sum_distributed_writes_the_inprocess_series(tmp_path):
    """``vcav run cryomodule --engine distributed`` of the vector_sum topology (refused
    before): every array of series.npz equal to ``--engine inprocess``'s."""
    import subprocess
    sets = [x for k, v in {'cryomodule.n_cavities': 2, **VECTOR_SUM}.items()
            for x in ('--set', f'{k}={v}')]
    outs = {}
    for engine in ('inprocess', 'distributed'):
        out = tmp_path / engine
        cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule', '--engine',
               engine, '--no-bag', '--no-figures', '--quiet', '--duration', '0.005', *sets,
               '--out', str(out), '--domain', '193']
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=H.env(DOMAIN))
        assert p.returncode == 0, p.stdout + p.stderr
        outs[engine] = out
    a = np.load(outs['inprocess'] / 'series.npz')
    b = np.load(outs['distributed'] / 'series.npz')
    assert sorted(a.files) == sorted(b.files) and 'vector_sum_drive' in a.files
    assert [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)] == []
    assert np.all(np.isfinite(b['vector_sum_drive']))


def test_the_vector_sum_controller_swapped_for_a_node_of_your_own(tmp_path):
    """``external=[(-1, 'llrf')]``: the vector-sum controller is the external example (coded to
    the single-cavity contract, absolute names), put into /cm1/vector_sum by
    topics.namespace_arguments; it drives every cavity through the one amplifier and the split."""
    from virtual_cavity.sim.cryomodule_lockstep import vector_sum_namespace
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, **VECTOR_SUM})
    log = tmp_path / 'external.log'
    with H.external_llrf(vector_sum_namespace(), DOMAIN, log) as ext:
        res, pids = _run(cms, 0.01, tmp_path, external=[(-1, 'llrf')])
    assert ext.returncode == 0, H.read(log)
    assert 'vector_sum_llrf_node' not in pids
    ref = run_cryomodule(cms, duration_s=0.01)
    assert res.status == 'completed'
    # driven by the example's PI (its own drive), not by the scenario's ADRC
    assert not np.array_equal(res.vector_sum['drive'], ref.vector_sum['drive'])
    assert np.all(np.isfinite(res.vector_sum['drive']))
    # and the cavities by that drive through the one amplifier (ideal here) and the split (1)
    for c in range(2):
        assert np.array_equal(res.cavities[c].series.drive, res.vector_sum['drive'])


def test_a_cavity_file_with_its_own_llrf_is_refused_in_the_vector_sum_topology(tmp_path):
    """The cryomodule node refuses a vector_sum run whose cavity file names an LLRF controller
    of its own (its cavity would wait for an LLRF nobody starts), naming the file."""
    import subprocess
    import yaml
    from virtual_cavity.orchestration.cryomodule import plan_files
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, **VECTOR_SUM})
    plan_files(cms, tmp_path, '/cm1', reply_timeout_s=1.0, discovery_timeout_s=1.0)
    f = tmp_path / 'cav1.yaml'
    doc = yaml.safe_load(f.read_text())
    assert doc['/cm1/cav1/cavity_node']['ros__parameters']['controllers'] == ['tuner']
    doc['/cm1/cav1/cavity_node']['ros__parameters']['controllers'] = ['llrf', 'tuner']
    f.write_text(yaml.safe_dump(doc))
    cmd = [sys.executable, '-m', 'virtual_cavity.ros.cryomodule_node', '--ros-args', '-r',
           '__ns:=/cm1', '-p', f'cryomodule_file:={tmp_path / "params.yaml"}',
           '-p', f'cavity_files_dir:={tmp_path}']
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=H.env(DOMAIN))
    assert p.returncode == 2, p.stdout + p.stderr
    assert f"{f}: controllers include 'llrf'" in p.stderr, p.stderr

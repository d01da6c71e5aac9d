"""The cryomodule over ROS 2 with real processes: the cryomodule node (the one time master),
an llrf_node and a tuner_node per cavity in its namespace /cm1/cav<i>, in lockstep, against
the in-process cryomodule (per_cavity topology).

The module's own ROS_DOMAIN_ID (178), discovery on LOCALHOST, every wait bounded
(run_timeout_s, subprocess timeouts), every process stopped by pid and checked gone.
"""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.orchestration.cryomodule import (plan_files,  # noqa: E402
                                                    run_cryomodule_distributed)
from virtual_cavity.orchestration.orchestrate import (DistributedRunError,  # noqa: E402
                                                      leftover_processes)
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_engine import run_cryomodule  # noqa: E402

import ros_helpers as H  # noqa: E402

DOMAIN = 178


def _run(cms, duration, out, on_started=None, **kw):
    pids = {}

    def started(p):
        pids.update(p)
        if on_started is not None:
            on_started(p)
    try:
        return run_cryomodule_distributed(cms, duration, out, domain_id=DOMAIN,
                                          env=H.env(DOMAIN), run_timeout_s=180.0,
                                          on_started=started, **kw), pids
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'


def _equal(a, b) -> list:
    """The fields of series ``b`` that ``a`` does not hold bit for bit."""
    return [f for f in b.data if not np.array_equal(a.data[f], b.data[f])]


def test_three_cavities_bit_identical_to_inprocess(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3})
    res, pids = _run(cms, 0.01, tmp_path)
    ref = run_cryomodule(cms, 0.01)
    assert res.engine == 'distributed' and res.status == ref.status == 'completed'
    for c in range(3):
        a, b = res.cavities[c].series, ref.cavities[c].series
        assert len(a) == len(b) == 1000
        assert _equal(a, b) == [], f'cavity {c}: fields differ'
        assert res.cavities[c].lockstep['rejected_examples'] == []
    # the cavities differ from each other (their own QL, offsets, seeds): not one run thrice
    assert not np.array_equal(res.cavities[0].series.probe, res.cavities[1].series.probe)
    for key in ('probe', 'probe_measured', 't_s'):
        assert np.array_equal(res.vector_sum[key], ref.vector_sum[key]), key
    assert np.array_equal(res.shared_hz, ref.shared_hz) and np.any(res.shared_hz)
    assert np.array_equal(res.weights, ref.weights)
    # one time master, a controller of each role per cavity, each in its namespace
    assert sorted(pids) == sorted(['cryomodule'] + [f'cav{i}_{r}_node' for i in range(3)
                                                    for r in ('llrf', 'tuner')])
    logs = tmp_path / 'distributed' / 'logs'
    for i in range(3):
        ns = T.cavity_namespace(i)
        assert f'{ns}/cavity/probe -> {ns}/llrf/drive' in H.read(logs / f'cav{i}_llrf_node.log')
        assert (f'{ns}/cavity/detuning -> {ns}/tuner/piezo'
                in H.read(logs / f'cav{i}_tuner_node.log'))
        assert f'[cm1.cav{i}.cavity_node]: completed: 1000/1000 steps' in H.read(
            logs / 'cryomodule_node.log')


def test_one_controller_swapped_for_a_node_of_your_own(tmp_path):
    """Cavity 1's LLRF is the external example (coded to the single-cavity contract, absolute
    names), put into /cm1/cav1 by topics.namespace_arguments; cavity 0 stays bit-identical."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    log = tmp_path / 'external.log'
    with H.external_llrf(T.cavity_namespace(1), DOMAIN, log) as ext:
        res, pids = _run(cms, 0.01, tmp_path, external=[(1, 'llrf')])
    assert ext.returncode == 0, H.read(log)
    assert 'cav1_llrf_node' not in pids and 'cav0_llrf_node' in pids
    ref = run_cryomodule(cms, 0.01)
    assert res.status == 'completed'
    assert _equal(res.cavities[0].series, ref.cavities[0].series) == []
    # cavity 1 was driven by the example's PI, not by the scenario's ADRC
    assert not np.array_equal(res.cavities[1].series.drive, ref.cavities[1].series.drive)
    assert np.all(np.isfinite(res.cavities[1].series.drive))


def test_vcav_run_external_cav_llrf_waits_for_your_node(tmp_path):
    """The command line's swap: ``vcav run cryomodule --engine distributed --external
    cav1.llrf`` starts no LLRF for cavity 1 and runs with the external example in /cm1/cav1;
    metrics.json names it, and no process of the run is left."""
    log = tmp_path / 'external.log'
    out = tmp_path / 'run'
    with H.external_llrf(T.cavity_namespace(1), DOMAIN, log) as ext:
        r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule',
                            '--engine', 'distributed', '--no-bag', '--no-figures',
                            '--duration', '0.01', '--set', 'cryomodule.n_cavities=2',
                            '--external', 'cav1.llrf', '--domain', str(DOMAIN), '--out',
                            str(out)], env=H.env(DOMAIN), capture_output=True, text=True,
                           timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert ext.returncode == 0, H.read(log)
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['external'] == ['cav1.llrf'] and doc['status'] == 'completed'
    logs = out / 'distributed' / 'logs'
    assert (logs / 'cav0_llrf_node.log').is_file() and not (logs / 'cav1_llrf_node.log').exists()
    assert (logs / 'cav1_tuner_node.log').is_file()


def test_a_killed_controller_fails_its_cavity_and_ends_the_others(tmp_path):
    """Cavity 1's tuner killed during the run: its cavity node fails naming it (no answer
    within reply_timeout_s), cavity 0 ends 'interrupted' naming cavity 1, the run raises, and
    no process is left."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    log = tmp_path / 'distributed' / 'logs' / 'cryomodule_node.log'
    killed = []
    kill_when_running = H.kill_once_logged(log, '[cm1.cav1.cavity_node]: discovery done',
                                           'cav1_tuner_node', killed)
    t0 = time.monotonic()
    with pytest.raises(DistributedRunError) as ei:
        _run(cms, 0.5, tmp_path, reply_timeout_s=3.0, on_started=kill_when_running)
    assert killed and time.monotonic() - t0 < 120
    msg = str(ei.value)
    assert '/cm1/cav1/tuner_node' in msg and '/cm1/cav1/tuner/piezo' in msg, msg
    text = H.read(log)
    assert 'run stopped as interrupted' in text and 'the run stopped with cavity 1' in text
    assert '/cm1/cav0' not in msg.split('\n')[0]


def test_vcav_run_cryomodule_distributed_writes_the_inprocess_series(tmp_path):
    """``vcav run cryomodule --engine distributed`` and ``--engine inprocess`` (same options):
    every array of series.npz equal, metrics.json says which engine ran."""
    outs = {}
    for engine in ('inprocess', 'distributed'):
        out = tmp_path / engine
        cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule', '--engine', engine,
               '--no-bag', '--no-figures', '--quiet', '--duration', '0.005', '--set',
               'cryomodule.n_cavities=2', '--out', str(out), '--domain', '178']
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=H.env(DOMAIN))
        assert p.returncode == 0, p.stdout + p.stderr
        outs[engine] = out
    a = np.load(outs['inprocess'] / 'series.npz')
    b = np.load(outs['distributed'] / 'series.npz')
    assert sorted(a.files) == sorted(b.files) and 'probe' in a.files
    assert [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)] == []
    assert a['probe'].shape == (2, 500)
    doc = json.loads((outs['distributed'] / 'metrics.json').read_text())
    assert doc['engine'] == 'distributed' and doc['status'] == 'completed'


def test_cavity_files_of_another_cryomodule_are_refused(tmp_path):
    """The cryomodule node refuses cavity files written from another cryomodule (here another
    seed: other spreads), naming the file, before anything runs."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    plan_files(cms, tmp_path, '/cm1', reply_timeout_s=1.0, discovery_timeout_s=1.0)
    other = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, 'run.seed': 99})
    CM.write_params_file(other, tmp_path / 'params.yaml')
    cmd = [sys.executable, '-m', 'virtual_cavity.ros.cryomodule_node', '--ros-args', '-r',
           '__ns:=/cm1', '-p', f'cryomodule_file:={tmp_path / "params.yaml"}',
           '-p', f'cavity_files_dir:={tmp_path}']
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=H.env(DOMAIN))
    assert p.returncode == 2, p.stdout + p.stderr
    assert f'{tmp_path / "cav0.yaml"}: its plant is not that of its cavity' in p.stderr, p.stderr


def test_every_cavity_recorded_and_read_back_bit_for_bit(tmp_path):
    """record=True: each cavity node writes its cavity's bag (out/bag/cav<i>); the series read
    back from it equal the in-process cavity's, the true detuning with w_i x the shared
    disturbance formed from the cryomodule of its provenance."""
    from virtual_cavity.sim.recording import series_from_bag
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    res, _pids = _run(cms, 0.01, tmp_path, record=True)
    ref = run_cryomodule(cms, 0.01)
    for c in range(2):
        ser, want = series_from_bag(tmp_path / 'bag' / f'cav{c}'), ref.cavities[c].series
        # every field bit for bit; the time from the stamps (integer ns / 1e9, as in any bag:
        # k x 1e-5 and k x 10000 / 1e9 may differ in the last bit)
        assert _equal(ser, want) in ([], ['t_s']), f'cavity {c}'
        assert np.array_equal(ser.t_s, np.arange(1000) * 10_000 / 1e9)
        assert np.allclose(ser.t_s, want.t_s, rtol=1e-15, atol=0.0)
    # (the shared disturbance is on in this run: the detuning holds w_i x shared)
    assert np.any(ref.shared_hz != 0.0)

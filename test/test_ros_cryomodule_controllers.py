"""One node serving every controller of a cryomodule (``cryomodule_controllers``,
``controllers='one_node'``, ``vcav run cryomodule --controllers one_node``) with real
processes, against the per-cavity nodes and the in-process cryomodule (docs/cryomodule.md "One
node serving all").

The module's own ROS_DOMAIN_ID (27), discovery on LOCALHOST, every wait bounded
(run_timeout_s, subprocess timeouts, H.wait_for_text), every process stopped by pid and checked gone.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.lockstep.protocol import n_steps  # noqa: E402
from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_engine import run_cryomodule  # noqa: E402

import ros_helpers as H  # noqa: E402

ENV = H.env(27)


def _run(cms, duration, out, **kw):
    pids = {}
    try:
        return run_cryomodule_distributed(cms, duration, out, domain_id=27, env=ENV,
                                          run_timeout_s=180.0, on_started=pids.update,
                                          **kw), pids
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'


def _differ(a, b) -> list:
    """The fields of series ``b`` that ``a`` does not hold bit for bit."""
    return [f for f in b.data if not np.array_equal(a.data[f], b.data[f])]


def test_one_node_equals_the_per_cavity_nodes_and_inprocess(tmp_path):
    """Three cavities x 0.01 s in lockstep: one process serving the six controllers gives every
    field of every cavity (and the vector sum) bit for bit as the six per-cavity nodes and as
    the in-process engine; each controller is a node of its own cavity's namespace."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3})
    one, pids = _run(cms, 0.01, tmp_path / 'one', controllers='one_node')
    per, pids_per = _run(cms, 0.01, tmp_path / 'per', controllers='per_cavity')
    ref = run_cryomodule(cms, 0.01)
    assert sorted(pids) == ['controllers', 'cryomodule']
    assert len(pids_per) == 1 + 2 * 3
    assert one.status == per.status == ref.status == 'completed'
    for c in range(3):
        a = one.cavities[c].series
        assert len(a) == len(ref.cavities[c].series) == 1000
        assert _differ(a, per.cavities[c].series) == [], f'cavity {c}: one node vs per cavity'
        assert _differ(a, ref.cavities[c].series) == [], f'cavity {c}: one node vs in-process'
    # the cavities differ from each other: each controller got its own cavity's parameters
    assert not np.array_equal(one.cavities[0].series.drive, one.cavities[1].series.drive)
    for key in ('probe', 'probe_measured'):
        assert np.array_equal(one.vector_sum[key], ref.vector_sum[key]), key
    log = H.read(tmp_path / 'one' / 'distributed' / 'logs' / 'cryomodule_controllers.log')
    assert ('serving 6 controllers in one process: cav0.llrf, cav0.tuner, cav1.llrf, '
            'cav1.tuner, cav2.llrf, cav2.tuner') in log
    for i in range(3):
        ns = T.cavity_namespace(i)
        assert f'[cm1.cav{i}.llrf_node]: llrf controller ready: {ns}/cavity/probe -> ' \
               f'{ns}/llrf/drive' in log
        assert f'[cm1.cav{i}.tuner_node]: tuner controller ready: {ns}/cavity/detuning -> ' \
               f'{ns}/tuner/piezo' in log
        assert f'[cm1.cav{i}.llrf_node]: stopping: the cavity node reported: finished ' \
               'completed; answered 1000 samples' in log


def test_vcav_run_one_node_with_an_external_tuner(tmp_path):
    """``vcav run cryomodule --engine distributed --controllers one_node --external
    cav1.tuner``: the one node serves every controller but cavity 1's tuner, which here is an
    ordinary tuner_node of our own in /cm1/cav1 with the run's cav1.yaml, so the run still
    writes the in-process series, every array; metrics.json names both options."""
    out = tmp_path / 'run'
    opts = ['--no-bag', '--no-figures', '--quiet', '--duration', '0.01', '--set',
            'cryomodule.n_cavities=2']
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule', '--engine',
           'distributed', *opts, '--controllers', 'one_node', '--external', 'cav1.tuner',
           '--domain', '27', '--out', str(out)]
    logs = out / 'distributed' / 'logs'
    with open(tmp_path / 'vcav.log', 'wb') as f:
        run = subprocess.Popen(cmd, env=ENV, stdout=f, stderr=subprocess.STDOUT)
    own = None
    try:
        # the run's files are written before its processes start
        assert H.wait_for_text(logs / 'cryomodule_controllers.log', 'serving 3 controllers',
                               120, run), H.read(tmp_path / 'vcav.log')
        with open(tmp_path / 'own_tuner.log', 'wb') as f:
            own = subprocess.Popen([sys.executable, '-m', 'tuner_controller.node', '--ros-args',
                                    '-r', '__ns:=/cm1/cav1', '--params-file',
                                    str(out / 'distributed' / 'cav1.yaml')],
                                   env=ENV, stdout=f, stderr=subprocess.STDOUT)
        assert run.wait(300) == 0, H.read(tmp_path / 'vcav.log')
        assert own.wait(30) == 0, H.read(tmp_path / 'own_tuner.log')
    finally:
        for p in (run, own):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['external'] == ['cav1.tuner'] and doc['controllers'] == 'one_node'
    assert doc['status'] == 'completed'
    log = H.read(logs / 'cryomodule_controllers.log')
    assert 'serving 3 controllers in one process: cav0.llrf, cav0.tuner, cav1.llrf; left to ' \
           'nodes of your own: cav1.tuner' in log
    assert '[cm1.cav1.tuner_node]' not in log
    assert 'answered 1000 samples' in H.read(tmp_path / 'own_tuner.log')
    ref = tmp_path / 'inprocess'
    p = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule',
                        '--engine', 'inprocess', *opts, '--out', str(ref)],
                       capture_output=True, text=True, timeout=300, env=ENV)
    assert p.returncode == 0, p.stdout + p.stderr
    a, b = np.load(out / 'series.npz'), np.load(ref / 'series.npz')
    assert sorted(a.files) == sorted(b.files) and a['probe'].shape == (2, 1000)
    assert [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)] == []


def test_one_node_serves_every_tuner_in_real_time(tmp_path):
    """The real-time mode: the cryomodule node runs both cavities' RF loops, one process
    answers both tuners (latest_only, at 1 kHz), every sample accounted for."""
    cms = CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': 2})
    res, pids = _run(cms, 1.0, tmp_path, real_time=True, controllers='one_node')
    assert sorted(pids) == ['controllers', 'cryomodule']
    n = n_steps(1.0, cms.base.plant.ts_s)
    div = cms.base.tuner.rate_divider
    assert res.status in ('completed', 'degraded'), res.reason
    for i, r in enumerate(res.cavities):
        rt = r.lockstep['real_time']
        ans = rt['answers']
        assert len(r.series) == n and ans['published'] == -(-n // div)
        assert ans['applied'] > 0, (i, ans)
        assert ans['applied'] + ans['stale'] + rt['missing'] == ans['published']
        assert np.count_nonzero(r.series.piezo_v) > 0
    log = H.read(tmp_path / 'distributed' / 'logs' / 'cryomodule_controllers.log')
    assert 'serving 2 controllers in one process: cav0.tuner, cav1.tuner' in log
    assert 'real-time run: this node on' in log


def test_one_node_serves_the_vector_sum_llrf_and_the_tuners(tmp_path):
    """The vector_sum topology: the one node serves the vector-sum LLRF (/cm1/vector_sum, its
    file vector_sum.yaml) and every cavity's tuner; every field of every cavity and the vector
    sum as in-process (the settings that complete: docs/cryomodule.md "Two topologies")."""
    cms = CM.load_cryomodule('cryomodule', {
        'cryomodule.n_cavities': 2, 'cryomodule.topology': 'vector_sum', 'electrical.ql': 4.6e6,
        'electrical.pretune_field_v': 0.0, 'tuner_node.enable_s': 0.0,
        'tuner_node.feedforward': 'none'})
    res, pids = _run(cms, 0.01, tmp_path, controllers='one_node')
    ref = run_cryomodule(cms, 0.01)
    assert sorted(pids) == ['controllers', 'cryomodule'] and res.status == 'completed'
    for c in range(2):
        assert _differ(res.cavities[c].series, ref.cavities[c].series) == [], f'cavity {c}'
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(res.vector_sum[key], ref.vector_sum[key]), key
    log = H.read(tmp_path / 'distributed' / 'logs' / 'cryomodule_controllers.log')
    assert 'serving 3 controllers in one process: vector_sum.llrf, cav0.tuner, cav1.tuner' in log
    assert '[cm1.vector_sum.llrf_node]: llrf controller ready: /cm1/vector_sum/cavity/probe' in log


def test_each_controllers_parameter_services_answer_in_its_namespace(tmp_path):
    """During a one-node lockstep run, each controller is a node of the ROS graph in its
    namespace, and its parameter services are the per-cavity node's: /cm1/cav1/tuner_node gives
    cavity 1's kp (its cavity file's), and
    a set of /cm1/cav0/llrf_node's set point is applied from one step k to cavity 0 alone
    (said in the log); cavity 1 stays the in-process run's bit for bit, cavity 0 up to k."""
    import threading

    from rclpy.parameter import Parameter, parameter_value_to_python

    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    scs = CM.cavity_scenarios(cms)
    sp2 = 8.5e6
    assert scs[0].llrf.setpoint_v != sp2
    result = {}

    def run():
        try:
            result['res'] = _run(cms, 0.1, tmp_path, controllers='one_node')[0]
        except BaseException as e:      # noqa: BLE001 - reported by the test
            result['error'] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    log = tmp_path / 'distributed' / 'logs' / 'cryomodule_controllers.log'
    pc = H.ParamClient(27)
    try:
        assert H.wait_for_text(tmp_path / 'distributed' / 'logs' / 'cryomodule_node.log',
                               '[cm1.cav1.cavity_node]: discovery done', 120), result
        assert pc.wait_ready('/cm1/cav1/tuner_node', 30) and th.is_alive(), result
        names = set(pc.node.get_node_names_and_namespaces())   # as ros2 node list
        assert {('llrf_node', '/cm1/cav0'), ('tuner_node', '/cm1/cav0'), ('llrf_node', '/cm1/cav1'),
                ('tuner_node', '/cm1/cav1'), ('cryomodule_controllers', '/cm1')} <= names, names
        r, _ = pc.call('/cm1/cav1/tuner_node', 'get_parameters', ['kp'])
        assert r is not None and parameter_value_to_python(r.values[0]) == scs[1].tuner.kp
        assert pc.wait_ready('/cm1/cav0/llrf_node', 30)
        r, _ = pc.call('/cm1/cav0/llrf_node', 'set_parameters',
                       [Parameter('setpoint_v', value=sp2)])
        assert r is not None and r.results[0].successful, r
        assert th.is_alive(), 'the run ended before the set: lengthen it'
        th.join(240)
    finally:
        pc.close()
    assert 'error' not in result, result
    res = result['res']
    assert res.status == 'completed', res.reason
    text = H.read(log)
    head = (f'[cm1.cav0.llrf_node]: parameters set: setpoint_v = {sp2!r} (was '
            f'{scs[0].llrf.setpoint_v!r}); applied from step k=')
    assert head in text, text
    k = int(text.split(head)[1].split()[0])
    assert 0 < k < len(res.cavities[0].series)
    assert text.count('parameters set:') == 1          # cavity 0's LLRF only
    ref = run_cryomodule(cms, 0.1)
    assert _differ(res.cavities[1].series, ref.cavities[1].series) == []
    a, b = res.cavities[0].series.drive, ref.cavities[0].series.drive
    assert np.array_equal(a[:k], b[:k]) and not np.array_equal(a[k:], b[k:])


def test_the_one_node_killed_fails_every_cavity_and_the_run_names_it(tmp_path):
    """The one fault domain: the one process killed during the run; the run raises naming it,
    the first cavity node to miss an answer fails on its reply timeout naming the controller,
    the other ends interrupted, and no process is left."""
    import time

    from virtual_cavity.orchestration.orchestrate import DistributedRunError

    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    log = tmp_path / 'distributed' / 'logs' / 'cryomodule_node.log'
    killed = []
    kill_when_running = H.kill_once_logged(log, '[cm1.cav1.cavity_node]: discovery done',
                                           'controllers', killed)
    t0 = time.monotonic()
    with pytest.raises(DistributedRunError) as ei:
        pids = {}
        try:
            run_cryomodule_distributed(cms, 0.5, tmp_path, domain_id=27, env=ENV,
                                       run_timeout_s=180.0, reply_timeout_s=3.0,
                                       controllers='one_node',
                                       on_started=lambda p: (pids.update(p),
                                                             kill_when_running(p)))
        finally:
            assert leftover_processes(pids.values()) == [], pids
    assert killed and time.monotonic() - t0 < 120
    msg = str(ei.value)
    # the run says the one process died; the first cavity to miss an answer names the
    # controller it missed, the other ends interrupted naming that cavity
    assert msg.startswith('cryomodule_controllers had exited with code -9 (SIGKILL) during the '
                          'run; cryomodule_node exited with code 2: no answer at step'), msg
    assert 's (reply_timeout_s) from /cm1/cav' in msg, msg
    text = H.read(log)
    assert 'run stopped as interrupted' in text and 'the run stopped with cavity' in text


def test_an_external_name_that_is_no_controller_is_refused_naming_it(tmp_path):
    """cryomodule_controllers with external:=['cav2.tuner'] of a 2-cavity module: exit 2, the
    message names the parameter, the name and the module's controllers."""
    from virtual_cavity.orchestration.cryomodule import plan_files
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    plan_files(cms, tmp_path, '/cm1', reply_timeout_s=1.0, discovery_timeout_s=1.0)
    cmd = [sys.executable, '-m', 'virtual_cavity.ros.cryomodule_controllers', '--ros-args',
           '-r', '__ns:=/cm1', '-p', f'cryomodule_file:={tmp_path / "params.yaml"}',
           '-p', f'cavity_files_dir:={tmp_path}', '-p', "external:=['cav2.tuner']"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=ENV)
    assert p.returncode == 2, p.stdout + p.stderr
    assert ("parameter 'cavity_files_dir' / 'external': external 'cav2.tuner': not a controller "
            'of this cryomodule (its controllers: cav0.llrf, cav0.tuner, cav1.llrf, cav1.tuner)'
            in p.stderr), p.stderr

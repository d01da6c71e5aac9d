"""The distributed engine with real processes: cavity_node, llrf_node, tuner_node over DDS.

Every test uses its own ROS_DOMAIN_ID (40-59), discovery on LOCALHOST, bounds its wall time
(run_timeout_s / subprocess timeouts) and checks that no process it started is left.
"""
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.sim.config import load_scenario, write_ros_params_file  # noqa: E402
from virtual_cavity.sim.engine import run_inprocess  # noqa: E402
from virtual_cavity.orchestration.orchestrate import (DistributedRunError, leftover_processes,  # noqa: E402
                                        node_command, ros_env, run_distributed)

import ros_helpers as H  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / 'examples' / 'external_llrf_controller.py'


def _run(sc, duration, tmp_path, domain, **kw):
    pids = {}
    args = dict(H.RUN)
    args.update(kw)
    try:
        return run_distributed(sc, duration, tmp_path, domain_id=domain,
                               on_started=pids.update, **args), pids
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'


def _no_rejects(res):
    """No answer was rejected, except the echoes of a sample published again at start-up
    (step 0: stale or, when the echo comes before the plant moved on, duplicate; the cavity
    node counts them in rejected_echoes)."""
    rej, echoes = res.lockstep['rejected'], res.lockstep.get('rejected_echoes', {})
    bad = sum(n - echoes.get(role, {}).get(kind, 0)
              for role, c in rej.items() for kind, n in c.items())
    at_start = all(e[2] == 0 for e in res.lockstep['rejected_examples'])
    return bad == 0 and at_start


def test_distributed_bit_identical_to_inprocess(tmp_path):
    sc = load_scenario(5)
    # the benchmark's nodes (benchmarks/pingpong_node.py: the lockstep, paused for ping/pong
    # round-trip baselines; benchmarks/echo_node.py: the production controllers plus the echo)
    # give the same bits
    bench = {'cavity': 'benchmarks.pingpong_node', 'llrf': 'benchmarks.llrf_echo_node',
             'tuner': 'benchmarks.tuner_echo_node'}
    res, pids = _run(sc, 0.02, tmp_path, 41, node_modules=bench,
                     node_overrides={'cavity': {'baseline_round_trips': 220}},
                     env=H.env_with_repo())
    ref = run_inprocess(sc, 0.02)
    # the benchmark's baselines ran in the same processes, interleaved with the run
    base = res.lockstep['baseline']
    assert base['pair']['round_trips'] == base['pattern']['round_trips'] == 220
    assert len(base['pair']['blocks_per_s']) == 11 and base['pattern']['round_trips_per_s'] > 0
    assert res.engine == 'distributed' and res.status == ref.status == 'completed'
    assert len(res.series) == 2000
    assert res.series.equal(ref.series), 'distributed series differ from the in-process engine'
    assert _no_rejects(res)
    assert set(pids) == {'cavity_node', 'llrf_node', 'tuner_node'}
    assert Path(res.files['params']).is_file()


def test_multi_rate_tuner_bit_identical_and_real_time_pacing(tmp_path):
    # the tuner loop closes at once (enable_s 0) and without the motor pre-tune (whose +600 Hz
    # at zero field would hold the piezo at its limit), so that the piezo moves in this short run
    # (and the truth fed to the tuner: the LLRF's estimate holds below 0.5 MV, which the 0.1 s
    # ramp reaches only after this run)
    sc = load_scenario(5, {'tuner_node.rate_divider': 4, 'tuner_node.enable_s': 0.0,
                           '/**.run.seed': 7, 'electrical.pretune_field_v': 0.0,
                           'measurement.ideal': True})
    # paced at 0.005 x real time (2 ms of wall per step, several times the lockstep's own
    # step time): 0.005 s simulated take >= 1 s of wall time
    res, _ = _run(sc, 0.005, tmp_path, 42, real_time_factor=0.005)
    assert res.lockstep['tuner_rate_divider'] == 4
    assert res.lockstep['wall_s'] >= 0.99 and res.lockstep['real_time_factor'] == 0.005
    # the overrun count is reported (its rule is tested with a controlled clock in
    # test_ros_lockstep.py::test_pacer_sleeps_to_the_slot_and_counts_overruns; here one slow
    # start-up, a recorder handshake or a loaded machine, makes every step late until the
    # lockstep has caught up, so the number is not a property of the pacing)
    assert isinstance(res.lockstep['pacing_overruns'], int)
    assert res.series.equal(run_inprocess(sc, 0.005).series)
    # the piezo command changes only on tuner steps
    pv = res.series.piezo_v
    changes = np.nonzero(np.diff(pv))[0] + 1
    assert len(changes) > 0 and np.all(changes % 4 == 0)


def test_ros_args_overrides_reach_the_nodes(tmp_path):
    # -p overrides on the command line of each node (not in the parameter file): the series is
    # that of the overridden scenario, bit for bit, so every override arrived and was used
    sc = load_scenario(5)
    over = {'llrf': {'algorithm': 'pi', 'kp': 1.0e-5, 'setpoint_ramp_s': 0.0},
            'tuner': {'kp': 0.3},
            'cavity': {'run.duration_s': 0.005, 'run.seed': 3}}
    res, _ = _run(sc, 0.02, tmp_path, 43, node_overrides=over)
    ref_sc = load_scenario(5, {'llrf_node.algorithm': 'pi', 'llrf_node.kp': 1.0e-5,
                               'llrf_node.setpoint_ramp_s': 0.0, 'tuner_node.kp': 0.3,
                               '/**.run.seed': 3})
    ref = run_inprocess(ref_sc, 0.005)
    assert len(res.series) == 500
    assert res.series.equal(ref.series)
    assert not res.series.equal(run_inprocess(sc, 0.005).series)


def test_invalid_override_stops_the_node_naming_the_parameter(tmp_path):
    sc = load_scenario(5)
    params = write_ros_params_file(sc, tmp_path / 'p.yaml')
    env = ros_env(44, 'LOCALHOST')
    # a value in the file's llrf_node section is overridden by naming the node ('node:name:=v')
    for override, word in (('llrf_node:algorithm:=bogus', 'algorithm'),
                           ('no_such_thing:=1', 'no_such_thing')):
        cmd = node_command('llrf', params) + ['-p', override, '-p', 'start_timeout_s:=5.0']
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert word in p.stderr and 'error' in p.stderr


def test_controller_exits_by_itself_without_a_cavity_node(tmp_path):
    params = write_ros_params_file(load_scenario(5), tmp_path / 'p.yaml')
    cmd = node_command('tuner', params, {'start_timeout_s': 1.0})
    t0 = time.monotonic()
    p = subprocess.run(cmd, env=ros_env(44, 'LOCALHOST'), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    assert 'no cavity node' in p.stderr and time.monotonic() - t0 < 30


def test_help_of_each_node():
    for role in ('cavity', 'llrf', 'tuner'):
        cmd = [sys.executable, '-m', node_command(role, 'x')[2], '--help']
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and '--ros-args' in p.stdout


def test_external_example_controls_the_field(tmp_path):
    sc = load_scenario(5)
    env = ros_env(45, 'LOCALHOST')
    # a step (no ramp): the 0.02 s run checks the PI's settling
    ext = subprocess.Popen([sys.executable, str(EXAMPLE), '--ros-args', '-p', 'setpoint_v:=3.0e6',
                            '-p', 'setpoint_ramp_s:=0.0'],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        res, pids = _run(sc, 0.02, tmp_path, 45, external=('llrf',), external_wait_s=60.0)
        assert 'llrf_node' not in pids
        v = np.abs(res.series.probe)
        assert abs(v[-500:].mean() / 3.0e6 - 1.0) < 1e-3, v[-500:].mean()
        assert np.max(np.abs(v[-500:] / 3.0e6 - 1.0)) < 1e-2
        out, _ = ext.communicate(timeout=30)   # it exits by itself at the end of the run
        assert ext.returncode == 0, out
    finally:
        if ext.poll() is None:
            ext.kill()
            ext.wait(10)


def test_killed_controller_stops_the_run_with_a_clear_error(tmp_path):
    sc = load_scenario(5)
    started, killed = {}, []
    kill_llrf_when_running = H.signal_when_running(tmp_path, 'llrf_node', signal.SIGKILL, 0.5,
                                                   started, killed)

    t0 = time.monotonic()
    with pytest.raises(DistributedRunError) as ei:
        run_distributed(sc, 5.0, tmp_path, domain_id=46, on_started=kill_llrf_when_running,
                        **H.RUN)
    assert killed
    msg = str(ei.value)
    assert 'llrf_node' in msg and 'SIGKILL' in msg, msg
    assert time.monotonic() - t0 < 60
    assert leftover_processes(started.values()) == []
    # the partial series is still collected
    res = ei.value.result
    assert res is not None and res.status == 'failed' and 0 < len(res.series) < 500000


def test_two_runs_in_different_domains_do_not_interfere(tmp_path):
    scs = [load_scenario(5, {'/**.run.seed': 11}), load_scenario(5, {'/**.run.seed': 12})]
    results, errors = [None, None], []

    def one(i):
        try:
            results[i] = _run(scs[i], 0.01, tmp_path / f'r{i}', 48 + i)[0]
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for sc, res in zip(scs, results):
        assert res.series.equal(run_inprocess(sc, 0.01).series)
        assert _no_rejects(res)
    assert not results[0].series.equal(results[1].series)


def test_tuner_answers_taken_late_or_at_every_step_give_the_same_bits(tmp_path):
    # the plant runs up to tuner_lead_steps ahead of the tuner's answers (the piezo delay is
    # 11.4 samples): the series must be the in-process engine's whatever the lead and the
    # burst size, multi-rate and with the piezo moving from the first step
    # (the truth fed to the tuner: the LLRF's estimate holds below 0.5 MV, reached after 0.015 s)
    sc = load_scenario(5, {'tuner_node.rate_divider': 3, 'tuner_node.enable_s': 0.0,
                           'electrical.pretune_field_v': 0.0, '/**.run.seed': 5,
                           'measurement.ideal': True})
    ref = run_inprocess(sc, 0.01).series
    assert np.count_nonzero(np.diff(ref.piezo_v)) > 100
    for i, (lead, batch) in enumerate(((0, 1), (3, 2))):
        over = {'cavity': {'tuner_lead_steps': lead, 'tuner_batch_steps': batch}}
        res, _ = _run(sc, 0.01, tmp_path / str(i), 63, node_overrides=over)
        assert res.series.equal(ref), (lead, batch)
        assert _no_rejects(res)
    # more than the delay allows: refused, naming the parameter
    with pytest.raises(DistributedRunError) as ei:
        _run(sc, 0.01, tmp_path / 'bad', 63, node_overrides={'cavity': {'tuner_lead_steps': 12}})
    assert 'tuner_lead_steps' in str(ei.value) and '0 .. 11' in str(ei.value)


def test_quench_in_a_distributed_run_is_detected_published_and_reported(tmp_path):
    """The quench scenario over ROS 2: the LLRF node's detector trips, publishes the event on
    /llrf/events (latched), the run ends with status 'quench' as in-process, bit for bit."""
    import os

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.ros import qos as Q

    domain = 58
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    got = []
    node = rclpy.create_node('quench_events_test', context=ctx)
    node.create_subscription(String, T.EVENTS['llrf'], lambda m: got.append(m.data),
                             Q.status_qos())
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()
    spinner = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.05)
                                               for _ in iter(stop.is_set, True)], daemon=True)
    spinner.start()
    try:
        # the quench scenario with its quench early: at 5 MV/m (crossed on the ramp at
        # 0.055 s) after 5 ms, drive off at 0.0606 s: 6 100 steps (the scenario's own, 0.44 s
        # and 44 400 steps, took 72 s of a loaded suite run)
        sc = load_scenario('quench', {'quench.field_mv_m': 5.0, 'quench.dwell_s': 0.005})
        res, _pids = _run(sc, 0.1, tmp_path, domain)
    finally:
        stop.set()
        spinner.join(10)
        ex.shutdown(0)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    ref = run_inprocess(sc, 0.1)
    assert ref.status == 'quench' and res.status == 'quench', (res.status, res.reason)
    n = len(res.series)
    # stopped at the quench, well before the 10 000 steps asked for
    assert 6000 < n < 7000 and ref.series.truncated(n).equal(res.series)
    # the LLRF node's detection time is the in-process run's drive-off time
    t_off = ref.quench['drive_off_s']
    assert 0.06 < t_off < 0.061
    assert len(got) == 1 and got[0].startswith(f'quench detected at t = {t_off:.6f} s'), got

"""The nodes' parameters as ROS 2 parameters (issue 14): what ``ros2 param list/get/describe``
show is what the node uses, ``ros2 param set`` is applied (a controller's live gains, at a step
boundary, recorded) or refused with the reason, never accepted and ignored; the parameter
services answer within 2 s while the lockstep runs.

Each test with processes has its own ROS_DOMAIN_ID (111-115), discovery on LOCALHOST, and stops
every process it started, by pid.
"""
import contextlib
import subprocess
import sys
import time
from pathlib import Path

import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from tuner_controller.params import TunerParams  # noqa: E402
from virtual_cavity.paramspec import spec_of  # noqa: E402
from virtual_cavity.sim.config import load_scenario  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402

import ros_helpers as H  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'


@contextlib.contextmanager
def _serving(cmd, domain, log_path, node, ready_text=''):
    """Start the node process ``cmd`` in ``domain``; once ``node``'s parameter services answer
    (and ``ready_text`` is in its log), yield (the process, a ParamClient); at the end close
    the client and stop the process, by pid."""
    with open(log_path, 'w') as log:
        p = subprocess.Popen(cmd, env=H.env(domain), stdout=log, stderr=subprocess.STDOUT)
    pc = H.ParamClient(domain)
    try:
        assert pc.wait_ready(node, 30), H.read(log_path)
        if ready_text:
            assert H.wait_for_text(log_path, ready_text, 30, p), H.read(log_path)
        yield p, pc
    finally:
        pc.close()
        H.terminate(p)
        assert leftover_processes([p.pid]) == []


def _refuses_every_set(pc, node, names, described, refused, built):
    """The parameter services of a node whose parameters are all fixed (a time master, the
    recorder): ``names`` listed, ``described`` described with its unit [s], the set
    ``refused`` refused with the reason (``built``: what the node built from them).
    Returns {call: seconds}."""
    times = {}
    r, times['list'] = pc.call(node, 'list_parameters', None, 0)
    assert r is not None and set(names) <= set(r.result.names)
    r, times['describe'] = pc.call(node, 'describe_parameters', [described])
    assert r is not None and '[s]' in r.descriptors[0].description
    r, times['set'] = pc.call(node, 'set_parameters', [refused])
    assert r is not None and not r.results[0].successful
    assert f'fixed for the run: {node[1:]} built its {built}' in r.results[0].reason
    return times


def _value(pv):
    from rclpy.parameter import parameter_value_to_python
    return parameter_value_to_python(pv)


def test_tuner_node_two_file_form_declares_describes_and_guards(tmp_path):
    """plant.yaml + scenario5.yaml (which does not give kp): the node declares kp with the
    value it uses, describes it with unit and range, applies nothing it does not use."""
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    sc = load_scenario(5)
    cmd = [sys.executable, '-m', 'tuner_controller.node', '--ros-args',
           '--params-file', str(CONFIG / 'plant.yaml'),
           '--params-file', str(CONFIG / 'scenario5.yaml')]
    with _serving(cmd, 111, tmp_path / 'tuner.log', '/tuner_node') as (p, pc):
        res, _ = pc.call('/tuner_node', 'list_parameters', None, 0)
        names = set(res.result.names)
        # every parameter the node uses: its section, the shared plant and run, its runtime
        for want in ('kp', 'ki', 'aff_gain', 'rate_divider', 'algorithm', 'feedforward', 'ts_s',
                     'electrical.ql', 'mechanics.omega_n_rad_s', 'piezo.delay_s', 'run.seed',
                     'idle_timeout_s', 'start_timeout_s'):
            assert want in names, want
        res, _ = pc.call('/tuner_node', 'get_parameters', ['kp', 'aff_gain', 'ts_s',
                                                           'mechanics.omega_n_rad_s'])
        kp, aff, ts, omega = (_value(v) for v in res.values)
        assert kp == sc.tuner.kp == 0.55           # not in scenario5.yaml: the default in use
        assert aff == sc.tuner.aff_gain and ts == sc.plant.ts_s
        assert list(omega) == sc.plant.mechanics.omega_n_rad_s
        res, _ = pc.call('/tuner_node', 'describe_parameters', ['kp', 'rate_divider', 'ts_s'])
        d_kp, d_div, d_ts = res.descriptors
        assert '[V/Hz]' in d_kp.description and d_kp.type == ParameterType.PARAMETER_DOUBLE
        r = d_kp.floating_point_range[0]
        kp_spec = spec_of(TunerParams, 'kp')            # the declared range (paramspec)
        assert (r.from_value, r.to_value) == (kp_spec.lo, kp_spec.hi) == (0.0, 100.0)
        assert '0 .. 100' in d_kp.additional_constraints
        assert 'applied at the next step' in d_kp.additional_constraints
        assert d_div.integer_range[0].from_value == 1
        assert d_ts.floating_point_range[0].to_value == 1e-3 and '[s]' in d_ts.description
        assert 'fixed for the run' in d_ts.additional_constraints
        # a structural parameter: refused with the reason
        res, _ = pc.call('/tuner_node', 'set_parameters', [Parameter('ts_s', value=2e-5)])
        assert not res.results[0].successful
        assert 'ts_s is fixed for the run' in res.results[0].reason
        # ros2 param set ... ts_s 2e-5 sends a string (YAML): taken as the double, then refused
        # for what it is (fixed), not for its type
        res, _ = pc.call('/tuner_node', 'set_parameters',
                         [Parameter('ts_s', Parameter.Type.STRING, '2e-5')])
        assert not res.results[0].successful
        assert 'ts_s is fixed for the run' in res.results[0].reason, res.results[0].reason
        # a string that is no number: rclpy's type check refuses it
        res, _ = pc.call('/tuner_node', 'set_parameters',
                         [Parameter('kp', Parameter.Type.STRING, 'fast')])
        assert not res.results[0].successful and 'type' in res.results[0].reason
        # a gain of another algorithm (ADRC's observer on a PI tuner): refused, it would do nothing
        res, _ = pc.call('/tuner_node', 'set_parameters',
                         [Parameter('observer_pole_hz', value=80.0)])
        assert not res.results[0].successful and 'not used' in res.results[0].reason
        # an invalid gain: refused (the range)
        res, _ = pc.call('/tuner_node', 'set_parameters', [Parameter('kp', value=-1.0)])
        assert not res.results[0].successful
        # a live gain: accepted, and what get answers
        res, _ = pc.call('/tuner_node', 'set_parameters', [Parameter('kp', value=0.4)])
        assert res.results[0].successful, res.results[0].reason
        res, _ = pc.call('/tuner_node', 'get_parameters', ['kp', 'ts_s'])
        assert [_value(v) for v in res.values] == [0.4, sc.plant.ts_s]
        res, _ = pc.call('/tuner_node', 'set_parameters',
                         [Parameter('kp', Parameter.Type.STRING, '3e-1')])
        assert res.results[0].successful, res.results[0].reason
        res, _ = pc.call('/tuner_node', 'get_parameters', ['kp'])
        assert _value(res.values[0]) == 0.3


def test_idle_poller_serves_parameter_services_without_an_executor(monkeypatch):
    """A node never spun by an executor answers list/get/set through IdlePoller.poll, and its
    on-set callback runs (the refusal's reason reaches the client); subscriptions are taken."""
    import rclpy
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from virtual_cavity.ros.service_poller import IdlePoller

    monkeypatch.setenv('ROS_DOMAIN_ID', '112')
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('polled_node', context=ctx)
    node.declare_parameter('gain', 2.0)
    node.declare_parameter('fixed', 1)
    node.add_on_set_parameters_callback(
        lambda ps: SetParametersResult(successful=all(p.name != 'fixed' for p in ps),
                                       reason='fixed: read at start'))
    got = []
    sub = node.create_subscription(String, '/poll_test', lambda m: None, 10)
    poller = IdlePoller(node, [(sub, lambda m: got.append(m.data))], period_s=0.05)
    pc = H.ParamClient(112)
    pub = pc.node.create_publisher(String, '/poll_test', 10)

    def call(what, *args, timeout=10.0):
        fut = getattr(pc.client('/polled_node'), what)(*args)
        t_end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < t_end:
            poller.poll()                 # at most every period_s: as the lockstep calls it
            pc.ex.spin_once(timeout_sec=0.005)
        assert fut.done(), f'{what}: no answer within {timeout} s'
        return fut.result()

    try:
        t_end = time.monotonic() + 30
        while not pc.client('/polled_node').services_are_ready() and time.monotonic() < t_end:
            poller.poll()
            pc.ex.spin_once(timeout_sec=0.01)
        assert set(call('list_parameters', None, 0).result.names) >= {'gain', 'fixed'}
        assert [_value(v) for v in call('get_parameters', ['gain', 'fixed']).values] == [2.0, 1]
        r = call('set_parameters', [Parameter('fixed', value=3)]).results[0]
        assert not r.successful and r.reason == 'fixed: read at start'
        assert call('set_parameters', [Parameter('gain', value=5.0)]).results[0].successful
        assert node.get_parameter('gain').value == 5.0
        assert poller.served == 4          # list, get, set, set
        t_end = time.monotonic() + 10
        while not got and time.monotonic() < t_end:
            pub.publish(String(data='hello'))
            poller.poll(force=True)
            pc.ex.spin_once(timeout_sec=0.01)
        assert got and got[0] == 'hello'
    finally:
        poller.close()
        pc.close()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_parameter_services_answer_during_a_run_and_a_set_gain_is_applied_and_recorded(tmp_path):
    """While the lockstep runs: list/get of the cavity node and of both controllers answer
    within 2 s; a structural set on the cavity node is refused with the reason; the LLRF's kp
    set from the test is applied from one step k (its drive changes exactly there: before, the
    undisturbed run's; from k, a PI whose proportional gain is switched at k, bit for bit), the
    bag records the parameter event and the application, and a replay into the LLRF applies
    the recorded set at that step: the recorded drive byte for byte."""
    import threading

    import numpy as np
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from rcl_interfaces.msg import ParameterEvent

    import llrf_controller
    from llrf_controller import kernels as kn
    from virtual_cavity.orchestration.orchestrate import run_distributed
    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.model.plant import b0_per_s
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.storage.bag import read_raw_messages

    # 10 000 steps: the queries (about 1 s at load 6, from the start of the lockstep) end long
    # before the run (26 s at load 6, 4 s at 2 500 steps/s); 20 000 took 121 s of a loaded suite
    # run with the replay
    domain, duration, kp2 = 113, 0.1, 1.0e-6
    sc = load_scenario(1)
    assert sc.llrf.algorithm == 'pi' and sc.llrf.kp != kp2
    out = tmp_path / 'run'
    result, pids = {}, {}

    def run():
        try:
            result['res'] = run_distributed(sc, duration, out, domain_id=domain, record=True,
                                            on_started=pids.update, **H.RUN)
        except BaseException as e:      # noqa: BLE001 - reported by the test
            result['error'] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    pc = H.ParamClient(domain)
    times = {}
    try:
        assert H.wait_for_text(H.cavity_log(out), 'discovery done', 90), \
            H.read(H.cavity_log(out))
        for node in ('/cavity_node', '/llrf_node', '/tuner_node'):
            assert pc.wait_ready(node, 10), node
        assert th.is_alive(), result            # the lockstep is running
        r, times['list cavity'] = pc.call('/cavity_node', 'list_parameters', None, 0)
        assert r is not None and {'run.duration_s', 'reply_timeout_s'} <= set(r.result.names)
        r, times['get cavity'] = pc.call('/cavity_node', 'get_parameters', ['run.duration_s'])
        assert r is not None and _value(r.values[0]) == duration
        r, times['set cavity'] = pc.call('/cavity_node', 'set_parameters',
                                         [Parameter('ts_s', value=2e-5)])
        assert r is not None and not r.results[0].successful
        assert 'ts_s is fixed for the run: cavity_node built its plant' in r.results[0].reason
        r, times['list tuner'] = pc.call('/tuner_node', 'list_parameters', None, 0)
        assert r is not None and 'kp' in r.result.names
        r, times['set llrf kp'] = pc.call('/llrf_node', 'set_parameters',
                                          [Parameter('kp', value=kp2)])
        assert r is not None and r.results[0].successful, r
        assert th.is_alive(), 'the run ended before the queries were done: lengthen it'
        th.join(180)
    finally:
        pc.close()
        assert leftover_processes(pids.values()) == [], pids
    print('parameter service round trips during the lockstep [s]:', times)
    assert all(t < 2.0 for t in times.values()), times
    res = result['res']
    assert res.status == 'completed', (res.status, res.reason)
    bag = res.files['bag']
    msgs = {}
    for topic, _typ, t, raw in read_raw_messages(bag, [T.PARAMETER_EVENTS, T.EVENTS['llrf']]):
        msgs.setdefault(topic, []).append((t, raw))
    (t_ev, raw_ev), = msgs[T.PARAMETER_EVENTS]
    ev = deserialize_message(raw_ev, ParameterEvent)
    assert ev.node == '/llrf_node' and [p.name for p in ev.changed_parameters] == ['kp']
    assert ev.changed_parameters[0].value.double_value == kp2
    (t_app, raw_app), = msgs[T.EVENTS['llrf']]
    text = raw_app[8:].split(b'\0')[0].decode()
    assert text.startswith(f'parameters set: kp = {kp2!r} (was {sc.llrf.kp!r}); applied from')
    k_apply = int(text.split('step k=')[1].split()[0])
    assert 0 < k_apply < res.lockstep['steps']
    ts_ns = round(sc.plant.ts_s * 1e9)
    assert t_app >= k_apply * ts_ns        # the master took it at or after the application
    # the drive: the undisturbed run's before k_apply, a PI switched to kp2 at k_apply after
    ser = res.series
    ref = run_inprocess(sc, duration).series
    assert np.array_equal(ser.drive[:k_apply], ref.drive[:k_apply])
    assert not np.array_equal(ser.drive[k_apply:k_apply + 10], ref.drive[k_apply:k_apply + 10])
    ctrl = llrf_controller.make_controller(sc.llrf, sc.plant.ts_s, b0_per_s(sc.plant),
                                           plant=sc.plant)
    drive = np.empty(len(ser.drive), dtype=complex)
    for k, v in enumerate(ser.probe_measured):     # what the controller received
        if k == k_apply:
            ctrl.prm[kn.PI_KP] = kp2
        di, dq = ctrl.step(k * sc.plant.ts_s, v.real, v.imag)
        drive[k] = complex(di, dq)
    assert np.array_equal(drive, ser.drive)
    # a replay knows: vcav replay --into llrf applies the recorded set at its step, and the
    # re-evaluated controller answers the recorded drive byte for byte
    from virtual_cavity.orchestration.replay import run_replay
    from virtual_cavity.sim.recording import parameter_changes
    assert parameter_changes(bag) == {'llrf': [(k_apply, {'kp': kp2})]}
    pids2 = {}
    try:
        rep = run_replay(bag, 'llrf', out_dir=tmp_path / 'replay', domain_id=domain,
                         discovery_range='LOCALHOST', on_started=pids2.update)
    finally:
        assert leftover_processes(pids2.values()) == [], pids2
    assert rep.status == 'completed', (rep.status, rep.reason)
    c = rep.comparison
    assert c['replayed'] == c['recorded'] == len(ser.drive) and c['all_identical'], c


def test_player_node_answers_its_parameter_services_while_it_plays(tmp_path):
    """The other time master, player_node (vcav replay): list/get within 2 s while it plays a
    recording (paced, 5 s), its parameters described, a set refused with the reason."""
    from rclpy.parameter import Parameter

    from virtual_cavity.ros import player_node
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.sim.recording import write_series_bag

    sc = load_scenario(1)
    bag = write_series_bag(tmp_path / 'bag', sc, run_inprocess(sc, 0.05).series)
    cmd = player_node.command({'bag': str(bag), 'real_time_factor': 0.01,
                               'out_dir': str(tmp_path / 'play')})
    with _serving(cmd, 116, tmp_path / 'player.log', '/player_node', 'playing') as (p, pc):
        times = _refuses_every_set(pc, '/player_node', ['bag', 'real_time_factor'], 'resend_s',
                                   Parameter('real_time_factor', value=1.0), 'replay')
        r, times['get'] = pc.call('/player_node', 'get_parameters', ['real_time_factor'])
        assert r is not None and _value(r.values[0]) == 0.01     # unchanged by the refused set
        assert p.poll() is None, 'the player finished before the queries: pace it slower'
    print('player_node parameter services while it plays [s]:', times)
    assert all(t < 2.0 for t in times.values()), times


def test_recorder_node_answers_its_parameter_services_while_it_records(tmp_path):
    """recorder_node (recording by hand): its parameters described, list/get within 2 s while
    its loop waits for the run, a set refused with the reason."""
    from rclpy.parameter import Parameter

    # sched_idle false: under SCHED_IDLE (its default, for runs that share the cores with a
    # lockstep) two busy processes starve it: a loaded suite run saw it take more than 20 s to
    # end after SIGTERM and SIGKILL
    cmd = [sys.executable, '-m', 'virtual_cavity.ros.recorder_node', '--ros-args',
           '-p', f'bag:={tmp_path / "rec"}', '-p', 'ts_s:=1.0e-5', '-p', 'sched_idle:=false']
    with _serving(cmd, 117, tmp_path / 'recorder.log', '/recorder_node', 'recording') as (p, pc):
        times = _refuses_every_set(pc, '/recorder_node', ['bag', 'batch_s', 'ts_s'], 'batch_s',
                                   Parameter('batch_s', value=0.5), 'recording')
        assert p.poll() is None
    print('recorder_node parameter services [s]:', times)
    assert all(t < 2.0 for t in times.values()), times

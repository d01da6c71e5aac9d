"""Faults, bad input and determinism (issue 5), with real processes.

Faults of a distributed run (each with the cavity and controller processes):

* a controller killed (SIGKILL) or hung (SIGSTOP): the cavity node notices within
  ``reply_timeout_s`` (``vcav run --reply-timeout``), the run ends ``failed`` naming the node and
  its topic, the bag is finalised with every completed step (counts = steps), ``vcav run``
  exits 4, no process is left;
* the cavity node killed: the run fails saying so and how to recover the bag (the time master
  writes it); ``vcav bag recover`` restores every complete chunk and says how many steps;
  killed together with its orchestrator: the controllers exit by themselves within their
  ``idle_timeout_s``;
* two LLRF nodes: the run is refused at start naming both;
* a faulty controller (a rogue process answering with stale, future, duplicate and off-grid
  stamps, then NaN; or out-of-range piezo voltages, then +inf): the stray answers are ignored and
  counted (the series stays bit-identical to the in-process engine), clipped commands are
  counted into metrics.json and the bag's run status, the non-finite answer fails the run
  before it reaches the plant;
* Ctrl-C (SIGINT to the process group) on ``vcav run``: every child stops, the bag is finalised
  as interrupted, exit 130; metrics.json and series.npz hold the steps done.

Determinism of payloads and metrics.json run after run and between the engines.  The faults of
the in-process engine and the bad files are in ``test_faults_inprocess.py`` (no ROS 2 needed).

Every ROS test uses its own ROS_DOMAIN_ID (150-199), discovery on LOCALHOST, bounds its wall
time, stops every process it started by pid and checks by pid that none is left.  The measured
detection times are printed (``pytest -s``) and in the table of docs/running.md.
"""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.storage.bag import bag_info, read_raw_messages  # noqa: E402
from virtual_cavity.ros.cavity_master import piezo_lead_of  # noqa: E402
from virtual_cavity.cli import main as vcav  # noqa: E402
from virtual_cavity.sim.config import load_scenario, write_ros_params_file  # noqa: E402
from virtual_cavity.sim.engine import run_inprocess  # noqa: E402
from virtual_cavity.orchestration.orchestrate import (DistributedRunError, leftover_processes,  # noqa: E402
                                        node_command, ros_env, run_distributed)
from virtual_cavity.sim.recording import series_from_bag  # noqa: E402

import ros_helpers as H  # noqa: E402
from test_faults_inprocess import check_interrupted_outputs  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TS_NS = 10_000
PER_STEP = (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.TRUTH_PROBE,
            T.TRUTH_FORWARD, T.DRIVE, T.PIEZO)
#: measured detection times, for the report (printed at the end of the module)
MEASURED = {}


@pytest.fixture(scope='module', autouse=True)
def _report_measured():
    yield
    for what, (a, b) in MEASURED.items():
        print(f'\n[faults] {what}: noticed after {a if a is None else round(a, 2)} s'
              + ('' if b is None else f', ended after {b:.2f} s'))








def _counts_below(bag, steps):
    """Messages per topic with a stamp of the steps 0 .. steps-1, and all of them (the
    per-step topics: /cavity/status has its own check, _status_texts)."""
    below, total = {}, {}
    for topic, _typ, t, _raw in read_raw_messages(bag):
        if topic == T.STATUS:
            continue
        total[topic] = total.get(topic, 0) + 1
        if t < steps * TS_NS:
            below[topic] = below.get(topic, 0) + 1
    return below, total


def _expected(steps, div=1, clock_every=100):
    want = {t: steps for t in PER_STEP}
    want[T.PIEZO] = -(-steps // div)
    want[T.CLOCK] = -(-steps // clock_every)
    return want


def _same_prefix(ser, ref, n):
    """The first n samples of two series are bit-identical (t_s of a bag is stamp / 1e9)."""
    assert len(ser) >= n and len(ref) >= n
    assert np.allclose(ser.t_s[:n], ref.t_s[:n], rtol=0, atol=1e-12)
    for key in ref.data:
        if key == 't_s':
            continue
        a, b = ser.data[key][:n], ref.data[key][:n]
        assert np.array_equal(a, b), key


def _vcav_run(out, domain, *extra, duration='5'):
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine', 'distributed',
           '--duration', duration, '--out', str(out), '--no-open-loop', '--no-figures', '--quiet',
           *extra]
    return subprocess.Popen(cmd, env=H.env(domain), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _running(p, out, settle_s):
    """Wait until the run of ``p`` (a vcav run) is in its loop, then ``settle_s`` more; the
    {node: pid} of its three nodes."""
    assert H.wait_for_text(H.cavity_log(out), 'discovery done', proc=p), H.finish(p, 30)
    time.sleep(settle_s)
    pids = H.children(out)
    if set(pids) != set(H.RUN_NODES):
        H.stop(pids.values())
        if p.poll() is None:    # the whole run: its process group
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    assert set(pids) == set(H.RUN_NODES), pids
    return pids


def _check_failed_bag(bag, steps, *words, ahead=1):
    """The bag of a failed run: finalised, status failed naming ``words``, every message of the
    ``steps`` completed steps (exactly), at most the samples of the ``ahead`` steps after them
    (1: the step that was waiting for the LLRF; the master runs up to the piezo delay ahead of
    the tuner's answers, so a missing tuner answer leaves more)."""
    info = bag_info(bag)
    assert info['has_metadata_yaml']
    st = info['metadata']['run_status']
    assert st['status'] == 'failed', st
    for w in words:
        assert w in st['reason'], (w, st['reason'])
    assert int(st['steps_recorded']) == steps, (st['steps_recorded'], steps)
    below, total = _counts_below(bag, steps)
    assert below == _expected(steps), below
    for topic, n in total.items():
        assert n - below[topic] <= ahead, (topic, n, below[topic])
    # /cavity/status as published: running, then the failure with its reason
    assert _status_texts(bag) == ['running', T.finished_text('failed', st['reason'])]
    return info


def _status_texts(bag):
    from virtual_cavity.wire.cdr import decode_string
    return [decode_string(raw) for _t, _typ, _ns, raw in read_raw_messages(bag, [T.STATUS])]


# ------------------------------------------------------------------------------------------
# a controller killed or hung

def test_killed_llrf_fails_vcav_run_within_the_reply_timeout_bag_has_every_step(tmp_path):
    out = tmp_path / 'run'
    p = _vcav_run(out, 150, '--reply-timeout', '1')
    pids = {}
    try:
        pids = _running(p, out, 1.0)
        t_kill = time.time()
        os.kill(pids['llrf_node'], signal.SIGKILL)
        _, err = H.finish(p, 60)
        t_exit = time.time()
        assert p.returncode == 4, err
        assert 'Traceback' not in err
        for w in ('llrf_node', 'SIGKILL', '/llrf/drive', 'reply_timeout_s'):
            assert w in err, (w, err)
        t_err = H.ros_log_time(H.cavity_log(out), 'no answer at step')
        assert t_err is not None
        MEASURED['llrf SIGKILL'] = (t_err - t_kill, t_exit - t_kill)
        assert t_err - t_kill < 1.0 + 2.0, t_err - t_kill     # reply_timeout_s 1 s + load
        doc = json.loads((out / 'metrics.json').read_text())
        assert doc['status'] == 'failed' and 'llrf_node' in doc['reason'] \
            and '/llrf/drive' in doc['reason']
        run = json.loads((out / 'distributed' / 'cavity_run.json').read_text())
        steps = run['steps']
        assert steps > 0 and doc['metrics']['n_samples'] == steps
        _check_failed_bag(out / 'bag', steps, 'llrf_node', '/llrf/drive')
        # every completed step is in the bag as the plant computed it
        sc = load_scenario(5)
        ref = run_inprocess(sc, steps * 1e-5).series
        _same_prefix(series_from_bag(out / 'bag'), ref, steps)
        assert leftover_processes(pids.values()) == [], pids
    finally:
        H.stop(pids.values())


def test_hung_tuner_is_named_by_the_cavity_node_and_the_bag_is_finalised(tmp_path):
    sc = load_scenario(5)
    started = {}
    t_stop = []
    stop_tuner = H.signal_when_running(tmp_path, 'tuner_node', signal.SIGSTOP, 0.8, started,
                                       t_stop)

    try:
        with pytest.raises(DistributedRunError) as ei:
            # UDP only: with the shared-memory transport this test failed about 3 times in 20
            # loaded runs naming llrf_node instead (probably: the tuner stopped while it held
            # the lock of a shared-memory port, which stalls the messages of the others)
            # a reply timeout of 3 s: with 1 s a loaded machine (2 test workers beside other jobs,
            # load 8) once held the LLRF node off its core for 1 s after the tuner's SIGSTOP, and
            # the cavity node named /llrf_node
            run_distributed(sc, 5.0, tmp_path, domain_id=151, on_started=stop_tuner, record=True,
                            reply_timeout_s=3.0, grace_s=1.0,
                            env=dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS='UDPv4'), **H.RUN)
        msg = str(ei.value)
        for w in ('tuner_node', '/tuner/piezo', 'reply_timeout_s'):
            assert w in msg, (w, msg)
        t_err = H.ros_log_time(H.cavity_log(tmp_path),
                              'no answer at step')
        MEASURED['tuner SIGSTOP'] = (t_err - t_stop[0], None)
        assert t_err - t_stop[0] < 3.0 + 2.0
        res = ei.value.result
        assert res.status == 'failed' and res.lockstep['steps'] > 0
        assert res.lockstep['status'] == 'failed' and 'tuner_node' in res.lockstep['reason']
        steps = res.lockstep['steps']
        ahead = piezo_lead_of(sc) + 1
        assert ahead == 12          # the 114 us piezo delay is 11.4 samples
        _check_failed_bag(tmp_path / 'bag', steps, 'tuner_node', '/tuner/piezo', ahead=ahead)
        assert res.series.equal(run_inprocess(sc, steps * 1e-5).series)
        assert leftover_processes(started.values()) == [], started
    finally:
        H.stop(started.values())


# ------------------------------------------------------------------------------------------
# the cavity node killed: vcav run stops the others; without vcav they end by themselves

def test_killed_cavity_node_fails_vcav_run_the_others_are_stopped_the_bag_recovers(tmp_path,
                                                                                   capsys):
    out = tmp_path / 'run'
    p = _vcav_run(out, 162, '--reply-timeout', '1')
    pids = {}
    try:
        pids = _running(p, out, 0.0)
        # a few chunks of the bag on disk (about 400 steps each)
        assert H.wait_for_bag_bytes(out / 'bag', 3 * 262144, proc=p), H.finish(p, 5)
        t0 = time.monotonic()
        os.kill(pids['cavity_node'], signal.SIGKILL)
        _, err = H.finish(p, 60)
        MEASURED['cavity_node SIGKILL, vcav alive'] = (None, time.monotonic() - t0)
        assert p.returncode == 4, err
        assert 'cavity_node' in err and 'SIGKILL' in err and 'Traceback' not in err, err
        for w in ('not finalised', 'vcav bag recover'):
            assert w in err, (w, err)
        doc = json.loads((out / 'metrics.json').read_text())
        assert doc['status'] == 'failed' and 'SIGKILL' in doc['reason'] \
            and 'vcav bag recover' in doc['reason']
        assert leftover_processes(pids.values()) == [], pids
    finally:
        H.stop(pids.values())
    # the time master wrote the bag: cut off, a clear error from bag info, and recover keeps
    # every complete chunk and says how many steps that is
    assert vcav(['bag', 'info', str(out / 'bag')]) == 2
    capsys.readouterr()
    assert vcav(['bag', 'recover', str(out / 'bag'), '--out', str(tmp_path / 'fixed')]) == 0
    said = capsys.readouterr().out
    info = bag_info(tmp_path / 'fixed')
    steps = min(v['count'] for t, v in info['topics'].items() if t not in (T.CLOCK, T.PIEZO, T.STATUS))
    assert steps > 300, info['topics']
    assert f'({steps} complete steps)' in said, said
    below, _ = _counts_below(tmp_path / 'fixed', steps)
    assert below == _expected(steps), below
    assert _status_texts(tmp_path / 'fixed') == ['running']   # killed: no 'finished'
    ser = series_from_bag(tmp_path / 'fixed')
    ref = run_inprocess(load_scenario(5), len(ser) * 1e-5).series
    _same_prefix(ser, ref, steps)


ORCHESTRATOR = textwrap.dedent('''
    import json, sys
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.orchestration.orchestrate import run_distributed
    out, domain, idle = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    over = {r: {'idle_timeout_s': idle} for r in ('llrf', 'tuner')}
    run_distributed(load_scenario(5), 5.0, out, domain_id=domain, discovery_range='LOCALHOST',
                    record=True, reply_timeout_s=1.0, node_overrides=over,
                    on_started=lambda pids: print(json.dumps(pids), flush=True))
''')


def test_killed_cavity_node_and_orchestrator_controllers_exit_by_themselves(tmp_path):
    idle = 3.0
    orch = subprocess.Popen([sys.executable, '-c', ORCHESTRATOR, str(tmp_path), '172', str(idle)],
                            env=H.env(172), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    pids = {}
    try:
        pids = json.loads(orch.stdout.readline() or '{}')
        assert set(pids) == set(H.RUN_NODES), pids
        assert H.wait_for_text(H.cavity_log(tmp_path),
                              'discovery done', proc=orch)
        # a chunk of the bag on disk
        assert H.wait_for_bag_bytes(tmp_path / 'bag', 262144, proc=orch)
        # the orchestrator first (it would stop the others), then the time master
        os.kill(orch.pid, signal.SIGKILL)
        orch.wait(10)
        t_kill = time.monotonic()
        os.kill(pids['cavity_node'], signal.SIGKILL)
        others = {n: pid for n, pid in pids.items() if n != 'cavity_node'}
        gone = {}
        while time.monotonic() < t_kill + idle + 20 and len(gone) < len(others):
            for n, pid in others.items():
                if n not in gone and not leftover_processes([pid]):
                    gone[n] = time.monotonic() - t_kill
            time.sleep(0.05)
        MEASURED['cavity_node SIGKILL'] = (min(gone.values(), default=None),
                                          max(gone.values(), default=None))
        assert set(gone) == set(others), (gone, others)
        # each noticed the silence (idle_timeout_s) and ended, within its DDS teardown bound
        assert max(gone.values()) < idle + 8.0, gone
        logs = tmp_path / 'distributed' / 'logs'
        for n in ('llrf_node', 'tuner_node'):
            assert 'idle_timeout_s' in H.read(logs / f'{n}.log'), n
        # the time master's bag, cut off: every complete chunk is recoverable
        from virtual_cavity.storage.bag import recover_bag
        from virtual_cavity.sim.recording import complete_steps
        recover_bag(tmp_path / 'bag', tmp_path / 'fixed')
        steps = complete_steps(tmp_path / 'fixed')
        below, _ = _counts_below(tmp_path / 'fixed', steps)
        assert steps > 0 and below == _expected(steps), (steps, below)
        assert leftover_processes(pids.values()) == [], pids
    finally:
        if orch.poll() is None:
            os.kill(orch.pid, signal.SIGKILL)
            orch.wait(10)
        H.stop(pids.values())


# ------------------------------------------------------------------------------------------
# two LLRF nodes by mistake

def test_second_llrf_node_is_refused_at_start_naming_both(tmp_path):
    sc = load_scenario(5)
    params = write_ros_params_file(sc, tmp_path / 'extra.yaml')
    log = tmp_path / 'extra_llrf.log'
    with open(log, 'wb') as f:
        extra = subprocess.Popen(node_command('llrf', params, {'start_timeout_s': 60.0}),
                                 env=ros_env(154, 'LOCALHOST'), stdout=f,
                                 stderr=subprocess.STDOUT, start_new_session=True)
    started = {}
    try:
        assert H.wait_for_text(log, 'controller ready', 60, extra)
        t0 = time.monotonic()
        with pytest.raises(DistributedRunError) as ei:
            # (long enough that the divergence checks find a second node that DDS discovers
            # late; the run ends as soon as it is refused)
            run_distributed(sc, 0.5, tmp_path / 'run', domain_id=154, on_started=started.update,
                            **H.RUN)
        t_refused = time.monotonic() - t0
        msg = str(ei.value)
        assert '2 publishers on /llrf/drive' in msg and msg.count('/llrf_node') >= 2, msg
        assert 'refused' in msg
        res = ei.value.result
        assert res is not None and res.lockstep['status'] == 'failed'
        # refused before step 0 (discovery_settle_s) when DDS has found both by then, else at the
        # next divergence check after it finds the second one (seen: up to 1.4 s later here)
        log = tmp_path / 'run' / 'distributed' / 'logs' / 'cavity_node.log'
        t_disc = H.ros_log_time(log, 'discovery done')
        t_ref = H.ros_log_time(log, '2 publishers on')
        assert t_ref is not None
        noticed = t_ref - t_disc if t_disc is not None else 0.0
        MEASURED[f'second llrf_node (refused after {res.lockstep["steps"]} steps)'] = \
            (noticed, t_refused)
        assert noticed < 5.0, noticed
        assert leftover_processes(started.values()) == [], started
    finally:
        H.terminate(extra, 20.0)
        H.stop(started.values())


# ------------------------------------------------------------------------------------------
# a faulty controller: stray stamps, out-of-range and non-finite values

ROGUE = textwrap.dedent('''
    """A faulty controller of role argv[1]: the real algorithm of scenario 5 (llrf_node's or
    tuner_node's compute), answering every sample, plus what the plan argv[2] says: stray
    answers (NaN, with a future / stale / off-grid stamp, or a second one with the right
    stamp) and replaced values at given steps.  argv[3]: where to write what it sent."""
    import json, math, sys, time
    import rclpy
    from rclpy.node import Node
    from geometry_msgs.msg import Vector3Stamped
    from std_msgs.msg import String
    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.ros import qos as Q
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.wire.cdr import Vector3StampedCodec, decode_vector3_stamped

    role, plan, report = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
    if role == 'llrf':
        from llrf_controller.node import build
    else:
        from tuner_controller.node import build
    compute = build(load_scenario(5))
    in_topic, out_topic, _ = T.ROLES[role]
    TS = 10_000
    enc = Vector3StampedCodec(T.FRAME_IDS[out_topic]).encode
    values = {int(k): float(v) for k, v in plan.get('value', {}).items()}
    sent = dict(stale=0, future=0, duplicate=0, bad_stamp=0, repeats=0, value=0)
    last, done = [None, None], []
    rclpy.init()
    node = Node('rogue_' + role)
    pub = node.create_publisher(Vector3Stamped, out_topic, Q.sample_qos())
    NAN = (math.nan, math.nan, 0.0)

    def send(ns, reply):
        pub.publish(enc(ns // 10**9, ns % 10**9, *reply))

    def on_sample(data):
        sec, nsec, _frame, x, y, z = decode_vector3_stamped(data)
        ns = sec * 10**9 + nsec
        k = ns // TS
        if last[0] is not None and ns <= last[0]:
            if ns == last[0]:            # a repeated sample: the same answer again
                sent['repeats'] += 1
                send(ns, last[1])
            return
        reply = compute(k, x, y, z)
        if k in values:
            reply = (values[k], 0.0, 0.0)
            sent['value'] += 1
        last[0], last[1] = ns, reply
        if k in plan.get('future', ()):
            send(ns + 3 * TS, NAN)
            sent['future'] += 1
        send(ns, reply)
        if k in plan.get('duplicate', ()):
            send(ns, NAN)
            sent['duplicate'] += 1
        if k in plan.get('stale', ()):
            send(ns - TS, NAN)
            sent['stale'] += 1
        if k in plan.get('bad_stamp', ()):
            send(ns + 1, NAN)
            sent['bad_stamp'] += 1

    node.create_subscription(Vector3Stamped, in_topic, on_sample, Q.sample_qos(), raw=True)
    node.create_subscription(String, T.STATUS,
                             lambda m: done.append(m.data) if m.data.startswith('finished')
                             else None, Q.status_qos())
    t_end = time.monotonic() + 150
    while not done and time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=0.1)
    with open(report, 'w') as f:
        json.dump({'sent': sent, 'finished': done}, f)
    node.destroy_node()
    rclpy.try_shutdown()
''')


def _start_rogue(tmp_path, role, plan, domain):
    report = tmp_path / f'rogue_{role}.json'
    log = open(tmp_path / f'rogue_{role}.log', 'wb')
    p = subprocess.Popen([sys.executable, '-c', ROGUE, role, json.dumps(plan), str(report)],
                         env=H.env(domain), stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
    log.close()
    return p, report


def _end_rogue(p, report):
    try:
        p.wait(30)                                 # it ends by itself on 'finished'
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
    assert report.is_file(), 'the rogue controller did not see the end of the run'
    return json.loads(report.read_text())


def test_stray_answers_are_ignored_and_counted_a_nan_answer_fails_the_run(tmp_path):
    plan = {'future': [60, 200], 'duplicate': [70, 71, 400], 'stale': [50, 120, 300],
            'bad_stamp': [80, 90], 'value': {'1500': 'nan'}}
    rogue, report = _start_rogue(tmp_path, 'llrf', plan, 155)
    started = {}
    try:
        with pytest.raises(DistributedRunError) as ei:
            run_distributed(load_scenario(5), 0.05, tmp_path / 'run', domain_id=155,
                            external=('llrf',), external_wait_s=60.0, record=True,
                            on_started=started.update, reply_timeout_s=2.0, **H.RUN)
        got = _end_rogue(rogue, report)
        assert leftover_processes(started.values()) == [], started
    finally:
        H.kill(rogue)
        H.stop(started.values())
    sent = got['sent']
    msg = str(ei.value)
    for w in ('non-finite', 'rogue_llrf', '/llrf/drive', 'k=1500'):
        assert w in msg, (w, msg)
    res = ei.value.result
    ls = res.lockstep
    assert ls['steps'] == 1500 and ls['status'] == 'failed'
    # no stray answer was taken: the series is the in-process engine's, bit for bit
    assert res.series.equal(run_inprocess(load_scenario(5), 0.015).series)
    assert np.all(np.isfinite(res.series.probe)) and np.all(np.isfinite(res.series.drive))
    rej = ls['rejected']['llrf']
    assert rej['future'] == sent['future'] == 2
    assert rej['bad_stamp'] == sent['bad_stamp'] == 2
    assert rej['stale'] + rej['duplicate'] == sent['stale'] + sent['duplicate'] + sent['repeats']
    assert rej['unexpected'] == 0
    # the bag: finalised, the reason and the counts in its run status; it holds the answers
    # the plant used (a stray answer never reached it: counted in run_status, not recorded)
    info = bag_info(tmp_path / 'run' / 'bag')
    st = info['metadata']['run_status']
    assert st['status'] == 'failed' and 'non-finite' in st['reason']
    assert 'answers rejected' in st['reason'] and 'future' in st['reason']
    assert json.loads(st['rejected_answers'])['llrf'] == rej
    assert {e[1] for e in json.loads(st['rejected_examples'])} >= {'future', 'bad_stamp'}
    assert info['topics'][T.DRIVE]['count'] == 1500
    accepted = {}
    for _topic, _typ, t, raw in read_raw_messages(tmp_path / 'run' / 'bag', [T.DRIVE]):
        accepted[t] = np.frombuffer(raw[-24:], '<f8')[0]
    ref = res.series.drive.real
    assert [accepted[k * TS_NS] for k in range(1500)] == ref.tolist()


def test_out_of_range_piezo_clipped_and_counted_an_infinite_one_fails_vcav_run(tmp_path):
    plan = {'value': {**{str(k): '500' for k in range(100, 110)},
                      **{str(k): '-1e4' for k in range(300, 305)}, '1000': 'inf'}}
    rogue, report = _start_rogue(tmp_path, 'tuner', plan, 156)
    out = tmp_path / 'run'
    pids = {}
    try:
        p = _vcav_run(out, 156, '--external', 'tuner', '--reply-timeout', '2', duration='0.05')
        while p.poll() is None and not pids.get('cavity_node'):
            pids = H.children(out)
            time.sleep(0.2)
        _, err = H.finish(p, 120)
        got = _end_rogue(rogue, report)
        assert leftover_processes(pids.values()) == [], pids
    finally:
        H.kill(rogue)
        H.stop(pids.values())
    assert got['sent']['value'] == 16
    assert p.returncode == 4, err
    for w in ('non-finite', 'rogue_tuner', '/tuner/piezo', 'k=1000'):
        assert w in err, (w, err)
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'failed' and 'non-finite' in doc['reason']
    assert doc['piezo_clip_count'] == 15 and doc['metrics']['n_samples'] == 1000
    ser = np.load(out / 'series.npz')
    assert np.all(np.isfinite(ser['piezo_v'])) and np.all(np.isfinite(ser['probe']))
    assert sorted(np.nonzero(ser['piezo_v'])[0].tolist()) == \
        list(range(100, 110)) + list(range(300, 305))
    st = bag_info(out / 'bag')['metadata']['run_status']
    assert st['status'] == 'failed'
    assert 'piezo command at or beyond its voltage limits on 15 steps' in st['reason'], st


# ------------------------------------------------------------------------------------------
# Ctrl-C on vcav run

def test_ctrl_c_on_vcav_run_stops_every_child_and_finalises_the_bag(tmp_path):
    out = tmp_path / 'run'
    p = _vcav_run(out, 157)
    pids = {}
    try:
        pids = _running(p, out, 0.0)
        # steps are done: chunks of the run on disk (a condition: after the discovery the
        # master watches 0.5 s for a second publisher, longer on a loaded machine)
        assert H.wait_for_bag_bytes(out / 'bag', 1 << 20, proc=p), H.finish(p, 5)
        t0 = time.monotonic()
        os.killpg(p.pid, signal.SIGINT)        # what a terminal sends on Ctrl-C
        _, err = H.finish(p, 40)
        MEASURED['Ctrl-C'] = (None, time.monotonic() - t0)
        assert p.returncode == 130, err
        assert 'interrupted' in err and 'finalised' in err and 'Traceback' not in err, err
        assert leftover_processes(pids.values()) == [], pids
    finally:
        H.stop(pids.values())
    info = bag_info(out / 'bag')
    st = info['metadata']['run_status']
    assert info['has_metadata_yaml'] and st['status'] == 'interrupted', st
    steps = int(st['steps_recorded'])
    below, _ = _counts_below(out / 'bag', steps)
    assert steps > 0 and below == _expected(steps)
    # metrics.json and series.npz of the steps done, status interrupted
    check_interrupted_outputs(out, load_scenario(5), at_least=steps)


# ------------------------------------------------------------------------------------------
# determinism: payloads and metrics.json, run after run and between the engines

#: fields of metrics.json that depend on the wall clock, the output directory or the engine
NOT_DETERMINISTIC = ('wall_time_s', 'cpu_time_s', 'simulated_s_per_wall_s', 'bag', 'engine', 'rejected_answers')


def _metrics(out):
    doc = json.loads((out / 'metrics.json').read_text())
    return {k: v for k, v in doc.items() if k not in NOT_DETERMINISTIC}


def test_same_scenario_and_seed_give_identical_payloads_and_metrics(tmp_path, capsys):
    common = ['--duration', '0.1', '--seed', '3', '--no-figures', '--quiet']
    for name in ('a', 'b'):
        assert vcav(['run', '5', '--engine', 'inprocess', '--out', str(tmp_path / name)]
                    + common) == 0
    p = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine',
                        'distributed', '--out', str(tmp_path / 'd')] + common, env=H.env(158),
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    capsys.readouterr()
    a, b, d = (_metrics(tmp_path / n) for n in 'abd')
    assert a == b == d                     # 10000 steps: streamed in blocks vs. one block
    assert a['metrics']['n_samples'] == 10000 and 'suppression_factor' in a['metrics']
    bags = {n: list(read_raw_messages(tmp_path / n / 'bag')) for n in 'abd'}
    assert bags['a'] == bags['b'] == bags['d']     # topic, type, log time, CDR bytes, order
    # the in-process bags are the same files, byte for byte
    assert (tmp_path / 'a' / 'bag' / 'bag_0.mcap').read_bytes() == \
        (tmp_path / 'b' / 'bag' / 'bag_0.mcap').read_bytes()
    for n in 'abd':
        st = bag_info(tmp_path / n / 'bag')['metadata']['run_status']
        assert st['status'] == 'completed'
    za, zd = np.load(tmp_path / 'a' / 'series.npz'), np.load(tmp_path / 'd' / 'series.npz')
    assert sorted(za.files) == sorted(zd.files)
    assert all(np.array_equal(za[f], zd[f]) for f in za.files)

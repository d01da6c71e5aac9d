"""The real-time mode with real processes: the plant and the RF loop in the cavity node at
wall-clock pace, the tuner node over ROS 2 (virtual_cavity.ros.realtime_loop).

* a 2 s real-time run of the scenario ``realtime`` completes, at real time within 5 %, with
  its tuner latency measured, and ``vcav replay`` of its bag re-runs it bit for bit;
* a tuner node that stops answering (SIGSTOP) leaves its last command in force and fails the
  run after reply_timeout_s naming it; the bag is finalised; the samples after its last
  answer are counted missing for the cause 'run_end';
* Ctrl-C (SIGINT to the run's process group, as a terminal sends it) stops every node within
  2 s and leaves a finalised bag and the run's outputs.

Each test uses its own ROS_DOMAIN_ID (210-219), discovery on LOCALHOST, bounds its wall time and
stops every process it started by pid.
"""
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.cli import main as vcav  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.storage.bag import bag_info, read_raw_messages  # noqa: E402
from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.wire.cdr import decode_vector3_stamped  # noqa: E402

import ros_helpers as H  # noqa: E402

#: the sample period of the scenario realtime [ns]
TS_NS = 10_000


def _run(out, domain, *extra, duration='2'):
    # --accept-degraded: on a loaded machine the tuner's p99 latency may pass the loop's limit
    # (status degraded, judged by the rule: the first test checks it against the figures)
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'realtime', '--real-time',
           '--duration', duration, '--out', str(out), '--no-open-loop', '--no-figures',
           '--quiet', '--accept-degraded', *extra]
    return subprocess.Popen(cmd, env=H.env(domain), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _in_its_loop(p, out) -> dict:
    """Wait until the real-time run of ``p`` is in its loop with answers applied (chunks of
    the run on disk: a condition, not a time); its {node: pid}."""
    assert H.wait_for_text(H.cavity_log(out), 'real-time scheduling', proc=p), H.finish(p, 5)
    pids = H.children(out)
    assert H.wait_for_bag_bytes(out / 'bag', 4 << 20, proc=p), H.finish(p, 5)
    return pids


def test_real_time_run_keeps_real_time_and_its_bag_replays_bit_for_bit(tmp_path, capsys):
    out = tmp_path / 'rt'
    p = _run(out, 210)
    pids = {}
    try:
        while p.poll() is None and len(pids) < 2:
            pids = H.children(out)
            time.sleep(0.1)
        _, err = H.finish(p, 120)
        assert p.returncode == 0, err
        assert leftover_processes(pids.values()) == [], pids
    finally:
        H.stop(pids.values())
    assert set(pids) <= {'cavity_node', 'tuner_node'}, pids    # no LLRF node: it runs inside
    run = json.loads((out / 'distributed' / 'cavity_run.json').read_text())
    rt = run['real_time']
    assert run['status'] == 'completed' and run['steps'] == 200000
    assert abs(rt['real_time_factor'] - 1.0) < 0.05, rt
    lat = rt['tuner_latency']
    assert rt['answers']['applied'] == lat['n'] > 100, rt
    assert 0 < lat['p50_s'] <= lat['p99_s'] <= lat['max_s'], lat
    # the linearised tuner loop with the measured latency agrees with the run: it completed, and
    # the analysis finds the loop stable at the median latency, with a latency limit above it
    tl = json.loads((out / 'metrics.json').read_text())['real_time']['tuner_loop']
    assert tl['p50']['stable'] is True and tl['p50']['phase_margin_deg'] > 0, tl
    assert tl['latency_limit_s'] > lat['p50_s'], tl
    # the run's status under the rule: degraded exactly when its figures say so
    doc = json.loads((out / 'metrics.json').read_text())
    late = lat['p99_s'] > tl['latency_limit_s']
    unanswered = rt['missing'] > 0.05 * rt['answers']['published']
    worse = doc['metrics'].get('suppression_factor_sd', math.inf) < 1.0
    assert doc['status'] == ('degraded' if late or unanswered or worse else 'completed'), \
        doc['reason']
    info = bag_info(out / 'bag')
    assert info['topics'][T.PIEZO_APPLIED]['count'] == rt['answers']['applied']
    assert info['topics'][T.PIEZO]['count'] == rt['answers']['answers']
    assert info['topics'][T.DRIVE]['count'] == 200000
    assert json.loads(info['metadata']['run_status']['real_time'])['answers'] == rt['answers']
    capsys.readouterr()
    assert vcav(['replay', str(out / 'bag'), '--out', str(tmp_path / 'replay')]) == 0
    assert 'bit-identical' in capsys.readouterr().out
    rec, again = np.load(out / 'series.npz'), np.load(tmp_path / 'replay' / 'series.npz')
    for key in ('probe', 'drive', 'detuning_hz', 'piezo_v'):
        assert np.array_equal(rec[key], again[key]), key


def test_a_tuner_that_stops_answering_fails_the_real_time_run_naming_it(tmp_path):
    out = tmp_path / 'rt'
    # a reply timeout of 4 s: the tuner's first answer comes 0.24 s after the start here, but
    # took over 1 s beside two busy processes (the run then failed before the SIGSTOP)
    p = _run(out, 211, '--reply-timeout', '4', duration='20')
    pids = {}
    try:
        pids = _in_its_loop(p, out)
        # the tuner is answering, and its answers have had time to move the piezo (enabled at
        # 0.12 s; 16 MB of bag is about 0.23 s of the run)
        assert H.wait_for_text(H.cavity_log(out), 'first tuner answer applied', proc=p), \
            H.finish(p, 5)
        assert H.wait_for_bag_bytes(out / 'bag', 16 << 20, proc=p), H.finish(p, 5)
        t_stop = time.time()
        os.kill(pids['tuner_node'], signal.SIGSTOP)
        _, err = H.finish(p, 60)
        t_end = time.time()
        assert p.returncode == 4, err
        assert 'tuner_node' in err and 'reply_timeout_s' in err and 'Traceback' not in err, err
        assert t_end - t_stop < 4.0 + 10.0, t_end - t_stop
    finally:
        H.stop(pids.values())
    st = bag_info(out / 'bag')['metadata']['run_status']
    assert st['status'] == 'failed' and 'tuner_node' in st['reason'], st
    ser = np.load(out / 'series.npz')
    # the last command stayed in force: from the last applied answer on, the piezo voltage is
    # that answer's voltage (as /cavity/piezo_applied recorded it), and the plant ran on after
    # it (during the reply timeout: 4 s of wall time, at least 1000 samples even at 0.01 x real
    # time on a loaded machine)
    pv = ser['piezo_v']
    applied = [(t, decode_vector3_stamped(raw).x)
               for _, _, t, raw in read_raw_messages(out / 'bag', [T.PIEZO_APPLIED])]
    t_last, v_last = max(applied)
    k_last = int(round(t_last / TS_NS))
    tail = pv[k_last + 1:]
    assert len(tail) > 1000 and np.all(tail == v_last), (len(pv), k_last, v_last)
    # a known cause: every sample published after the one the last applied answer answers
    # (y of /cavity/piezo_applied) is missing for the tuner's stop, counted 'run_end' (no later
    # sample answered), and no answer that came was left unapplied at the end
    rt = json.loads(st['real_time'])
    j_last = max(int(decode_vector3_stamped(raw).y)
                 for _, _, _, raw in read_raw_messages(out / 'bag', [T.PIEZO_APPLIED]))
    after = rt['answers']['published'] - 1 - j_last // rt['rate_divider']
    causes = rt['missing_by_cause']
    assert after > 10 and causes['run_end'] == after, (after, causes)
    assert sum(causes.values()) == rt['missing'], (causes, rt['missing'])


def test_ctrl_c_stops_a_real_time_run_within_2_s_and_keeps_its_outputs(tmp_path):
    out = tmp_path / 'rt'
    p = _run(out, 212, duration='30')
    pids = {}
    try:
        pids = _in_its_loop(p, out)
        t_int = time.monotonic()
        os.killpg(p.pid, signal.SIGINT)          # what a terminal sends on Ctrl-C
        nodes = list(pids.values())
        while time.monotonic() - t_int < 10 and leftover_processes(nodes):
            time.sleep(0.02)
        nodes_s = time.monotonic() - t_int
        _, err = H.finish(p, 20)
        vcav_s = time.monotonic() - t_int
        # every node of the run within 2 s; vcav itself then writes the run's outputs (its
        # metrics of the steps done, series.npz): measured 0.5-1.7 s more at load 4-6
        assert nodes_s < 2.0, (nodes_s, leftover_processes(nodes), err)
        assert vcav_s < 6.0, (vcav_s, err)
        assert p.returncode == 130, err
        assert 'Traceback' not in err, err
    finally:
        H.stop(pids.values())
    st = bag_info(out / 'bag')['metadata']['run_status']
    assert st['status'] in ('interrupted', 'failed') and 'interrupt' in st['reason'], st
    ser = np.load(out / 'series.npz')
    assert 0 < len(ser['probe']) < 3000000

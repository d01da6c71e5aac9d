"""`vcav run --external llrf` (the default distributed engine) with the example controller."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]


def _stop(ext) -> None:
    """Stop the example controller by pid (SIGTERM, then SIGKILL after 20 s)."""
    ext.send_signal(signal.SIGTERM)
    try:
        ext.wait(timeout=20)
    except subprocess.TimeoutExpired:
        ext.kill()
        ext.wait(timeout=10)


def test_vcav_run_external_llrf_with_the_example_controller(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID='61', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    # a step (setpoint_ramp_s 0): the 20 ms run checks the example's PI holds the field
    ext = subprocess.Popen([sys.executable, str(REPO / 'examples' / 'external_llrf_controller.py'),
                            '--ros-args', '-p', 'setpoint_ramp_s:=0.0'],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = tmp_path / 'run'
        r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '1', '--external',
                            'llrf', '--duration', '0.02', '--out', str(out), '--no-figures',
                            '--quiet'], env=env, capture_output=True, text=True,
                           timeout=240)
        assert r.returncode == 0, r.stdout + r.stderr
        assert 'waiting for external node(s): llrf' in r.stderr
        doc = json.loads((out / 'metrics.json').read_text())
        assert doc['engine'] == 'distributed' and doc['status'] == 'completed'
        assert doc['metrics']['n_samples'] == 2000
        # the example's own PI (a step to 9 MV) holds the field within 1e-3 over 10-20 ms
        # (measured 9.6e-5 peak; the Lorentz-force ringing of the step limits the phase)
        assert doc['metrics']['amplitude_error_rel_peak'] < 1e-3
        assert doc['metrics']['phase_error_deg_peak'] < 2.0
        assert (out / 'bag' / 'metadata.yaml').is_file()
        # the run says which controller was external, everywhere, and compares it with no
        # open loop of the built-in RF controller
        assert doc['external'] == ['llrf'] and doc['description'] == 'external RF controller / PI'
        assert 'suppression_factor' not in doc['metrics']
        assert doc['open_loop_reference'].startswith('not comparable')
        assert 'scenario 1 (external RF controller / PI)' in r.stdout
        from virtual_cavity.storage.bag import bag_info
        prov = bag_info(out / 'bag')['metadata']['run_provenance']
        assert prov['description'] == 'external RF controller / PI'
    finally:
        _stop(ext)


def test_record_extra_puts_a_foreign_controllers_diagnostics_into_the_run_bag(tmp_path):
    """--record-extra: the example controller's integrator state (a topic the cavity node does
    not see), recorded by recorder_node into a second storage file of the run's bag."""
    from virtual_cavity.storage.bag import bag_info, read_raw_messages
    from virtual_cavity.wire.cdr import decode_vector3_stamped
    from virtual_cavity.sim.recording import series_from_bag
    env = dict(os.environ, ROS_DOMAIN_ID='62', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    ext = subprocess.Popen([sys.executable, str(REPO / 'examples' / 'external_llrf_controller.py'),
                            '--ros-args', '-p', 'diagnostics_every:=10'],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    topic = '/external_llrf/integrator'
    try:
        out = tmp_path / 'run'
        r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '1', '--external',
                            'llrf', '--duration', '0.02', '--out', str(out), '--no-figures',
                            '--quiet', '--record-extra', topic], env=env, capture_output=True,
                           text=True, timeout=240)
        assert r.returncode == 0, r.stdout + r.stderr
    finally:
        _stop(ext)
    bag = out / 'bag'
    info = bag_info(bag)
    assert info['relative_file_paths'] == ['bag_0.mcap', 'bag_1.mcap'], info['relative_file_paths']
    assert not (out / 'bag.extra').exists()
    # one message per 10 samples answered (2000 samples), each logged at its sample's stamp
    assert info['topics'][topic]['count'] == 200, info['topics'][topic]
    assert info['topics'][topic]['type'] == 'geometry_msgs/msg/Vector3Stamped'
    msgs = list(read_raw_messages(bag, [topic]))
    stamps = []
    for _t, _ty, log_ns, raw in msgs:
        m = decode_vector3_stamped(raw)
        assert m.sec * 1_000_000_000 + m.nanosec == log_ns
        stamps.append(log_ns)
    assert sorted(stamps) == [k * 10_000 for k in range(0, 2000, 10)]
    # the run's own topics are untouched: a message per step, the series as before
    assert info['topics']['/cavity/probe']['count'] == 2000
    assert len(series_from_bag(bag)) == 2000
    meta = (bag / 'metadata.yaml').read_text()
    assert 'bag_1.mcap' in meta and f'message_count: {info["message_count"]}' in meta


def test_record_extra_refuses_what_it_cannot_record(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '1', '--engine',
                        'inprocess', '--duration', '0.001', '--out', str(tmp_path),
                        '--record-extra', '/cavity/probe', 'relative/name'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert '--record-extra' in r.stderr and '/cavity/probe' in r.stderr
    assert 'relative/name' in r.stderr and 'Traceback' not in r.stderr


def test_the_extra_recording_ends_only_when_its_topics_have_gone_quiet_after_finished():
    from virtual_cavity.ros.extra_recorder import DRAIN_CAP_S, ExtraRecording
    rec = ExtraRecording.__new__(ExtraRecording)       # its end rule alone
    rec.drain_s, rec.finished_at, rec.t_last_msg = 0.1, 100.0, 99.0
    assert not rec.drained(100.05) and rec.drained(100.11)        # quiet since before finished
    rec.t_last_msg = 100.3                                         # messages after finished
    assert not rec.drained(100.35) and rec.drained(100.41)
    rec.t_last_msg = 100.0 + DRAIN_CAP_S                           # never quiet: the cap
    assert rec.drained(100.0 + DRAIN_CAP_S) and not rec.drained(100.0 + DRAIN_CAP_S - 0.5)

"""Recording and replay with real processes: the time master's bag, player_node, vcav replay.

* a distributed run recorded by its time master (cavity_node) has one message per step on every per-step
  topic, and its bag has the topics, types, stamps and CDR payloads (byte for byte) of the
  in-process bag of the same scenario and seed;
* both bags read back with mcap's reader and mcap_ros2's decoder give the published values;
  their metadata.yaml agrees with the MCAP statistics;
* replaying a run into the same LLRF controller reproduces its recorded drive exactly, into
  another one gives its answers to the same probe samples; a plain (paced) replay re-records
  the same messages;
* SIGTERM on ``vcav run --engine distributed`` stops every node and leaves a finalised bag
  ('interrupted'); a killed controller too ('failed', naming it);
* malformed or truncated input to ``vcav bag info`` / ``report`` / ``replay``: exit 2 with a
  clear message, never a traceback.

Every test with processes uses its own ROS_DOMAIN_ID (100-110), discovery on LOCALHOST, bounds
its wall time and checks that no process it started is left.
"""
import dataclasses
import json
import os
import shutil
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
from virtual_cavity.sim.config import load_scenario  # noqa: E402
from virtual_cavity.sim.engine import run_inprocess  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes, run_distributed  # noqa: E402
from virtual_cavity.sim.recording import BagSink  # noqa: E402
from virtual_cavity.orchestration.replay import run_replay  # noqa: E402

import ros_helpers as H  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DURATION = 0.02          # 2000 steps
PER_STEP = (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.TRUTH_PROBE,
            T.TRUTH_FORWARD, T.DRIVE)


def _by_topic(path):
    out = {}
    for topic, typ, t, raw in read_raw_messages(path):
        out.setdefault(topic, []).append((typ, t, raw))
    return out


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """Scenario 5, seed 1: a distributed run recorded by its cavity node, and the bag of the
    in-process engine for the same scenario and seed."""
    d = tmp_path_factory.mktemp('rec')
    sc = load_scenario(5)
    pids = {}
    try:
        res = run_distributed(sc, DURATION, d / 'dist', domain_id=100, record=True,
                              on_started=pids.update, **H.RUN)
    finally:
        assert leftover_processes(pids.values()) == [], pids
    # the time master writes the bag: no fourth process
    assert set(pids) == {'cavity_node', 'llrf_node', 'tuner_node'}, pids
    # (the provenance records the resolved parameters of the run done: its duration too)
    sc_run = dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=DURATION))
    sink = BagSink(d / 'inproc' / 'bag', sc_run, 'inprocess')
    ref = run_inprocess(sc_run, DURATION, sinks=[sink])
    sink.close(ref.status, ref.reason, ref.stopped_at_s)
    return {'sc': sc, 'res': res, 'ref': ref, 'dist': Path(res.files['bag']),
            'inproc': d / 'inproc' / 'bag', 'dir': d}


def test_recorded_messages_per_topic_equal_the_steps_published(recorded):
    res, bag = recorded['res'], recorded['dist']
    n = res.lockstep['steps']
    assert res.status == 'completed' and n == 2000
    info = bag_info(bag)
    counts = {t: v['count'] for t, v in info['topics'].items()}
    div = res.lockstep['tuner_rate_divider']
    want = {t: n for t in PER_STEP}
    want[T.PIEZO] = -(-n // div)
    want[T.CLOCK] = -(-n // 100)
    want[T.STATUS] = 2                      # running, finished completed
    assert counts == want
    st = info['metadata']['run_status']
    assert st['status'] == 'completed' and st['steps_recorded'] == str(n)
    assert json.loads(st['message_counts']) == want
    # the cavity node handed every step to its bag
    assert res.lockstep['bag']['steps'] == n and res.lockstep['bag']['message_counts'] == want
    rejected = json.loads(st['rejected_answers'])
    assert 'llrf' in rejected and all(not any(v.values()) for v in rejected.values()), rejected
    prov = info['metadata']['run_provenance']
    ref_prov = bag_info(recorded['inproc'])['metadata']['run_provenance']
    assert prov['engine'] == 'distributed' and ref_prov['engine'] == 'inprocess'
    assert {k: v for k, v in prov.items() if k != 'engine'} == \
        {k: v for k, v in ref_prov.items() if k != 'engine'}
    assert info['custom_data'] == {'scenario': '5', 'engine': 'distributed'}


def test_distributed_bag_equals_the_inprocess_bag(recorded):
    a, b = _by_topic(recorded['dist']), _by_topic(recorded['inproc'])
    assert list(a) == list(b)
    for topic in a:
        assert a[topic] == b[topic], f'{topic}: types, stamps or CDR bytes differ'
    # the whole message stream, in order (the recorder writes steps in the in-process order)
    assert list(read_raw_messages(recorded['dist'])) == list(read_raw_messages(recorded['inproc']))
    ia, ib = bag_info(recorded['dist']), bag_info(recorded['inproc'])
    assert ia['topics'] == ib['topics']          # types, counts, QoS metadata, type hashes
    assert (ia['start_ns'], ia['end_ns']) == (ib['start_ns'], ib['end_ns'])


def _decoded(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    mcap = next(Path(path).glob('*.mcap'))
    with open(mcap, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out = {}
        for schema, channel, msg, m in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((schema.name, msg.log_time, m))
        summary = reader.get_summary()
    return out, summary


def test_both_bags_decode_with_mcap_ros2_to_the_published_values(recorded):
    ser = recorded['ref'].series
    assert recorded['res'].series.equal(ser)
    n = len(ser)
    ts_ns = 10_000
    pm, fm, rm = ser.probe_measured, ser.forward_measured, ser.reflected_measured
    fields = {T.PROBE: (pm.real, pm.imag, 0 * ser.t_s),
              T.FORWARD: (fm.real, fm.imag, 0 * ser.t_s),
              T.REFLECTED: (rm.real, rm.imag, 0 * ser.t_s),
              T.DETUNING: (ser.detuning_estimate_hz, ser.half_bandwidth_estimate_hz, 0 * ser.t_s),
              T.TRUTH_PROBE: (ser.probe.real, ser.probe.imag, 0 * ser.t_s),
              T.TRUTH_FORWARD: (ser.forward.real, ser.forward.imag, 0 * ser.t_s),
              T.DETUNING_PARTS: (ser.lorentz_hz, ser.microphonics_hz, ser.piezo_hz),
              T.DRIVE: (ser.drive.real, ser.drive.imag, 0 * ser.t_s),
              T.PIEZO: (ser.piezo_v, 0 * ser.t_s, 0 * ser.t_s)}
    for path in (recorded['dist'], recorded['inproc']):
        dec, _ = _decoded(path)
        assert set(dec) == set(fields) | {T.CLOCK, T.STATUS}
        assert [(t, m.data) for _, t, m in dec[T.STATUS]] == [
            (0, 'running'), ((n - 1) * ts_ns, 'finished completed')]
        for topic, msgs in dec.items():
            assert {s for s, _, _ in msgs} == {T.TYPES[topic]}
            if topic == T.STATUS:
                continue
            if topic == T.CLOCK:
                assert [m.clock.sec * 10**9 + m.clock.nanosec for _, _, m in msgs] == \
                    [t for _, t, _ in msgs] == list(range(0, n * ts_ns, 100 * ts_ns))
                continue
            stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in msgs]
            assert stamps == [t for _, t, _ in msgs] == list(range(0, n * ts_ns, ts_ns))
            assert {m.header.frame_id for _, _, m in msgs} == {T.FRAME_IDS[topic]}
            got = np.array([(m.vector.x, m.vector.y, m.vector.z) for _, _, m in msgs])
            want = np.column_stack(fields[topic])
            assert np.array_equal(got, want), topic      # bit for bit


def test_metadata_yaml_agrees_with_the_mcap_statistics(recorded):
    import yaml
    for path in (recorded['dist'], recorded['inproc']):
        meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        _, summary = _decoded(path)
        st = summary.statistics
        by_topic = {summary.channels[c].topic: k for c, k in st.channel_message_counts.items()}
        assert {t['topic_metadata']['name']: t['message_count']
                for t in meta['topics_with_message_count']} == by_topic
        assert meta['message_count'] == st.message_count == sum(by_topic.values())
        assert meta['starting_time']['nanoseconds_since_epoch'] == st.message_start_time
        assert meta['duration']['nanoseconds'] == st.message_end_time - st.message_start_time
        assert meta['relative_file_paths'] == [next(path.glob('*.mcap')).name]
        assert meta['files'][0]['message_count'] == st.message_count
        assert {t['topic_metadata']['name']: t['topic_metadata']['type']
                for t in meta['topics_with_message_count']} == \
            {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
             for c in summary.channels}
        assert meta['storage_identifier'] == 'mcap' and meta['version'] == 9


def test_replay_into_the_same_llrf_controller_reproduces_its_drive(recorded, tmp_path):
    pids = {}
    try:
        res = run_replay(recorded['dist'], 'llrf', out_dir=tmp_path / 'same', domain_id=101,
                         discovery_range='LOCALHOST', on_started=pids.update)
    finally:
        assert leftover_processes(pids.values()) == [], pids
    # the player records the replay itself: no recorder process
    assert set(pids) == {'llrf_node', 'player_node'}
    assert res.status == 'completed' and res.steps == 2000
    # one message per step on every per-step topic, the tuner's every rate_divider steps
    div = recorded['res'].lockstep['tuner_rate_divider']
    assert {t: res.counts[t] for t in PER_STEP} == {t: 2000 for t in PER_STEP}, res.counts
    assert res.counts[T.PIEZO] == -(-2000 // div) and res.counts[T.CLOCK] == 20
    c = res.comparison
    assert c['all_identical'] and c['identical'] == c['recorded'] == c['replayed'] == 2000, c
    # the new bag: the replayed inputs as recorded, the controller's answers, same stamps
    a, b = _by_topic(recorded['dist']), _by_topic(res.bag)
    assert a == b
    st = bag_info(res.bag)['metadata']
    assert st['run_status']['status'] == 'completed'
    assert st['run_provenance']['engine'] == 'replay'
    assert st['run_provenance']['replay_into'] == 'llrf'


def test_plain_paced_replay_records_the_same_messages(recorded, tmp_path):
    pids = {}
    try:
        res = run_replay(recorded['dist'], None, out_dir=tmp_path / 'plain', domain_id=105,
                         discovery_range='LOCALHOST', real_time_factor=0.05,
                         on_started=pids.update)
    finally:
        assert leftover_processes(pids.values()) == [], pids
    assert set(pids) == {'player_node'}
    assert res.status == 'completed' and res.steps == 2000
    assert res.player['wall_s'] >= 0.39                 # 0.02 s simulated at 0.05 x real time
    assert _by_topic(recorded['dist']) == _by_topic(res.bag)


def test_replay_into_another_controller_cli(recorded, tmp_path):
    # open-loop re-evaluation of another LLRF (PI instead of ADRC) on the recorded probe
    out = tmp_path / 'pi'
    p = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'replay',
                        str(recorded['dist']), '--into', 'llrf', '--set',
                        'llrf_node.algorithm=pi', '--out', str(out), '--quiet'],
                       env=H.env(102), capture_output=True, text=True, timeout=90)
    assert p.returncode == 0, p.stdout + p.stderr
    assert '/llrf/drive: 2000 answers' in p.stdout
    doc = json.loads((out / 'replay.json').read_text())
    assert doc['comparison']['replayed'] == 2000 and not doc['comparison']['all_identical']
    a, b = _by_topic(recorded['dist']), _by_topic(out / 'bag')
    assert {t: v for t, v in a.items() if t != T.DRIVE} == \
        {t: v for t, v in b.items() if t != T.DRIVE}
    assert [t for _, t, _ in a[T.DRIVE]] == [t for _, t, _ in b[T.DRIVE]]
    assert a[T.DRIVE] != b[T.DRIVE]
    prov = bag_info(out / 'bag')['metadata']['run_provenance']
    assert 'algorithm: pi' in prov['resolved_parameters']
    # vcav report labels the replay with the controller that ran in it, not the source's
    src_desc = bag_info(recorded['dist'])['metadata']['run_provenance']['description']
    rep = out / 'rep'
    r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'report', str(out / 'bag'),
                        '--out', str(rep), '--no-figures', '--quiet'],
                       env=H.env(102), capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    desc = json.loads((rep / 'metrics.json').read_text())['description']
    assert desc.startswith('RF PI replayed open loop') and src_desc in desc, desc
    assert 'open-loop replay into the llrf controller' in r.stderr


def test_sigterm_on_vcav_run_distributed_finalises_the_bag(tmp_path):
    out = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine', 'distributed',
           '--duration', '5', '--out', str(out), '--no-open-loop', '--no-figures', '--quiet']
    p = subprocess.Popen(cmd, env=H.env(103), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    log = out / 'distributed' / 'logs' / 'cavity_node.log'
    try:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and 'discovery done' not in (
                log.read_text() if log.exists() else ''):
            time.sleep(0.1)
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)
        text, _ = p.communicate(timeout=40)
    finally:
        H.kill(p)
    assert p.returncode == 130, text
    assert 'interrupted' in text and 'Traceback' not in text
    info = bag_info(out / 'bag')                  # finalised: summary and metadata.yaml
    assert info['has_metadata_yaml']
    st = info['metadata']['run_status']
    assert st['status'] == 'interrupted' and 'SIGTERM' in st['reason']
    counts = {t: v['count'] for t, v in info['topics'].items()}
    steps = int(st['steps_recorded'])
    assert 0 < steps < 500000
    # complete steps, and the samples of the steps the master ran ahead of the tuner's answers
    # (at most the piezo delay in whole samples, + the step in flight)
    ahead = piezo_lead_of(load_scenario(5)) + 1
    assert all(steps <= counts[t] <= steps + ahead for t in PER_STEP), (steps, counts)
    # every process of the run is gone
    ps = subprocess.run(['pgrep', '-f', str(out)], capture_output=True, text=True)
    assert ps.stdout.strip() == '', ps.stdout


BAD_INPUTS = ('missing', 'random_bytes', 'truncated', 'garbage_metadata', 'empty_dir',
              'not_a_run')


def _bad_input(kind, tmp_path, good):
    p = tmp_path / kind
    if kind == 'missing':
        return p
    if kind == 'random_bytes':
        p = tmp_path / 'random.mcap'
        p.write_bytes(os.urandom(5000))
    elif kind == 'truncated':
        p.mkdir()
        src = next(good.glob('*.mcap'))
        data = src.read_bytes()
        (p / src.name).write_bytes(data[:len(data) // 2])
        shutil.copy(good / 'metadata.yaml', p / 'metadata.yaml')
    elif kind == 'garbage_metadata':
        p.mkdir()
        (p / 'metadata.yaml').write_text(': [unbalanced\n\x00')
    elif kind == 'empty_dir':
        p.mkdir()
    elif kind == 'not_a_run':          # a valid bag, but not of a run (no /cavity/probe)
        from virtual_cavity.storage.bag import BagWriter, encode_clock
        with BagWriter(p) as w:
            w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
            w.write('/clock', encode_clock(0, 0), 0)
    return p


def test_malformed_input_is_a_clear_error_exit_2_never_a_traceback(recorded, tmp_path, capsys):
    from virtual_cavity.cli import main
    good = recorded['inproc']
    inputs = {k: _bad_input(k, tmp_path, good) for k in BAD_INPUTS}
    commands = (['bag', 'info'], ['report'], ['replay'])
    # every command on every input, in this process
    for kind, path in inputs.items():
        for cmd in commands:
            if kind == 'not_a_run' and cmd == ['bag', 'info']:
                continue                     # a valid bag: bag info shows it
            rc = main(cmd + [str(path)] + (['--out', str(tmp_path / 'o')] if cmd != ['bag', 'info']
                                           else []))
            err = capsys.readouterr().err
            assert rc == 2, (kind, cmd, err)
            assert err.startswith('vcav: error:') and len(err.strip().splitlines()) <= 3, err
    # and as the user runs them: a subprocess each on the truncated recording and the foreign file
    for kind in ('truncated', 'random_bytes'):
        for cmd in commands:
            p = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli'] + cmd
                               + [str(inputs[kind])], capture_output=True, text=True, timeout=60,
                               env=H.env(104))
            assert p.returncode == 2, (kind, cmd, p.stderr)
            assert 'Traceback' not in p.stderr and p.stderr.startswith('vcav: error:'), p.stderr
            assert str(inputs[kind]) in p.stderr


@pytest.mark.skipif(not hasattr(os, 'SCHED_IDLE'), reason='Linux only')
def test_recorder_threads_go_under_sched_idle():
    # the recorder takes only the CPU time the lockstep leaves idle: every thread of its
    # process (the DDS threads too) is put under SCHED_IDLE.  The child measures, then puts its
    # threads back under SCHED_OTHER before it prints and exits: under SCHED_IDLE beside two
    # busy processes its exit starved (a loaded suite run timed out after 60 s)
    code = textwrap.dedent("""
        import os, threading
        from virtual_cavity.ros.recorder_node import _sched_idle
        ev = threading.Event()
        t = threading.Thread(target=ev.wait)
        t.start()
        tasks = lambda: [int(x) for x in os.listdir('/proc/self/task')]
        before = [os.sched_getscheduler(x) for x in tasks()]
        _sched_idle()
        after = [os.sched_getscheduler(x) for x in tasks()]
        for x in tasks():
            try:
                os.sched_setscheduler(x, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        ev.set()
        print(before.count(os.SCHED_IDLE), after.count(os.SCHED_IDLE), len(after))
    """)
    p = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    # every thread: the main one, the one started here, and the threads of what the module
    # imports (the BLAS pool of numpy, ...)
    before, after, n = map(int, p.stdout.split())
    assert before == 0 and after == n >= 2


def test_recorder_gives_up_after_its_start_and_idle_timeouts():
    from types import SimpleNamespace

    from virtual_cavity.ros.recorder_node import RecorderNode

    rec = SimpleNamespace(own={'idle_timeout_s': 10.0, 'start_timeout_s': 0.0})
    timed_out = RecorderNode._timed_out
    assert timed_out(rec, 10.0, True) == '' and timed_out(rec, 1e9, False) == ''  # 0 = never
    assert timed_out(rec, 10.5, True) == ('recorder_node: no message for 10 s (idle_timeout_s): '
                                          'the time master is gone')
    rec.own['start_timeout_s'] = 2.5
    assert timed_out(rec, 2.5, False) == ''
    assert timed_out(rec, 3.0, False) == 'recorder_node: no message within 2.5 s (start_timeout_s)'

"""Faults and bad input of the in-process engine and the commands that read recordings (issue 5);
no ROS 2 needed (the distributed faults are in ``test_faults.py``).

* SIGTERM on an in-process ``vcav run``: exit 130, the bag finalised as interrupted, metrics.json
  and series.npz hold the steps done, bit for bit the in-process engine's;
* out-of-range piezo commands clipped and counted into metrics.json and the bag's run status;
* bad files (missing, random bytes, text, a foreign MCAP, truncated, empty, garbage metadata, ...)
  for every vcav command that reads a recording: a clear error (exit 2, one line naming the file
  and, for ``run``, the field), no traceback; or, where the file is usable, exit 0.
"""
import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from virtual_cavity.cli import main as vcav
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.storage.bag import bag_info

import ros_helpers as H


def check_interrupted_outputs(out, sc, at_least):
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'interrupted' and 'Ctrl-C or SIGTERM' in doc['reason'], doc
    n = doc['metrics']['n_samples']
    assert n >= at_least and n < int(round(sc.run.duration_s / sc.plant.ts_s))
    ser = np.load(out / 'series.npz')
    assert len(ser['probe']) == n and np.all(np.isfinite(ser['probe']))
    # the samples are the run's own: the in-process engine's first ones, bit for bit
    ref = run_inprocess(sc, min(n, 2000) * 1e-5).series
    assert np.array_equal(ser['probe'][:len(ref)], ref.probe)
    assert np.array_equal(ser['piezo_v'][:len(ref)], ref.piezo_v)
    return doc


@pytest.mark.slow
def test_sigterm_on_an_inprocess_vcav_run_keeps_its_outputs(tmp_path):
    out = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine', 'inprocess',
           '--duration', '20', '--out', str(out), '--no-open-loop', '--quiet']
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    # the bag's first chunks on disk: the run is in its loop
    assert H.wait_for_text(out / 'params.yaml', 'ros__parameters', 60, p)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not list((out / 'bag').glob('*.mcap')):
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    _, err = H.finish(p, 60)
    assert p.returncode == 130, err
    assert 'interrupted' in err and 'finalised' in err and 'Traceback' not in err, err
    st = bag_info(out / 'bag')['metadata']['run_status']
    assert st['status'] == 'interrupted'
    doc = check_interrupted_outputs(out, load_scenario(5), at_least=1000)
    assert doc['metrics']['n_samples'] == int(st['steps_recorded'])


@pytest.mark.slow
def test_clipped_piezo_count_reaches_metrics_and_the_inprocess_bag(tmp_path, capsys):
    out = tmp_path / 'clip'
    rc = vcav(['run', '5', '--engine', 'inprocess', '--duration', '0.02', '--out', str(out),
               '--no-figures', '--no-open-loop', '--quiet', '--set', 'tuner_node.enable_s=0',
               '--set', 'piezo.v_max=0.5', '--set', 'piezo.v_min=-0.5',
               '--set', 'run.saturation_limit_s=0', '--set', 'run.saturation_fraction=1'])
    capsys.readouterr()
    doc = json.loads((out / 'metrics.json').read_text())
    assert rc == 0 and doc['status'] == 'completed'
    n = doc['piezo_clip_count']
    assert n > 0
    st = bag_info(out / 'bag')['metadata']['run_status']
    assert f'piezo command at or beyond its voltage limits on {n} steps' in st['reason'], st


# ------------------------------------------------------------------------------------------
# bad files, for every command that reads a recording

FILE_KINDS = ('missing', 'random_bytes', 'text_file', 'foreign_mcap', 'truncated_dir',
              'truncated_file', 'empty_dir', 'garbage_metadata', 'metadata_without_mcap',
              'not_a_run', 'mcap_without_metadata_yaml')
#: what each command gives (exit code) where it is not 2 (a clear error)
FILE_OK = {('truncated_dir', 'bag recover'): 0, ('truncated_file', 'bag recover'): 0,
           ('not_a_run', 'bag info'): 0, ('not_a_run', 'bag recover'): 0,
           ('mcap_without_metadata_yaml', 'bag info'): 0,
           ('mcap_without_metadata_yaml', 'report'): 0,
           ('mcap_without_metadata_yaml', 'bag recover'): 0,
           ('mcap_without_metadata_yaml', 'run'): 0}


def _bad_file(kind, d, good):
    from virtual_cavity.storage.bag import BagWriter, encode_clock
    src = next(good.glob('*.mcap'))
    data = src.read_bytes()
    p = d / kind
    if kind == 'random_bytes':
        p = d / 'random.mcap'
        p.write_bytes(np.random.default_rng(1).bytes(5000))
    elif kind == 'text_file':
        p = d / 'notes.txt'
        p.write_text('not a recording\n')
    elif kind == 'foreign_mcap':         # a valid MCAP file, but not a ROS 2 bag
        from mcap.writer import Writer
        p = d / 'foreign.mcap'
        with open(p, 'wb') as f:
            w = Writer(f)
            w.start(profile='', library='someone else')
            sid = w.register_schema(name='x', encoding='jsonschema', data=b'{}')
            cid = w.register_channel(topic=T.PROBE, message_encoding='json', schema_id=sid)
            w.add_message(channel_id=cid, log_time=0, data=b'{}', publish_time=0)
            w.finish()
    elif kind == 'truncated_dir':
        p.mkdir()
        (p / src.name).write_bytes(data[:len(data) // 2])
        shutil.copy(good / 'metadata.yaml', p / 'metadata.yaml')
    elif kind == 'truncated_file':
        p = d / 'truncated.mcap'
        p.write_bytes(data[:len(data) // 2])
    elif kind == 'empty_dir':
        p.mkdir()
    elif kind == 'garbage_metadata':
        p.mkdir()
        (p / 'metadata.yaml').write_text(': [unbalanced\n\x00')
    elif kind == 'metadata_without_mcap':
        p.mkdir()
        shutil.copy(good / 'metadata.yaml', p / 'metadata.yaml')
    elif kind == 'not_a_run':
        with BagWriter(p) as w:
            w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
            w.write('/clock', encode_clock(0, 0), 0)
    elif kind == 'mcap_without_metadata_yaml':
        p.mkdir()
        shutil.copy(src, p / src.name)
    return p


@pytest.mark.slow
def test_bad_files_give_a_clear_error_from_every_command(tmp_path, capsys):
    # 0.15 s: several of vcav run's 4 MiB chunks, so that half of the file holds complete ones
    assert vcav(['run', '5', '--engine', 'inprocess', '--duration', '0.15', '--out',
                 str(tmp_path / 'good'), '--no-figures', '--no-open-loop', '--quiet']) == 0
    good = tmp_path / 'good' / 'bag'
    d = tmp_path / 'inputs'
    d.mkdir()
    inputs = {k: _bad_file(k, d, good) for k in FILE_KINDS}
    commands = {
        'bag info': lambda p, o: ['bag', 'info', str(p)],
        'report': lambda p, o: ['report', str(p), '--out', str(o), '--no-figures'],
        'replay': lambda p, o: ['replay', str(p), '--into', 'llrf', '--out', str(o), '--quiet'],
        'bag recover': lambda p, o: ['bag', 'recover', str(p), '--out', str(o)],
        'run': lambda p, o: ['run', '5', '--engine', 'inprocess', '--duration', '0.005', '--out',
                             str(o), '--no-figures', '--no-open-loop', '--no-bag', '--quiet',
                             '--set', 'microphonics.source=bag',
                             '--set', f'microphonics.bag_path={p}'],
    }
    capsys.readouterr()
    seen = {}
    for kind, path in inputs.items():
        for name, argv in commands.items():
            if kind == 'mcap_without_metadata_yaml' and name == 'replay':
                continue                 # a readable recording: replayed elsewhere (ROS)
            o = tmp_path / 'o' / f'{kind}_{name.replace(" ", "_")}'
            rc = vcav(argv(path, o))
            err = capsys.readouterr().err
            want = FILE_OK.get((kind, name), 2)
            seen[kind, name] = rc
            assert rc == want, (kind, name, rc, err)
            if want == 2:
                assert err.startswith('vcav: error:') and len(err.strip().splitlines()) <= 3, \
                    (kind, name, err)
                assert str(path) in err, (kind, name, err)
                assert 'Traceback' not in err
                if name == 'run':
                    assert 'microphonics.bag_path' in err, err
    assert len(seen) == len(FILE_KINDS) * len(commands) - 1
    # the recovered truncated recording is a valid bag again
    assert bag_info(tmp_path / 'o' / 'truncated_dir_bag_recover')['topics'][T.PROBE]['count'] > 0
    # and as the user runs it: the entry point, no traceback
    p = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'bag', 'recover',
                        str(inputs['foreign_mcap']), '--out', str(tmp_path / 'o' / 'sub')],
                       capture_output=True, text=True, timeout=60, env=H.env(159))
    assert p.returncode == 2 and p.stderr.startswith('vcav: error:') \
        and 'Traceback' not in p.stderr, p.stderr
    assert 'not a ROS 2 bag' in p.stderr


@pytest.mark.slow
def test_bad_replay_options_are_a_clear_error(tmp_path, capsys):
    """Each bad option of vcav replay: exit 2 and one line naming it (it was a TypeError
    traceback, exit 1, for three of them)."""
    from virtual_cavity.orchestration.availability import ros2_missing

    good = tmp_path / 'good'
    assert vcav(['run', '5', '--engine', 'inprocess', '--duration', '0.005', '--out', str(good),
                 '--no-figures', '--no-open-loop', '--quiet']) == 0
    params = tmp_path / 'ts.yaml'
    params.write_text('/**:\n  ros__parameters:\n    ts_s: 2.0e-5\n')
    cases = [(['--real-time-factor', '-1'], '--real-time-factor -1.0: must be >= 0'),
             (['--domain', '999'], '--domain 999: must be 0..232'),
             (['--set', 'kp=1e-6'], '--params / --set configure the controller of --into')]
    if ros2_missing() is None:
        cases.append((['--into', 'llrf', '--params', str(params)],
                      f'{params}: ts_s: the parameters have 2e-05 s, the recording 1e-05 s'))
    capsys.readouterr()
    for extra, text in cases:
        rc = vcav(['replay', str(good / 'bag'), '--out', str(tmp_path / 'r'), '--quiet', *extra])
        err = capsys.readouterr().err
        assert rc == 2 and f'vcav: error: {text}' in err and 'Traceback' not in err, (extra, err)

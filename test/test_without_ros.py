"""The command line without ROS 2: ``vcav run --engine inprocess`` and ``vcav report`` work with
rclpy and the ROS message packages made unimportable in the ``vcav`` process (a user of the
in-process engine needs no ROS 2 install), and none of them is loaded; ``vcav replay`` refuses a
bad recording before it needs ROS 2, and the commands that start nodes say that ROS 2 is
missing."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from test_layers import ROS_MODULES

ROOT = Path(__file__).resolve().parent.parent

RUN_WITHOUT_ROS = r'''
import sys
class NoRos:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in %r:
            raise ModuleNotFoundError(f'{name} is made unimportable by test_without_ros', name=name)
        return None
sys.meta_path.insert(0, NoRos())
from virtual_cavity.cli import main
rc = main(sys.argv[1:])
print('loaded ROS modules:', sorted(m for m in sys.modules if m.split('.')[0] in %r))
sys.exit(rc)
'''


def _vcav(*argv: str) -> subprocess.CompletedProcess:
    code = RUN_WITHOUT_ROS % (ROS_MODULES, ROS_MODULES)
    return subprocess.run([sys.executable, '-c', code, *argv], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


@pytest.mark.slow
def test_inprocess_run_and_report_need_no_ros(tmp_path):
    out = tmp_path / 'run'
    r = _vcav('run', '5', '--engine', 'inprocess', '--duration', '0.01', '--out', str(out),
              '--no-figures', '--quiet')
    assert r.returncode == 0, r.stderr[-3000:]
    assert 'loaded ROS modules: []' in r.stdout
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'completed' and doc['metrics']['n_samples'] == 1000
    r = _vcav('report', str(out / 'bag'), '--out', str(tmp_path / 'report'), '--no-figures')
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / 'report' / 'metrics.json').read_text())
    assert rep['metrics']['n_samples'] == 1000



@pytest.mark.slow
def test_a_bad_recording_is_refused_by_replay_before_it_needs_ros(tmp_path):
    bad = tmp_path / 'notes.txt'
    bad.write_text('not a recording\n')
    r = _vcav('replay', str(bad), '--into', 'llrf', '--out', str(tmp_path / 'o'), '--quiet')
    assert r.returncode == 2, r.stderr[-3000:]
    assert r.stderr.startswith('vcav: error:') and str(bad) in r.stderr, r.stderr
    assert 'Traceback' not in r.stderr and 'loaded ROS modules: []' in r.stdout


@pytest.mark.slow
def test_the_commands_that_start_nodes_say_ros_2_is_missing(tmp_path):
    """--engine distributed and vcav replay of a good recording: exit 2, one line naming rclpy
    and the install, before any node starts."""
    r = _vcav('run', '5', '--engine', 'distributed', '--duration', '0.01', '--out',
              str(tmp_path / 'd'), '--no-figures', '--quiet')
    assert r.returncode == 2, r.stderr[-3000:]
    assert r.stderr.startswith('vcav: error:') and 'rclpy' in r.stderr and ".[ros]" in r.stderr
    assert 'Traceback' not in r.stderr and not (tmp_path / 'd' / 'distributed').exists()
    good = tmp_path / 'good'
    assert _vcav('run', '5', '--engine', 'inprocess', '--duration', '0.005', '--out', str(good),
                 '--no-figures', '--no-open-loop', '--quiet').returncode == 0
    r = _vcav('replay', str(good / 'bag'), '--into', 'llrf', '--out', str(tmp_path / 'r'),
              '--quiet')
    assert r.returncode == 2 and 'rclpy' in r.stderr and 'Traceback' not in r.stderr, r.stderr

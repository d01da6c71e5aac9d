"""The ROS 2 launch file launch/virtual_cavity.launch.py.

Its own logic (launch arguments -> the nodes and their parameters) runs everywhere: it must be
the distributed engine's plan (``plan_launch`` of the orchestration, the same as ``vcav run
--engine distributed``).  The launch description itself runs where ``launch_ros`` is
importable (a ROS 2 install); elsewhere that test is skipped by name."""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import ros_helpers as H
from virtual_cavity.sim.config import ConfigError, load_scenario, to_sections
from virtual_cavity.lockstep import topics as T

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / 'launch' / 'virtual_cavity.launch.py'


def _launch_module():
    spec = importlib.util.spec_from_file_location('virtual_cavity_launch', LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_arguments_become_the_distributed_plan(tmp_path):
    mod = _launch_module()
    sc, plan, nodes = mod.resolve({'scenario': '2', 'duration_s': '0.003', 'out': str(tmp_path)})
    assert [n.name for n in nodes] == ['llrf_node', 'tuner_node', 'cavity_node']
    assert sc.run.duration_s == 0.003 and sc.name == '2'
    # the parameter file is the resolved scenario (as vcav run writes it), the duration included
    want = to_sections(load_scenario(2, {'run.duration_s': 0.003}))
    assert yaml.safe_load(Path(plan.params_file).read_text()) == want
    assert yaml.safe_load((tmp_path / 'params.yaml').read_text()) == want
    cav = nodes[-1].params
    assert cav['controllers'] == ['llrf', 'tuner'] and cav['bag'] == str(tmp_path / 'bag')
    assert cav['out_dir'] == str(tmp_path / 'distributed') and cav['real_time'] is False
    assert cav['reply_timeout_s'] == 10.0
    # the controllers wait for the cavity node's discovery, then give up after the reply timeout
    for n in nodes[:2]:
        assert n.params['idle_timeout_s'] == 10.0 + 10.0
        assert n.params['start_timeout_s'] > cav['discovery_timeout_s']
    assert {n.module for n in nodes} == {'llrf_controller.node', 'tuner_controller.node',
                                         'virtual_cavity.ros.cavity_node'}


def test_external_roles_are_left_to_the_user(tmp_path):
    mod = _launch_module()
    _, _, nodes = mod.resolve({'scenario': '5', 'out': str(tmp_path), 'external': 'llrf',
                               'reply_timeout_s': '4'})
    assert [n.name for n in nodes] == ['tuner_node', 'cavity_node']
    # the cavity node still waits for both roles (the user's llrf node answers on /llrf/drive)
    assert nodes[-1].params['controllers'] == ['llrf', 'tuner']
    assert nodes[-1].params['reply_timeout_s'] == 4.0
    assert T.ROLES['llrf'][1] == '/llrf/drive'


@pytest.mark.parametrize('values, word', [
    ({'duration_s': '-1'}, 'duration_s'),
    ({'duration_s': 'abc'}, 'duration_s'),
    ({'external': 'cavity'}, 'external role'),
])
def test_bad_arguments_name_the_argument(tmp_path, values, word):
    mod = _launch_module()
    with pytest.raises(ValueError, match=word):
        mod.resolve({'scenario': '5', 'out': str(tmp_path), **values})


def test_bad_scenario_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError):
        _launch_module().resolve({'scenario': str(tmp_path / 'none.yaml'), 'out': str(tmp_path)})


def test_the_launch_file_is_installed():
    text = (ROOT / 'setup.py').read_text()
    assert "'share/' + package_name + '/launch'" in text and 'launch/*.launch.py' in text
    xml = (ROOT / 'package.xml').read_text()
    assert '<exec_depend>launch</exec_depend>' in xml
    assert '<exec_depend>launch_ros</exec_depend>' in xml


_RUN = """
import sys
from launch import LaunchDescription, LaunchService
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
ls = LaunchService()
ls.include_launch_description(LaunchDescription([IncludeLaunchDescription(
    PythonLaunchDescriptionSource(sys.argv[1]), launch_arguments=dict(
        a.split(':=', 1) for a in sys.argv[2:]).items())]))
sys.exit(ls.run())
"""


@pytest.mark.ros
@pytest.mark.slow
def test_launch_description_runs_the_scenario(tmp_path):
    """The launch description under launch's LaunchService (what ``ros2 launch`` runs): exit
    0, the bag in <out>/bag, metrics.json, and the series bit-identical to the in-process
    engine; a run that cannot start exits non-zero."""
    pytest.importorskip('launch_ros', reason='launch_ros is not installed (a ROS 2 install): '
                                             'the launch description is not run')
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.sim.series import Series
    from virtual_cavity.storage.bag import bag_info

    out = tmp_path / 'run'
    env = H.env(217)
    env['ROS_LOG_DIR'] = str(tmp_path / 'roslog')
    p = subprocess.run([sys.executable, '-c', _RUN, str(LAUNCH_FILE), 'scenario:=5',
                        'duration_s:=0.003', f'out:={out}', 'figures:=false'],
                       env=env, capture_output=True, text=True, timeout=240,
                       start_new_session=True)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'completed' and doc['engine'] == 'distributed'
    info = bag_info(out / 'bag')
    assert info['topics'][T.PROBE]['count'] == 300
    ref = run_inprocess(load_scenario(5), 0.003)
    assert Series.load(out / 'series.npz').equal(ref.series)
    bad = subprocess.run([sys.executable, '-c', _RUN, str(LAUNCH_FILE), 'scenario:=5',
                          'duration_s:=-1', f'out:={tmp_path / "bad"}'],
                         env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and 'duration_s' in bad.stdout + bad.stderr

"""Packaging: `colcon build` of the repository gives an ament_python install that runs."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]


def _colcon():
    exe = shutil.which('colcon') or str(Path(sys.executable).with_name('colcon'))
    return exe if Path(exe).exists() else None


@pytest.mark.skipif(_colcon() is None, reason='colcon is not installed (pip install .[test])')
def test_colcon_build_installs_the_ament_package_and_a_node_runs(tmp_path):
    pytest.importorskip('rclpy')
    env = dict(os.environ)
    r = subprocess.run([_colcon(), 'build', '--base-paths', str(REPO),
                        '--build-base', str(tmp_path / 'build'),
                        '--install-base', str(tmp_path / 'install')],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    pkg = tmp_path / 'install' / 'virtual_cavity'
    lib = pkg / 'lib' / 'virtual_cavity'
    for exe in ('cavity_node', 'llrf_node', 'tuner_node', 'epics_node', 'cryomodule_node',
                'cryomodule_controllers'):
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), exe
    share = pkg / 'share'
    assert (share / 'virtual_cavity' / 'package.xml').is_file()
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'virtual_cavity').is_file()
    configs = sorted(p.name for p in (share / 'virtual_cavity' / 'config').glob('*.yaml'))
    assert 'plant.yaml' in configs and 'scenario5.yaml' in configs
    # the epics_node's access-security file and the Phoebus display (docs/epics.md), and the
    # default access file as package data beside its module
    epics = share / 'virtual_cavity' / 'epics'
    assert (epics / 'vcav.acf').is_file() and (epics / 'cavity.bob').is_file()
    assert next(pkg.glob('lib/python3*/site-packages/virtual_cavity/epics/vcav.acf')).is_file()

    # start cavity_node from the install tree (as `ros2 run` would, with the install's
    # site-packages first and the ament prefix set), open loop for 300 steps
    site = next(pkg.glob('lib/python3*/site-packages'))
    run_env = dict(env, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(pkg),
                   ROS_DOMAIN_ID='59', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    out = tmp_path / 'out'
    scenario = share / 'virtual_cavity' / 'config' / 'scenario5.yaml'
    plant = share / 'virtual_cavity' / 'config' / 'plant.yaml'
    cmd = [str(lib / 'cavity_node'), '--ros-args', '--params-file', str(plant),
           '--params-file', str(scenario), '-p', 'controllers:=none',
           '-p', 'run.duration_s:=0.003', '-p', f'out_dir:={out}', '-p', 'linger_s:=0.0']
    # (the install tree's kernels are other files to numba: a cold compile of the lockstep
    # kernels, 4-5 s idle; 27-31 s, and over 120 s at load 12, while a lockstep node also
    # compiled the real-time loop's calls)
    r = subprocess.run(cmd, env=run_env, capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / 'cavity_run.json').read_text())
    assert summary['status'] == 'completed' and summary['steps'] == 300
    assert (out / 'series.npz').is_file()
    # it ran the installed code, not the source tree
    r = subprocess.run([sys.executable, '-c', 'import virtual_cavity; print(virtual_cavity.__file__)'],
                       env=run_env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert str(site) in r.stdout

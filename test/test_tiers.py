"""The test tiers (pytest.ini, docs/testing.md): the markers are registered, and the rclpy
oracles (rclpy.serialization, rclpy.time: the CDR and stamp tests of test_bag and
test_ros_lockstep) are not skipped where rclpy is installed."""
import configparser
import importlib
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_markers_are_registered():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'pytest.ini')
    names = {line.split(':')[0].strip() for line in cfg['pytest']['markers'].splitlines()
             if line.strip()}
    assert {'ros', 'slow'} <= names


@pytest.mark.skipif(importlib.util.find_spec('rclpy') is None,
                    reason='rclpy is not installed (pip install .[ros]): its oracles skip')
def test_rclpy_oracles_run_where_rclpy_is_installed():
    """rclpy is installed: the modules the oracle tests importorskip must import, so that a
    broken install (a missing shared library, a wrong Python) fails here instead of quietly
    skipping the byte-identity tests."""
    for name in ('rclpy', 'rclpy.serialization', 'rclpy.time', 'geometry_msgs.msg',
                 'rosgraph_msgs.msg', 'std_msgs.msg'):
        try:
            importlib.import_module(name)
        except Exception as e:        # noqa: BLE001 - any failure is the finding
            pytest.fail(f'rclpy is installed but {name} does not import ({type(e).__name__}: '
                        f'{e}): the rclpy oracle tests would be skipped')

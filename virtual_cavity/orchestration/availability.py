"""Whether this Python has ROS 2 (rclpy), which the distributed engine and the replay need.

The in-process engine, ``vcav report``, ``vcav bag`` and ``vcav sweep`` run without it; the
commands that start ROS 2 nodes ask :func:`ros2_missing` first, so that a missing install is one
clear line instead of a node's traceback.
"""
from __future__ import annotations

import importlib.util

#: how to get the ROS 2 Jazzy wheels into this environment (README, "Install"; docs/index.md)
INSTALL_HINT = "pip install -e '.[ros]' (the ros-jazzy-* wheels, Python 3.11)"


def ros2_missing() -> str | None:
    """Why ROS 2 nodes cannot run from this Python (rclpy not importable), or None if they can."""
    try:
        spec = importlib.util.find_spec('rclpy')
    except (ImportError, ValueError) as e:
        return f'rclpy cannot be imported ({e}); {INSTALL_HINT}'
    if spec is None:
        return f'rclpy (ROS 2 Jazzy) is not installed; {INSTALL_HINT}'
    return None

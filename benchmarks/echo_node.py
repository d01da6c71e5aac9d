"""The benchmark's controller nodes: the production llrf_node / tuner_node plus an echo.

The round-trip baselines of ``benchmarks/ros_lockstep.py`` (measured by the benchmark's cavity
node, ``benchmarks/pingpong_node.py``) need the controller processes to echo a ping: each of
these nodes is the production controller node of its role (``llrf_controller.node``,
``tuner_controller.node``: same parameters, same lockstep answers, same wait set) that also
publishes every message of ``/lockstep/<role>/ping`` back, unchanged and without computation,
on ``/lockstep/<role>/pong``.  The echo is an extra input of the node's sample loop
(``ControllerNode.add_input``), so a ping is taken by the same wait set as a sample.

The ping/pong topics are the benchmark's, not part of the topic contract
(``virtual_cavity.lockstep.topics``): a third-party controller never sees them.

Run by ``run_distributed(node_modules=ECHO_MODULES)``: ``python -m benchmarks.llrf_echo_node``
and ``python -m benchmarks.tuner_echo_node`` (the same command line as the production nodes).
"""
from __future__ import annotations

import sys

from geometry_msgs.msg import Vector3Stamped

import llrf_controller.node
import tuner_controller.node
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.node_process import run_main

#: the production node module of each role
PRODUCTION = {'llrf': llrf_controller.node, 'tuner': tuner_controller.node}
#: the baseline topics by role: (ping, pong); Vector3Stamped, the samples' QoS
PING_PONG = {
    'llrf': ('/lockstep/llrf/ping', '/lockstep/llrf/pong'),
    'tuner': ('/lockstep/tuner/ping', '/lockstep/tuner/pong'),
}
#: ``python -m`` name of the echoing node of each role (run_distributed's node_modules)
ECHO_MODULES = {'llrf': 'benchmarks.llrf_echo_node', 'tuner': 'benchmarks.tuner_echo_node'}


def add_echo(ctrl, role: str) -> None:
    """Make the controller node ``ctrl`` (a ControllerNode of ``role``) echo its role's pings."""
    ping, pong = PING_PONG[role]
    pub = ctrl.node.create_publisher(Vector3Stamped, pong, Q.sample_qos())
    ctrl.add_input(ping, pub.publish)


def main(role: str, args=None) -> int:
    """Run the production controller node of ``role`` with the echo."""
    production = PRODUCTION[role]

    def body(argv):
        ctrl = production.make_node()
        add_echo(ctrl, role)
        return ctrl.spin()

    body.__doc__ = (f'{role}_echo_node: the production {production.NODE_NAME} that also echoes '
                    f'{PING_PONG[role][0]} on {PING_PONG[role][1]} (the benchmark\'s baselines).'
                    f'\n\nusage: python -m {ECHO_MODULES[role]} --ros-args --params-file FILE '
                    '[-p name:=value ...]\n')
    return run_main(body, args)


if __name__ == '__main__':
    sys.exit('run benchmarks.llrf_echo_node or benchmarks.tuner_echo_node')

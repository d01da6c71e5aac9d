"""llrf_node: the RF field controller as a ROS 2 node (thin adapter; see virtual_cavity.lockstep.topics).

Subscribes ``/cavity/probe`` (x = I, y = Q [V]); answers every sample on ``/llrf/drive``
(x = I, y = Q [drive units]) with the stamp of the probe sample it answers.  When its quench
detector trips it publishes the event on ``/llrf/events`` (std_msgs/String, latched) and
answers a drive of 0 from then on.  The algorithm is
``llrf_controller.make_controller`` with the node's parameters (section ``llrf_node`` of the
parameter file: ``algorithm: pi | adrc`` and the other LlrfParams fields) and the shared plant
parameters (section ``/**``).
"""
from __future__ import annotations

import sys

from virtual_cavity.paramspec import live_used

NODE_NAME = 'llrf_node'


def build(sc):
    """compute(k, probe_i, probe_q, _) -> (drive_i, drive_q, 0.0), as the in-process engine."""
    # local: the controllers, their numba kernels and scipy load after the rclpy node is in
    # the ROS graph (virtual_cavity.ros.node_process; docs/nodes.md)
    import llrf_controller
    from virtual_cavity.model.plant import b0_per_s

    p = sc.plant
    ctrl = llrf_controller.make_controller(sc.llrf, p.ts_s, b0_per_s(p), plant=p)
    ts_s = p.ts_s
    step = ctrl.step
    tripped = [False]
    events: list[str] = []

    def compute(k, x, y, z):
        di, dq = step(k * ts_s, x, y)
        if not tripped[0] and di == 0.0 and dq == 0.0:
            t_trip = llrf_controller.quench.trip_time_s(ctrl)
            if t_trip is not None:
                tripped[0] = True
                events.append(f'quench detected at t = {t_trip:.6f} s (estimated QL below '
                              f'{sc.llrf.quench_ql_ratio:g} x nominal): drive switched off')
        return float(di), float(dq), 0.0

    def retune(sc2):
        """Apply the live parameters of ``sc2`` (gains, set point) from the next step: the
        controller's parameters are rebuilt, its state (integrators, observer) is kept."""
        new = llrf_controller.make_controller(sc2.llrf, p.ts_s, b0_per_s(p), plant=p)
        ctrl.prm[:] = new.prm

    # published on /llrf/events (latched) and logged by the node (common_node.ControllerNode)
    compute.events = events
    compute.retune = retune
    compute.live = live_parameters(sc)
    return compute


def live_parameters(sc) -> tuple[str, ...]:
    """The parameters ``ros2 param set`` changes during a run for this node's algorithm."""
    return live_used(sc.llrf)      # declared with the fields (llrf_controller.params)


def make_node():
    """The node (``virtual_cavity.ros.common_node.ControllerNode``), built from the parsed ROS
    arguments and ready to :meth:`spin`.  Its rclpy node is created first, and is in the ROS
    graph while the rest loads (``virtual_cavity.ros.node_process.early_node``)."""
    # local: rclpy only when the node runs (build() and --help work without ROS 2)
    from virtual_cavity.ros.node_process import early_node

    node = early_node(NODE_NAME)
    # local: the node's machinery after its rclpy node is in the graph (docs/nodes.md)
    from virtual_cavity.ros.common_node import ControllerNode

    return ControllerNode('llrf', NODE_NAME, build, node=node)


def _body(argv):
    """llrf_node: RF field controller of the virtual cavity (ROS 2 node).

usage: llrf_node --ros-args --params-file FILE [-p name:=value ...]

  /cavity/probe -> /llrf/drive, one answer per probe sample, stamp echoed.
  parameters: the llrf_node section (algorithm: pi | adrc, setpoint_v, kp, ki, ...) and the
  shared plant section (/**) of a scenario file; runtime: idle_timeout_s (10.0, exit when no
  sample for that long), start_timeout_s (0.0 = wait for the cavity node forever).
"""
    return make_node().spin()


def main(args=None) -> int:
    # local: rclpy only when the node runs (build() and --help work without ROS 2)
    from virtual_cavity.ros.node_process import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

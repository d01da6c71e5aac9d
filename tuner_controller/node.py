"""tuner_node: the resonance (piezo) controller as a ROS 2 node (thin adapter).

Subscribes ``/cavity/detuning`` (x = measured detuning [Hz]); answers the samples with
``k % rate_divider == 0`` on ``/tuner/piezo`` (x = piezo voltage [V]) with the stamp of the
detuning sample it answers.  The algorithm is ``tuner_controller.make_controller`` with the
node's parameters (section ``tuner_node``: ``algorithm: pi | adrc | none | dadrc | smith_pi``,
``feedforward: aff | kalman | none``, ``rate_divider`` and the other TunerParams fields) and the shared
plant parameters (section ``/**``).
"""
from __future__ import annotations

import sys

import tuner_controller
from tuner_controller import tuner_plant_info
from virtual_cavity.paramspec import live_used

NODE_NAME = 'tuner_node'


def build(sc):
    """compute(k, detuning_hz, _, _) -> (piezo_v, 0.0, 0.0), as the in-process engine."""
    # local: the numba kernels load after the rclpy node is in the ROS graph
    # (virtual_cavity.ros.node_process; docs/nodes.md)
    from tuner_controller.kernels import tuner_step

    p = sc.plant
    div = sc.tuner.rate_divider
    ctrl = tuner_controller.make_controller(sc.tuner, p.ts_s * div, tuner_plant_info(p, div))
    ts_s = p.ts_s
    step = ctrl.step
    # the compiled step loaded now, on copies of the parameters and the state: at the first
    # sample it took 0.35 s, while a real-time run's samples queued unanswered
    tuner_step(ctrl.prm.copy(), ctrl.st.copy(), 0.0, 0.0)

    def compute(k, x, y, z):
        return float(step(k * ts_s, x)), 0.0, 0.0

    def retune(sc2):
        """Apply the live parameters of ``sc2`` (gains) from the next step: the controller's
        parameters are rebuilt (the AFF's path estimate with them), its state is kept."""
        new = tuner_controller.make_controller(sc2.tuner, p.ts_s * div, tuner_plant_info(p, div))
        ctrl.prm[:] = new.prm

    compute.retune = retune
    compute.live = live_parameters(sc)
    return compute


def live_parameters(sc) -> tuple[str, ...]:
    """The parameters ``ros2 param set`` changes during a run for this node's algorithm."""
    return live_used(sc.tuner)     # declared with the fields (tuner_controller.params)


def answers(sc):
    div = sc.tuner.rate_divider
    return lambda k: k % div == 0


def make_node():
    """The node (``virtual_cavity.ros.common_node.ControllerNode``), built from the parsed ROS
    arguments and ready to :meth:`spin`.  Its rclpy node is created first, and is in the ROS
    graph while the rest loads (``virtual_cavity.ros.node_process.early_node``)."""
    # local: rclpy only when the node runs (build() and --help work without ROS 2)
    from virtual_cavity.ros.node_process import early_node

    node = early_node(NODE_NAME)
    # local: the node's machinery after its rclpy node is in the graph (docs/nodes.md)
    from virtual_cavity.ros.common_node import ControllerNode

    return ControllerNode('tuner', NODE_NAME, build, answers, node=node)


def _body(argv):
    """tuner_node: piezo tuner controller of the virtual cavity (ROS 2 node).

usage: tuner_node --ros-args --params-file FILE [-p name:=value ...]

  /cavity/detuning -> /tuner/piezo, one answer every rate_divider samples, stamp echoed.
  parameters: the tuner_node section (algorithm: pi | adrc | none | dadrc | smith_pi,
  feedforward: aff | kalman | none,
  rate_divider, kp, ki, ...) and the shared plant section (/**) of a scenario file; runtime:
  idle_timeout_s (10.0), start_timeout_s (0.0 = wait for the cavity node forever).
"""
    return make_node().spin()


def main(args=None) -> int:
    # local: rclpy only when the node runs (build() and --help work without ROS 2)
    from virtual_cavity.ros.node_process import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

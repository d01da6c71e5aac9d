"""cavity_node: the plant and time master of the lockstep as a ROS 2 node: the process's entry.

It creates the rclpy node first (:func:`virtual_cavity.ros.node_process.early_node`: the node
is in the ROS 2 graph at once) and only then imports the node itself,
:class:`virtual_cavity.ros.cavity_master.CavityNode` (the plant, scipy, the compiled kernels,
the bag writer: most of the start-up), whose module documents it: topics, lockstep, faults,
recording, parameters, exit codes.  The node publishes and subscribes, and serves its
parameters, only once it is built.
"""
from __future__ import annotations

import sys

#: cavity_master.NODE_NAME (that module is imported only once this node exists)
NODE_NAME = 'cavity_node'


def _body(argv):
    """cavity_node: the virtual cavity (plant) and lockstep time master (ROS 2 node).

usage: cavity_node --ros-args --params-file FILE [-p name:=value ...]

  publishes /cavity/probe, /cavity/forward, /cavity/reflected, /cavity/detuning,
  /cavity/detuning_parts (Vector3Stamped, stamp t_k = k Ts), /clock, /cavity/status;
  waits at every step for /llrf/drive (and /tuner/piezo every tuner_rate_divider steps)
  stamped t_k, then advances the plant.
  parameters: the shared section (/**) of a scenario file (plant, run.duration_s, run.seed)
  and runtime ones: controllers, tuner_rate_divider, reply_timeout_s, discovery_timeout_s,
  resend_s, clock_every, real_time_factor, check_every, out_dir,
  linger_s (see the module docstring of virtual_cavity.ros.cavity_master).
"""
    # local: rclpy only when the node runs (--help works without ROS 2)
    from virtual_cavity.ros.node_process import after_imports, early_node

    node = early_node(NODE_NAME)
    # local: the plant, its kernels and the bag writer after the node is in the graph
    from virtual_cavity.ros.cavity_master import CavityNode

    after_imports()
    return CavityNode(node).run()


def main(args=None) -> int:
    # local: rclpy only when the node runs (--help works without ROS 2)
    from virtual_cavity.ros.node_process import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

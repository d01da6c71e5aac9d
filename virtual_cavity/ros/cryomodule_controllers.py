"""cryomodule_controllers: one node serving every controller of a cryomodule over ROS 2: the
process's entry (it creates its rclpy node first, then imports
:class:`virtual_cavity.ros.controllers_host.ControllersHost`, whose module documents it).
"""
from __future__ import annotations

import sys

#: controllers_host.NODE_NAME (that module is imported only once this node exists)
NODE_NAME = 'cryomodule_controllers'


def _body(argv):
    """cryomodule_controllers: every controller of a cryomodule in one process (ROS 2 node).

usage: cryomodule_controllers --ros-args -r __ns:=/cm1 -p cryomodule_file:=FILE
                              -p cavity_files_dir:=DIR [-p external:="['cav1.tuner']"]

  for every controller the cavity nodes await (DIR/cav<i>.yaml's controllers; the vector_sum
  topology: DIR/vector_sum.yaml's) but the external ones: its llrf_node / tuner_node in the
  cavity's namespace /cm1/cav<i> with the parameters of DIR/cav<i>.yaml, the per-cavity node's
  topics, services and answers, all answered in one loop (docs/cryomodule.md "One node
  serving all").
"""
    # local: rclpy only when the node runs (--help works without ROS 2)
    from virtual_cavity.ros.node_process import after_imports, early_node

    node = early_node(NODE_NAME)
    # local: the controllers and their kernels after this node is in the graph
    from virtual_cavity.ros.controllers_host import ControllersHost

    host = ControllersHost(node)
    after_imports()
    return host.run()


def main(args=None) -> int:
    # local: rclpy only when the node runs (--help works without ROS 2)
    from virtual_cavity.ros.node_process import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

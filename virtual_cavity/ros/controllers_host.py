"""One process serving every controller of a cryomodule over ROS 2 (the entry is
:mod:`virtual_cavity.ros.cryomodule_controllers`; docs/cryomodule.md "One node serving all").

It reads the resolved cryomodule file (``cryomodule_file``: the number of cavities, the
topology) and, for every controller a cavity's time master awaits (its cavity file's
``controllers``: :func:`virtual_cavity.sim.cryomodule_lockstep.served_controllers`) but the
``external`` ones, makes that controller's rclpy node in the cavity's namespace with the
parameters of the cavity's file only (``/cm1/cav3/tuner_node``, ``cav3.yaml``), and on it the
single-cavity :class:`~virtual_cavity.ros.common_node.ControllerNode` with the controller
node's own ``build`` (``llrf_controller.node.build``, ``tuner_controller.node.build``): the same
controller objects, topics, stamps, parameter services and events as the per-cavity node, so
the answers are the same bits.  One loop answers them all
(:func:`virtual_cavity.ros.common_node.spin_controllers`: one wait set over every controller's
samples), until every controller's run has ended.

Why one rclpy node per controller and not one node with every cavity's subscriptions: the
controller's parameters (``ros2 param set /cm1/cav3/tuner_node kp ...``), its ``--params-file``
section and its log name stay the per-cavity node's, and rclpy gives every node of a process
one DDS participant, so a node costs its few endpoints (parameter services, rosout), not a
participant (docs/cryomodule.md: measured).

Exit code: 0 when every controller ended its run, 130 interrupted, 2 on an error (a bad
parameter, a missing file).  Parameters: :class:`virtual_cavity.sim.node_params.ControllersNodeParams`.
"""
from __future__ import annotations

from pathlib import Path

from rclpy.node import Node

import tuner_controller.node as tuner_node
import llrf_controller.node as llrf_node
from virtual_cavity import paramspec as PS
from virtual_cavity.lockstep import topics as T
from virtual_cavity.ros.common_node import ControllerNode, spin_controllers, take_own_parameters
from virtual_cavity.ros.node_process import NodeError, namespaced_node
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.config import ConfigError
from virtual_cavity.sim.cryomodule import load_cryomodule
from virtual_cavity.sim.cryomodule_lockstep import served_controllers

NODE_NAME = 'cryomodule_controllers'

#: each role's node name, build and answer rule: the per-cavity nodes' own
ROLES = {'llrf': (llrf_node.NODE_NAME, llrf_node.build, None),
         'tuner': (tuner_node.NODE_NAME, tuner_node.build, tuner_node.answers)}


class ControllersHost:
    """Every served controller of a cryomodule, in one process.  Build with the process's
    rclpy node (``cryomodule_controllers`` in the module's namespace), then :meth:`run`."""

    def __init__(self, node: Node):
        self.node = node
        self.log = node.get_logger()
        own, rest = take_own_parameters(node, PS.defaults(NP.ControllersNodeParams))
        for rclpy_own in ('use_sim_time', 'start_type_description_service'):
            rest.pop(rclpy_own, None)
        if rest:
            raise NodeError(f'unknown parameter {sorted(rest)[0]!r} of {NODE_NAME} (its own: '
                            + ', '.join(PS.defaults(NP.ControllersNodeParams)) + ')')
        for name in ('cryomodule_file', 'cavity_files_dir'):
            if not own[name]:
                raise NodeError(f'parameter {name!r} is required')
        try:
            cms = load_cryomodule(own['cryomodule_file'])
        except ConfigError as e:
            raise NodeError(f"parameter 'cryomodule_file': {e}") from None
        module = node.get_namespace()
        if module == '/':
            module = T.MODULE_NAMESPACE
        external = [x for x in own['external'] if x and x != 'none']
        try:
            served = served_controllers(Path(own['cavity_files_dir']), cms.n, module,
                                        cms.cm.topology == 'vector_sum', external)
        except ValueError as e:
            raise NodeError(f"parameter 'cavity_files_dir' / 'external': {e}") from None
        if not served:
            raise NodeError('no controller to serve (every one is external)')
        self.labels = [s.label for s in served]
        self.controllers = []
        for s in served:
            name, build, answers = ROLES[s.role]
            self.controllers.append(ControllerNode(s.role, name, build, answers,
                                                   node=namespaced_node(name, s.ns, s.path)))
        self.log.info(f'serving {len(served)} controllers in one process: '
                      + ', '.join(self.labels)
                      + (f'; left to nodes of your own: {", ".join(external)}' if external
                         else ''))

    def run(self) -> int:
        """Answer every controller's samples until each one's run has ended; the exit code."""
        return spin_controllers(self.controllers)

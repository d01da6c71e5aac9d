"""The cryomodule node: one process, the one time master of every cavity of a cryomodule
(the entry is :mod:`virtual_cavity.ros.cryomodule_node`).

It reads the resolved cryomodule file (``cryomodule_file``: the cavities, the shared
disturbance) and makes one cavity node per cavity: an rclpy node ``cavity_node`` in the
cavity's namespace (``<own namespace>/cav<i>``, :func:`virtual_cavity.lockstep.topics.cavity_namespace`)
with the parameters of its cavity file (``cavity_files_dir/cav<i>.yaml``, not the process's
command line), which is the single-cavity :class:`~virtual_cavity.ros.cavity_master.CavityNode`
unchanged: the contract's topics in its namespace, its discovery, lockstep rules, faults and
files (``series.npz``, ``cavity_run.json`` in its ``out_dir``).  The shared disturbance goes into
each plant as the in-process engine injects it
(:class:`virtual_cavity.sim.cryomodule_lockstep.SharedInjection`), and
:func:`virtual_cavity.lockstep.master.run_together` steps every cavity together: at step k
every cavity's samples go out, then each waits for its answers and advances, so the
cavities' controllers work at once.  Only cavity 0's node publishes ``/clock`` (its file
says so): one simulated clock.  A cavity that stops or fails ends the others after their
current step ('interrupted', naming it).  The vector_sum topology adds one lane, first in
every round: the vector-sum controller's time master in ``<own namespace>/vector_sum``
(:mod:`virtual_cavity.ros.vector_sum_master`, its file ``cavity_files_dir/vector_sum.yaml``),
which publishes the vector sum once every cavity's sample of the step is out and gives each
cavity its split drive; the cavities' own lanes then await their tuners only.

Exit code: 0 when every cavity's run ended without an error, else the worst (2 failed, 130
interrupted).  Parameters: :class:`virtual_cavity.sim.node_params.CryomoduleNodeParams`.
"""
from __future__ import annotations

from pathlib import Path

from rclpy.node import Node

from virtual_cavity import paramspec as PS
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.master import run_together
from virtual_cavity.lockstep.protocol import n_steps
from virtual_cavity.ros.cavity_master import CavityNode, PlantSteps
from virtual_cavity.ros.common_node import take_own_parameters
from virtual_cavity.ros.node_process import NodeError, namespaced_node
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.config import ConfigError
from virtual_cavity.sim.cryomodule import cavity_scenarios, load_cryomodule
from virtual_cavity.sim.cryomodule_lockstep import (VECTOR_SUM_FILE, VECTOR_SUM_SERIES,
                                                    VectorSumLoop, cavity_file,
                                                    vector_sum_namespace)
from virtual_cavity.sim.cryomodule_replay import shared_injection
from virtual_cavity.ros.vector_sum_master import VectorSumNode, VectorSumSteps, vector_sum_node

NODE_NAME = 'cryomodule_node'


def cavity_node(ns: str, params_file: Path) -> Node:
    """The rclpy node of one cavity: ``cavity_node`` in ``ns`` with the parameters of
    ``params_file`` only (not the process's arguments, which are the cryomodule node's)."""
    return namespaced_node('cavity_node', ns, params_file)


def _check_cavity(sc, expected, path: Path, cm_file: str) -> None:
    """NodeError unless the cavity file's scenario is the cryomodule file's cavity (its plant,
    seed and duration): the shared disturbance and the result assume it."""
    for what, a, b in (('plant', sc.plant, expected.plant), ('run.seed', sc.run.seed,
                                                            expected.run.seed),
                       ('run.duration_s', sc.run.duration_s, expected.run.duration_s)):
        if a != b:
            raise NodeError(f'{path}: its {what} is not that of its cavity in {cm_file} (write '
                            'both from one cryomodule: orchestration.cryomodule.plan_files)')


class CryomoduleNode:
    """The time master of a cryomodule's cavities.  Build with its rclpy node, then
    :meth:`run`."""

    def __init__(self, node: Node):
        self.node = node
        self.log = node.get_logger()
        own, rest = take_own_parameters(node, PS.defaults(NP.CryomoduleNodeParams))
        for rclpy_own in ('use_sim_time', 'start_type_description_service'):
            rest.pop(rclpy_own, None)
        if rest:
            raise NodeError(f'unknown parameter {sorted(rest)[0]!r} of {NODE_NAME} (its own: '
                            + ', '.join(PS.defaults(NP.CryomoduleNodeParams)) + ')')
        for name in ('cryomodule_file', 'cavity_files_dir'):
            if not own[name]:
                raise NodeError(f"parameter {name!r} is required")
        try:
            self.cms = load_cryomodule(own['cryomodule_file'])
        except ConfigError as e:
            raise NodeError(f"parameter 'cryomodule_file': {e}") from None
        module = node.get_namespace()
        if module == '/':
            module = T.MODULE_NAMESPACE
        self.cavities = []
        expected = cavity_scenarios(self.cms)
        for i in range(self.cms.n):
            f = cavity_file(own['cavity_files_dir'], i)
            if not f.is_file():
                raise NodeError(f"parameter 'cavity_files_dir': no cavity file {f} (cavity {i} "
                                f'of {self.cms.n})')
            self.cavities.append(CavityNode(cavity_node(T.cavity_namespace(i, module), f)))
            _check_cavity(self.cavities[-1].scenario, expected[i], f, own['cryomodule_file'])
        self.vs = None
        if self.cms.cm.topology == 'vector_sum':
            f = Path(own['cavity_files_dir']) / VECTOR_SUM_FILE
            if not f.is_file():
                raise NodeError(f"parameter 'cavity_files_dir': no vector-sum file {f} (the "
                                'vector_sum topology)')
            llrf = [i for i, c in enumerate(self.cavities) if 'llrf' in c.roles]
            if llrf:
                raise NodeError(f"{cavity_file(own['cavity_files_dir'], llrf[0])}: controllers "
                                "include 'llrf', but in the vector_sum topology the one LLRF "
                                f'is in {vector_sum_namespace(module)} (controllers: [tuner])')
            self.vs = VectorSumNode(vector_sum_node(vector_sum_namespace(module), f))
            _check_cavity(self.vs.scenario, self.cms.base, f, own['cryomodule_file'])
        self.log.info(f'{self.cms.n} cavities in {module}/cav0 .. cav{self.cms.n - 1}'
                      + (f', the vector sum in {vector_sum_namespace(module)}' if self.vs
                         else ''))

    def run(self) -> int:
        """Run every cavity's lockstep together (or, their files saying ``real_time``, every
        cavity in one real-time loop: :mod:`virtual_cavity.ros.cryomodule_realtime`); the
        worst exit code."""
        modes = {bool(cav.own['real_time']) for cav in self.cavities}
        if len(modes) != 1:
            raise NodeError("parameter 'real_time': every cavity file must give the same (one "
                            'loop runs all cavities)')
        if modes == {True} and self.vs is not None and self.vs.own['bag']:
            raise NodeError(f"{self.vs.node.get_namespace()}: parameter 'bag': the vector_sum "
                            "topology in real time writes the vector sum's series, no bag of it "
                            "(the cavities' bags replay the module); bag: ''")
        if modes == {True}:
            codes = self.run_realtime()
        else:
            codes = self.run_lockstep()
        bad = [c for c in codes if c]
        return (130 if 130 in bad else max(bad)) if bad else 0

    def run_realtime(self) -> list[int]:
        """Every cavity in one real-time loop, the shared disturbance injected into each
        plant (the vector_sum topology: one RF loop on the vector sum, its series written to
        the vector-sum namespace's ``out_dir``); each cavity's exit code."""
        n = n_steps(self.cms.base.run.duration_s, self.cms.base.plant.ts_s)
        shared = shared_injection(self.cms, n)
        inj = [float(w) * shared.shared_hz if shared.on else None for w in shared.weights]
        vs = None
        if self.vs is not None:          # the vector sum's series where its lane writes them
            out = self.vs.own['out_dir']
            if out:
                Path(out).mkdir(parents=True, exist_ok=True)
            vs = (self.cms, Path(out) / VECTOR_SUM_SERIES if out else None)
        # local: the real-time loop's compiled calls only in a real-time run (cavity_master)
        from virtual_cavity.ros.cryomodule_realtime import run_realtime_together
        return run_realtime_together(self.cavities, inj, vs)

    def run_lockstep(self) -> list[int]:
        """Every cavity's lockstep together; each cavity's exit code."""
        lanes = []
        shared = None
        for i, cav in enumerate(self.cavities):
            master = cav.make_master()
            steps = PlantSteps(cav, master)
            steps.publish = cav.services.each_step(steps.publish)
            if shared is None:
                shared = shared_injection(self.cms, steps.n)
            steps.inject = shared.injector(i, steps.plant)
            lanes.append((f'cavity {i} ({cav.node.get_namespace()})', master, steps,
                          cav._close_bag))
        if self.vs is not None:
            lanes.insert(0, self._vector_sum_lane([lane[2] for lane in lanes]))
        return run_together(lanes)

    def _vector_sum_lane(self, cavities: list) -> tuple:
        """The vector-sum lane (first in every round), its sum published after the last
        cavity's publication of each step (:mod:`virtual_cavity.ros.vector_sum_master`)."""
        master = self.vs.make_master()
        steps = VectorSumSteps(self.vs, master, VectorSumLoop(self.cms, cavities[0].n),
                               cavities)
        last = cavities[-1]
        publish = last.publish

        def publish_then_sum(k: int) -> None:
            publish(k)
            steps.publish_sum(k)
        last.publish = publish_then_sum
        return (f'the vector sum ({self.vs.node.get_namespace()})', master, steps,
                self.vs._close_bag)

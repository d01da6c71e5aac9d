"""The vector-sum controller's time master in the cryomodule node (the vector_sum topology over
ROS 2, docs/cryomodule.md "Over ROS 2").

One rclpy node, ``vector_sum_node`` in the module's ``vector_sum`` namespace (``/cm1/vector_sum``),
speaks the LLRF half of the single-cavity contract there: it publishes the measured vector sum
as ``cavity/probe`` (x = I, y = Q [V], stamped k x Ts), waits for ``llrf/drive`` with that stamp,
and ``cavity/status`` (so the ordinary ``llrf_node``, started in that namespace, serves as the
vector-sum controller unchanged).  The arithmetic is
:class:`virtual_cavity.sim.cryomodule_lockstep.VectorSumLoop`'s.  With ``bag`` it records the
namespace's bag (:mod:`virtual_cavity.sim.cryomodule_recording`: the measured vector sum as
published, the true one, the drive as applied, the status), written as a cavity node writes
its own: a :class:`~virtual_cavity.sim.recording.BagSink` fed the final steps in blocks.

Its lane runs first in :func:`virtual_cavity.lockstep.master.run_together`'s round; the order of
step k:

1. every cavity lane publishes step k (its samples, its measured probe);
2. then (the last cavity's publication ends with :meth:`VectorSumSteps.publish_sum`) the vector
   sum of step k goes out;
3. in the next round this lane first waits for the controller's drive of step k and gives each
   cavity its split drive (:meth:`VectorSumSteps.answered`); then each cavity lane takes its
   tuner's answers, checks and advances with that drive.
"""
from __future__ import annotations

import math
from pathlib import Path

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node

from virtual_cavity import paramspec as PS
from virtual_cavity.lockstep.master import LockstepMaster, StepSource
from virtual_cavity.lockstep.protocol import Schedule, n_steps, ts_ns_of
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import Waiter, scenario_of
from virtual_cavity.ros.node_process import own_node
from virtual_cavity.ros.time_master import TimeMasterNode
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.cryomodule_lockstep import (VECTOR_SUM_NODE, VECTOR_SUM_SERIES,
                                                    VectorSumLoop)
from virtual_cavity.sim.cryomodule_recording import VECTOR_SUM_TOPICS
from virtual_cavity.sim.recording import QUEUE_BLOCKS, BagSink, BlockFeed
from virtual_cavity.storage.bag import BagError
from virtual_cavity.wire.cdr import Vector3StampedCodec

#: the summary of the vector-sum lane (in its out_dir)
RUN_FILE = 'vector_sum_run.json'


def vector_sum_node(ns: str, params_file: Path) -> Node:
    """The rclpy node of the vector-sum lane: ``vector_sum_node`` in ``ns`` with the
    parameters of ``params_file`` only (not the process's arguments)."""
    return own_node(Node(VECTOR_SUM_NODE, namespace=ns,
                         cli_args=['--ros-args', '--params-file', str(params_file)],
                         use_global_arguments=False,
                         automatically_declare_parameters_from_overrides=True,
                         start_parameter_services=False))


class VectorSumNode(TimeMasterNode):
    """The time master of the vector-sum namespace: its runtime parameters are a cavity node's
    (:class:`virtual_cavity.sim.node_params.CavityNodeParams`; the controllers are the LLRF
    alone), its scenario the controller's (``/**`` of its file)."""

    def __init__(self, node: Node):
        super().__init__(VECTOR_SUM_NODE, PS.defaults(NP.CavityNodeParams), node)
        why = PS.outside(NP.CavityNodeParams, self.own)
        if why:
            raise self.NodeError(why)
        self.scenario = sc = scenario_of(self.node, self.rest, '/**')
        self.ts_ns = ts_ns_of(sc.plant.ts_s)
        self.roles = ('llrf',)
        T = self.T
        self.pubs = {T.PROBE: self.node.create_publisher(Vector3Stamped, T.PROBE,
                                                         Q.sample_qos())}
        self.reply_subscriptions()
        self.bag = self._open_bag() if self.own['bag'] else None

    def _open_bag(self) -> BagSink:
        """The vector-sum bag (``bag``): the measured and true vector sum and the controller's
        drive, as published and applied (NodeError naming the parameter when it cannot be)."""
        own = self.own
        try:
            return BagSink(own['bag'], self.scenario, 'distributed', clock_every=0,
                           compression=own['bag_compression'] or None, topics=VECTOR_SUM_TOPICS,
                           provenance_record=self.provenance_record(),
                           queue_blocks=QUEUE_BLOCKS)
        except BagError as e:
            raise self.NodeError(f"parameter 'bag' = {own['bag']!r}: {e}") from None

    def make_master(self) -> LockstepMaster:
        """The lockstep master: the LLRF's drive awaited at every step."""
        own = self.own
        self.disc_waiter = waiter = Waiter(self.node, self.reply_subs[:1])
        master = LockstepMaster(
            self.ts_ns, Schedule(('llrf',), 1), waiter, ('llrf',),
            timeout_s=own['reply_timeout_s'], resend_s=own['resend_s'],
            error_cls=self.NodeError, log=self.log, who=self._who, status=self.status,
            discovery_timeout_s=own['discovery_timeout_s'], linger_s=own['linger_s'])
        master.interrupted = lambda e: not self.node.context.ok()
        return master


class VectorSumSteps(StepSource):
    """The vector-sum lane's step source: ``cavities`` are the cavity lanes' step sources
    (``ros.cavity_master.PlantSteps``, in cavity order), whose drive it sets."""

    def __init__(self, vsn: VectorSumNode, master: LockstepMaster, loop: VectorSumLoop,
                 cavities: list):
        self.vsn, self.master, self.loop, self.cavities = vsn, master, loop, cavities
        sc = vsn.scenario
        self.n = n_steps(sc.run.duration_s, sc.plant.ts_s)
        self.ts_ns = vsn.ts_ns
        T = vsn.T
        self.pub = vsn.pubs[T.PROBE]
        self.encode = Vector3StampedCodec(T.FRAME_IDS[T.PROBE]).encode
        self.probe_b = None
        self.discovery_s = 0.0
        if vsn.bag is not None:         # a step is final once its drive is applied
            master.feed = BlockFeed(vsn.bag, loop.ser, vsn.own['bag_block_steps'], vsn.NodeError)
            master.bag, master.bag_dir = vsn.bag, vsn.own['bag']

    def discover(self) -> float:
        vsn = self.vsn
        self.discovery_s = vsn.wait_for_discovery(vsn.disc_waiter, vsn.own['discovery_settle_s'],
                                                  True)
        return self.discovery_s

    def ready(self) -> None:
        self.vsn.check_single_publishers()
        self.vsn.log.info(f'discovery done in {self.discovery_s:.2f} s; the vector sum of '
                          f'{len(self.cavities)} cavities -> {self.pub.topic_name}')

    def steps(self):
        return range(self.n)

    def publish(self, k: int) -> None:
        """Nothing yet: the vector sum of step k goes out once every cavity's sample of step k
        is taken (:meth:`publish_sum`, after the last cavity lane's publication)."""

    def publish_sum(self, k: int) -> None:
        """The measured vector sum of step k on ``cavity/probe`` (module docstring)."""
        probes = [c.ser.data['probe'][k] for c in self.cavities]
        measured = [c.ser.data['probe_measured'][k] for c in self.cavities]
        vs = self.loop.sum(k, probes, measured)
        sec, nsec = divmod(k * self.ts_ns, 1_000_000_000)
        self.probe_b = self.encode(sec, nsec, vs.real, vs.imag, 0.0)
        self.pub.publish(self.probe_b)

    def resend(self, k: int, pending) -> None:
        if self.probe_b is not None:
            self.pub.publish(self.probe_b)

    def answered(self, k: int, values: dict) -> None:
        drive = values['llrf']
        if not (math.isfinite(drive.real) and math.isfinite(drive.imag)):
            raise self.vsn.NodeError(
                f"non-finite answer (NaN or infinity) from {self.vsn._who('llrf')} at step "
                f'k={k}: drive = {drive!r}; the run is stopped before it reaches the cavities')
        for steps, dc in zip(self.cavities, self.loop.amplify(k, drive)):
            steps.drive = dc

    def summary(self, summary: dict, k_done: int, wall_s: float) -> None:
        summary.update({'steps_planned': self.n, 'controllers': ['llrf'],
                        'cavities': len(self.cavities), 'ts_s': self.vsn.scenario.plant.ts_s})

    def write(self, summary: dict, k_done: int) -> None:
        out = self.vsn.own['out_dir']
        if out:
            Path(out).mkdir(parents=True, exist_ok=True)
            self.loop.save(Path(out) / VECTOR_SUM_SERIES, k_done)
            self.vsn.write_summary(out, RUN_FILE, summary)

    def final_line(self, summary: dict) -> str:
        return (f'{summary["status"]}: {summary["steps"]}/{self.n} steps of the vector sum in '
                f'{summary["wall_s"]:.3f} s ({summary["steps_per_s"]:.0f} steps/s); '
                f'{self.master.tracker.rejected_total()} answers rejected')

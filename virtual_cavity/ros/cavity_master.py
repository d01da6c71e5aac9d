"""cavity_node: the plant as a ROS 2 node, and the time master of the lockstep (the process
starts in :mod:`virtual_cavity.ros.cavity_node`, which creates the rclpy node before it imports
this module).

At step k (t_k = k * Ts, stamped as the exact integer k * Ts_ns nanoseconds) it publishes the
plant's samples (``/cavity/probe`` first, then ``/cavity/detuning``, ``/cavity/forward``,
``/cavity/reflected``, ``/cavity/detuning_parts`` in bursts of ``tuner_batch_steps`` steps;
``/clock`` every ``clock_every`` steps), computes the mechanics of the step while the LLRF
controller works, waits for the LLRF's answer stamped t_k, applies it over [t_k, t_k + Ts) and
advances.  The tuner's answers (at ``k % tuner_rate_divider == 0``) are applied over
[t_k, t_k + Ts) as well, but they act through the piezo delay (d whole samples), so the node
waits for the answer of step j only when it advances step j + ``tuner_lead_steps``
(lockstep.LateAnswers), at the divergence checks and at the end.  An answer with another stamp
never advances the plant: it is counted and logged.  The arithmetic is the in-process engine's
(same objects, same order), so the series are bit-identical.  The loop, the waits and the
book-keeping are :class:`virtual_cavity.lockstep.master.LockstepMaster`'s (shared with the
player node); this module gives it the plant as its step source (:class:`PlantSteps`).

Faults: an answer that is NaN or infinite stops the run at once with status ``failed`` (it never
reaches the plant); a second publisher on a reply topic (two LLRF nodes by mistake) or on
``/cavity/probe`` (a second time master) stops the run with status ``failed`` naming the nodes,
at discovery or at the next divergence check; a controller (or recorder) that does not answer
within ``reply_timeout_s`` stops it with status ``failed`` naming the node and the topic.  The
'finished' status text adds how many piezo commands were clipped and answers rejected (not
counting the echoes of samples it published again, ``rejected_echoes`` in the summary).

Runtime parameters (own; everything else is the scenario, validated by virtual_cavity.sim.config):
:class:`virtual_cavity.sim.node_params.CavityNodeParams` declares each with its default, unit,
range and meaning (docs/parameters.md lists them); a value out of its range is refused at start.

Recording (``bag``): the time master writes the bag itself, so that no fourth process reads
every message.  The steps go to a :class:`virtual_cavity.sim.recording.BagSink` -- the writer
of the in-process engine, so both engines' bags hold the same messages in the same order, byte
for byte -- in blocks of ``bag_block_steps`` once every value of a step is final (its drive
received, the piezo command of the step given); a writer thread encodes them (compiled) and
writes the chunks, beside the lockstep (in the real-time mode a process of its own,
:class:`virtual_cavity.sim.bag_process.BagProcess`, reading the run's series from shared
memory: a writer thread would make the loop wait for the GIL).  An answer is recorded as applied: the value and stamp
the plant used, in the contract's encoding (frame_id 'drive' / 'piezo').  Answers that never
reached the plant (stray, stale, future or repeated stamps) are counted, with the first
examples, in the bag's ``run_status`` record (``rejected_answers``): on their topic they would
give the bag two messages for one step.  A SIGKILLed node leaves every chunk written before
(``vcav bag recover``).

The run lasts ``run.duration_s`` (a scenario parameter) = round(duration / Ts) steps.
Exit code: 0 for a completed (or physically unstable) run, 2 for an error (parameters,
discovery, a controller or recorder that does not answer, a non-finite answer, a second
publisher), 130 after SIGINT/SIGTERM.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

from geometry_msgs.msg import Vector3Stamped
from rosgraph_msgs.msg import Clock

from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep import topics as CONTRACT  # the names outside a namespace
from virtual_cavity.lockstep.master import LockstepMaster
from virtual_cavity.lockstep.protocol import (LockstepError, Schedule, n_steps, parse_roles,
                                              ts_ns_of)
from virtual_cavity import paramspec as PS
from virtual_cavity.model.mechanics import DelaySplit
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import Waiter, scenario_of
from virtual_cavity.ros.master_services import MasterServices
from virtual_cavity.ros.node_process import serve_parameters
from virtual_cavity.ros.parameters import scenario_values
from virtual_cavity.ros.recorder_node import RecorderSync
from virtual_cavity.ros.time_master import TimeMasterNode
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim import param_info as PI
from virtual_cavity.sim.bag_process import BagProcess
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import (DivergenceCheck, clip_note, make_plant, quench_info,
                                      with_note)
from virtual_cavity.sim.recording import QUEUE_BLOCKS, BagSink, BlockFeed, recording_topics
from virtual_cavity.sim.series import Series
from virtual_cavity.storage.bag import BagError
from virtual_cavity.wire.cdr import Vector3StampedCodec, encode_float64_array

NODE_NAME = 'cavity_node'

#: the node's own runtime parameters and their defaults (their declaration: CavityNodeParams)
OWN_PARAMETERS = PS.defaults(NP.CavityNodeParams)

SERIES_FILE = 'series.npz'


def piezo_lead_of(sc) -> int:
    """Whole samples of the scenario's piezo delay: how far the master may run ahead of the
    tuner's answers without changing the result (see lockstep.LateAnswers)."""
    return DelaySplit.of(sc.plant.piezo.delay_s, sc.plant.ts_s).whole


RUN_FILE = 'cavity_run.json'


def realtime_loop():
    """The module of the real-time loop, imported by a real-time run only: its compiled calls
    (cfuncs) are compiled, or loaded from the cache, when it is imported, about 25 s of CPU on
    a cold cache that a lockstep node need not spend."""
    # local: the real-time loop's compiled calls only in a real-time run
    from virtual_cavity.ros import realtime_loop as module
    return module

class CavityNode(TimeMasterNode):
    """The time master.  Build with the parsed ROS arguments, then :meth:`run`."""

    #: the declaration of the node's own runtime parameters (a subclass may extend it)
    PARAMS: type = NP.CavityNodeParams

    def __init__(self, node=None):
        """``node``: the rclpy node made by ``node_process.early_node`` (None: made here)."""
        super().__init__(NODE_NAME, PS.defaults(self.PARAMS), node)
        T, own = self.T, self.own
        NodeError = self.NodeError
        why = PS.outside(self.PARAMS, own)
        if why:
            raise NodeError(why)
        self.scenario = sc = scenario_of(self.node, self.rest, '/**')
        try:
            self.roles = parse_roles(own['controllers'])
            self.schedule = Schedule(self.roles, int(own['tuner_rate_divider']))
            self.ts_ns = ts_ns_of(sc.plant.ts_s)
        except LockstepError as e:
            raise NodeError(str(e)) from None
        lead = int(own['tuner_lead_steps'])
        ts_lead = piezo_lead_of(sc)
        if lead < -1 or lead > ts_lead:
            raise NodeError(f"parameter 'tuner_lead_steps' = {lead}: must be -1 (= the piezo "
                            f'delay in whole samples, {ts_lead} here) or 0 .. {ts_lead}')
        self.lead = ts_lead if lead == -1 else lead
        batch = int(own['tuner_batch_steps'])
        if batch == 0:
            batch = max(1, min(4, self.lead // 2))
        if not 1 <= batch <= self.lead + 1 or own['check_every'] % batch:
            raise NodeError(f"parameter 'tuner_batch_steps' = {batch}: must be 0 (auto) or 1 .. "
                            f'tuner_lead_steps + 1 = {self.lead + 1}, and divide check_every')
        self.batch = batch
        if own['real_time']:
            if 'llrf' in self.roles:
                raise NodeError("parameter 'controllers': the real-time mode runs the RF loop in "
                                "this node (a 100 kHz loop cannot cross DDS): give [tuner] or none")
            if not own['scenario_file']:
                raise NodeError("parameter 'scenario_file' is required in the real-time mode: "
                                "the run's parameter file (its llrf_node section configures the "
                                'RF controller of this node)')
            try:
                whole = load_scenario(own['scenario_file'])
            except ConfigError as e:
                raise NodeError(f"parameter 'scenario_file': {e}") from None
            # the RF controller's parameters from the file; the plant and run as given here
            self.scenario = sc = dataclasses.replace(sc, llrf=whole.llrf)
        self.bag = self._open_bag(own, sc) if own['bag'] else None

        q = Q.sample_qos()
        n = self.node
        self.pubs = {t: n.create_publisher(Vector3Stamped, t, q) for t in T.CAVITY_SAMPLE_TOPICS}
        self.msgs = {}
        for t in T.CAVITY_SAMPLE_TOPICS:
            m = Vector3Stamped()
            m.header.frame_id = T.FRAME_IDS[t]
            self.msgs[t] = m
        self.clock_pub = n.create_publisher(Clock, T.CLOCK, Q.clock_qos())
        self.clock_msg = Clock()
        # the thinned live view of both modes (the epics_node's input)
        self.monitor_pub = n.create_publisher(Q.message_class(CONTRACT.MONITOR), T.MONITOR,
                                              Q.monitor_qos())
        self.reply_subscriptions(Q.realtime_reader_qos() if own['real_time'] else None)
        # recorder: true -> the recorder handshake (virtual_cavity.ros.recorder_node.RecorderSync)
        self.rec = None
        if own['recorder']:
            self.rec = RecorderSync(n, own['recorder_window'], own['reply_timeout_s'],
                                    NodeError)
        # every parameter declared with its descriptor (a set is refused: the plant and the run
        # are built from them), the parameter services served from the waits of the lockstep,
        # other nodes' parameter changes and events recorded into the bag
        if node is not None:   # the services MasterServices serves (created by rclpy otherwise)
            serve_parameters(n)
        # the real-time mode runs the RF loop here: its set point and gains are live
        self.rf_live = realtime_loop().RfLive(self) if own['real_time'] else None
        self.services = MasterServices(n, NODE_NAME, {**scenario_values(sc, '/**'), **own},
                                       own, self.bag, self.ts_ns, NodeError,
                                       own_info=PI.table(self.PARAMS),
                                       live_values=self.rf_live.declared() if self.rf_live
                                       else None,
                                       apply=self.rf_live.accept if self.rf_live else None)

    def _open_bag(self, own, sc):
        """The BagSink of ``own['bag']`` (NodeError naming the parameter when it cannot be)."""
        prov = self.provenance_record()
        extra = ()
        if own['real_time']:
            # the drive is this node's; the tuner's answers go in as they came, with the steps
            # they were applied at (virtual_cavity.ros.realtime_loop)
            topics = recording_topics(bool(own['bag_analysis_topics']), ('llrf',),
                                      int(own['clock_every']))
            # (a cavity's bag is a single-cavity recording: the names outside its namespace)
            extra = ((CONTRACT.PIEZO, CONTRACT.TYPES[CONTRACT.PIEZO]),
                     (CONTRACT.PIEZO_APPLIED, CONTRACT.TYPES[CONTRACT.PIEZO_APPLIED]))
        else:
            # a drive given by another lane (a cryomodule's vector sum) is recorded as applied
            roles = self.roles + (('llrf',) if own['bag_drive'] else ())
            topics = recording_topics(bool(own['bag_analysis_topics']), roles,
                                      int(own['clock_every']))
        kwargs = dict(clock_every=int(own['clock_every']),
                      compression=own['bag_compression'] or None, topics=topics,
                      rate_divider=self.schedule.rate_divider, provenance_record=prov,
                      extra_topics=extra)
        try:
            if own['real_time']:     # a process of its own: the loop never waits for its GIL
                return BagProcess(n_steps(sc.run.duration_s, sc.plant.ts_s), own['bag'], sc,
                                  engine='real-time', **kwargs)
            return BagSink(own['bag'], sc, 'distributed', queue_blocks=QUEUE_BLOCKS, **kwargs)
        except BagError as e:
            raise self.NodeError(f"parameter 'bag' = {own['bag']!r}: {e}") from None

    def _non_finite(self, role: str, k: int, value) -> str:
        what = 'drive' if role == 'llrf' else 'piezo voltage'
        return (f'non-finite answer (NaN or infinity) from {self._who(role)} at step k={k} '
                f'(t={k * self.ts_ns / 1e9:.6g} s): {what} = {value!r}; the run is stopped '
                'before it reaches the plant')

    def _write(self, out_dir: str, ser, summary) -> None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        ser.save(Path(out_dir) / SERIES_FILE)
        self.write_summary(out_dir, RUN_FILE, summary)

    def wait_for_discovery(self, waiter: Waiter) -> float:
        """Wait until every awaited controller's endpoints are matched; returns the wait [s].

        Then it keeps watching for ``discovery_settle_s`` more: a second publisher on a reply
        topic (found a moment after the first) refuses the run before step 0.
        """
        return super().wait_for_discovery(waiter, self.own['discovery_settle_s'], True)

    # ------------------------------------------------------------------------------------

    def make_master(self) -> LockstepMaster:
        """The lockstep master of this node: the LLRF awaited at every step, the tuner's
        answers as late as the piezo delay allows."""
        own, T = self.own, self.T
        step_waiter = Waiter(self.node, self.reply_subs[:1])
        tuner_waiter = Waiter(self.node, self.reply_subs[1:])
        # one wait set with both reply subscriptions for the discovery (and the linger)
        self.disc_waiter = Waiter(self.node, self.reply_subs)
        late = ((tuner_waiter, self.schedule.rate_divider, self.pubs[T.DETUNING])
                if 'tuner' in self.roles else None)
        master = LockstepMaster(
            self.ts_ns, Schedule(tuple(r for r in self.roles if r == 'llrf'), 1), step_waiter,
            ('llrf',), timeout_s=own['reply_timeout_s'], resend_s=own['resend_s'],
            error_cls=self.NodeError, log=self.log, who=self._who, status=self.status,
            late=late, real_time_factor=own['real_time_factor'], recorder=self.rec,
            discovery_timeout_s=own['discovery_timeout_s'], linger_s=own['linger_s'])
        master.channels += [tuner_waiter, self.disc_waiter, self.services]
        # a publication in the moment of SIGINT/SIGTERM raises (context shut down): interrupted
        master.interrupted = lambda e: not self.node.context.ok()
        master.linger_channel = self.disc_waiter
        # the lockstep's waits serve the parameter services (every 50 ms at most; master_services)
        k_now = lambda: max(master.tracker.k, 0)  # noqa: E731
        for w in (step_waiter, tuner_waiter, self.disc_waiter):
            w.wait = self.services.waiting(w.wait, k_now)
        return master

    def run(self) -> int:
        if self.own['real_time']:
            return realtime_loop().RealTimeRun(self).run()
        master = self.make_master()
        steps = PlantSteps(self, master)
        steps.publish = self.services.each_step(steps.publish)   # also when nothing is awaited
        return master.run(steps, self._close_bag)


class PlantSteps:
    """The plant as the step source of the cavity node's :class:`LockstepMaster`.

    At step k: ``/cavity/probe`` first (the RF loop's input: the LLRF computes while the rest
    is done), the sample of the plant, the detuning and analysis samples in bursts of
    ``tuner_batch_steps`` steps, ``/clock``; the tuner's answers that came; the mechanics of
    the step (they need the piezo commands up to k - lead only) while the LLRF works.  With
    the drive of step k: the divergence check every ``check_every`` steps, then the RF step.
    The arithmetic and its order are the in-process engine's (the step core).
    """

    def __init__(self, cav: CavityNode, master: LockstepMaster):
        T, sc, own = cav.T, cav.scenario, cav.own
        self.cav, self.master = cav, master
        self.ts = ts = sc.plant.ts_s
        self.ts_ns = cav.ts_ns
        self.n = n = n_steps(sc.run.duration_s, ts)
        self.plant = plant = make_plant(sc)
        self.check_every = own['check_every']
        self.check = DivergenceCheck(sc, self.check_every, plant)
        self.ser = ser = Series.empty(n, ts)
        d = ser.data
        self.cols = (d['t_s'], d['probe'], d['forward'], d['reflected'], d['detuning_hz'],
                     d['lorentz_hz'], d['microphonics_hz'], d['piezo_hz'])
        self.mcols = (d['probe_measured'], d['forward_measured'], d['reflected_measured'],
                      d['detuning_estimate_hz'], d['half_bandwidth_estimate_hz'])
        #: the truth topics are published only when the controllers do not get the truth
        self.truth = not plant.meas.ideal
        self.drive_a, self.piezo_a = d['drive'], d['piezo_v']
        self.lead, self.batch = cav.lead, cav.batch
        self.has_llrf, self.has_tuner = 'llrf' in cav.roles, 'tuner' in cav.roles
        self.div = cav.schedule.rate_divider
        self.clock_every = own['clock_every']
        self.pubs = tuple(cav.pubs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        self.encs = tuple(Vector3StampedCodec(T.FRAME_IDS[t]).encode
                          for t in T.CAVITY_SAMPLE_TOPICS)
        self.clock_pub, self.clock_msg = cav.clock_pub, cav.clock_msg
        self.monitor_every = int(own['monitor_every'])
        self.monitor_pub = cav.monitor_pub
        self.monitor_rows: list[float] = []          # rows not sent yet (publish_monitor)
        self.monitor_sent = time.monotonic()
        self.held: list[tuple] = []       # (publisher, bytes): the detuning samples held back
        self.held_an: list[tuple] = []    # and the analysis samples
        # forward, reflected, detuning_parts, truth probe, truth forward subscribed
        self.listen = [True, True, True, self.truth, self.truth]
        self.drive = 0j
        self.checking = False
        self.s = self.v = self.probe_b = self.det_b = None
        self.discovery_s = 0.0
        self.first = None                 # (sample, probe bytes, detuning bytes) of step 0
        #: ``inject(k)`` before the RF half of step k (None: nothing): a cryomodule's shared
        #: disturbance into the plant's static offset (sim.cryomodule_lockstep), where the
        #: compiled block loop injects it (the same values, the same place: the same bits)
        self.inject = None
        pv = self.piezo_a
        command_piezo = plant.command_piezo

        def apply(m, v):
            command_piezo(v)
            pv[m] = v
        master.apply_command = apply
        master.gives_commands = True
        if cav.bag is not None:
            master.feed = BlockFeed(cav.bag, ser, own['bag_block_steps'], cav.NodeError)
            master.bag, master.bag_dir = cav.bag, own['bag']

    # --- before step 0 ---------------------------------------------------------------------

    def discover(self) -> float:
        self.discovery_s = self.cav.wait_for_discovery(self.cav.disc_waiter)
        return self.discovery_s

    def ready(self) -> None:
        cav = self.cav
        cav.check_single_publishers()
        cav.log.info(f'discovery done in {self.discovery_s:.2f} s; controllers: '
                     f'{", ".join(cav.roles) or "none (open loop)"}; {self.n} steps of '
                     f'{self.ts:g} s')

    def steps(self):
        return range(self.n)

    # --- one step ----------------------------------------------------------------------------

    def flush(self) -> None:
        """Publish the samples held back: one burst, one wake-up of the tuner (recorder)."""
        for pub, b in self.held:
            pub.publish(b)
        for pub, b in self.held_an:
            pub.publish(b)
        self.held.clear()
        self.held_an.clear()

    def publish(self, k: int) -> None:
        plant, master = self.plant, self.master
        p_probe, p_det, p_fwd, p_ref, p_parts, p_tp, p_tf = self.pubs
        e_probe, e_det, e_fwd, e_ref, e_parts, e_tp, e_tf = self.encs
        sec, nsec = divmod(k * self.ts_ns, 1_000_000_000)
        # the RF loop's input first (the measured probe): the LLRF computes while the rest is
        # done
        mo = plant.measured()
        probe_b = e_probe(sec, nsec, float(mo[0]), float(mo[1]), 0.0)
        p_probe.publish(probe_b)
        s = plant.sample()
        # the tuner's input: the LLRF's estimates
        det_b = e_det(sec, nsec, s.detuning_estimate_hz, s.half_bandwidth_estimate_hz, 0.0)
        master.published_late(k, det_b if self.has_tuner and k % self.div == 0 else None)
        v = s.probe
        self.s, self.v, self.probe_b, self.det_b = s, v, probe_b, det_b
        if k == 0:
            self.first = (s, probe_b, det_b)
        # the detuning and the analysis topics go out in bursts of `batch` steps (one
        # wake-up of the tuner and of a recorder per burst); an analysis topic nobody
        # subscribes to is not published (looked up every check_every steps)
        self.held.append((p_det, det_b))
        held_an = self.held_an
        listen_fwd, listen_ref, listen_parts, listen_tp, listen_tf = self.listen
        fm, rm = s.forward_measured, s.reflected_measured
        if listen_fwd:
            held_an.append((p_fwd, e_fwd(sec, nsec, fm.real, fm.imag, 0.0)))
        if listen_ref:
            held_an.append((p_ref, e_ref(sec, nsec, rm.real, rm.imag, 0.0)))
        if listen_parts:
            held_an.append((p_parts, e_parts(sec, nsec, s.lorentz_hz,
                                             s.microphonics_hz, s.piezo_hz)))
        if listen_tp:
            held_an.append((p_tp, e_tp(sec, nsec, v.real, v.imag, 0.0)))
        if listen_tf:
            held_an.append((p_tf, e_tf(sec, nsec, s.forward.real, s.forward.imag, 0.0)))
        batch = self.batch
        if batch == 1 or k == 0 or (k + 1) % batch == 0:
            self.flush()
        clock_every = self.clock_every
        if clock_every and k % clock_every == 0:
            clock_msg = self.clock_msg
            clock_msg.clock.sec = sec
            clock_msg.clock.nanosec = nsec
            self.clock_pub.publish(clock_msg)
        t_a, pr, fw, rf, det_a, lor_a, mic_a, pz_a = self.cols
        t_a[k] = s.t_s
        pr[k] = v
        fw[k] = s.forward
        rf[k] = s.reflected
        det_a[k] = s.detuning_hz
        lor_a[k] = s.lorentz_hz
        mic_a[k] = s.microphonics_hz
        pz_a[k] = s.piezo_hz
        pm_a, fm_a, rm_a, de_a, hb_a = self.mcols
        pm_a[k] = s.probe_measured
        fm_a[k] = fm
        rm_a[k] = rm
        de_a[k] = s.detuning_estimate_hz
        hb_a[k] = s.half_bandwidth_estimate_hz
        if self.monitor_every and k % self.monitor_every == 0:
            self.publish_monitor(k, s)
        # the tuner's answers that came (not awaited: the piezo delay lets them be late)
        if self.has_tuner:
            master.poll_late(k)
        self.checking = checking = k % self.check_every == 0
        if checking:
            truth = self.truth
            self.listen = [p.get_subscription_count() > 0 for p in (p_fwd, p_ref, p_parts)] + [
                truth and p.get_subscription_count() > 0 for p in (p_tp, p_tf)]
        else:
            # the mechanics of this step need the piezo commands up to k - lead only:
            # computed while the LLRF controller works
            master.give(k, k - self.lead, k, self.flush)
            plant.step_mechanics()

    def publish_monitor(self, k: int, s) -> None:
        """The live view of step k (``/cavity/monitor``, topics.MONITOR_FIELDS): the sample
        ``s`` as measured, its true detuning and the piezo command of step k - d - 1 (d = the
        tuner lead: the newest one the master surely holds; it acts on the plant d steps
        later)."""
        pm, fm, rm = s.probe_measured, s.forward_measured, s.reflected_measured
        piezo = float(self.piezo_a[k - self.lead - 1]) if k > self.lead else 0.0
        self.monitor_rows.extend((
            float(k), pm.real, pm.imag, fm.real, fm.imag, rm.real, rm.imag,
            s.detuning_estimate_hz, s.half_bandwidth_estimate_hz, s.detuning_hz, piezo))
        if time.monotonic() - self.monitor_sent >= T.MONITOR_BATCH_S:
            self.send_monitor()

    def send_monitor(self) -> None:
        """The rows of the live view not sent yet, in one message (every row of every
        ``monitor_every`` steps, at most one message per ``topics.MONITOR_BATCH_S`` of wall
        time: a reader's wake-up per message cost the lockstep 6 % at 70 messages a second)."""
        if self.monitor_rows:
            self.monitor_pub.publish(encode_float64_array(self.monitor_rows))
            self.monitor_rows = []
        self.monitor_sent = time.monotonic()

    def resend(self, k: int, pending) -> None:
        self.pubs[0].publish(self.probe_b)
        self.flush()

    def again(self) -> None:
        """Publish the samples of step 0 again (the recorder missed some at start-up)."""
        cav = self.cav
        T = cav.T
        s, probe_b, det_b = self.first
        probe, det, fwd, ref, parts, t_probe, t_fwd = self.pubs
        probe.publish(probe_b)
        det.publish(det_b)
        fm, rm = s.forward_measured, s.reflected_measured
        again = [(fwd, T.FORWARD, (fm.real, fm.imag, 0.0)),
                 (ref, T.REFLECTED, (rm.real, rm.imag, 0.0)),
                 (parts, T.DETUNING_PARTS, (s.lorentz_hz, s.microphonics_hz, s.piezo_hz))]
        if self.truth:
            again += [(t_probe, T.TRUTH_PROBE, (s.probe.real, s.probe.imag, 0.0)),
                      (t_fwd, T.TRUTH_FORWARD, (s.forward.real, s.forward.imag, 0.0))]
        for pub, t, (x, y, z) in again:
            m = cav.msgs[t]
            m.header.stamp.sec = m.header.stamp.nanosec = 0
            m.vector.x, m.vector.y, m.vector.z = x, y, z
            pub.publish(m)
        if self.clock_every:
            self.clock_pub.publish(self.clock_msg)

    def answered(self, k: int, values: dict) -> None:
        if self.has_llrf:
            drive = values['llrf']
            if not (math.isfinite(drive.real) and math.isfinite(drive.imag)):
                raise self.cav.NodeError(self.cav._non_finite('llrf', k, drive))
            self.drive = drive
        self.drive_a[k] = self.drive

    def advance(self, k: int):
        plant, master = self.plant, self.master
        if self.checking:
            # the check sees what the in-process engine sees: the commands of the
            # steps before k (the saturation count), the drive of step k
            master.give(k - 1, k - 1, k, self.flush)
            self.cav.check_single_publishers()
            s = self.s
            why = self.check(self.v, s.detuning_hz, self.drive)
            if why:
                return ('quench' if why.startswith('quench') else 'unstable'), why, s.t_s
            master.give(k, k - self.lead, k, self.flush)
            plant.step_mechanics()
        if self.inject is not None:
            self.inject(k)
        plant.step_rf(self.drive)
        return None

    def end(self) -> None:
        try:
            self.send_monitor()       # the last rows of the live view
        except Exception:  # noqa: BLE001 - the live view never fails a run that has ended
            pass
        # every step done: the tuner's last answers, for the series and the bag
        n = self.n
        self.master.give(n - 1, n - 1, n - 1, self.flush)
        # a second controller of a role that DDS found only during the run (it is
        # checked at every divergence check too) still fails a run that ended first
        self.cav.check_single_publishers()

    # --- the end -----------------------------------------------------------------------------

    def failed(self, k_done: int, interrupted: bool) -> int:
        master = self.master
        if not interrupted:
            wait_s = 0.0 if master.tuner_failed else min(1.0, master.timeout_s)
            return master.settle(k_done, wait_s, self.flush)
        # the recorder (another process) may already hold the step in progress and tuner
        # answers this node has not read yet: take the answers that are on their way (a
        # short wait), and keep the step in progress when its drive and every command up
        # to it are here, so that the series covers every step the bag holds
        k_done = master.settle(k_done, 0.3, self.flush)
        k_now = k_done
        tracker = master.tracker
        if (self.has_llrf and k_now < self.n and tracker.k == k_now and tracker.complete
                and master.late.n_given > k_now):
            drive_now = tracker.values.get('llrf')
            if drive_now is not None and math.isfinite(drive_now.real) \
                    and math.isfinite(drive_now.imag):
                self.drive_a[k_now] = drive_now
                k_done = k_now + 1
        return k_done

    def finished_reason(self, reason: str) -> str:
        """The reason with the notes: clipped piezo commands, rejected answers."""
        clip = self.plant.at_limit_count
        notes = [clip_note(clip)] if clip else []
        rej = self.master.rejected_notes()
        if rej:
            notes.append(rej)
        return with_note(reason, '; '.join(notes))

    def summary(self, summary: dict, k_done: int, wall_s: float) -> None:
        cav, sc = self.cav, self.cav.scenario
        summary.update({
            'steps_planned': self.n, 'controllers': list(cav.roles),
            'tuner_rate_divider': self.div,
            'piezo_clip_count': self.plant.at_limit_count, 'quench': quench_info(self.plant),
            'scenario': sc.name, 'seed': sc.run.seed, 'ts_s': self.ts,
        })

    def write(self, summary: dict, k_done: int) -> None:
        if self.cav.own['out_dir']:
            self.cav._write(self.cav.own['out_dir'], self.ser.truncated(k_done), summary)

    def final_line(self, summary: dict) -> str:
        pacer = self.master.pacer
        return (f'{summary["status"]}: {summary["steps"]}/{self.n} steps in '
                f'{summary["wall_s"]:.3f} s ({summary["steps_per_s"]:.0f} steps/s); '
                f'{self.master.tracker.rejected_total()} answers rejected'
                + (f'; {pacer.overruns} pacing overruns' if pacer.enabled else ''))

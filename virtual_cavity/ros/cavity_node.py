"""cavity_node: the plant as a ROS 2 node, and the time master of the lockstep.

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
(same objects, same order), so the series are bit-identical.

Faults: an answer that is NaN or infinite stops the run at once with status ``failed`` (it never
reaches the plant); a second publisher on a reply topic (two LLRF nodes by mistake) or on
``/cavity/probe`` (a second time master) stops the run with status ``failed`` naming the nodes,
at discovery or at the next divergence check; a controller (or recorder) that does not answer
within ``reply_timeout_s`` stops it with status ``failed`` naming the node and the topic.  The
'finished' status text adds how many piezo commands were clipped and answers rejected (not
counting the echoes of samples it published again, ``rejected_echoes`` in the summary).

Runtime parameters (own; everything else is the scenario, validated by virtual_cavity.sim.config):

=======================  ==========  =========================================================
name                     default     meaning
=======================  ==========  =========================================================
controllers              [llrf,      roles whose answers are awaited ('none' or [] = open loop:
                         tuner]      drive 0, piezo 0)
tuner_rate_divider       1           the tuner answers every Nth sample (= tuner_node's
                                     rate_divider; the orchestrator sets it)
reply_timeout_s          10.0        wall-clock wait for the answers of one step, then stop
                                     with an error naming the node and topic (exit 2)
discovery_timeout_s      30.0        wall-clock wait for the controllers' endpoints
discovery_settle_s       0.5         then watch this long for a second publisher on a reply
                                     topic (two controllers of a role: the run is refused)
resend_s                 0.5         re-publish the current sample (same stamp) when no answer
                                     came for this long (start-up races); 0 = never
clock_every              100         publish /clock every N steps (0 = never)
real_time_factor         0.0         0 = as fast as possible; r > 0 paces t_sim = r * t_wall
check_every              100         divergence check period [steps], as the in-process engine
out_dir                  ''          where to write series.npz and cavity_run.json at the end
baseline_round_trips     0           N > 0: measure N bare ping/pong round trips with the llrf
                                     node ('pair') and N with every controller at once
                                     ('pattern') for the benchmark, in baseline_blocks + 1
                                     blocks: before, between segments of the run, after
baseline_blocks          10          number of run segments the baseline blocks interleave
linger_s                 0.3         keep the node up after 'finished' so it reaches everyone
recorder                 false       a recorder_node takes part: wait for its /recorder/ack
                                     before step 0, after step 0, every recorder_window steps
                                     and before 'finished' (see virtual_cavity.ros.recorder_node)
recorder_window          400         at most 2 x this many steps unacknowledged (< QOS_DEPTH)
tuner_lead_steps         -1          steps the plant may run ahead of the tuner's answers: -1 =
                                     the piezo delay in whole samples, 0 = wait at every step
tuner_batch_steps        0           detuning and analysis samples in bursts of N steps (0 =
                                     min(4, lead // 2), at least 1; must divide check_every)
bag                      ''          record the run into this rosbag2 (MCAP) directory (must
                                     not exist or be empty): every sample published, every
                                     answer applied, /clock, the provenance and the run status
                                     (see "Recording" below)
bag_compression          ''          chunk compression of the bag: '' (none), 'zstd', 'lz4'
bag_analysis_topics      true        false: leave /cavity/forward, /cavity/reflected and
                                     /cavity/detuning_parts out of the bag
bag_block_steps          2048        hand the steps to the bag writer in blocks of N
provenance_file          ''          JSON object: the bag's run_provenance record (default:
                                     built from the scenario)
abort_reason_file        ''          on SIGINT/SIGTERM: if this file exists, the bag's status
                                     is 'failed' with its text as the reason (the orchestrator
                                     writes why it stops a run), else 'interrupted'
real_time                false       true: the real-time mode (virtual_cavity.ros.realtime_loop):
                                     the plant and the RF controller here at wall-clock pace,
                                     only the tuner over ROS 2 (controllers: [tuner] or none)
rt_block_steps           10          real-time mode: steps per block (10 = 100 us)
monitor_every            100         real-time mode: probe, forward, reflected, detuning parts
                                     published every N steps (the live view; 0 = never)
rt_priority              10          real-time mode: SCHED_FIFO priority of the loop (0 = do
                                     not ask); what was in force is reported
rt_mlock                 true        real-time mode: mlockall (reported)
scenario_file            ''          real-time mode: the run's parameter file, whose llrf_node
                                     section configures the RF controller run here (a node
                                     gets only its own and the shared section)
=======================  ==========  =========================================================

Recording (``bag``): the time master writes the bag itself, so that no fourth process reads
every message.  The steps go to a :class:`virtual_cavity.sim.recording.BagSink` -- the writer
of the in-process engine, so both engines' bags hold the same messages in the same order, byte
for byte -- in blocks of ``bag_block_steps`` once every value of a step is final (its drive
received, the piezo command of the step given); a writer thread encodes them (compiled) and
writes the chunks, beside the lockstep.  An answer is recorded as applied: the value and stamp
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

import gc
import json
import math
import os
import sys
import time
from pathlib import Path

from virtual_cavity.ros.common_node import Waiter, missing_lockstep_peers

NODE_NAME = 'cavity_node'

OWN_PARAMETERS = {
    'controllers': ['llrf', 'tuner'],
    'tuner_rate_divider': 1,
    'reply_timeout_s': 10.0,
    'discovery_timeout_s': 30.0,
    'discovery_settle_s': 0.5,
    'resend_s': 0.5,
    'clock_every': 100,
    'real_time_factor': 0.0,
    'check_every': 100,
    'out_dir': '',
    'baseline_round_trips': 0,
    'baseline_blocks': 10,
    'linger_s': 0.3,
    'recorder': False,
    'recorder_window': 400,
    'tuner_lead_steps': -1,
    'tuner_batch_steps': 0,
    'bag': '',
    'bag_compression': '',
    'bag_analysis_topics': True,
    'bag_block_steps': 2048,
    'provenance_file': '',
    'abort_reason_file': '',
    'real_time': False,
    'rt_block_steps': 10,
    'monitor_every': 100,
    'rt_priority': 10,
    'rt_mlock': True,
    'scenario_file': '',
}

SERIES_FILE = 'series.npz'


class _OpenLoopTuner:
    """No tuner controller: the piezo command is 0 V at every step."""

    def __init__(self):
        self.n_given = 0

    def published(self, k: int) -> None:
        pass

    def next_command(self) -> float:
        self.n_given += 1
        return 0.0


def piezo_lead_of(sc) -> int:
    """Whole samples of the scenario's piezo delay: how far the master may run ahead of the
    tuner's answers without changing the result (see lockstep.LateAnswers)."""
    from virtual_cavity.model.mechanics import DelaySplit

    return DelaySplit.of(sc.plant.piezo.delay_s, sc.plant.ts_s).whole
RUN_FILE = 'cavity_run.json'


class CavityNode:
    """The time master.  Build with the parsed ROS arguments, then :meth:`run`."""

    def __init__(self):
        import rclpy  # noqa: F401 - initialised by run_main
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String

        from virtual_cavity.lockstep import topics as T

        from virtual_cavity.ros import qos as Q
        from virtual_cavity.ros.common_node import NodeError, own_node, scenario_of, take_own_parameters
        from virtual_cavity.lockstep.protocol import LockstepError, ReplyTracker, Schedule, parse_roles, ts_ns_of

        self.T = T
        self.node = own_node(Node(NODE_NAME, automatically_declare_parameters_from_overrides=True))
        self.log = self.node.get_logger()
        own, rest = take_own_parameters(self.node, OWN_PARAMETERS)
        self.own = own
        self.scenario = sc = scenario_of(self.node, rest, '/**')
        try:
            self.roles = parse_roles(own['controllers'])
            self.schedule = Schedule(self.roles, int(own['tuner_rate_divider']))
            self.ts_ns = ts_ns_of(sc.plant.ts_s)
        except LockstepError as e:
            raise NodeError(str(e)) from None
        for name in ('reply_timeout_s', 'discovery_timeout_s'):
            if not own[name] > 0:
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be > 0')
        for name in ('resend_s', 'real_time_factor', 'linger_s', 'discovery_settle_s'):
            if not (own[name] >= 0 and math.isfinite(own[name])):
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
        for name in ('clock_every', 'baseline_round_trips'):
            if own[name] < 0:
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
        if own['baseline_blocks'] < 1:
            raise NodeError(f"parameter 'baseline_blocks' = {own['baseline_blocks']!r}: must be >= 1")
        if own['check_every'] < 1:
            raise NodeError(f"parameter 'check_every' = {own['check_every']!r}: must be >= 1")
        if own['baseline_round_trips'] and 'llrf' not in self.roles:
            raise NodeError('baseline_round_trips needs the llrf controller in controllers')
        # the llrf is awaited at every step; the tuner's answers go through LateAnswers
        self.tracker = ReplyTracker(self.ts_ns,
                                    Schedule(tuple(r for r in self.roles if r == 'llrf'), 1))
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
        self.NodeError = NodeError
        if own['bag_block_steps'] < 1:
            raise NodeError(f"parameter 'bag_block_steps' = {own['bag_block_steps']!r}: "
                            'must be >= 1')
        if own['real_time']:
            if 'llrf' in self.roles:
                raise NodeError("parameter 'controllers': the real-time mode runs the RF loop in "
                                "this node (a 100 kHz loop cannot cross DDS): give [tuner] or none")
            for name in ('rt_block_steps',):
                if own[name] < 1:
                    raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 1')
            for name in ('monitor_every', 'rt_priority'):
                if own[name] < 0:
                    raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
            if not own['scenario_file']:
                raise NodeError("parameter 'scenario_file' is required in the real-time mode: "
                                "the run's parameter file (its llrf_node section configures the "
                                'RF controller of this node)')
            from virtual_cavity.sim.config import ConfigError, load_scenario
            try:
                whole = load_scenario(own['scenario_file'])
            except ConfigError as e:
                raise NodeError(f"parameter 'scenario_file': {e}") from None
            # the RF controller's parameters from the file; the plant and run as given here
            import dataclasses
            self.scenario = sc = dataclasses.replace(sc, llrf=whole.llrf)
        self.bag = self._open_bag(own, sc) if own['bag'] else None
        #: the tuner failed the run (no answer, non-finite): nothing more to wait for
        self.tuner_failed = False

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
        self.status_pub = n.create_publisher(String, T.STATUS, Q.status_qos())
        self.String = String
        # reply subscriptions: callbacks unused, the lockstep loop takes the messages itself
        self.reply_topics = {r: T.ROLES[r][1] for r in ('llrf', 'tuner')}
        self.reply_subs = [n.create_subscription(Vector3Stamped, self.reply_topics[r],
                                                 lambda m: None, q, raw=True)
                           for r in ('llrf', 'tuner')]
        self.ping_pubs = {r: n.create_publisher(Vector3Stamped, T.PING_PONG[r][0], q)
                          for r in ('llrf', 'tuner')}
        self.pong_subs = [n.create_subscription(Vector3Stamped, T.PING_PONG[r][1],
                                                lambda m: None, q, raw=True)
                          for r in ('llrf', 'tuner')]
        # recorder: true -> the recorder handshake (virtual_cavity.ros.recorder_node.RecorderSync)
        self.rec = None
        #: steps whose samples were published again (resend_s, the recorder's step 0), and the
        #: answers to those repeats that came late (stale) or twice (duplicate): expected
        #: echoes, not faults of a controller
        self.resent: set = set()
        self.echoes: dict[str, dict[str, int]] = {}
        if own['recorder']:
            from virtual_cavity.ros.recorder_node import RecorderSync
            self.rec = RecorderSync(n, own['recorder_window'], own['reply_timeout_s'],
                                    NodeError)

    def _open_bag(self, own, sc):
        """The BagSink of ``own['bag']`` (NodeError naming the parameter when it cannot be)."""
        from virtual_cavity.storage.bag import BagError
        from virtual_cavity.sim.recording import BagSink, recording_topics
        prov = None
        if own['provenance_file']:
            try:
                doc = json.loads(Path(own['provenance_file']).read_text())
            except (OSError, ValueError) as e:
                raise self.NodeError(f"parameter 'provenance_file' = {own['provenance_file']!r}: "
                                     f'{e}') from None
            if not isinstance(doc, dict):
                raise self.NodeError(f"parameter 'provenance_file' = {own['provenance_file']!r}: "
                                     'not a JSON object')
            prov = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in doc.items()}
        extra = ()
        if own['real_time']:
            # the drive is this node's; the tuner's answers go in as they came, with the steps
            # they were applied at (virtual_cavity.ros.realtime_loop)
            topics = recording_topics(bool(own['bag_analysis_topics']), ('llrf',),
                                      int(own['clock_every']))
            extra = ((self.T.PIEZO, self.T.TYPES[self.T.PIEZO]),
                     (self.T.PIEZO_APPLIED, self.T.TYPES[self.T.PIEZO_APPLIED]))
        else:
            topics = recording_topics(bool(own['bag_analysis_topics']), self.roles,
                                      int(own['clock_every']))
        try:
            return BagSink(own['bag'], sc, 'real-time' if own['real_time'] else 'distributed',
                           clock_every=int(own['clock_every']),
                           compression=own['bag_compression'] or None, topics=topics,
                           rate_divider=self.schedule.rate_divider, provenance_record=prov,
                           extra_topics=extra)
        except BagError as e:
            raise self.NodeError(f"parameter 'bag' = {own['bag']!r}: {e}") from None

    def _close_bag(self, status: str, reason: str, stopped, exit_code: int,
                   extra: dict[str, str] | None = None) -> int:
        """Finalise the bag with the run's status; returns the exit code (2 if it failed)."""
        from virtual_cavity.storage.bag import BagError
        if exit_code == 130:
            abort = self.own['abort_reason_file']
            if abort and Path(abort).is_file():
                status, reason = 'failed', Path(abort).read_text().strip()
            else:
                status = 'interrupted'
        record = {'rejected_answers': json.dumps(self.tracker.counts),
                  'rejected_examples': json.dumps(self.tracker.examples, default=str),
                  'rejected_echoes': json.dumps(self.echoes)}
        record.update(extra or {})
        try:
            self.bag.close(status, reason, stopped, record)
        except BagError as e:
            self.log.error(f'recording: {e}')
            return exit_code or 2
        return exit_code

    # ------------------------------------------------------------------------------------

    def status(self, text: str) -> None:
        self.status_pub.publish(self.String(data=text))

    def _who(self, role: str) -> str:
        """'llrf_node (llrf controller, answers on /llrf/drive)', with the name of the node
        that publishes on the topic when it is another (an external controller)."""
        _, topic, default = self.T.ROLES[role]
        names = self._endpoint_names(topic)
        return f'{names or default} ({role} controller, answers on {topic})'

    def _endpoint_names(self, topic: str, wait_s: float = 0.0) -> str:
        """The nodes publishing on ``topic``; waits up to ``wait_s`` for the names of nodes
        whose endpoints DDS has found before their ROS node information."""
        t_end = time.monotonic() + wait_s
        while True:
            try:
                infos = self.node.get_publishers_info_by_topic(topic)
            except Exception:  # noqa: BLE001 - graph query during shutdown
                return ''
            unknown = any('_UNKNOWN_' in i.node_name for i in infos)
            if not unknown or time.monotonic() >= t_end:
                break
            time.sleep(0.05)
        names = sorted('a node not yet named' if '_UNKNOWN_' in i.node_name else
                       f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in infos)
        return ', '.join(names)

    def check_single_publishers(self) -> None:
        """NodeError when a reply topic has more than one publisher (two controllers of a role,
        e.g. two LLRF nodes started by mistake: the first answer would win, whichever it is) or
        /cavity/probe has another publisher than this node (a second time master)."""
        T = self.T
        for i, role in enumerate(('llrf', 'tuner')):
            if role not in self.roles:
                continue
            n = self.reply_subs[i].get_publisher_count()
            if n > 1:
                topic = T.ROLES[role][1]
                raise self.NodeError(
                    f'{n} publishers on {topic} ({self._endpoint_names(topic, 2.0) or "?"}): '
                    'exactly '
                    f'one {role} controller may answer (two {T.ROLES[role][2]}s started by '
                    'mistake, or another run in the same ROS_DOMAIN_ID?); the run is refused')
        n = self.node.count_publishers(T.PROBE)
        if n > 1:
            raise self.NodeError(
                f'{n} publishers on {T.PROBE} ({self._endpoint_names(T.PROBE, 2.0) or "?"}): '
                'another '
                'time master (cavity_node or player_node) runs in this ROS_DOMAIN_ID; the run '
                'is refused')

    def notes(self, clip_count: int) -> str:
        """What the 'finished' text adds to the reason: clipped piezo commands, rejected answers."""
        from virtual_cavity.sim.engine import clip_note
        out = [clip_note(clip_count)] if clip_count else []
        rej, total = [], 0
        for role, c in self.tracker.counts.items():
            echo = self.echoes.get(role, {})
            got = {kind: n - echo.get(kind, 0) for kind, n in c.items()}
            total += sum(got.values())
            kinds = ', '.join(f'{n} {kind}' for kind, n in got.items() if n)
            if kinds:
                rej.append(f'{role}: {kinds}')
        if rej:
            out.append(f'{total} answers rejected ({"; ".join(rej)})')
        return '; '.join(out)

    def wait_for_discovery(self, waiter: Waiter) -> float:
        """Wait until every awaited controller's endpoints are matched; returns the wait [s].

        Then it keeps watching for ``discovery_settle_s`` more: a second publisher on a reply
        topic (found a moment after the first) refuses the run before step 0.
        """
        T = self.T
        t0 = time.monotonic()
        t_found = None
        deadline = t0 + self.own['discovery_timeout_s']
        need_ping = self.own['baseline_round_trips'] > 0
        while True:
            missing = missing_lockstep_peers(self.roles, self.pubs, self.reply_subs)
            if need_ping:
                for i, role in enumerate(self.roles_baseline()):
                    ping, pong = T.PING_PONG[role]
                    if self.ping_pubs[role].get_subscription_count() < 1:
                        missing.append(f'no subscriber on {ping} ({T.ROLES[role][2]})')
                    if self.pong_subs[0 if role == 'llrf' else 1].get_publisher_count() < 1:
                        missing.append(f'no publisher on {pong} ({T.ROLES[role][2]})')
            if not missing:
                self.check_single_publishers()
                now = time.monotonic()
                if t_found is None:
                    t_found = now
                if now - t_found >= self.own['discovery_settle_s']:
                    return t_found - t0
            elif time.monotonic() > deadline:
                raise self.NodeError(
                    f'discovery timeout after {self.own["discovery_timeout_s"]:g} s: '
                    + '; '.join(missing) + ' (is the node running, in the same ROS_DOMAIN_ID, '
                    'within ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_STATIC_PEERS?)')
            waiter.wait(0.02)
            waiter.drain()

    def roles_baseline(self):
        return [r for r in ('llrf', 'tuner') if r in self.roles]

    def baseline(self, waiter: Waiter, n: int, roles) -> dict[str, float]:
        """n bare ping/pong round trips with the nodes of ``roles``, all at once per round trip.

        Same processes, message type, QoS and waiting as the lockstep, no computation: with
        roles ('llrf',) it is the bare round trip between two processes; with every configured
        role it is the lockstep's message pattern (the tuner at every rate_divider-th round
        trip) without the plant, the controllers and the analysis topics.
        """
        from virtual_cavity.wire.cdr import Vector3StampedCodec, decode_vector3_stamped

        encode = Vector3StampedCodec('ping').encode
        if n <= 0:
            return {'round_trips': 0, 'seconds': 0.0}
        T = self.T
        div = self.schedule.rate_divider
        # the tuner is pinged at the lockstep's tuner steps only (i % rate_divider == 0)
        sets = {}
        for tuner_step in (False, True):
            rs = [r for r in roles if r == 'llrf' or tuner_step]
            sets[tuner_step] = ([self.ping_pubs[r] for r in rs],
                                {2 + (0 if r == 'llrf' else 1) for r in rs})
        timeout = self.own['reply_timeout_s']
        resend = self.own['resend_s'] or timeout
        take, wait = waiter.take, waiter.wait
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        for i in range(1, n + 1):
            data = encode(0, i, 0.0, 0.0, 0.0)
            pubs, want = sets[i % div == 0]
            for pub in pubs:
                pub.publish(data)
            now = time.monotonic()
            t_resend, deadline = now + resend, now + timeout
            pending = set(want)
            while pending:
                for j in wait(min(t_resend, deadline) - now):
                    m = take(j)
                    if m is not None and j in pending and decode_vector3_stamped(m)[1] == i:
                        pending.discard(j)
                if not pending:
                    break
                now = time.monotonic()
                if now > deadline:
                    who = ', '.join(T.PING_PONG['llrf' if j == 2 else 'tuner'][1]
                                    for j in sorted(pending))
                    raise self.NodeError(f'baseline: no pong on {who} within {timeout:g} s')
                if now > t_resend:
                    for pub in pubs:
                        pub.publish(data)
                    t_resend = now + resend
        return {'round_trips': n, 'seconds': time.perf_counter() - t0,
                'cpu_s': time.process_time() - cpu0}

    def baselines(self, waiter: Waiter, n: int) -> dict[str, dict[str, float]]:
        """Both baselines, n round trips each: 'pair' (llrf only) and 'pattern' (all roles)."""
        out = {}
        if n > 0:
            out['pair'] = self.baseline(waiter, n, ('llrf',))
            if len(self.roles_baseline()) > 1:
                out['pattern'] = self.baseline(waiter, n, tuple(self.roles_baseline()))
        return out

    # ------------------------------------------------------------------------------------

    def run(self) -> int:
        if self.own['real_time']:
            from virtual_cavity.ros.realtime_loop import RealTimeRun
            return RealTimeRun(self).run()
        from virtual_cavity.sim.engine import DivergenceCheck, quench_info, with_note
        from virtual_cavity.wire.cdr import Vector3StampedCodec
        from virtual_cavity.wire.cdr import decode_vector3_stamped as dec
        from virtual_cavity.lockstep.protocol import ACCEPTED, LateAnswers, Pacer, n_steps
        from virtual_cavity.sim.engine import make_plant
        from virtual_cavity.sim.series import Series

        T, sc, own, log = self.T, self.scenario, self.own, self.log
        ts = sc.plant.ts_s
        ts_ns = self.ts_ns
        n = n_steps(sc.run.duration_s, ts)
        plant = make_plant(sc)
        check_every = own['check_every']
        check = DivergenceCheck(sc, check_every, plant)
        ser = Series.empty(n, ts)
        d = ser.data
        t_a, pr, fw, rf, dr = d['t_s'], d['probe'], d['forward'], d['reflected'], d['drive']
        det_a, lor_a, mic_a, pz_a, pv_a = (d['detuning_hz'], d['lorentz_hz'],
                                           d['microphonics_hz'], d['piezo_hz'], d['piezo_v'])
        # one wait set with the pongs for discovery and the baselines, one with the two reply
        # subscriptions only for the steps
        waiter = Waiter(self.node, self.reply_subs + self.pong_subs)
        step_waiter = Waiter(self.node, self.reply_subs[:1])
        tuner_waiter = Waiter(self.node, self.reply_subs[1:])
        tracker = self.tracker
        offer = tracker.offer
        late = LateAnswers(ts_ns, self.schedule.rate_divider, tracker) if 'tuner' in self.roles \
            else _OpenLoopTuner()
        self.late = late
        lead = self.lead
        t_take, t_wait = tuner_waiter.take, tuner_waiter.wait
        command_piezo, step_mechanics, step_rf = (plant.command_piezo, plant.step_mechanics,
                                                  plant.step_rf)
        det_sent: dict[int, bytes] = {}
        NodeError = self.NodeError

        def on_tuner(data, k):
            a_sec, a_nsec, _frame, x, _y, _z = dec(data)
            ns = a_sec * 1_000_000_000 + a_nsec
            kind = late.offer(ns, x)
            if kind == ACCEPTED:
                kr = ns // ts_ns
                det_sent.pop(kr, None)
                if not isfinite(x):
                    del late.values[kr]
                    self.tuner_failed = True
                    raise NodeError(self._non_finite('tuner', kr, x))
            else:
                self._log_rejected('tuner', kind, a_sec, a_nsec, k)

        def poll_tuner(k):
            while True:
                data = t_take(0)
                if data is None:
                    return
                on_tuner(data, k)

        batch = self.batch
        held: list[tuple] = []        # (publisher, bytes): the detuning samples held back
        held_an: list[tuple] = []     # and the analysis samples

        def flush():
            """Publish the samples held back: one burst, one wake-up of the tuner (recorder)."""
            for pub, b in held:
                pub.publish(b)
            for pub, b in held_an:
                pub.publish(b)
            held.clear()
            held_an.clear()

        def wait_tuner(k, m):
            """Block until the tuner's answer that gives the command of step m has come."""
            flush()
            j = m - m % div
            now = monotonic()
            deadline = now + timeout
            t_resend = now + resend if resend > 0 else never
            while late.values.get(j) is None:
                for _ in t_wait(min(deadline, t_resend) - now):
                    poll_tuner(k)
                if late.values.get(j) is not None:
                    return
                now = monotonic()
                if now >= deadline:
                    self.tuner_failed = True
                    raise NodeError(
                        f'no answer at step k={j} (t={j * ts:.6g} s) within {timeout:g} s '
                        f'(reply_timeout_s) from {self._who("tuner")}')
                if now >= t_resend:
                    b = det_sent.get(j)
                    if b is not None:
                        p_det.publish(b)
                        self.resent.add(j)
                    t_resend = now + resend

        def give(target, need, k):
            """Hand the piezo commands of the steps up to ``target`` to the plant, as far as the
            tuner has answered; wait for its answers until the one of step ``need`` is given."""
            while late.n_given <= target:
                m = late.n_given
                v = late.next_command()
                if v is None:
                    if m > need:
                        return
                    wait_tuner(k, m)
                    continue
                command_piezo(v)
                pv_a[m] = v

        def settle(k_done, wait_s):
            """After a failure: give the plant the tuner's answers that are here (waiting up to
            ``wait_s`` for the missing ones); the run ends at the last step with every answer."""
            t_end = monotonic() + wait_s
            try:
                flush()
                while True:
                    if has_tuner:
                        poll_tuner(k_done)
                    give(k_done - 1, -1, k_done)
                    if late.n_given >= k_done or monotonic() >= t_end:
                        break
                    t_wait(0.02)
            except (NodeError, KeyboardInterrupt):
                pass
            return min(k_done, late.n_given)
        bag = self.bag
        if bag is not None:
            from virtual_cavity.sim.recording import BlockFeed
            feed = BlockFeed(bag, ser, own['bag_block_steps'], NodeError)

        def to_bag(upto):
            """Hand the final steps below ``upto`` (drive and piezo command in) to the bag."""
            feed.feed(min(upto, late.n_given))
        pacer = Pacer(own['real_time_factor'], ts)
        clock_every = own['clock_every']
        timeout = own['reply_timeout_s']
        resend = own['resend_s']
        roles = self.roles
        has_llrf, has_tuner = 'llrf' in roles, 'tuner' in roles
        div = self.schedule.rate_divider
        p_probe, p_det, p_fwd, p_ref, p_parts = (self.pubs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        e_probe, e_det, e_fwd, e_ref, e_parts = (Vector3StampedCodec(T.FRAME_IDS[t]).encode
                                                 for t in T.CAVITY_SAMPLE_TOPICS)
        clock_pub, clock_msg = self.clock_pub, self.clock_msg
        take, wait = step_waiter.take, step_waiter.wait
        monotonic = time.monotonic
        isfinite = math.isfinite
        never = float('inf')
        rec = self.rec
        rec_w = rec.window if rec is not None else 0

        summary: dict[str, object] = {'steps_planned': n, 'controllers': list(roles),
                                      'tuner_rate_divider': div}
        status, reason, stopped = 'completed', '', None
        k_done = 0
        exit_code = 0
        wall0 = time.perf_counter()
        try:
            self.status(T.STATUS_WAITING)
            summary['discovery_s'] = self.wait_for_discovery(waiter)
            if self.rec is not None:
                self.rec.wait_for(0, own['discovery_timeout_s'], what='(recorder ready)')
            self.check_single_publishers()
            log.info(f'discovery done in {summary["discovery_s"]:.2f} s; controllers: '
                     f'{", ".join(roles) or "none (open loop)"}; {n} steps of {ts:g} s')
            nb = own['baseline_round_trips']
            # the baselines are measured in blocks interleaved with the run (before, between
            # segments of the run, after), so that a drift of the machine's load hits both
            nblk = max(1, min(own['baseline_blocks'], n)) if nb else 0
            seg = (n + nblk - 1) // nblk if nblk else n + 1
            per_block = nb // (nblk + 1) if nblk else 0
            blocks = [self.baselines(waiter, per_block)] if nb else []
            paused = 0.0
            cpu0 = time.process_time()
            self.status(T.STATUS_RUNNING)
            # the hot loop makes no reference cycles: the cyclic collector would only add
            # pauses (it runs again after the run)
            gc.disable()
            drive = 0j
            listen_fwd = listen_ref = listen_parts = True
            wall0 = time.perf_counter()
            for k in range(n):
                if nb and k and k % seg == 0:
                    give(k - 1, k - 1, k)       # the baseline's waiter would drop late answers
                    t_p = time.perf_counter()
                    blocks.append(self.baselines(waiter, per_block))
                    paused += time.perf_counter() - t_p
                if pacer.enabled:
                    pacer.wait(k)
                if bag is not None and feed.due(k):
                    to_bag(k)
                if rec_w and k % rec_w == 0:
                    rec.before_step(k)
                sec, nsec = divmod(k * ts_ns, 1_000_000_000)
                tracker.begin(k)
                # the RF loop's input first: the LLRF computes while the rest is done
                v = plant.probe
                probe_b = e_probe(sec, nsec, v.real, v.imag, 0.0)
                p_probe.publish(probe_b)
                s = plant.sample()
                det = s.detuning_hz
                det_b = e_det(sec, nsec, det, 0.0, 0.0)
                late.published(k)
                if has_tuner and k % div == 0:
                    det_sent[k] = det_b
                f = s.forward
                r = s.reflected
                # the detuning and the analysis topics go out in bursts of `batch` steps (one
                # wake-up of the tuner and of a recorder per burst); an analysis topic nobody
                # subscribes to is not published (looked up every check_every steps)
                held.append((p_det, det_b))
                if listen_fwd:
                    held_an.append((p_fwd, e_fwd(sec, nsec, f.real, f.imag, 0.0)))
                if listen_ref:
                    held_an.append((p_ref, e_ref(sec, nsec, r.real, r.imag, 0.0)))
                if listen_parts:
                    held_an.append((p_parts, e_parts(sec, nsec, s.lorentz_hz,
                                                     s.microphonics_hz, s.piezo_hz)))
                if batch == 1 or k == 0 or (k + 1) % batch == 0:
                    flush()
                if clock_every and k % clock_every == 0:
                    clock_msg.clock.sec = sec
                    clock_msg.clock.nanosec = nsec
                    clock_pub.publish(clock_msg)
                t_a[k] = s.t_s
                pr[k] = v
                fw[k] = f
                rf[k] = r
                det_a[k] = det
                lor_a[k] = s.lorentz_hz
                mic_a[k] = s.microphonics_hz
                pz_a[k] = s.piezo_hz
                # the tuner's answers that came (not awaited: the piezo delay lets them be late)
                if has_tuner:
                    poll_tuner(k)
                checking = k % check_every == 0
                if checking:
                    listen_fwd, listen_ref, listen_parts = (
                        p.get_subscription_count() > 0 for p in (p_fwd, p_ref, p_parts))
                if not checking:
                    # the mechanics of this step need the piezo commands up to k - lead only:
                    # computed while the LLRF controller works
                    give(k, k - lead, k)
                    step_mechanics()
                # --- wait for the LLRF's answer of step k
                if not tracker.complete:
                    now = monotonic()
                    deadline = now + timeout
                    if resend > 0:
                        t_resend = now + (min(resend, 0.25) if k == 0 else resend)
                    else:
                        t_resend = never
                    while True:
                        for i in wait(min(deadline, t_resend) - now):
                            data = take(i)
                            if data is None:
                                continue
                            a_sec, a_nsec, _frame, x, y, _z = dec(data)
                            kind = offer('llrf', a_sec * 1_000_000_000 + a_nsec, complex(x, y))
                            if kind != ACCEPTED:
                                self._log_rejected('llrf', kind, a_sec, a_nsec, k)
                        if tracker.complete:
                            break
                        now = monotonic()
                        if now >= deadline:
                            raise self.NodeError(
                                f'no answer at step k={k} (t={k * ts:.6g} s) within '
                                f'{timeout:g} s (reply_timeout_s) from ' + self._who('llrf'))
                        if now >= t_resend:
                            p_probe.publish(probe_b)
                            flush()
                            self.resent.add(k)
                            t_resend = now + resend
                if has_llrf:
                    drive = tracker.values['llrf']
                    if not (isfinite(drive.real) and isfinite(drive.imag)):
                        raise self.NodeError(self._non_finite('llrf', k, drive))
                dr[k] = drive
                if k == 0 and rec is not None:   # re-publish step 0 until recorded
                    rec.wait_for(1, resend=lambda: self._again(s, probe_b, det_b),
                                 what='after step 0')
                if checking:
                    # the check sees what the in-process engine sees: the commands of the
                    # steps before k (the saturation count), the drive of step k
                    give(k - 1, k - 1, k)
                    self.check_single_publishers()
                    why = check(v, det, drive)
                    if why:
                        status, reason, stopped = ('quench' if why.startswith('quench')
                                                   else 'unstable'), why, s.t_s
                        log.warning(f'run stopped as {status} at t={s.t_s:.6g} s: {why}')
                        break
                    give(k, k - lead, k)
                    step_mechanics()
                step_rf(drive)
                k_done = k + 1
            else:
                # every step done: the tuner's last answers, for the series and the recorder
                give(n - 1, n - 1, n - 1)
                # a second controller of a role that DDS found only during the run (it is
                # checked at every divergence check too) still fails a run that ended first
                self.check_single_publishers()
            wall = time.perf_counter() - wall0 - paused
            summary['cpu_s'] = time.process_time() - cpu0
            if nb:
                blocks.append(self.baselines(waiter, per_block))
            if rec is not None:
                rec.wait_for(k_done, what='at the end of the run')
        except self.NodeError as e:
            status, reason = 'failed', str(e)
            wall = time.perf_counter() - wall0
            blocks = []
            log.error(reason)
            exit_code = 2
            k_done = settle(k_done, 0.0 if self.tuner_failed else min(1.0, timeout))
        except KeyboardInterrupt:
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = time.perf_counter() - wall0
            blocks = []
            exit_code = 130
            # the recorder (another process) may already hold the step in progress and tuner
            # answers this node has not read yet: take the answers that are on their way (a
            # short wait), and keep the step in progress when its drive and every command up
            # to it are here, so that the series covers every step the bag holds
            k_done = settle(k_done, 0.3)
            k_now = k_done
            if (has_llrf and k_now < n and tracker.k == k_now and tracker.complete
                    and late.n_given > k_now):
                drive_now = tracker.values.get('llrf')
                if drive_now is not None and isfinite(drive_now.real) and isfinite(drive_now.imag):
                    dr[k_now] = drive_now
                    k_done = k_now + 1
        gc.enable()
        if bag is not None:
            try:
                to_bag(k_done)
            except NodeError as e:
                status, reason = 'failed', str(e)
                exit_code = exit_code or 2
            # the reason as the 'finished' status text gives it (clipped and rejected counts)
            exit_code = self._close_bag(status, with_note(reason, self.notes(plant.clip_count)),
                                        stopped, exit_code)
            summary['bag'] = {'dir': own['bag'], 'steps': feed.steps,
                              'message_counts': dict(bag.counts)}
        summary.update({
            'status': status, 'reason': reason, 'stopped_at_s': stopped,
            'steps': k_done, 'wall_s': wall,
            'steps_per_s': (k_done / wall) if wall > 0 else 0.0,
            'piezo_clip_count': plant.clip_count, 'quench': quench_info(plant),
            'rejected': tracker.counts, 'rejected_examples': tracker.examples,
            'rejected_echoes': self.echoes,
            'pacing_overruns': pacer.overruns, 'real_time_factor': own['real_time_factor'],
            'scenario': sc.name, 'seed': sc.run.seed, 'ts_s': ts,
        })
        for kind in ('pair', 'pattern'):
            blocks_k = [b[kind] for b in blocks if kind in b]
            rt = sum(b['round_trips'] for b in blocks_k)
            if rt:
                secs = sum(b['seconds'] for b in blocks_k)
                summary.setdefault('baseline', {})[kind] = {
                    'round_trips': rt, 'seconds': secs, 'round_trips_per_s': rt / secs,
                    'cpu_us_per_round_trip': 1e6 * sum(b['cpu_s'] for b in blocks_k) / rt,
                    'blocks_per_s': [b['round_trips'] / b['seconds'] for b in blocks_k]}
        rejected = tracker.rejected_total()
        if rec is not None:
            if exit_code == 2:        # a failed run: let the recorder take what was published
                try:
                    rec.wait_for(k_done, min(2.0, own['reply_timeout_s']))
                except (self.NodeError, KeyboardInterrupt):
                    pass
            summary['recorder'] = rec.summary()
        if exit_code != 130:
            try:
                self.status(T.finished_text(status, with_note(reason,
                                                              self.notes(plant.clip_count))))
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        if own['out_dir']:
            self._write(own['out_dir'], ser.truncated(k_done), summary)
        log.info(f'{status}: {k_done}/{n} steps in {wall:.3f} s '
                 f'({summary["steps_per_s"]:.0f} steps/s); {rejected} answers rejected'
                 + (f'; {pacer.overruns} pacing overruns' if pacer.enabled else '')
                 + ''.join(f'; baseline {kind} {b["round_trips_per_s"]:.0f} round trips/s'
                           for kind, b in summary.get('baseline', {}).items()))
        if exit_code != 130 and own['linger_s'] > 0:
            waiter.linger(own['linger_s'])
        waiter.close()
        step_waiter.close()
        tuner_waiter.close()
        if rec is not None:
            rec.close()
        if exit_code == 2:
            print(f'error: {reason}', file=sys.stderr, flush=True)
        return exit_code

    def _again(self, s, probe_b, det_b) -> None:
        """Publish the samples of step 0 again (the recorder missed some at start-up)."""
        T = self.T
        self.resent.add(0)
        probe, det, fwd, ref, parts = (self.pubs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        probe.publish(probe_b)
        det.publish(det_b)
        for pub, t, (x, y, z) in ((fwd, T.FORWARD, (s.forward.real, s.forward.imag, 0.0)),
                                  (ref, T.REFLECTED, (s.reflected.real, s.reflected.imag, 0.0)),
                                  (parts, T.DETUNING_PARTS,
                                   (s.lorentz_hz, s.microphonics_hz, s.piezo_hz))):
            m = self.msgs[t]
            m.header.stamp.sec = m.header.stamp.nanosec = 0
            m.vector.x, m.vector.y, m.vector.z = x, y, z
            pub.publish(m)
        if self.own['clock_every']:
            self.clock_pub.publish(self.clock_msg)

    def _non_finite(self, role: str, k: int, value) -> str:
        what = 'drive' if role == 'llrf' else 'piezo voltage'
        return (f'non-finite answer (NaN or infinity) from {self._who(role)} at step k={k} '
                f'(t={k * self.ts_ns / 1e9:.6g} s): {what} = {value!r}; the run is stopped '
                'before it reaches the plant')

    def _log_rejected(self, role, kind, sec, nanosec, k):
        from virtual_cavity.lockstep.protocol import DUPLICATE, STALE
        if kind in (STALE, DUPLICATE):
            ks, rem = divmod(sec * 1_000_000_000 + nanosec, self.ts_ns)
            if not rem and ks in self.resent:     # the answer to a sample published again
                c = self.echoes.setdefault(role, {})
                c[kind] = c.get(kind, 0) + 1
                return
        total = self.tracker.rejected_total()
        if total <= 10 or total % 1000 == 0:
            self.log.warning(f'answer of {role} rejected ({kind}): stamp '
                             f'{sec}.{nanosec:09d} at step k={k} '
                             f'(t_k = {k * self.ts_ns} ns); total rejected {total}')

    def _write(self, out_dir: str, ser, summary) -> None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        ser.save(out / SERIES_FILE)
        tmp = out / (RUN_FILE + '.tmp')
        tmp.write_text(json.dumps(summary, indent=1, default=str))
        os.replace(tmp, out / RUN_FILE)


def _body(argv):
    """cavity_node: the virtual cavity (plant) and lockstep time master (ROS 2 node).

usage: cavity_node --ros-args --params-file FILE [-p name:=value ...]

  publishes /cavity/probe, /cavity/forward, /cavity/reflected, /cavity/detuning,
  /cavity/detuning_parts (Vector3Stamped, stamp t_k = k Ts), /clock, /cavity/status;
  waits at every step for /llrf/drive (and /tuner/piezo every tuner_rate_divider steps)
  stamped t_k, then advances the plant.
  parameters: the shared section (/**) of a scenario file (plant, run.duration_s, run.seed)
  and runtime ones: controllers, tuner_rate_divider, reply_timeout_s, discovery_timeout_s,
  resend_s, clock_every, real_time_factor, check_every, out_dir, baseline_round_trips,
  linger_s (see the module docstring of virtual_cavity.ros.cavity_node).
"""
    return CavityNode().run()


def main(args=None) -> int:
    from virtual_cavity.ros.common_node import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

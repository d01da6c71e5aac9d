"""player_node: plays a recorded run (rosbag2 / MCAP bag) back onto the topics of the contract.

It is a time master like the cavity node, whose samples come from a bag instead of the plant:
step by step (one step = the messages of one log time), it publishes the recorded messages
unchanged (the same CDR bytes, so the recorded stamps), the controllers' inputs
(``/cavity/probe``, ``/cavity/detuning``) first, and ``/clock`` as recorded.  With ``into``
naming controller roles (``llrf``, ``tuner``), it does not publish their recorded answers
(``/llrf/drive``, ``/tuner/piezo``) but waits, at every step, for the answer of the node of
that role to the replayed input with its stamp (the lockstep rules of the cavity node: a
repeated sample after ``resend_s``, answers with another stamp are counted and ignored) --
open-loop re-evaluation: a (possibly different) controller sees exactly the recorded signals.
Without ``into`` it plays as fast as possible (or paced by ``real_time_factor``), in lockstep
only with a recorder (``recorder: true``).  The loop is the cavity node's
(:class:`virtual_cavity.lockstep.master.LockstepMaster`), with the bag as its step source
(:class:`BagSteps`).  It publishes 'waiting', 'running' and
'finished <status>[: <reason>]' on ``/cavity/status``, so controllers and a recorder end with it.

Parameters: :class:`virtual_cavity.sim.node_params.PlayerNodeParams` declares each with its
default, unit, range and meaning (docs/parameters.md lists them); a value out of its range is
refused at start.  ``bag`` is required.

Recording (``record_bag``): the player writes the bag itself, through the cavity node's path
(:class:`virtual_cavity.sim.recording.BagSink`, a writer thread): a step goes in once every
awaited answer of it is here.  Answers that never counted (stray, stale, future or repeated
stamps) are counted, with the first examples, in the bag's ``run_status`` record
(``rejected_answers``), as the cavity node does.

Exit code: 0 when the whole bag was played, 2 on an error (unreadable bag, no answer).
"""
from __future__ import annotations

import sys

from virtual_cavity import paramspec as PS
from virtual_cavity.lockstep.master import LockstepMaster
from virtual_cavity.lockstep.protocol import LockstepError, Schedule, parse_roles
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import Waiter
from virtual_cavity.ros.node_process import run_main
from virtual_cavity.ros.master_services import MasterServices
from virtual_cavity.ros.recorder_node import RecorderSync
from virtual_cavity.ros.time_master import TimeMasterNode
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.config import ros_value
from virtual_cavity.sim.recording import RECORDED_TOPICS, BagSink, MessageFeed, bag_ts_ns, steps_of
from virtual_cavity.storage.bag import BagError, bag_info

NODE_NAME = 'player_node'

#: the node's own parameters and their defaults (their declaration: PlayerNodeParams)
OWN_PARAMETERS = PS.defaults(NP.PlayerNodeParams)

RUN_FILE = 'player_run.json'


class PlayerNode(TimeMasterNode):
    """The player.  Build with the parsed ROS arguments (after rclpy.init), then :meth:`run`."""

    def __init__(self):
        super().__init__(NODE_NAME, OWN_PARAMETERS)
        T, own, NodeError = self.T, self.own, self.NodeError
        why = PS.outside(NP.PlayerNodeParams, own)
        if why:
            raise NodeError(why)
        if not own['bag']:
            raise NodeError("parameter 'bag' (the recording to play) is required")
        try:
            self.roles = parse_roles(own['into'])
            self.schedule = Schedule(self.roles, int(own['tuner_rate_divider']))
        except LockstepError as e:
            raise NodeError(f'parameter into / tuner_rate_divider: {e}') from None
        try:
            info = bag_info(own['bag'])
            self.ts_ns = bag_ts_ns(own['bag'], info)
        except BagError as e:
            raise NodeError(f'bag: {e}') from None
        self.info = info
        replaced = {T.ROLES[r][1] for r in self.roles}
        self.topics = [t for t in RECORDED_TOPICS if t in info['topics'] and t not in replaced]
        for r in self.roles:
            if T.ROLES[r][0] not in info['topics']:
                raise NodeError(f'bag {own["bag"]} has no {T.ROLES[r][0]}: nothing to feed the '
                                f'{r} controller')
        n = self.node
        q = Q.sample_qos()
        self.pubs = {t: n.create_publisher(Q.message_class(t), t,
                                           Q.clock_qos() if t == T.CLOCK else q)
                     for t in self.topics}
        self.reply_subscriptions()
        self.rec = None
        if own['recorder']:
            self.rec = RecorderSync(n, own['recorder_window'], own['reply_timeout_s'], NodeError)
        self.bag = self._open_bag() if own['record_bag'] else None
        # its parameters described, every set refused with the reason; the services answer from
        # the waits of the lockstep; parameter events of the controllers into its bag
        self.services = MasterServices(n, NODE_NAME, dict(own), OWN_PARAMETERS, self.bag,
                                       self.ts_ns, NodeError, also_fixed=self.rest)

    def _open_bag(self):
        """The BagSink of ``record_bag``: the topics published and the answers awaited."""
        T, own = self.T, self.own
        prov = self.provenance_record()
        if prov is None:
            prov = dict(self.info['metadata'].get('run_provenance', {}))
        answers = {T.ROLES[r][1] for r in self.roles}
        #: the recorded topics, in the order of one step: (topic, role whose answer it is)
        self.bag_topics = [(t, next((r for r in self.roles if T.ROLES[r][1] == t), None))
                           for t in RECORDED_TOPICS if t in self.topics or t in answers]
        try:
            return BagSink(own['record_bag'], None, 'replay', clock_every=0,
                           topics=[t for t, _ in self.bag_topics],
                           rate_divider=self.schedule.rate_divider, provenance_record=prov,
                           ts_s=self.ts_ns / 1e9)
        except BagError as e:
            raise self.NodeError(f"parameter 'record_bag' = {own['record_bag']!r}: {e}") from None

    def run(self) -> int:
        own = self.own
        waiter = Waiter(self.node, self.reply_subs)
        master = LockstepMaster(
            self.ts_ns, self.schedule, waiter, ('llrf', 'tuner'),
            timeout_s=own['reply_timeout_s'], resend_s=own['resend_s'],
            error_cls=self.NodeError, log=self.log, who=self._who, status=self.status,
            real_time_factor=own['real_time_factor'], recorder=self.rec,
            discovery_timeout_s=own['discovery_timeout_s'], linger_s=own['linger_s'])
        master.raw_answers = True
        master.channels.append(self.services)
        waiter.wait = self.services.waiting(waiter.wait, lambda: max(master.tracker.k, 0))
        # a publication in the moment of SIGINT/SIGTERM raises (context shut down): interrupted
        master.interrupted = lambda e: not self.node.context.ok()
        if self.bag is not None:
            master.feed = MessageFeed(self.bag, own['bag_block_steps'], self.NodeError)
            master.bag, master.bag_dir, master.bag_key = self.bag, own['record_bag'], 'recording'
        steps = BagSteps(self, master, waiter)
        steps.publish = self.services.each_step(steps.publish)
        return master.run(steps, self._close_bag)


class BagSteps:
    """A recorded bag as the step source of the player's :class:`LockstepMaster`: one step =
    the messages of one log time, published unchanged (the controllers' inputs first); the
    answers of the roles ``into`` are awaited instead of published."""

    def __init__(self, player: PlayerNode, master: LockstepMaster, waiter):
        T = player.T
        self.player, self.master, self.waiter = player, master, waiter
        self.pubs = player.pubs
        self.inputs = [t for t in (T.PROBE, T.DETUNING) if t in self.pubs]
        self.rest = [t for t in player.topics if t not in self.inputs]
        self.input_of = {r: T.ROLES[r][0] for r in player.roles}
        self.msgs: dict[str, bytes] = {}
        self.t = 0
        self.first_msgs: dict[str, bytes] | None = None
        self.first_k = self.last_k = None
        self.n_steps = 0

    def discover(self) -> float:
        return self.player.wait_for_discovery(self.waiter, check=False)

    def ready(self) -> None:
        p = self.player
        p.log.info(f'playing {p.own["bag"]}: {", ".join(p.topics)}'
                   + (f'; answers from {", ".join(p.roles)}' if p.roles else ''))

    def steps(self):
        p = self.player
        ts_ns = p.ts_ns
        pubs = self.pubs
        feed = self.master.feed
        try:
            for t, msgs in steps_of(p.own['bag'], p.topics):
                k, rem = divmod(t, ts_ns)
                if rem:
                    p.log.warning(f'log time {t} ns is not a multiple of Ts = {ts_ns} ns: its '
                                  'messages are published without waiting for answers')
                    for topic, data in msgs.items():
                        pubs[topic].publish(data)
                    if feed is not None:
                        feed.add([(tp, msgs[tp]) for tp, _ in p.bag_topics if tp in msgs], t,
                                 whole_step=False)
                    continue
                self.msgs, self.t = msgs, t
                yield k
        except BagError as e:
            raise p.NodeError(str(e)) from None

    def publish(self, k: int) -> None:
        msgs, pubs = self.msgs, self.pubs
        pending = self.master.tracker.pending
        for r, topic in self.input_of.items():
            if topic not in msgs:
                pending.discard(r)          # nothing to answer at this step
        for topic in self.inputs:
            data = msgs.get(topic)
            if data is not None:
                pubs[topic].publish(data)
        for topic in self.rest:
            data = msgs.get(topic)
            if data is not None:
                pubs[topic].publish(data)

    def resend(self, k: int, pending) -> None:
        for r in pending:
            self.pubs[self.input_of[r]].publish(self.msgs[self.input_of[r]])

    def again(self) -> None:
        """Publish the messages of the first step again (the recorder missed some)."""
        for topic, data in self.first_msgs.items():
            pub = self.pubs.get(topic)
            if pub is not None:
                pub.publish(data)

    def answered(self, k: int, values: dict) -> None:
        if self.first_k is None:
            self.first_k = k
            self.first_msgs = self.msgs
        feed = self.master.feed
        if feed is not None:             # the step, as published and answered, to the bag
            msgs = self.msgs
            feed.add([(t, values[r] if r is not None else msgs[t])
                      for t, r in self.player.bag_topics
                      if (r is None and t in msgs) or (r is not None and r in values)], self.t)

    def advance(self, k: int):
        self.last_k = k
        self.n_steps += 1
        return None

    def end(self) -> None:
        pass

    def failed(self, k_done: int, interrupted: bool) -> int:
        return k_done

    def finished_reason(self, reason: str) -> str:
        return reason

    def summary(self, summary: dict, k_done: int, wall_s: float) -> None:
        p = self.player
        summary.update({
            'bag': p.own['bag'], 'into': list(p.roles),
            'tuner_rate_divider': p.schedule.rate_divider, 'ts_ns': p.ts_ns,
            'topics_published': p.topics, 'steps': self.n_steps, 'first_step': self.first_k,
            'last_step': self.last_k,
            'answers': {r: self.master.accepted[r] for r in p.roles},
            'steps_per_s': self.n_steps / wall_s if wall_s > 0 else 0.0})

    def write(self, summary: dict, k_done: int) -> None:
        if self.player.own['out_dir']:
            self.player.write_summary(self.player.own['out_dir'], RUN_FILE, summary)

    def final_line(self, summary: dict) -> str:
        return (f'{summary["status"]}: {self.n_steps} steps played in {summary["wall_s"]:.3f} s '
                f'({summary["steps_per_s"]:.0f} steps/s)'
                + ''.join(f'; {n} answers from {r}' for r, n in summary['answers'].items()))


def command(params, python: str = sys.executable) -> list[str]:
    """``python -m virtual_cavity.ros.player_node --ros-args -p name:=value ...``"""
    cmd = [python, '-m', 'virtual_cavity.ros.player_node', '--ros-args']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={ros_value(v)}']
    return cmd


def _body(argv):
    """player_node: plays a recorded virtual-cavity run back onto its topics (ROS 2 node).

usage: player_node --ros-args -p bag:=BAG [-p into:=[llrf]] [-p name:=value ...]

  publishes the recorded /cavity/*, /llrf/drive, /tuner/piezo and /clock messages with their
  recorded stamps, step by step; with into:=[llrf] (or tuner) it does not publish that
  controller's recorded answers but waits for the live node's answer to every replayed input
  (open-loop re-evaluation).  /cavity/status: waiting, running, finished <status>.
  parameters: bag, into, tuner_rate_divider, reply_timeout_s, discovery_timeout_s, resend_s,
  real_time_factor, recorder, recorder_window, linger_s, out_dir (see the module docstring of
  virtual_cavity.ros.player_node).
"""
    return PlayerNode().run()


def main(args=None) -> int:
    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

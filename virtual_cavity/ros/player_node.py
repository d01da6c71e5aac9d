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
only with a recorder (``recorder: true``).  It publishes 'waiting', 'running' and
'finished <status>[: <reason>]' on ``/cavity/status``, so controllers and a recorder end with it.

Parameters:

======================  ==========  ==========================================================
name                    default     meaning
======================  ==========  ==========================================================
bag                     (required)  the recording to play (bag directory or .mcap file)
into                    []          controller roles that answer (llrf, tuner); their
                                    recorded answers are not published
tuner_rate_divider      1           the tuner (into: tuner) answers every Nth sample
reply_timeout_s         10.0        wall-clock wait for an answer, then stop (exit 2)
discovery_timeout_s     30.0        wall-clock wait for the answering nodes and the recorder
resend_s                0.5         re-publish the current input after this long without an
                                    answer (0 = never)
real_time_factor        0.0         0 = as fast as possible; r > 0: t_sim = r x t_wall
recorder                false       wait for a recorder_node's acknowledgements (as the cavity
                                    node does), so that it records every step
recorder_window         400         see cavity_node
linger_s                0.3         stay up after 'finished' so that it reaches everyone
out_dir                 ''          write player_run.json (summary) here
======================  ==========  ==========================================================

Exit code: 0 when the whole bag was played, 2 on an error (unreadable bag, no answer).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from collections.abc import Iterator

NODE_NAME = 'player_node'

OWN_PARAMETERS = {
    'bag': '',
    'into': [''],
    'tuner_rate_divider': 1,
    'reply_timeout_s': 10.0,
    'discovery_timeout_s': 30.0,
    'resend_s': 0.5,
    'real_time_factor': 0.0,
    'recorder': False,
    'recorder_window': 400,
    'linger_s': 0.3,
    'out_dir': '',
}

RUN_FILE = 'player_run.json'


def bag_ts_ns(path, info=None) -> int:
    """The sample period [ns] of a run recording: its provenance's ts_s, else the spacing of
    the first two /cavity/probe stamps (BagError when neither is there)."""
    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.storage.bag import BagError, bag_info, read_raw_messages
    from virtual_cavity.lockstep.protocol import LockstepError, ts_ns_of
    info = info or bag_info(path)
    ts = info['metadata'].get('run_provenance', {}).get('ts_s')
    try:
        return ts_ns_of(float(ts))
    except (TypeError, ValueError, LockstepError):
        pass
    stamps = []
    for _topic, _typ, t, _raw in read_raw_messages(path, [T.PROBE]):
        stamps.append(t)
        if len(stamps) == 2:
            return stamps[1] - stamps[0]
    raise BagError(f'{path}: cannot tell the sample period (no run_provenance ts_s and fewer '
                   'than two /cavity/probe messages)')


def steps_of(path, topics) -> Iterator[tuple[int, dict[str, bytes]]]:
    """(log time, {topic: CDR bytes}) per log time, in time order (one step of a run)."""
    from virtual_cavity.storage.bag import read_raw_messages
    cur_t, cur = None, {}
    for topic, _typ, t, raw in read_raw_messages(path, list(topics)):
        if t != cur_t:
            if cur:
                yield cur_t, cur
            cur_t, cur = t, {}
        cur[topic] = raw          # a repeated message of one topic and time: the last one
    if cur:
        yield cur_t, cur


class PlayerNode:
    """The player.  Build with the parsed ROS arguments (after rclpy.init), then :meth:`run`."""

    def __init__(self):
        from rclpy.node import Node
        from std_msgs.msg import String

        from virtual_cavity.lockstep import topics as T

        from virtual_cavity.ros import qos as Q
        from virtual_cavity.storage.bag import BagError, bag_info
        from virtual_cavity.ros.common_node import NodeError, own_node, take_own_parameters
        from virtual_cavity.lockstep.protocol import LockstepError, ReplyTracker, Schedule, parse_roles
        from virtual_cavity.sim.recording import RECORDED_TOPICS

        self.T = T
        self.NodeError = NodeError
        self.node = own_node(Node(NODE_NAME, automatically_declare_parameters_from_overrides=True))
        self.log = self.node.get_logger()
        own, _rest = take_own_parameters(self.node, OWN_PARAMETERS)
        self.own = own
        if not own['bag']:
            raise NodeError("parameter 'bag' (the recording to play) is required")
        try:
            self.roles = parse_roles(own['into'])
            self.schedule = Schedule(self.roles, int(own['tuner_rate_divider']))
        except LockstepError as e:
            raise NodeError(f'parameter into / tuner_rate_divider: {e}') from None
        for name in ('reply_timeout_s', 'discovery_timeout_s'):
            if not own[name] > 0:
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be > 0')
        for name in ('resend_s', 'real_time_factor', 'linger_s'):
            if not (own[name] >= 0 and math.isfinite(own[name])):
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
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
        self.tracker = ReplyTracker(self.ts_ns, self.schedule)

        n = self.node
        q = Q.sample_qos()
        self.pubs = {t: n.create_publisher(Q.message_class(t), t,
                                           Q.clock_qos() if t == T.CLOCK else q)
                     for t in self.topics}
        self.status_pub = n.create_publisher(String, T.STATUS, Q.status_qos())
        self.String = String
        self.reply_subs = [n.create_subscription(Q.message_class(T.ROLES[r][1]), T.ROLES[r][1],
                                                 lambda m: None, q, raw=True)
                           for r in ('llrf', 'tuner')]
        self.rec = None
        if own['recorder']:
            from virtual_cavity.ros.recorder_node import RecorderSync
            self.rec = RecorderSync(n, own['recorder_window'], own['reply_timeout_s'], NodeError)

    def status(self, text: str) -> None:
        self.status_pub.publish(self.String(data=text))

    def wait_for_discovery(self, waiter) -> float:
        from virtual_cavity.ros.common_node import missing_lockstep_peers

        t0 = time.monotonic()
        deadline = t0 + self.own['discovery_timeout_s']
        while True:
            missing = missing_lockstep_peers(self.roles, self.pubs, self.reply_subs)
            if not missing:
                return time.monotonic() - t0
            if time.monotonic() > deadline:
                raise self.NodeError(f'discovery timeout after {self.own["discovery_timeout_s"]:g}'
                                     ' s: ' + '; '.join(missing))
            waiter.wait(0.02)
            for i in range(len(waiter.subs)):
                while waiter.take(i) is not None:
                    pass

    def run(self) -> int:
        import gc

        from virtual_cavity.storage.bag import BagError
        from virtual_cavity.ros.common_node import Waiter
        from virtual_cavity.lockstep.protocol import ACCEPTED, Pacer
        from virtual_cavity.wire.cdr import decode_vector3_stamped as dec

        T, own, log = self.T, self.own, self.log
        ts_ns = self.ts_ns
        waiter = Waiter(self.node, self.reply_subs)
        take, wait = waiter.take, waiter.wait
        tracker = self.tracker
        offer = tracker.offer
        pacer = Pacer(own['real_time_factor'], ts_ns / 1e9)
        timeout, resend = own['reply_timeout_s'], own['resend_s']
        roles = self.roles
        div = self.schedule.rate_divider
        inputs = [t for t in (T.PROBE, T.DETUNING) if t in self.pubs]
        rest = [t for t in self.topics if t not in inputs]
        pubs = self.pubs
        input_of = {r: T.ROLES[r][0] for r in roles}
        roles_of = ('llrf', 'tuner')
        rec = self.rec
        monotonic = time.monotonic
        summary: dict[str, object] = {'bag': own['bag'], 'into': list(roles),
                                      'tuner_rate_divider': div, 'ts_ns': ts_ns,
                                      'topics_published': self.topics}
        status, reason = 'completed', ''
        k_done = 0       # steps played (answers complete)
        n_steps = 0
        first_k = last_k = None
        exit_code = 0
        answers: dict[str, int] = {r: 0 for r in roles}
        wall0 = time.perf_counter()
        wall = 0.0
        try:
            self.status(T.STATUS_WAITING)
            summary['discovery_s'] = self.wait_for_discovery(waiter)
            if rec is not None:
                rec.wait_for(0, own['discovery_timeout_s'], what='(recorder ready)')
            log.info(f'playing {own["bag"]}: {", ".join(self.topics)}'
                     + (f'; answers from {", ".join(roles)}' if roles else ''))
            self.status(T.STATUS_RUNNING)
            gc.disable()
            wall0 = time.perf_counter()
            for t, msgs in steps_of(own['bag'], self.topics):
                k, rem = divmod(t, ts_ns)
                if rem:
                    log.warning(f'log time {t} ns is not a multiple of Ts = {ts_ns} ns: its '
                                'messages are published without waiting for answers')
                    for topic, data in msgs.items():
                        pubs[topic].publish(data)
                    continue
                if rec is not None and k % rec.window == 0:
                    rec.before_step(k)
                if pacer.enabled:
                    pacer.wait(k)
                tracker.begin(k)
                for r in roles:
                    if input_of[r] not in msgs:
                        tracker.pending.discard(r)      # nothing to answer at this step
                for topic in inputs:
                    data = msgs.get(topic)
                    if data is not None:
                        pubs[topic].publish(data)
                for topic in rest:
                    data = msgs.get(topic)
                    if data is not None:
                        pubs[topic].publish(data)
                if not tracker.complete:
                    now = monotonic()
                    deadline = now + timeout
                    t_resend = now + (min(resend, 0.25) if first_k is None else resend) \
                        if resend > 0 else math.inf
                    while True:
                        for i in wait(min(deadline, t_resend) - now):
                            data = take(i)
                            if data is None:
                                continue
                            try:
                                a_sec, a_nsec, _frame, x, y, _z = dec(data)
                            except ValueError:
                                continue
                            role = roles_of[i]
                            kind = offer(role, a_sec * 1_000_000_000 + a_nsec)
                            if kind == ACCEPTED:
                                answers[role] += 1
                        if tracker.complete:
                            break
                        now = monotonic()
                        if now >= deadline:
                            who = ' and '.join(f'{T.ROLES[r][2]} (on {T.ROLES[r][1]})'
                                               for r in sorted(tracker.pending))
                            raise self.NodeError(f'no answer at step k={k} (t={t / 1e9:.6g} s) '
                                                 f'within {timeout:g} s (reply_timeout_s) from '
                                                 f'{who}')
                        if now >= t_resend:
                            for r in tracker.pending:
                                pubs[input_of[r]].publish(msgs[input_of[r]])
                            t_resend = now + resend
                if first_k is None:
                    first_k = k
                    if rec is not None:          # re-publish the first step until recorded
                        rec.wait_for(k + 1, resend=lambda m=msgs: self._again(m),
                                     what='after the first step')
                last_k = k
                n_steps += 1
                k_done = k + 1
            wall = time.perf_counter() - wall0
            if rec is not None and last_k is not None:
                rec.wait_for(k_done, what='at the end of the bag')
        except (self.NodeError, BagError) as e:
            status, reason = 'failed', str(e)
            wall = time.perf_counter() - wall0
            log.error(reason)
            exit_code = 2
        except KeyboardInterrupt:
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = time.perf_counter() - wall0
            exit_code = 130
        gc.enable()
        if rec is not None and exit_code == 2:
            try:
                rec.wait_for(k_done, min(2.0, timeout))
            except (self.NodeError, KeyboardInterrupt):
                pass
        summary.update({
            'status': status, 'reason': reason, 'steps': n_steps, 'first_step': first_k,
            'last_step': last_k, 'answers': answers, 'wall_s': wall,
            'steps_per_s': n_steps / wall if wall > 0 else 0.0,
            'rejected': tracker.counts, 'pacing_overruns': pacer.overruns,
            'real_time_factor': own['real_time_factor'],
        })
        if rec is not None:
            summary['recorder'] = rec.summary()
        if exit_code != 130:
            try:
                self.status(T.finished_text(status, reason))
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        if own['out_dir']:
            out = Path(own['out_dir'])
            out.mkdir(parents=True, exist_ok=True)
            tmp = out / (RUN_FILE + '.tmp')
            tmp.write_text(json.dumps(summary, indent=1, default=str))
            os.replace(tmp, out / RUN_FILE)
        log.info(f'{status}: {n_steps} steps played in {wall:.3f} s '
                 f'({summary["steps_per_s"]:.0f} steps/s)'
                 + ''.join(f'; {n} answers from {r}' for r, n in answers.items()))
        if exit_code != 130 and own['linger_s'] > 0:
            waiter.linger(own['linger_s'])
        waiter.close()
        if rec is not None:
            rec.close()
        if exit_code == 2:
            print(f'error: {reason}', file=sys.stderr, flush=True)
        return exit_code

    def _again(self, msgs: dict[str, bytes]) -> None:
        """Publish the messages of the first step again (the recorder missed some)."""
        for topic, data in msgs.items():
            pub = self.pubs.get(topic)
            if pub is not None:
                pub.publish(data)


def command(params, python: str = sys.executable) -> list[str]:
    """``python -m virtual_cavity.ros.player_node --ros-args -p name:=value ...``"""
    from virtual_cavity.sim.config import ros_value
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
    from virtual_cavity.ros.common_node import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

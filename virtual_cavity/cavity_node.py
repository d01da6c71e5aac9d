"""cavity_node: the plant as a ROS 2 node, and the time master of the lockstep.

At step k (t_k = k * Ts, stamped as the exact integer k * Ts_ns nanoseconds) it publishes the
plant's samples (``/cavity/probe``, ``/cavity/detuning`` first, then ``/cavity/forward``,
``/cavity/reflected``, ``/cavity/detuning_parts``; ``/clock`` every ``clock_every`` steps),
waits until every configured controller has answered with the stamp t_k (the tuner only at
``k % tuner_rate_divider == 0``), applies the answers over [t_k, t_k + Ts) and advances.  An
answer with another stamp never advances the plant: it is counted and logged.  The arithmetic
is the in-process engine's (same objects, same order), so the series are bit-identical.

Runtime parameters (own; everything else is the scenario, validated by virtual_cavity.config):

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
resend_s                 0.5         re-publish the current sample (same stamp) when no answer
                                     came for this long (start-up races); 0 = never
clock_every              100         publish /clock every N steps (0 = never)
real_time_factor         0.0         0 = as fast as possible; r > 0 paces t_sim = r * t_wall
check_every              100         divergence check period [steps], as the in-process engine
out_dir                  ''          where to write series.npz and cavity_run.json at the end
baseline_round_trips     0           N > 0: measure N bare ping/pong round trips with the llrf
                                     node (N/2 before, N/2 after the run) for the benchmark
linger_s                 0.3         keep the node up after 'finished' so it reaches everyone
=======================  ==========  =========================================================

The run lasts ``run.duration_s`` (a scenario parameter) = round(duration / Ts) steps.
Exit code: 0 for a completed (or physically unstable) run, 2 for an error (parameters,
discovery, a controller that does not answer).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

NODE_NAME = 'cavity_node'

OWN_PARAMETERS = {
    'controllers': ['llrf', 'tuner'],
    'tuner_rate_divider': 1,
    'reply_timeout_s': 10.0,
    'discovery_timeout_s': 30.0,
    'resend_s': 0.5,
    'clock_every': 100,
    'real_time_factor': 0.0,
    'check_every': 100,
    'out_dir': '',
    'baseline_round_trips': 0,
    'linger_s': 0.3,
}

SERIES_FILE = 'series.npz'
RUN_FILE = 'cavity_run.json'


class _ReplyWaiter:
    """Wait for messages on a few subscriptions with one reusable rcl wait set.

    The pattern of ``rclpy.wait_for_message``: a wait set holding the subscriptions (and the
    SIGINT guard condition), then ``take_message`` on each.  It avoids the executor's per-call
    rebuilding of its wait set, which is most of the cost of a round trip in rclpy.
    """

    def __init__(self, node, subs):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.signals import SignalHandlerGuardCondition

        self.node = node
        self.subs = list(subs)
        self.context = node.context
        self.sigint = SignalHandlerGuardCondition(context=self.context)
        self.ws = _rclpy.WaitSet(len(self.subs), 1, 0, 0, 0, 0, self.context.handle)
        self.handles = [s.handle for s in self.subs]
        self.types = [s.msg_type for s in self.subs]
        for h in self.handles:
            h.__enter__()

    def close(self):
        for h in self.handles:
            h.__exit__(None, None, None)
        self.sigint.destroy()

    def take(self, i: int):
        """Next message of subscription i, or None."""
        r = self.handles[i].take_message(self.types[i], False)
        return None if r is None else r[0]

    def wait(self, timeout_s: float) -> None:
        ws = self.ws
        ws.clear_entities()
        for h in self.handles:
            ws.add_subscription(h)
        ws.add_guard_condition(self.sigint.handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        if not self.context.ok():
            raise KeyboardInterrupt
        if self.sigint.handle.pointer in ws.get_ready_entities('guard_condition'):
            raise KeyboardInterrupt


class CavityNode:
    """The time master.  Build with the parsed ROS arguments, then :meth:`run`."""

    def __init__(self):
        import rclpy  # noqa: F401 - initialised by run_main
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String

        from . import topics as T
        from .common_node import NodeError, scenario_of, take_own_parameters
        from .lockstep import LockstepError, ReplyTracker, Schedule, parse_roles, ts_ns_of

        self.T = T
        self.node = Node(NODE_NAME, automatically_declare_parameters_from_overrides=True)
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
        for name in ('resend_s', 'real_time_factor', 'linger_s'):
            if not (own[name] >= 0 and math.isfinite(own[name])):
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
        for name in ('clock_every', 'baseline_round_trips'):
            if own[name] < 0:
                raise NodeError(f'parameter {name!r} = {own[name]!r}: must be >= 0')
        if own['check_every'] < 1:
            raise NodeError(f"parameter 'check_every' = {own['check_every']!r}: must be >= 1")
        if own['baseline_round_trips'] and 'llrf' not in self.roles:
            raise NodeError('baseline_round_trips needs the llrf controller in controllers')
        self.tracker = ReplyTracker(self.ts_ns, self.schedule)
        self.NodeError = NodeError

        q = T.sample_qos()
        n = self.node
        self.pubs = {t: n.create_publisher(Vector3Stamped, t, q) for t in T.CAVITY_SAMPLE_TOPICS}
        self.msgs = {}
        for t in T.CAVITY_SAMPLE_TOPICS:
            m = Vector3Stamped()
            m.header.frame_id = T.FRAME_IDS[t]
            self.msgs[t] = m
        self.clock_pub = n.create_publisher(Clock, T.CLOCK, T.clock_qos())
        self.clock_msg = Clock()
        self.status_pub = n.create_publisher(String, T.STATUS, T.status_qos())
        self.String = String
        # reply subscriptions: callbacks unused, the lockstep loop takes the messages itself
        self.reply_topics = {r: T.ROLES[r][1] for r in ('llrf', 'tuner')}
        self.reply_subs = [n.create_subscription(Vector3Stamped, self.reply_topics[r],
                                                 lambda m: None, q) for r in ('llrf', 'tuner')]
        self.ping_pub = n.create_publisher(Vector3Stamped, T.PING, q)
        self.pong_sub = n.create_subscription(Vector3Stamped, T.PONG, lambda m: None, q)
        self.ping_msg = Vector3Stamped()
        self.ping_msg.header.frame_id = 'llrf'

    # ------------------------------------------------------------------------------------

    def status(self, text: str) -> None:
        self.status_pub.publish(self.String(data=text))

    def _who(self, role: str) -> str:
        return f'{self.T.ROLES[role][2]} ({role} controller, answers on {self.T.ROLES[role][1]})'

    def wait_for_discovery(self, waiter: _ReplyWaiter) -> float:
        """Wait until every awaited controller's endpoints are matched; returns the wait [s]."""
        T = self.T
        t0 = time.monotonic()
        deadline = t0 + self.own['discovery_timeout_s']
        need_ping = self.own['baseline_round_trips'] > 0
        while True:
            missing = []
            for role in self.roles:
                in_topic, out_topic, node_name = T.ROLES[role]
                if self.pubs[in_topic].get_subscription_count() < 1:
                    missing.append(f'no subscriber on {in_topic} ({node_name})')
                sub = self.reply_subs[0 if role == 'llrf' else 1]
                if sub.get_publisher_count() < 1:
                    missing.append(f'no publisher on {out_topic} ({node_name})')
            if need_ping:
                if self.ping_pub.get_subscription_count() < 1:
                    missing.append(f'no subscriber on {T.PING} (llrf_node)')
                if self.pong_sub.get_publisher_count() < 1:
                    missing.append(f'no publisher on {T.PONG} (llrf_node)')
            if not missing:
                return time.monotonic() - t0
            if time.monotonic() > deadline:
                raise self.NodeError(
                    f'discovery timeout after {self.own["discovery_timeout_s"]:g} s: '
                    + '; '.join(missing) + ' (is the node running, in the same ROS_DOMAIN_ID, '
                    'within ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_STATIC_PEERS?)')
            waiter.wait(0.02)
            self._drain(waiter)

    def _drain(self, waiter: _ReplyWaiter) -> None:
        for i in range(len(waiter.subs)):
            while waiter.take(i) is not None:
                pass

    def baseline(self, waiter: _ReplyWaiter, n: int) -> Dict[str, float]:
        """n bare ping/pong round trips with the llrf node (same message type, same waiting)."""
        from .common_node import set_stamp

        if n <= 0:
            return {'round_trips': 0, 'seconds': 0.0}
        msg, pub = self.ping_msg, self.ping_pub
        ip = len(waiter.subs) - 1  # the pong subscription is last
        timeout = self.own['reply_timeout_s']
        resend = self.own['resend_s'] or timeout
        t0 = time.perf_counter()
        for i in range(1, n + 1):
            set_stamp(msg.header.stamp, i)
            pub.publish(msg)
            t_resend = time.monotonic() + resend
            deadline = time.monotonic() + timeout
            while True:
                m = waiter.take(ip)
                if m is not None:
                    if m.header.stamp.nanosec == msg.header.stamp.nanosec and \
                            m.header.stamp.sec == msg.header.stamp.sec:
                        break
                    continue
                now = time.monotonic()
                if now > deadline:
                    raise self.NodeError(f'baseline: no pong from llrf_node on {self.T.PONG} '
                                         f'within {timeout:g} s')
                if now > t_resend:
                    pub.publish(msg)
                    t_resend = now + resend
                waiter.wait(min(t_resend, deadline) - now)
        return {'round_trips': n, 'seconds': time.perf_counter() - t0}

    # ------------------------------------------------------------------------------------

    def run(self) -> int:
        import numpy as np  # noqa: F401

        from .common_node import set_stamp
        from .engine import DivergenceCheck
        from .lockstep import ACCEPTED, Pacer, n_steps
        from .plant import Plant
        from .series import Series

        T, sc, own, log = self.T, self.scenario, self.own, self.log
        ts = sc.plant.ts_s
        ts_ns = self.ts_ns
        n = n_steps(sc.run.duration_s, ts)
        plant = Plant(sc.plant, seed=sc.run.seed)
        check = DivergenceCheck(sc)
        check_every = own['check_every']
        ser = Series.empty(n, ts)
        d = ser.data
        t_a, pr, fw, rf, dr = d['t_s'], d['probe'], d['forward'], d['reflected'], d['drive']
        det_a, lor_a, mic_a, pz_a, pv_a = (d['detuning_hz'], d['lorentz_hz'],
                                           d['microphonics_hz'], d['piezo_hz'], d['piezo_v'])
        subs = self.reply_subs + [self.pong_sub]
        waiter = _ReplyWaiter(self.node, subs)
        tracker = self.tracker
        pacer = Pacer(own['real_time_factor'], ts)
        clock_every = own['clock_every']
        timeout = own['reply_timeout_s']
        resend = own['resend_s']
        roles = self.roles
        has_llrf, has_tuner = 'llrf' in roles, 'tuner' in roles
        div = self.schedule.rate_divider
        p_probe, p_det, p_fwd, p_ref, p_parts = (self.pubs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        m_probe, m_det, m_fwd, m_ref, m_parts = (self.msgs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        msgs = (m_probe, m_det, m_fwd, m_ref, m_parts)
        stamps = [m.header.stamp for m in msgs]
        clock_pub, clock_msg = self.clock_pub, self.clock_msg
        take, wait = waiter.take, waiter.wait
        monotonic = time.monotonic

        summary: Dict[str, object] = {'steps_planned': n, 'controllers': list(roles),
                                      'tuner_rate_divider': div}
        status, reason, stopped = 'completed', '', None
        k_done = 0
        exit_code = 0
        wall0 = time.perf_counter()
        try:
            self.status(T.STATUS_WAITING)
            summary['discovery_s'] = self.wait_for_discovery(waiter)
            log.info(f'discovery done in {summary["discovery_s"]:.2f} s; controllers: '
                     f'{", ".join(roles) or "none (open loop)"}; {n} steps of {ts:g} s')
            nb = own['baseline_round_trips']
            b1 = self.baseline(waiter, nb // 2)
            self.status(T.STATUS_RUNNING)
            piezo_v = 0.0
            drive = 0j
            wall0 = time.perf_counter()
            for k in range(n):
                if pacer.enabled:
                    pacer.wait(k)
                s = plant.sample()
                t_ns = k * ts_ns
                sec, nsec = divmod(t_ns, 1_000_000_000)
                for st in stamps:
                    st.sec = sec
                    st.nanosec = nsec
                v = s.probe
                vec = m_probe.vector
                vec.x = v.real
                vec.y = v.imag
                m_det.vector.x = s.detuning_hz
                tracker.begin(k)
                p_probe.publish(m_probe)
                p_det.publish(m_det)
                f = s.forward
                vec = m_fwd.vector
                vec.x = f.real
                vec.y = f.imag
                r = s.reflected
                vec = m_ref.vector
                vec.x = r.real
                vec.y = r.imag
                vec = m_parts.vector
                vec.x = s.lorentz_hz
                vec.y = s.microphonics_hz
                vec.z = s.piezo_hz
                p_fwd.publish(m_fwd)
                p_ref.publish(m_ref)
                p_parts.publish(m_parts)
                if clock_every and k % clock_every == 0:
                    clock_msg.clock.sec = sec
                    clock_msg.clock.nanosec = nsec
                    clock_pub.publish(clock_msg)
                # --- wait for the answers of step k
                if not tracker.complete:
                    t_wait = monotonic()
                    deadline = t_wait + timeout
                    t_resend = t_wait + (resend if resend > 0 else timeout + 1.0)
                    if k == 0 and resend > 0:
                        t_resend = t_wait + min(resend, 0.05)
                    while True:
                        for i in (0, 1):
                            m = take(i)
                            while m is not None:
                                role = 'llrf' if i == 0 else 'tuner'
                                st = m.header.stamp
                                kind = tracker.offer(role, st.sec * 1_000_000_000 + st.nanosec,
                                                     m.vector.x if i else
                                                     complex(m.vector.x, m.vector.y))
                                if kind != ACCEPTED:
                                    self._log_rejected(role, kind, st, k)
                                m = take(i)
                        if tracker.complete:
                            break
                        now = monotonic()
                        if now >= deadline:
                            missing = sorted(tracker.pending)
                            raise self.NodeError(
                                f'no answer at step k={k} (t={k * ts:.6g} s) within '
                                f'{timeout:g} s (reply_timeout_s) from '
                                + ' and '.join(self._who(r) for r in missing))
                        if now >= t_resend:
                            if 'llrf' in tracker.pending:
                                p_probe.publish(m_probe)
                            if 'tuner' in tracker.pending:
                                p_det.publish(m_det)
                            t_resend = now + (resend if resend > 0 else timeout + 1.0)
                        wait(min(deadline, t_resend) - now)
                vals = tracker.values
                if has_llrf:
                    drive = vals['llrf']
                if has_tuner and k % div == 0:
                    piezo_v = vals['tuner']
                t_a[k] = s.t_s
                pr[k] = v
                fw[k] = f
                rf[k] = r
                dr[k] = drive
                det_a[k] = s.detuning_hz
                lor_a[k] = s.lorentz_hz
                mic_a[k] = s.microphonics_hz
                pz_a[k] = s.piezo_hz
                pv_a[k] = piezo_v
                k_done = k + 1
                if k % check_every == 0:
                    why = check(v, s.detuning_hz, drive)
                    if why:
                        status, reason, stopped = 'unstable', why, s.t_s
                        log.warning(f'run stopped as unstable at t={s.t_s:.6g} s: {why}')
                        break
                plant.step(drive, piezo_v)
            wall = time.perf_counter() - wall0
            b2 = self.baseline(waiter, nb - nb // 2)
        except self.NodeError as e:
            status, reason = 'failed', str(e)
            wall = time.perf_counter() - wall0
            b1 = b2 = {'round_trips': 0, 'seconds': 0.0}
            log.error(reason)
            exit_code = 2
        except KeyboardInterrupt:
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = time.perf_counter() - wall0
            b1 = b2 = {'round_trips': 0, 'seconds': 0.0}
            exit_code = 130
        summary.update({
            'status': status, 'reason': reason, 'stopped_at_s': stopped,
            'steps': k_done, 'wall_s': wall,
            'steps_per_s': (k_done / wall) if wall > 0 else 0.0,
            'piezo_clip_count': plant.piezo.clip_count,
            'rejected': tracker.counts, 'rejected_examples': tracker.examples,
            'pacing_overruns': pacer.overruns, 'real_time_factor': own['real_time_factor'],
            'scenario': sc.name, 'seed': sc.run.seed, 'ts_s': ts,
        })
        rt = b1['round_trips'] + b2['round_trips']
        if rt:
            secs = b1['seconds'] + b2['seconds']
            summary['baseline'] = {'round_trips': rt, 'seconds': secs,
                                   'round_trips_per_s': rt / secs,
                                   'before_per_s': b1['round_trips'] / b1['seconds'],
                                   'after_per_s': (b2['round_trips'] / b2['seconds']
                                                   if b2['seconds'] else None)}
        rejected = tracker.rejected_total()
        if exit_code != 130:
            try:
                self.status(f'{T.STATUS_FINISHED_PREFIX} {status}')
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        if own['out_dir']:
            self._write(own['out_dir'], ser.truncated(k_done), summary)
        log.info(f'{status}: {k_done}/{n} steps in {wall:.3f} s '
                 f'({summary["steps_per_s"]:.0f} steps/s); {rejected} answers rejected'
                 + (f'; {pacer.overruns} pacing overruns' if pacer.enabled else '')
                 + (f'; baseline {summary["baseline"]["round_trips_per_s"]:.0f} round trips/s'
                    if 'baseline' in summary else ''))
        if exit_code != 130 and own['linger_s'] > 0:
            t_end = time.monotonic() + own['linger_s']
            try:
                while time.monotonic() < t_end:
                    waiter.wait(0.05)
                    self._drain(waiter)
            except KeyboardInterrupt:
                pass
        waiter.close()
        if exit_code == 2:
            print(f'error: {reason}', file=sys.stderr, flush=True)
        return exit_code

    def _log_rejected(self, role, kind, stamp, k):
        total = self.tracker.rejected_total()
        if total <= 10 or total % 1000 == 0:
            self.log.warning(f'answer of {role} rejected ({kind}): stamp '
                             f'{stamp.sec}.{stamp.nanosec:09d} at step k={k} '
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
  linger_s (see the module docstring of virtual_cavity.cavity_node).
"""
    node = CavityNode()
    try:
        return node.run()
    finally:
        node.node.destroy_node()


def main(args=None) -> int:
    from .common_node import run_main

    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

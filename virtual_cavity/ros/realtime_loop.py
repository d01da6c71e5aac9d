"""The cavity node's real-time mode: the plant at wall-clock pace, the tuner over ROS 2.

``cavity_node`` with ``real_time: true`` (``vcav run --real-time``) runs this loop instead of the
lockstep.  Why it is built so (docs/distributed.md, "Real-time mode"):

* the **RF loop runs in this process** (the scenario's compiled RF controller): a 100 kHz loop
  cannot cross DDS, whose publish/reply round trip takes about 290 us here (29 samples);
* the plant advances in blocks of ``rt_block_steps`` steps (default 10 = 100 us) against the
  monotonic clock: block k0 is computed when the wall clock reaches t0 + k0 Ts (a sleep, with
  a timer slack of 1 ns asked for), so the run keeps real time on average (a late block is
  followed at once by the next ones), never ahead; the tuner's answers queue in their
  subscription meanwhile and are taken (without waiting) at the start of each block;
* the **tuner loop crosses ROS 2 for real**: every ``tuner_rate_divider``-th sample goes out on
  ``/cavity/detuning``; the tuner node (ours or anyone's) answers on ``/tuner/piezo`` with the
  sample's stamp; the newest answer that has arrived is applied at the start of the next block
  and held until another one comes.  Nothing waits for an answer: a late one is applied late,
  an answer overtaken by a newer one is dropped (counted as stale), one never given leaves the
  last command in force (missing).  ``reply_timeout_s`` without any answer fails the run,
  naming the node;
* **what happened is recorded**: the bag holds every sample (as the lockstep bag), every answer
  as it came (``/tuner/piezo``, log time = the step at which it was taken) and each
  application (``/cavity/piezo_applied``: stamp = the step it acts from, x = the voltage [V],
  y = the step of the sample it answers, z = its latency [s]), so that ``vcav replay`` of the
  bag re-runs the plant with that schedule and gives the recorded series bit for bit;
* **live view**: ``/clock`` every ``clock_every`` steps (1 ms), the probe, forward, reflected
  and detuning parts every ``monitor_every`` steps (default 1 kHz), for ``ros2 topic echo/hz``,
  rqt or Foxglove; full rate goes to the bag only.

Measured and reported (``cavity_run.json`` ``real_time``, the bag's ``run_status``): the achieved
real-time factor, the plant's lateness against the wall clock (max, blocks more than 1 ms
late), the tuner latency (sample publication to application: p50, p99, max), late (applied
after the next sample went out), stale, missing and rejected answers, and which of SCHED_FIFO
and mlockall were in force.
"""
from __future__ import annotations

import ctypes
import gc
import json
import math
import os
import sys
import time

import numpy as np

def try_realtime_os(priority: int, lock_memory: bool) -> dict[str, str]:
    """Ask Linux for SCHED_FIFO (``priority`` > 0) for this thread and for mlockall; returns
    what is in force ('on' or why not)."""
    out = {}
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out['sched_fifo'] = f'on (priority {priority})'
        except (OSError, AttributeError) as e:
            out['sched_fifo'] = f'off ({e})'
    else:
        out['sched_fifo'] = 'off (rt_priority 0)'
    if lock_memory:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(1 | 2) != 0:          # MCL_CURRENT | MCL_FUTURE
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            out['mlockall'] = 'on'
        except (OSError, AttributeError) as e:
            out['mlockall'] = f'off ({e})'
    else:
        out['mlockall'] = 'off (rt_mlock false)'
    return out


def tight_timers() -> str:
    """Ask for a timer slack of 1 ns (Linux prctl PR_SET_TIMERSLACK; the default 50 us would
    make every sleep of the loop overshoot by that much); returns 'on' or why not."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(29, 1, 0, 0, 0) != 0:           # PR_SET_TIMERSLACK
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
        return 'on (1 ns)'
    except (OSError, AttributeError) as e:
        return f'off ({e})'


def undo_realtime_os(state: dict[str, str]) -> None:
    if state.get('sched_fifo', '').startswith('on'):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    if state.get('mlockall') == 'on':
        try:
            ctypes.CDLL(None).munlockall()
        except (OSError, AttributeError):
            pass


def latency_stats(latency_s) -> dict[str, float]:
    """p50, p99, max and mean [s] of the tuner latencies (NaN without any)."""
    a = np.asarray(latency_s, dtype=float)
    if not len(a):
        return {'n': 0, 'p50_s': math.nan, 'p99_s': math.nan, 'max_s': math.nan,
                'mean_s': math.nan}
    return {'n': int(len(a)), 'p50_s': float(np.percentile(a, 50)),
            'p99_s': float(np.percentile(a, 99)), 'max_s': float(a.max()),
            'mean_s': float(a.mean())}


class RealTimeRun:
    """The real-time loop of a :class:`virtual_cavity.ros.cavity_node.CavityNode` (its node,
    publishers, tuner subscription, parameters and bag)."""

    def __init__(self, cav):
        self.cav = cav

    def run(self) -> int:
        from virtual_cavity.lockstep.protocol import n_steps
        from virtual_cavity.ros.common_node import Waiter
        from virtual_cavity.sim.engine import with_note
        from virtual_cavity.sim.realtime import HeldPiezoLoop
        from virtual_cavity.sim.series import Series
        from virtual_cavity.model import stepcore as core
        from virtual_cavity.wire.cdr import Vector3StampedCodec
        from virtual_cavity.wire.cdr import decode_vector3_stamped as dec

        cav = self.cav
        T, sc, own, log = cav.T, cav.scenario, cav.own, cav.log
        NodeError = cav.NodeError
        ts = sc.plant.ts_s
        ts_ns = cav.ts_ns
        n = n_steps(sc.run.duration_s, ts)
        div = cav.schedule.rate_divider
        has_tuner = 'tuner' in cav.roles
        B = int(own['rt_block_steps'])
        mon = int(own['monitor_every'])
        clock_every = int(own['clock_every'])
        timeout = float(own['reply_timeout_s'])
        # every kernel loaded (or compiled) now, not in the first block of the real-time loop
        from virtual_cavity.sim.engine import compile_kernels
        t_compile = compile_kernels()
        loop = HeldPiezoLoop(sc, n)
        ser = Series.empty(n, ts)
        d = ser.data
        bag = cav.bag
        waiter = Waiter(cav.node, cav.reply_subs[1:])
        tw_take = waiter.take
        p_probe, p_det, p_fwd, p_ref, p_parts = (cav.pubs[t] for t in T.CAVITY_SAMPLE_TOPICS)
        e_probe, e_det, e_fwd, e_ref, e_parts = (Vector3StampedCodec(T.FRAME_IDS[t]).encode
                                                 for t in T.CAVITY_SAMPLE_TOPICS)
        e_applied = Vector3StampedCodec(T.FRAME_IDS[T.PIEZO_APPLIED]).encode
        clock_pub, clock_msg = cav.clock_pub, cav.clock_msg
        monotonic, sleep, perf = time.monotonic, time.sleep, time.perf_counter
        cost = [0.0, 0.0, 0.0]      # wall time in: answers, plant + RF loop, publishing [s]
        isfinite = math.isfinite

        counts = {'answers': 0, 'applied': 0, 'late': 0, 'stale': 0, 'future': 0,
                  'bad_stamp': 0, 'published': 0}
        latency: list[float] = []
        sent_wall: dict[int, float] = {}     # tuner sample step -> wall time of publication
        last_published = -1                  # the newest tuner sample out
        newest_j = -1                        # the newest answered sample (taken)
        pending = None                       # (j, v, raw) of the newest answer not applied
        hold = 0.0
        applied_j = -1
        late_max = 0.0
        late_1ms = 0
        t_last_answer = None
        status, reason, stopped = 'completed', '', None
        exit_code = 0
        k = 0
        block = 0
        rt_os: dict[str, str] = {}

        def take_answers(k_now):
            """Take every answer that has come; keep the newest valid one as ``pending``."""
            nonlocal pending, newest_j, t_last_answer
            while True:
                raw = tw_take(0)
                if raw is None:
                    return
                counts['answers'] += 1
                if bag is not None:
                    bag.write_message(T.PIEZO, bytes(raw), k_now * ts_ns)
                sec, nsec, _f, x, _y, _z = dec(raw)
                j, rem = divmod(sec * 1_000_000_000 + nsec, ts_ns)
                if rem or j % div:
                    counts['bad_stamp'] += 1
                    continue
                if j > last_published:
                    counts['future'] += 1
                    continue
                if j <= newest_j:
                    counts['stale'] += 1
                    continue
                if not isfinite(x):
                    raise NodeError(cav._non_finite('tuner', j, x))
                newest_j = j
                t_last_answer = monotonic()
                pending = (j, x)

        if bag is not None:
            from virtual_cavity.sim.recording import BlockFeed
            feed = BlockFeed(bag, ser, own['bag_block_steps'], NodeError)

        wall = 0.0
        t0 = monotonic()
        try:
            cav.status(T.STATUS_WAITING)
            disc_waiter = Waiter(cav.node, cav.reply_subs)
            try:
                disc = cav.wait_for_discovery(disc_waiter)
            finally:
                disc_waiter.close()
            log.info(f'kernels ready in {t_compile:.2f} s; discovery done in {disc:.2f} s; '
                     f'real-time mode: {n} steps of {ts:g} s in '
                     f'blocks of {B}; tuner every {div} steps over ROS 2'
                     + ('' if has_tuner else ' (none: open loop)'))
            rt_os = try_realtime_os(int(own['rt_priority']), bool(own['rt_mlock']))
            rt_os['timer_slack'] = tight_timers()
            # a thread that wants the GIL (this loop, after its sleep) gets it within 100 us,
            # not 5 ms, from the bag writer thread
            switch0 = sys.getswitchinterval()
            sys.setswitchinterval(1e-4)
            log.info(f'real-time scheduling: {rt_os}')
            cav.status(T.STATUS_RUNNING)
            gc.disable()
            cpu0 = time.process_time()
            t0 = monotonic() + 0.01
            t_last_answer = t0
            poller = cav.services.poller
            while k < n:
                due = t0 + k * ts
                now = monotonic()
                if now < due:                # wait for the wall clock (answers queue meanwhile)
                    sleep(due - now)
                    now = monotonic()
                lateness = now - due
                if lateness > late_max:
                    late_max = lateness
                if lateness > 1e-3:
                    late_1ms += 1
                pc0 = perf()
                if now >= poller.t_next:     # the parameter services, every 50 ms at most
                    cav.services.idle(k, now)
                if has_tuner:
                    take_answers(k)
                    if pending is not None:
                        j, v = pending
                        pending = None
                        hold = v
                        lat = now - sent_wall.pop(j, now)
                        latency.append(lat)
                        counts['applied'] += 1
                        if last_published > j:
                            counts['late'] += 1
                        applied_j = j
                        if bag is not None:
                            sec, nsec = divmod(k * ts_ns, 1_000_000_000)
                            bag.write_message(T.PIEZO_APPLIED,
                                              e_applied(sec, nsec, v, float(j), lat), k * ts_ns)
                        for old in [s for s in sent_wall if s < j]:
                            del sent_wall[old]
                    elif now - t_last_answer > timeout and counts['published']:
                        raise NodeError(
                            f'no answer from {cav._who("tuner")} for {timeout:g} s '
                            f'(reply_timeout_s) at step k={k} (t={k * ts:.6g} s); last applied '
                            f'answer: sample {applied_j}')
                m = min(B, n - k)
                pc1 = perf()
                view = Series(ts, {f: a[k:k + m] for f, a in d.items()})
                done, code = loop.advance(view, m, hold)
                pc2 = perf()
                # the tuner's samples of the block, then the live view
                if has_tuner:
                    j0 = k + (-k) % div
                    for j in range(j0, k + done, div):
                        sec, nsec = divmod(j * ts_ns, 1_000_000_000)
                        p_det.publish(e_det(sec, nsec, float(d['detuning_hz'][j]), 0.0, 0.0))
                        sent_wall[j] = monotonic()
                        last_published = j
                        counts['published'] += 1
                for j in range(k + (-k) % clock_every if clock_every else k + done, k + done,
                               clock_every or 1):
                    sec, nsec = divmod(j * ts_ns, 1_000_000_000)
                    clock_msg.clock.sec, clock_msg.clock.nanosec = sec, nsec
                    clock_pub.publish(clock_msg)
                if mon and (k + done) // mon > k // mon:
                    j = k + done - 1
                    sec, nsec = divmod(j * ts_ns, 1_000_000_000)
                    v, f, r = d['probe'][j], d['forward'][j], d['reflected'][j]
                    p_probe.publish(e_probe(sec, nsec, v.real, v.imag, 0.0))
                    p_fwd.publish(e_fwd(sec, nsec, f.real, f.imag, 0.0))
                    p_ref.publish(e_ref(sec, nsec, r.real, r.imag, 0.0))
                    p_parts.publish(e_parts(sec, nsec, float(d['lorentz_hz'][j]),
                                            float(d['microphonics_hz'][j]),
                                            float(d['piezo_hz'][j])))
                pc3 = perf()
                cost[0] += pc1 - pc0
                cost[1] += pc2 - pc1
                cost[2] += pc3 - pc2
                k += done
                block += 1
                if code != core.HEALTHY:
                    status = loop.check.status(code) if code > 0 else 'failed'
                    reason = (loop.check.reason(code) if code > 0 else
                              f'the plant refused step {k - 1} (code {-code})')
                    stopped = (k - 1) * ts
                    log.warning(f'run stopped as {status} at t={stopped:.6g} s: {reason}')
                    break
                if bag is not None and feed.due(k):
                    feed.feed(k)
            wall = monotonic() - t0
            cpu = time.process_time() - cpu0
        except NodeError as e:
            status, reason = 'failed', str(e)
            wall = monotonic() - t0
            cpu = 0.0
            log.error(reason)
            exit_code = 2
        except KeyboardInterrupt:
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = monotonic() - t0
            cpu = 0.0
            exit_code = 130
        except Exception:
            if cav.node.context.ok():
                raise
            # SIGINT/SIGTERM: rclpy's signal handler shut the context down under a publish
            # (RCLError 'context is invalid'): an interruption, the bag is finalised as one
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = monotonic() - t0
            cpu = 0.0
            exit_code = 130
        finally:
            gc.enable()
            undo_realtime_os(rt_os)
            if 'switch0' in locals():
                sys.setswitchinterval(switch0)
        k_done = k
        lat = latency_stats(latency)
        rt = {'block_steps': B, 'rate_divider': div, 'wall_s': wall,
              'real_time_factor': (k_done * ts / wall) if wall > 0 else 0.0,
              'lateness_max_s': late_max, 'blocks_late_over_1ms': late_1ms,
              'tuner_latency': lat, 'answers': dict(counts),
              'missing': max(0, counts['published'] - counts['applied'] - counts['stale']),
              'os': rt_os, 'cpu_s': cpu,
              'loop_us_per_block': {'answers': 1e6 * cost[0] / max(1, block),
                                    'plant_and_rf': 1e6 * cost[1] / max(1, block),
                                    'publishing': 1e6 * cost[2] / max(1, block)}}
        note = (f"real time x{rt['real_time_factor']:.4f}; lateness max "
                f"{1e3 * late_max:.3f} ms, {late_1ms} blocks > 1 ms; tuner latency p50 "
                f"{1e6 * lat['p50_s']:.0f} us, p99 {1e6 * lat['p99_s']:.0f} us, max "
                f"{1e6 * lat['max_s']:.0f} us; {counts['late']} late, {counts['stale']} stale, "
                f"{rt['missing']} missing answers")
        log.info(f'{status}: {k_done}/{n} steps; {note}')
        if bag is not None:
            try:
                feed.feed(k_done)
            except NodeError as e:
                status, reason, exit_code = 'failed', str(e), exit_code or 2
            rejected = {'tuner': {kind: counts[kind] for kind in ('stale', 'future', 'bad_stamp')}}
            exit_code = cav._close_bag(status, with_note(reason, note), stopped, exit_code, {
                'rejected_answers': json.dumps(rejected), 'rejected_examples': '[]',
                'rejected_echoes': '{}', 'real_time': json.dumps(rt, default=str)})
        summary = {'steps_planned': n, 'steps': k_done, 'status': status, 'reason': reason,
                   'stopped_at_s': stopped, 'wall_s': wall,
                   'steps_per_s': k_done / wall if wall > 0 else 0.0,
                   'controllers': list(cav.roles), 'tuner_rate_divider': div,
                   'piezo_clip_count': loop.plant.clip_count, 'real_time': rt,
                   'scenario': sc.name, 'seed': sc.run.seed, 'ts_s': ts,
                   'engine_mode': 'real-time'}
        if bag is not None:
            summary['bag'] = {'dir': own['bag'], 'steps': feed.steps,
                              'message_counts': dict(bag.counts)}
        if exit_code != 130:
            try:
                cav.status(T.finished_text(status, with_note(reason, note)))
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        if own['out_dir']:
            cav._write(own['out_dir'], ser.truncated(k_done), summary)
        if exit_code != 130 and own['linger_s'] > 0:
            waiter.linger(own['linger_s'])
        waiter.close()
        cav.services.close()
        if exit_code == 2:
            print(f'error: {reason}', file=sys.stderr, flush=True)
        return exit_code

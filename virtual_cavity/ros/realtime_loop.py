"""The cavity node's real-time mode: the plant at wall-clock pace, the tuner over ROS 2.

``cavity_node`` with ``real_time: true`` (``vcav run --real-time``) runs this loop instead of the
lockstep.  Why it is built so (docs/distributed.md, "Real-time mode"):

* the **RF loop runs in this process** (the scenario's compiled RF controller): a 100 kHz loop
  cannot cross DDS, whose publish/reply round trip takes about 290 us here (29 samples);
* the plant advances in blocks of ``rt_block_steps`` steps (default 10 = 100 us) against the
  monotonic clock: block k0 is computed when the wall clock reaches t0 + k0 Ts (a sleep, with
  a timer slack of 1 ns asked for), so the run keeps real time on average (a late block is
  followed at once by the next ones), never ahead; the tuner's answers queue in their
  subscription meanwhile and are taken (without waiting) at the start of each block (one
  compiled call over the subscriptions, :mod:`virtual_cavity.ros.rt_take`);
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
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from rclpy import signals as rclpy_signals

from virtual_cavity.lockstep import topics as CONTRACT  # the names outside a namespace
from virtual_cavity.lockstep.protocol import n_steps
from virtual_cavity.paramspec import live_used
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import Waiter, applied_text, plain
from virtual_cavity.ros.parameters import scenario_values
from virtual_cavity.sim.config import ConfigError, scenario_from_ros_params
from virtual_cavity.ros.rt_blocks import BlockLoop
from virtual_cavity.ros.rt_publish import PublishQueue, queue_only, rcl_symbols
from virtual_cavity.sim.engine import compile_kernels, with_note
from virtual_cavity.sim.realtime import HeldPiezoLoop, Pacing, SampleLedger, lateness_summary
from virtual_cavity.sim.recording import BlockFeed
from virtual_cavity.sim.rtblock import BlockCall
from virtual_cavity.sim.series import Series
from virtual_cavity.storage.bag import BagError
from virtual_cavity.threads import (fifo_threads, other_threads_normal, pin_realtime_thread,
                                    unpin_thread)
from virtual_cavity.sim.rtlive import LiveTable
from virtual_cavity.wire.cdr import (Vector3StampedCodec, clock_layout, encode_clock,
                                     encode_float64_array, vector3_stamped_layout)
from virtual_cavity.wire.cdr import decode_vector3_stamped as dec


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
    """Back to SCHED_OTHER where :func:`try_realtime_os` put it in force (``state`` is what it
    returned).  The memory lock stays until the process ends: munlockall took 0.32 s after a
    run here (the run's series is locked), when a Ctrl-C is to stop every node within 2 s."""
    if state.get('sched_fifo', '').startswith('on'):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


@contextmanager
def realtime_os(priority: int, lock_memory: bool) -> Iterator[dict[str, str]]:
    """The operating system set for the loop inside the ``with`` block, and set back after it.

    Inside: SCHED_FIFO and mlockall where Linux allows them (:func:`try_realtime_os`), a timer
    slack of 1 ns (:func:`tight_timers`), this thread alone on the last CPU and the process's
    other threads (DDS's) on the others (:func:`pin_realtime_thread`) under SCHED_FIFO one
    priority below (:func:`fifo_threads`: a DDS thread descheduled by an ordinary process
    would hold back the answers it receives and the locks the loop's publications take), the
    start-up's objects frozen out of the garbage collector (``gc.freeze``) and a GIL switch
    interval of 100 us (a thread that wants the GIL, this loop after its sleep, gets it within
    100 us, not 5 ms).  After: the garbage collector enabled and unfrozen (the loop disables
    it), the CPU affinity and the scheduling undone (the memory lock kept:
    :func:`undo_realtime_os`), the switch interval restored.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority (0: none).
    lock_memory : bool
        Ask for mlockall.

    Yields
    ------
    dict
        What is in force: ``sched_fifo``, ``mlockall``, ``timer_slack`` ('on ...' or why not).
    """
    state: dict[str, str] = {}
    switch0 = None
    cpus0 = os.sched_getaffinity(0)
    try:
        state.update(try_realtime_os(priority, lock_memory))
        state['timer_slack'] = tight_timers()
        state['cpu'] = pin_realtime_thread()
        state['other_threads'] = fifo_threads(priority - 1)
        switch0 = sys.getswitchinterval()
        sys.setswitchinterval(1e-4)
        gc.collect()
        gc.freeze()          # the objects of the start-up: never scanned again
        yield state
    finally:
        gc.unfreeze()
        gc.enable()
        if state.get('other_threads', '').endswith(f'SCHED_FIFO {priority - 1}'):
            other_threads_normal()
        unpin_thread(cpus0)
        undo_realtime_os(state)
        if switch0 is not None:
            sys.setswitchinterval(switch0)


@contextmanager
def stop_signals() -> Iterator[list]:
    """SIGINT and SIGTERM noted in the yielded list (the loop looks at it at every block)
    instead of rclpy's handlers inside the ``with`` block, rclpy's again after it.

    rclpy's handler shuts the context down from a thread of its own, and the loop learned of
    it when a publication failed: 0.84 s after the SIGINT at load 4 here (Ctrl-C is to stop
    every node within 2 s).  A Python handler runs in the loop's thread at once; the context
    stays up, so the final status still goes out.  Outside the main thread nothing changes
    (the list stays empty).
    """
    got: list = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    options = rclpy_signals.get_current_signal_handlers_options()
    rclpy_signals.uninstall_signal_handlers()
    old = {s: signal.signal(s, lambda signum, _frame: got.append(signum))
           for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, handler in old.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        rclpy_signals.install_signal_handlers(options)


def latency_stats(latency_s) -> dict[str, float]:
    """p50, p99, max and mean [s] of the tuner latencies (NaN without any)."""
    a = np.asarray(latency_s, dtype=float)
    if not len(a):
        return {'n': 0, 'p50_s': math.nan, 'p99_s': math.nan, 'max_s': math.nan,
                'mean_s': math.nan}
    return {'n': int(len(a)), 'p50_s': float(np.percentile(a, 50)),
            'p99_s': float(np.percentile(a, 99)), 'max_s': float(a.max()),
            'mean_s': float(a.mean())}


@dataclass
class Outcome:
    """How a real-time run ended.

    Attributes
    ----------
    status : str
        'completed', the divergence check's verdict or 'failed'.
    reason : str
        Why it did not complete ('' when it did).
    stopped_at_s : float or None
        Simulated time at which the plant stopped [s] (None: it did not).
    exit_code : int
        0, 2 (a failure) or 130 (interrupted).
    wall_s : float
        Wall time of the loop [s].
    cpu_s : float
        CPU time of the process during the loop [s] (0 when it failed).
    """

    status: str = 'completed'
    reason: str = ''
    stopped_at_s: float | None = None
    exit_code: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0

    def failed(self, reason: str, exit_code: int, wall_s: float) -> None:
        """Record a failure (``exit_code`` 2) or an interruption (130) after ``wall_s`` [s]."""
        self.status, self.reason, self.exit_code = 'failed', reason, exit_code
        self.wall_s, self.cpu_s = wall_s, 0.0


class TunerLink:
    """The tuner loop across ROS 2: the samples out, the answers in, the newest one applied.

    Every ``div``-th sample goes out on ``/cavity/detuning`` (:meth:`publish_samples`); at the
    start of each block the answers that have come are taken without waiting and the newest
    valid one is applied, held until another one comes (:meth:`take_and_apply`).  An answer
    whose stamp is no tuner sample is counted ``bad_stamp``, one for a sample not yet published
    ``future``, one overtaken by a newer answer ``stale``; a non-finite one fails the run, and
    so does ``timeout_s`` without any answer.  With a bag, every answer is written as it came
    (log time = the step at which it was taken) and every application on
    ``/cavity/piezo_applied``.

    Parameters
    ----------
    cav : CavityNode
        The node: its bag, sample time, error class and names of the controllers.
    take : callable
        ``take(0)``: the next raw answer that has come, or None (:meth:`Waiter.take`).
    publish : callable
        Publishes a serialised ``/cavity/detuning`` sample.
    encode : callable
        Encodes a ``/cavity/detuning`` sample ``(sec, nsec, x, y, z)``.
    div : int
        The tuner's rate divider [steps].
    timeout_s : float
        ``reply_timeout_s``: the longest time without any answer [s].

    Attributes
    ----------
    hold : float
        The piezo command in force [V].
    counts : dict
        Answers taken, applied, late, stale, future, bad_stamp; samples published.
    latency_s : list of float
        Sample publication to application of each applied answer [s].
    """

    def __init__(self, cav, take: Callable, publish: Callable, encode: Callable, div: int,
                 timeout_s: float, n_steps: int = 0):
        self.cav, self.take, self.publish, self.encode = cav, take, publish, encode
        self.bag, self.ts_ns, self.ts_s, self.T = cav.bag, cav.ts_ns, cav.scenario.plant.ts_s, cav.T
        self.div, self.timeout_s = div, timeout_s
        self.encode_applied = Vector3StampedCodec(cav.T.FRAME_IDS[cav.T.PIEZO_APPLIED]).encode
        self.counts = {'answers': 0, 'applied': 0, 'late': 0, 'stale': 0, 'future': 0,
                       'bad_stamp': 0, 'published': 0}
        self.latency_s: list[float] = []
        self.sent_wall: dict[int, float] = {}  # tuner sample step -> wall time of publication
        self.last_published = -1               # the newest tuner sample out
        self.newest_j = -1                     # the newest answered sample (taken)
        self.pending = None                    # (j, v) of the newest answer not applied
        self.hold = 0.0
        self.applied_j = -1
        self.t_last_answer = 0.0
        #: the answers and applications for the bag, handed over with the samples (the loop
        #: never takes the bag writer's lock: a block table being written holds it for ms)
        self.bag_out: tuple[list, list, list] = ([], [], [])
        self.ledger = SampleLedger(-(-int(n_steps) // div), div)
        self.block = 0                         # the loop's block now (the ledger's clock)
        self.n_samples = -(-int(n_steps) // div)
        #: the send times [ns] by sample when the block's compiled call publishes the samples
        #: (:meth:`publish_from`), else None (published here, through rclpy)
        self.sent_ns = None
        self.failed = None
        self.first_note = ''                   # the first application, to be logged
        self.how = 'rclpy, from the loop'

    def publish_from(self, block_call, publisher, queue=None) -> str:
        """Let the block's compiled call publish the samples (``block_call``: the loop's
        :class:`~virtual_cavity.sim.rtblock.BlockCall`, ``publisher``: the rclpy publisher of
        ``/cavity/detuning``) where ``librcl`` is at hand: through ``rcl`` itself, or with a
        ``queue`` (a :class:`~virtual_cavity.ros.rt_publish.PublishQueue` of that publisher
        alone) handed to its thread in order; returns how they go out."""
        syms = rcl_symbols()
        c_send = None if queue is None else queue.c_sender(0)
        if syms is None and c_send is None:
            self.how = 'rclpy, from the loop (librcl not found)'
            return self.how
        target, fn = c_send or (publisher.handle.pointer, syms[0])
        self.sent_ns = block_call.publish_samples(
            target, fn, self.encode(0, 0, 0.0, 0.0, 0.0), self.div, self.ts_ns, self.n_samples)
        if c_send is None:
            self.failed = lambda: block_call.failed
            self.how = 'from the block\'s compiled call (rcl, without the GIL)'
        else:           # a full queue is counted there (dropped), not a failure of the run
            self.failed = lambda: 0
            self.how = 'queued by the block\'s compiled call, published by a thread of their own'
        return self.how

    def start(self, t0: float) -> None:
        """The wait for the first answer counts from ``t0`` (monotonic, [s])."""
        self.t_last_answer = t0

    def take_answers(self, k_now: int) -> None:
        """Take every answer that has come; keep the newest valid one as ``pending``."""
        counts, bag, ts_ns, div = self.counts, self.bag, self.ts_ns, self.div
        while True:
            raw = self.take(0)
            if raw is None:
                return
            counts['answers'] += 1
            if bag is not None:
                self.to_bag(CONTRACT.PIEZO, bytes(raw), k_now * ts_ns)   # (the bag's names)
            sec, nsec, _f, x, _y, _z = dec(raw)
            j, rem = divmod(sec * 1_000_000_000 + nsec, ts_ns)
            if rem or j % div:
                counts['bad_stamp'] += 1
                continue
            if j > self.last_published:
                counts['future'] += 1
                continue
            if j <= self.newest_j:
                counts['stale'] += 1
                self.ledger.answered(j)
                continue
            if not math.isfinite(x):
                raise self.cav.NodeError(self.cav._non_finite('tuner', j, x))
            self.newest_j = j
            self.t_last_answer = time.monotonic()
            if self.pending is not None:
                self.ledger.superseded(self.pending[0])
            self.pending = (j, x)

    def take_and_apply(self, k: int, now: float) -> bool:
        """At the start of the block from step ``k`` (monotonic time ``now`` [s]): take the
        answers, apply the newest; True when one was applied (:attr:`hold` changed).  The
        silence of the tuner is :meth:`check_timeout`'s (the loop asks it every 50 ms)."""
        self.take_answers(k)
        if self.pending is None:
            return False
        self.apply(k, now)
        return True

    def check_timeout(self, k: int, now: float) -> None:
        """Fail the run when no answer has come for ``timeout_s`` at step ``k`` (monotonic
        time ``now`` [s]) after a sample went out; the first application logged here."""
        if self.first_note:
            self.cav.log.info(self.first_note)
            self.first_note = ''
        if now - self.t_last_answer > self.timeout_s and self.counts['published']:
            raise self.cav.NodeError(
                f'no answer from {self.cav._who("tuner")} for {self.timeout_s:g} s '
                f'(reply_timeout_s) at step k={k} (t={k * self.ts_s:.6g} s); last applied '
                f'answer: sample {self.applied_j}')

    def apply(self, k: int, now: float) -> None:
        """The pending answer in force from step ``k`` (monotonic time ``now`` [s]): its
        latency measured, the application recorded."""
        j, v = self.pending
        self.pending = None
        self.hold = v
        sent_wall = self.sent_wall
        lat = now - sent_wall.pop(j, now)
        self.latency_s.append(lat)
        self.counts['applied'] += 1
        self.ledger.answered(j)
        if self.counts['applied'] == 1:   # logged with the next check (a log call: ~0.1 ms)
            self.first_note = (f'first tuner answer applied at step k={k} (t={k * self.ts_s:.6g}'
                               f' s): sample {j}, latency {1e3 * lat:.3g} ms')
        if self.last_published > j:
            self.counts['late'] += 1
        self.applied_j = j
        if self.bag is not None:
            sec, nsec = divmod(k * self.ts_ns, 1_000_000_000)
            self.to_bag(CONTRACT.PIEZO_APPLIED, self.encode_applied(sec, nsec, v, float(j), lat),
                        k * self.ts_ns)
        for old in [s for s in sent_wall if s < j]:
            del sent_wall[old]

    def to_bag(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        """Hold a message for the bag (written by :meth:`flush_bag`)."""
        topics, payloads, times = self.bag_out
        topics.append(topic)
        payloads.append(cdr)
        times.append(log_time_ns)

    def flush_bag(self) -> None:
        """Hand the held messages to the bag's writer (queued, no wait)."""
        if self.bag is not None and self.bag_out[0]:
            self.bag.write_messages(*self.bag_out)
            self.bag_out = ([], [], [])

    def publish_samples(self, k: int, k_end: int, detuning_hz, half_bandwidth_hz) -> None:
        """Publish the tuner's samples among steps ``k`` .. ``k_end - 1`` (``detuning_hz``,
        ``half_bandwidth_hz``: the LLRF's estimates [Hz] by step, x and y of the message) and
        note when each went out; after :meth:`publish_from` the block's call has published
        them: only noted here (a failed publication raises RuntimeError: as rclpy's, an
        interruption when the context is down)."""
        counts, ts_ns, div = self.counts, self.ts_ns, self.div
        ledger, block, sent_ns = self.ledger, self.block, self.sent_ns
        if sent_ns is not None and self.failed():
            raise RuntimeError(f'{self.failed()} tuner samples could not be published '
                               '(rcl_publish_serialized_message)')
        for j in range(k + (-k) % div, k_end, div):
            if sent_ns is None:
                sec, nsec = divmod(j * ts_ns, 1_000_000_000)
                self.publish(self.encode(sec, nsec, float(detuning_hz[j]),
                                         float(half_bandwidth_hz[j]), 0.0))
                self.sent_wall[j] = time.monotonic()
            else:                             # published by the block's call (publish_from)
                self.sent_wall[j] = 1e-9 * int(sent_ns[j // div])
            ledger.published(j, block, self.newest_j < self.last_published)
            self.last_published = j
            counts['published'] += 1

    @property
    def missing(self) -> int:
        """Samples published whose answer was never applied nor overtaken."""
        c = self.counts
        return max(0, c['published'] - c['applied'] - c['stale'])


class LiveView:
    """The live view of a real-time run: ``/clock`` every ``clock_every`` steps and the probe,
    forward, reflected and detuning parts every ``monitor_every`` steps (the newest sample),
    with the ``/cavity/monitor`` message of that sample (``monitor``).

    Parameters
    ----------
    clock : callable
        ``send(bytes)``: publishes a serialised ``/clock`` message.
    monitors : tuple
        ``(send, encode)`` of the probe, forward, reflected and detuning-parts topics.
    clock_every : int
        Steps between ``/clock`` messages (0: none).
    monitor_every : int
        Steps between the monitor samples (0: none).
    ts_ns : int
        Sample time [ns].
    monitor : callable, optional
        ``send(bytes)``: publishes a serialised ``/cavity/monitor`` message (None: none).
    phase : int
        The monitor samples are the steps ``j`` with ``(j + 1 + phase) % monitor_every == 0``
        [steps] (0: the last step of each period; a cryomodule staggers its cavities').
    """

    def __init__(self, clock: Callable, monitors: tuple, clock_every: int, monitor_every: int,
                 ts_ns: int, monitor: Callable | None = None, phase: int = 0):
        self.clock_send = clock
        self.monitors = monitors
        self.monitor_send = monitor
        self.clock_every, self.mon, self.ts_ns = clock_every, monitor_every, ts_ns
        self.phase = int(phase) % monitor_every if monitor_every else 0

    def next_end(self, k_end: int) -> int:
        """After a block that ended at step ``k_end``: the least end of a later block that has
        something to publish (the blocks are contiguous)."""
        out = 1 << 62
        if self.clock_every:
            out = k_end + (-k_end) % self.clock_every + 1
        if self.mon:
            out = min(out, k_end + self.mon - (k_end + self.phase) % self.mon)
        return out

    def publish(self, k: int, k_end: int, d: dict) -> None:
        """The live view of the block of steps ``k`` .. ``k_end - 1`` (``d``: the run's series
        data by field)."""
        ts_ns, every, send = self.ts_ns, self.clock_every, self.clock_send
        for j in range(k + (-k) % every if every else k_end, k_end, every or 1):
            send(encode_clock(*divmod(j * ts_ns, 1_000_000_000)))
        mon, ph = self.mon, self.phase
        if mon and (k_end + ph) // mon > (k + ph) // mon:
            j = k_end - 1
            sec, nsec = divmod(j * ts_ns, 1_000_000_000)
            (p_probe, e_probe), (p_fwd, e_fwd), (p_ref, e_ref), (p_parts, e_parts) = self.monitors
            # the contract's probe, forward, reflected: as measured
            v, f, r = (d['probe_measured'][j], d['forward_measured'][j],
                       d['reflected_measured'][j])
            p_probe(e_probe(sec, nsec, v.real, v.imag, 0.0))
            p_fwd(e_fwd(sec, nsec, f.real, f.imag, 0.0))
            p_ref(e_ref(sec, nsec, r.real, r.imag, 0.0))
            p_parts(e_parts(sec, nsec, float(d['lorentz_hz'][j]),
                            float(d['microphonics_hz'][j]), float(d['piezo_hz'][j])))
            if self.monitor_send is not None:      # topics.MONITOR_FIELDS
                self.monitor_send(encode_float64_array((
                    float(j), v.real, v.imag, f.real, f.imag, r.real, r.imag,
                    float(d['detuning_estimate_hz'][j]),
                    float(d['half_bandwidth_estimate_hz'][j]), float(d['detuning_hz'][j]),
                    float(d['piezo_v'][j]))))


class RfLive:
    """The real-time mode's RF loop (in the cavity node) with a live set point and gains: its
    live parameters (``live_used`` of the scenario's RF controller: ``setpoint_v``,
    ``setpoint_phase_deg``, ``kp``, ``ki`` for a PI) are declared on the cavity node; a set is
    validated with the whole scenario (:meth:`accept`, ``SetGuard``'s apply) and applied at the
    start of the next block (:meth:`apply`, from the loop): the controller's parameters rebuilt
    in place, its state kept, the event said on ``/llrf/events`` (recorded in the bag as
    ``llrf_node``'s are; ``vcav replay`` of the recording applies it at the same step)."""

    def __init__(self, cav):
        self.cav = cav
        self.values = scenario_values(cav.scenario, 'llrf_node')
        self.names = live_used(cav.scenario.llrf)
        #: (llrf parameters, {name: value}) accepted, not applied yet
        self.pending = None
        #: why every set is refused ('': sets accepted; the vector_sum topology's loop sets it)
        self.refused = ''
        # (the class by the contract's name: in a cavity's namespace the name has its prefix)
        self.pub = cav.node.create_publisher(Q.message_class(CONTRACT.EVENTS['llrf']),
                                             cav.T.EVENTS['llrf'], Q.status_qos())

    def declared(self) -> dict:
        """{name: value} of the live parameters (declared on the cavity node)."""
        return {n: self.values[n] for n in self.names}

    def accept(self, params) -> str:
        """A set of live parameters: '' (pending, applied at the next block) or why not."""
        if self.refused:
            return self.refused
        current, changes = dict(self.values), {}
        for p in params:
            current[p.name] = changes[p.name] = plain(p.value)
        try:
            sc2 = scenario_from_ros_params(current, 'cavity_node (ros2 param set)', 'llrf_node')
        except ConfigError as e:
            return str(e)
        if self.pending is not None:           # two sets before a block: both are applied
            changes = {**self.pending[1], **changes}
        self.pending = (sc2.llrf, changes)
        return ''

    def apply(self, k: int, loop) -> None:
        """The pending set into ``loop`` (sim.realtime.HeldPiezoLoop) from step ``k``."""
        llrf, changes = self.pending
        self.pending = None
        loop.retune(llrf)
        text = applied_text(changes, self.values, k, self.cav.scenario.plant.ts_s)
        self.values.update(changes)
        self.pub.publish(Q.message_class(self.cav.T.EVENTS['llrf'])(data=text))
        self.cav.log.info(text)


#: the live view's Vector3Stamped messages: the index of each topic in the contract's
#: CAVITY_SAMPLE_TOPICS (probe, forward, reflected, detuning parts) and where its x, y (, z)
#: are in the run's series: (field, part of a complex) (LiveView.publish's values)
LIVE_VECTOR_SOURCES = (
    (0, (('probe_measured', 'real'), ('probe_measured', 'imag'))),
    (2, (('forward_measured', 'real'), ('forward_measured', 'imag'))),
    (3, (('reflected_measured', 'real'), ('reflected_measured', 'imag'))),
    (4, (('lorentz_hz', None), ('microphonics_hz', None), ('piezo_hz', None))))
#: where each value of a ``/cavity/monitor`` message (``topics.MONITOR_FIELDS``) is in the
#: run's series: (field, part of a complex); None: the step itself (LiveView.publish's order)
MONITOR_SOURCES = ((None, None), ('probe_measured', 'real'), ('probe_measured', 'imag'),
                   ('forward_measured', 'real'), ('forward_measured', 'imag'),
                   ('reflected_measured', 'real'), ('reflected_measured', 'imag'),
                   ('detuning_estimate_hz', None), ('half_bandwidth_estimate_hz', None),
                   ('detuning_hz', None), ('piezo_v', None))
assert len(MONITOR_SOURCES) == len(CONTRACT.MONITOR_FIELDS)


def cavity_publishers(cav) -> list:
    """The publishers a real-time run of the cavity node ``cav`` hands to its publishing
    queue, in this order: the cavity's sample topics, ``/clock``, ``/cavity/monitor``."""
    return [cav.pubs[t] for t in cav.T.CAVITY_SAMPLE_TOPICS] + [cav.clock_pub, cav.monitor_pub]


class RealTimeRun:
    """The real-time loop of a :class:`virtual_cavity.ros.cavity_master.CavityNode` (its node,
    publishers, tuner subscription, parameters and bag).

    :meth:`run` prepares the loop (:meth:`prepare`), runs it guarded against failures and
    interruptions (:meth:`guarded_loop`: the blocks of :class:`~virtual_cavity.ros.rt_blocks.
    BlockLoop`), measures it (:meth:`measured`) and
    closes the bag and writes the outputs (:meth:`finish`).

    Parameters
    ----------
    cav : CavityNode
        The node of the run.
    injection : numpy.ndarray, optional
        The detuning injection [Hz] of each step of the run (a cryomodule's shared
        disturbance at the cavity's weight; :mod:`virtual_cavity.ros.cryomodule_realtime`).
    queue : tuple, optional
        ``(PublishQueue, first index)``: a publishing queue shared with other runs, whose
        publishers from that index are this run's :meth:`publishers` (None: its own).
    live_phase : int
        The live view's monitor phase [steps] (:class:`LiveView`'s ``phase``).
    """

    def __init__(self, cav, injection=None, queue=None, live_phase: int = 0):
        self.cav = cav
        #: the detuning injection of the run (one value per step [Hz], added to the plant's
        #: static offset: a cryomodule's shared disturbance, :meth:`HeldPiezoLoop.inject`)
        self.injection = injection
        self.queue, self.live_phase = queue, live_phase

    def publishers(self) -> list:
        """The run's publishers handed to its publishing queue (:func:`cavity_publishers`)."""
        return cavity_publishers(self.cav)

    def run(self) -> int:
        """The real-time run from discovery to outputs; returns the exit code (0, 2 when it
        failed, 130 when interrupted)."""
        self.prepare()
        out = self.guarded_loop()
        rt, note = self.measured(out)
        self.finish(out, rt, note)
        return out.exit_code

    def prepare(self) -> None:
        """Settings, kernels (loaded or compiled now, not in the first block), the plant's
        loop, the series, the tuner link, the live view and the bag feed."""
        cav = self.cav
        T, sc, own = cav.T, cav.scenario, cav.own
        self.ts = sc.plant.ts_s
        self.n = n_steps(sc.run.duration_s, self.ts)
        self.div = cav.schedule.rate_divider
        self.has_tuner = 'tuner' in cav.roles
        self.block_steps = int(own['rt_block_steps'])
        self.t_compile = compile_kernels()
        self.plant_loop = HeldPiezoLoop(sc, self.n)
        if self.injection is not None:   # before the block call takes its address
            self.plant_loop.inject(self.injection)
        if cav.bag is not None:          # the bag writer process reads the series as it goes
            try:
                cav.bag.wait_ready()
            except BagError as e:
                raise cav.NodeError(f"parameter 'bag' = {own['bag']!r}: {e}") from None
            self.ser = cav.bag.series
        else:
            self.ser = Series.empty(self.n, self.ts)
        # the block in one compiled call of one argument (rtblock: 19 against 34 us a block)
        self.block_call = BlockCall(self.plant_loop, self.ser)
        self.detuning_hz = self.ser.data['detuning_estimate_hz']
        self.half_bw_hz = self.ser.data['half_bandwidth_estimate_hz']
        self.waiter = Waiter(cav.node, cav.reply_subs[1:])
        # the publications, serialised: the tuner's samples at once from this thread (through
        # the queue their latency's p99 doubled: 1.9-2.4 ms against 1.0-1.1 ms at load 4), the
        # live view handed to a thread without the GIL on the other CPU (rt_publish)
        pubs = self.publishers()
        self.sender, first = self.queue or (PublishQueue(pubs, max(0, int(own['rt_priority']) - 2)), 0)
        self.first_pub = first
        send = [self.sender.sender(first + i) for i in range(len(pubs))]
        enc = [Vector3StampedCodec(T.FRAME_IDS[t]).encode for t in T.CAVITY_SAMPLE_TOPICS]
        self.tuner = TunerLink(cav, self.waiter.take, pubs[1].publish, enc[1], self.div,
                               float(own['reply_timeout_s']), self.n)
        # the tuner's samples published by the block's compiled call, on this thread (or
        # handed to a thread of their own: rt_sample_thread; measured: not better here, the
        # wake-up of a thread on the other CPU costs the loop 9 of the 15 us of a DDS write)
        self.sample_q = (PublishQueue([pubs[1]], int(own['rt_priority']))
                         if self.has_tuner and own['rt_sample_thread'] else None)
        if self.has_tuner:
            self.tuner.publish_from(self.block_call, pubs[1], self.sample_q)
        self.live = LiveView(send[-2],
                             tuple((send[i], enc[i]) for i in (0, 2, 3, 4)),
                             int(own['clock_every']), int(own['monitor_every']), cav.ts_ns,
                             monitor=send[-1], phase=self.live_phase)
        self.feed = (None if cav.bag is None else
                     BlockFeed(cav.bag, self.ser, own['bag_block_steps'], cav.NodeError,
                                    views=True))
        self.pacing = Pacing(self.ts, -(-self.n // self.block_steps), self.block_steps)
        # wall time [s] in: the answers, the block's call (plant, RF loop and, when it
        # publishes them, the tuner's samples), the tuner's samples after it, the live view
        self.cost = [0.0, 0.0, 0.0, 0.0]
        self.k = self.blocks = 0
        self.rt_os: dict[str, str] = {}
        self.signals: list = []          # SIGINT/SIGTERM during the loop (stop_signals)

    def live_table(self):
        """The live view as the block's compiled call writes it (a
        :class:`~virtual_cavity.sim.rtlive.LiveTable` of this run's :class:`LiveView`: the
        same messages at the same steps, queued without the GIL), or None where the queue has
        no thread (rclpy publishes in the loop)."""
        q, first, T, live = self.sender, self.first_pub, self.cav.T, self.live
        if q.thread is None:
            return None
        n_pubs = len(self.publishers())

        def target(i: int) -> int:
            return q.c_sender(first + (i % n_pubs))[0]
        d = self.ser.data
        v3 = [(i, vector3_stamped_layout(T.FRAME_IDS[T.CAVITY_SAMPLE_TOPICS[i]]), fl)
              for i, fl in LIVE_VECTOR_SOURCES]
        monitors = [(target(i), lay.template, lay.sec_offset, lay.nanosec_offset,
                     [(lay.field_offsets[f], d[name], part) for f, (name, part) in enumerate(fl)])
                    for i, lay, fl in v3]
        mon = encode_float64_array((0.0,) * len(MONITOR_SOURCES))
        m0 = len(mon) - 8 * len(MONITOR_SOURCES)
        monitors.append((target(-1), mon, -1, -1, [
            (m0 + 8 * f, None if name is None else d[name], part)
            for f, (name, part) in enumerate(MONITOR_SOURCES)]))
        clock = ((target(-2), clock_layout(), live.clock_every) if live.clock_every else None)
        return LiveTable(queue_only.address, self.cav.ts_ns, clock, monitors, live.mon,
                         live.phase)

    def discover(self) -> None:
        """Wait for the controllers' endpoints (status ``waiting``) and say what will run."""
        cav = self.cav
        cav.status(cav.T.STATUS_WAITING)
        disc_waiter = Waiter(cav.node, cav.reply_subs)
        try:
            disc = cav.wait_for_discovery(disc_waiter)
        finally:
            disc_waiter.close()
        cav.log.info(f'kernels ready in {self.t_compile:.2f} s; discovery done in {disc:.2f} s; '
                     f'real-time mode: {self.n} steps of {self.ts:g} s in '
                     f'blocks of {self.block_steps}; tuner every {self.div} steps over ROS 2'
                     + ('' if self.has_tuner else ' (none: open loop)'))

    def guarded_loop(self) -> Outcome:
        """Discovery, then the loop with the operating system set for it (:func:`realtime_os`,
        the garbage collector off); a failure or an interruption ends it with its outcome."""
        return guarded([self], BlockLoop([self]).loop)[0]

    def plant_stopped(self, out: Outcome, code: int, k: int) -> None:
        """The plant stopped the run with ``code`` (> 0: the divergence check's, < 0: a
        refused step) before step ``k``: its status, reason and time in ``out``."""
        check = self.plant_loop.check
        out.status = check.status(code) if code > 0 else 'failed'
        out.reason = (check.reason(code) if code > 0 else
                      f'the plant refused step {k - 1} (code {-code})')
        out.stopped_at_s = (k - 1) * self.ts
        self.cav.log.warning(f'run stopped as {out.status} at t={out.stopped_at_s:.6g} s: '
                             f'{out.reason}')

    def measured(self, out: Outcome) -> tuple[dict, str]:
        """What the run achieved (``cavity_run.json``'s ``real_time``) and its one-line note:
        the real-time factor, the lateness, the tuner latency and answers, the OS settings
        and the loop's cost per block [us]."""
        tuner, pacing, wall = self.tuner, self.pacing, out.wall_s
        per = max(1, pacing.blocks)
        counts, lat = tuner.counts, latency_stats(tuner.latency_s)
        in_call = self.block_call.spent_s     # publishing the samples inside the block's call
        rt = {'block_steps': self.block_steps, 'rate_divider': self.div, 'wall_s': wall,
              'real_time_factor': (self.k * self.ts / wall) if wall > 0 else 0.0,
              'lateness_max_s': pacing.late_max_s, 'blocks_late_over_1ms': pacing.late_1ms,
              'lateness_max_at_s': pacing.late_max_step * self.ts,
              'tuner_latency': lat, 'answers': dict(counts), 'missing': tuner.missing,
              'missing_by_cause': tuner.ledger.causes(),
              'lateness': lateness_summary(pacing.late_s[:pacing.blocks]),
              'os': self.rt_os, 'cpu_s': out.cpu_s, 'calls': pacing.calls,
              'publications': self.sender.counts,
              **({} if self.sample_q is None else
                 {'sample_publications': self.sample_q.counts}),
              'tuner_samples': tuner.how,
              'loop_us_per_block': {'answers': 1e6 * self.cost[0] / per,
                                    'plant_and_rf': 1e6 * (self.cost[1] - in_call) / per,
                                    'tuner_samples': 1e6 * (self.cost[2] + in_call) / per,
                                    'tuner_samples_in_call': 1e6 * in_call / per,
                                    'live_view': 1e6 * self.cost[3] / per,
                                    'publishing': 1e6 * (self.cost[2] + in_call
                                                         + self.cost[3]) / per}}
        note = (f"real time x{rt['real_time_factor']:.4f}; lateness max "
                f"{1e3 * pacing.late_max_s:.3f} ms, {pacing.late_1ms} blocks > 1 ms; tuner "
                f"latency p50 {1e6 * lat['p50_s']:.0f} us, p99 {1e6 * lat['p99_s']:.0f} us, max "
                f"{1e6 * lat['max_s']:.0f} us; {counts['late']} late, {counts['stale']} stale, "
                f"{rt['missing']} missing answers")
        self.cav.log.info(f'{out.status}: {self.k}/{self.n} steps; {note}')
        return rt, note

    def close_bag(self, out: Outcome, rt: dict, note: str) -> None:
        """The last samples into the bag, then the bag closed with the run's status, its
        rejected answers and ``rt`` in its metadata (a failure there fails the run)."""
        cav, counts = self.cav, self.tuner.counts
        try:
            self.feed.feed(self.k)
            self.tuner.flush_bag()
        except cav.NodeError as e:
            out.status, out.reason, out.exit_code = 'failed', str(e), out.exit_code or 2
        rejected = {'tuner': {kind: counts[kind] for kind in ('stale', 'future', 'bad_stamp')}}
        out.exit_code = cav._close_bag(
            out.status, with_note(out.reason, note), out.stopped_at_s, out.exit_code, {
                'rejected_answers': json.dumps(rejected), 'rejected_examples': '[]',
                'rejected_echoes': '{}', 'real_time': json.dumps(rt, default=str)})

    def summary(self, out: Outcome, rt: dict) -> dict:
        """The run summary (``cavity_run.json``)."""
        cav, sc, k, wall = self.cav, self.cav.scenario, self.k, out.wall_s
        summary = {'steps_planned': self.n, 'steps': k, 'status': out.status,
                   'reason': out.reason, 'stopped_at_s': out.stopped_at_s, 'wall_s': wall,
                   'steps_per_s': k / wall if wall > 0 else 0.0,
                   'controllers': list(cav.roles), 'tuner_rate_divider': self.div,
                   'piezo_clip_count': self.plant_loop.plant.at_limit_count, 'real_time': rt,
                   'scenario': sc.name, 'seed': sc.run.seed, 'ts_s': self.ts,
                   'engine_mode': 'real-time'}
        if cav.bag is not None:
            summary['bag'] = {'dir': cav.own['bag'], 'steps': self.feed.steps,
                              'message_counts': dict(cav.bag.counts)}
        return summary

    def finish(self, out: Outcome, rt: dict, note: str) -> None:
        """The bag closed, the final status published, the series and the summary written, the
        node lingering for late subscribers (not after an interruption); the error on stderr."""
        cav, own = self.cav, self.cav.own
        self.sender.close()          # (done after the loop unless it failed or was stopped)
        if self.sample_q is not None:
            self.sample_q.close()
        if cav.bag is not None:
            self.close_bag(out, rt, note)
        summary = self.summary(out, rt)
        if out.exit_code != 130:
            try:
                cav.status(cav.T.finished_text(out.status, with_note(out.reason, note)))
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        if own['out_dir']:
            cav._write(own['out_dir'], self.ser.truncated(self.k), summary)
        if out.exit_code != 130 and own['linger_s'] > 0:
            self.waiter.linger(own['linger_s'])
        self.waiter.close()
        cav.services.close()
        if out.exit_code == 2:
            print(f'error: {out.reason}', file=sys.stderr, flush=True)


def _ready(run: RealTimeRun, rt_os: dict) -> None:
    """``run``'s part of the operating system's settings (:func:`realtime_os`'s ``rt_os``, its
    own copy beside the first run's): its bag writer, its publishing thread pinned, how its
    tuner's samples go out; said in its log."""
    cav = run.cav
    run.rt_os = rt_os
    if cav.bag is not None:
        rt_os['bag_writer'] = cav.bag.where
    rt_os['publishing'] = run.sender.pin()   # back on the loop's CPU
    if run.sample_q is not None:
        run.tuner.how += f' ({run.sample_q.pin()})'
    rt_os['tuner_samples'] = run.tuner.how
    cav.log.info(f'real-time scheduling: {rt_os}')


def guarded(runs: list[RealTimeRun], loop: Callable[[list[Outcome]], None]) -> list[Outcome]:
    """The discovery of every run (each :meth:`RealTimeRun.prepare`'d), then ``loop(outs)``
    with the operating system set for it once (:func:`realtime_os`, the first run's
    ``rt_priority`` and ``rt_mlock``; the garbage collector off), every run's clock starting at
    the same instant and SIGINT/SIGTERM noted in every run's ``signals``; a failure or an
    interruption ends every run with its outcome (the runs of a cryomodule share one loop:
    :mod:`virtual_cavity.ros.cryomodule_realtime`).  Returns the outcome of each run."""
    lead = runs[0]
    own, error = lead.cav.own, lead.cav.NodeError
    outs = [Outcome() for _ in runs]

    def failed(reason: str, code: int) -> None:
        for out in outs:
            out.failed(reason, code, time.monotonic() - lead.pacing.t0)
    try:
        for run in runs:
            run.discover()
        with realtime_os(int(own['rt_priority']), bool(own['rt_mlock'])) as rt_os:
            for i, run in enumerate(runs):
                _ready(run, rt_os if i == 0 else dict(rt_os))
            for run in runs:
                run.cav.status(run.cav.T.STATUS_RUNNING)
            gc.disable()
            cpu0 = time.process_time()
            t0 = lead.pacing.start()
            for run in runs:
                run.pacing.t0 = t0
                run.tuner.start(t0)
            with stop_signals() as signals:
                for run in runs:
                    run.signals = signals
                loop(outs)
            wall = time.monotonic() - t0
            for run in runs:
                run.sender.close()
                if run.sample_q is not None:
                    run.sample_q.close()
            cpu = time.process_time() - cpu0
            for out in outs:
                out.wall_s, out.cpu_s = wall, cpu
    except error as e:
        failed(str(e), 2)
        lead.cav.log.error(str(e))
    except KeyboardInterrupt:
        failed('interrupted (SIGINT/SIGTERM)', 130)
    except Exception:
        if lead.cav.node.context.ok():
            raise
        # SIGINT/SIGTERM: rclpy's signal handler shut the context down under a publish
        # (RCLError 'context is invalid'): an interruption, the bag is finalised as one
        failed('interrupted (SIGINT/SIGTERM)', 130)
    return outs

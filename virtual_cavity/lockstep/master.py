"""The time master of the lockstep, without ROS: one loop for the cavity node and the player.

:class:`LockstepMaster` owns what every time master does at each step k: the pacing, the
hand-off of the final steps to the bag, the recorder window, the wait for the answers of the
step with a deadline and the re-publication of its input (:func:`wait_with_deadline`, the one
place of that loop), the classification of every answer (accepted, or stale / future /
duplicate / unexpected / bad stamp, counted by role and kind; the echoes of samples it
published again apart), the tuner's late answers (the master may run ahead of them by up to
the piezo delay, :class:`~virtual_cavity.lockstep.protocol.LateAnswers`), the status texts
and, at the end, the bag's run status and the run summary.

What a step *is* comes from a **step source** (duck-typed, see :class:`StepSource`): the plant
(``virtual_cavity.ros.cavity_node``) or a recorded bag (``virtual_cavity.ros.player_node``).
The ROS side (publishers, wait sets, the graph) is given as plain objects: a *channel* has
``wait(timeout_s) -> [ready indices]`` and ``take(i) -> bytes | None`` (the interface of
``virtual_cavity.ros.common_node.Waiter``), a publisher has ``publish(bytes)``.  No rclpy here.

The wait loop (:func:`wait_with_deadline`) is the one place where the master calls its idle
hook (``LockstepMaster(idle=fn)`` or :meth:`LockstepMaster.set_idle`; default none): ``fn()``
at most every :data:`IDLE_EVERY_S`, when a wait starts or goes on, so also during a fast run
(about every 5 ms of it) and during a long wait: the place for a node to serve its other
duties (e.g. its parameter services) without a thread.  An open-loop run awaits nothing and
never calls it.
"""
from __future__ import annotations

import gc
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import NamedTuple

from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import (ACCEPTED, DUPLICATE, STALE, LateAnswers, Pacer,
                                              ReplyTracker, Schedule)
from virtual_cavity.wire.cdr import decode_vector3_stamped

#: while it waits for answers, the master calls its ``idle`` hook at most this often [s]
IDLE_EVERY_S = 0.005
#: the first re-publication of step 0 comes after at most this long [s] (start-up races)
FIRST_RESEND_S = 0.25


class Every:
    """``fn()`` at most every ``period_s``: :meth:`maybe` calls it when it is due."""

    def __init__(self, fn: Callable[[], object], period_s: float = IDLE_EVERY_S):
        self.fn, self.period_s = fn, float(period_s)
        self.t_next = -math.inf

    def maybe(self, now: float) -> None:
        if now >= self.t_next:
            self.t_next = now + self.period_s
            self.fn()


def wait_with_deadline(done: Callable[[], bool], poll: Callable[[float], object],
                       timeout_s: float, resend_s: float, resend: Callable[[], object],
                       timeout: Callable[[], BaseException], first_resend_s: float | None = None,
                       idle: Every | None = None,
                       clock: Callable[[], float] = time.monotonic) -> None:
    """Wait until ``done()`` with a deadline, re-publishing the input meanwhile.

    Call it when ``done()`` is False.  ``poll(t)`` blocks up to t seconds for answers and
    takes them; after ``timeout_s`` without ``done()`` the exception ``timeout()`` returns is
    raised; every ``resend_s`` (the first after ``first_resend_s``, default ``resend_s``;
    ``resend_s`` 0 = never) ``resend()`` is called.  ``idle`` (an :class:`Every`): its
    function when due, at the start of the wait and while it goes on.
    """
    now = clock()
    deadline = now + timeout_s
    if resend_s > 0:
        t_resend = now + (resend_s if first_resend_s is None else first_resend_s)
    else:
        t_resend = math.inf
    if idle is not None:
        idle.maybe(now)                # the one periodic hook of the master (module doc)
    while True:
        poll(min(deadline, t_resend, idle.t_next if idle is not None else math.inf) - now)
        if done():
            return
        now = clock()
        if idle is not None:
            idle.maybe(now)
        if now >= deadline:
            raise timeout()
        if now >= t_resend:
            resend()
            t_resend = now + resend_s


class OpenLoopTuner:
    """No tuner controller: the piezo command is 0 V at every step."""

    def __init__(self):
        self.n_given = 0
        self.values: dict[int, float] = {}

    def published(self, k: int) -> None:
        pass

    def next_command(self) -> float:
        self.n_given += 1
        return 0.0


class StepSource:
    """What a :class:`LockstepMaster` asks of the source of its steps (documentation: the
    sources implement these methods; this class gives the defaults)."""

    def discover(self) -> float:
        """Wait for the peers (the controllers); returns the wait [s]."""
        return 0.0

    def ready(self) -> None:
        """Discovery is done: the last checks before step 0 (and a log line)."""

    def steps(self) -> Iterable[int]:
        """The steps k of the run, in order."""
        return ()

    def publish(self, k: int) -> None:
        """Publish step k (its inputs first) and do what overlaps the controllers' work."""

    def resend(self, k: int, pending) -> None:
        """Publish the input of step k again for the ``pending`` roles (no answer came)."""

    def again(self) -> None:
        """Publish every message of the first step again (the recorder missed some)."""

    def answered(self, k: int, values: dict) -> None:
        """Every awaited answer of step k is here (``values``: role -> value)."""

    def advance(self, k: int):
        """Finish step k; None, or ``(status, reason, stopped_at_s)`` to stop the run."""
        return None

    def end(self) -> None:
        """Every step is done (not called when the run stopped early)."""

    def failed(self, k_done: int, interrupted: bool) -> int:
        """The run failed (``interrupted``: SIGINT/SIGTERM) after ``k_done`` steps: returns
        the steps whose values are final."""
        return k_done

    def finished_reason(self, reason: str) -> str:
        """The reason of the 'finished' status text (and of the bag's run status)."""
        return reason

    def summary(self, summary: dict, k_done: int, wall_s: float) -> None:
        """Add the source's part of the run summary."""

    def write(self, summary: dict, k_done: int) -> None:
        """Write the run's files (out_dir)."""

    def final_line(self, summary: dict) -> str:
        """The log line of the end of the run."""
        return f'{summary.get("status")}'


class RunEnd(NamedTuple):
    """How a lockstep run ended (:meth:`LockstepMaster.run`, for its end).

    Attributes
    ----------
    status : str
        'completed', the plant's stop status or 'failed'.
    reason : str
        Why it did not complete ('' when it did).
    stopped : float or None
        Simulated time at which the step source stopped the run [s] (None: it did not).
    k_done : int
        Steps done.
    exit_code : int
        0, 2 (failed) or 130 (interrupted).
    wall : float
        Wall time of the steps [s] (without the pauses of a run that completed).
    """

    status: str
    reason: str
    stopped: float | None
    k_done: int
    exit_code: int
    wall: float


class LockstepMaster:
    """The time master of one run (see the module docstring).

    Parameters
    ----------
    ts_ns : int
        Sample period [ns]; the stamp of step k is k * ts_ns.
    awaited : Schedule
        The roles whose answers the step waits for (and when: the tuner every rate_divider
        steps), through ``answers`` (a channel; subscription i answers for ``answer_roles[i]``).
    timeout_s, resend_s : float
        ``reply_timeout_s`` (wall-clock wait for the answers of a step, then ``error_cls``)
        and ``resend_s`` (re-publish the input after this long without an answer; 0 = never).
    error_cls : exception class
        Raised for a fault of the run (the node's NodeError): the run ends 'failed'.
    log : logger
        ``info``, ``warning``, ``error`` (the node's logger).
    who : callable
        ``who(role)``: the node of a role, for the messages ('llrf_node (llrf controller,
        answers on /llrf/drive)').
    late : (channel, rate_divider, input publisher), optional
        The tuner's answers, which the plant may need only ``lead`` steps later
        (:meth:`give`); the input publisher re-publishes a detuning sample that got no answer.
    status : callable
        Publishes a /cavity/status text.
    """

    def __init__(self, ts_ns: int, awaited: Schedule, answers, answer_roles: Sequence[str], *,
                 timeout_s: float, resend_s: float, error_cls, log, who: Callable[[str], str],
                 status: Callable[[str], None], late=None, real_time_factor: float = 0.0,
                 recorder=None, discovery_timeout_s: float = 30.0, linger_s: float = 0.0,
                 idle: Callable[[], object] | None = None):
        self.ts_ns = int(ts_ns)
        self.tracker = ReplyTracker(self.ts_ns, awaited)
        self.answers = answers
        self.answer_roles = tuple(answer_roles)
        self.timeout_s, self.resend_s = float(timeout_s), float(resend_s)
        self.error_cls, self.log, self.who, self.status = error_cls, log, who, status
        self.pacer = Pacer(real_time_factor, self.ts_ns / 1e9)
        self.rec = recorder
        self.discovery_timeout_s = float(discovery_timeout_s)
        self.linger_s = float(linger_s)
        #: the idle hook (an Every, None: none): see set_idle
        self.idle = None
        if idle is not None:
            self.set_idle(idle)
        #: ``interrupted(exc) -> bool``: whether an exception raised by a publication or a take
        #: is the effect of SIGINT/SIGTERM (rclpy's signal handler shuts the context down, and
        #: a publication in that moment raises); such a run ends as interrupted, its bag
        #: finalised.  None: only KeyboardInterrupt is.
        self.interrupted: Callable[[BaseException], bool] | None = None
        #: the hand-off of final steps to the bag: ``due(k)``, ``feed(upto)``, ``steps``
        #: (virtual_cavity.sim.recording.BlockFeed), with ``bag`` its BagSink; None: no bag
        self.feed = None
        self.bag = None
        #: the bag's directory, and the key of its part of the summary
        self.bag_dir = ''
        self.bag_key = 'bag'
        #: the piezo commands of the steps are handed out by :meth:`give` (the plant): a step
        #: is final for the bag only once its command is given
        self.gives_commands = False
        #: answers accepted, by role
        self.accepted = {r: 0 for r in ('llrf', 'tuner')}
        #: the value of an accepted answer: its CDR bytes (True; a replay records them as
        #: they came) or x + iy (False)
        self.raw_answers = False
        #: steps whose samples were published again (resend_s, the recorder's first step),
        #: and the answers to those repeats that came late (stale) or twice (duplicate):
        #: expected echoes, not faults of a controller
        self.resent: set = set()
        self.echoes: dict[str, dict[str, int]] = {}
        #: the tuner failed the run (no answer, non-finite): nothing more to wait for
        self.tuner_failed = False
        #: applies the piezo command of step m: ``apply_command(m, value)`` (the plant)
        self.apply_command: Callable[[int, float], None] = lambda m, v: None
        #: a pause of the run every ``pause_every`` steps (``on_pause(k)``; its wall time is
        #: not counted in the run's rate): for measurements beside the run (benchmarks)
        self.pause_every = 0
        self.on_pause: Callable[[int], object] | None = None
        #: channels to close at the end (besides ``answers``); the one that lingers
        self.channels: list = []
        self.linger_channel = answers
        self.late_channel = None
        if late is not None:
            self.late_channel, div, self.late_input = late
            self.late = LateAnswers(self.ts_ns, div, self.tracker)
        else:
            self.late = OpenLoopTuner()
            self.late_input = None
        #: the bytes of the detuning samples not answered yet, by step (re-published by wait)
        self.late_sent: dict[int, bytes] = {}
        self._waiting = (-1, None)      # (step, source) of the wait in progress
        #: asked after every step's publication (:meth:`lane`): None, or (status, reason) to
        #: end the run there (another lane of :func:`run_together` stopped)
        self.halt: Callable[[], tuple[str, str] | None] | None = None
        #: how the run ended (:class:`RunEnd`; None while it runs)
        self.end: RunEnd | None = None

    def set_idle(self, fn: Callable[[], object] | None, period_s: float = IDLE_EVERY_S) -> None:
        """Call ``fn()`` at most every ``period_s`` while the master waits for answers (at
        the start of every wait and while it goes on; None: never)."""
        self.idle = Every(fn, period_s) if fn is not None else None

    # --- answers -------------------------------------------------------------------------

    def _take_answers(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for answers of the awaited roles; classify each."""
        ch = self.answers
        roles = self.answer_roles
        offer = self.tracker.offer
        k = self.tracker.k
        raw = self.raw_answers
        for i in ch.wait(timeout_s):
            data = ch.take(i)
            if data is None:
                continue
            try:
                a_sec, a_nsec, _frame, x, y, _z = decode_vector3_stamped(data)
            except ValueError:
                continue
            role = roles[i]
            kind = offer(role, a_sec * 1_000_000_000 + a_nsec, data if raw else complex(x, y))
            if kind == ACCEPTED:
                self.accepted[role] += 1
            else:
                self.log_rejected(role, kind, a_sec, a_nsec, k)

    def _step_complete(self) -> bool:
        return self.tracker.complete

    def await_answers(self, k: int, source, first: bool = False) -> None:
        """Wait for every awaited answer of step k (re-publishing its input meanwhile)."""
        self._waiting = (k, source)
        wait_with_deadline(self._step_complete, self._take_answers, self.timeout_s,
                           self.resend_s, self._resend_step, self._no_answer,
                           min(self.resend_s, FIRST_RESEND_S) if first else None, self.idle)

    def _resend_step(self) -> None:
        k, source = self._waiting
        source.resend(k, self.tracker.pending)
        self.resent.add(k)

    def _no_answer(self) -> BaseException:
        k = self._waiting[0]
        who = ' and '.join(self.who(r) for r in sorted(self.tracker.pending))
        return self.error_cls(f'no answer at step k={k} (t={k * self.ts_ns / 1e9:.6g} s) '
                              f'within {self.timeout_s:g} s (reply_timeout_s) from {who}')

    def log_rejected(self, role: str, kind: str, sec: int, nanosec: int, k: int) -> None:
        """Log a rejected answer (the first ten, then every 1000th); the answer to a sample
        published again is counted as an echo instead."""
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

    def non_finite(self, role: str, k: int, value) -> str:
        what = 'drive' if role == 'llrf' else 'piezo voltage'
        return (f'non-finite answer (NaN or infinity) from {self.who(role)} at step k={k} '
                f'(t={k * self.ts_ns / 1e9:.6g} s): {what} = {value!r}; the run is stopped '
                'before it reaches the plant')

    def rejected_notes(self) -> str:
        """'N answers rejected (llrf: 2 stale; tuner: 1 future)', not counting echoes; ''."""
        rej, total = [], 0
        for role, c in self.tracker.counts.items():
            echo = self.echoes.get(role, {})
            got = {kind: n - echo.get(kind, 0) for kind, n in c.items()}
            total += sum(got.values())
            kinds = ', '.join(f'{n} {kind}' for kind, n in got.items() if n)
            if kinds:
                rej.append(f'{role}: {kinds}')
        return f'{total} answers rejected ({"; ".join(rej)})' if rej else ''

    # --- the tuner's late answers -----------------------------------------------------------

    def published_late(self, k: int, data: bytes | None) -> None:
        """Step k is out (its detuning sample ``data`` when the tuner answers it)."""
        self.late.published(k)
        if data is not None:
            self.late_sent[k] = data

    def _on_late(self, data: bytes, k: int) -> None:
        a_sec, a_nsec, _frame, x, _y, _z = decode_vector3_stamped(data)
        ns = a_sec * 1_000_000_000 + a_nsec
        late = self.late
        kind = late.offer(ns, x)
        if kind == ACCEPTED:
            kr = ns // self.ts_ns
            self.late_sent.pop(kr, None)
            if not math.isfinite(x):
                del late.values[kr]
                self.tuner_failed = True
                raise self.error_cls(self.non_finite('tuner', kr, x))
        else:
            self.log_rejected('tuner', kind, a_sec, a_nsec, k)

    def poll_late(self, k: int) -> None:
        """Take the tuner's answers that have come (without waiting)."""
        take = self.late_channel.take
        while True:
            data = take(0)
            if data is None:
                return
            self._on_late(data, k)

    def _wait_late(self, k: int, m: int, flush: Callable[[], object]) -> None:
        """Block until the tuner's answer that gives the command of step m has come."""
        flush()
        late = self.late
        j = m - m % late.div
        if late.values.get(j) is not None:
            return
        ch = self.late_channel

        def poll(timeout_s):
            for _ in ch.wait(timeout_s):
                self.poll_late(k)

        def resend():
            b = self.late_sent.get(j)
            if b is not None:
                self.late_input.publish(b)
                self.resent.add(j)

        def timeout():
            self.tuner_failed = True
            return self.error_cls(
                f'no answer at step k={j} (t={j * self.ts_ns / 1e9:.6g} s) within '
                f'{self.timeout_s:g} s (reply_timeout_s) from {self.who("tuner")}')
        wait_with_deadline(lambda: late.values.get(j) is not None, poll, self.timeout_s,
                           self.resend_s, resend, timeout, idle=self.idle)

    def give(self, target: int, need: int, k: int, flush: Callable[[], object]) -> None:
        """Hand the piezo commands of the steps up to ``target`` to the plant
        (``apply_command``), as far as the tuner has answered; wait for its answers until the
        one of step ``need`` is given (``flush()`` first publishes what is held back)."""
        late = self.late
        apply = self.apply_command
        while late.n_given <= target:
            m = late.n_given
            v = late.next_command()
            if v is None:
                if m > need:
                    return
                self._wait_late(k, m, flush)
                continue
            apply(m, v)

    def settle(self, k_done: int, wait_s: float, flush: Callable[[], object]) -> int:
        """After a failure: give the plant the tuner's answers that are here (waiting up to
        ``wait_s`` for the missing ones); the run ends at the last step with every answer."""
        t_end = time.monotonic() + wait_s
        has_tuner = self.late_channel is not None
        try:
            flush()
            while True:
                if has_tuner:
                    self.poll_late(k_done)
                self.give(k_done - 1, -1, k_done, flush)
                if self.late.n_given >= k_done or time.monotonic() >= t_end:
                    break
                if has_tuner:
                    self.late_channel.wait(0.02)
        except (self.error_cls, KeyboardInterrupt):
            pass
        except Exception as e:  # noqa: BLE001 - re-raised unless it is an interruption
            if not (self.interrupted is not None and self.interrupted(e)):
                raise
        return min(k_done, self.late.n_given)

    # --- the bag -------------------------------------------------------------------------

    def to_bag(self, upto: int) -> None:
        """Hand the final steps below ``upto`` (drive and piezo command in) to the bag."""
        self.feed.feed(min(upto, self.late.n_given) if self.gives_commands else upto)

    def bag_record(self) -> dict[str, str]:
        """What the bag's run status records of the answers (rejected, with examples; the
        echoes of samples published again)."""
        return {'rejected_answers': json.dumps(self.tracker.counts),
                'rejected_examples': json.dumps(self.tracker.examples, default=str),
                'rejected_echoes': json.dumps(self.echoes)}

    def _again(self, source, k: int) -> None:
        self.resent.add(k)
        source.again()

    # --- the run -------------------------------------------------------------------------

    def run(self, source, close_bag: Callable[..., int] | None = None) -> int:
        """Run every step of ``source``; returns the exit code (0, 2 failed, 130 interrupted).

        ``close_bag(status, reason, stopped, exit_code, record)`` finalises the bag (and
        returns the exit code, 2 when that failed).
        """
        lane = self.lane(source, close_bag)
        while True:
            try:
                next(lane)
            except StopIteration as end:
                return end.value

    def lane(self, source, close_bag: Callable[..., int] | None = None):
        """:meth:`run` as a generator: it yields once per step k, once the step's inputs are
        published and before it waits for their answers, and returns the exit code
        (``StopIteration.value``); :func:`run_together` drives several in lockstep.  After a
        yield, :attr:`halt` (when set) is asked: ``(status, reason)`` ends the run there (step
        k not done), as the step source's stop would."""
        tracker, rec, feed, pacer = self.tracker, self.rec, self.feed, self.pacer
        log, err = self.log, self.error_cls
        perf = time.perf_counter
        summary: dict[str, object] = {}
        status, reason, stopped = 'completed', '', None
        k_done = 0
        exit_code = 0
        wall0 = perf()
        wall = 0.0
        try:
            self.status(T.STATUS_WAITING)
            summary['discovery_s'] = source.discover()
            if rec is not None:
                rec.wait_for(0, self.discovery_timeout_s, what='(recorder ready)')
            source.ready()
            paused = 0.0
            cpu0 = time.process_time()
            self.status(T.STATUS_RUNNING)
            # the hot loop makes no reference cycles: the cyclic collector would only add
            # pauses (it runs again after the run)
            gc.disable()
            rec_w = rec.window if rec is not None else 0
            pause_every = self.pause_every
            first = True
            wall0 = perf()
            for k in source.steps():
                if pause_every and k and k % pause_every == 0:
                    t_p = perf()
                    self.on_pause(k)
                    paused += perf() - t_p
                if pacer.enabled:
                    pacer.wait(k)
                if feed is not None and feed.due(k):
                    self.to_bag(k)
                if rec_w and k % rec_w == 0:
                    rec.before_step(k)
                tracker.begin(k)
                source.publish(k)
                yield k
                halted = self.halt() if self.halt is not None else None
                if halted is not None:
                    status, reason = halted
                    stopped = k_done * self.ts_ns / 1e9 if k_done else 0.0
                    log.warning(f'run stopped as {status} at step k={k}: {reason}')
                    # the answers on their way (the tuner's, behind by up to the piezo
                    # delay): the series and the bag end at the same step
                    k_done = source.failed(k_done, False)
                    break
                if not tracker.complete:
                    self.await_answers(k, source, first)
                source.answered(k, tracker.values)
                if first:
                    first = False
                    if rec is not None:      # re-publish the first step until recorded
                        rec.wait_for(k + 1, resend=lambda k=k: self._again(source, k),
                                     what='after the first step')
                stop = source.advance(k)
                if stop is not None:
                    status, reason, stopped = stop
                    log.warning(f'run stopped as {status} at t={stopped:.6g} s: {reason}')
                    break
                k_done = k + 1
            else:
                source.end()
            wall = perf() - wall0 - paused
            summary['cpu_s'] = time.process_time() - cpu0
            if self.on_pause is not None:
                self.on_pause(-1)             # the end of the run
            if rec is not None:
                rec.wait_for(k_done, what='at the end of the run')
        except err as e:
            status, reason = 'failed', str(e)
            wall = perf() - wall0
            log.error(reason)
            exit_code = 2
            k_done = source.failed(k_done, False)
        except Exception as e:  # noqa: BLE001 - re-raised unless it is an interruption
            if not (self.interrupted is not None and self.interrupted(e)):
                raise
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = perf() - wall0
            exit_code = 130
            k_done = source.failed(k_done, True)
        except KeyboardInterrupt:
            status, reason = 'failed', 'interrupted (SIGINT/SIGTERM)'
            wall = perf() - wall0
            exit_code = 130
            k_done = source.failed(k_done, True)
        gc.enable()
        return self._finish(source, close_bag, summary,
                            RunEnd(status, reason, stopped, k_done, exit_code, wall))

    def _finish(self, source, close_bag, summary: dict[str, object], end: RunEnd) -> int:
        """The end of a run (however it ended, ``end``): the rest of the series into the bag
        and the bag closed, the summary completed and written, the recorder given the time to
        take what was published after a failure, the final status, the linger, every channel
        closed; returns the exit code."""
        tracker, rec, feed, pacer = self.tracker, self.rec, self.feed, self.pacer
        log, err = self.log, self.error_cls
        self.end = end
        status, reason, stopped, k_done, exit_code, wall = end
        finished = reason
        if feed is not None:
            try:
                self.to_bag(k_done)
            except err as e:
                status, reason = 'failed', str(e)
                exit_code = exit_code or 2
            finished = source.finished_reason(reason)
            exit_code = close_bag(status, finished, stopped, exit_code, self.bag_record())
            summary[self.bag_key] = {'dir': self.bag_dir, 'steps': feed.steps,
                                     'message_counts': dict(self.bag.counts)}
        else:
            finished = source.finished_reason(reason)
        summary.update({
            'status': status, 'reason': reason, 'stopped_at_s': stopped, 'steps': k_done,
            'wall_s': wall, 'steps_per_s': (k_done / wall) if wall > 0 else 0.0,
            'rejected': tracker.counts, 'rejected_examples': tracker.examples,
            'rejected_echoes': self.echoes, 'pacing_overruns': pacer.overruns,
            'real_time_factor': pacer.rtf,
        })
        source.summary(summary, k_done, wall)
        if rec is not None:
            if exit_code == 2:        # a failed run: let the recorder take what was published
                try:
                    rec.wait_for(k_done, min(2.0, self.timeout_s))
                except (err, KeyboardInterrupt):
                    pass
            summary['recorder'] = rec.summary()
        if exit_code != 130:
            try:
                self.status(T.finished_text(status, finished))
            except Exception:  # noqa: BLE001 - context already shut down
                pass
        source.write(summary, k_done)
        log.info(source.final_line(summary))
        if exit_code != 130 and self.linger_s > 0:
            self.linger_channel.linger(self.linger_s)
        for ch in [self.answers] + self.channels:
            ch.close()
        if rec is not None:
            rec.close()
        if exit_code == 2:
            print(f'error: {reason}', file=sys.stderr, flush=True)
        return exit_code


def run_together(lanes: Sequence[tuple]) -> list[int]:
    """Run several time masters in lockstep, one process, one simulated clock: ``lanes`` =
    ``(name, master, source, close_bag)`` each (a cryomodule's cavities).  At step k every
    lane publishes its inputs (in order), then each waits for its answers and advances, so the
    controllers of every lane work at once.  A lane that ends before the others (its source
    stopped the run, or it failed) ends the others after their current step, as
    'interrupted' naming it (:attr:`LockstepMaster.halt`).  Returns the lanes' exit codes."""
    gens = [master.lane(source, close_bag) for _name, master, source, close_bag in lanes]
    codes: list[int] = [0] * len(gens)
    first_end: list[tuple[str, str]] = []

    def halt():
        return first_end[0] if first_end else None

    for _name, master, _source, _close in lanes:
        master.halt = halt
    live = list(range(len(gens)))
    while live:
        for i in tuple(live):
            try:
                next(gens[i])
            except StopIteration as end:
                codes[i] = end.value
                live.remove(i)
                e = lanes[i][1].end
                if not first_end and e is not None and e.status != 'completed':
                    first_end.append(('interrupted', f'the run stopped with {lanes[i][0]} '
                                      f'({e.status}: {e.reason})' if e.reason else
                                      f'the run stopped with {lanes[i][0]} ({e.status})'))
    return codes

"""Pure logic of the lockstep protocol (no ROS here; unit-tested without processes).

* :func:`ts_ns_of` / :func:`stamp_ns` / :func:`step_of_stamp`: the simulated time of step k
  is the exact integer ``k * Ts_ns`` nanoseconds; a stamp that is not a multiple of Ts_ns
  belongs to no step.
* :class:`Schedule`: which controller roles must answer at step k (multi-rate tuner).
* :class:`ReplyTracker`: the master's book-keeping of one step: an answer with the awaited
  stamp is accepted once; any other answer is classified (stale, future, duplicate,
  unexpected) and counted, and never completes the step.
* :class:`LateAnswers`: the tuner's answers when the master runs ahead of them by up to the
  piezo delay (the answer of step j is applied over [t_j, t_j + Ts) but needed only at j + d).
* :class:`AnswerCache`: a controller's memory of its last answer, so that a repeated sample
  (same stamp, re-published by the master) is answered again without stepping the algorithm.
* :class:`Pacer`: optional real-time pacing (``real_time_factor``) with an overrun count.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from virtual_cavity.wire.cdr import NS_PER_S
from collections.abc import Callable, Iterable, Sequence

#: the classification of an answer by :meth:`ReplyTracker.offer`
ACCEPTED = 'accepted'
STALE = 'stale'          # stamp of an earlier step (e.g. the echo of a repeated sample)
FUTURE = 'future'        # stamp of a later step (a controller that invents time)
DUPLICATE = 'duplicate'  # second answer with the awaited stamp
UNEXPECTED = 'unexpected'  # the stamp of this step from a role that is not awaited at this step
BAD_STAMP = 'bad_stamp'  # a stamp that is not k * Ts_ns
KINDS = (STALE, FUTURE, DUPLICATE, UNEXPECTED, BAD_STAMP)



class LockstepError(RuntimeError):
    """A lockstep parameter is invalid (the message says which and why)."""


def ts_ns_of(ts_s: float) -> int:
    """Sample period in integer nanoseconds; ``ts_s`` must be a whole number of ns."""
    if not ts_s > 0:
        raise LockstepError(f'ts_s = {ts_s!r}: the sample period must be > 0')
    ns = int(round(ts_s * NS_PER_S))
    if ns < 1 or abs(ns - ts_s * NS_PER_S) > 1e-6 * max(ns, 1):
        raise LockstepError(f'ts_s = {ts_s!r} s is not a whole number of nanoseconds')
    return ns


def stamp_ns(k: int, ts_ns: int) -> int:
    return k * ts_ns


def step_of_stamp(ns: int, ts_ns: int) -> int | None:
    """The step k whose stamp is ``ns``, or None when ``ns`` is not k * ts_ns (k >= 0)."""
    if ns < 0:
        return None
    k, r = divmod(ns, ts_ns)
    return k if r == 0 else None


def n_steps(duration_s: float, ts_s: float) -> int:
    """Number of steps of a run, as the in-process engine counts them."""
    return int(round(duration_s / ts_s))


@dataclass(frozen=True)
class Schedule:
    """Which roles answer at step k: 'llrf' at every step, 'tuner' at k % rate_divider == 0."""

    roles: tuple[str, ...] = ('llrf', 'tuner')
    rate_divider: int = 1

    def __post_init__(self):
        if self.rate_divider < 1:
            raise LockstepError(f'rate_divider = {self.rate_divider}: must be >= 1')
        unknown = [r for r in self.roles if r not in ('llrf', 'tuner')]
        if unknown:
            raise LockstepError(f'unknown controller role {unknown[0]!r} (allowed: llrf, tuner)')
        if len(set(self.roles)) != len(self.roles):
            raise LockstepError(f'controller roles repeated: {list(self.roles)}')

    def tuner_step(self, k: int) -> bool:
        return k % self.rate_divider == 0

    def awaited(self, k: int) -> tuple[str, ...]:
        return tuple(r for r in self.roles if r == 'llrf' or self.tuner_step(k))


@dataclass
class ReplyTracker:
    """Book-keeping of the answers of one step, and counters over the whole run."""

    ts_ns: int
    schedule: Schedule
    k: int = -1
    pending: set = field(default_factory=set)
    values: dict[str, object] = field(default_factory=dict)
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    #: the first few rejected answers, for the log: (role, kind, step k or None, at step)
    examples: list = field(default_factory=list)
    max_examples: int = 20

    def __post_init__(self):
        for r in ('llrf', 'tuner'):
            self.counts.setdefault(r, {kind: 0 for kind in KINDS})

    def begin(self, k: int) -> tuple[str, ...]:
        """Start step k; returns the awaited roles."""
        self.k = k
        aw = self.schedule.awaited(k)
        self.pending = set(aw)
        self.values = {}
        return aw

    @property
    def complete(self) -> bool:
        return not self.pending

    def offer(self, role: str, stamp: int, value: object = None) -> str:
        """Classify an answer of ``role`` stamped ``stamp`` [ns]; store it when accepted."""
        kr = step_of_stamp(stamp, self.ts_ns)
        if kr is None:
            kind = BAD_STAMP
        elif kr < self.k:
            kind = STALE
        elif kr > self.k:
            kind = FUTURE
        elif role in self.pending:
            self.pending.discard(role)
            self.values[role] = value
            return ACCEPTED
        elif role in self.values:
            kind = DUPLICATE
        else:
            kind = UNEXPECTED
        return self.reject(role, kind, kr)

    def reject(self, role: str, kind: str, kr: int | None) -> str:
        """Count a rejected answer of ``role`` (for step ``kr``, None if off the grid)."""
        self.counts.setdefault(role, {x: 0 for x in KINDS})[kind] += 1
        if len(self.examples) < self.max_examples:
            self.examples.append((role, kind, kr, self.k))
        return kind

    def rejected_total(self, kinds: Iterable[str] = KINDS) -> int:
        return sum(c[k] for c in self.counts.values() for k in kinds)


class LateAnswers:
    """The tuner's answers when the master runs up to ``lead`` steps ahead of them.

    The piezo delay of the plant is d whole samples (and a fraction): the command answering the
    detuning sample of step j first acts in step j + d, so the master may publish sample j, go
    on, and apply that answer over [t_j, t_j + Ts) as late as just before it advances step
    j + lead (lead <= d; lead 0 is the plain lockstep).  Nothing of the arithmetic changes.

    ``published(k)``: the master is at step k (its samples are out).  ``offer(stamp, value)``
    classifies an answer like :meth:`ReplyTracker.offer` (counted in ``tracker``): accepted once
    for a published tuner step that is not answered yet, ``future`` beyond step k,
    ``unexpected`` for a step the tuner does not answer (k % rate_divider != 0), ``duplicate``
    for the latest answered step, ``stale`` for an older one.  ``next_command()``: the command
    of the next step not yet handed out (the tuner's answer held over rate_divider steps), or
    None while that answer has not come.
    """

    def __init__(self, ts_ns: int, rate_divider: int, tracker: ReplyTracker,
                 role: str = 'tuner'):
        self.ts_ns, self.div, self.tracker, self.role = ts_ns, rate_divider, tracker, role
        self.k = -1
        #: tuner steps published and not answered yet
        self.outstanding: set = set()
        #: answered tuner steps whose command is still to be handed out: step -> value
        self.values: dict[int, object] = {}
        self.latest_answered = -1
        #: commands handed out so far (= the step of the next one)
        self.n_given = 0

    def published(self, k: int) -> None:
        self.k = k
        if k % self.div == 0:
            self.outstanding.add(k)

    def offer(self, stamp: int, value: object = None) -> str:
        kr = step_of_stamp(stamp, self.ts_ns)
        if kr is None:
            kind = BAD_STAMP
        elif kr > self.k:
            kind = FUTURE
        elif kr % self.div:
            kind = UNEXPECTED
        elif kr in self.outstanding:
            self.outstanding.discard(kr)
            self.values[kr] = value
            if kr > self.latest_answered:
                self.latest_answered = kr
            return ACCEPTED
        elif kr == self.latest_answered:
            kind = DUPLICATE
        else:
            kind = STALE
        return self.tracker.reject(self.role, kind, kr)

    def next_command(self):
        """The command of step ``n_given`` (then advance), or None while its answer is missing."""
        m = self.n_given
        j = m - m % self.div
        v = self.values.get(j)
        if v is None:
            return None
        self.n_given = m + 1
        if (m + 1) % self.div == 0:
            del self.values[j]
        return v

    def oldest_missing(self) -> int | None:
        """The earliest published tuner step still unanswered (None: all answered)."""
        return min(self.outstanding) if self.outstanding else None


class AnswerCache:
    """A controller's last answer: repeated samples get the same answer, old ones none.

    ``answer(stamp, compute)`` returns ``(reply, fresh)``: ``compute()`` is called only for a
    stamp later than the last one; the same stamp gives the cached reply (fresh False); an
    earlier stamp gives ``(None, False)`` (ignore it).
    """

    def __init__(self):
        self.last_stamp: int | None = None
        self.last_reply = None
        self.repeats = 0
        self.stale = 0

    def answer(self, stamp: int, compute: Callable[[], object]):
        if self.last_stamp is not None:
            if stamp == self.last_stamp:
                self.repeats += 1
                return self.last_reply, False
            if stamp < self.last_stamp:
                self.stale += 1
                return None, False
        reply = compute()
        self.last_stamp, self.last_reply = stamp, reply
        return reply, True


class Pacer:
    """Pace simulated time to wall time: step k is not started before t0 + k Ts / rtf.

    ``real_time_factor`` 0 (or less) disables pacing.  A step that starts later than its
    wall-clock slot by more than one period is counted as an overrun.
    """

    def __init__(self, real_time_factor: float, ts_s: float,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.rtf = float(real_time_factor)
        self.period = ts_s / self.rtf if self.rtf > 0 else 0.0
        self.clock, self.sleep = clock, sleep
        self.t0: float | None = None
        self.overruns = 0

    @property
    def enabled(self) -> bool:
        return self.rtf > 0

    def wait(self, k: int) -> None:
        if not self.enabled:
            return
        now = self.clock()
        if self.t0 is None:
            self.t0 = now - k * self.period
        slot = self.t0 + k * self.period
        if now < slot:
            self.sleep(slot - now)
        elif now - slot > self.period:
            self.overruns += 1


def parse_roles(value: Sequence[str]) -> tuple[str, ...]:
    """Controller roles from a parameter (list of names, or one comma-separated string)."""
    if isinstance(value, str):
        value = [v for v in value.split(',')]
    roles = tuple(str(v).strip() for v in value if str(v).strip() and str(v).strip() != 'none')
    Schedule(roles)  # validates
    return roles

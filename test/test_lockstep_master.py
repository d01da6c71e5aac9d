"""The lockstep master without ROS: its one wait loop, and a run with a fake step source.

No rclpy here: the channels and publishers are plain objects (the master's interface).
"""
import time

import pytest

from virtual_cavity.lockstep import master as M
from virtual_cavity.lockstep.protocol import Schedule
from virtual_cavity.wire.cdr import Vector3StampedCodec

TS_NS = 10_000
encode = Vector3StampedCodec('drive').encode


class Clock:
    """A fake monotonic clock that a poll advances."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_wait_with_deadline_resends_calls_idle_and_stops_when_done():
    clock = Clock()
    resends, idles = [], []

    def poll(dt):
        assert dt >= 0
        clock.t += dt            # nothing arrives: the wait runs out

    idle = M.Every(lambda: idles.append(clock.t))
    M.wait_with_deadline(lambda: clock.t >= 1.2, poll, 10.0, 0.5,
                         lambda: resends.append(clock.t), lambda: RuntimeError('late'),
                         first_resend_s=0.25, idle=idle, clock=clock)
    assert resends == pytest.approx([0.25, 0.75])
    # the idle hook when the wait starts, then every IDLE_EVERY_S while it goes on
    gaps = [b - a for a, b in zip(idles, idles[1:])]
    assert idles[0] == 0.0 and gaps == pytest.approx([M.IDLE_EVERY_S] * len(gaps))
    assert abs(len(idles) - 1.2 / M.IDLE_EVERY_S) <= 1.5
    # a wait that starts before the period is over does not call it again
    n = len(idles)
    clock.t = idles[-1] + M.IDLE_EVERY_S / 2
    M.wait_with_deadline(lambda: True, poll, 1.0, 0.5, lambda: None,
                         lambda: RuntimeError('late'), idle=idle, clock=clock)
    assert len(idles) == n


def test_wait_with_deadline_raises_at_the_deadline_and_never_resends_with_resend_0():
    clock = Clock()
    resends = []

    def poll(dt):
        clock.t += dt

    with pytest.raises(TimeoutError, match='late'):
        M.wait_with_deadline(lambda: False, poll, 1.0, 0.0, lambda: resends.append(clock.t),
                             lambda: TimeoutError('late'), clock=clock)
    assert clock.t == pytest.approx(1.0) and resends == []


class Channel:
    """One subscription's queue: ``wait`` says whether something is queued, ``take`` pops."""

    def __init__(self):
        self.queue = []
        self.closed = False

    def wait(self, timeout_s):
        if not self.queue:
            time.sleep(timeout_s)          # nothing comes: the wait runs out
        return [0] if self.queue else []

    def take(self, i):
        return self.queue.pop(0) if self.queue else None

    def linger(self, s):
        pass

    def close(self):
        self.closed = True


class Log:
    def __init__(self):
        self.lines = []

    def info(self, s):
        self.lines.append(('info', s))

    warning = error = info


class Source(M.StepSource):
    """Three steps; at each, the 'controller' sends an answer from the future, then the
    right one; at step 1 it answers twice (the second answer is taken at step 2: stale)."""

    def __init__(self, channel, n=3, answer=True):
        self.ch, self.n, self.answer = channel, n, answer
        self.values = []
        self.resends = []

    def steps(self):
        return range(self.n)

    def publish(self, k):
        if not self.answer and k == 1:
            return
        self.ch.queue.append(encode(0, (k + 1) * TS_NS, 9.0, 9.0, 0.0))     # future
        self.ch.queue.append(encode(0, k * TS_NS, float(k), -1.0, 0.0))
        if k == 1:
            self.ch.queue.append(encode(0, k * TS_NS, 5.0, 5.0, 0.0))       # twice

    def resend(self, k, pending):
        self.resends.append((k, sorted(pending)))

    def answered(self, k, values):
        self.values.append(values['llrf'])

    def summary(self, summary, k_done, wall_s):
        self.summary_seen = dict(summary)


def _master(ch, statuses, **kw):
    args = dict(timeout_s=5.0, resend_s=0.5, error_cls=RuntimeError, log=Log(),
                who=lambda r: f'{r}_node', status=statuses.append)
    args.update(kw)
    return M.LockstepMaster(TS_NS, Schedule(('llrf',), 1), ch, ('llrf',), **args)


def test_master_accepts_each_steps_answer_once_and_counts_the_others():
    ch, statuses = Channel(), []
    src = Source(ch)
    m = _master(ch, statuses)
    assert m.run(src) == 0
    assert src.values == [complex(0, -1), complex(1, -1), complex(2, -1)]
    s = src.summary_seen
    assert s['status'] == 'completed' and s['steps'] == 3
    assert s['rejected']['llrf']['future'] == 3 and s['rejected']['llrf']['stale'] == 1
    assert sum(s['rejected']['tuner'].values()) == 0
    assert m.accepted['llrf'] == 3 and src.resends == []
    assert statuses == ['waiting', 'running', 'finished completed'] and ch.closed
    assert m.rejected_notes() == '4 answers rejected (llrf: 1 stale, 3 future)'


def test_master_calls_its_idle_hook_during_a_fast_run_at_most_every_period():
    # every answer is there at once: the waits are short, the hook still runs now and then
    ch, statuses = Channel(), []
    calls = []
    m = _master(ch, statuses)
    m.set_idle(lambda: calls.append(time.monotonic()), period_s=0.001)
    src = Source(ch, n=3000)
    t0 = time.monotonic()
    assert m.run(src) == 0
    wall = time.monotonic() - t0
    gaps = [b - a for a, b in zip(calls, calls[1:])]
    # (the hook's own clock reading comes a moment after the master's)
    assert calls and min(gaps, default=1.0) >= 0.001 - 1e-4
    assert len(calls) <= wall / 0.001 + 1


def test_master_without_an_answer_resends_then_fails_naming_the_node():
    ch, statuses = Channel(), []
    src = Source(ch, answer=False)
    m = _master(ch, statuses, timeout_s=0.2, resend_s=0.03)
    assert m.run(src) == 2
    s = src.summary_seen
    assert s['status'] == 'failed' and s['steps'] == 1
    assert 'no answer at step k=1' in s['reason'] and 'llrf_node' in s['reason']
    # the first re-publication of the step within 0.03 s, then every 0.03 s until 0.2 s
    assert src.resends and all(r == (1, ['llrf']) for r in src.resends)
    assert 1 <= len(src.resends) <= 7 and 1 in m.resent
    assert statuses[-1].startswith('finished failed: no answer at step k=1')

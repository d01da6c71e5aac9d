"""The real-time loop's tuner link (virtual_cavity.ros.realtime_loop.TunerLink) on a scripted
run, without DDS: samples published block by block, answers handed over when the script says,
and what becomes of each sample counted by cause (``real_time.missing_by_cause``).

The script is built so that each cause occurs a known number of times; the tuner's answers are
the bytes a tuner node would send (CDR Vector3Stamped stamped with the sample's time).
"""
from types import SimpleNamespace

import pytest

#: the tier (pytest.ini): realtime_loop imports rclpy (its signal handling; no node is started)
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.ros.realtime_loop import TunerLink  # noqa: E402
from virtual_cavity.wire.cdr import Vector3StampedCodec  # noqa: E402

TS_NS, DIV, B = 10_000, 10, 10          # 10 us steps, the tuner every 10 steps, blocks of 10

#: per call of the loop: (answers handed over before it [sample index], steps of the call)
SCRIPT = [
    ((), B),        # 0: s0 out
    ((0,), B),      # 1: s0 applied; s1 out, nothing unanswered before it
    ((), B),        # 2: s2 out while s1 is unanswered
    ((1,), B),      # 3: s1 applied; s3 out (s2 unanswered)
    ((3,), B),      # 4: s3 applied (the tuner skipped s2: busy); s4 out
    ((), B),        # 5: s5 out (s4's answer never comes: lost in transport)
    ((5,), B),      # 6: s5 applied; s6 out
    ((), B),        # 7: s7 out
    ((6, 7), B),    # 8: both answers in one block: s6 superseded, s7 applied; s8 out
    ((8,), 2 * B),  # 9: s8 applied; a late plant: s9 and s10 in one call
    ((10,), B),     # 10: s10 applied (the tuner saw s9 and s10 at once); s11 out
    ((), B),        # 11: s12 out; no answer after s10: s11 and s12 at the run's end
]
EXPECTED = {'plant_late': 1, 'tuner_busy': 1, 'dds': 1, 'superseded': 1, 'run_end': 2}


def _link(n_steps: int) -> tuple[TunerLink, list, list]:
    cav = SimpleNamespace(bag=None, ts_ns=TS_NS, T=T,
                          scenario=SimpleNamespace(plant=SimpleNamespace(ts_s=TS_NS * 1e-9)),
                          log=SimpleNamespace(info=lambda *_: None), NodeError=RuntimeError,
                          _who=lambda role: role,
                          _non_finite=lambda role, j, x: f'{role}: {x} at {j}')
    inbox, sent = [], []
    link = TunerLink(cav, lambda _timeout: inbox.pop(0) if inbox else None, sent.append,
                     Vector3StampedCodec(T.FRAME_IDS[T.DETUNING]).encode, DIV, 10.0, n_steps)
    return link, inbox, sent


def test_each_unanswered_sample_of_a_scripted_run_is_counted_by_its_cause():
    n = sum(m for _, m in SCRIPT)
    link, inbox, sent = _link(n)
    answer = Vector3StampedCodec(T.FRAME_IDS[T.PIEZO]).encode
    x = [0.5 * i for i in range(2 * n)]                  # series the samples are taken from
    link.start(0.0)
    k = 0
    for block, (answers, m) in enumerate(SCRIPT):
        inbox.extend(answer(*divmod(i * DIV * TS_NS, 10**9), 0.01 * (i + 1), 0.0, 0.0)
                     for i in answers)
        link.take_and_apply(k, 1e-5 * k)
        link.block = block
        link.publish_samples(k, k + m, x, x)
        k += m
    assert len(sent) == link.counts['published'] == 13
    assert link.counts['applied'] == 7 and link.counts['stale'] == 0
    assert link.hold == pytest.approx(0.01 * 11)         # the last applied: s10's answer
    assert link.missing == 13 - 7
    assert link.ledger.causes() == EXPECTED
    assert sum(EXPECTED.values()) == link.missing

"""Pure lockstep logic (virtual_cavity.lockstep.protocol) and the topic contract: no processes, no DDS."""
import pytest

from virtual_cavity.lockstep import protocol as L
from virtual_cavity.wire import cdr as C
from virtual_cavity.lockstep import topics as T


def test_ts_ns_exact_and_rejects_fractional_ns():
    assert L.ts_ns_of(1e-5) == 10_000
    assert L.ts_ns_of(1e-6) == 1_000
    with pytest.raises(L.LockstepError):
        L.ts_ns_of(1.5e-9)
    with pytest.raises(L.LockstepError):
        L.ts_ns_of(0.0)


def test_stamps_round_trip_and_non_multiples():
    ts_ns = 10_000
    for k in (0, 1, 99_999, 123_456_789):
        ns = L.stamp_ns(k, ts_ns)
        sec, nsec = C.split_ns(ns)
        assert 0 <= nsec < 1_000_000_000
        assert C.join_ns(sec, nsec) == ns
        assert L.step_of_stamp(ns, ts_ns) == k
    assert L.step_of_stamp(10_001, ts_ns) is None
    assert L.step_of_stamp(-10_000, ts_ns) is None


def test_n_steps_matches_engine_rounding():
    assert L.n_steps(0.02, 1e-5) == 2000
    assert L.n_steps(0.5, 1e-5) == 50000


def test_schedule_multi_rate():
    s = L.Schedule(('llrf', 'tuner'), rate_divider=4)
    assert [s.awaited(k) for k in range(5)] == [
        ('llrf', 'tuner'), ('llrf',), ('llrf',), ('llrf',), ('llrf', 'tuner')]
    assert L.Schedule(('tuner',), 2).awaited(1) == ()
    assert L.Schedule((), 1).awaited(0) == ()
    with pytest.raises(L.LockstepError):
        L.Schedule(('llrf', 'foo'))
    with pytest.raises(L.LockstepError):
        L.Schedule(('llrf',), 0)


def test_tracker_accepts_only_the_awaited_stamp_once():
    ts = 10_000
    tr = L.ReplyTracker(ts, L.Schedule(('llrf', 'tuner'), 2))
    assert set(tr.begin(4)) == {'llrf', 'tuner'}
    assert tr.offer('llrf', 3 * ts) == L.STALE
    assert tr.offer('llrf', 5 * ts) == L.FUTURE
    assert tr.offer('llrf', 4 * ts + 1) == L.BAD_STAMP
    assert not tr.complete
    assert tr.offer('llrf', 4 * ts, 1 + 2j) == L.ACCEPTED
    assert tr.offer('llrf', 4 * ts, 9j) == L.DUPLICATE
    assert tr.values['llrf'] == 1 + 2j
    assert not tr.complete
    assert tr.offer('tuner', 4 * ts, 0.5) == L.ACCEPTED
    assert tr.complete
    # step 5: the tuner is not awaited; its answer stamped t_5 is unexpected
    assert tr.begin(5) == ('llrf',)
    assert tr.offer('tuner', 5 * ts, 0.1) == L.UNEXPECTED
    assert tr.offer('llrf', 5 * ts, 0j) == L.ACCEPTED
    assert tr.complete and 'tuner' not in tr.values
    c = tr.counts
    assert c['llrf'] == {L.STALE: 1, L.FUTURE: 1, L.BAD_STAMP: 1, L.DUPLICATE: 1,
                         L.UNEXPECTED: 0}
    assert c['tuner'][L.UNEXPECTED] == 1
    assert tr.rejected_total() == 5
    assert tr.examples[0] == ('llrf', L.STALE, 3, 4)


def test_answer_cache_repeats_without_recomputing():
    calls = []

    def compute():
        calls.append(1)
        return len(calls)

    c = L.AnswerCache()
    assert c.answer(10, compute) == (1, True)
    assert c.answer(10, compute) == (1, False)      # repeated sample: same answer
    assert c.answer(5, compute) == (None, False)     # older sample: ignored
    assert c.answer(20, compute) == (2, True)
    assert len(calls) == 2 and c.repeats == 1 and c.stale == 1


def test_pacer_sleeps_to_the_slot_and_counts_overruns():
    now = [100.0]
    slept = []

    def sleep(d):
        slept.append(d)
        now[0] += d

    p = L.Pacer(0.5, 1e-3, clock=lambda: now[0], sleep=sleep)  # 2 ms of wall per step
    p.wait(0)
    p.wait(1)
    assert slept == [pytest.approx(2e-3)]
    now[0] += 10e-3   # far behind
    p.wait(2)
    assert p.overruns == 1
    off = L.Pacer(0.0, 1e-3, clock=lambda: now[0], sleep=sleep)
    assert not off.enabled
    off.wait(5)
    assert len(slept) == 1


def test_parse_roles():
    assert L.parse_roles(['llrf', 'tuner']) == ('llrf', 'tuner')
    assert L.parse_roles('llrf, tuner') == ('llrf', 'tuner')
    assert L.parse_roles(['none']) == ()
    with pytest.raises(L.LockstepError):
        L.parse_roles(['llrf', 'llrf'])


def test_topic_contract_is_complete():
    for t in T.CAVITY_SAMPLE_TOPICS + (T.DRIVE, T.PIEZO):
        assert T.TYPES[t] == T.VECTOR3_STAMPED and T.FRAME_IDS[t]
    assert T.TYPES[T.CLOCK] == T.CLOCK_TYPE
    assert T.CAVITY_SAMPLE_TOPICS[:2] == (T.PROBE, T.DETUNING)  # controller inputs first
    assert T.ROLES['llrf'][:2] == (T.PROBE, T.DRIVE)
    assert T.ROLES['tuner'][:2] == (T.DETUNING, T.PIEZO)
    assert T.QOS_DEPTH >= 2


def test_codec_matches_rclpy_serialization():
    rclpy_ser = pytest.importorskip('rclpy.serialization')
    from geometry_msgs.msg import Vector3Stamped

    for frame in ('drive', 'piezo', 'probe', 'detuning_parts', '', 'x' * 13):
        m = Vector3Stamped()
        m.header.stamp.sec, m.header.stamp.nanosec = 12, 345_670_000
        m.header.frame_id = frame
        m.vector.x, m.vector.y, m.vector.z = 9.0e6 + 1e-7, -3.25e-300, float('-inf')
        ref = rclpy_ser.serialize_message(m)
        ours = C.Vector3StampedCodec(frame).encode(12, 345_670_000, m.vector.x, m.vector.y,
                                                   m.vector.z)
        # same layout (rclpy leaves the alignment padding uninitialised, so compare fields)
        assert len(ours) == len(ref)
        back = rclpy_ser.deserialize_message(ours, Vector3Stamped)
        assert back == m
        got = C.decode_vector3_stamped(ref)
        assert got == (12, 345_670_000, frame, m.vector.x, m.vector.y, m.vector.z)
        assert (got.sec, got.frame_id, got.z) == (12, frame, m.vector.z)
    with pytest.raises(ValueError):
        C.decode_vector3_stamped(b'\x00\x01\x00\x00\x01')


def test_late_answers_accepts_each_tuner_step_once_and_holds_its_command():
    ts = 10_000
    tr = L.ReplyTracker(ts, L.Schedule(('llrf',), 1))
    la = L.LateAnswers(ts, 2, tr)
    for k in range(5):                      # the master runs ahead: tuner steps 0, 2, 4 out
        la.published(k)
    assert la.oldest_missing() == 0 and la.next_command() is None
    assert la.offer(2 * ts, 0.2) == L.ACCEPTED         # out of order is fine
    assert la.next_command() is None                    # step 0 still missing
    assert la.offer(0, 0.1) == L.ACCEPTED
    assert la.oldest_missing() == 4
    # the command of step m is the answer of tuner step m - m % 2
    assert [la.next_command() for _ in range(4)] == [0.1, 0.1, 0.2, 0.2]
    assert la.next_command() is None and la.n_given == 4
    assert la.offer(2 * ts, 9.0) == L.DUPLICATE          # the latest answered step again
    assert la.offer(0, 9.0) == L.STALE                   # an older one
    assert la.offer(3 * ts, 9.0) == L.UNEXPECTED         # not a tuner step
    assert la.offer(6 * ts, 9.0) == L.FUTURE             # beyond the master's step 4
    assert la.offer(4 * ts + 1, 9.0) == L.BAD_STAMP
    assert la.offer(4 * ts, 0.0) == L.ACCEPTED           # 0.0 is a command, not 'missing'
    assert la.next_command() == 0.0 and la.oldest_missing() is None
    assert tr.counts['tuner'] == {L.STALE: 1, L.FUTURE: 1, L.BAD_STAMP: 1, L.DUPLICATE: 1,
                                  L.UNEXPECTED: 1}
    assert 9.0 not in la.values.values()

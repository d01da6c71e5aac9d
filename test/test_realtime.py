"""The real-time mode's loop without ROS: the plant and the RF loop with the piezo command held
from outside (virtual_cavity.sim.realtime)."""
import ctypes
import time

import control as ct
import numpy as np
import pytest

from virtual_cavity.analysis.loop_analysis import (critical_delay_s, delayed_command, held_rate,
                                                   ss_response, tuner_loop)
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.measurement import calibration_bias_hz
from virtual_cavity.model.stepcore import HEALTHY, RANDOM_ON
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.realtime import (CATCH_UP_BLOCKS, MISSING_CAUSES, NORMALS_CHUNK,
                                         HeldPiezoLoop, Pacing, SampleLedger, lateness_summary,
                                         replay_schedule, run_with_latency)
from virtual_cavity.sim.rtblock import BlockCall
from virtual_cavity.sim.series import Series
from virtual_cavity.wire.cdr import Vector3StampedCodec


@pytest.mark.slow
def test_the_tuners_own_answers_as_a_schedule_give_the_inprocess_run_bit_for_bit():
    # in-process, the tuner's answer of sample k acts from step k on: that schedule, replayed
    # through the held-piezo loop, must be the same run
    sc = load_scenario(5)
    n = 15000                      # past the tuner's enable time (0.12 s)
    ref = run_inprocess(sc, n * sc.plant.ts_s).series
    assert np.any(ref.piezo_v != 0)
    div = sc.tuner.rate_divider
    steps = np.arange(0, n, div)
    ser, _ = replay_schedule(sc, n, steps, ref.piezo_v[steps])
    assert ser.equal(ref)
    # one step later: a different run (the schedule matters)
    late, _ = replay_schedule(sc, n, steps + 1, ref.piezo_v[steps])
    assert not np.array_equal(late.probe, ref.probe)


@pytest.mark.slow
def test_block_lengths_do_not_change_the_arithmetic():
    # the live loop: blocks of 7 steps, the newest command applied at a block's start; the
    # replay of that effective schedule in one pass is the same run, bit for bit
    sc = load_scenario(1)
    n = 1000
    rng = np.random.default_rng(3)
    steps = np.sort(rng.choice(np.arange(1, n), 40, replace=False))
    vals = rng.normal(size=40) * 5.0
    loop = HeldPiezoLoop(sc, n)
    ser = Series.empty(n, sc.plant.ts_s)
    starts, applied = [], []
    k, v, i = 0, 0.0, 0
    while k < n:
        m = min(7, n - k)
        while i < len(steps) and steps[i] <= k:
            v, i = vals[i], i + 1
        starts.append(k)
        applied.append(v)
        view = Series(ser.ts_s, {f: a[k:k + m] for f, a in ser.data.items()})
        done, _ = loop.advance(view, m, v)
        assert done == m
        k += done
    again, _ = replay_schedule(sc, n, starts, applied)
    assert ser.equal(again)
    assert len(set(applied)) > 30 and np.any(ser.piezo_v != 0)


def test_bad_schedules_are_refused():
    sc = load_scenario(5)
    with pytest.raises(ValueError, match='increase'):
        replay_schedule(sc, 100, [5, 3], [1.0, 2.0])
    with pytest.raises(ValueError, match='increase'):
        replay_schedule(sc, 100, [5], [1.0, 2.0])


# ---- the tuner loop at the tuner's own rate, with a latency --------------------------------

def _bias_hz(sc) -> float:
    """The detuning estimate's calibration bias [Hz] of ``sc`` (0 for an ideal front end)."""
    return calibration_bias_hz(sc.plant.measurement, sc.plant.electrical,
                               constants(sc.plant.electrical))


def test_held_rate_of_a_first_order_system_is_its_exact_sampled_form():
    a, b, bw, n = 0.97, 0.5, 0.2, 7
    sys = ct.ss([[a]], [[b, bw]], [[1.0]], [[0.0, 0.0]], 1e-5)
    h = held_rate(sys, n)
    assert h.dt == pytest.approx(7e-5)
    assert float(h.A[0, 0]) == pytest.approx(a ** n, rel=1e-14)
    assert float(h.B[0, 0]) == pytest.approx(b * (1 - a ** n) / (1 - a), rel=1e-13)
    # the noise of n steps: variance sum a^2i bw^2
    assert float(h.B[0, 1]) ** 2 == pytest.approx(bw ** 2 * (1 - a ** (2 * n)) / (1 - a ** 2),
                                                  rel=1e-12)
    assert held_rate(sys, 1) is sys


def test_delayed_command_multiplies_the_response_by_z_to_the_minus_q():
    sys = ct.ss([[0.9, 0.1], [0.0, 0.5]], [[1.0], [0.3]], [[1.0, 2.0]], [[0.25]], 1e-3)
    f = np.array([1.0, 37.0, 211.0, 480.0])
    z = np.exp(2j * np.pi * f * 1e-3)
    got = ss_response(delayed_command(sys, 4), f)
    assert np.allclose(got, ss_response(sys, f) * z ** -4, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_the_loop_analysis_predicts_the_latency_the_real_time_tuner_loop_can_take():
    """The scenario 'realtime' (tuner PI at 1 kHz): the linearised loop at the tuner's rate
    becomes unstable at a latency L_c; the in-process real-time loop with a constant latency
    (the answer to a sample in force L later, held) stays bounded at 0.7 L_c, with the
    analysis' stationary RMS within 30 %, and diverges at 1.3 L_c."""
    sc = load_scenario('realtime')
    pz = sc.plant.piezo.delay_s
    lat_c = critical_delay_s(sc) - pz
    assert 1e-3 < lat_c < 10e-3, lat_c
    ser, code = run_with_latency(sc, 12.0, 0.7 * lat_c)
    assert code == HEALTHY and len(ser) == 1200000
    rms = float(np.sqrt(np.mean(ser.detuning_hz[600000:] ** 2)))
    # the random part and the estimate's calibration bias (the tuner holds the estimate at 0)
    expect = float(np.hypot(tuner_loop(sc, delay_s=pz + 0.7 * lat_c).stationary_rms_hz(),
                            _bias_hz(sc)))
    assert rms == pytest.approx(expect, rel=0.3), (rms, expect)
    ser, code = run_with_latency(sc, 12.0, 1.3 * lat_c)
    assert code != HEALTHY and len(ser) < 1200000, (code, len(ser))


@pytest.mark.slow
def test_the_delay_aware_tuner_of_realtime_dadrc_holds_latencies_that_break_the_pi():
    """config/scenario_realtime_dadrc.yaml: at 8 ms of latency (3.5 x the limit of the PI of
    'realtime') the linearised loop is stable and the in-process real-time loop stays bounded,
    its detuning RMS that of the analysis with the 80 Hz line added, within 30 %."""
    sc = load_scenario('realtime_dadrc')
    pz = sc.plant.piezo.delay_s
    loop = tuner_loop(sc, delay_s=pz + 8e-3)
    assert loop.stable and loop.margins()['phase_margin_deg'] > 45
    ser, code = run_with_latency(sc, 6.0, 8e-3)
    assert code == HEALTHY and len(ser) == 600000
    rms = float(np.sqrt(np.mean(ser.detuning_hz[300000:] ** 2)))
    line = sc.plant.microphonics.line_amplitude_hz if sc.plant.microphonics.enabled else 0.0
    # the tuner holds the LLRF's estimate at zero: the truth sits at minus its calibration bias
    expect = float(np.sqrt(loop.stationary_rms_hz() ** 2 + _bias_hz(sc) ** 2
                           + loop.line_amplitude_hz(sc.plant.microphonics.line_hz, line) ** 2 / 2))
    assert rms == pytest.approx(expect, rel=0.3), (rms, expect)


def test_advance_at_the_run_series_gives_the_blocks_of_advance_bit_for_bit():
    # the real-time loop cuts its block views itself and draws the normals ahead in chunks;
    # scenario 5 has random microphonics on, so a changed normal stream would show
    sc = load_scenario(5)
    n = 2 * NORMALS_CHUNK + 37          # past two refills of the normals, odd block end
    a, b = HeldPiezoLoop(sc, n), HeldPiezoLoop(sc, n)
    assert a.plant.mi[RANDOM_ON]
    sa, sb = Series.empty(n, sc.plant.ts_s), Series.empty(n, sc.plant.ts_s)
    k = 0
    while k < n:
        m = min(10, n - k)
        v = 0.01 * (k // 100)
        done_a, _ = a.advance_at(sa, k, m, v)
        done_b, _ = b.advance(Series(sb.ts_s, {f: x[k:k + m] for f, x in sb.data.items()}), m, v)
        assert done_a == done_b == m
        k += m
    assert sa.equal(sb)


def _ledger_case():
    """Sample steps of div 100: what happened to each (published in which block, an earlier
    one unanswered then), built so that each cause of a missing sample occurs once."""
    led = SampleLedger(8, 100)
    led.published(0, 0, False)        # s0: answered (applied)
    led.answered(0)
    led.published(100, 10, False)     # s1: nothing unanswered before it, skipped: dds
    led.published(200, 20, True)      # s2: answered, then superseded in the same block
    led.published(300, 30, True)      # s3: s2 unanswered when it went out, skipped: tuner_busy
    led.published(400, 40, True)      # s4 and s5 in one block (the plant caught up): s4
    led.published(500, 40, True)      # plant_late, s5 answered
    led.superseded(200)
    led.answered(500)
    led.published(600, 60, False)     # s6: no later answer: run_end
    return led                        # s7 never published: not missing


def test_missing_by_cause_sorts_each_unanswered_sample():
    causes = _ledger_case().causes()
    assert causes == {'plant_late': 1, 'tuner_busy': 1, 'dds': 1, 'superseded': 1, 'run_end': 1}
    assert set(causes) == set(MISSING_CAUSES)
    # published 7, answered 2 (s0, s5): the run's missing (published - applied - stale) is 5
    assert sum(causes.values()) == 7 - 2


def test_a_stale_answer_is_not_missing_and_a_superseded_one_answered_later_is_not_either():
    led = SampleLedger(3, 10)
    for j in (0, 10, 20):
        led.published(j, j, j > 0)
    led.answered(20)
    led.answered(0)                   # came after the newer one: stale, not missing
    led.superseded(10)
    led.answered(10)                  # a stale answer of it came later still
    assert sum(led.causes().values()) == 0


def test_lateness_summary_percentiles_and_histogram():
    rng = np.random.default_rng(3)
    late = rng.exponential(20e-6, 100_000)
    late[:7] = [1.5e-3, 2e-3, 3e-3, 0.5, 2.0, 1e-3 + 1e-9, 0.0]
    s = lateness_summary(late)
    assert s['blocks'] == len(late)
    assert s['over_1ms'] == 6
    assert s['max_s'] == 2.0
    assert s['p50_s'] == pytest.approx(np.median(late))
    assert s['p99_s'] == pytest.approx(np.percentile(late, 99))
    assert sum(s['hist_counts']) == len(late)
    edges = np.asarray(s['hist_edges_us'])
    over = np.searchsorted(edges, 1000.0)          # 1 ms is an edge of the bins
    assert edges[over] == pytest.approx(1000.0)
    assert sum(s['hist_counts'][over:]) == 6
    assert lateness_summary([])['blocks'] == 0


def test_pacing_computes_the_blocks_due_at_once_up_to_its_limit():
    ts, B = 1e-5, 10
    p = Pacing(ts, 1000, B)
    p.t0 = 100.0
    k = 500
    due = p.t0 + k * ts
    assert p.steps_due(k, due) == B                     # on time: one block
    assert p.steps_due(k, due - 1e-6) == B              # (early: never, but one block)
    assert p.steps_due(k, due + 9.5 * ts) == B          # the next block not due yet
    assert p.steps_due(k, due + 25.5 * ts) == 3 * B     # two more due: three at once
    assert p.steps_due(k, due + 1.0) == CATCH_UP_BLOCKS * B


def test_pacing_records_each_block_of_a_call_at_its_share_of_the_call():
    ts, B = 1e-5, 10
    p = Pacing(ts, 10, B)
    p.t0 = 0.0
    t_start = 25 * ts + 1e-3                    # block 0 due at 0: 1.25 ms late
    p.record(0, 3 * B, t_start, t_start + 30e-6)
    assert p.blocks == 3 and p.calls == 1
    expect = [t_start + i * 10e-6 - i * B * ts for i in range(3)]   # 1250, 1160, 1070 us
    assert np.allclose(p.late_s[:3], expect, atol=1e-7)
    assert p.late_1ms == 3 and p.late_max_s == pytest.approx(expect[0])
    p.record(30, 5, 30 * ts + 2e-6, 30 * ts + 9e-6)   # a last short block, on time
    assert p.blocks == 4 and p.late_1ms == 3 and p.late_s[3] == pytest.approx(2e-6, abs=1e-7)


def _blocks_over_1ms_after_a_stall(stall_s, cost_s, merge):
    """Blocks more than 1 ms late after the machine stalled the loop for ``stall_s`` at step 0,
    with a call of m steps costing ``cost_s(m)``: a simulated clock, the Pacing's arithmetic."""
    ts, B = 1e-5, 10
    p = Pacing(ts, 10_000, B)
    p.t0, now, k = 0.0, stall_s, 0
    while k < 10_000 * B and (k == 0 or p.late_s[p.blocks - 1] > 0):
        now = max(now, p.t0 + k * ts)
        m = p.steps_due(k, now) if merge else B
        p.record(k, m, now, now + cost_s(m))
        now += cost_s(m)
        k += m
    return p.late_1ms


def test_a_late_loop_catches_up_as_a_periodic_loop_does_not_a_block_at_a_time():
    # the loop's cost on a quiet machine: 29 us a call (the call of the compiled block, the
    # answers), 0.73 us a step of the plant and 1 us a step of publishing (six messages of
    # 17 us every 100 steps): 46 us a 10-step block.  After a 5 ms stall a loop of one call
    # per block gains 54 us a block: (5 - 1) ms / 54 us = 74 blocks more than 1 ms late; a
    # periodic loop that wakes at once for every missed deadline (the machine's floor, 1 us a
    # wake-up) has (5 - 1) ms / 99 us = 40; catching up 10 blocks a call (202 us a 1 ms)
    # comes within 30 % of the floor
    def cost(m):
        return 29e-6 + 1.73e-6 * m
    one_by_one = _blocks_over_1ms_after_a_stall(5e-3, cost, merge=False)
    merged = _blocks_over_1ms_after_a_stall(5e-3, cost, merge=True)
    floor = _blocks_over_1ms_after_a_stall(5e-3, lambda m: 1e-6, merge=False)
    assert one_by_one == pytest.approx(4e-3 / 54e-6, abs=2)
    assert floor == pytest.approx(4e-3 / 99e-6, abs=1)
    assert floor <= merged <= 1.3 * floor


@pytest.mark.parametrize('overrides', [{}, {'measurement.ideal': True}])
def test_the_block_in_one_call_of_one_argument_gives_advance_at_bit_for_bit(overrides):
    # rt_block rebuilds run_block's arrays from a table of addresses; blocks of 1-119 steps,
    # past refills of both streams of normals (scenario 5: random microphonics; the receivers'
    # noise on, or the ideal chain's fixed block)
    sc = load_scenario(5, overrides)
    n = 2 * NORMALS_CHUNK + 537
    a, b = HeldPiezoLoop(sc, n), HeldPiezoLoop(sc, n)
    assert a.plant.mi[RANDOM_ON] and a.plant.meas.ideal == bool(overrides)
    sa, sb = Series.empty(n, sc.plant.ts_s), Series.empty(n, sc.plant.ts_s)
    call = BlockCall(b, sb)
    rng = np.random.default_rng(1)
    k = 0
    while k < n:
        m = min(int(rng.integers(1, 120)), n - k)
        v = 0.01 * (k // 100)
        assert a.advance_at(sa, k, m, v) == call(k, m, v)
        k += m
    assert sa.equal(sb)
    with pytest.raises(ValueError, match='outside'):
        call(n - 5, 10, 0.0)


def test_the_block_call_publishes_each_tuner_sample_as_the_python_encoder_in_order():
    # rt_block with publish_samples: the samples of every block (blocks of 1-119 steps, the
    # tuner every 30 steps) go to the C function given, in order, byte for byte the bytes of
    # Vector3StampedCodec; the series stay those of advance_at; a send time noted for each
    sc = load_scenario(5)
    n, div, ts_ns = 3000, 30, 10_000
    a, b = HeldPiezoLoop(sc, n), HeldPiezoLoop(sc, n)
    sa, sb = Series.empty(n, sc.plant.ts_s), Series.empty(n, sc.plant.ts_s)
    call = BlockCall(b, sb)
    got = []

    @ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
    def publish(pub, msg, _alloc):
        words = ctypes.cast(msg, ctypes.POINTER(ctypes.c_int64))
        got.append((pub, ctypes.string_at(words[0], words[1])))
        return 0 if len(got) != 7 else 1          # the 7th publication fails: counted

    enc = Vector3StampedCodec('detuning').encode
    sent = call.publish_samples(1234, ctypes.cast(publish, ctypes.c_void_p).value,
                                enc(0, 0, 0.0, 0.0, 0.0), div, ts_ns, -(-n // div))
    t0 = time.monotonic_ns()
    rng = np.random.default_rng(2)
    k = 0
    while k < n:
        m = min(int(rng.integers(1, 120)), n - k)
        assert a.advance_at(sa, k, m, 0.002 * (k // 100)) == call(k, m, 0.002 * (k // 100))
        k += m
    assert sa.equal(sb)
    steps = range(0, n, div)
    want = [enc(*divmod(j * ts_ns, 10**9), float(sb.detuning_estimate_hz[j]),
                float(sb.half_bandwidth_estimate_hz[j]), 0.0) for j in steps]
    assert [g[1] for g in got] == want and {g[0] for g in got} == {1234}
    assert len({w[-24:] for w in want}) > 40                      # the values vary
    assert (call.published, call.failed) == (len(want) - 1, 1)
    assert np.all(np.diff(sent) >= 0) and t0 <= sent[0] and sent[-1] <= time.monotonic_ns()
    assert 0 < call.spent_s < 10.0

"""The real-time mode's loop without ROS: the plant and the RF loop with the piezo command held
from outside (virtual_cavity.sim.realtime)."""
import control as ct
import numpy as np
import pytest

from virtual_cavity.analysis.loop_analysis import (critical_delay_s, delayed_command, held_rate,
                                                   ss_response, tuner_loop)
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.measurement import calibration_bias_hz
from virtual_cavity.model.stepcore import HEALTHY
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.realtime import HeldPiezoLoop, replay_schedule, run_with_latency
from virtual_cavity.sim.series import Series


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

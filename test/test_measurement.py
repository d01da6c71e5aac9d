"""The LLRF's front end (virtual_cavity.model.measurement) against independent computations.

- the ideal chain feeds the controllers the plant's truth, bit for bit;
- noise-free and error-free, the estimator recovers the detuning of the step before to 1e-9 Hz,
  and its low pass is scipy's ``lfilter`` of it;
- with receiver noise, the estimate's error RMS is the analytic propagation of the channel
  noise through the linearised estimator and the filter;
- the calibration errors bias the estimate by the analytic amount;
- the ADC quantises as the numpy reference does (to 1e-12);
- on scenario 5's flat top with the default chain the measured probe is within 5 % of the truth
  and the detuning estimate's error RMS is between 1e-4 and 5 Hz.
"""
import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from virtual_cavity.analysis.loop_analysis import tuner_loop
from virtual_cavity.model import measurement as M
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.plant import Plant
from virtual_cavity.model.reference_measurement import ReferenceMeasurement
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess

CLEAN = dict(probe_noise_rel_rms=0.0, forward_noise_rel_rms=0.0, reflected_noise_rel_rms=0.0,
             cal_a_mag=1.0, cal_a_deg=0.0, cal_b_mag=0.0, cal_b_deg=0.0, cal_c_mag=0.0,
             cal_c_deg=0.0, cal_d_mag=1.0, cal_d_deg=0.0)


def scenario(n=1, **meas):
    sc = load_scenario(n)
    p = sc.plant
    return dataclasses.replace(sc, plant=dataclasses.replace(
        p, measurement=dataclasses.replace(p.measurement, **meas)))


def gated_truth(ser, min_field_v):
    """What the estimator's input is, from the truth: the detuning of the step before where
    both probe samples are above the threshold, else held (0 before the first)."""
    det, amp = ser.detuning_hz, np.abs(ser.probe_measured)
    x = np.zeros(len(det))
    last = 0.0
    for k in range(1, len(det)):
        if amp[k] >= min_field_v and amp[k - 1] >= min_field_v:
            last = det[k - 1]
        x[k] = last
    return x


@pytest.mark.slow
def test_ideal_chain_feeds_the_truth_bit_for_bit():
    ser = run_inprocess(scenario(5, ideal=True), 0.05).series
    for truth, meas in (('probe', 'probe_measured'), ('forward', 'forward_measured'),
                        ('reflected', 'reflected_measured'), ('detuning_hz',
                                                              'detuning_estimate_hz')):
        assert np.array_equal(ser.data[truth], ser.data[meas]), meas
    assert not np.any(ser.half_bandwidth_estimate_hz)
    noisy = run_inprocess(scenario(5), 0.05).series
    assert not np.array_equal(noisy.probe, noisy.probe_measured)


@pytest.mark.slow
def test_noise_free_estimator_recovers_the_detuning_to_1e9_hz():
    sc = scenario(1, detuning_filter_hz=0.0, **CLEAN)
    ser = run_inprocess(sc, 0.15).series
    x = gated_truth(ser, sc.plant.measurement.min_field_v)
    on = np.abs(ser.probe) >= sc.plant.measurement.min_field_v
    on[1:] &= on[:-1]
    assert on.sum() > 10_000
    err = np.abs(ser.detuning_estimate_hz - x)[on]
    assert err.max() <= 1e-9, err.max()
    # the detuning moved: the check is not of a constant (the filling: hundreds of Hz)
    assert np.ptp(x[on]) > 100


def test_estimate_low_pass_is_lfilter_of_the_exact_estimate():
    sc = scenario(1, detuning_filter_hz=1e4, **CLEAN)
    ser = run_inprocess(sc, 0.15).series
    x = gated_truth(ser, sc.plant.measurement.min_field_v)
    al = 1.0 - math.exp(-2.0 * math.pi * 1e4 * sc.plant.ts_s)
    y = lfilter([al], [1.0, -(1.0 - al)], x)
    assert np.max(np.abs(ser.detuning_estimate_hz - y)) <= 1e-9


def _noise_rms_analytic(sc, ser, window):
    """The linearised estimator's error RMS [Hz] for the probe and forward noise, at the
    window's mean operating point: e = sum_j h_j Im(da_(k-j)) with
    da_k = n_k (1/T - a/2)/P + n_(k-1) (-1/T - a/2)/P - f_gain m_k / P."""
    p, e = sc.plant, sc.plant.electrical
    mp = p.measurement
    c = constants(e)
    mm = M.build_constants(mp, e, c, p.ts_s)
    ts = p.ts_s
    pv = np.mean(ser.probe[window])
    fwd = np.mean(ser.forward[window])
    f_gain = mm[M.F_GAIN]
    a = -f_gain * fwd / pv
    al = mm[M.ALPHA]
    h = al * (1.0 - al) ** np.arange(400)
    h_prev = np.concatenate([[0.0], h[:-1]])
    c0, c1, c2 = (1 / ts - a / 2) / pv, (-1 / ts - a / 2) / pv, -f_gain / pv
    var = (mm[M.SIG_P] ** 2 * np.sum(np.abs(h * c0 + h_prev * c1) ** 2)
           + mm[M.SIG_F] ** 2 * abs(c2) ** 2 * np.sum(h ** 2))
    return math.sqrt(var) / (2 * math.pi)


def test_noise_propagates_as_the_linearised_estimator_says():
    noisy = {k: v for k, v in CLEAN.items() if 'noise' not in k}
    # 30x the default noise, so that it dominates the linearisation's rounding
    sc = scenario(1, probe_noise_rel_rms=2e-4, forward_noise_rel_rms=6e-4,
                  reflected_noise_rel_rms=6e-4, **noisy)
    ser = run_inprocess(sc, 0.5).series
    x = gated_truth(ser, sc.plant.measurement.min_field_v)
    mm = M.build_constants(sc.plant.measurement, sc.plant.electrical,
                           constants(sc.plant.electrical), sc.plant.ts_s)
    y = lfilter([mm[M.ALPHA]], [1.0, -(1.0 - mm[M.ALPHA])], x)
    w = ser.t_s >= 0.3
    err = (ser.detuning_estimate_hz - y)[w]
    measured = float(np.sqrt(np.mean(err ** 2)))
    predicted = _noise_rms_analytic(sc, ser, w)
    print(f'noise: estimate error RMS {measured:.5f} Hz, linearised prediction '
          f'{predicted:.5f} Hz')
    assert measured == pytest.approx(predicted, rel=0.05), (measured, predicted)
    assert abs(float(np.mean(err))) < 0.1 * measured      # no bias from the noise


def test_calibration_errors_bias_the_estimate_as_the_algebra_says():
    sc = scenario(1, probe_noise_rel_rms=0.0, forward_noise_rel_rms=0.0,
                  reflected_noise_rel_rms=0.0)
    ser = run_inprocess(sc, 0.5).series
    mp = sc.plant.measurement
    w = ser.t_s >= 0.3
    a = mp.cal_a_mag * np.exp(1j * np.radians(mp.cal_a_deg))
    b = mp.cal_b_mag * np.exp(1j * np.radians(mp.cal_b_deg))
    mm = M.build_constants(mp, sc.plant.electrical, constants(sc.plant.electrical),
                           sc.plant.ts_s)
    # the estimator takes forward_m = a F + b R for F: its rate a_est = a_true - f_gain
    # ((a - 1) F + b R) / P
    k = np.flatnonzero(w)            # the flat top: the estimate of step k is of step k - 1
    pred = np.imag(-mm[M.F_GAIN] * ((a - 1) * ser.forward[k] + b * ser.reflected[k])
                   / ser.probe[k]) / (2 * math.pi)
    bias = float(np.mean(ser.detuning_estimate_hz[k] - ser.detuning_hz[k - 1]))
    print(f'calibration bias {bias:.4f} Hz, predicted {np.mean(pred):.4f} Hz')
    assert bias == pytest.approx(float(np.mean(pred)), rel=0.02)
    assert 0.5 < abs(bias) < 5.0      # the defaults' bias: of the order of a hertz


@pytest.mark.slow
def test_adc_and_couplers_agree_with_the_numpy_reference():
    sc = scenario(1, adc_bits=12, probe_noise_rel_rms=1e-4)
    p = sc.plant
    plant = Plant(p, seed=3)
    ref = ReferenceMeasurement(p.measurement, p.electrical, constants(p.electrical), p.ts_s, 3)
    q = None
    for k in range(3000):
        s = plant.sample()
        r = ref.measure(s.probe, s.forward, s.reflected, s.detuning_hz)
        got = (s.probe_measured, s.forward_measured, s.reflected_measured,
               s.detuning_estimate_hz, s.half_bandwidth_estimate_hz)
        for g, want in zip(got, r):
            assert abs(g - want) <= 1e-12 * max(abs(want), 1.0), (k, got, r)
        q = plant.meas.mm[M.Q_P]
        assert abs(s.probe_measured.real / q - round(s.probe_measured.real / q)) < 1e-6
        plant.step(0.05 + 0.02j, 0.0)
    assert q > 0


def test_scenario5_flat_top_with_the_default_chain():
    sc = load_scenario(5)
    assert not sc.plant.measurement.ideal           # on by default
    ser = run_inprocess(sc, 0.6).series
    w = ser.t_s >= 0.3
    rel = np.abs(ser.probe_measured - ser.probe)[w] / np.abs(ser.probe[w])
    assert rel.max() < 0.05
    assert rel.max() > 0                            # measured, not the truth
    err = (ser.detuning_estimate_hz - ser.detuning_hz)[w]
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert 1e-4 <= rms <= 5.0, rms


def test_estimator_response_is_a_sample_and_the_low_pass():
    mp = load_scenario(1).plant.measurement
    f = np.array([1.0, 100.0, 1e3])
    h = M.estimator_response(mp, 1e-5, f)
    al = 1.0 - math.exp(-2 * math.pi * 1e4 * 1e-5)
    z = np.exp(2j * np.pi * f * 1e-5)
    assert np.allclose(h, al / (z - (1 - al)), rtol=1e-12)
    # the low-frequency delay: one sample and the low pass's (1 - al) / al samples, Ts / al
    # (21.5 us with the defaults), within 0.1 % at 1 Hz
    delay = -np.angle(h[0]) / (2 * np.pi * f[0])
    assert delay == pytest.approx(1e-5 / al, rel=1e-3)
    assert np.all(M.estimator_response(dataclasses.replace(mp, ideal=True), 1e-5, f) == 1)


@pytest.mark.slow
def test_calibration_bias_formula_matches_the_run_and_the_tuner_holds_the_truth_at_minus_it():
    """calibration_bias_hz (the operating point on resonance) against the bias a noise-free
    run shows, and scenario 5's tuner, which drives the estimate to zero, leaving the truth's
    mean at minus the bias."""
    sc = scenario(5, probe_noise_rel_rms=0.0, forward_noise_rel_rms=0.0,
                  reflected_noise_rel_rms=0.0)
    p = sc.plant
    bias = M.calibration_bias_hz(p.measurement, p.electrical, constants(p.electrical))
    ser = run_inprocess(sc, 0.6).series
    w = np.flatnonzero(ser.t_s >= 0.4)
    seen = float(np.mean(ser.detuning_estimate_hz[w] - ser.detuning_hz[w - 1]))
    print(f'bias: formula {bias:.4f} Hz, run {seen:.4f} Hz, truth mean '
          f'{np.mean(ser.detuning_hz[w]):.4f} Hz, estimate mean '
          f'{np.mean(ser.detuning_estimate_hz[w]):.4f} Hz')
    assert seen == pytest.approx(bias, rel=0.05)
    assert float(np.mean(ser.detuning_hz[w])) == pytest.approx(-bias, rel=0.15)


@pytest.mark.slow
def test_tuner_loop_analysis_closes_on_the_estimate():
    """The linearised loop's loop gain is the ideal chain's times estimator_response (the
    estimate's delay is in the analysis), and its phase margin shrinks by the estimator's
    phase at the crossover, no more."""
    sc = load_scenario(5)
    ideal = dataclasses.replace(sc, plant=dataclasses.replace(
        sc.plant, measurement=dataclasses.replace(sc.plant.measurement, ideal=True)))
    lm, li = tuner_loop(sc), tuner_loop(ideal)
    f = np.array([10.0, 100.0, 300.0, 1000.0])
    e = M.estimator_response(sc.plant.measurement, sc.plant.ts_s, f)
    assert np.allclose(lm.loop_gain(f), li.loop_gain(f) * e, rtol=1e-9, atol=0)
    # the state-space closed loop agrees with the frequency form (its own eigenvalues)
    assert lm.stable and li.stable
    pm_m, pm_i = lm.margins()['phase_margin_deg'], li.margins()['phase_margin_deg']
    fc = li.bandwidths()['crossovers_hz'][-1]
    lag = -math.degrees(np.angle(M.estimator_response(sc.plant.measurement, sc.plant.ts_s,
                                                      np.array([fc]))[0]))
    print(f'phase margin: ideal {pm_i:.3f} deg, with the estimate {pm_m:.3f} deg, estimator '
          f'lag at {fc:.1f} Hz {lag:.3f} deg')
    assert 0 < pm_i - pm_m < 1.5 * lag + 0.05


def test_published_field_stability_rule_on_cases_built_to_fail_it():
    from virtual_cavity.analysis.measurement_study import PUBLISHED, meets_published
    a, p = PUBLISHED['amplitude_rel_rms'], PUBLISHED['phase_deg_rms']
    assert meets_published({'amplitude_rel_rms': a, 'phase_deg_rms': p})
    assert not meets_published({'amplitude_rel_rms': a * 1.01, 'phase_deg_rms': p / 10})
    assert not meets_published({'amplitude_rel_rms': a / 10, 'phase_deg_rms': p * 1.01})
    assert not meets_published({'amplitude_rel_rms': math.nan, 'phase_deg_rms': 0.0})

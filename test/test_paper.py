"""The paper's claims as measured by `vcav paper`, and the linear loop analysis behind them.

Every number with a tolerance here was measured (seed 1, the packaged configuration) and is
documented in docs/reproduction/reproduction.md; a change of the model or of a controller that
moves it fails the test.  Claims the model does not reproduce are tested for what the model
does (e.g. P3b: 2.5x, not 5x), so that a change of the verdict is noticed.

The simulations run in one batch on `paper.run_all`'s worker processes (single-threaded BLAS,
as `vcav paper` runs them).
"""
import dataclasses
import math
from pathlib import Path

import control as ct
import numpy as np
import pytest

import tuner_controller
from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.paper import report
from virtual_cavity.paper import rules as RL
from virtual_cavity.paper import reproduction as P
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.model.mechanics import Mechanics, piezo_frequency_response
from virtual_cavity.model.piezo import PiezoActuator
from tuner_controller import tuner_plant_info

TS = 1e-5


# --------------------------------------------------------------------------------------------
# the linear model is the simulator's model


@pytest.mark.slow
def test_piezo_path_state_space_equals_the_simulated_mechanics():
    p = P.paper_scenario(1).plant
    mech = Mechanics(p.mechanics, p.piezo, p.ts_s, 0.0)
    act = PiezoActuator(p.piezo, p.ts_s)
    v = np.random.default_rng(0).standard_normal(4000) * 10.0
    sim = np.zeros(len(v))
    for k in range(len(v)):
        sim[k] = mech.parts()[2]
        mech.step(0.0, *act.push(v[k]), None)
    lin = ct.forced_response(la.piezo_path(p, noise=False), T=np.arange(len(v)) * p.ts_s, U=v).y[0]
    assert np.max(np.abs(sim - lin)) < 1e-10 * np.max(np.abs(sim))


def test_piezo_path_response_fast_form_generic_form_and_continuous_agree():
    p = P.paper_scenario(1).plant
    sys = la.piezo_path(p, noise=False)
    f = np.array([3.0, 41.7, 80.0, 171.0, 350.0, 999.0])
    fast = la.system_response(sys, f)
    generic = la.ss_response(sys, f)
    w = 2 * np.pi * f
    cont = piezo_frequency_response(p.mechanics, p.piezo, f) * (1 - np.exp(-1j * w * TS)) / (1j * w * TS)
    assert np.max(np.abs(fast - generic) / np.abs(generic)) < 1e-9
    assert np.max(np.abs(fast - cont) / np.abs(cont)) < 1e-3      # ZOH aliasing neglected


@pytest.mark.slow
@pytest.mark.parametrize('scenario', [1, 3, 5])
def test_feedback_law_state_space_equals_the_controller_objects(scenario):
    """PI, ADRC (ESO with the applied voltage as input) and PI + AFF (LMS as an LTI resonator)."""
    sc = P.paper_scenario(scenario, {'tuner_node.enable_s': 0.0})   # the loop closed from t = 0
    ctrl = tuner_controller.make_controller(sc.tuner, TS, tuner_plant_info(sc.plant))
    y = np.random.default_rng(1).standard_normal(3000) * 2.0    # small: no output limit
    v_obj = np.array([ctrl.step(k * TS, y[k]) for k in range(len(y))])
    law = la.feedback_law(sc.tuner, sc.plant)
    v_lin = ct.forced_response(law, T=np.arange(len(y)) * TS, U=y).y[0]
    assert np.max(np.abs(v_obj - v_lin)) < 1e-9 * max(1.0, np.max(np.abs(v_obj)))


def test_open_loop_stationary_microphonics_rms_is_the_papers_1p7_hz():
    assert la.open_loop_rms_hz(P.paper_scenario(1).plant) == pytest.approx(1.7, rel=1e-9)


def test_injection_loop_with_zero_injection_is_the_engine():
    sc = P.paper_scenario(1)
    n = 1500
    a = P.run_with_injection(sc, n * TS, np.zeros(n)).series
    b = run_inprocess(sc, n * TS).series
    assert a.equal(b)


# --------------------------------------------------------------------------------------------
# linear results quoted in the report


def ideal(n, overrides=None):
    """Scenario ``n`` with the controllers fed the plant's truth (the paper's reading): the
    linear figures of the model's mechanics, without the estimator's delay."""
    return P.paper_scenario(n, {**P.IDEAL_MEASUREMENT, **(overrides or {})})


@pytest.mark.slow
def test_tuner_pi_loop_margins_and_the_mode3_anti_resonance():
    lp = la.tuner_loop(ideal(1))
    m = lp.margins()
    assert lp.stable
    assert m['gain_margin_db_scan'] == pytest.approx(5.65, abs=0.1)
    assert m['phase_crossover_hz'] == pytest.approx(170.7, abs=1.0)      # mode 3 (171.7 Hz)
    assert m['max_sensitivity_db'] == pytest.approx(6.84, abs=0.2)
    assert m['max_sensitivity_hz'] == pytest.approx(170.7, abs=1.0)
    # the estimator's 21.5 us (sample + low pass) take phase at the 930 Hz crossover: |S| peaks
    # there on the measurement chain, the gain margin (set at mode 3) barely moves
    mc = la.tuner_loop(P.paper_scenario(1)).margins()
    assert mc['phase_margin_deg'] < m['phase_margin_deg'] - 5
    assert mc['max_sensitivity_hz'] == pytest.approx(mc['gain_crossover_hz'], rel=0.05)
    assert mc['gain_margin_db_scan'] == pytest.approx(m['gain_margin_db_scan'], abs=0.2)
    # |S| at the four driven modes: no 5x anywhere in the microphonics band
    s = np.abs(lp.sensitivity(np.array([41.7, 93.7, 171.7, 193.5])))
    assert np.all(s > 0.2) and np.all(s < 0.35)


def test_tuner_pi_stationary_suppression_is_about_2_not_5():
    sc = ideal(1)
    lp, lo = la.tuner_loop(sc), la.tuner_loop(P.open_loop_variant(sc))
    line = lp.line_amplitude_hz(80.0, 2.0)
    closed = math.hypot(lp.stationary_rms_hz(), line / math.sqrt(2))
    opened = math.hypot(lo.stationary_rms_hz(), 2.0 / math.sqrt(2))
    assert opened / closed == pytest.approx(2.23, abs=0.05)


@pytest.mark.slow
def test_tuner_adrc_paper_parameters_stable_and_delay_barely_matters():
    with_d = la.tuner_loop(ideal(3))
    no_d = la.tuner_loop(ideal(3, P.NO_DELAY))
    assert with_d.stable and no_d.stable
    assert no_d.stationary_rms_hz() == pytest.approx(with_d.stationary_rms_hz(), rel=0.03)


@pytest.mark.slow
def test_fast_tuner_adrc_is_unstable_fast_with_the_delay_slow_without():
    fast = P.adrc_overrides(P.FAST_FO_HZ, P.FAST_KC_HZ)
    g_d = math.log(la.tuner_loop(ideal(4, fast)).spectral_radius) / TS
    g_n = math.log(la.tuner_loop(ideal(4, {**fast, **P.NO_DELAY})).spectral_radius) / TS
    assert g_d == pytest.approx(1442, rel=0.05)
    assert 0 < g_n < 30
    # the estimator's delay adds to the piezo's: faster still on the measurement chain
    g_c = math.log(la.tuner_loop(P.paper_scenario(4, fast)).spectral_radius) / TS
    assert g_c > 1.2 * g_d


@pytest.mark.slow
def test_rf_loop_margins():
    sc = P.paper_scenario(1)
    pi, adrc = la.rf_loop(sc, 'pi').summary(), la.rf_loop(sc, 'adrc').summary()
    assert pi['gain_margin_db_scan'] == pytest.approx(26.1, abs=0.3)
    assert pi['phase_margin_deg'] == pytest.approx(74.3, abs=0.5)
    assert pi['continuous_damping'] == pytest.approx(1.02, abs=0.01)
    assert adrc['gain_margin_db_scan'] == pytest.approx(36.4, abs=0.3)
    assert adrc['phase_margin_deg'] == pytest.approx(59.2, abs=0.5)


def test_aff_equivalent_is_a_notch_of_the_sensitivity_at_80_hz():
    lp = la.tuner_loop(ideal(5))
    assert lp.stable
    assert abs(lp.sensitivity(np.array([80.0]))[0]) < 1e-6
    assert abs(lp.sensitivity(np.array([60.0]))[0]) > 0.2


# --------------------------------------------------------------------------------------------
# simulations (one batch)


BEST = (300.0, 200.0)


@pytest.fixture(scope='module')
def runs():
    specs = {s.key: s for s in P.build_specs(1.0, BEST, (200.0, 2000.0), seeds=(1,),
                                             rf_matched_kp_rad_s=1941.0)}
    short = lambda k, d: dataclasses.replace(specs[k], duration_s=d)  # noqa: E731
    todo = [specs['ol_pi_seed1'], specs['ol_pi_q'], specs['s1_seed1'], specs['s1_q'],
            specs['inj_s1'], short('s2_seed1', 0.6), short('s5_seed1', 0.6), specs['fill_s1'],
            specs['fill_s2'], specs['fill_s4'], specs['fill_ol_pi'], short('fast_s4_t0', 0.3),
            short('fast_s4_wide_t0', 0.05), short('fast_s3_late', 0.5), specs['start_s2'],
            short('fast_s4_wide_nd_late', 3.0)]
    return P.run_all(todo, 2), specs


@pytest.mark.slow
def test_p3b_pi_tuner_suppression_of_the_disturbances_is_about_2_not_5(runs):
    R, specs = runs
    ws = {k: P.window_stats(R, k, 80.0) for k in ('ol_pi_seed1', 's1_seed1')}
    sup = ws['ol_pi_seed1']['resp_rms'] / ws['s1_seed1']['resp_rms']
    assert sup < 0.7 * P.PAPER_SUPPRESSION            # the paper's 5x is not reproduced
    assert ws['s1_seed1']['same_saturation']          # the twin difference is exact
    # the linear model (estimator in the loop) predicts it for this window (0.3-1 s)
    lo = P.linear_prediction(specs['ol_pi_seed1'], 0.3, 1.0)
    l1 = P.linear_prediction(specs['s1_seed1'], 0.3, 1.0)
    assert sup == pytest.approx(lo['window_total_rms_hz'] / l1['window_total_rms_hz'], rel=0.15)


@pytest.mark.slow
def test_the_twin_holds_the_calibration_offset_and_little_transient(runs):
    """The twin (no microphonics, noise-free receivers) of scenario 1, loop closed at flat top:
    no piezo kick, and its detuning over the window is the front end's calibration offset
    (the estimator's bias from the algebra of measurement.calibration_bias_hz, negated: the
    tuner zeroes the estimate) with a small transient about it."""
    from virtual_cavity.model import measurement
    from virtual_cavity.model.cavity import constants
    R, specs = runs
    ws = P.window_stats(R, 's1_seed1', 80.0)
    assert R['s1_seed1']['saturated_samples'] == 0
    q = R['s1_q']['det_full'][int(round(0.3 / TS)):]
    p = P.load_spec(specs['s1_q']).plant
    bias = measurement.calibration_bias_hz(p.measurement, p.electrical, constants(p.electrical))
    assert np.mean(q) == pytest.approx(-bias, rel=0.05)
    assert np.std(q) < 0.15                          # Hz, against 1.7 Hz of microphonics
    assert ws['raw_mean'] == pytest.approx(np.mean(q), abs=0.3)


@pytest.mark.slow
def test_p3c_measured_bandwidth_agrees_with_the_linear_model(runs):
    R, specs = runs
    inj = P.injection_signal(len(R['s1_seed1']['det_full']), TS)
    y = R['inj_s1']['det_full'] - R['s1_seed1']['det_full']
    i0 = int(round(0.3 / TS))
    f, h1, _ = P.h1_sensitivity(inj[i0:], y[i0:], TS, nperseg=2 ** 14)
    lp = la.tuner_loop(P.paper_scenario(1))
    meas = P.broadband_minus3db_hz(f[1:], np.abs(h1[1:]))
    lin = P.broadband_minus3db_hz(P.FINE_F, np.abs(lp.sensitivity(P.FINE_F)))
    assert meas == pytest.approx(lin, rel=0.1)
    fchk = np.array(P.CHECK_F_HZ)
    d_db = 20 * np.log10(np.interp(fchk, f, np.abs(h1)) / np.abs(lp.sensitivity(fchk)))
    assert np.max(np.abs(d_db)) < 0.5


@pytest.mark.slow
def test_p1_adrc_flat_top_phase_error_below_0p01_deg_and_below_pi(runs):
    R, _ = runs
    ph_adrc = R['s2_seed1']['metrics']['phase_error_deg_rms']
    assert ph_adrc < 0.01
    assert ph_adrc < R['s5_seed1']['metrics']['phase_error_deg_rms'] * 1.5


@pytest.mark.slow
def test_p1_filling_adrc_settles_faster_amplitude_error_small(runs):
    R, _ = runs
    f1, f2 = R['fill_s1']['fill'], R['fill_s2']['fill']
    t = f1['t_s']
    a1, a2 = P.fill_settling(t, f1['amp'], 1e-3), P.fill_settling(t, f2['amp'], 1e-3)
    assert a2 < a1 < 3e-3
    for f in (f1, f2):
        assert np.sqrt(np.mean(f['amp'][t >= 3e-3] ** 2)) < 1e-3


@pytest.mark.slow
def test_p2_adrc_tuner_leaves_the_filling_alone_pi_tuner_does_not(runs):
    R, _ = runs

    def rel(a, b):
        d = R[a]['fill']['ph'] - R[b]['fill']['ph']
        return np.sqrt(np.mean(d ** 2)) / np.sqrt(np.mean(R[b]['fill']['ph'] ** 2))
    assert rel('fill_s4', 'fill_ol_pi') < 0.1
    assert rel('fill_s1', 'fill_ol_pi') > 0.3         # the PI tuner saturates at zero field


@pytest.mark.slow
def test_p6_fast_tuner_adrc_detected_unstable_without_piezo_limits(runs):
    R, _ = runs
    assert R['fast_s4_wide_t0']['status'] == 'unstable'
    assert R['fast_s4_wide_t0']['stopped_at_s'] < 0.02
    # with the +-200 V limits it is a bounded limit cycle: the saturation check reports it
    assert R['fast_s4_t0']['status'] == 'unstable'
    assert R['fast_s4_t0']['saturated_samples'] > 0.02 / TS * 0.5


@pytest.mark.slow
def test_p6_raised_gains_closed_at_flat_top_are_unstable_too(runs):
    """Closed at flat top (no +600 Hz kick at zero field), the raised-gain tuner ADRC with RF
    ADRC still ends unstable: the instability is the loop's, not the start-up's."""
    R, _ = runs
    r = R['fast_s3_late']
    assert r['status'] == 'unstable', r['reason']
    assert r['stopped_at_s'] is not None and r['stopped_at_s'] > 0.12


@pytest.mark.slow
def test_p6_the_slow_no_delay_instability_is_not_reported_completed(runs):
    """Without the delay the raised-gain loop grows at a few per second (linear model): over
    3 s the engine stops it, and the measured envelope growth agrees with the linear one."""
    R, specs = runs
    r = R['fast_s4_wide_nd_late']
    rho = la.tuner_loop(P.load_spec(specs['fast_s4_wide_nd_late'])).spectral_radius
    g_lin = math.log(rho) / TS
    assert g_lin > 0
    assert r['status'] != 'completed' or r['growth_per_s'] == pytest.approx(g_lin, rel=0.3)


@pytest.mark.slow
def test_p1_the_real_start_up_fills_within_the_amplifier(runs):
    """The project's start-up on the 3.8 kW amplifier (no pre-tune, the piezo loop following
    the Lorentz detuning from t = 0, the drive limit): the field reaches 9 MV within 1e-3, the
    forward power stays at or below 3.8 kW, and the run is judged completed."""
    R, _ = runs
    r = R['start_s2']
    assert r['metrics']['forward_power_peak_w'] <= 3800.0 * (1 + 1e-9)
    assert abs(r['fill']['v_abs'][-1] / 9e6 - 1) < 1e-3
    assert r['status'] == 'completed', r['reason']


@pytest.mark.slow
def test_vcav_paper_writes_the_report_and_figures(tmp_path, capsys):
    """End to end with very short runs (the numbers are meaningless at 50 ms, the pipeline is
    what is tested): report with the claims table P1-P7, the figures, small PNGs; a line per
    run on stderr (the module loggers), the report's path on stdout."""
    from virtual_cavity.cli import main
    out = tmp_path / 'paper'
    assert main(['paper', '--out', str(out), '--duration', '0.05', '--jobs', '2',
                 '--seeds', '2']) == 0
    cap = capsys.readouterr()
    assert cap.out.strip() == f'report: {out / "reproduction.md"}'
    ran = [ln for ln in cap.err.splitlines() if ' s simulated  [inprocess] ' in ln]
    assert len(ran) == len(P.build_specs(0.05, (200.0, 2000.0), (200.0, 2000.0), seeds=(1, 2),
                                         rf_matched_kp_rad_s=1941.0)), cap.err[-2000:]
    text = (out / 'reproduction.md').read_text()
    for claim in ('P1a', 'P1b', 'P1c', 'P2', 'P3a', 'P3b', 'P3c', 'P4', 'P5a', 'P5b', 'P6', 'P7'):
        row = next(ln for ln in text.splitlines() if ln.startswith(f'| {claim} |'))
        assert any(f'**{v}**' in row for v in RL.TAXONOMY), row
    # every verdict names its rule, its assumptions and what would change it
    assert '### Assumptions behind each verdict' in text
    table = text.split('### Assumptions behind each verdict')[1]
    for claim in ('P1a', 'P1b', 'P1c', 'P2', 'P3a', 'P3b', 'P3c', 'P4', 'P5a', 'P5b', 'P6', 'P7'):
        row = next(ln for ln in table.splitlines() if ln.startswith(f'| {claim} |'))
        assert row.count(' | ') >= 4 and all(c.strip() for c in row.strip('|').split(' | ')), row
    assert '**used for calibration**' in next(
        ln for ln in text.splitlines() if ln.startswith('| P3c |'))
    for png in ('filling.png', 'detuning_time.png', 'detuning_spectra_delay.png',
                'detuning_spectra_no_delay.png', 'sensitivity.png'):
        assert (out / png).is_file() and (out / png).stat().st_size < 300_000, png
        assert f'({png})' in text
    assert '## Timing' in text


def test_report_templates_are_valid_and_shipped_with_the_package():
    """The report is ``templates/report.md`` filled in: every placeholder is well formed, each
    is one that ``report.fields`` fills, and setup.py installs the templates."""
    for name in ('report.md', 'engines.md'):
        assert report.template(name).is_valid(), name
    names = set(report.template('report.md').get_identifiers())
    src = Path(report.__file__).read_text()
    missing = sorted(n for n in names if f"'{n}':" not in src)
    assert not missing, missing
    setup = (Path(__file__).resolve().parent.parent / 'setup.py').read_text()
    assert "'virtual_cavity.paper': ['templates/*.md']" in setup

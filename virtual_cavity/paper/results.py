"""The numbers of the report: :func:`analyse` turns the run results into the measured figures,
the linear predictions beside them and the verdicts.

One function a group of numbers: :func:`engine_check` (runs on another engine against their
in-process copies), :func:`run_rows` (per-run numbers and linear predictions),
:func:`suppressions`, :func:`tuner_pi_numbers` (the tuner PI loop's linear analysis),
:func:`measured_sensitivities` (from the injection runs), :func:`adrc_paper_loops`,
:func:`fill_numbers` and :func:`fill_diffs` (the filling runs), :func:`stability_numbers`.
"""
from __future__ import annotations

import math

import numpy as np

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.analysis.calibrate import design_crossover_of
from virtual_cavity.paper.estimators import (BAND_CENTRES, CHECK_F_HZ, FINE_F, band_median,
                                             broadband_minus3db_hz, fill_settling, h1_sensitivity,
                                             window_stats)
from virtual_cavity.paper.predictions import alternatives_table, collocated_variant, linear_prediction
from virtual_cavity.paper.specs import (CHECK_SUFFIX, NO_DELAY, TWO_PI, config_of, load_spec,
                                        paper_scenario, scenario_label, seed_key)
from virtual_cavity.paper.stats import over_seeds
from virtual_cavity.paper.verdicts import verdicts
from virtual_cavity.sim.verdict import judge

#: the filling and start-up runs, in the order of the report (those that were run)
FILL_KEYS = ('fill_s1', 'fill_s2', 'fill_s2_xo', 'fill_s3', 'fill_s4', 'fill_s5', 'fill_ol_pi',
             'fill_ol_adrc', 'fill_pt0_s1', 'fill_pt0_s2', 'fill_pt0_s3', 'fill_pt0_ol_pi',
             'fill_pt0_ol_adrc', 'start_s1', 'start_s2', 'start_s2_xo', 'start_s3', 'start_s4')
#: the filling comparisons of claim P2: (closed tuner loop, open tuner loop) by name
FILL_DIFFS = {'RF PI: tuner PI vs open': ('fill_s1', 'fill_ol_pi'),
              'RF PI: tuner ADRC vs open': ('fill_s4', 'fill_ol_pi'),
              'RF ADRC: tuner PI vs open': ('fill_s2', 'fill_ol_adrc'),
              'RF ADRC: tuner ADRC vs open': ('fill_s3', 'fill_ol_adrc'),
              'RF ADRC: tuner PI + AFF vs open': ('fill_s5', 'fill_ol_adrc'),
              'no pre-tune, RF PI: tuner PI vs open': ('fill_pt0_s1', 'fill_pt0_ol_pi'),
              'no pre-tune, RF ADRC: tuner PI vs open': ('fill_pt0_s2', 'fill_pt0_ol_adrc'),
              'no pre-tune, RF ADRC: tuner ADRC vs open': ('fill_pt0_s3', 'fill_pt0_ol_adrc')}
#: the open-loop configuration each closed-loop configuration is compared with (same RF
#: controller, same line reading; same seed)
OPEN_LOOP_OF = {'s1': 'ol_pi', 's4': 'ol_pi', 's1_nd': 'ol_pi', 's1_noline': 'ol_pi_noline',
                's2_noline': 'ol_adrc_noline', 's5_noline': 'ol_adrc_noline'}
#: the per-seed figures of a configuration's row (window statistics and metrics)
SEED_FIGURES = ('resp_rms', 'raw_rms', 'raw_mean', 'raw_sd', 'transient_rms', 'transient_sd',
                'resp_line',
                'raw_line', 'phase_rms', 'amp_rms', 'piezo_peak')


def analyse(R, by_key, tuning: dict) -> dict[str, object]:
    """The numbers of the report.

    Parameters
    ----------
    R : dict
        The run results by key (:func:`virtual_cavity.paper.runs.run_all`).
    by_key : dict
        The run specs by key.
    tuning : dict
        The tunings (:func:`virtual_cavity.paper.predictions.tunings`): the tuner ADRC scans
        with and without the delay, their tuned points, the RF ADRC at the PI's crossover; and
        the analyses ``alternatives`` and ``collocated`` when they were made there.

    Returns
    -------
    dict
        The numbers by name (``seeds``, ``rows``, ``suppression``, ``sens``, ``fills``,
        ``stability``, ``verdicts``, ...), in the order the report's JSON lists them.
    """
    A: dict[str, object] = {'tuning': {k: v for k, v in tuning.items()
                                       if k not in ('alternatives', 'collocated')}}
    A['engine_check'] = engine_check(R)
    R = {k: v for k, v in R.items() if not k.endswith(CHECK_SUFFIX)}
    judge_limit_cycles(R, by_key)
    A['seeds'] = sorted({sp.seed for sp in by_key.values()
                         if sp.seed is not None and sp.kind in ('main', 'open')})
    sc1 = paper_scenario(1)
    A['rows'], A['W'] = run_rows(R, by_key, A['seeds'], sc1.plant.microphonics.line_hz)
    A.update(suppressions(A['rows']))
    lp1 = la.tuner_loop(sc1)
    design = la.tuner_loop(sc1, modes=False)
    A.update(tuner_pi_numbers(sc1, lp1, design))
    A.update(measured_sensitivities(R, A['W'], sc1, lp1, design))
    A['adrc_paper'] = adrc_paper_loops()
    A['rf'] = {a: la.rf_loop(sc1, a).summary() for a in ('pi', 'adrc')}
    A['fills'] = fill_numbers(R)
    A['fill_diffs'] = fill_diffs(R)
    A['stability'] = stability_numbers(R, by_key, sc1.plant.ts_s)
    # other readings (why 5x is not reached), non-collocation
    A['alternatives'] = tuning.get('alternatives') or alternatives_table()
    A['collocated'] = tuning.get('collocated') or collocated_variant()
    A['verdicts'] = verdicts(A)
    return A


def engine_check(R) -> dict[str, dict]:
    """The runs made on another engine against their in-process copies (keys ending in
    ``CHECK_SUFFIX``): identical detuning or the largest difference [Hz], and both wall times
    [s]."""
    check = {}
    for k in R:
        if k.endswith(CHECK_SUFFIX):
            a, b = R[k[:-len(CHECK_SUFFIX)]], R[k]
            arr = lambda r: r['det_full'] if 'det_full' in r else r['fill']['det']  # noqa: E731
            check[k[:-len(CHECK_SUFFIX)]] = {
                'engine': a['engine'], 'identical': bool(np.array_equal(arr(a), arr(b))),
                'max_abs_diff_hz': float(np.max(np.abs(arr(a) - arr(b)))) if len(arr(a)) == len(arr(b)) else math.inf,
                'wall_s': a['wall_s'], 'wall_inprocess_s': b['wall_s']}
    return check


def run_rows(R, by_key, seeds, line_hz: float) -> tuple[dict, dict]:
    """Per configuration (scenario and open-loop runs repeated on ``seeds``): every figure by
    seed (``per_seed``), its mean +- sd over the seeds, the statuses, and the linear prediction
    beside them (seed-independent); returns ``(rows, W)``, W the window statistics by run key
    (``line_hz``: the microphonics line [Hz])."""
    W, rows = {}, {}
    configs = []
    for k, r in R.items():
        if r['kind'] in ('main', 'open') and config_of(k) not in configs:
            configs.append(config_of(k))
    for cfg in configs:
        keys = [seed_key(cfg, sd) for sd in seeds if seed_key(cfg, sd) in R]
        per = {f: [] for f in SEED_FIGURES}
        for k in keys:
            W[k] = w = window_stats(R, k, line_hz)
            m = R[k]['metrics']
            vals = {**{f: w[f] for f in ('resp_rms', 'raw_rms', 'raw_mean', 'raw_sd',
                                         'transient_rms', 'transient_sd', 'resp_line',
                                         'raw_line')},
                    'phase_rms': m.get('phase_error_deg_rms', math.nan),
                    'amp_rms': m.get('amplitude_error_rel_rms', math.nan),
                    'piezo_peak': m.get('piezo_v_peak', math.nan)}
            for f in SEED_FIGURES:
                per[f].append(float(vals[f]))
        first = R[keys[0]]
        statuses = [R[k]['status'] for k in keys]
        rows[cfg] = {'label': first['label'].rsplit(', seed', 1)[0], 'seeds': len(keys),
                     'statuses': statuses,
                     'status': statuses[0] if len(set(statuses)) == 1 else
                     ', '.join(f'{statuses.count(s)} {s}' for s in sorted(set(statuses))),
                     'per_seed': per, **{f: over_seeds(per[f]) for f in SEED_FIGURES},
                     'saturated': int(sum(W[k]['saturated_samples'] for k in keys)),
                     'same_saturation': all(W[k]['same_saturation'] for k in keys),
                     'window': W[keys[0]]['window']}
        rows[cfg]['linear'] = linear_prediction(by_key[keys[0]], *W[keys[0]]['window'])
    return rows, W


def judge_limit_cycles(R, by_key) -> None:
    """The rule's limit-cycle verdict (:func:`virtual_cavity.sim.verdict.judge`) of every
    closed-loop run of ``R`` (kind ``main``) against its tuner-open-loop run
    (:func:`open_loop_base`), in place: a completed run whose detuning RMS is more than
    ``run.limit_cycle_factor`` x the open loop's becomes ``limit_cycle`` (``execute`` judged the
    saturation already)."""
    for k, r in R.items():
        ol = R.get(open_loop_base(k))
        if r['kind'] != 'main' or ol is None:
            continue
        m = {**r['metrics'], 'open_loop_detuning_rms_hz': ol['metrics'].get('detuning_rms_hz')}
        r['status'], r['reason'] = judge(r['status'], r['reason'], m, load_spec(by_key[k]).run)


def open_loop_config(cfg: str) -> str:
    """The tuner-open-loop configuration configuration ``cfg`` is compared with."""
    if cfg in OPEN_LOOP_OF:
        return OPEN_LOOP_OF[cfg]
    return 'ol_adrc' if cfg.startswith(('s2', 's3', 's5')) else 'ol_pi'


def open_loop_base(k: str) -> str:
    """The tuner-open-loop run that run ``k`` is compared with (same RF controller, line
    reading and seed)."""
    cfg = config_of(k)
    ol = open_loop_config(cfg)
    return ol + k[len(cfg):]


def suppressions(rows) -> dict[str, object]:
    """The suppression of every closed-loop configuration: by seed the RMS of its open loop's
    response / its own (and of the raw detuning's standard deviation), mean +- sd over the seeds;
    and the linear model's for scenario 1."""
    sup, sup_raw, per = {}, {}, {}
    for k, r in rows.items():
        if k.startswith('ol'):
            continue
        o = rows[open_loop_config(k)]['per_seed']
        x = [a / b for a, b in zip(o['resp_rms'], r['per_seed']['resp_rms'])]
        xr = [a / b for a, b in zip(o['raw_sd'], r['per_seed']['raw_sd'])]
        per[k] = x
        sup[k], sup_raw[k] = over_seeds(x), over_seeds(xr)
    lo, l1 = rows['ol_pi']['linear'], rows['s1']['linear']
    return {
        'suppression': sup, 'suppression_raw': sup_raw, 'suppression_per_seed': per,
        'pred_suppression_s1': {
            'window': lo['window_total_rms_hz'] / l1['window_total_rms_hz'],
            'stationary': lo['stationary_total_rms_hz'] / l1['stationary_total_rms_hz'],
            'stationary_random': lo['stationary_random_rms_hz'] / l1['stationary_random_rms_hz']}}


def tuner_pi_numbers(sc1, lp1, design) -> dict[str, object]:
    """The tuner PI loop of scenario 1 (``lp1``, with the delay) and its design loop (``design``,
    relative order one): margins, bandwidths, crossovers [Hz], the weakest pole near mode 3
    (frequency [Hz], damping) and |S| at the driven modes."""
    ts = sc1.plant.ts_s
    out = {'tuner_pi': {
        'margins': lp1.margins(), 'bandwidths': lp1.bandwidths(),
        'design_bandwidths': design.bandwidths(), 'design_crossover_hz': design_crossover_of(sc1),
        'smoothed_crossover_linear_hz': la.crossings_hz(
            BAND_CENTRES, band_median(FINE_F, np.abs(lp1.loop_gain(FINE_F)), BAND_CENTRES), 1.0,
            'down')}}
    ev = np.log(np.linalg.eigvals(np.asarray(lp1.closed.A)).astype(complex)) / ts
    near = ev[(ev.imag > TWO_PI * 150) & (ev.imag < TWO_PI * 200)]
    weakest = near[np.argmin(-near.real / np.abs(near))]
    out['pi_weakest_pole'] = {'f_hz': float(weakest.imag / TWO_PI),
                              'damping': float(-weakest.real / abs(weakest))}
    fband = np.linspace(10.0, 300.0, 2901)
    out['design_min_s_10_300'] = float(np.min(np.abs(design.sensitivity(fband))))
    fm_ = (41.7, 80.0, 93.7, 171.7, 193.5)
    out['s_at_modes'] = {f: float(abs(lp1.sensitivity(np.array([f]))[0])) for f in fm_}
    out['design_s_at_modes'] = {f: float(abs(design.sensitivity(np.array([f]))[0])) for f in fm_}
    return out


def sensitivity_curve(R, key_inj: str, key_run: str, loop, label: str, inj, i0: int,
                      ts: float, fchk) -> dict[str, object]:
    """The sensitivity measured by an injection run against the linear one of ``loop``.

    Parameters
    ----------
    R : dict
        The run results by key.
    key_inj, key_run : str
        The injected run and the same run without the injection.
    loop : TunerLoop
        The linear tuner loop of the run.
    label : str
        The curve's label.
    inj : ndarray
        The injected detuning [Hz] by step.
    i0 : int
        The first step of the window.
    ts : float
        Sample time [s].
    fchk : ndarray
        The check frequencies [Hz] (:data:`CHECK_F_HZ`; one array shared by the curves).

    Returns
    -------
    dict
        The measured H1 estimate, the linear curve, their -3 dB frequencies [Hz], the
        differences at the check frequencies [dB] and over 1/3-octave bands (RMS [dB]).
    """
    y = R[key_inj]['det_full'] - R[key_run]['det_full']
    f, h1, ratio = h1_sensitivity(inj[i0:], y[i0:], ts)
    lin_fine = loop.sensitivity(FINE_F)
    c = {'measured': (f, h1), 'ratio': ratio, 'linear': lin_fine, 'label': label,
         'broadband_minus3db_measured_hz': broadband_minus3db_hz(f[1:], np.abs(h1[1:])),
         'broadband_minus3db_linear_hz': broadband_minus3db_hz(FINE_F, np.abs(lin_fine)),
         'check_f': fchk,
         'check_db': 20 * np.log10(np.interp(fchk, f, np.abs(h1)) / np.abs(loop.sensitivity(fchk))),
         'same_saturation': R[key_inj]['saturated_samples'] == R[key_run]['saturated_samples']}
    # whole-band agreement 10 Hz .. 1 kHz in 1/3-octave medians
    cen = BAND_CENTRES[(BAND_CENTRES >= 20) & (BAND_CENTRES <= 1000)]
    ratio_db = 20 * np.log10(band_median(f[1:], np.abs(h1[1:]), cen)
                             / band_median(FINE_F, np.abs(lin_fine), cen))
    c['band_rms_db'] = float(np.sqrt(np.mean(ratio_db ** 2)))
    return c


def measured_sensitivities(R, W, sc1, lp1, design) -> dict[str, object]:
    """The sensitivities measured by the injection runs (response to the injection = the
    injected run - the same run) against the linear ones, the microphonics sensitivity and the
    spectra of scenario 1 against open loop; and the open-loop check of the injection [Hz]."""
    ts = sc1.plant.ts_s
    inj = R['inj_ol']['injection']
    i0 = int(math.ceil(R['inj_ol']['t0_window_s'] / ts - 1e-9))
    check_hz = float(np.max(np.abs(
        (R['inj_ol']['det_full'] - R['ol_pi_seed1']['det_full']) - inj)[i0:]))
    runs = (('inj_s1', 's1_seed1', lp1, scenario_label(1), 'pi'),
            ('inj_s3', 's3_seed1', la.tuner_loop(paper_scenario(3)), scenario_label(3), 'adrc'),
            ('inj_s5', 's5_seed1', la.tuner_loop(paper_scenario(5)), scenario_label(5), 'aff'),
            ('inj_s1_nd', 's1_nd_seed1', la.tuner_loop(sc1, delay_s=0.0),
             scenario_label(1, 'no delay'),
             'pi_nd'))
    fchk = np.array(CHECK_F_HZ)
    curves = {name: sensitivity_curve(R, key_inj, key_run, loop, label, inj, i0, ts, fchk)
              for key_inj, key_run, loop, label, name in runs}
    S = {'curves': curves, 'design': design.sensitivity(FINE_F)}
    xo = R['ol_pi_seed1']['det_full'] - R['ol_pi_q']['det_full']
    yc = R['s1_seed1']['det_full'] - R['s1_q']['det_full']
    fm, hm, _ = h1_sensitivity(xo[i0:], yc[i0:], ts)
    S['mic'] = (fm, hm)
    S['asd_open'] = W['ol_pi_seed1']['resp_spectrum']
    S['asd_closed'] = W['s1_seed1']['resp_spectrum']
    S['linear_on_welch'] = lp1.sensitivity(np.maximum(S['asd_open'][0], 1e-3))
    return {'injection_open_loop_check_hz': check_hz, 'sens': S}


def adrc_paper_loops() -> dict[str, dict]:
    """The tuner ADRC loop (scenario 3) with the paper's parameters, with and without the
    delay: stable, stationary RMS [Hz], critical gain factor, phase margin [deg]."""
    out = {}
    for name, ov in (('delay', None), ('no delay', NO_DELAY)):
        lp = la.tuner_loop(paper_scenario(3, ov))
        mm = lp.margins()
        out[name] = {'stable': lp.stable, 'rms': lp.stationary_rms_hz(),
                     'gain_factor': mm['critical_gain_factor'],
                     'phase_margin_deg': mm['phase_margin_deg']}
    return out


def first_unstable(scan, kc) -> tuple:
    """The first unstable observer of the ADRC ``scan`` at ``kc`` / 2 pi [Hz]: (observer
    [Hz], growth rate [1/s]), or (None, None)."""
    for r in scan:
        if r['kc_hz'] == kc and not r['stable']:
            return r['fo_hz'], r['growth_per_s']
    return None, None


def fill_numbers(R) -> dict[str, dict]:
    """Every filling run of :data:`FILL_KEYS` that was run: settling times [s], overshoot, phase
    and amplitude errors, the lowest detuning [Hz], piezo peak [V], final field [MV] and peak
    forward power [W]."""
    fills = {}
    for k in (k for k in FILL_KEYS if k in R):
        fl = R[k]['fill']
        t = fl['t_s']
        fills[k] = {
            'amp_settle_1e-3_s': fill_settling(t, fl['amp'], 1e-3),
            'amp_settle_1e-2_s': fill_settling(t, fl['amp'], 1e-2),
            'phase_settle_1deg_s': fill_settling(t, fl['ph'], 1.0),
            'phase_settle_0.1deg_s': fill_settling(t, fl['ph'], 0.1),
            'amp_overshoot': float(np.max(fl['amp'])),
            'phase_peak_after_2ms_deg': float(np.max(np.abs(fl['ph'][t >= 2e-3]))),
            'amp_rms_after_3ms': float(np.sqrt(np.mean(fl['amp'][t >= 3e-3] ** 2))),
            'amp_rms_last_2ms': float(np.sqrt(np.mean(fl['amp'][t >= t[-1] - 2e-3] ** 2))),
            'amp_rms_last_half': float(np.sqrt(np.mean(fl['amp'][t >= t[-1] / 2] ** 2))),
            'phase_rms_last_half_deg': float(np.sqrt(np.mean(fl['ph'][t >= t[-1] / 2] ** 2))),
            'end_s': float(t[-1]),
            'phase_rms_last_2ms_deg': float(np.sqrt(np.mean(fl['ph'][t >= t[-1] - 2e-3] ** 2))),
            'det_min_hz': float(np.min(fl['det'])),
            'piezo_peak_v': float(np.max(np.abs(fl['piezo_v']))),
            'v_final_mv': float(fl['v_abs'][-1] / 1e6),
            'forward_peak_w': float(R[k]['metrics'].get('forward_power_peak_w', math.nan)),
            'saturated_samples': R[k]['saturated_samples']}
    return fills


def fill_diff(R, a: str, b: str) -> dict[str, float]:
    """How filling ``a`` differs from filling ``b``: the largest amplitude difference, the RMS
    phase difference [deg], b's RMS phase error [deg] and their ratio."""
    fa, fb = R[a]['fill'], R[b]['fill']
    dph = fa['ph'] - fb['ph']
    return {'amp_max_diff': float(np.max(np.abs(fa['amp'] - fb['amp']))),
            'phase_rms_diff_deg': float(np.sqrt(np.mean(dph ** 2))),
            'phase_rms_deg': float(np.sqrt(np.mean(fb['ph'] ** 2))),
            'phase_rel_diff': float(np.sqrt(np.mean(dph ** 2)) / np.sqrt(np.mean(fb['ph'] ** 2)))}


def fill_diffs(R) -> dict[str, dict]:
    """The fillings with the tuner loop closed against open (:data:`FILL_DIFFS`)."""
    return {name: fill_diff(R, a, b) for name, (a, b) in FILL_DIFFS.items()}


def stability_numbers(R, by_key, ts: float) -> dict[str, dict]:
    """The stability runs: how each ended and when [s], its detuning RMS by half and peak [Hz],
    piezo peak [V], the envelope's measured growth rate [1/s] and that of its linear loop
    (``ts``: sample time [s])."""
    stab = {}
    for k, r in R.items():
        if r['kind'] != 'stability':
            continue
        sc = load_spec(by_key[k])
        lp = la.tuner_loop(sc)
        stab[k] = {'label': r['label'], 'status': r['status'], 'reason': r['reason'],
                   'stopped_at_s': r['stopped_at_s'], 'saturated': r['saturated_samples'],
                   'rms_first_half': r['det_rms_first_half'],
                   'rms_second_half': r['det_rms_second_half'], 'det_peak': r['det_peak'],
                   'piezo_peak': r['piezo_peak'], 'sim_s': r['sim_s'],
                   'enable_s': sc.tuner.enable_s, 'growth_per_s': r['growth_per_s'],
                   'spectral_radius': lp.spectral_radius,
                   'linear_growth_per_s': (math.log(lp.spectral_radius) / ts
                                           if lp.spectral_radius >= 1 else 0.0)}
    return stab

"""The numbers of the report: :func:`analyse` turns the run results into the measured figures,
the linear predictions beside them and the verdicts.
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
from virtual_cavity.paper.specs import (CHECK_SUFFIX, EXTRA_SEEDS, NO_DELAY, TWO_PI, load_spec,
                                        scenario_label)
from virtual_cavity.paper.verdicts import verdicts
from virtual_cavity.sim.config import load_scenario


def analyse(R, by_key, scan_d, scan_nd, best_d, best_nd) -> dict[str, object]:
    """The numbers of the report from the run results ``R`` (by key), the specs ``by_key``, the
    ADRC scans with and without the delay and their best tunings."""
    A: dict[str, object] = {'best_adrc_delay': best_d, 'best_adrc_no_delay': best_nd,
                            'scan_delay': scan_d, 'scan_no_delay': scan_nd}
    # runs made on another engine against their in-process copies
    check = {}
    for k in R:
        if k.endswith(CHECK_SUFFIX):
            a, b = R[k[:-len(CHECK_SUFFIX)]], R[k]
            arr = lambda r: r['det_full'] if 'det_full' in r else r['fill']['det']  # noqa: E731
            check[k[:-len(CHECK_SUFFIX)]] = {
                'engine': a['engine'], 'identical': bool(np.array_equal(arr(a), arr(b))),
                'max_abs_diff_hz': float(np.max(np.abs(arr(a) - arr(b)))) if len(arr(a)) == len(arr(b)) else math.inf,
                'wall_s': a['wall_s'], 'wall_inprocess_s': b['wall_s']}
    A['engine_check'] = check
    R = {k: v for k, v in R.items() if not k.endswith(CHECK_SUFFIX)}
    sc1 = load_scenario(1)
    ts = sc1.plant.ts_s
    line_hz = sc1.plant.microphonics.line_hz
    # ---- per-run numbers (raw and microphonics response) and linear predictions
    W, rows = {}, {}
    for k, r in R.items():
        if r['kind'] not in ('main', 'open'):
            continue
        W[k] = window_stats(R, k, line_hz)
        m = r['metrics']
        w = W[k]
        row = {'label': r['label'], 'status': r['status'], 'raw_rms': w['raw_rms'],
               'resp_rms': w['resp_rms'], 'transient_rms': w['transient_rms'],
               'raw_line': w['raw_line'], 'resp_line': w['resp_line'],
               'phase_rms': m.get('phase_error_deg_rms'),
               'amp_rms': m.get('amplitude_error_rel_rms'),
               'piezo_peak': m.get('piezo_v_peak'), 'saturated': w['saturated_samples'],
               'same_saturation': w['same_saturation'], 'window': w['window']}
        row['linear'] = linear_prediction(by_key[k], *w['window'])
        rows[k] = row
    A['rows'], A['W'] = rows, W

    def base_of(k):
        if k.startswith('s1_seed'):
            return 'ol_pi_seed' + k.split('_seed')[1]
        return 'ol_adrc' if k.startswith(('s2', 's3', 's5')) else 'ol_pi'
    sup, sup_raw = {}, {}
    for k in rows:
        if k.startswith('ol'):
            continue
        b = base_of(k)
        sup[k] = rows[b]['resp_rms'] / rows[k]['resp_rms']
        sup_raw[k] = rows[b]['raw_rms'] / rows[k]['raw_rms']
    A['suppression'], A['suppression_raw'] = sup, sup_raw
    A['suppression_s1_seeds'] = [sup['s1']] + [sup[f's1_seed{s}'] for s in EXTRA_SEEDS]
    A['suppression_raw_s1_seeds'] = [sup_raw['s1']] + [sup_raw[f's1_seed{s}'] for s in EXTRA_SEEDS]
    lo, l1 = rows['ol_pi']['linear'], rows['s1']['linear']
    A['pred_suppression_s1'] = {
        'window': lo['window_total_rms_hz'] / l1['window_total_rms_hz'],
        'stationary': lo['stationary_total_rms_hz'] / l1['stationary_total_rms_hz'],
        'stationary_random': lo['stationary_random_rms_hz'] / l1['stationary_random_rms_hz']}

    # ---- tuner loop linear analysis (PI, delay)
    lp1 = la.tuner_loop(sc1)
    m1 = lp1.margins()
    bw1 = lp1.bandwidths()
    design = la.tuner_loop(sc1, modes=False)
    A['tuner_pi'] = {'margins': m1, 'bandwidths': bw1, 'design_bandwidths': design.bandwidths(),
                     'design_crossover_hz': design_crossover_of(sc1),
                     'smoothed_crossover_linear_hz': la.crossings_hz(
                         BAND_CENTRES, band_median(FINE_F, np.abs(lp1.loop_gain(FINE_F)),
                                                   BAND_CENTRES), 1.0, 'down')}
    ev = np.log(np.linalg.eigvals(np.asarray(lp1.closed.A)).astype(complex)) / ts
    near = ev[(ev.imag > TWO_PI * 150) & (ev.imag < TWO_PI * 200)]
    weakest = near[np.argmin(-near.real / np.abs(near))]
    A['pi_weakest_pole'] = {'f_hz': float(weakest.imag / TWO_PI),
                            'damping': float(-weakest.real / abs(weakest))}
    fband = np.linspace(10.0, 300.0, 2901)
    A['design_min_s_10_300'] = float(np.min(np.abs(design.sensitivity(fband))))
    fm_ = (41.7, 80.0, 93.7, 171.7, 193.5)
    A['s_at_modes'] = {f: float(abs(lp1.sensitivity(np.array([f]))[0])) for f in fm_}
    A['design_s_at_modes'] = {f: float(abs(design.sensitivity(np.array([f]))[0])) for f in fm_}

    # ---- measured sensitivities: response to the injection = injected run - the same run
    inj = R['inj_ol']['injection']
    i0 = int(math.ceil(R['inj_ol']['t0_window_s'] / ts - 1e-9))
    A['injection_open_loop_check_hz'] = float(np.max(np.abs(
        (R['inj_ol']['det_full'] - R['ol_pi']['det_full']) - inj)[i0:]))
    curves = {}
    fchk = np.array(CHECK_F_HZ)

    def meas(key_inj, key_run, loop, label, name):
        y = R[key_inj]['det_full'] - R[key_run]['det_full']
        f, h1, ratio = h1_sensitivity(inj[i0:], y[i0:], ts)
        lin_fine = loop.sensitivity(FINE_F)
        c = {'measured': (f, h1), 'ratio': ratio, 'linear': lin_fine, 'label': label,
             'broadband_minus3db_measured_hz': broadband_minus3db_hz(f[1:], np.abs(h1[1:])),
             'broadband_minus3db_linear_hz': broadband_minus3db_hz(FINE_F, np.abs(lin_fine)),
             'check_f': fchk,
             'check_db': 20 * np.log10(np.interp(fchk, f, np.abs(h1))
                                       / np.abs(loop.sensitivity(fchk))),
             'same_saturation': R[key_inj]['saturated_samples'] == R[key_run]['saturated_samples']}
        # whole-band agreement 10 Hz .. 1 kHz in 1/3-octave medians
        cen = BAND_CENTRES[(BAND_CENTRES >= 20) & (BAND_CENTRES <= 1000)]
        ratio_db = 20 * np.log10(band_median(f[1:], np.abs(h1[1:]), cen)
                                 / band_median(FINE_F, np.abs(lin_fine), cen))
        c['band_rms_db'] = float(np.sqrt(np.mean(ratio_db ** 2)))
        curves[name] = c
    meas('inj_s1', 's1', lp1, scenario_label(1), 'pi')
    meas('inj_s3', 's3', la.tuner_loop(load_scenario(3)), scenario_label(3), 'adrc')
    meas('inj_s5', 's5', la.tuner_loop(load_scenario(5)), scenario_label(5), 'aff')
    meas('inj_s1_nd', 's1_nd', la.tuner_loop(sc1, delay_s=0.0), scenario_label(1, 'no delay'),
         'pi_nd')
    S = {'curves': curves, 'design': design.sensitivity(FINE_F)}
    xo = R['ol_pi']['det_full'] - R['ol_pi_q']['det_full']
    yc = R['s1']['det_full'] - R['s1_q']['det_full']
    fm, hm, _ = h1_sensitivity(xo[i0:], yc[i0:], ts)
    S['mic'] = (fm, hm)
    S['asd_open'] = W['ol_pi']['resp_spectrum']
    S['asd_closed'] = W['s1']['resp_spectrum']
    S['linear_on_welch'] = lp1.sensitivity(np.maximum(S['asd_open'][0], 1e-3))
    A['sens'] = S

    # ---- ADRC tuner loops with the paper's parameters
    A['adrc_paper'] = {}
    for name, ov in (('delay', None), ('no delay', NO_DELAY)):
        lp = la.tuner_loop(load_scenario(3, ov))
        mm = lp.margins()
        A['adrc_paper'][name] = {'stable': lp.stable, 'rms': lp.stationary_rms_hz(),
                                 'gain_factor': mm['critical_gain_factor'],
                                 'phase_margin_deg': mm['phase_margin_deg']}

    def first_unstable(scan, kc):
        for r in scan:
            if r['kc_hz'] == kc and not r['stable']:
                return r['fo_hz'], r['growth_per_s']
        return None, None
    A['adrc_first_unstable'] = {'delay': first_unstable(scan_d, 50),
                                'no delay': first_unstable(scan_nd, 50)}

    # ---- RF loops
    A['rf'] = {a: la.rf_loop(sc1, a).summary() for a in ('pi', 'adrc')}

    # ---- filling
    fills = {}
    fill_keys = [k for k in ('fill_s1', 'fill_s2', 'fill_s3', 'fill_s4', 'fill_s5', 'fill_ol_pi',
                             'fill_ol_adrc', 'fill_amp_s1', 'fill_amp_s2', 'fill_amplim_s1',
                             'fill_amplim_s2', 'fill_pt0_s1', 'fill_pt0_s2', 'fill_pt0_ol_pi',
                             'fill_pt0_ol_adrc') if k in R]
    for k in fill_keys:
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
            'phase_rms_last_2ms_deg': float(np.sqrt(np.mean(fl['ph'][t >= t[-1] - 2e-3] ** 2))),
            'det_min_hz': float(np.min(fl['det'])),
            'piezo_peak_v': float(np.max(np.abs(fl['piezo_v']))),
            'v_final_mv': float(fl['v_abs'][-1] / 1e6),
            'forward_peak_w': float(R[k]['metrics'].get('forward_power_peak_w', math.nan)),
            'saturated_samples': R[k]['saturated_samples']}

    def diff(a, b):
        fa, fb = R[a]['fill'], R[b]['fill']
        dph = fa['ph'] - fb['ph']
        return {'amp_max_diff': float(np.max(np.abs(fa['amp'] - fb['amp']))),
                'phase_rms_diff_deg': float(np.sqrt(np.mean(dph ** 2))),
                'phase_rms_deg': float(np.sqrt(np.mean(fb['ph'] ** 2))),
                'phase_rel_diff': float(np.sqrt(np.mean(dph ** 2))
                                        / np.sqrt(np.mean(fb['ph'] ** 2)))}
    A['fills'] = fills
    A['fill_diffs'] = {'RF PI: tuner PI vs open': diff('fill_s1', 'fill_ol_pi'),
                       'RF PI: tuner ADRC vs open': diff('fill_s4', 'fill_ol_pi'),
                       'RF ADRC: tuner PI vs open': diff('fill_s2', 'fill_ol_adrc'),
                       'RF ADRC: tuner ADRC vs open': diff('fill_s3', 'fill_ol_adrc'),
                       'RF ADRC: tuner PI + AFF vs open': diff('fill_s5', 'fill_ol_adrc'),
                       'no pre-tune, RF PI: tuner PI vs open': diff('fill_pt0_s1', 'fill_pt0_ol_pi'),
                       'no pre-tune, RF ADRC: tuner PI vs open': diff('fill_pt0_s2',
                                                                      'fill_pt0_ol_adrc')}

    # ---- stability runs
    stab = {}
    for k, r in R.items():
        if r['kind'] != 'stability':
            continue
        lp = la.tuner_loop(load_spec(by_key[k]))
        stab[k] = {'label': r['label'], 'status': r['status'], 'reason': r['reason'],
                   'stopped_at_s': r['stopped_at_s'], 'saturated': r['saturated_samples'],
                   'rms_first_half': r['det_rms_first_half'],
                   'rms_second_half': r['det_rms_second_half'], 'det_peak': r['det_peak'],
                   'piezo_peak': r['piezo_peak'], 'sim_s': r['sim_s'],
                   'linear_growth_per_s': (math.log(lp.spectral_radius) / ts
                                           if lp.spectral_radius >= 1 else 0.0)}
    A['stability'] = stab

    # ---- other readings (why 5x is not reached), non-collocation
    A['alternatives'] = alternatives_table()
    A['collocated'] = collocated_variant()
    A['verdicts'] = verdicts(A)
    return A

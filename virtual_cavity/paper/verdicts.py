"""The verdicts on the paper's claims P1-P7 as data: each with its named ``figures`` (taken from
the numbers of :func:`virtual_cavity.paper.results.analyse`), the verdict its rule
(:mod:`virtual_cavity.paper.rules`) gives on them, the rule, the assumptions it rests on, what
would change it, and the text of the report rendered from the figures (:func:`render`: no figure
is typed by hand).
"""
from __future__ import annotations

import math
import string
from collections.abc import Mapping

from virtual_cavity.paper import rules as RL
from virtual_cavity.paper.formatting import mean_sd
from virtual_cavity.paper.specs import FAST_FO_HZ, FAST_KC_HZ, PAPER_SUPPRESSION, START_S
from virtual_cavity.paper.stats import mean_interval, over_seeds, paired_difference

#: the claims, each part with its own verdict (the paper's statement)
CLAIMS = {
    'P1a': 'Filling: amplitude error negligible with PI and with ADRC',
    'P1b': 'Filling: ADRC settles faster than PI',
    'P1c': 'ADRC final phase error < 0.01 deg',
    'P2': 'The tuner loop barely affects the filling (only scenarios 1 and 2 shown)',
    'P3a': 'Best detuning results with PI in the tuner loop (scenarios 1, 2, 5); Fig. 4: ADRC-PI, '
           'PI-PI and ADRC-PI/AFF overlap',
    'P3b': 'The PI reduces the detuning about 5x in the time domain against open loop',
    'P3c': 'Tuner PI loop bandwidth about 350 Hz',
    'P4': 'AFF (scenario 5) cancels the 80 Hz line',
    'P5a': 'Tuner ADRC (observer 50 Hz) is limited',
    'P5b': '... by the 114 us delay: without the delay it does very well',
    'P6': 'One ADRC-tuner combination (scenario 4 in the text) is unstable',
    'P7': 'The non-collocated configuration still works with these controllers',
}


class _Figures(string.Formatter):
    """``str.format`` for figures: a dict over seeds as ``mean +- sd``, an interval as ``mean
    [lo, hi]``, NaN/None as ``n/a``, bools as yes/no; the format spec applies to each number."""

    def format_field(self, value, format_spec):
        if isinstance(value, Mapping) and 'lo' in value:
            return (f"{self.format_field(value['mean'], format_spec)} "
                    f"[{self.format_field(value['lo'], format_spec)}, "
                    f"{self.format_field(value['hi'], format_spec)}]")
        if isinstance(value, Mapping) and 'sd' in value:
            return mean_sd(value, lambda x: self.format_field(x, format_spec))
        if isinstance(value, bool):
            return 'yes' if value else 'no'
        if value is None or (isinstance(value, (float, str)) and str(value) in ('nan', 'None')):
            return 'n/a'
        if isinstance(value, float) and math.isnan(value):
            return 'n/a'
        if isinstance(value, str) and value in ('inf', '-inf'):
            return value
        return super().format_field(value, format_spec)


def render(text: str, figures: Mapping) -> str:
    """``text`` with its ``{name:spec}`` fields filled from ``figures``."""
    return _Figures().vformat(text, (), figures)


def verdict(claim: str, figures: dict, why: str, assumptions: str, would_change_it: str,
            fragile: tuple[tuple[str, float], ...] = ()) -> dict[str, object]:
    """One verdict: its figures, the verdict of its rule, the rule, the rendered text (``why``,
    ``would_change_it`` are templates over the figures), the assumptions.  ``fragile``: (an
    interval figure, a threshold of the rule) pairs; the text names every interval that contains
    its threshold (the verdict then rests on a difference inside its 95 % interval)."""
    text = render(why, figures) + fragile_note(figures, fragile)
    return {'verdict': RL.decide(claim, figures), 'rule': RL.RULES[claim].text,
            'assumptions': assumptions, 'figures': figures, 'why': text,
            'would_change_it': render(would_change_it, figures)}


def fragile_note(figures: Mapping, pairs) -> str:
    """'' or the sentence naming each interval figure of ``pairs`` whose 95 % interval contains
    its threshold."""
    inside = [f"{name} {render('{x:.3g}', {'x': figures[name]})} contains {thr:g}"
              for name, thr in pairs if RL.side(figures[name], thr) == 'inside']
    if not inside:
        return ''
    return (' The verdict rests on a comparison inside its 95 % interval: ' + '; '.join(inside)
            + '.')


def _fill(A, key, name):
    """A figure of a filling or start-up run; NaN when it was not run."""
    return A['fills'].get(key, {}).get(name, math.nan)


def _per(A, cfg, name='resp_rms'):
    """The per-seed values of a figure of configuration ``cfg``."""
    return A['rows'][cfg]['per_seed'][name]


def p1a_filling_amplitude(A) -> dict[str, object]:
    """P1a: the amplitude error after the step filling (ideal amplifier) and the real start-up."""
    f = {'step_amp_rms_pi': _fill(A, 'fill_s1', 'amp_rms_after_3ms'),
         'step_amp_rms_adrc': _fill(A, 'fill_s2', 'amp_rms_after_3ms'),
         'step_overshoot_pi_pct': 100 * _fill(A, 'fill_s1', 'amp_overshoot'),
         'step_overshoot_adrc_pct': 100 * _fill(A, 'fill_s2', 'amp_overshoot'),
         'start_amp_rms_pi': _fill(A, 'start_s1', 'amp_rms_last_half'),
         'start_amp_rms_adrc': _fill(A, 'start_s2', 'amp_rms_last_half'),
         'start_forward_peak_kw_pi': _fill(A, 'start_s1', 'forward_peak_w') / 1e3,
         'start_forward_peak_kw_adrc': _fill(A, 'start_s2', 'forward_peak_w') / 1e3,
         'start_s': START_S}
    return verdict(
        'P1a', f,
        'Step to 9 MV at t = 0 (10 ms), ideal amplifier: amplitude error RMS 3-10 ms '
        '{step_amp_rms_pi:.1e} (PI) / {step_amp_rms_adrc:.1e} (ADRC), overshoot '
        '{step_overshoot_pi_pct:.1f} % / {step_overshoot_adrc_pct:.1f} %. Real start-up (3.8 kW '
        'amplifier, drive limit, no pre-tune, piezo loop closed from t = 0, 0.1 s ramp): '
        'amplitude error RMS over the last half of {start_s:g} s {start_amp_rms_pi:.1e} (PI) / '
        '{start_amp_rms_adrc:.1e} (ADRC), peak forward power {start_forward_peak_kw_pi:.2f} / '
        '{start_forward_peak_kw_adrc:.2f} kW.',
        'the step set point with an ideal amplifier (the paper models no power limit); the '
        'project\'s start-up with the default amplifier as the real-machine reading; QL 2e7, '
        'm 368 (B0)',
        '"negligible" read as including the step\'s overshoot ({step_overshoot_pi_pct:.1f} % for '
        'the PI): not for the PI')


def p1b_filling_speed(A) -> dict[str, object]:
    """P1b: whether the ADRC fills faster than the PI, at the paper's gains and at matched
    crossover, in the step filling and the real start-up."""
    xo = A['tuning']['rf_adrc_matched']
    f = {}
    for tag, key in (('pi', 'fill_s1'), ('adrc', 'fill_s2'), ('adrc_xo', 'fill_s2_xo')):
        f[f'step_amp_settle_s_{tag}'] = _fill(A, key, 'amp_settle_1e-3_s')
        f[f'step_phase_settle_s_{tag}'] = _fill(A, key, 'phase_settle_1deg_s')
        f[f'step_forward_peak_mw_{tag}'] = _fill(A, key, 'forward_peak_w') / 1e6
    for tag, key in (('pi', 'start_s1'), ('adrc', 'start_s2'), ('adrc_xo', 'start_s2_xo')):
        f[f'start_amp_settle_s_{tag}'] = _fill(A, key, 'amp_settle_1e-3_s')
    f.update({'crossover_hz_pi': xo['pi_crossover_hz'],
              'crossover_hz_adrc': xo['paper_adrc_crossover_hz'],
              'kp_rad_s_adrc': xo['paper_kp_rad_s'], 'kp_rad_s_adrc_xo': xo['kp_rad_s']})
    f.update({k.replace('_s_', '_ms_'): v * 1e3 for k, v in list(f.items()) if '_settle_s_' in k})
    return verdict(
        'P1b', f,
        'Step, ideal amplifier: amplitude within 1e-3 after {step_amp_settle_ms_adrc:.2f} ms '
        '(ADRC, kp {kp_rad_s_adrc:.0f} rad/s, crossover {crossover_hz_adrc:.0f} Hz), '
        '{step_amp_settle_ms_adrc_xo:.2f} ms (ADRC at the PI\'s crossover, kp '
        '{kp_rad_s_adrc_xo:.0f} rad/s) and {step_amp_settle_ms_pi:.2f} ms (PI, crossover '
        '{crossover_hz_pi:.0f} Hz); phase within 1 deg after {step_phase_settle_ms_adrc:.2f} / '
        '{step_phase_settle_ms_adrc_xo:.2f} / {step_phase_settle_ms_pi:.2f} ms (n/a: not within '
        '10 ms). Peak forward power {step_forward_peak_mw_adrc:.2f} / '
        '{step_forward_peak_mw_adrc_xo:.2f} / {step_forward_peak_mw_pi:.2f} MW: the ADRC asks '
        'for less than the PI, not more. Real start-up: amplitude within 1e-3 after '
        '{start_amp_settle_ms_adrc:.1f} / {start_amp_settle_ms_adrc_xo:.1f} / '
        '{start_amp_settle_ms_pi:.1f} ms.',
        'an ideal amplifier for the step (MW of forward power for 1 ms); the paper\'s RF ADRC '
        'gain 2 pi x 1 kHz (assumed: the paper gives the observer only)',
        'the real start-up is paced by its 0.1 s ramp and the drive limit, so its settling '
        'compares the loops\' tracking of the ramp, not their speed at the step')


def p1c_final_phase(A) -> dict[str, object]:
    """P1c: the ADRC's final phase error: at the end of the filling, of the real start-up, and
    on the CW flat top."""
    rows = A['rows']
    f = {'step_final_phase_adrc_deg': _fill(A, 'fill_s2', 'phase_rms_last_2ms_deg'),
         'step_final_phase_pi_deg': _fill(A, 'fill_s1', 'phase_rms_last_2ms_deg'),
         'start_final_phase_adrc_deg': _fill(A, 'start_s2', 'phase_rms_last_half_deg'),
         'cw_phase_rms_adrc_deg': rows['s2']['phase_rms'],
         'cw_phase_ci_adrc_deg': mean_interval(_per(A, 's2', 'phase_rms')), 'cw_phase_rms_pi_deg':
         rows['s1']['phase_rms'], 'window_start_s': rows['s2']['window'][0],
         'det_min_hz': _fill(A, 'fill_s2', 'det_min_hz'), 'seeds': rows['s2']['seeds']}
    return verdict(
        'P1c', f,
        'ADRC phase error at the end of the 10 ms step filling (RMS of its last 2 ms) '
        '{step_final_phase_adrc_deg:.3f} deg (PI {step_final_phase_pi_deg:.3f} deg): the step '
        'rings the modes through the Lorentz force (detuning +600 -> {det_min_hz:.0f} Hz). End of '
        'the real start-up: {start_final_phase_adrc_deg:.4f} deg. CW flat top (t >= '
        '{window_start_s:g} s, {seeds} seeds): ADRC {cw_phase_rms_adrc_deg:.4f} deg, PI '
        '{cw_phase_rms_pi_deg:.4f} deg.',
        '"final" read as the end of the paper\'s filling; the other readings (the end of a '
        'ramped start-up, the CW flat top) shown beside it; the microphonics reading (1.7 Hz RMS '
        'into modes 1-4, a 2 Hz line) and the measurement chain',
        'a filling long enough for the modes to decay (the flat-top reading: '
        '{cw_phase_rms_adrc_deg:.4f} deg)', fragile=(('cw_phase_ci_adrc_deg', RL.PHASE_LIMIT_DEG),))


def p2_tuner_and_filling(A) -> dict[str, object]:
    """P2: how much closing the tuner loop changes the filling, under both pre-tune readings."""
    dif = A['fill_diffs']

    def pct(*names):
        return 100 * max(dif[n]['phase_rel_diff'] for n in names)
    f = {'pretune_tuner_pi_pct': pct('RF PI: tuner PI vs open', 'RF ADRC: tuner PI vs open'),
         'pretune_tuner_adrc_pct': pct('RF PI: tuner ADRC vs open',
                                       'RF ADRC: tuner ADRC vs open'),
         'zero_tuner_pi_pct': pct('no pre-tune, RF PI: tuner PI vs open',
                                  'no pre-tune, RF ADRC: tuner PI vs open'),
         'zero_tuner_adrc_pct': pct('no pre-tune, RF ADRC: tuner ADRC vs open'),
         'piezo_peak_v': _fill(A, 'fill_s1', 'piezo_peak_v'),
         'det_min_hz': _fill(A, 'fill_s1', 'det_min_hz'),
         'det_min_open_hz': _fill(A, 'fill_ol_pi', 'det_min_hz')}
    return verdict(
        'P2', f,
        'Filling traces with the tuner loop closed from t = 0 against open (same RF controller), '
        'as a share of the phase-error RMS: with the +600 Hz motor pre-tune, PI tuner '
        '{pretune_tuner_pi_pct:.0f} %, ADRC tuner {pretune_tuner_adrc_pct:.0f} % (the PI sees the '
        '+600 Hz at zero field and drives the piezo to {piezo_peak_v:.0f} V: detuning min '
        '{det_min_hz:.0f} Hz against {det_min_open_hz:.0f} Hz open); without the pre-tune, PI '
        'tuner {zero_tuner_pi_pct:.0f} %, ADRC tuner {zero_tuner_adrc_pct:.0f} % (figure: '
        'filling.png).',
        'the +600 Hz motor pre-tune at zero field (for 9 MV) or none; the tuner loop closed from '
        't = 0 (closed at flat top, as the scenarios do, it cannot affect the filling at all)',
        'the tuner loop closed only after the filling: no effect by construction')


def p3a_best_detuning(A) -> dict[str, object]:
    """P3a: whether the PI-tuner scenarios (1, 2, 5) give the lowest response and overlap, with
    and without the 80 Hz line, against the paper's and the tuned ADRC."""
    rows = A['rows']
    pi_set = [max(v) for v in zip(_per(A, 's1'), _per(A, 's2'), _per(A, 's5'))]
    adrc_set = [min(v) for v in zip(_per(A, 's3'), _per(A, 's4'))]
    means = {k: rows[k]['resp_rms']['mean'] for k in ('s1', 's2', 's5')}
    nl = {k: rows[f'{k}_noline']['resp_rms']['mean'] for k in ('s1', 's2', 's5')}
    f = {f'{k}_hz': rows[k]['resp_rms'] for k in ('s1', 's2', 's3', 's4', 's5', 's3_best')}
    f.update({f'{k}_noline_hz': rows[f'{k}_noline']['resp_rms'] for k in ('s1', 's2', 's5')})
    f.update({'gap_adrc_minus_pi_hz': paired_difference(adrc_set, pi_set),
              'gap_tuned_minus_pi_hz': paired_difference(_per(A, 's3_best'), pi_set),
              'spread_pct': 100 * (max(means.values()) - min(means.values())) / means['s2'],
              'noline_spread_pct': 100 * (max(nl.values()) - min(nl.values())) / nl['s2'],
              's5_below_s2_pct': 100 * (1 - means['s5'] / means['s2']),
              'line_s2_hz': rows['s2']['resp_line'], 'seeds': rows['s2']['seeds'],
              'tuned': rows['s3_best']['label']})
    return verdict(
        'P3a', f,
        'RMS of the response to the disturbances (run minus its twin, {seeds} seeds, mean +- sd): '
        'scenario 1 {s1_hz:.3f}, 2 {s2_hz:.3f}, 3 {s3_hz:.3f}, 4 {s4_hz:.3f}, 5 {s5_hz:.3f} Hz; '
        '{tuned}: {s3_best_hz:.3f} Hz. Paired gap min(3, 4) - max(1, 2, 5): '
        '{gap_adrc_minus_pi_hz:.3f} Hz (95 % CI); tuned ADRC - max(1, 2, 5): '
        '{gap_tuned_minus_pi_hz:.3f} Hz. Spread of 1, 2, 5: {spread_pct:.1f} % (scenario 5 '
        '{s5_below_s2_pct:.0f} % below 2: the AFF removes the 80 Hz line, {line_s2_hz:.2f} Hz '
        'under the PI alone); without the line 1, 2, 5: {s1_noline_hz:.3f} / {s2_noline_hz:.3f} / '
        '{s5_noline_hz:.3f} Hz, spread {noline_spread_pct:.1f} %.',
        'the 80 Hz line\'s amplitude (2 Hz, not given by the paper); the microphonics '
        'distribution (equal force on modes 1-4); the tuner ADRC\'s kc (not given: 2 pi 50 Hz)',
        'a line amplitude well below the random part (the no-line runs: spread '
        '{noline_spread_pct:.1f} %); a tuned ADRC below the PI set (gap {gap_tuned_minus_pi_hz:.3f} '
        'Hz)')


def p3b_suppression(A) -> dict[str, object]:
    """P3b: the PI tuner's suppression of the disturbances against open loop (the paper: 5x),
    with the other readings of the linear model."""
    lo, hi = RL.SUPPRESSION_BAND_X
    per = A['suppression_per_seed']['s1']
    alts = [r for r in A['alternatives'] if r['stable'] and not r['weights'].endswith('(the model)')]
    inside = [r for r in alts if lo <= r['suppression_total'] <= hi]
    best = max(alts, key=lambda r: r['suppression_total'])
    f = {'suppression_x': A['suppression']['s1'], 'suppression_ci_x': mean_interval(per),
         'noline_suppression_x': A['suppression']['s1_noline'],
         'pred_stationary_x': A['pred_suppression_s1']['stationary'],
         'pred_window_x': A['pred_suppression_s1']['window'],
         'alt_in_band': len(inside),
         'alt_in_band_readings': '; '.join(f"{r['weights']}, k = {r['k']:g} Hz/V: "
                                           f"{r['suppression_total']:.2f}x" for r in inside) or 'none',
         'alt_best_x': best['suppression_total'],
         'alt_best_reading': f"{best['weights']}, k = {best['k']:g} Hz/V",
         'band_lo_x': lo, 'band_hi_x': hi, 'paper_x': PAPER_SUPPRESSION,
         'seeds': len(per)}
    return verdict(
        'P3b', f,
        'Suppression = RMS of the open loop\'s response / the closed loop\'s, same seed, {seeds} '
        'seeds: {suppression_x:.2f}x (mean 95 % CI {suppression_ci_x:.2f}); linear model '
        '{pred_stationary_x:.2f}x stationary. Without the 80 Hz line (open loop without it too): '
        '{noline_suppression_x:.2f}x. Other readings (linear, stationary) within '
        '{band_lo_x:g}-{band_hi_x:g}x: {alt_in_band_readings}; the highest: {alt_best_x:.2f}x '
        '({alt_best_reading}).',
        'the microphonics drive modes 1-4 with equal force (the paper does not say where); the '
        'piezo static gain k = 4 Hz/V (calibrated to 350 Hz); the 2 Hz line',
        'a reading of the open points within the band: {alt_in_band_readings}',
        fragile=(('suppression_ci_x', lo), ('suppression_ci_x', hi)))


def p3c_bandwidth(A) -> dict[str, object]:
    """P3c: the 350 Hz tuner PI bandwidth, used to calibrate the piezo gain."""
    bw = A['tuner_pi']
    C = A['sens']['curves']
    f = {'design_crossover_hz': bw['design_crossover_hz'],
         'broadband_measured_hz': C['pi']['broadband_minus3db_measured_hz'],
         'broadband_linear_hz': C['pi']['broadband_minus3db_linear_hz'],
         'first_minus3db_hz': bw['bandwidths']['s_minus3db_hz']}
    return verdict(
        'P3c', f,
        'The piezo static gain k is calibrated so that the relative-order-one design loop '
        'crosses over at 350 Hz (k = 4 Hz/V gives {design_crossover_hz:.1f} Hz). Measured '
        '(injection) broadband -3 dB frequency of |S|: {broadband_measured_hz:.0f} Hz, linear '
        '{broadband_linear_hz:.0f} Hz; the unsmoothed |S| first reaches -3 dB at '
        '{first_minus3db_hz:.1f} Hz (mode 3 anti-resonance).',
        '"bandwidth" read as the design loop\'s crossover',
        'another definition of bandwidth (the first -3 dB rise of |S|: {first_minus3db_hz:.0f} '
        'Hz) would fix another k')


def p4_aff_line(A) -> dict[str, object]:
    """P4: how much the AFF (scenario 5) lowers the 80 Hz line against the PI alone."""
    rows = A['rows']
    red = [20 * math.log10(a / b) if b > 0 else math.inf
           for a, b in zip(_per(A, 's2', 'resp_line'), _per(A, 's5', 'resp_line'))]
    f = {'line_reduction_db': over_seeds(red), 'line_reduction_ci_db': mean_interval(red),
         'line_s2_hz': rows['s2']['resp_line'], 'line_s5_hz': rows['s5']['resp_line'],
         'line_open_hz': rows['ol_adrc']['resp_line'], 'seeds': len(red)}
    return verdict(
        'P4', f,
        '80 Hz line of the response (lock-in over whole periods of the window, {seeds} seeds): '
        'scenario 2 (PI alone) {line_s2_hz:.3f} Hz, scenario 5 (PI + AFF) {line_s5_hz:.4f} Hz, '
        'open loop {line_open_hz:.2f} Hz: {line_reduction_db:.1f} dB lower (mean 95 % CI '
        '{line_reduction_ci_db:.1f} dB).',
        'a stationary line of known frequency (80 Hz) added to the detuning; the AFF\'s path '
        'phase from the plant model',
        'a drifting line frequency or a wrong path phase (not tested here)',
        fragile=(('line_reduction_ci_db', RL.LINE_DB[0]), ('line_reduction_ci_db', RL.LINE_DB[1])))


def p5a_tuner_adrc_limited(A) -> dict[str, object]:
    """P5a: whether the tuner ADRC with the paper's 50 Hz observer is poor against the PI."""
    rows = A['rows']
    s2, s3 = _per(A, 's2'), _per(A, 's3')
    f = {'s3_hz': rows['s3']['resp_rms'], 's2_hz': rows['s2']['resp_rms'],
         'ratio_x': over_seeds([a / b for a, b in zip(s3, s2)]),
         'excess_over_limit_hz': paired_difference(s3, [RL.LIMITED_X * b for b in s2]),
         'suppression_s3_x': A['suppression']['s3'],
         'tuned_hz': rows['s3_best']['resp_rms'], 'tuned': rows['s3_best']['label'],
         'tuned_vs_pi': paired_difference(_per(A, 's3_best'), s2), 'limit_x': RL.LIMITED_X}
    return verdict(
        'P5a', f,
        'With the paper\'s 50 Hz observer (kc 2 pi 50 Hz) the tuner ADRC\'s response is '
        '{s3_hz:.3f} Hz against {s2_hz:.3f} Hz for the PI (scenario 2): {ratio_x:.2f}x, paired '
        'excess over {limit_x:g}x {excess_over_limit_hz:.3f} Hz (95 % CI); suppression '
        '{suppression_s3_x:.2f}x. Tuned by the rule ({tuned}): {tuned_hz:.3f} Hz, minus the PI '
        '{tuned_vs_pi:.3f} Hz.',
        'kc = 2 pi 50 Hz (not given by the paper); b0 from the plant (the paper\'s B0 read as 1/b)',
        'the tuned ADRC ({tuned}): {tuned_vs_pi:.3f} Hz from the PI')


def p5b_delay_limits_adrc(A) -> dict[str, object]:
    """P5b: whether the 114 us delay is what limits the tuner ADRC (runs without it)."""
    rows = A['rows']
    s2 = _per(A, 's2')

    def gain(a, b):
        return [100 * (x - y) / x for x, y in zip(_per(A, a), _per(A, b))]

    def vs_pi(a):
        return [100 * (x / y - 1) for x, y in zip(_per(A, a), s2)]
    tun = A['tuning']
    f = {'s3_hz': rows['s3']['resp_rms'], 's3_nd_hz': rows['s3_nd']['resp_rms'],
         's3_best_hz': rows['s3_best']['resp_rms'], 's3_best_nd_hz': rows['s3_best_nd']['resp_rms'],
         'gain_paper_pct': over_seeds(gain('s3', 's3_nd')),
         'gain_tuned_pct': over_seeds(gain('s3_best', 's3_best_nd')),
         'nd_vs_pi_paper_pct': over_seeds(vs_pi('s3_nd')),
         'nd_vs_pi_tuned_pct': over_seeds(vs_pi('s3_best_nd')),
         'gain_paper_ci_pct': mean_interval(gain('s3', 's3_nd')),
         'gain_tuned_ci_pct': mean_interval(gain('s3_best', 's3_best_nd')),
         'nd_vs_pi_paper_ci_pct': mean_interval(vs_pi('s3_nd')),
         'nd_vs_pi_tuned_ci_pct': mean_interval(vs_pi('s3_best_nd')),
         'tuned': rows['s3_best']['label'], 'tuned_nd': rows['s3_best_nd']['label'],
         'tuned_rms_delay_hz': tun['adrc_delay']['best_row']['rms_hz'],
         'tuned_rms_no_delay_hz': tun['adrc_no_delay']['best_row']['rms_hz'],
         'threshold_pct': RL.DELAY_GAIN_PCT}
    return verdict(
        'P5b', f,
        'Removing the delay: paper\'s ADRC {s3_hz:.3f} -> {s3_nd_hz:.3f} Hz (gain '
        '{gain_paper_pct:.1f} %, then {nd_vs_pi_paper_pct:.0f} % from the PI); tuned ADRC '
        '{s3_best_hz:.3f} -> {s3_best_nd_hz:.3f} Hz (gain {gain_tuned_pct:.1f} %, then '
        '{nd_vs_pi_tuned_pct:.1f} % from the PI; {tuned}; {tuned_nd}). Linear optimum of the rule: '
        '{tuned_rms_delay_hz:.3f} Hz with the delay, {tuned_rms_no_delay_hz:.3f} Hz without.',
        'the non-collocated mode couplings (signs -, +, -, + of the paper, the 16 unlisted modes '
        'at +-0.01 Hz/V); kc; the 11.4-sample delay exact',
        'a collocated piezo or a plant without the mode-3 anti-resonance; the tuned ADRC gains '
        '{gain_tuned_ci_pct:.1f} % (95 % interval) against the rule\'s {threshold_pct:g} %',
        fragile=(('gain_paper_ci_pct', RL.DELAY_GAIN_PCT), ('gain_tuned_ci_pct', RL.DELAY_GAIN_PCT),
                 ('nd_vs_pi_paper_ci_pct', RL.NEAR_PI_PCT),
                 ('nd_vs_pi_tuned_ci_pct', RL.NEAR_PI_PCT)))


def _stab(st, key, name):
    return st.get(key, {}).get(name, math.nan)


def p6_unstable_combination(A) -> dict[str, object]:
    """P6: whether an ADRC-tuner combination is unstable with the paper's parameters, on the
    measured detuning, with the raised-gain runs closed at t = 0 and at flat top beside the
    control runs."""
    rows, st = A['rows'], A['stability']
    f = {'s3_spectral_radius': rows['s3']['linear']['spectral_radius'],
         's4_spectral_radius': rows['s4']['linear']['spectral_radius'],
         's3_all_completed': all(s == 'completed' for s in rows['s3']['statuses']),
         's4_all_completed': all(s == 'completed' for s in rows['s4']['statuses']),
         's3_status': rows['s3']['status'], 's4_status': rows['s4']['status'],
         's3_hz': rows['s3']['resp_rms'], 's4_hz': rows['s4']['resp_rms'],
         'rf_interaction_hz': paired_difference(_per(A, 's3'), _per(A, 's4')),
         'fo_hz': FAST_FO_HZ, 'kc_hz': FAST_KC_HZ}
    for key in ('fast_s4_t0', 'fast_s4_late', 'fast_s3_t0', 'fast_s3_late', 'ctrl_s4_t0',
                'ctrl_s4_late', 'ctrl_s3_t0', 'ctrl_s3_late', 'fast_s4_wide_t0',
                'fast_s4_wide_late', 'fast_s4_wide_nd_late'):
        for name in ('status', 'stopped_at_s', 'growth_per_s', 'linear_growth_per_s', 'sim_s'):
            f[f'{key}_{name}'] = _stab(st, key, name)
    return verdict(
        'P6', f,
        'With the paper\'s parameters on the measured detuning: spectral radius '
        '{s3_spectral_radius:.7f} (scenario 3) / {s4_spectral_radius:.7f} (4); runs {s3_status} / '
        '{s4_status}, responses {s3_hz:.3f} / {s4_hz:.3f} Hz (RF ADRC minus RF PI, paired: '
        '{rf_interaction_hz:.4f} Hz: all the RF controller changes in the tuner loop through the '
        'estimate and the Lorentz force). Raised '
        'gains (observer {fo_hz:g} Hz, kc 2 pi {kc_hz:g} Hz, linear growth '
        '{fast_s4_late_linear_growth_per_s:.0f} /s): RF PI closed at t = 0 {fast_s4_t0_status} '
        'at {fast_s4_t0_stopped_at_s:.3f} s, closed at flat top {fast_s4_late_status} at '
        '{fast_s4_late_stopped_at_s:.3f} s; RF ADRC {fast_s3_t0_status} at '
        '{fast_s3_t0_stopped_at_s:.3f} s / {fast_s3_late_status} at {fast_s3_late_stopped_at_s:.3f} '
        's; the control runs with the paper\'s gains: {ctrl_s4_t0_status} / '
        '{ctrl_s4_late_status} (RF PI), {ctrl_s3_t0_status} / {ctrl_s3_late_status} (RF ADRC) '
        'over {ctrl_s4_late_sim_s:.2f} s. Without piezo limits: {fast_s4_wide_t0_status} at '
        '{fast_s4_wide_t0_stopped_at_s:.3f} s / {fast_s4_wide_late_status} at '
        '{fast_s4_wide_late_stopped_at_s:.3f} s; without the delay (linear growth '
        '{fast_s4_wide_nd_late_linear_growth_per_s:.1f} /s, measured '
        '{fast_s4_wide_nd_late_growth_per_s:.1f} /s): {fast_s4_wide_nd_late_status} at '
        '{fast_s4_wide_nd_late_stopped_at_s:.3f} s.',
        'kc = 2 pi 50 Hz for the tuner ADRC (the paper gives the observer only); the paper\'s '
        '"scenario 4" read as the PI/ADRC combination of its list',
        'another kc: the linear scan (Tuner ADRC) shows which (observer, kc) are unstable')


def p7_non_collocated(A) -> dict[str, object]:
    """P7: whether the controllers still work with the non-collocated piezo (the PI and the
    tuned ADRC), and the price in margins."""
    rows = A['rows']
    keys = ('s1', 's2', 's3', 's4', 's5')
    col = A['collocated']
    mod, clo = col['model (signed couplings)'], col['collocated (|KP|, all positive)']
    f = {'all_stable': all(all(s == 'completed' for s in rows[k]['statuses'])
                           and rows[k]['linear']['stable'] for k in keys),
         'suppression_pi_x': A['suppression']['s1'],
         'suppression_adrc_paper_x': A['suppression']['s3'],
         'suppression_adrc_tuned_x': A['suppression']['s3_best'],
         'suppression_pi_ci_x': mean_interval(A['suppression_per_seed']['s1']),
         'suppression_adrc_tuned_ci_x': mean_interval(A['suppression_per_seed']['s3_best']),
         'gain_margin_db': mod['gain_margin_db'], 'max_s_db': mod['max_sensitivity_db'],
         'max_s_hz': mod['max_sensitivity_hz'], 'col_gain_margin_db': clo['gain_margin_db'],
         'col_max_s_db': clo['max_sensitivity_db'], 'rms_hz': mod['random_rms_hz'],
         'col_rms_hz': clo['random_rms_hz']}
    return verdict(
        'P7', f,
        'The model is non-collocated by construction (the piezo couples with signs -, +, -, + and '
        'mostly through its quasi-static path). All five scenarios stable on every seed: '
        '{all_stable}; suppression PI {suppression_pi_x:.2f}x, ADRC at the paper\'s tuning '
        '{suppression_adrc_paper_x:.2f}x, tuned ADRC {suppression_adrc_tuned_x:.2f}x. The price '
        'of non-collocation in the PI loop: gain margin {gain_margin_db:.1f} dB, |S| peak '
        '{max_s_db:.1f} dB at {max_s_hz:.1f} Hz, against {col_gain_margin_db:.1f} dB and '
        '{col_max_s_db:.1f} dB with all couplings positive (stationary random RMS '
        '{rms_hz:.3f} vs {col_rms_hz:.3f} Hz).',
        'the sign pattern of the modal piezo couplings (paper) and of the 16 unlisted modes '
        '(assumed alternating); equal-force microphonics',
        'a tuned ADRC suppressing 2x or more (now {suppression_adrc_tuned_x:.2f}x): "reproduced"',
        fragile=(('suppression_pi_ci_x', RL.WORKS_X), ('suppression_adrc_tuned_ci_x', RL.WORKS_X)))


def verdicts(A) -> dict[str, dict[str, object]]:
    """The verdict on every claim of :data:`CLAIMS`, one function a claim.

    Parameters
    ----------
    A : dict
        The numbers of :func:`virtual_cavity.paper.results.analyse` (``rows``, ``fills``,
        ``suppression``, ``sens``, ``stability``, ``tuning``, ...).

    Returns
    -------
    dict
        ``{claim: verdict}`` in the order of :data:`CLAIMS`; each verdict as :func:`verdict`
        makes it.
    """
    return {'P1a': p1a_filling_amplitude(A), 'P1b': p1b_filling_speed(A),
            'P1c': p1c_final_phase(A), 'P2': p2_tuner_and_filling(A),
            'P3a': p3a_best_detuning(A), 'P3b': p3b_suppression(A), 'P3c': p3c_bandwidth(A),
            'P4': p4_aff_line(A), 'P5a': p5a_tuner_adrc_limited(A),
            'P5b': p5b_delay_limits_adrc(A), 'P6': p6_unstable_combination(A),
            'P7': p7_non_collocated(A)}



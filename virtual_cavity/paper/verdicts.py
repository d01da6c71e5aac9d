"""The verdicts on the paper's claims P1-P7: each with what was measured, the rule applied,
the assumptions it rests on and what would change it (:func:`verdicts`, from the numbers of
:func:`virtual_cavity.paper.results.analyse`).
"""
from __future__ import annotations

import math

from virtual_cavity.paper.formatting import db, fmt
from virtual_cavity.paper.specs import FAST_FO_HZ, FAST_KC_HZ, PAPER_SUPPRESSION


def _v(verdict: str, why: str, rule: str, assumptions: str, changes: str) -> dict[str, str]:
    """One verdict: what was measured, the rule applied, the assumptions it rests on and what
    would change it."""
    return {'verdict': verdict, 'why': why, 'rule': rule, 'assumptions': assumptions,
            'changes': changes}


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


def _ms(x_s, none: str = 'not in 10 ms') -> str:
    """A time [s] in ms with two decimals; ``none`` for NaN."""
    return fmt(x_s * 1e3, '{:.2f}', none)


def _real_amplifier(fills) -> dict[int, dict | None]:
    """The fillings of scenarios 1 and 2 with the default plant's 3.8 kW amplifier, by scenario
    (None when they were not run)."""
    return {n: fills.get(f'fill_amp_s{n}') for n in (1, 2)}


def _real_amplifier_text(fills) -> str:
    """What the fillings with the 3.8 kW amplifier and with the matched drive limit reach (''
    when they were not run)."""
    f1, f2 = fills['fill_s1'], fills['fill_s2']
    real = _real_amplifier(fills)
    reall = {n: fills.get(f'fill_amplim_s{n}') for n in (1, 2)}
    if real[1] is None:
        return ''
    return (f" With the default plant's 3.8 kW amplifier (the ideal one asks "
            f"{f1['forward_peak_w'] / 1e6:.2f} MW (PI) / {f2['forward_peak_w'] / 1e6:.2f} MW "
            f"(ADRC) for this step, against 1.14 kW in CW) neither fills: after 10 ms "
            f"|V| = {real[1]['v_final_mv']:.2f} MV (PI) / {real[2]['v_final_mv']:.2f} MV (ADRC), "
            f"with the matched drive limit {reall[1]['v_final_mv']:.2f} / "
            f"{reall[2]['v_final_mv']:.2f} MV: the +600 Hz pre-tuned cavity stays on the lower "
            f"branch of its Lorentz-detuned resonance (docs/model.md \"RF amplifier\").")


def _detuning_responses(rows) -> dict[str, float]:
    """RMS of the microphonics response [Hz] of scenarios 1-5 (keys 's1' .. 's5')."""
    return {k: rows[k]['resp_rms'] for k in ('s1', 's2', 's3', 's4', 's5')}


def p1a_filling_amplitude(A) -> dict[str, str]:
    """P1a: the amplitude error of the 10 ms step filling (PI and ADRC), with the ideal and the
    3.8 kW amplifier."""
    fills = A['fills']
    f1, f2 = fills['fill_s1'], fills['fill_s2']
    real = _real_amplifier(fills)
    amp_small = f1['amp_rms_after_3ms'] < 1e-3 and f2['amp_rms_after_3ms'] < 1e-3
    real_fills = real[1] is not None and min(real[1]['v_final_mv'], real[2]['v_final_mv']) > 8.91
    return _v(
        ('depends on assumptions' if amp_small and real[1] is not None and not real_fills else
         'reproduced' if amp_small else 'not'),
        f"Step to 9 MV at t = 0 (10 ms), ideal amplifier: RMS amplitude error 3-10 ms "
        f"{f2['amp_rms_after_3ms']:.1e} (ADRC) / {f1['amp_rms_after_3ms']:.1e} (PI); the PI "
        f"overshoots {100 * f1['amp_overshoot']:.1f} % on the way (ADRC "
        f"{100 * f2['amp_overshoot']:.1f} %)." + _real_amplifier_text(fills),
        'reproduced when the RMS amplitude error from 3 to 10 ms is below 1e-3 for both; '
        '"depends on assumptions" when that holds only with the ideal amplifier',
        'an ideal amplifier (no power limit: the paper models none); the step set point; QL 2e7 '
        'and m 368 (B0)',
        'a real amplifier (3.8 kW): not reproduced, the field does not reach 9 MV; "negligible" '
        'read as including the overshoot: not for the PI (12.8 %)')


def p1b_filling_speed(A) -> dict[str, str]:
    """P1b: whether the ADRC fills faster than the PI (amplitude within 1e-3, phase within
    1 deg), and the forward power it takes."""
    fills = A['fills']
    f1, f2 = fills['fill_s1'], fills['fill_s2']
    real = _real_amplifier(fills)
    adrc_faster_amp = f2['amp_settle_1e-3_s'] < f1['amp_settle_1e-3_s'] or (
        math.isnan(f1['amp_settle_1e-3_s']) and not math.isnan(f2['amp_settle_1e-3_s']))
    p1, p2 = f1['phase_settle_1deg_s'], f2['phase_settle_1deg_s']
    adrc_faster_ph = (not math.isnan(p2)) and (math.isnan(p1) or p2 < p1)
    faster = adrc_faster_amp and adrc_faster_ph
    return _v(
        ('depends on assumptions' if faster and real[1] is not None else
         'reproduced' if faster else 'not'),
        f"ideal amplifier: amplitude within 1e-3 after {_ms(f2['amp_settle_1e-3_s'])} ms (ADRC) vs "
        f"{_ms(f1['amp_settle_1e-3_s'])} ms (PI); phase within 1 deg after "
        f"{_ms(f2['phase_settle_1deg_s'])} ms (ADRC) vs "
        f"{_ms(f1['phase_settle_1deg_s'], 'more than 10')} ms (PI). The ADRC is faster because it "
        f"asks for more power at once: peak forward power {f2['forward_peak_w'] / 1e6:.2f} MW "
        f"against the PI's {f1['forward_peak_w'] / 1e6:.2f} MW, both unavailable from a CW "
        f"amplifier." + ('' if real[1] is None else
                         f" With 3.8 kW, amplitude within 1e-3: ADRC "
                         f"{_ms(real[2]['amp_settle_1e-3_s'], 'not in 10 ms')}, PI "
                         f"{_ms(real[1]['amp_settle_1e-3_s'], 'not in 10 ms')} (ms): neither is "
                         f"faster, the amplifier sets the pace."),
        'reproduced when the ADRC reaches 1e-3 in amplitude and 1 deg in phase before the PI; '
        '"depends on assumptions" when that holds only with the ideal amplifier',
        'an ideal amplifier (MW of forward power for 1 ms); the step set point',
        'any power limit of a real amplifier: the speed is then set by the amplifier, not the '
        'controller; a ramped set point (the CW start-up of the scenarios)')


def p1c_final_phase(A) -> dict[str, str]:
    """P1c: the ADRC's final phase error on the 1 s scenario run, beside the filling's."""
    rows, fills = A['rows'], A['fills']
    f1, f2 = fills['fill_s1'], fills['fill_s2']
    ph_adrc, ph_pi = rows['s2']['phase_rms'], rows['s1']['phase_rms']
    adrc_final = ph_adrc < 0.01
    return _v(
        'reproduced' if adrc_final else 'not',
        f"measured on the 1 s scenario runs (0.1 s ramp, RMS over t >= "
        f"{rows['s2']['window'][0]:g} s with microphonics), not on the filling: ADRC "
        f"{ph_adrc:.4f} deg ({'<' if adrc_final else '>='} 0.01), PI {ph_pi:.4f} deg. In the "
        f"10 ms step filling neither is within 0.1 deg at 10 ms (RMS of the last 2 ms: ADRC "
        f"{f2['phase_rms_last_2ms_deg']:.2f} deg, PI {f1['phase_rms_last_2ms_deg']:.2f} deg): the "
        f"step rings the modes through the Lorentz force (detuning +600 -> "
        f"{f2['det_min_hz']:.0f} Hz within 1 ms)",
        'reproduced when the ADRC\'s phase-error RMS over the metrics window of scenario 2 is '
        'below 0.01 deg',
        '"final" read as the CW flat top after a ramped start-up (the paper\'s filling figure is '
        'not in our text); the microphonics reading (1.7 Hz RMS into modes 1-4, a 2 Hz line)',
        'reading "final" as the end of the 10 ms step filling: not reproduced (about 1 deg)')


def p2_tuner_and_filling(A) -> dict[str, str]:
    """P2: how much closing the tuner loop changes the filling, under both pre-tune readings."""
    fills = A['fills']
    f1 = fills['fill_s1']
    dif = A['fill_diffs']
    d_adrc = max(dif['RF PI: tuner ADRC vs open']['phase_rel_diff'],
                 dif['RF ADRC: tuner ADRC vs open']['phase_rel_diff'])
    d_pi = max(dif['RF PI: tuner PI vs open']['phase_rel_diff'],
               dif['RF ADRC: tuner PI vs open']['phase_rel_diff'])
    a_pi = max(dif['RF PI: tuner PI vs open']['amp_max_diff'],
               dif['RF ADRC: tuner PI vs open']['amp_max_diff'])
    small = lambda rel: rel < 0.2  # noqa: E731
    alt = [dif[k]['phase_rel_diff'] for k in dif if k.startswith('no pre-tune')]
    alt_txt = ('' if not alt else
               f" The other pre-tune reading, the motor tuner setting the resonance at zero field: "
               f"the PI tuner changes the phase trace by {100 * max(alt):.0f} % of its RMS "
               f"({'small' if small(max(alt)) else 'not small'}: it now follows the Lorentz "
               f"detuning of the step, 0 -> -600 Hz). So with the PI tuner the claim holds only if "
               f"the tuner loop is closed after the filling (as in the scenarios, where it cannot "
               f"affect it); with the ADRC tuner it holds.")
    both = small(d_pi) and small(d_adrc) and all(small(x) for x in alt)
    return _v(
        'reproduced' if both else 'depends on assumptions',
        f"filling traces with the tuner loop closed from t = 0 vs open (same RF controller), the "
        f"motor pre-tune for 9 MV (+600 Hz at zero field): ADRC tuner {100 * d_adrc:.0f} % of the "
        f"phase-error RMS; PI tuner {100 * d_pi:.0f} % (amplitude up to {a_pi:.1e}): at zero field "
        f"it sees the +600 Hz, drives the piezo to its {fills['fill_s1']['piezo_peak_v']:.0f} V "
        f"limit and its quasi-static path moves the detuning (min {f1['det_min_hz']:.0f} Hz vs "
        f"{fills['fill_ol_pi']['det_min_hz']:.0f} Hz open)." + alt_txt + " (figure: filling.png)",
        'reproduced when closing the tuner loop changes the phase-error trace by < 20 % of its '
        'RMS for both tuner controllers under every reading; "depends on assumptions" when it '
        'holds under some readings of the open points (when the loop closes, the pre-tune) only',
        'two assumptions the paper does not state: the +600 Hz motor pre-tune at zero field (for '
        '9 MV) and a tuner loop closed from t = 0 during the filling',
        'no pre-tune (see the other reading), or the tuner loop closed only at flat top (as the '
        'scenarios do: then it cannot affect the filling at all)')


def p3a_best_detuning(A) -> dict[str, str]:
    """P3a: whether the PI-tuner scenarios (1, 2, 5) give the lowest microphonics response and
    overlap, with and without the 80 Hz line."""
    rows = A['rows']
    det = _detuning_responses(rows)
    best_pi = max(det['s1'], det['s2'], det['s5']) < min(det['s3'], det['s4'])
    spread = (max(det['s1'], det['s2'], det['s5']) - min(det['s1'], det['s2'], det['s5'])) / det['s2']
    nl = {k: rows[f'{k}_noline']['resp_rms'] for k in ('s1', 's2', 's5') if f'{k}_noline' in rows}
    nl_spread = ((max(nl.values()) - min(nl.values())) / nl['s2']) if len(nl) == 3 else math.nan
    line2 = rows['s2']['resp_line']
    return _v(
        ('reproduced' if best_pi and spread < 0.1 else
         'depends on assumptions' if best_pi else 'not'),
        'RMS of the response to the microphonics (run minus its microphonics-free twin, t >= '
        f"{rows['s1']['window'][0]:g} s): " + ', '.join(f'scenario {k[1]} {v:.3f} Hz'
                                                      for k, v in det.items())
        + ('; PI tuner (1, 2, 5) lowest' if best_pi else '')
        + f". They do not overlap: scenario 5 is {100 * (1 - det['s5'] / det['s2']):.0f} % below "
          f"scenario 2, because the AFF removes the 80 Hz line, whose assumed 2 Hz amplitude "
          f"leaves {line2:.2f} Hz of line under the PI alone, comparable to the 1.7 Hz random "
          f"part."
        + ('' if not nl else
           " Without the line (the reading under which they overlap): "
           + ', '.join(f'scenario {k[1]} {v:.3f} Hz' for k, v in nl.items())
           + f", spread {100 * nl_spread:.1f} %."),
        'reproduced when the PI-tuner scenarios (1, 2, 5) have the three lowest responses and lie '
        'within 10 % of each other; "depends on assumptions" when they are lowest but overlap only '
        'under another reading',
        'the 80 Hz line\'s amplitude (2 Hz, not given by the paper); the microphonics '
        'distribution (equal force on modes 1-4)',
        'a line amplitude well below the random part: they overlap (see the no-line runs); a '
        'different microphonics distribution can change the ranking only through the PI/ADRC '
        'gap, which is 2.4x here')


def p3b_suppression(A) -> dict[str, str]:
    """P3b: the PI tuner's suppression of the microphonics against open loop (the paper: 5x)."""
    sup = A['suppression']['s1']
    seeds = A['suppression_s1_seeds']
    pr = A['pred_suppression_s1']
    in_band = 0.7 * PAPER_SUPPRESSION <= sup <= 1.3 * PAPER_SUPPRESSION
    sm = A['s_at_modes']
    others = {k: [r['suppression_total'] for r in A['alternatives']
                  if r['k'] == k and r['stable'] and not r['weights'].endswith('(the model)')]
              for k in (4.0, 8.0)}
    return _v(
        'reproduced' if in_band else ('partly' if sup >= 3.5 else 'not'),
        f"suppression = RMS open loop / RMS closed loop of the microphonics response, same seed: "
        f"{sup:.2f} (seeds 1-3: {', '.join(f'{x:.2f}' for x in seeds)}); linear model "
        f"{pr['window']:.2f} for this window, {pr['stationary']:.2f} stationary; raw run RMS ratio "
        f"{', '.join(f'{x:.2f}' for x in A['suppression_raw_s1_seeds'])}. |S| is "
        f"{sm[41.7]:.2f} / {sm[93.7]:.2f} / {sm[171.7]:.2f} / {sm[193.5]:.2f} at the driven modes "
        f"41.7 / 93.7 / 171.7 / 193.5 Hz (13 / 16 / 38 / 33 % of the variance), mode 3 at an "
        f"anti-resonance of the piezo path. This holds under the equal-force microphonics "
        f"assumption only: the other distributions of 'Why not 5x' give "
        f"{min(others[4.0]):.1f}-{max(others[4.0]):.1f}x at k = 4 Hz/V and up to "
        f"{max(others[8.0]):.1f}x at k = 8 Hz/V (mode 1 or modes 1-2 only), so the verdict "
        f"'not' is that of the equal-force reading; no reading reaches 5x",
        'reproduced within 5x +- 30 %; partly for >= 3.5x',
        'the microphonics drive modes 1-4 with equal force (the paper does not say where); the '
        'piezo static gain k = 4 Hz/V (calibrated to 350 Hz); the 2 Hz line',
        'a microphonics spectrum concentrated in the lowest modes (3.1x at k = 4 Hz/V, 4.3-4.4x '
        'with k = 8 Hz/V: partly); no reading reaches 5x')


def p3c_bandwidth(A) -> dict[str, str]:
    """P3c: the 350 Hz tuner PI bandwidth, used to calibrate the piezo gain."""
    bw = A['tuner_pi']
    C = A['sens']['curves']
    return _v(
        'used for calibration',
        f"the piezo static gain k is calibrated so that the relative-order-one design loop crosses "
        f"over at 350 Hz (config k = 4 Hz/V gives {bw['design_crossover_hz']:.1f} Hz). Measured "
        f"(injection) broadband -3 dB frequency of |S|: "
        f"{fmt(C['pi']['broadband_minus3db_measured_hz'], '{:.0f}')} Hz, linear "
        f"{fmt(C['pi']['broadband_minus3db_linear_hz'], '{:.0f}')} Hz; the unsmoothed |S| first "
        f"reaches -3 dB at {bw['bandwidths']['s_minus3db_hz']:.1f} Hz (mode 3 anti-resonance)",
        'a figure used to fix a parameter is never "reproduced"',
        '"bandwidth" read as the design loop\'s crossover',
        'another definition of bandwidth (the -3 dB rise of |S|: 169 Hz) would not fix k')


def p4_aff_line(A) -> dict[str, str]:
    """P4: how much the AFF (scenario 5) lowers the 80 Hz line against the PI alone."""
    rows = A['rows']
    l2, l5 = rows['s2']['resp_line'], rows['s5']['resp_line']
    red = db(l2 / l5) if l5 else math.inf
    return _v(
        'reproduced' if red >= 20 else ('partly' if red >= 6 else 'not'),
        f"80 Hz line amplitude of the microphonics response (lock-in over whole periods of t >= "
        f"{rows['s5']['window'][0]:g} s): scenario 2 (PI alone) {l2:.3f} Hz, scenario 5 (PI + AFF) "
        f"{l5:.4f} Hz: {red:.1f} dB lower (raw runs: {rows['s2']['raw_line']:.3f} / "
        f"{rows['s5']['raw_line']:.4f} Hz); open loop {rows['ol_adrc']['resp_line']:.2f} Hz; "
        f"without the delay scenario 5 {rows['s5_nd']['resp_line']:.4f} Hz",
        'reproduced for >= 20 dB line reduction against PI alone; partly for >= 6 dB',
        'a stationary line of known frequency (80 Hz) added to the detuning; the AFF\'s path '
        'phase from the plant model',
        'a drifting line frequency or a wrong path phase (not tested here)')


def p5a_tuner_adrc_limited(A) -> dict[str, str]:
    """P5a: whether the tuner ADRC with the paper's 50 Hz observer is poor against the PI."""
    rows = A['rows']
    det = _detuning_responses(rows)
    r3 = rows['s3']['resp_rms']
    limited = r3 > 1.5 * min(det['s1'], det['s2'])
    return _v(
        'reproduced' if limited else 'not',
        f"with the paper's 50 Hz observer the tuner ADRC is poor: {r3:.3f} Hz vs {det['s2']:.3f} "
        f"Hz for the PI (scenario 2), suppression {A['suppression']['s3']:.2f}x",
        'reproduced when the tuner ADRC\'s response is more than 1.5x the PI tuner\'s',
        'kc = 2 pi 50 Hz (not given by the paper); b0 from the plant (the paper\'s B0 read as 1/b)',
        'a faster kc with a faster observer: the best tuning found (observer 200 Hz, kc 2 pi '
        '2000 Hz) comes within 5 % of the PI')


def p5b_delay_limits_adrc(A) -> dict[str, str]:
    """P5b: whether the 114 us delay is what limits the tuner ADRC (runs without it, the first
    unstable observer pole)."""
    rows = A['rows']
    det = _detuning_responses(rows)
    r3, r3n = rows['s3']['resp_rms'], rows['s3_nd']['resp_rms']
    rb, rbn = rows['s3_best']['resp_rms'], rows['s3_best_nd']['resp_rms']
    fu = A['adrc_first_unstable']
    delay_matters = r3n < 0.8 * r3 or rbn < 0.8 * rb
    good_nd = min(rbn, r3n) <= 1.1 * det['s2']
    return _v(
        'reproduced' if delay_matters and good_nd else 'not reproduced',
        f"removing the delay changes little: {r3:.3f} -> {r3n:.3f} Hz (50 Hz observer), "
        f"{rows['s3_fo500']['resp_rms']:.3f} -> {rows['s3_fo500_nd']['resp_rms']:.3f} Hz (500 Hz), "
        f"{rb:.3f} -> {rbn:.3f} Hz (best tuning with / without the delay). At kc = 2 pi 50 Hz the "
        f"first unstable observer pole is {fu['delay'][0]} Hz with the delay and "
        f"{fu['no delay'][0]} Hz without, both a slow instability at the 170 Hz anti-resonance of "
        f"the non-collocated mode 3: the observer and kc choice limit the ADRC, not the delay, "
        f"which only adds fast instabilities at kHz bandwidths (see 'Tuner ADRC')",
        'reproduced when removing the delay gains > 20 % and the no-delay ADRC comes within 10 % '
        'of the PI; the causal claim needs both',
        'the non-collocated mode couplings (signs -, +, -, + of the paper, the 16 unlisted modes '
        'at +-0.01 Hz/V); kc; the 11.4-sample delay exact',
        'a collocated piezo (all couplings positive) or a plant without the mode-3 '
        'anti-resonance might let a fast observer use the gain the delay takes; not found here')


def p6_unstable_combination(A) -> dict[str, str]:
    """P6: whether an ADRC-tuner combination is unstable with the paper's parameters, and how
    the raised-gain ones end."""
    rows = A['rows']
    st = A['stability']
    s3s, s4s = rows['s3']['status'], rows['s4']['status']
    paper_unstable = s3s != 'completed' or s4s != 'completed' or not rows['s4']['linear']['stable']
    f3, f4, f4w, f4n = st['fast_s3'], st['fast_s4'], st['fast_s4_wide'], st['fast_s4_wide_nd']
    both = f3['status'] == f4['status']
    return _v(
        'reproduced' if paper_unstable else 'not',
        f"with the paper's parameters scenarios 3 and 4 are stable (linear spectral radius "
        f"{rows['s4']['linear']['spectral_radius']:.7f}; runs {s3s} / {s4s}, microphonics "
        f"response {rows['s3']['resp_rms']:.3f} / {rows['s4']['resp_rms']:.3f} Hz). Unstable "
        f"ADRC-tuner combinations exist only with raised gains, equally with PI and ADRC in the "
        f"RF loop: observer {FAST_FO_HZ:g} Hz, kc 2 pi {FAST_KC_HZ:g} Hz grows at "
        f"{f4['linear_growth_per_s']:.0f} /s with the delay and {f4n['linear_growth_per_s']:.0f} /s "
        f"without; without piezo limits the engine stops it as '{f4w['status']}'; with the "
        f"+-200 V limits the clipping bounds it to a limit cycle, which the saturation check "
        f"(more than 20 ms at a limit within a sliding 60 ms, or after the run more than "
        f"run.saturation_fraction of the metrics window) reports as '{f4['status']}' (RF PI, "
        f"{f4['saturated']} samples at the limit) and '{f3['status']}' (RF ADRC, "
        f"{f3['saturated']} samples)" + ('' if both else ': the two differ (!)'),
        'reproduced only for an unstable run or linear loop with the paper\'s parameters',
        'kc = 2 pi 50 Hz for the tuner ADRC (the paper gives the observer only); the paper\'s '
        '"scenario 4" read as the PI/ADRC combination of its list',
        'another kc: the linear scan (Tuner ADRC) shows which (observer, kc) are unstable; with '
        'kc = 2 pi 50 Hz the first unstable observer is at 2000 Hz')


def p7_non_collocated(A) -> dict[str, str]:
    """P7: whether the controllers still work with the non-collocated piezo, and the price in
    margins."""
    rows = A['rows']
    allok = all(rows[k]['status'] == 'completed' and rows[k]['linear']['stable']
                for k in ('s1', 's2', 's3', 's4', 's5'))
    col = A['collocated']
    mod, clo = col['model (signed couplings)'], col['collocated (|KP|, all positive)']
    works = allok and A['suppression']['s3'] >= 2.0 and A['suppression']['s1'] >= 2.0
    return _v(
        ('reproduced' if works else 'stability only' if allok else 'not'),
        f"the model is non-collocated by construction (microphonics drive modes 1-4 with equal "
        f"force; the piezo couples with signs -, +, -, + and mostly through its quasi-static "
        f"path); all five scenarios run stable - evidence of stability only: the PI tuner "
        f"suppresses {A['suppression']['s1']:.2f}x, the ADRC tuner "
        f"{A['suppression']['s3']:.2f}x. The price of non-collocation in the PI loop: gain margin "
        f"{mod['gain_margin_db']:.1f} dB, |S| peak {mod['max_sensitivity_db']:.1f} dB at "
        f"{mod['max_sensitivity_hz']:.1f} Hz (mode 3 anti-resonance), against "
        f"{clo['gain_margin_db']:.1f} dB and {clo['max_sensitivity_db']:.1f} dB with all modal "
        f"couplings positive (stationary random RMS {mod['random_rms_hz']:.3f} vs "
        f"{clo['random_rms_hz']:.3f} Hz)",
        '"works" needs every scenario stable and both tuner controllers suppressing at least 2x; '
        '"stability only" when they are stable but one suppresses less',
        'the sign pattern of the modal piezo couplings (paper) and of the 16 unlisted modes '
        '(assumed alternating); equal-force microphonics',
        'a tuner ADRC tuning with >= 2x suppression (the best one found gives 2.4x) would make '
        'it "reproduced"')


def verdicts(A) -> dict[str, dict[str, str]]:
    """The verdict on every claim of :data:`CLAIMS`, one function a claim.

    Parameters
    ----------
    A : dict
        The numbers of :func:`virtual_cavity.paper.results.analyse` (``rows``, ``fills``,
        ``suppression``, ``sens``, ``stability``, ...).

    Returns
    -------
    dict
        ``{claim: verdict}`` in the order of :data:`CLAIMS`; each verdict as :func:`_v` makes it
        (the verdict, why, the rule, the assumptions, what would change it).
    """
    return {'P1a': p1a_filling_amplitude(A), 'P1b': p1b_filling_speed(A),
            'P1c': p1c_final_phase(A), 'P2': p2_tuner_and_filling(A),
            'P3a': p3a_best_detuning(A), 'P3b': p3b_suppression(A), 'P3c': p3c_bandwidth(A),
            'P4': p4_aff_line(A), 'P5a': p5a_tuner_adrc_limited(A),
            'P5b': p5b_delay_limits_adrc(A), 'P6': p6_unstable_combination(A),
            'P7': p7_non_collocated(A)}

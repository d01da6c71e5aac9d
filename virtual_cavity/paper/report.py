"""The reproduction report: ``templates/report.md`` filled in with the numbers of ``analyse``.

The prose, the headings and the table headers live in the template (:class:`string.Template`,
``${name}`` placeholders); this module formats the numbers (:func:`fields`) and the rows of
the tables, and writes the JSON summary (:func:`jsonable`).
"""
from __future__ import annotations

import math
from importlib import resources
from string import Template

import numpy as np

from virtual_cavity.analysis import tuning
from virtual_cavity.paper.formatting import fmt, mean_sd
from virtual_cavity.paper.rules import TAXONOMY
from virtual_cavity.paper.specs import INJ_SEED, SETTLE_S, config_of
from virtual_cavity.paper.verdicts import CLAIMS

#: the configurations of the scenario table, in order
SCENARIO_ROWS = ('ol_pi', 'ol_adrc', 's1', 's2', 's3', 's4', 's5', 's1_nd', 's3_nd', 's3_best',
                 's3_best_nd', 'ol_pi_noline', 'ol_adrc_noline', 's1_noline', 's2_noline',
                 's5_noline')
#: the wall time of ``vcav paper`` before the reproduction was redone on the measurement chain
#: (21ef926's docs/reproduction/reproduction.json: 67 runs of 1 s, seeds 1-3, the paper's
#: idealised measurement): runs, total [s]
BEFORE_WALL_S = (11.1, 21.0)
#: the frequencies [Hz] of the |S| table of "Why not 5x" (the driven modes and the line)
MODE_F_HZ = (41.7, 80.0, 93.7, 171.7, 193.5)


def template(name: str) -> Template:
    """The template ``templates/<name>`` shipped in the package."""
    return Template(resources.files(__package__).joinpath('templates', name).read_text())


def report(R, A, engine: str, duration_s: float) -> str:
    """The text of ``reproduction.md`` from the run results ``R`` and the numbers ``A``."""
    return template('report.md').substitute(fields(R, A, engine, duration_s))


def _lines(rows) -> str:
    return '\n'.join(rows)


def _joined(xs, spec: str, sep: str = ', ') -> str:
    return sep.join(spec.format(x) for x in xs)


def _ms(x_s: float) -> str:
    return fmt(x_s * 1e3, '{:.2f}', 'not within the run')


def claims_rows(V) -> str:
    return _lines(f"| {k} | {claim} | {V[k]['why']} | **{V[k]['verdict']}** |"
                  for k, claim in CLAIMS.items())


def assumption_rows(V) -> str:
    return _lines(f"| {k} | {V[k]['verdict']} | {V[k]['rule']} | {V[k]['assumptions']} | "
                  f"{V[k]['would_change_it']} |" for k in CLAIMS)


def taxonomy_text() -> str:
    return '; '.join(f'*{k}* ({v})' for k, v in TAXONOMY.items()) + '.'


def ms(stat, spec: str = '{:.3f}') -> str:
    """A figure over seeds as ``mean +- sd``; n/a when absent."""
    if not stat:
        return 'n/a'
    sd_spec = spec.replace('+', '')     # a signed mean, an unsigned sd
    return mean_sd(stat, lambda x: fmt(x, spec), lambda x: fmt(x, sd_spec))


def scenario_rows(A) -> str:
    out = []
    for k in SCENARIO_ROWS:
        r = A['rows'][k]
        lin = r['linear']
        flag = '' if r['same_saturation'] else ' (!)'
        out.append(
            f"| {r['label']} | {r['status']} | {r['seeds']} | {ms(r['resp_rms'])} | "
            f"{fmt(lin.get('stationary_total_rms_hz'), '{:.3f}')} | "
            f"{ms(A['suppression'].get(k), '{:.2f}')} | {ms(r['raw_mean'], '{:+.2f}')} | "
            f"{ms(r['raw_sd'])} | {ms(r['transient_sd'])}{flag} | "
            f"{ms(r['resp_line'], '{:.3g}')} ({fmt(lin.get('line_amplitude_hz'), '{:.3g}')}) | "
            f"{ms(r['phase_rms'], '{:.4f}')} | {ms(r['amp_rms'], '{:.1e}')} | "
            f"{fmt(max(r['per_seed']['piezo_peak']), '{:.2f}')} |")
    return _lines(out)


def saturation_note(rows) -> str:
    if all(r['same_saturation'] for r in rows.values()):
        return 'The piezo saturates on the same number of samples in every run and its twin'
    return ('Runs marked (!) saturate the piezo on a different number of samples than their twin '
            '(one or two at the start): there the difference is the microphonics response only '
            'to within that clipping difference')


def check_rows(C) -> str:
    return _lines(
        f"| {c['label']} | " + ' | '.join(f'{x:+.2f}' for x in c['check_db'])
        + f" | {c['band_rms_db']:.2f} | {fmt(c['broadband_minus3db_linear_hz'], '{:.0f}')} / "
          f"{fmt(c['broadband_minus3db_measured_hz'], '{:.0f}')} |"
        for c in (C[name] for name in ('pi', 'adrc', 'aff', 'pi_nd')))


def alternatives_rows(alts) -> str:
    names: list[str] = []
    for r in alts:
        if r['weights'] not in names:
            names.append(r['weights'])
    out = []
    for nm in names:
        cells = [f"{r['suppression_total']:.2f} ({r['suppression_random']:.2f})" if r['stable']
                 else 'unstable' for r in alts if r['weights'] == nm]
        out.append(f'| {nm} | ' + ' | '.join(cells) + ' |')
    return _lines(out)


def scan_cell(r) -> str:
    """One point of a tuning scan: RMS / line [Hz] and the margins when they were computed
    (``*`` the tuned point, ``x`` refused by the margin rule), ``U g`` unstable, growing g /s."""
    if r is None:
        return ''
    if not r['stable']:
        return f"U {r['growth_per_s']:.2g}"
    cell = f"{r['rms_hz']:.3f} / {r['line_hz']:.2f}"
    if 'admissible' in r:
        cell += (f" ({r['gain_margin_db']:.1f} dB, {r['phase_margin_deg']:.0f} deg"
                 f"{'' if r['admissible'] else ' x'})")
    return cell


def scan_table(t) -> str:
    """The scan of one tuning: rows fo, columns kc / 2 pi (the grid as extended)."""
    kcs, fos = t['axes']['kc_hz'], t['axes']['fo_hz']
    by = {(r['fo_hz'], r['kc_hz']): r for r in t['rows']}
    best = (t['best']['fo_hz'], t['best']['kc_hz']) if t['best'] else None
    head = '| fo \\ kc | ' + ' | '.join(f'{k:g}' for k in kcs) + ' |\n|---|' + '---|' * len(kcs)
    body = []
    for fo in fos:
        cells = [('**' + scan_cell(by.get((fo, kc))) + '** *' if (fo, kc) == best
                  else scan_cell(by.get((fo, kc)))) for kc in kcs]
        body.append(f'| {fo:g} | ' + ' | '.join(cells) + ' |')
    return head + '\n' + _lines(body)


def tuning_text(t, label: str) -> str:
    b, row = t['best'], t['best_row']
    if b is None:
        return f'{label}: no admissible point.'
    where = 'interior' if t['interior'] else f"on the bound of {', '.join(t['at_bound'])}"
    return (f"{label}: observer {b['fo_hz']:g} Hz, kc 2 pi {b['kc_hz']:g} Hz ({where}; "
            f"{t['extensions']} grid extension(s)), predicted {row['rms_hz']:.3f} Hz, gain margin "
            f"{row['gain_margin_db']:.2f} dB, phase margin {row['phase_margin_deg']:.1f} deg; "
            f"the paper's point (50 / 50 Hz): {t['paper']['rms_hz']:.3f} Hz, "
            f"{t['paper']['gain_margin_db']:.1f} dB, {t['paper']['phase_margin_deg']:.0f} deg.")


def stability_rows(stab) -> str:
    out = []
    for s in stab.values():
        # (stopped by the engine: when; judged after its end by the run status rule: why)
        at = f" at {s['stopped_at_s']:.4f} s" if s['stopped_at_s'] is not None else ''
        stt = s['status'] + (f"{at} ({s['reason']})" if s['reason'] else '')
        out.append(
            f"| {s['label']} | {stt} | {s['sim_s']:.3f} | {s['linear_growth_per_s']:.1f} | "
            f"{fmt(s['growth_per_s'], '{:.1f}')} | "
            f"{fmt(s['rms_first_half'], '{:.3g}')} / {fmt(s['rms_second_half'], '{:.3g}')} | "
            f"{fmt(s['det_peak'], '{:.3g}')} | {fmt(s['piezo_peak'], '{:.3g}')} | "
            f"{s['saturated']} |")
    return _lines(out)


def fill_rows(R, fills) -> str:
    return _lines(
        f"| {R[k]['label']} | {_ms(f['amp_settle_1e-2_s'])} / {_ms(f['amp_settle_1e-3_s'])} | "
        f"{100 * f['amp_overshoot']:.1f} % | "
        f"{_ms(f['phase_settle_1deg_s'])} / {_ms(f['phase_settle_0.1deg_s'])} | "
        f"{f['amp_rms_last_half']:.1e} | {f['phase_rms_last_half_deg']:.3f} | "
        f"{f['det_min_hz']:.0f} | {f['piezo_peak_v']:.0f} | {f['forward_peak_w'] / 1e3:.4g} | "
        f"{f['v_final_mv']:.3f} |" for k, f in fills.items())


def fill_diff_rows(diffs) -> str:
    return _lines(f"| {k} | {d['amp_max_diff']:.1e} | {d['phase_rms_diff_deg']:.3f} | "
                  f"{100 * d['phase_rel_diff']:.1f} % |" for k, d in diffs.items())


def engines_section(R, check) -> str:
    """The "Engines" section (runs made on another engine against their in-process copies),
    or '' when every run was in-process."""
    if not check:
        return ''
    rows = _lines(f"| {R[k]['label']} | {c['engine']} | {'yes' if c['identical'] else 'NO'} | "
                  f"{c['max_abs_diff_hz']:.1e} | {c['wall_s']:.1f} / {c['wall_inprocess_s']:.1f} |"
                  for k, c in check.items())
    return template('engines.md').substitute(engine_rows=rows)


def timing_rows(R, per_run) -> str:
    """The wall and simulated time by configuration (its seeds summed), longest first."""
    by: dict[str, list] = {}
    for k, (w, s_) in per_run.items():
        c = by.setdefault(config_of(k), [R[k]['label'].rsplit(', seed', 1)[0], 0, 0.0, 0.0])
        c[1] += 1
        c[2] += w
        c[3] += s_
    return _lines(f"| {lab} | {n} | {w:.2f} | {s_:.3g} |"
                  for lab, n, w, s_ in sorted(by.values(), key=lambda c: -c[2]))


def fields(R, A, engine: str, duration_s: float) -> dict[str, str]:
    """Every placeholder of ``templates/report.md``, formatted."""
    rows, V = A['rows'], A['verdicts']
    tp = A['tuner_pi']
    m, bwl, bwd = tp['margins'], tp['bandwidths'], tp['design_bandwidths']
    C = A['sens']['curves']
    sm, dm = A['s_at_modes'], A['design_s_at_modes']
    alts = A['alternatives']
    first_weights = alts[0]['weights'] if alts else None
    ap = A['adrc_paper']
    tun = A['tuning']
    xo = tun['rf_adrc_matched']
    rp, ra = A['rf']['pi'], A['rf']['adrc']
    T = A['timing']
    check_f = C['pi']['check_f']
    return {
        # header
        'engine': engine, 'duration': f'{duration_s:g}', 't0w': f"{rows['s1']['window'][0]:g}",
        'settle_s': f'{SETTLE_S:g}', 'seeds': ', '.join(str(x) for x in A['seeds']),
        'n_seeds': f"{len(A['seeds'])}",
        's1_transient_sd': ms(rows['s1']['transient_sd']),
        's1_bias_hz': ms(rows['s1']['raw_mean'], '{:+.2f}'),
        's1_saturated': f"{rows['s1']['saturated']}",
        'min_gm_db': f'{tuning.MIN_GAIN_MARGIN_DB:g}', 'min_pm_deg': f'{tuning.MIN_PHASE_MARGIN_DEG:g}',
        'claims_rows': claims_rows(V), 'assumption_rows': assumption_rows(V),
        'taxonomy': taxonomy_text(),
        # scenarios
        'scenario_rows': scenario_rows(A), 'saturation_note': saturation_note(rows),
        # bandwidth and sensitivity
        'inj_seed': f'{INJ_SEED}',
        'injection_check_hz': f"{A['injection_open_loop_check_hz']:.1e}",
        'design_crossover_hz': f"{tp['design_crossover_hz']:.1f}",
        'design_s_minus3db_hz': f"{bwd['s_minus3db_hz']:.1f}",
        'design_s_peak_db': f"{bwd['s_peak_db']:.2f}",
        'crossovers_hz': _joined(bwl['crossovers_hz'], '{:.0f}'),
        'smoothed_crossovers_hz': _joined(tp['smoothed_crossover_linear_hz'], '{:.0f}'),
        'full_s_minus3db_hz': f"{bwl['s_minus3db_hz']:.1f}",
        'pi_broadband_linear_hz': fmt(C['pi']['broadband_minus3db_linear_hz'], '{:.0f}'),
        'pi_broadband_measured_hz': fmt(C['pi']['broadband_minus3db_measured_hz'], '{:.0f}'),
        'max_s_db': f"{m['max_sensitivity_db']:.2f}", 'max_s_hz': f"{m['max_sensitivity_hz']:.1f}",
        'gain_margin_db': f"{m['gain_margin_db_scan']:.2f}",
        'critical_gain_factor': f"{m['critical_gain_factor']:.2f}",
        'phase_crossover_hz': f"{m['phase_crossover_hz']:.1f}",
        'phase_margin_deg': f"{m['phase_margin_deg']:.1f}",
        'gain_crossover_hz': f"{m['gain_crossover_hz']:.0f}",
        'check_f_header': ' | '.join(f'{f:g} Hz' for f in check_f),
        'check_rule': '---|' * (len(check_f) + 2), 'check_rows': check_rows(C),
        # why not 5x
        's_full_cells': _joined((sm[f] for f in MODE_F_HZ), '{:.3f}', ' | '),
        's_design_cells': _joined((dm[f] for f in MODE_F_HZ), '{:.3f}', ' | '),
        'max_s_db_signed': f"{m['max_sensitivity_db']:+.1f}",
        'weakest_pole_hz': f"{A['pi_weakest_pole']['f_hz']:.1f}",
        'weakest_pole_damping': f"{A['pi_weakest_pole']['damping']:.4f}",
        'design_min_s': f"{A['design_min_s_10_300']:.2f}",
        'design_max_suppression': f"{1 / A['design_min_s_10_300']:.1f}",
        'alternatives_rows': alternatives_rows(alts),
        'alternative_crossovers_hz': ' / '.join(f"{r['design_crossover_hz']:.0f}" for r in alts
                                                if r['weights'] == first_weights),
        # tuner ADRC
        'adrc_gain_factor_delay': f"{ap['delay']['gain_factor']:.1f}",
        'adrc_gain_factor_no_delay': f"{ap['no delay']['gain_factor']:.1f}",
        'adrc_rms_delay': f"{ap['delay']['rms']:.3f}",
        'adrc_rms_no_delay': f"{ap['no delay']['rms']:.3f}",
        'scan_delay_table': scan_table(tun['adrc_delay']),
        'scan_no_delay_table': scan_table(tun['adrc_no_delay']),
        'tuned_delay': tuning_text(tun['adrc_delay'], 'with the delay'),
        'tuned_no_delay': tuning_text(tun['adrc_no_delay'], 'without the delay'),
        'best_rms_delay': ms(rows['s3_best']['resp_rms']),
        'best_rms_no_delay': ms(rows['s3_best_nd']['resp_rms']),
        's2_rms': ms(rows['s2']['resp_rms']),
        'stability_rows': stability_rows(A['stability']),
        # RF loop
        'rf_pi_gm_db': f"{rp['gain_margin_db_scan']:.1f}",
        'rf_pi_gain_factor': f"{rp['critical_gain_factor']:.1f}",
        'rf_adrc_gm_db': f"{ra['gain_margin_db_scan']:.1f}",
        'rf_adrc_gain_factor': f"{ra['critical_gain_factor']:.1f}",
        'rf_pi_pm_deg': f"{rp['phase_margin_deg']:.1f}",
        'rf_pi_crossover_hz': f"{rp['gain_crossover_hz']:.0f}",
        'rf_adrc_pm_deg': f"{ra['phase_margin_deg']:.1f}",
        'rf_adrc_crossover_hz': f"{ra['gain_crossover_hz']:.0f}",
        'rf_pi_delay_margin_us': f"{1e6 * rp['delay_margin_s']:.0f}",
        'rf_adrc_delay_margin_us': f"{1e6 * ra['delay_margin_s']:.0f}",
        'rf_pi_radius': f"{rp['spectral_radius']:.4f}",
        'rf_adrc_radius': f"{ra['spectral_radius']:.4f}",
        'rf_pi_wn_rad_s': f"{rp['continuous_wn_rad_s']:.0f}",
        'rf_pi_damping': f"{rp['continuous_damping']:.3f}",
        'rf_xo_kp': f"{xo['kp_rad_s']:.0f}", 'rf_xo_hz': f"{xo['matched_crossover_hz']:.0f}",
        # filling, engines, timing
        'fill_rows': fill_rows(R, A['fills']), 'fill_diff_rows': fill_diff_rows(A['fill_diffs']),
        'engines_section': engines_section(R, A['engine_check']),
        'n_runs': f"{len(T['per_run'])}",
        'simulated_s': f"{sum(v[1] for v in T['per_run'].values()):.1f}",
        'jobs': f"{T['jobs']}", 'runs_wall_s': f"{T['runs_wall_s']:.1f}",
        'tuning_wall_s': f"{T['tuning_wall_s']:.1f}",
        'total_wall_s': f"{T['total_wall_s']:.1f}",
        'load': (f"{T['load_average_start']:.1f} at the start, {T['load_average_end']:.1f} at the "
                 f"end, on {T['cpus']} CPUs") if 'cpus' in T else 'not recorded',
        'before_runs_wall_s': f'{BEFORE_WALL_S[0]:g}', 'before_total_wall_s': f'{BEFORE_WALL_S[1]:g}',
        'timing_rows': timing_rows(R, T['per_run']),
    }


def jsonable(x):
    """``x`` with numpy scalars as Python numbers, non-finite floats as strings and arrays
    left out (the JSON summary of the report)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, np.ndarray):
        return None
    return x

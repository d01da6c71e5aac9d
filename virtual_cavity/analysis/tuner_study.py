"""The tuner-controller comparison: every tuner controller tuned by one rule, scored on seeds it
was not tuned on, against the actuator delay.

    .venv/bin/python -m virtual_cavity.analysis.tuner_study --out docs/tuner_study

1. The plant: scenario 1 (RF PI, the CW start-up: ramp, tuner closed at 0.12 s, metrics over
   t >= 0.3 s) on the default measurement chain of ``config/plant.yaml`` (the tuner gets the
   LLRF's detuning estimate, ``measurement.ideal: false``), with the piezo's ``delay_s`` set to
   each delay of ``--delays-us``; the delay-aware controllers assume the plant's delay
   (``delay_source: plant``).
2. Tuning (:mod:`virtual_cavity.analysis.tuning`, the rule of the paper's reproduction too): a
   grid point is admissible when its linearised tuner loop (``loop_analysis.tuner_loop``: the
   20 modes, the fractional delay, the estimator's delay) has a gain margin of at least 5.65 dB
   and a phase margin of at least 30 deg, and its runs on the training seeds
   (:data:`~virtual_cavity.analysis.seeded.TRAINING_SEEDS`, 10 s each) are stable; the tuned
   point is the admissible one of least mean detuning standard deviation over them
   (``seeded.SCORE``: the calibration bias of the estimate is no controller's merit), interior: a best point on
   the edge of an axis extends that axis one geometric step and the search goes on
   (``tuning.tune``; :data:`FAMILIES` holds the starting grids, :data:`BOUNDS` the limits).
3. Scoring: the tuned point and the paper's gains (PI 0.55 V/Hz, 20 V/(Hz s); ADRC observer
   50 Hz, kc 2 pi 50 Hz; PI + LMS at the PI's) run on the 10 scoring seeds 1..10 (10 s each;
   the microphonics of a seed are the same for every controller, so the differences are
   paired); every figure is the mean +- standard deviation over them, every compared
   difference (the best controller against the next, against the paper's PI; each tuned
   controller against the paper's gains) the mean of the per-seed differences with its 95 %
   confidence interval (``tuning.paired_difference``).

Cost, on the machine of the docs (2 cores shared with other work): a 10 s run took 1.9-2.3 s
at a load of 2.5 and 5-8 s at a load of 5-7, a point's margins 1-3 s, a tuning 12-30 points
(15-30 runs of 10 s with its scoring).  Sized from the first figures (about 20 min for 3
delays), the study took 51.6 min at a load of 5-7 with 114, 254 and 500 us: 103 min of worker
time, 44 of them at 500 us.  The default delays are therefore 114 us (the paper's) and 254 us
(with the real-time mode's latency): 60 min of worker time, about 30 min on 2 workers at that
load, 12 min at the first speed; ``--delays-us 114,254,500`` adds 500 us.  Left out for the
same reason: the 0, 50, 200, 300 and 400 us of the earlier 1 s study, and a tuned
``kalman_q_ratio`` (fixed at 1e-7 for both Kalman families: a third axis triples a tuning's
points).  The report states its run's wall time and the worker time of its tunings.  A
finished tuning is kept in ``WORK/tasks`` and reused by a run with the same settings (the open
loop in ``WORK/open_loop.json``).

Writes ``OUT/tuner_study.md``, ``OUT/tuner_study.json`` and ``OUT/rms_vs_delay.png``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from pathlib import Path

from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.sim.config import load_scenario

TWO_PI = 2.0 * math.pi
DELAY = '/**.piezo.delay_s'
KP, KI = 'tuner_node.kp', 'tuner_node.ki'
FO, KC = 'tuner_node.observer_pole_hz', 'tuner_node.adrc_kc_rad_s'
#: the starting grids (three values an axis, so that an interior point exists; the PI's holds
#: the paper's gains, which lie next to the gain-margin bound)
PI_AXES = {KP: [0.35, 0.45, 0.55], KI: [5.0, 20.0, 80.0]}
ADRC_AXES = {FO: [300.0, 1000.0, 3000.0], KC: [TWO_PI * 15, TWO_PI * 50, TWO_PI * 150]}
#: the limits an axis is never extended beyond (the tuner's parameter ranges, the observer
#: below the 50 kHz Nyquist frequency of the 100 kHz tuner)
BOUNDS = {KP: (0.01, 100.0), KI: (0.1, 1e5), FO: (1.0, 2e4), KC: (TWO_PI * 1.0, TWO_PI * 2e4)}
#: a grid without an admissible point moves down by its own span (every axis that stays within
#: its bound: lower gains and a slower observer are the safe side of the margins) at most this
#: many times
MAX_RETREATS = 3
#: the Kalman canceller's process/measurement noise ratio (not tuned: module notes)
KALMAN_Q = 1e-7
FAMILIES = {
    'pi': ('PI', {'tuner_node.algorithm': 'pi'}, PI_AXES),
    'adrc': ('ADRC', {'tuner_node.algorithm': 'adrc'}, ADRC_AXES),
    'dadrc': ('delayed-input ADRC', {'tuner_node.algorithm': 'dadrc'}, ADRC_AXES),
    'smith_pi': ('Smith predictor PI', {'tuner_node.algorithm': 'smith_pi'}, PI_AXES),
    'pi_aff': ('PI + LMS feedforward', {'tuner_node.algorithm': 'pi',
                                        'tuner_node.feedforward': 'aff'}, PI_AXES),
    'pi_kalman': ('PI + Kalman canceller', {'tuner_node.algorithm': 'pi',
                                            'tuner_node.feedforward': 'kalman',
                                            'tuner_node.kalman_q_ratio': KALMAN_Q}, PI_AXES),
    'smith_kalman': ('Smith predictor PI + Kalman canceller',
                     {'tuner_node.algorithm': 'smith_pi', 'tuner_node.feedforward': 'kalman',
                      'tuner_node.kalman_q_ratio': KALMAN_Q}, PI_AXES),
}
#: the paper's operating point of a family, if it has one
PAPER_POINT = {'pi': {KP: 0.55, KI: 20.0},
               'adrc': {FO: 50.0, KC: 314.16},
               'pi_aff': {KP: 0.55, KI: 20.0}}
#: 254 us: the 114 us piezo delay plus the real-time mode's measured ROS 2 tuner latency
#: (p50 112-139 us at 10 kHz, docs/realtime.md; its p99 of milliseconds is not modelled)
REALTIME_US = 254
#: the delays of the report (module notes: 500 us with ``--delays-us 114,254,500``)
DELAYS_US = (114, REALTIME_US)


def settings(args) -> dict:
    """What a tuning depends on (its cache key too)."""
    return {'training_seeds': list(args.training_seeds), 'scoring_seeds': list(args.scoring_seeds),
            'duration_s': args.duration, 'settle_s': SD.SETTLE_S,
            'min_gain_margin_db': tu.MIN_GAIN_MARGIN_DB,
            'min_phase_margin_deg': tu.MIN_PHASE_MARGIN_DEG,
            'max_extensions': tu.MAX_EXTENSIONS, 'score': SD.SCORE}


def base_scenario(delay_us: float):
    """Scenario 1 with the piezo delay ``delay_us`` [us]."""
    return SD.with_overrides(load_scenario(1), {DELAY: delay_us * 1e-6}, 'tuner study')


def tune_family(evaluate, axes: dict, bounds: dict) -> tuple[tu.TuningResult, int, list[dict]]:
    """``tuning.tune`` from ``axes``; while no point is admissible, again from the grid one span
    lower (:data:`MAX_RETREATS`).  (The result, the retreats, every point evaluated.)"""
    seen: dict[tuple, dict] = {}

    def once(point):
        key = tuple(round(math.log(v), 9) for v in point.values())
        if key not in seen:
            seen[key] = {**point, **evaluate(point)}
        return {k: v for k, v in seen[key].items() if k not in point}

    for k in range(MAX_RETREATS + 1):
        res = tu.tune(once, axes, bounds)
        if res.best is not None or k == MAX_RETREATS:
            break
        lower = {n: [v * vs[0] / vs[-1] for v in vs] for n, vs in axes.items()}
        lower = {n: vs if vs[0] >= bounds[n][0] else axes[n] for n, vs in lower.items()}
        if lower == axes:                   # every axis at its bound
            break
        axes = lower
    return res, k, list(seen.values())


def family_task(name: str, delay_us: int, cfg: dict) -> dict:
    """Tune family ``name`` at ``delay_us`` on the training seeds, then score the tuned point
    and the paper's on the scoring seeds (one process; module notes)."""
    t0 = time.perf_counter()
    label, fixed, axes = FAMILIES[name]
    base = base_scenario(delay_us)
    ol = cfg['open_loop']
    ev = SD.evaluator(base, fixed, cfg['training_seeds'], cfg['duration_s'], cfg['settle_s'], ol)
    res, retreats, rows = tune_family(ev, axes, {k: BOUNDS[k] for k in axes})
    out = {'name': name, 'delay_us': delay_us,
           'tuning': {'best': res.best, 'interior': res.interior, 'at_bound': res.at_bound,
                      'extensions': res.extensions, 'retreats': retreats, 'axes': res.axes,
                      'points': len(rows), 'best_row': res.best_row, 'rows': rows},
           'tuned': None, 'paper': None}
    if res.best is not None:
        sc = SD.with_overrides(base, {**fixed, **res.best})
        out['tuned'] = SD.run_seeds(sc, cfg['scoring_seeds'], cfg['duration_s'], cfg['settle_s'],
                                    ol)
    if name in PAPER_POINT:
        sc = SD.with_overrides(base, {**fixed, **PAPER_POINT[name]})
        out['paper'] = {'point': PAPER_POINT[name], 'margins': SD.admissibility(sc),
                        'runs': SD.run_seeds(sc, cfg['scoring_seeds'], cfg['duration_s'],
                                             cfg['settle_s'], ol)}
    out['wall_s'] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------------------------
# figures over the scoring seeds


def summary(runs: list[dict] | None) -> dict | None:
    """Mean and sd over the seeds of the detuning's standard deviation, RMS, peak, line and
    mean; ``stable`` the count of stable runs (the figures only when every run is stable); None
    without runs."""
    if not runs:
        return None
    n_ok = sum(bool(r['stable']) for r in runs)
    out = {'runs': len(runs), 'stable': n_ok,
           'statuses': sorted({r['status'] for r in runs if not r['stable']})}
    if n_ok == len(runs):
        for k in (SD.SCORE, 'detuning_rms_hz', 'detuning_peak_hz', 'line_amplitude_hz',
                  'detuning_mean_hz'):
            out[k] = tu.mean_sd([r[k] for r in runs])
    return out


def score_of(runs: list[dict]) -> list[float]:
    """The scoring runs' ``seeded.SCORE`` (the detuning's standard deviation [Hz]), in seed
    order."""
    return [r[SD.SCORE] for r in sorted(runs, key=lambda r: r['seed'])]


def compare(results: dict, delays) -> dict:
    """Per delay: the tuned controllers ranked by mean ``seeded.SCORE`` (every scoring run stable), the best
    against the next and against the paper's PI, each tuned controller against its paper
    gains: paired differences over the scoring seeds (``other - best``: positive = the best is
    better)."""
    out = {}
    for d in delays:
        cand = [(results[n][d]['summary'][SD.SCORE][0], n) for n in results
                if results[n][d]['summary'] and SD.SCORE in results[n][d]['summary']]
        ranked = [n for _, n in sorted(cand)]
        row: dict = {'ranking': ranked}
        if ranked:
            best = score_of(results[ranked[0]][d]['tuned'])
            if len(ranked) > 1:
                row['next_minus_best'] = tu.paired_difference(
                    score_of(results[ranked[1]][d]['tuned']), best)
            pp = results.get('pi', {}).get(d, {}).get('paper_summary')
            if pp and SD.SCORE in pp:
                row['paper_pi_minus_best'] = tu.paired_difference(
                    score_of(results['pi'][d]['paper']['runs']), best)
        row['paper_minus_tuned'] = {}
        for n in results:
            x = results[n][d]
            ps, ts = x.get('paper_summary'), x['summary']
            if ps and ts and SD.SCORE in ps and SD.SCORE in ts:
                row['paper_minus_tuned'][n] = tu.paired_difference(
                    score_of(x['paper']['runs']), score_of(x['tuned']))
        out[d] = row
    return out


def collect(tasks: list[dict]) -> dict:
    """name -> delay -> the task's result with its ``summary`` and ``paper_summary``."""
    out: dict = {}
    for t in tasks:
        out.setdefault(t['name'], {})[t['delay_us']] = t | {
            'summary': summary(t['tuned']),
            'paper_summary': summary(t['paper']['runs']) if t['paper'] else None}
    return {n: out[n] for n in FAMILIES if n in out}


# --------------------------------------------------------------------------------------------
# the report


def _ms(x, digits: int = 3) -> str:
    """``'0.123 +- 0.004'`` of a (mean, sd)."""
    return f'{x[0]:.{digits}f} +- {x[1]:.{digits}f}'


def _cell(s: dict | None, key: str = SD.SCORE) -> str:
    if s is None:
        return 'no admissible point'
    if key not in s:
        return f'{s["stable"]} of {s["runs"]} stable ({", ".join(s["statuses"])})'
    return _ms(s[key])


def gains_text(point: dict | None) -> str:
    """The gains of a point, short ('kp 0.4, ki 160'; 'fo 1000 Hz, kc 2pi 50 Hz')."""
    if not point:
        return '-'
    parts = []
    for k, v in point.items():
        short = k.split('.')[-1]
        if short == 'adrc_kc_rad_s':
            parts.append(f'kc 2pi {v / TWO_PI:.3g} Hz')
        elif short == 'observer_pole_hz':
            parts.append(f'fo {v:.4g} Hz')
        else:
            parts.append(f'{short} {v:.4g}')
    return ', '.join(parts)


def _tuning_cell(x: dict) -> str:
    t = x['tuning']
    if t['best'] is None:
        return f'none admissible ({t["points"]} points)'
    br = t['best_row']
    where = 'interior' if t['interior'] else f'at the bound of {", ".join(t["at_bound"])}'
    if t.get('retreats'):
        where += f', grid moved down {t["retreats"]} x'
    return (f'{gains_text(t["best"])} ({br["gain_margin_db"]:.2f} dB, '
            f'{br["phase_margin_deg"]:.0f} deg; {where}; {t["points"]} points)')


def _diff(pd: tu.PairedDifference | None, names: str) -> str:
    if pd is None:
        return '-'
    verdict = '' if pd.resolved else ' **inside the interval**'
    return f'{names}: {pd.text()}{verdict}'


def report_lines(results: dict, comp: dict, delays, meta: dict) -> list[str]:
    """The Markdown report (module docstring: the method)."""
    lines = ['# Tuner controllers against the actuator delay', '',
             'Generated by `.venv/bin/python -m virtual_cavity.analysis.tuner_study --out '
             'docs/tuner_study` (module docstring: the method and the cost).  Scenario 1 (RF PI; '
             'tuner closed at 0.12 s), the default measurement chain (the tuner gets the LLRF\'s '
             'detuning estimate), the piezo delay as in the column.  Tuned by the rule of '
             '`analysis/tuning.py` (gain margin >= '
             f'{tu.MIN_GAIN_MARGIN_DB:g} dB, phase margin >= {tu.MIN_PHASE_MARGIN_DEG:g} deg on the '
             'linearised loop, stable runs, the interior optimum of the mean detuning standard '
             'deviation) on '
             f'the training seeds {", ".join(map(str, meta["training_seeds"]))}; scored on the '
             f'{len(meta["scoring_seeds"])} seeds {meta["scoring_seeds"][0]}..'
             f'{meta["scoring_seeds"][-1]}, {meta["duration_s"]:g} s runs, metrics over '
             f't >= {meta["settle_s"]:g} s.  Cost: {meta["runs"]} runs of '
             f'{meta["duration_s"]:g} s and {meta["margins"]} linearised loops; the '
             f'{meta["tasks"]} tunings with their scoring took {meta["task_wall_s"] / 60:.1f} min '
             f'of worker time, a run from scratch about '
             f'{meta["task_wall_s"] / 60 / meta["workers"]:.0f} min on {meta["workers"]} worker '
             'processes at the load they ran at (module docstring: the measured wall times)'
             + (f'; this report\'s run took {meta["wall_s"] / 60:.1f} min, {meta["reused"]} of '
                f'the {meta["tasks"]} tunings kept from an earlier run' if meta['reused']
                else f'; this run took {meta["wall_s"] / 60:.1f} min') + '.', '',
             'Open loop (tuner off), the same scoring seeds: standard deviation '
             f'{_ms(meta["open_loop_sd_hz"])} Hz, RMS {_ms(meta["open_loop_rms_hz"])} Hz.  '
             'Every closed loop\'s detuning has a mean of '
             f'{meta["mean_range_hz"][0]:+.2f} .. {meta["mean_range_hz"][1]:+.2f} Hz over the '
             'window: the calibration errors of the forward coupler bias the LLRF\'s detuning '
             'estimate (`measurement.calibration_bias_hz`, -1.72 Hz with the defaults) and a '
             'tuner that drives the estimate to zero leaves the true detuning at minus it.  '
             'That offset is the same for every controller fed the estimate, so the tuning and '
             'the comparisons use the detuning\'s standard deviation about its mean over the '
             'window (the mean is in the second table, the RMS about zero in the JSON).', '',
             '## Detuning standard deviation [Hz], mean +- sd over the scoring seeds', '']
    head = '| controller | ' + ' | '.join(f'{d} us' for d in delays) + ' |'
    lines += [head, '|' + '---|' * (len(delays) + 1)]
    for n, r in results.items():
        lines.append(f'| {FAMILIES[n][0]} (tuned) | '
                     + ' | '.join(_cell(r[d]['summary']) for d in delays) + ' |')
    for n, r in results.items():
        if n in PAPER_POINT:
            lines.append(f'| {FAMILIES[n][0]}, the paper\'s gains | '
                         + ' | '.join(_cell(r[d]['paper_summary']) for d in delays) + ' |')
    lines += ['', 'Peak detuning [Hz] / 80 Hz line amplitude [Hz] / mean detuning [Hz] of the '
              'tuned controllers, mean +- sd over the seeds (a slow integrator leaves part of the '
              'estimate\'s bias uncorrected within the 10 s, which lowers the mean):', '', head,
              '|' + '---|' * (len(delays) + 1)]
    for n, r in results.items():
        lines.append(f'| {FAMILIES[n][0]} | ' + ' | '.join(
            ' / '.join(_cell(r[d]['summary'], k).split(' (')[0]
                       for k in ('detuning_peak_hz', 'line_amplitude_hz', 'detuning_mean_hz'))
            if r[d]['summary'] and 'detuning_peak_hz' in r[d]['summary']
            else _cell(r[d]['summary']) for d in delays) + ' |')
    lines += ['', '## The tuned gains', '',
              'The tuned point, its gain and phase margins, whether it is interior to its '
              '(extended) grid, and how many points the tuning evaluated.', '',
              head, '|' + '---|' * (len(delays) + 1)]
    for n, r in results.items():
        lines.append(f'| {FAMILIES[n][0]} | ' + ' | '.join(_tuning_cell(r[d]) for d in delays)
                     + ' |')
    lines += ['', at_bound_line(results, delays)]
    lines += paper_margin_lines(results, delays)
    lines += comparison_lines(results, comp, delays)
    if REALTIME_US in delays:
        lines += ['', f'{REALTIME_US} us is the 114 us piezo delay plus the median ROS 2 tuner '
                  'latency measured in the real-time mode (112-139 us at 10 kHz, '
                  'docs/realtime.md), as a fixed delay; the measured latency jitters (p99 of '
                  'milliseconds), which this constant delay does not represent.']
    return lines + ['', '![standard deviation against delay](rms_vs_delay.png)', '']


def paper_margin_lines(results: dict, delays) -> list[str]:
    """The margins of the paper's gains under the rule."""
    lines = ['', 'The paper\'s gains under the rule (gain margin / phase margin of the '
             'linearised loop):', '']
    for n in PAPER_POINT:
        if n not in results:
            continue
        cells = []
        for d in delays:
            if not results[n][d]['paper']:
                continue
            m = results[n][d]['paper']['margins']
            if math.isnan(m['gain_margin_db']):
                cells.append(f'{d} us: {m["reason"]}')
                continue
            pm = ('' if math.isnan(m['phase_margin_deg'])
                  else f' / {m["phase_margin_deg"]:.1f} deg')
            cells.append(f'{d} us: {m["gain_margin_db"]:.2f} dB{pm}'
                         + (' (admissible)' if m['admissible'] else f' ({m["reason"]})'))
        lines.append(f'- {FAMILIES[n][0]} ({gains_text(PAPER_POINT[n])}): ' + '; '.join(cells))
    return lines


def _paper_pi_cell(results: dict, c: dict, d: int) -> str:
    """The paper's PI against the best: the paired difference, or why there is none."""
    if 'paper_pi_minus_best' in c:
        return _diff(c['paper_pi_minus_best'], 'x').split(': ', 1)[-1]
    ps = results.get('pi', {}).get(d, {}).get('paper_summary')
    return '-' if not ps else f'the paper\'s PI: {_cell(ps)}'


def at_bound_line(results: dict, delays) -> str:
    """How many tuned points lie at a bound of their grid, and which axes."""
    hits = [(n, d, a) for n, r in results.items() for d in delays if r[d]['tuning']['best']
            for a in r[d]['tuning']['at_bound']]
    total = sum(1 for r in results.values() for d in delays if r[d]['tuning']['best'])
    points = {(n, d) for n, d, _ in hits}
    axes = sorted({a.split('.')[-1] for _, _, a in hits})
    return (f'{len(points)} of the {total} tuned points lie at a bound of an axis'
            + (f' ({", ".join(axes)}): not interior, the least score is at the bound of the '
               'axis (`BOUNDS`)' if points else '') + '.')


def comparison_lines(results: dict, comp: dict, delays) -> list[str]:
    """The ranking per delay with the confidence intervals of its differences."""
    lines = ['', '## The best controller per delay, and its differences', '',
             'Differences of the detuning standard deviation over the scoring seeds, paired by '
             'seed: the mean '
             'of the per-seed differences +- the half width of its 95 % confidence interval '
             '(Student\'s t, 9 degrees of freedom).  "**inside the interval**": zero lies in '
             'it, so the ranking of that pair is not resolved by these seeds.', '',
             '| delay | best (sd [Hz]) | next best | next - best | paper\'s PI - best |',
             '|---|---|---|---|---|']
    for d in delays:
        c = comp[d]
        if not c['ranking']:
            lines.append(f'| {d} us | no controller stable on every seed | - | - | - |')
            continue
        b = c['ranking'][0]
        nxt = c['ranking'][1] if len(c['ranking']) > 1 else None
        bs = results[b][d]['summary'][SD.SCORE]
        lines.append(f'| {d} us | {FAMILIES[b][0]} ({_ms(bs)}) | '
                     + (FAMILIES[nxt][0] if nxt else '-') + ' | '
                     + _diff(c.get('next_minus_best'), 'next - best').split(': ', 1)[-1] + ' | '
                     + _paper_pi_cell(results, c, d) + ' |')
    lines += ['', 'Each tuned controller against the paper\'s gains of its family (paper - tuned; '
              'positive: the tuned point is better):', '']
    for n in PAPER_POINT:
        if n in results:
            lines.append(f'- {FAMILIES[n][0]}: ' + '; '.join(
                f'{d} us ' + (comp[d]['paper_minus_tuned'][n].text()
                              + ('' if comp[d]['paper_minus_tuned'][n].resolved
                                 else ' (**inside the interval**)')
                              if n in comp[d]['paper_minus_tuned'] else 'n/a (a run unstable)')
                for d in delays))
    return lines


def figure(results: dict, delays, path: Path, open_loop_sd_hz=None, duration_s: float = 10.0,
           seeds: int = 10) -> None:
    """Detuning standard deviation (mean +- sd over the scoring seeds) against the piezo delay of every tuned
    controller and of the paper's PI and ADRC gains, the open loop as reference; legend beside
    the axes."""
    # local: matplotlib (Agg backend) only when a figure is drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.8))
    for i, (n, r) in enumerate(results.items()):
        xs = [d for d in delays if r[d]['summary'] and SD.SCORE in r[d]['summary']]
        dx = (i - len(results) / 2) * 2.0          # side by side, so that the bars show
        ax.errorbar([d + dx for d in xs], [r[d]['summary'][SD.SCORE][0] for d in xs],
                    [r[d]['summary'][SD.SCORE][1] for d in xs], fmt='o-', capsize=2,
                    label=f'{FAMILIES[n][0]} (tuned)')
    for n, color in (('pi', 'grey'), ('adrc', 'black')):
        r = results.get(n)
        xs = [d for d in delays if r and r[d]['paper_summary']
              and SD.SCORE in r[d]['paper_summary']]
        if xs:
            ax.errorbar(xs, [r[d]['paper_summary'][SD.SCORE][0] for d in xs],
                        [r[d]['paper_summary'][SD.SCORE][1] for d in xs], fmt='x--',
                        color=color, capsize=2, label=f'{FAMILIES[n][0]}, the paper\'s gains')
    if open_loop_sd_hz is not None and math.isfinite(open_loop_sd_hz[0]):
        ax.axhline(open_loop_sd_hz[0], color='0.4', lw=1.0, ls='-.',
                   label=f'tuner open loop {open_loop_sd_hz[0]:.2f} Hz')
    ax.axvline(114, color='k', lw=0.6, ls=':', label='114 us: the paper\'s piezo delay')
    ax.axvline(REALTIME_US, color='tab:red', lw=0.6, ls=':',
               label=f'{REALTIME_US} us: 114 us + the median ROS 2 tuner latency')
    top = ax.get_ylim()[1]
    if open_loop_sd_hz is not None and math.isfinite(open_loop_sd_hz[0]):
        top = max(top, 1.08 * open_loop_sd_hz[0])        # the reference inside the axes
    ax.set_ylim(0.0, top)
    ax.set_xlabel('piezo transport delay [us]')
    ax.set_ylabel('detuning standard deviation, t >= 0.3 s [Hz]\nmean +- sd over the scoring seeds')
    ax.set_title('scenario 1 (RF PI), measurement chain: tuner controllers tuned by one rule, '
                 f'{seeds} scoring seeds of {duration_s:g} s', fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# the study


def _key(name: str, delay_us: int, cfg: dict) -> str:
    """The cache key of a tuning: its family, delay and settings."""
    label, fixed, axes = FAMILIES[name]
    raw = json.dumps([name, delay_us, fixed, axes, {k: BOUNDS[k] for k in axes}, MAX_RETREATS,
                      PAPER_POINT.get(name), {k: v for k, v in cfg.items()
                                              if k not in ('open_loop', 'open_loop_rows')}],
                     sort_keys=True, default=str)
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


def run_tasks(names, delays, cfg: dict, work: Path, workers: int) -> tuple[list[dict], int]:
    """Every (family, delay) tuning, those of the cache kept; (results, how many kept)."""
    cache = work / 'tasks'
    cache.mkdir(parents=True, exist_ok=True)
    kept, todo = [], []
    for n in names:
        for d in delays:
            f = cache / f'{n}_{d}us.json'
            hit = json.loads(f.read_text()) if f.is_file() else None
            if hit and hit.get('key') == _key(n, d, cfg):
                kept.append(hit['result'])
            else:
                todo.append((n, d, cfg))

    def done(r):
        (cache / f'{r["name"]}_{r["delay_us"]}us.json').write_text(json.dumps(
            {'key': _key(r['name'], r['delay_us'], cfg), 'result': r}, default=float))
        s = summary(r['tuned'])
        print(f'{FAMILIES[r["name"]][0]} at {r["delay_us"]} us: {gains_text(r["tuning"]["best"])}'
              f' -> {_cell(s)} Hz ({r["tuning"]["points"]} points, {r["wall_s"]:.0f} s)',
              flush=True)
    new = SD.parallel(family_task, todo, workers, done)
    return kept + new, len(kept)


def open_loop(work: Path, seeds: list[int], duration_s: float) -> dict[int, dict[str, float]]:
    """seed -> the open loop's detuning RMS and standard deviation [Hz]
    (``seeded.open_loop_rows``; kept in ``WORK/open_loop.json``)."""
    f = work / 'open_loop.json'
    key = [seeds, duration_s, SD.SETTLE_S, SD.SCORE]
    hit = json.loads(f.read_text()) if f.is_file() else None
    if hit and hit['key'] == key:
        return {int(k): v for k, v in hit['rows'].items()}
    ol = SD.open_loop_rows(base_scenario(0), seeds, duration_s)
    work.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps({'key': key, 'rows': ol}))
    return ol


def meta_of(tasks: list[dict], cfg: dict, wall: float, workers: int, reused: int) -> dict:
    """The report's header figures: the study's cost and the open loop."""
    runs = sum(len(t['tuned'] or []) + len(t['paper']['runs'] if t['paper'] else [])
               + sum(len(r.get('train_rms_hz', [])) for r in t['tuning']['rows']) for t in tasks)
    margins = sum(sum('gain_margin_db' in r for r in t['tuning']['rows']) + bool(t['paper'])
                  for t in tasks)
    means = [r['detuning_mean_hz'] for t in tasks for r in (t['tuned'] or []) if r['stable']]
    ol = [cfg['open_loop_rows'][s] for s in cfg['scoring_seeds']]
    return {k: v for k, v in cfg.items() if k not in ('open_loop', 'open_loop_rows')} | {
        'wall_s': wall, 'workers': workers, 'runs': runs + len(cfg['open_loop']),
        'margins': margins, 'tasks': len(tasks), 'reused': reused,
        'task_wall_s': sum(t['wall_s'] for t in tasks),
        'open_loop_rms_hz': tu.mean_sd([r['detuning_rms_hz'] for r in ol]),
        'open_loop_sd_hz': tu.mean_sd([r[SD.SCORE] for r in ol]),
        'mean_range_hz': [min(means), max(means)] if means else [math.nan, math.nan]}


def _jsonable(results: dict, comp: dict, delays) -> dict:
    res = {n: {'label': FAMILIES[n][0], 'fixed': FAMILIES[n][1], 'by_delay': {
        str(d): {k: r[d][k] for k in ('tuning', 'tuned', 'paper', 'summary', 'paper_summary',
                                      'wall_s')} for d in delays}} for n, r in results.items()}
    cmp = {str(d): {'ranking': c['ranking'],
                    **{k: c[k].as_dict() for k in ('next_minus_best', 'paper_pi_minus_best')
                       if k in c},
                    'paper_minus_tuned': {n: p.as_dict()
                                          for n, p in c['paper_minus_tuned'].items()}}
           for d, c in comp.items()}
    return {'results': res, 'comparisons': cmp}


def results_from_json(study: dict) -> dict:
    """name -> delay [us] -> result (as :func:`collect` gives it) from ``tuner_study.json``."""
    return {n: {int(d): x for d, x in r['by_delay'].items()}
            for n, r in study.get('results', {}).items()}


def tuned_point(study: dict, name: str, delay_us: int) -> dict | None:
    """The tuned gains of family ``name`` at ``delay_us`` from ``tuner_study.json`` (its parsed
    dict), or None."""
    r = study.get('results', {}).get(name, {}).get('by_delay', {}).get(str(delay_us))
    return r['tuning']['best'] if r and r['tuning']['best'] else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default='docs/tuner_study', help='report directory')
    ap.add_argument('--work', default='out/tuner_study', help='the kept tunings')
    ap.add_argument('--duration', type=float, default=SD.DURATION_S, help='simulated s per run')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--families', default=','.join(FAMILIES))
    ap.add_argument('--delays-us', default=','.join(str(d) for d in DELAYS_US))
    ap.add_argument('--training-seeds', default=','.join(map(str, SD.TRAINING_SEEDS)))
    ap.add_argument('--scoring-seeds', default=','.join(map(str, SD.SCORING_SEEDS)))
    args = ap.parse_args(argv)
    args.training_seeds = [int(x) for x in args.training_seeds.split(',')]
    args.scoring_seeds = [int(x) for x in args.scoring_seeds.split(',')]
    if set(args.training_seeds) & set(args.scoring_seeds):
        ap.error('the training and the scoring seeds must differ')
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    delays = [int(x) for x in args.delays_us.split(',')]
    names = args.families.split(',')
    t0 = time.perf_counter()
    cfg = settings(args)
    cfg['open_loop_rows'] = open_loop(work, args.training_seeds + args.scoring_seeds,
                                      args.duration)
    cfg['open_loop'] = {k: r['detuning_rms_hz'] for k, r in cfg['open_loop_rows'].items()}
    tasks, reused = run_tasks(names, delays, cfg, work, args.workers)
    wall = time.perf_counter() - t0
    results = collect(tasks)
    comp = compare(results, delays)
    meta = meta_of(tasks, cfg, wall, args.workers, reused) | {'delays_us': delays}
    figure(results, delays, out / 'rms_vs_delay.png', meta['open_loop_sd_hz'], args.duration,
           len(args.scoring_seeds))
    (out / 'tuner_study.md').write_text('\n'.join(report_lines(results, comp, delays, meta))
                                        + '\n')
    (out / 'tuner_study.json').write_text(json.dumps({'meta': meta, **_jsonable(
        results, comp, delays)}, indent=1, default=float))
    print(f'wrote {out / "tuner_study.md"}, {out / "rms_vs_delay.png"} '
          f'({meta["runs"]} runs, {wall:.0f} s)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""The non-collocated study: the zeros of the piezo path for sign patterns of the modal piezo
couplings and for a mode the piezo barely reaches, and where each tuner controller loses
stability or performance.

    .venv/bin/python -m virtual_cavity.analysis.noncollocated --out docs/noncollocated

Patterns: the 16 sign combinations of the piezo couplings of the four listed (microphonics-
driven) modes, magnitudes as configured and at 3 and 10 times them ("x 3": a modal path
comparable with the quasi-static one; the model's own signs are -, +, -, +), and the model's
signs with the coupling of mode 3 (171.7 Hz, the largest share of the microphonics) scaled by
0.3, 0.1 and 0 (a mode the piezo barely reaches: it cannot be damped, only its neighbourhood
reshaped).  The 16 unlisted modes keep their couplings.

For each pattern: the zeros of the continuous piezo path below 260 Hz (without the delay: the
delay adds no finite zeros) from the pencil ``[[A, B], [C, 0]]`` (scipy's generalised
eigenvalues), each with its frequency and damping, and whether it lies right of the imaginary
axis (non-minimum phase); *interlaced* (the collocated signature) means that the modal poles and
the zeros alternate along the axis, which they do when every modal coupling has the sign of the
quasi-static path.

The controllers: the paper's PI and every family of the comparison study with its gains tuned
there at 114 us (``docs/tuner_study/tuner_study.json``: the rule of ``analysis/tuning.py``,
tuned on the training seeds); they are not tuned again per pattern (the patterns are the plant
the tuning did not know).  For each controller and pattern, on the default measurement chain
of ``config/plant.yaml``:

- the linearised loop (``loop_analysis.tuner_loop``): stable or not, its gain and phase margins
  and whether they pass the tuning rule (>= 5.65 dB, >= 30 deg), for all 51 patterns;
- runs of 10 s on the 10 scoring seeds 1..10 (the tuning's training seeds excluded) for the
  patterns of :func:`run_patterns` (the model's, all couplings of the quasi-static sign, all
  opposite, and mode 3 not reached at all): the detuning's standard deviation (``seeded.SCORE``:
  the estimate's calibration offset is no controller's merit) as mean +- sd over the seeds, and
  each pattern's difference to the model's pattern, paired by seed, with its 95 % confidence
  interval.  A linearly unstable loop is not run.

Cost (2 cores shared with other work): a 10 s run 2-4 s, a loop's margins 1-3 s.  Runs of every
one of the 51 patterns would be 4080 runs (3-4 h), so the runs cover the 4 patterns above (320
runs: with the 408 linearised loops about 20 min) and the 3 x / 10 x, the other sign patterns
and mode 3 at 0.3 and 0.1 are judged on the linearised loop alone (it is exact for the loop's
stability; a run adds the piezo limits).  The report states the wall time.

Writes ``OUT/noncollocated.md``, ``OUT/noncollocated.json`` and ``OUT/noncollocated.png``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.linalg import eig

from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import tuner_study as TS
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.sim.config import load_scenario

MODES = 4
REACH = (0.3, 0.1, 0.0)
#: the couplings of modes 1-4 also at 3 and 10 times their magnitude: a stronger modal path
SCALES = (1.0, 3.0, 10.0)
PARAM = '/**.mechanics.piezo_hz_per_v'


def patterns(base_kp: list[float]) -> list[tuple[str, list[float]]]:
    """(label, couplings) of every pattern (module notes)."""
    out = []
    mags = [abs(x) for x in base_kp[:MODES]]
    for scale in SCALES:
        for signs in itertools.product((-1.0, 1.0), repeat=MODES):
            kp = [s * m * scale for s, m in zip(signs, mags)] + list(base_kp[MODES:])
            label = ''.join('+' if s > 0 else '-' for s in signs)
            out.append((label if scale == 1.0 else f'{label} x {scale:g}', kp))
    own = ''.join('+' if x > 0 else '-' for x in base_kp[:MODES])
    for r in REACH:
        kp = list(base_kp)
        kp[2] = base_kp[2] * r
        out.append((f'{own}, mode 3 x {r:g}', kp))
    return out


def path_zeros(sc, kp: list[float], f_max_hz: float = 260.0) -> list[complex]:
    """Finite zeros [rad/s] of the continuous piezo path (modes + quasi-static, no delay) with
    ``|s| < 2 pi f_max_hz``."""
    m, pz = sc.plant.mechanics, sc.plant.piezo
    n = len(m.omega_n_rad_s)
    nx = 2 * n + 1
    a = np.zeros((nx, nx))
    b = np.zeros((nx, 1))
    c = np.zeros((1, nx))
    for i, (w, z, k) in enumerate(zip(m.omega_n_rad_s, m.damping_ratio, kp)):
        a[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[0.0, 1.0], [-w * w, -2 * z * w]]
        b[2 * i + 1, 0] = w * w * k
        c[0, 2 * i] = 1.0
    wc = 2 * math.pi * pz.corner_hz
    a[-1, -1] = -wc
    b[-1, 0] = pz.static_hz_per_v * wc
    c[0, -1] = 1.0
    top = np.block([[a, b], [c, np.zeros((1, 1))]])
    bottom = np.zeros_like(top)
    bottom[:nx, :nx] = np.eye(nx)
    vals = eig(top, bottom, right=False)
    fin = [complex(v) for v in vals if np.isfinite(v) and abs(v) < 2 * math.pi * f_max_hz]
    return sorted(fin, key=lambda s: abs(s))


def describe_zeros(zs: list[complex], sc) -> dict:
    up = [z for z in zs if z.imag > 0]
    rhp = [z for z in up if z.real > 0]
    poles = sorted(sc.plant.mechanics.omega_n_rad_s[:MODES])
    fz = sorted(abs(z) / (2 * math.pi) for z in up)
    fp = [w / (2 * math.pi) for w in poles]
    # collocated: zero below every pole, interlaced: z1 < p1 < z2 < p2 ...
    seq = sorted([(f, 'z') for f in fz] + [(f, 'p') for f in fp])
    kinds = ''.join(k for _, k in seq)
    modal = kinds[:kinds.rfind('p') + 2]          # up to the zero after the last modal pole
    return {'zeros_hz': [round(f, 1) for f in fz],
            'zero_damping': [round(-z.real / abs(z), 5) for z in sorted(up, key=abs)],
            'rhp_zeros': len(rhp), 'sequence': kinds,
            'interlaced': 'pp' not in modal and 'zz' not in modal}




def controllers(study_json: Path) -> dict[str, dict]:
    """name -> {'label', 'set': the overrides of the controller}: the paper's PI and every
    family tuned at 114 us by the comparison study."""
    data = json.loads(study_json.read_text()) if study_json.is_file() else {}
    out = {'pi_paper': {'label': 'PI, the paper\'s gains', 'set': {
        'tuner_node.algorithm': 'pi', 'tuner_node.kp': 0.55, 'tuner_node.ki': 20.0}}}
    for name, (label, fixed, _) in TS.FAMILIES.items():
        best = TS.tuned_point(data, name, 114)
        if best:
            out[name] = {'label': f'{label} (tuned at 114 us)', 'set': {**fixed, **best}}
    return out


def run_patterns(pats) -> list[int]:
    """The indices of the patterns that are run on the seeds (module notes)."""
    labels = [p[0] for p in pats]
    own = own_label(pats)
    want = [own, '+' * MODES, '-' * MODES, f'{own}, mode 3 x 0']
    return [labels.index(w) for w in want if w in labels]


def own_label(pats) -> str:
    """The model's own signs of modes 1-4 ('-+-+'): those of the mode-3 patterns (the last)."""
    return pats[-1][0].split(',')[0]


def scenario_of(base, ctrl_set: dict, kp: list[float]):
    """``base`` with a controller's overrides and the couplings ``kp``."""
    return SD.with_overrides(base, {**ctrl_set, PARAM: kp}, 'non-collocated')


def linear_task(i: int, kp: list[float], ctrls: dict) -> dict:
    """Pattern ``i``: every controller's linearised loop under the rule."""
    base = load_scenario(1)
    out = {}
    for n, c in ctrls.items():
        m = SD.admissibility(scenario_of(base, c['set'], kp))
        loop = SD.linear_loop(scenario_of(base, c['set'], kp))
        out[n] = m | {'stable': bool(loop.stable), 'spectral_radius': loop.spectral_radius}
    return {'pattern': i, 'cells': out}


def run_task(name: str, i: int, ctrl_set: dict, kp: list[float], cfg: dict) -> dict:
    """Controller ``name`` on pattern ``i``: its runs on the scoring seeds."""
    sc = scenario_of(load_scenario(1), ctrl_set, kp)
    return {'name': name, 'pattern': i,
            'runs': SD.run_seeds(sc, cfg['seeds'], cfg['duration_s'], SD.SETTLE_S,
                                 cfg['open_loop'])}


def report_from_json(out: Path) -> None:
    """Rewrite the report and the figure of ``OUT/noncollocated.json`` (no run)."""
    d = json.loads((out / 'noncollocated.json').read_text())
    base = load_scenario(1)
    pats = patterns(list(base.plant.mechanics.piezo_hz_per_v))
    labels = [p[0] for p in pats]
    if labels != [p['label'] for p in d['patterns']]:
        raise ValueError(f'{out / "noncollocated.json"}: its patterns are not the module\'s')
    keys = ('zeros_hz', 'zero_damping', 'rhp_zeros', 'sequence', 'interlaced')
    zinfo = [{k: p[k] for k in keys} for p in d['patterns']]
    c = d['controllers']
    ctrls = {n: {'label': x['label'], 'set': x['set']} for n, x in c.items()}
    linear = {n: x['cells'] for n, x in c.items()}
    runs = {n: {labels.index(k): v for k, v in x['runs'].items()} for n, x in c.items()}
    write_report(out, pats, zinfo, ctrls, linear, runs, d['meta'])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default='docs/noncollocated')
    ap.add_argument('--report-only', action='store_true',
                    help='rewrite the report and figure of OUT/noncollocated.json, no run')
    ap.add_argument('--study', default='docs/tuner_study/tuner_study.json')
    ap.add_argument('--duration', type=float, default=SD.DURATION_S)
    ap.add_argument('--seeds', default=','.join(map(str, SD.SCORING_SEEDS)))
    ap.add_argument('--workers', type=int, default=2)
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.report_only:
        report_from_json(out)
        return 0
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = load_scenario(1)
    pats = patterns(list(base.plant.mechanics.piezo_hz_per_v))
    zinfo = [describe_zeros(path_zeros(base, kp), base) for _, kp in pats]
    ctrls = controllers(Path(args.study))
    seeds = [int(x) for x in args.seeds.split(',')]
    ol = SD.open_loop_rows(base, seeds, args.duration)
    cfg = {'seeds': seeds, 'duration_s': args.duration,
           'open_loop': {k: r['detuning_rms_hz'] for k, r in ol.items()}}
    lin = SD.parallel(linear_task, [(i, kp, ctrls) for i, (_, kp) in enumerate(pats)],
                      args.workers)
    linear = {n: [lin[i]['cells'][n] for i in range(len(pats))] for n in ctrls}
    todo = [(n, i, ctrls[n]['set'], pats[i][1], cfg) for n in ctrls for i in run_patterns(pats)
            if linear[n][i]['stable']]
    done = SD.parallel(run_task, todo, args.workers, lambda r: print(
        f'{ctrls[r["name"]]["label"]}, {pats[r["pattern"]][0]}: '
        f'{_runs_cell(summary(r["runs"]))}', flush=True))
    runs = {n: {} for n in ctrls}
    for r in done:
        runs[r['name']][r['pattern']] = r['runs']
    wall = time.perf_counter() - t0
    meta = {'seeds': seeds, 'duration_s': args.duration, 'wall_s': wall,
            'workers': args.workers, 'runs': len(done) * len(seeds) + len(seeds),
            'loops': len(pats) * len(ctrls),
            'open_loop_rms_hz': tu.mean_sd([cfg['open_loop'][s] for s in seeds]),
            'open_loop_sd_hz': tu.mean_sd([ol[s][SD.SCORE] for s in seeds])}
    write_report(out, pats, zinfo, ctrls, linear, runs, meta)
    print(f'wrote {out / "noncollocated.md"} ({meta["runs"]} runs, {wall:.0f} s)')
    return 0


def scale_of(label: str) -> float:
    """The coupling magnitude factor of a pattern label ('-+-+ x 3' -> 3)."""
    if ' x ' in label and 'mode' not in label:
        return float(label.rsplit(' x ', 1)[1])
    return 1.0


def summary(runs: list[dict] | None) -> dict | None:
    """Mean +- sd of ``seeded.SCORE`` (the detuning's standard deviation) and of the RMS over
    the seeds (every run stable), the stable count."""
    if not runs:
        return None
    ok = [r for r in runs if r['stable']]
    out = {'runs': len(runs), 'stable': len(ok),
           'statuses': sorted({r['status'] for r in runs if not r['stable']})}
    if len(ok) == len(runs):
        for k in (SD.SCORE, 'detuning_rms_hz'):
            out[k] = tu.mean_sd([r[k] for r in runs])
    return out


def _runs_cell(s: dict | None) -> str:
    if s is None:
        return 'not run (linear loop unstable)'
    if SD.SCORE not in s:
        return f'{s["stable"]} of {s["runs"]} stable ({", ".join(s["statuses"])})'
    return f'{s[SD.SCORE][0]:.3f} +- {s[SD.SCORE][1]:.3f}'


def _linear_cell(x: dict) -> str:
    if not x['stable']:
        return f'**unstable** (rho {x["spectral_radius"]:.6f})'
    pm = '' if math.isnan(x['phase_margin_deg']) else f' / {x["phase_margin_deg"]:.0f} deg'
    return f'{x["gain_margin_db"]:.1f} dB{pm}' + ('' if x['admissible'] else ' (below the rule)')


def score_of(runs: list[dict]) -> list[float]:
    """``seeded.SCORE`` of the runs [Hz], in seed order."""
    return [r[SD.SCORE] for r in sorted(runs, key=lambda r: r['seed'])]


def differences(pats, runs: dict) -> dict:
    """name -> pattern index -> (that pattern - the model's) paired over the seeds."""
    own = [p[0] for p in pats].index(own_label(pats))
    out: dict = {}
    for n, by in runs.items():
        ref = summary(by.get(own))
        out[n] = {}
        for i, rs in by.items():
            s = summary(rs)
            if i != own and ref and s and SD.SCORE in ref and SD.SCORE in s:
                out[n][i] = tu.paired_difference(score_of(rs), score_of(by[own]))
    return out


def write_report(out: Path, pats, zinfo, ctrls, linear, runs, meta) -> None:
    names = list(ctrls)
    lines = ['# The non-collocated piezo: sign patterns of the modal couplings', '',
             'Generated by `.venv/bin/python -m virtual_cavity.analysis.noncollocated --out '
             'docs/noncollocated` (module docstring: the method and the cost).  Scenario 1, the '
             'default measurement chain; the controllers: the paper\'s PI and every family tuned '
             'at 114 us by `docs/tuner_study/` (the rule of `analysis/tuning.py`).  Signs: of '
             'the piezo couplings of modes 1-4 (41.7, 93.7, 171.7, 193.5 Hz; the quasi-static '
             f'path is +); the model is "{own_label(pats)}".  Zeros: the path\'s zeros below 260 Hz '
             '(frequency [Hz]), "RHP" the number right of the imaginary axis (non-minimum phase), '
             '"order" the sequence of zeros (z) and the four modal poles (p) by frequency.  '
             f'{meta["loops"]} linearised loops, {meta["runs"]} runs of {meta["duration_s"]:g} s '
             f'on the seeds {meta["seeds"][0]}..{meta["seeds"][-1]} ({len(meta["seeds"])}); '
             f'wall time {meta["wall_s"] / 60:.1f} min on {meta["workers"]} worker processes.  '
             'Open loop over the same seeds: standard deviation '
             f'{meta["open_loop_sd_hz"][0]:.3f} +- {meta["open_loop_sd_hz"][1]:.3f} Hz (RMS '
             f'{meta["open_loop_rms_hz"][0]:.3f} +- {meta["open_loop_rms_hz"][1]:.3f} Hz).', '',
             '## The linearised loop per pattern', '',
             'Gain margin [dB] / phase margin [deg] of the linearised loop (the phase margin is '
             'not computed when the gain margin already fails the rule); "(below the rule)": '
             'stable, but short of 5.65 dB or 30 deg.', '']
    lines.append('| pattern | zeros [Hz] | RHP | order | ' + ' | '.join(
        ctrls[n]['label'] for n in names) + ' |')
    lines.append('|' + '---|' * (4 + len(names)))
    for i, (label, _) in enumerate(pats):
        z = zinfo[i]
        lines.append(f'| {label} | {", ".join(f"{f:g}" for f in z["zeros_hz"])} | '
                     f'{z["rhp_zeros"]} | {z["sequence"]} | '
                     + ' | '.join(_linear_cell(linear[n][i]) for n in names) + ' |')
    lines += run_lines(pats, ctrls, runs) + summary_lines(pats, zinfo, ctrls, linear)
    (out / 'noncollocated.md').write_text('\n'.join(lines) + '\n')
    diffs = differences(pats, runs)
    (out / 'noncollocated.json').write_text(json.dumps({
        'meta': meta,
        'patterns': [{'label': p[0], 'couplings_hz_per_v': p[1][:MODES], **zinfo[i]}
                     for i, p in enumerate(pats)],
        'controllers': {n: {'label': ctrls[n]['label'], 'set': ctrls[n]['set'],
                            'cells': linear[n],
                            'runs': {pats[i][0]: rs for i, rs in runs[n].items()},
                            'minus_model': {pats[i][0]: d.as_dict()
                                            for i, d in diffs[n].items()}}
                        for n in names}}, indent=1, default=float))
    figure([p[0] for p in pats], [ctrls[n]['label'] for n in names],
           [linear[n] for n in names], out / 'noncollocated.png')


def run_lines(pats, ctrls, runs) -> list[str]:
    """The runs on the seeds: the detuning's standard deviation per pattern, and the difference
    to the model's pattern."""
    idx = sorted({i for by in runs.values() for i in by})
    diffs = differences(pats, runs)
    lines = ['', '## Runs on the seeds', '',
             'Detuning standard deviation [Hz] over t >= 0.3 s (about its mean: the estimate\'s '
             'calibration offset is the same for every controller), mean +- sd over the seeds; '
             'below it, that '
             f'pattern minus the model\'s ({own_label(pats)}), paired by seed, +- the half width of its 95 % '
             'confidence interval ("**inside the interval**": zero lies in it, the difference '
             'is not resolved by these seeds).', '',
             '| controller | ' + ' | '.join(pats[i][0] for i in idx) + ' |',
             '|' + '---|' * (len(idx) + 1)]
    for n in ctrls:
        cells = []
        for i in idx:
            c = _runs_cell(summary(runs[n].get(i)))
            d = diffs[n].get(i)
            if d is not None:
                c += f'<br>{d.text()}' + ('' if d.resolved else ' **inside the interval**')
            cells.append(c)
        lines.append(f'| {ctrls[n]["label"]} | ' + ' | '.join(cells) + ' |')
    return lines


def summary_lines(pats, zinfo, ctrls, linear) -> list[str]:
    """Per controller: the patterns (of 16 per magnitude) with a stable linearised loop and
    those that pass the rule; across controllers: stability against minimum phase."""
    lines = ['', '## Where each controller loses stability', '',
             'Per coupling magnitude, the sign patterns (of 16) with which the controller\'s '
             'linearised loop is stable, and (after the slash) those whose margins pass the '
             'tuning rule; of the 32 patterns at 3 x and 10 x, those on which the loop is stable '
             'exactly when the path is minimum phase; the weakly reached mode 3.', '',
             '| controller | x 1 | x 3 | x 10 | stable = minimum phase (x 3, x 10) | '
             'mode 3 x 0.3; 0.1; 0 |', '|---|---|---|---|---|---|']
    idx = {p[0]: i for i, p in enumerate(pats)}
    strong = [i for i in range(len(pats)) if scale_of(pats[i][0]) > 1.0]
    for n in ctrls:
        xs = linear[n]
        cells = []
        for scale in SCALES:
            suffix = '' if scale == 1.0 else f' x {scale:g}'
            ii = [i for lab, i in idx.items() if lab.endswith(suffix)
                  and len(lab) == MODES + len(suffix)]
            cells.append(f'{sum(xs[i]["stable"] for i in ii)} / '
                         f'{sum(xs[i]["admissible"] for i in ii)}')
        reach = '; '.join(_linear_cell(xs[idx[f'{own_label(pats)}, mode 3 x {r:g}']])
                          for r in REACH)
        agree = sum(xs[i]['stable'] == (zinfo[i]['rhp_zeros'] == 0) for i in strong)
        lines.append(f'| {ctrls[n]["label"]} | ' + ' | '.join(cells)
                     + f' | {agree} of {len(strong)} | {reach} |')
    every = [all(linear[n][i]['stable'] for n in ctrls) for i in range(len(pats))]
    none = [not any(linear[n][i]['stable'] for n in ctrls) for i in range(len(pats))]
    mp = [zinfo[i]['rhp_zeros'] == 0 for i in range(len(pats))]
    return lines + [
        '', f'Every controller\'s linearised loop stable: {sum(every)} of {len(pats)} patterns; '
        f'none stable: {sum(none)}; mixed: {len(pats) - sum(every) - sum(none)}.  Minimum phase '
        f'(no zero right of the imaginary axis below 260 Hz): {sum(mp)} patterns.', '',
        '![gain margin per pattern](noncollocated.png)', '']


def figure(pattern_labels, controller_labels, cells, path) -> None:
    """The linearised loop's gain margin [dB] of every controller (rows) on every coupling
    pattern (columns), 'U' where it is unstable, '*' where its margins fail the tuning rule;
    the whole tick labels inside the PNG."""
    # local: matplotlib (Agg backend) only when a figure is drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 6))
    grid = np.array([[c['gain_margin_db'] if c['stable'] else np.nan for c in row]
                     for row in cells])
    im = ax.imshow(grid, aspect='auto', cmap='viridis', interpolation='nearest')
    for j, row in enumerate(cells):
        for i, c in enumerate(row):
            mark = 'U' if not c['stable'] else ('' if c['admissible'] else '*')
            if mark:
                ax.text(i, j, mark, ha='center', va='center', color='red', fontsize=9,
                        fontweight='bold')
    ax.set_xticks(range(len(pattern_labels)))
    ax.set_xticklabels(pattern_labels, rotation=70, fontsize=7)
    ax.set_yticks(range(len(controller_labels)))
    ax.set_yticklabels(controller_labels, fontsize=7)
    ax.set_xlabel('signs of the piezo couplings of modes 1-4 (x 3, x 10: their magnitude '
                  'times 3, 10; mode 3 x f: mode 3 weakly reached)', fontsize=8)
    fig.colorbar(im, ax=ax, label='gain margin of the linearised loop [dB] '
                 '(U: unstable, *: below the tuning rule)')
    ax.set_title('scenario 1 (RF PI), measurement chain: tuner controllers (tuned at 114 us; '
                 'the paper\'s PI)\nover the sign patterns of the modal piezo couplings',
                 fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches='tight')
    plt.close(fig)


if __name__ == '__main__':
    raise SystemExit(main())

"""The non-collocated study: the zeros of the piezo path for sign patterns of the modal piezo
couplings and for a mode the piezo barely reaches, and where each tuner controller loses
stability or performance, checked by a sweep.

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

For each tuner controller, with its gains tuned at 114 us by the comparison study
(``docs/tuner_study/tuner_study.json``; the paper's PI as it is): the linearised loop
(``loop_analysis.tuner_loop``: stable or not, the critical gain factor) and a sweep over the
patterns on the recorded disturbance of the comparison study (detuning RMS, status).  Writes
``OUT/noncollocated.md``, ``OUT/noncollocated.json`` and ``OUT/noncollocated.png``.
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

from virtual_cavity.analysis import tuner_study as TS
from virtual_cavity.analysis.loop_analysis import critical_gain_factor, tuner_loop
from virtual_cavity.sim import sweep as S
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
    """name -> {'label', 'set': the overrides of the controller}."""
    data = json.loads(study_json.read_text())['results'] if study_json.is_file() else {}
    out = {'pi_paper': {'label': 'PI, the paper\'s gains', 'set': {
        'tuner_node.algorithm': 'pi', 'tuner_node.kp': 0.55, 'tuner_node.ki': 20.0}}}
    for name, (label, fixed, grid) in TS.FAMILIES.items():
        best = data.get(name, {}).get('best', {}).get('114')
        if not best:
            continue
        gains = {k: best[k] for k in grid}
        out[name] = {'label': f'{label} (tuned at 114 us)', 'set': {**fixed, **gains}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default='docs/noncollocated')
    ap.add_argument('--work', default='out/noncollocated')
    ap.add_argument('--study', default='docs/tuner_study/tuner_study.json')
    ap.add_argument('--duration', type=float, default=1.0)
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--scheduler', default=None)
    args = ap.parse_args(argv)
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    bag = TS.record_disturbance(Path('out/tuner_study'), args.duration)
    base = load_scenario(1)
    pats = patterns(list(base.plant.mechanics.piezo_hz_per_v))
    zinfo = [describe_zeros(path_zeros(base, kp), base) for _, kp in pats]
    ctrls = controllers(Path(args.study))
    t0 = time.perf_counter()
    cells: dict[str, list[dict]] = {}
    for name, c in ctrls.items():
        raw = {'scenario': 1, 'set': {'/**.microphonics.source': 'bag',
                                      '/**.microphonics.bag_path': str(bag), **c['set']},
               'duration_s': args.duration, 'settle_s': 0.3,
               'parameters': {PARAM: {'values': [kp for _, kp in pats]}}, 'maps': []}
        spec = S.spec_from_mapping(raw, f'non-collocated: {c["label"]}')
        S.run_sweep(spec, work / name, workers=args.workers, scheduler=args.scheduler)
        rows = {int(r['point']): r for r in S.read_table(work / name / 'results.csv')}
        res = []
        for i, (label, kp) in enumerate(pats):
            r = rows[i]
            sc = S.apply_overrides(base, {'/**.microphonics.source': 'bag',
                                          '/**.microphonics.bag_path': str(bag),
                                          **c['set'], PARAM: kp}, 'non-collocated')
            loop = tuner_loop(sc)
            g = (critical_gain_factor(loop.plant, loop.controller, k_max=64.0, rel_tol=1e-3)
                 if loop.stable else 0.0)
            res.append({'status': r['status'], 'rms_hz': r['detuning_rms_hz'],
                        'linear_stable': bool(loop.stable), 'gain_factor': g,
                        'spectral_radius': loop.spectral_radius})
        cells[name] = res
        print(f'{c["label"]}: ' + ' '.join(
            ('U' if x['status'] != 'completed' else ('u' if not x['linear_stable'] else
                                                    f'{x["rms_hz"]:.2f}')) for x in res))
    wall = time.perf_counter() - t0
    write_report(out, pats, zinfo, ctrls, cells, wall)
    return 0


def scale_of(label: str) -> float:
    """The coupling magnitude factor of a pattern label ('-+-+ x 3' -> 3)."""
    if ' x ' in label and 'mode' not in label:
        return float(label.rsplit(' x ', 1)[1])
    return 1.0


def _cell(x: dict) -> str:
    if x['status'] != 'completed':
        return f'**unstable** (run: {x["status"]})'
    if not x['linear_stable']:
        return f'{x["rms_hz"]:.3f}, **linear loop unstable** (rho {x["spectral_radius"]:.6f})'
    gm = 20 * math.log10(x['gain_factor']) if x['gain_factor'] > 0 else -math.inf
    return f'{x["rms_hz"]:.3f} ({gm:.1f} dB)'


def write_report(out: Path, pats, zinfo, ctrls, cells, wall) -> None:
    names = list(ctrls)
    lines = ['# The non-collocated piezo: sign patterns of the modal couplings', '',
             'Generated by `.venv/bin/python -m virtual_cavity.analysis.noncollocated --out '
             'docs/noncollocated` (module docstring: the method).  Same recorded disturbance as '
             '`docs/tuner_study/`, 1 s runs, detuning RMS over t >= 0.3 s; in brackets the gain '
             'margin of the linearised loop (20 log10 of the critical gain factor).  Signs: '
             'of the piezo couplings of modes 1-4 (41.7, 93.7, 171.7, 193.5 Hz; the quasi-static '
             'path is +); the model is "-+-+".  Zeros: the path\'s zeros below 260 Hz '
             '(frequency [Hz]), "RHP" the number right of the imaginary axis (non-minimum phase), '
             '"order" the sequence of zeros (z) and the four modal poles (p) by frequency.  '
             f'{len(pats) * len(names)} runs and linear loops in {wall:.0f} s.', '']
    lines.append('| pattern | zeros [Hz] | RHP | order | ' + ' | '.join(
        ctrls[n]['label'] for n in names) + ' |')
    lines.append('|' + '---|' * (4 + len(names)))
    for i, (label, _) in enumerate(pats):
        z = zinfo[i]
        lines.append(f'| {label} | {", ".join(f"{f:g}" for f in z["zeros_hz"])} | '
                     f'{z["rhp_zeros"]} | {z["sequence"]} | '
                     + ' | '.join(_cell(cells[n][i]) for n in names) + ' |')
    # summary per controller
    lines += ['', '## Where each controller loses stability or performance', '',
              'Stable: the run completed and the linearised loop is stable.  Per coupling '
              'magnitude, the sign patterns (of 16) with which the controller stays stable; RMS '
              'over the stable patterns of the configured magnitude (x 1), worst and best; the '
              'model\'s own pattern and the weakly reached mode 3.', '',
              '| controller | stable x 1 | stable x 3 | stable x 10 | RMS x 1: worst / best '
              '[Hz] | model (-+-+) | mode 3 x 0.3 / 0.1 / 0 |', '|---|---|---|---|---|---|---|']
    idx = {p[0]: i for i, p in enumerate(pats)}

    def ok(x):
        return x['status'] == 'completed' and x['linear_stable']

    for n in names:
        xs = cells[n]
        by_scale = {}
        for scale in SCALES:
            suffix = '' if scale == 1.0 else f' x {scale:g}'
            good = [lab[:MODES] for lab, i in idx.items() if lab.endswith(suffix)
                    and len(lab) == MODES + len(suffix) and ok(xs[i])]
            by_scale[scale] = good
        ones = [(xs[idx[lab]]['rms_hz'], lab) for lab in by_scale[1.0]]
        worst, best = (max(ones), min(ones)) if ones else ((math.nan, '-'), (math.nan, '-'))

        def show(g):
            return f'{len(g)}' if len(g) in (0, 16) else f'{len(g)}: {", ".join(g)}'

        reach = ' / '.join(_cell(xs[idx[f'-+-+, mode 3 x {r:g}']]).split(' (')[0] for r in REACH)
        lines.append(f'| {ctrls[n]["label"]} | {show(by_scale[1.0])} | {show(by_scale[3.0])} | '
                     f'{show(by_scale[10.0])} | {worst[0]:.3f} ({worst[1]}) / {best[0]:.3f} '
                     f'({best[1]}) | {_cell(xs[idx["-+-+"]])} | {reach} |')
    every = [all(ok(cells[n][i]) for n in names) for i in range(len(pats))]
    none = [not any(ok(cells[n][i]) for n in names) for i in range(len(pats))]
    mp = [zinfo[i]['rhp_zeros'] == 0 for i in range(len(pats))]
    strong = [i for i in range(len(pats)) if scale_of(pats[i][0]) > 1.0]
    follow = [i for i in strong if (every[i] and mp[i]) or (none[i] and not mp[i])]
    exceptions = [pats[i][0] for i in strong if i not in follow]
    lines += ['', f'Every controller stable: {sum(every)} of {len(pats)} patterns; none stable: '
              f'{sum(none)}; mixed: {len(pats) - sum(every) - sum(none)}.  Minimum phase (no zero '
              f'right of the imaginary axis below 260 Hz): {sum(mp)} patterns.  With the '
              'couplings at 3 x and 10 x, stable (for every controller) = minimum phase for '
              f'{len(follow)} of {len(strong)} patterns'
              + (f'; the exceptions, stable with a non-minimum-phase zero: '
                 f'{", ".join(exceptions)}' if exceptions else '') + '.', '',
              '![RMS per pattern](noncollocated.png)', '']
    (out / 'noncollocated.md').write_text('\n'.join(lines) + '\n')
    (out / 'noncollocated.json').write_text(json.dumps({
        'patterns': [{'label': p[0], 'couplings_hz_per_v': p[1][:MODES], **zinfo[i]}
                     for i, p in enumerate(pats)],
        'controllers': {n: {'label': ctrls[n]['label'], 'set': ctrls[n]['set'],
                            'cells': cells[n]} for n in names}}, indent=1, default=str))
    figure([p[0] for p in pats], [ctrls[n]['label'] for n in names],
           [cells[n] for n in names], out / 'noncollocated.png')


def figure(pattern_labels, controller_labels, cells, path) -> None:
    """The detuning RMS of every controller (rows) on every coupling pattern (columns), 'U'
    where the run or the linearised loop is unstable; the whole tick labels inside the PNG."""
    # local: matplotlib (Agg backend) only when a figure is drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 6))
    grid = np.array([[c['rms_hz'] if c['status'] == 'completed' and c['linear_stable']
                      else np.nan for c in row] for row in cells])
    im = ax.imshow(grid, aspect='auto', cmap='viridis', interpolation='nearest')
    for j, row in enumerate(cells):
        for i, c in enumerate(row):
            if not (c['status'] == 'completed' and c['linear_stable']):
                ax.text(i, j, 'U', ha='center', va='center', color='red', fontsize=9,
                        fontweight='bold')
    ax.set_xticks(range(len(pattern_labels)))
    ax.set_xticklabels(pattern_labels, rotation=70, fontsize=7)
    ax.set_yticks(range(len(controller_labels)))
    ax.set_yticklabels(controller_labels, fontsize=7)
    ax.set_xlabel('signs of the piezo couplings of modes 1-4 (x 3, x 10: their magnitude '
                  'times 3, 10; mode 3 x f: mode 3 weakly reached)', fontsize=8)
    fig.colorbar(im, ax=ax, label='detuning RMS [Hz] (U: unstable, run or linear loop)')
    ax.set_title('scenario 1 (RF PI): tuner controllers (tuned at 114 us; the paper\'s PI) over the '
                 'sign patterns of the modal piezo couplings', fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches='tight')
    plt.close(fig)


if __name__ == '__main__':
    raise SystemExit(main())

"""The tuner-controller comparison: every tuner controller on the same recorded disturbance, each
tuned by a sweep, with actuator delays from 0 to 500 us.

    .venv/bin/python -m virtual_cavity.analysis.tuner_study --out docs/tuner_study

1. The disturbance: scenario 1 is run in-process (seed 1) and recorded into a bag
   (``WORK/disturbance_bag``); every run of the study replays its microphonics part
   (``microphonics.source: bag``), so every controller faces the identical perturbation.
2. For every controller a grid of its gains (:data:`FAMILIES`) times the delays is one
   ``vcav sweep`` (:func:`virtual_cavity.sim.sweep.run_sweep`, ``WORK/<family>/results.csv``);
   the plant's ``piezo.delay_s`` is swept and the delay-aware controllers assume the plant's
   delay (``delay_source: plant``).  Each run is the scenario's CW start-up (ramp, tuner closed
   at 0.12 s) and the metrics window t >= 0.3 s, as ``vcav run`` and ``vcav paper``.
3. Per controller and delay the stable point of least detuning RMS is the tuned result; the
   paper's own gains (PI 0.55 V/Hz, 20 V/(Hz s); ADRC observer 50 Hz, kc 2 pi 50 Hz) are in
   the grids and reported too.

Writes ``OUT/tuner_study.md`` (the table, the best controller per delay and by how much),
``OUT/tuner_study.json`` and ``OUT/rms_vs_delay.png``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from virtual_cavity import logconfig
from virtual_cavity.analysis.loop_analysis import critical_gain_factor, tuner_loop
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import sweep as S
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.recording import BagSink

#: the 80 Hz line is in the disturbance; PI 0.55/20 and ADRC 50/50 Hz are the paper's
TWO_PI = 2.0 * math.pi
PI_GRID = {'tuner_node.kp': {'values': [0.2, 0.35, 0.55, 0.8, 1.2, 2.0, 3.0]},
           'tuner_node.ki': {'values': [5.0, 20.0, 80.0, 300.0, 1000.0, 3000.0]}}
ADRC_GRID = {'tuner_node.observer_pole_hz': {'values': [50.0, 100.0, 200.0, 300.0, 500.0, 700.0,
                                                        1000.0]},
             'tuner_node.adrc_kc_rad_s': {'values': [314.16, TWO_PI * 300, TWO_PI * 1000,
                                                     TWO_PI * 2000, TWO_PI * 4000]}}
#: a tuned point must keep this critical gain factor (3 dB gain margin) in the linearised loop
MIN_GAIN_FACTOR = math.sqrt(2.0)
FAMILIES = {
    'pi': ('PI', {'tuner_node.algorithm': 'pi'}, PI_GRID),
    'adrc': ('ADRC', {'tuner_node.algorithm': 'adrc'}, ADRC_GRID),
    'dadrc': ('delayed-input ADRC', {'tuner_node.algorithm': 'dadrc'}, ADRC_GRID),
    'smith_pi': ('Smith predictor PI', {'tuner_node.algorithm': 'smith_pi'}, PI_GRID),
    'pi_aff': ('PI + LMS feedforward', {'tuner_node.algorithm': 'pi',
                                        'tuner_node.feedforward': 'aff'}, PI_GRID),
    'pi_kalman': ('PI + Kalman canceller', {'tuner_node.algorithm': 'pi',
                                            'tuner_node.feedforward': 'kalman'},
                  {'tuner_node.kp': {'values': [0.35, 0.55, 0.8, 1.2, 2.0]},
                   'tuner_node.ki': {'values': [20.0, 80.0, 300.0]},
                   'tuner_node.kalman_q_ratio': {'values': [1e-8, 1e-7, 1e-6]}}),
    'smith_kalman': ('Smith predictor PI + Kalman canceller',
                     {'tuner_node.algorithm': 'smith_pi', 'tuner_node.feedforward': 'kalman',
                      'tuner_node.kalman_q_ratio': 1e-7}, PI_GRID),
}
#: the paper's operating point of a family, if it has one
PAPER_POINT = {'pi': {'tuner_node.kp': 0.55, 'tuner_node.ki': 20.0},
               'adrc': {'tuner_node.observer_pole_hz': 50.0, 'tuner_node.adrc_kc_rad_s': 314.16},
               'pi_aff': {'tuner_node.kp': 0.55, 'tuner_node.ki': 20.0}}
#: 254 us: the 114 us piezo delay plus the real-time mode's measured ROS 2 tuner latency
#: (p50 112-139 us at 10 kHz, docs/realtime.md; its p99 of milliseconds is not modelled)
REALTIME_US = 254
DELAYS_US = (0, 50, 114, 200, REALTIME_US, 300, 400, 500)


def record_disturbance(work: Path, duration_s: float) -> Path:
    """Scenario 1 (seed 1) in-process, recorded: the bag whose microphonics every run replays."""

    bag = work / 'disturbance_bag'
    if (bag / 'metadata.yaml').is_file():
        return bag
    sc = load_scenario(1)
    sink = BagSink(bag, sc, topics=(T.PROBE, T.DETUNING_PARTS))
    status = 'failed'
    try:
        status = run_inprocess(sc, duration_s=duration_s + 0.01, sinks=[sink],
                               keep_series=False).status
    finally:
        sink.close(status)
    return bag


def family_spec(name: str, bag: Path, duration_s: float, delays_us) -> S.SweepSpec:
    label, fixed, grid = FAMILIES[name]
    raw = {'scenario': 1,
           'set': {'/**.microphonics.source': 'bag', '/**.microphonics.bag_path': str(bag),
                   **fixed},
           'duration_s': duration_s, 'settle_s': 0.3,
           'parameters': {**grid, '/**.piezo.delay_s': {'values': [d * 1e-6 for d in delays_us]}},
           'maps': [[list(grid)[0], list(grid)[1]]]}
    return S.spec_from_mapping(raw, f'tuner study: {label}')


def linear_margin(spec: S.SweepSpec, row: dict) -> float:
    """The critical gain factor of the linearised tuner loop of a point (loop_analysis: the
    exact discrete loop, 20 modes and the fractional delay; 0 when unstable)."""

    base = S.apply_overrides(load_scenario(spec.scenario), spec.fixed, spec.source)
    sc = S.apply_overrides(base, {k: row[k] for k in spec.names}, spec.source)
    loop = tuner_loop(sc)
    if not loop.stable:
        return 0.0
    return critical_gain_factor(loop.plant, loop.controller, k_max=64.0, rel_tol=1e-3)


def best_rows(rows: list[dict], delays_us, spec: S.SweepSpec | None = None,
              min_gain_factor: float = MIN_GAIN_FACTOR) -> dict[int, dict | None]:
    """Per delay the completed point of least RMS whose linearised loop is stable with
    ``min_gain_factor`` (``spec`` None: the run's verdict alone).  A run of 1 s cannot see a
    slow instability (growth of a few per second from a tiny start), the linear loop can."""
    out = {}
    for d in delays_us:
        cand = sorted((r for r in rows if r['stable']
                       and abs(r['/**.piezo.delay_s'] - d * 1e-6) < 1e-12
                       and math.isfinite(r['detuning_rms_hz'])),
                      key=lambda r: r['detuning_rms_hz'])
        out[d] = None
        for r in cand:
            if spec is None:
                out[d] = r
                break
            g = linear_margin(spec, r)
            if g >= min_gain_factor:
                out[d] = r | {'critical_gain_factor': g}
                break
    return out


def paper_rows(name: str, rows: list[dict], delays_us) -> dict[int, dict | None]:
    pp = PAPER_POINT.get(name)
    out = {}
    for d in delays_us:
        hit = None
        if pp:
            for r in rows:
                if abs(r['/**.piezo.delay_s'] - d * 1e-6) < 1e-12 and all(
                        abs(r[k] - v) <= 1e-9 * abs(v) for k, v in pp.items()):
                    hit = r
        out[d] = hit
    return out


def _gains(name: str, r: dict) -> str:
    """The gains of a row; a value at the end of its grid is marked with '(edge)'."""
    _, _, grid = FAMILIES[name]
    parts = []
    for k in grid:
        v = r[k]
        vals = grid[k]['values']
        edge = ' (edge)' if len(vals) > 2 and v in (max(vals), min(vals)) else ''
        short = k.split('.')[-1]
        if short == 'adrc_kc_rad_s':
            parts.append(f'kc 2pi {v / TWO_PI:.0f} Hz')
        elif short == 'observer_pole_hz':
            parts.append(f'fo {v:g} Hz')
        elif short == 'kalman_q_ratio':
            parts.append(f'q {v:g}')
        else:
            parts.append(f'{short} {v:g}')
        parts[-1] += edge
    return ', '.join(parts)


def figure(results: dict, delays_us, path: Path, open_loop_rms_hz: float | None = None,
           duration_s: float = 1.0) -> None:
    """Detuning RMS against the piezo delay of every tuner controller (tuned at each delay, and
    the paper's PI and ADRC gains), the open loop as reference; legend beside the axes."""
    # local: matplotlib (Agg backend) only when a figure is drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.8))
    for name, res in results.items():
        xs = [d for d in delays_us if res['best'][d]]
        ax.plot(xs, [res['best'][d]['detuning_rms_hz'] for d in xs], 'o-',
                label=f'{res["label"]} (tuned)')
    for name, res in results.items():
        xs = [d for d in delays_us if res['paper'][d] and res['paper'][d]['stable']]
        if xs and name in ('pi', 'adrc'):
            ax.plot(xs, [res['paper'][d]['detuning_rms_hz'] for d in xs], 'x--', color='grey'
                    if name == 'pi' else 'black', label=f'{res["label"]}, the paper\'s gains')
    if open_loop_rms_hz is not None and math.isfinite(open_loop_rms_hz):
        ax.axhline(open_loop_rms_hz, color='0.4', lw=1.0, ls='-.',
                   label=f'tuner open loop {open_loop_rms_hz:.2f} Hz')
    ax.axvline(114, color='k', lw=0.6, ls=':', label='114 us: the paper\'s piezo delay')
    ax.axvline(REALTIME_US, color='tab:red', lw=0.6, ls=':',
               label=f'{REALTIME_US} us: 114 us + the median ROS 2 tuner latency')
    top = ax.get_ylim()[1]
    if open_loop_rms_hz is not None and math.isfinite(open_loop_rms_hz):
        top = max(top, 1.08 * open_loop_rms_hz)        # the reference inside the axes
    ax.set_ylim(0.0, top)
    ax.set_xlabel('piezo transport delay [us]')
    ax.set_ylabel('detuning RMS, t >= 0.3 s [Hz]')
    ax.set_title('scenario 1 (RF PI), tuner controllers on the same recorded microphonics, '
                 f'{duration_s:g} s runs', fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(results: dict, delays_us, out: Path, meta: dict) -> Path:
    lines = ['# Tuner controllers against the actuator delay', '',
             'Generated by `.venv/bin/python -m virtual_cavity.analysis.tuner_study --out '
             'docs/tuner_study` (module docstring: the method).  Every run replays the '
             'microphonics of one recorded run of scenario 1 (seed 1; 1.7 Hz RMS random part and '
             'the 2 Hz line at 80 Hz; open-loop detuning RMS over the window: '
             f'{meta["open_loop_rms_hz"]:.3f} Hz); RF loop PI; tuner closed at 0.12 s; metrics '
             f'over t >= 0.3 s of {meta["duration_s"]:g} s.  {meta["runs"]} runs, '
             + (f'{meta["new_runs"]} of them run now in {meta["wall_s"]:.0f} s with their linear '
                f'checks ({meta["run_steps_per_s"] / 1e6:.2f} M run-steps/s).'
                if meta['new_runs'] else 'all kept from an earlier run of the same grids.'), '',
             '**Tuned**: the grid point of least detuning RMS at that delay (grids in '
             '`FAMILIES`) among those whose run completed (no divergence, no limit cycle at the '
             'piezo limits) and whose linearised tuner loop (`loop_analysis.tuner_loop`: 20 '
             'modes, the fractional delay) is stable with a critical gain factor of at least '
             f'{MIN_GAIN_FACTOR:.3g} (3 dB gain margin; the paper\'s PI has 5.7 dB): a run of 1 s does not show a slow '
             'instability, and the best RMS of a grid sits next to its stability edge.  '
             '"(edge)" marks a gain at the end of its grid.  Cells: RMS [Hz] / peak [Hz] / '
             '80 Hz line [Hz].', '']
    head = '| controller | ' + ' | '.join(f'{d} us' for d in delays_us) + ' |'
    lines += [head, '|' + '---|' * (len(delays_us) + 1)]
    for name, res in results.items():
        cells = []
        for d in delays_us:
            r = res['best'][d]
            cells.append('no stable point with the margin' if r is None else
                         f'{r["detuning_rms_hz"]:.3f} / {r["detuning_peak_hz"]:.2f} / '
                         f'{r["line_amplitude_hz"]:.3f}')
        lines.append(f'| {res["label"]} (tuned) | ' + ' | '.join(cells) + ' |')
    for name, res in results.items():
        if name not in PAPER_POINT:
            continue
        cells = []
        for d in delays_us:
            r = res['paper'][d]
            cells.append('n/a' if r is None else (
                f'{r["detuning_rms_hz"]:.3f} / {r["detuning_peak_hz"]:.2f} / '
                f'{r["line_amplitude_hz"]:.3f}' if r['stable'] else r['status']))
        lines.append(f'| {res["label"]}, the paper\'s gains | ' + ' | '.join(cells) + ' |')
    lines += ['', 'The tuned gains:', '', head, '|' + '---|' * (len(delays_us) + 1)]
    for name, res in results.items():
        lines.append(f'| {res["label"]} | ' + ' | '.join(
            '-' if res['best'][d] is None else _gains(name, res['best'][d]) for d in delays_us)
            + ' |')
    lines += ['', '## Best controller per delay', '',
              '| delay | best | RMS [Hz] | next best | by | against the tuned PI |',
              '|---|---|---|---|---|---|']
    for d in delays_us:
        ranked = sorted(((res['best'][d]['detuning_rms_hz'], res['label'])
                         for res in results.values() if res['best'][d]), key=lambda x: x[0])
        if not ranked:
            continue
        pi = results['pi']['best'][d]
        nxt = ranked[1] if len(ranked) > 1 else (math.nan, '-')
        lines.append(f'| {d} us | {ranked[0][1]} | {ranked[0][0]:.3f} | {nxt[1]} ({nxt[0]:.3f}) '
                     f'| {nxt[0] / ranked[0][0]:.2f}x | '
                     + (f'{pi["detuning_rms_hz"] / ranked[0][0]:.2f}x' if pi else '-') + ' |')
    if REALTIME_US in delays_us:
        lines += ['', f'{REALTIME_US} us is the 114 us piezo delay plus the median ROS 2 tuner '
                  'latency measured in the real-time mode (112-139 us at 10 kHz, '
                  'docs/realtime.md), as a fixed delay; the measured latency jitters (p99 of '
                  'milliseconds), which this constant delay does not represent.']
    lines += ['', '![RMS against delay](rms_vs_delay.png)', '']
    path = out / 'tuner_study.md'
    path.write_text('\n'.join(lines) + '\n')
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', default='docs/tuner_study', help='report directory')
    ap.add_argument('--work', default='out/tuner_study', help='bag and sweep tables')
    ap.add_argument('--duration', type=float, default=1.0, help='simulated s per run')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--scheduler', default=None, help='a Dask scheduler address or "local"')
    ap.add_argument('--families', default=','.join(FAMILIES))
    ap.add_argument('--delays-us', default=','.join(str(d) for d in DELAYS_US))
    args = ap.parse_args(argv)
    logconfig.configure()            # the sweeps' start lines, as before
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    delays = [int(x) for x in args.delays_us.split(',')]
    bag = record_disturbance(work, args.duration)
    t0 = time.perf_counter()
    results, runs, steps, new_runs = {}, 0, 0, 0
    for name in args.families.split(','):
        spec = family_spec(name, bag, args.duration, delays)
        try:        # keep the points of an earlier run of the same grid
            s = S.run_sweep(spec, work / name, workers=args.workers, scheduler=args.scheduler,
                            resume=True)
        except ConfigError:                    # the grid changed: afresh
            s = S.run_sweep(spec, work / name, workers=args.workers, scheduler=args.scheduler)
        rows = S.read_table(work / name / 'results.csv')
        runs += len(rows)
        new_runs += s['new_points']
        steps += s['new_run_steps']
        results[name] = {'label': FAMILIES[name][0], 'best': best_rows(rows, delays, spec),
                         'paper': paper_rows(name, rows, delays)}
        print(f'{FAMILIES[name][0]}: ' + ', '.join(
            f'{d} us {r["detuning_rms_hz"]:.3f}' if r else f'{d} us -'
            for d, r in results[name]['best'].items()))
    wall = time.perf_counter() - t0
    ol = S.run_point(family_spec('pi', bag, args.duration, [114]).raw, 'tuner study: open loop',
                     0, {'tuner_node.algorithm': 'none'})
    meta = {'duration_s': args.duration, 'runs': runs, 'new_runs': new_runs, 'wall_s': wall,
            'run_steps_per_s': steps / wall if wall > 0 else math.nan,
            'open_loop_rms_hz': ol['detuning_rms_hz'], 'delays_us': delays}
    figure(results, delays, out / 'rms_vs_delay.png', meta['open_loop_rms_hz'], args.duration)
    write_report(results, delays, out, meta)
    (out / 'tuner_study.json').write_text(json.dumps({'meta': meta, 'results': {
        n: {'label': r['label'], 'best': {str(d): r['best'][d] for d in delays},
            'paper': {str(d): r['paper'][d] for d in delays}} for n, r in results.items()}},
        indent=1, default=str))
    print(f'wrote {out / "tuner_study.md"}, {out / "rms_vs_delay.png"} ({runs} runs, {wall:.0f} s)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

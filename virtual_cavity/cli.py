"""``vcav``: the command line of virtual_cavity.

    vcav run SCENARIO [--duration S] [--out DIR] [--engine inprocess|distributed] [--seed N]
                      [--set KEY=VALUE ...] [--no-open-loop] [--no-figures] [--quiet]

Exit status: 0 completed, 2 bad input (configuration), 3 unstable closed loop, 4 failed run.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import List, Optional

EXIT_OK, EXIT_BAD_INPUT, EXIT_UNSTABLE, EXIT_FAILED = 0, 2, 3, 4

_EPILOG = """\
scenarios (config/scenarioN.yaml, RF loop / tuner loop):
  1  PI / PI        2  ADRC / PI        3  ADRC / ADRC        4  PI / ADRC
  5  ADRC / PI + adaptive feedforward (80 Hz)

outputs of `vcav run` in --out DIR:
  metrics.json     status and metrics (field errors, settling, detuning RMS/peak, 80 Hz line,
                   suppression against the tuner-open-loop run with the same seed)
  series.npz       every sample: t_s, probe, forward, reflected, drive (complex), detuning_hz,
                   lorentz_hz, microphonics_hz, piezo_hz, piezo_v
  params.yaml      the resolved parameters (a --params-file for the ROS 2 nodes)
  filling.png, detuning_time.png, detuning_spectrum.png

exit status: 0 completed, 2 bad input, 3 unstable closed loop, 4 failed run
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='vcav', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='virtual_cavity: a virtual CW 9-cell TESLA cavity (1.3 GHz) with LLRF and '
                    'piezo-tuner control loops.', epilog=_EPILOG)
    sub = p.add_subparsers(dest='command', metavar='COMMAND')
    r = sub.add_parser('run', help='run a scenario and write series, metrics and figures',
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_EPILOG)
    r.add_argument('scenario', help='scenario number 1-5 or path to a scenario YAML file')
    r.add_argument('--duration', type=float, default=None, metavar='S',
                   help='simulated duration in seconds (default: run.duration_s of the scenario)')
    r.add_argument('--out', default=None, metavar='DIR',
                   help='output directory (default: out/scenarioN)')
    r.add_argument('--engine', choices=('inprocess', 'distributed'), default='inprocess',
                   help='inprocess: plant and controllers in one loop (fast); distributed: '
                        'ROS 2 nodes as separate processes in lockstep')
    r.add_argument('--seed', type=int, default=None, help='microphonics seed (run.seed)')
    r.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a parameter, e.g. --set llrf_node.kp=1e-6 '
                        '--set electrical.ql=3e7 (repeatable; bare keys are plant/run keys)')
    r.add_argument('--no-open-loop', action='store_true',
                   help='skip the tuner-open-loop companion run (no suppression factor)')
    r.add_argument('--no-figures', action='store_true', help='do not write figures')
    r.add_argument('--quiet', action='store_true', help='no progress display')
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    if args.command is None:
        _parser().print_help()
        return EXIT_BAD_INPUT
    if args.command == 'run':
        return cmd_run(args)
    return EXIT_BAD_INPUT


def _load(args):
    from .config import ConfigError, load_scenario, parse_override

    overrides = {}
    for item in args.set:
        k, v = parse_override(item)
        overrides[k] = v
    if args.seed is not None:
        overrides['run.seed'] = args.seed
    return load_scenario(args.scenario, overrides or None)


def cmd_run(args) -> int:
    from .config import ConfigError, write_ros_params_file

    try:
        sc = _load(args)
    except ConfigError as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out or f'out/scenario{sc.name}')
    out.mkdir(parents=True, exist_ok=True)
    write_ros_params_file(sc, out / 'params.yaml')
    duration = sc.run.duration_s if args.duration is None else args.duration
    t0 = time.perf_counter()
    if args.engine == 'distributed':
        from . import orchestrate
        res = orchestrate.run_distributed(sc, duration, out)
    else:
        from .engine import run_inprocess
        res = run_inprocess(sc, duration, progress=not args.quiet)
    wall = time.perf_counter() - t0
    open_loop = None
    if not args.no_open_loop and sc.tuner.algorithm != 'none':
        from .engine import open_loop_variant, run_inprocess
        open_loop = run_inprocess(open_loop_variant(sc), duration, progress=not args.quiet).series
    return finish(sc, res, out, wall, open_loop, figures=not args.no_figures)


def finish(sc, res, out: Path, wall_s: float, open_loop=None, figures: bool = True) -> int:
    """Write series, metrics.json and figures of a run result; print a summary; exit code."""
    from . import metrics as mx

    res.series.save(out / 'series.npz')
    m = mx.compute(res.series, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg, sc.run.settle_s,
                   sc.plant.microphonics.line_hz if sc.plant.microphonics.enabled else 0.0,
                   open_loop=open_loop)
    doc = {
        'scenario': sc.name, 'description': sc.description, 'engine': res.engine,
        'status': res.status, 'reason': res.reason, 'stopped_at_s': res.stopped_at_s,
        'seed': sc.run.seed, 'ts_s': sc.plant.ts_s, 'wall_time_s': wall_s,
        'simulated_s_per_wall_s': m['duration_s'] / wall_s if wall_s > 0 else math.nan,
        'piezo_clip_count': res.piezo_clip_count, 'metrics': m,
    }
    (out / 'metrics.json').write_text(json.dumps(doc, indent=2, default=_json_default) + '\n')
    if figures and len(res.series) > 1:
        from .figures import run_figures
        run_figures(res.series, sc, out, open_loop)
    print(summary(doc))
    print(f'outputs in {out}/ (metrics.json, series.npz, params.yaml'
          + (', filling.png, detuning_time.png, detuning_spectrum.png)' if figures else ')'))
    return {'completed': EXIT_OK, 'unstable': EXIT_UNSTABLE}.get(res.status, EXIT_FAILED)


def summary(doc) -> str:
    m = doc['metrics']
    lines = [f"scenario {doc['scenario']} ({doc['description']}), {doc['engine']}: "
             f"{doc['status']}" + (f" - {doc['reason']}" if doc['reason'] else '')]

    def g(k, fmt='{:.4g}'):
        v = m.get(k)
        return 'n/a' if v is None else fmt.format(v)
    lines.append(f"  simulated {g('duration_s')} s in {doc['wall_time_s']:.2f} s wall "
                 f"({doc['simulated_s_per_wall_s']:.3g} x real time)")
    lines.append(f"  field after {g('settle_s')} s: amplitude error RMS {g('amplitude_error_rel_rms')} "
                 f"(rel), phase error RMS {g('phase_error_deg_rms')} deg; settling time "
                 f"{g('settling_time_s')} s")
    lines.append(f"  detuning: RMS {g('detuning_rms_hz')} Hz, peak {g('detuning_peak_hz')} Hz, "
                 f"line {g('line_amplitude_hz')} Hz"
                 + (f"; open loop RMS {g('open_loop_detuning_rms_hz')} Hz, suppression "
                    f"x{g('suppression_factor', '{:.3g}')}" if 'suppression_factor' in m else ''))
    return '\n'.join(lines)


def _json_default(o):
    try:
        return float(o)
    except Exception:  # noqa: BLE001
        return str(o)


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())

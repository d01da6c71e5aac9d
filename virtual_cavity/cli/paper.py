"""``vcav paper``: its parser and its command (the reproduction:
:func:`virtual_cavity.paper.reproduction.run_paper`)."""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ['add_parser', 'check_arguments', 'cmd_paper']


def add_parser(sub) -> None:
    """The ``vcav paper`` sub-command on the argparse sub-parsers ``sub``."""
    pa = sub.add_parser('paper', help='reproduce the paper: scenarios 1-5, its figures and the '
                                      'claims P1-P7 (DIR/reproduction.md)')
    pa.add_argument('--out', default='out/paper', metavar='DIR',
                    help='output directory (default out/paper)')
    pa.add_argument('--engine', choices=('inprocess', 'distributed'), default='inprocess',
                    help='engine of the scenario and filling runs (injection runs: in-process)')
    pa.add_argument('--duration', type=float, default=None, metavar='S',
                    help='simulated duration of each scenario run (default: '
                         'virtual_cavity.paper.specs.DEFAULT_DURATION_S, 10 s)')
    pa.add_argument('--seeds', type=int, default=None, metavar='N',
                    help='run every scenario configuration on seeds 1 .. N (default: '
                         'virtual_cavity.paper.specs.SEEDS, 10 seeds)')
    pa.add_argument('--jobs', type=int, default=None, metavar='N',
                    help='worker processes for the in-process runs (default: CPUs, at most 2)')
    pa.add_argument('--quiet', action='store_true',
                    help='no progress display and no line per run (warnings only)')


def check_arguments(duration_s: float, jobs: int | None, seeds: int | None = None) -> str:
    """'' when the options of ``vcav paper`` are valid, else the one line that says why
    (``--duration`` is a run's duration: its unit and range, as ``vcav run`` says it)."""
    # local: the configuration only for the check (the parser of vcav is built without it)
    from virtual_cavity.sim.config import ConfigError, load_scenario

    try:
        load_scenario(1, {'run.duration_s': duration_s},
                      labels={'run.duration_s': f'--duration {duration_s:g}'})
    except ConfigError as e:
        return str(e)
    if jobs is not None and jobs < 1:
        return f'--jobs {jobs}: expected a whole number >= 1 (worker processes)'
    if seeds is not None and seeds < 2:
        return f'--seeds {seeds}: expected a whole number >= 2 (a spread needs two seeds)'
    return ''


def cmd_paper(args) -> int:
    """``vcav paper`` with parsed arguments: run the reproduction, name its report; exit 0, or
    2 for a bad option before anything runs."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.paper.reproduction import DEFAULT_DURATION_S, SEEDS, run_paper

    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    why = check_arguments(duration, args.jobs, args.seeds)
    if why:
        print(f'vcav: error: {why}', file=sys.stderr)
        return 2
    seeds = SEEDS if args.seeds is None else tuple(range(1, args.seeds + 1))
    run_paper(args.out, args.engine, duration, args.jobs, progress=not args.quiet, seeds=seeds)
    print(f'report: {Path(args.out) / "reproduction.md"}')
    return 0

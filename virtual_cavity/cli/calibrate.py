"""``vcav calibrate``: its parser and its command (the calibration:
:func:`virtual_cavity.analysis.calibrate.calibrate`)."""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ['add_parser', 'cmd_calibrate']


def add_parser(sub) -> None:
    """The ``vcav calibrate`` sub-command on the argparse sub-parsers ``sub``."""
    ca = sub.add_parser('calibrate', help='calibrate the paper\'s open parameters and compare '
                                          'with config/plant.yaml')
    ca.add_argument('--scenario', default='1', help='scenario whose plant and PI gains are used '
                    '(default 1: the packaged plant.yaml, the paper\'s PI gains)')
    ca.add_argument('--json', default=None, metavar='FILE', help='also write the results as JSON')
    ca.add_argument('--check', action='store_true',
                    help='exit status 1 if a configured value differs from its calibration')


def cmd_calibrate(args) -> int:
    """``vcav calibrate`` with parsed arguments: print the report; exit 1 with ``--check`` when
    a configured value differs from its calibration, else 0."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis.calibrate import calibrate, format_report
    from virtual_cavity.sim.config import load_scenario

    res = calibrate(load_scenario(args.scenario))
    print(format_report(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float) + '\n')
    bad = [k for k, v in res.items() if not v['ok']]
    if bad:
        print('differs from its calibration: ' + ', '.join(bad))
    return 1 if (args.check and bad) else 0

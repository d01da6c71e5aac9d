"""``vcav``: the command line of virtual_cavity; every command's parser and body is in this
package (the layers they run on are imported when a command runs).

    vcav run SCENARIO [--duration S] [--out DIR] [--engine inprocess|distributed] [--seed N]
                      [--set KEY=VALUE ...] [--strict] [--no-open-loop] [--no-figures] [--no-bag]
                      [--quiet]
    vcav report BAG [--out DIR]          metrics and figures recomputed from a recording alone
    vcav bag info BAG                    topics, types, counts, duration, run status
    vcav bag recover BAG --out DIR       rewrite a truncated recording as a valid bag
    vcav replay BAG [--into llrf|tuner] [--params FILE] [--set K=V ...] [--out DIR]
                    [--real-time-factor X]  play a recording back (into a live controller)
    vcav sweep SPEC --out DIR [--workers N] [--scheduler ADDR] [--resume]   parameter sweeps
    vcav paper [--out DIR] [--engine E] [--duration S]   the reproduction of the paper
    vcav calibrate [--scenario N] [--json FILE] [--check]   the paper's open parameters

Modules: :mod:`.run` (``vcav run``), :mod:`.outputs` (what a run writes and prints),
:mod:`.recordings` (``vcav report``, ``vcav bag``), :mod:`.replay`, :mod:`.sweep`,
:mod:`.paper`, :mod:`.calibrate`, :mod:`.exits` (the exit status).

The studies that regenerate the documentation's reports are library entry points, not
commands: ``python -m virtual_cavity.analysis.rf_effects``, ``.tuner_study``,
``.noncollocated`` and ``.measurement_study`` (``--help`` each; docs/model.md says which report
each writes).

Exit status: 0 completed (or ended by a detected quench), 2 bad input (configuration or file),
3 unstable, saturated, limit_cycle or degraded (docs/model.md "Run status"), 4 failed run, 130
interrupted (Ctrl-C / SIGTERM; the recording is finalised).
"""
from __future__ import annotations

import argparse

from virtual_cavity import logconfig
# what the parser needs is loaded at start-up (light: no numba, scipy, mcap or matplotlib);
# the layers a command runs on are imported in its function ('# local: start-up')
from virtual_cavity.cli import calibrate as calibrate_cmd
from virtual_cavity.cli import paper as paper_cmd
from virtual_cavity.cli import replay as replay_cmd
from virtual_cavity.cli import sweep as sweep_cmd
from virtual_cavity.cli.exits import (EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK,
                                      EXIT_UNSTABLE)
from virtual_cavity.cli.recordings import cmd_bag, cmd_report
from virtual_cavity.cli.run import cmd_run, external_description
from virtual_cavity.sim.cryomodule import is_cryomodule_file

__all__ = ['main', 'external_description', 'EXIT_OK', 'EXIT_BAD_INPUT', 'EXIT_UNSTABLE',
           'EXIT_FAILED', 'EXIT_INTERRUPTED']

_EPILOG = """\
scenarios (config/scenarioN.yaml, RF loop / tuner loop):
  1  PI / PI        2  ADRC / PI        3  ADRC / ADRC        4  PI / ADRC
  5  ADRC / PI + adaptive feedforward (80 Hz)
  beam, quench, realtime   (config/scenario_<name>.yaml: docs/running.md)

outputs of `vcav run` in --out DIR:
  metrics.json     status and metrics (field errors, settling, detuning RMS/peak, 80 Hz line,
                   suppression against the tuner-open-loop run with the same seed)
  series.npz       every sample: t_s, probe, forward, reflected, drive (complex), detuning_hz,
                   lorentz_hz, microphonics_hz, piezo_hz, piezo_v
  params.yaml      the resolved parameters (a --params-file for the ROS 2 nodes)
  bag/             the recording: a rosbag2 bag (metadata.yaml + MCAP, ros2 profile, CDR) of
                   every topic of the contract, log time = simulated time (unless --no-bag)
  distributed/     distributed engine: the nodes' logs/, cavity_run.json, series.npz,
                   params.yaml and provenance.json given to the nodes
  filling.png, detuning_time.png, detuning_spectrum.png   (unless --no-figures)
  tuner_latency.png                                        (--real-time)

exit status: 0 completed (or quench), 2 bad input, 3 unstable, saturated, limit_cycle or
  degraded (docs/model.md "Run status"), 4 failed run, 130 interrupted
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
    r.add_argument('--engine', choices=('distributed', 'inprocess'), default='distributed',
                   help='distributed (default): the cavity, LLRF and tuner ROS 2 nodes as '
                        'separate processes in lockstep (about 2500 steps/s); inprocess: the same '
                        'objects in one loop, bit-identical and about 50x faster')
    r.add_argument('--external', action='append', default=[], metavar='ROLE',
                   help='distributed engine: do not start this controller (llrf or tuner; a '
                   'cryomodule: cavN.llrf, cavN.tuner, vector_sum.llrf) and wait for an '
                   'external node that speaks the topic contract (docs/distributed.md, '
                   'docs/cryomodule.md); repeatable')
    r.add_argument('--controllers', choices=('per_cavity', 'one_node'), default='per_cavity',
                   help='a cryomodule over ROS 2: per_cavity (default): an llrf_node and a '
                   'tuner_node process per cavity in its namespace; one_node: one process '
                   '(cryomodule_controllers) serving them all on the same topics, with the '
                   'same answers (docs/cryomodule.md "One node serving all")')
    r.add_argument('--domain', type=int, default=None, metavar='N',
                   help='distributed engine: ROS_DOMAIN_ID of the run (default: the environment\'s; '
                   'without one, an own domain id with localhost discovery, printed)')
    r.add_argument('--real-time', action='store_true',
                   help='distributed engine, real-time mode: the plant and the RF loop in the '
                        'cavity node at wall-clock pace, the tuner node over ROS 2 with its real '
                        'latency (docs/realtime.md; try the scenario realtime)')
    r.add_argument('--accept-degraded', action='store_true',
                   help='exit 0 for a run of status degraded (a real-time run whose tuner loop '
                        'is worse than open loop, too late, or left answers missing); the status '
                        'still says degraded')
    r.add_argument('--real-time-factor', type=float, default=0.0, metavar='X',
                   help='distributed engine: pace simulated time to X times wall time '
                        '(0 = as fast as possible)')
    r.add_argument('--reply-timeout', type=float, default=10.0, metavar='S',
                   help='distributed engine: wall-clock wait for the answers of one step (and '
                        'the recorder\'s acknowledgements); a controller that is killed, hung or '
                        'gone fails the run after this long, naming it (default 10)')
    r.add_argument('--seed', type=int, default=None, help='microphonics seed (run.seed)')
    r.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a parameter, e.g. --set llrf_node.kp=1e-6 '
                        '--set electrical.ql=3e7 (repeatable; bare keys are plant/run keys)')
    r.add_argument('--strict', action='store_true',
                   help='a parameter that the scenario\'s algorithm does not use (e.g. '
                        'llrf_node.kp on an ADRC loop) is an error (exit 2), not a warning')
    r.add_argument('--no-open-loop', action='store_true',
                   help='skip the tuner-open-loop companion run (no suppression factor)')
    r.add_argument('--no-figures', action='store_true', help='do not write figures')
    r.add_argument('--no-bag', action='store_true', help='do not record DIR/bag/')
    r.add_argument('--bag-compression', choices=('none', 'zstd', 'lz4'), default='none',
                   help='chunk compression of DIR/bag/ (default none; zstd: about 3x smaller, '
                        'docs/running.md, "Recorder and replay")')
    r.add_argument('--bag-topics', choices=('all', 'control'), default='all',
                   help='all (default): every topic; control: leave out the analysis topics '
                        '/cavity/forward, /cavity/reflected, /cavity/detuning_parts')
    r.add_argument('--record-extra', nargs='+', default=[], metavar='TOPIC',
                   help='distributed engine: also record these topics of other nodes (e.g. a '
                        'foreign controller\'s diagnostics) into the bag, as a second storage '
                        'file (recorder_node; docs/running.md, "Recorder and replay")')
    r.add_argument('--epics', default=None, metavar='PREFIX',
                   help='distributed engine: also serve the run as EPICS PVs (Channel Access '
                        'and PV Access, an epics_node; docs/epics.md), PREFIX prepended verbatim '
                        '(--epics VCAV: gives VCAV:CAV:AMPL); ports from EPICS_CAS_SERVER_PORT, '
                        'EPICS_PVAS_SERVER_PORT, EPICS_PVAS_BROADCAST_PORT (default 5064, 5075, '
                        '5076)')
    r.add_argument('--epics-interfaces', default='127.0.0.1', metavar='ADDRS',
                   help='with --epics: the addresses served, space separated (default '
                        '127.0.0.1: this host only)')
    r.add_argument('--epics-access', default='', metavar='FILE',
                   help='with --epics: the EPICS access-security file (default: the shipped '
                        'one, share/virtual_cavity/epics/vcav.acf: writes from 127.0.0.1 only)')
    r.add_argument('--quiet', action='store_true', help='no progress display')
    rp = sub.add_parser('report', help='recompute metrics and figures from a recording alone')
    rp.add_argument('bag', help='bag directory (or .mcap file) written by vcav run')
    rp.add_argument('--out', default=None, metavar='DIR',
                    help='where to write metrics.json and figures (default: next to the bag)')
    rp.add_argument('--no-figures', action='store_true', help='do not write figures')
    rp.add_argument('--quiet', action='store_true', help='no progress display')
    b = sub.add_parser('bag', help='inspect or recover recordings')
    bsub = b.add_subparsers(dest='bag_command', metavar='BAG_COMMAND')
    bi = bsub.add_parser('info', help='topics, types, counts, duration, run status')
    bi.add_argument('bag')
    br = bsub.add_parser('recover', help='rewrite a truncated recording (killed time master) as a '
                                         'valid bag with every complete chunk')
    br.add_argument('bag')
    br.add_argument('--out', required=True, metavar='DIR', help='new bag directory')
    replay_cmd.add_parser(sub)
    sweep_cmd.add_parser(sub)
    paper_cmd.add_parser(sub)
    calibrate_cmd.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # the library's diagnostics (module loggers) on stderr; --quiet: warnings only
    logconfig.configure(quiet=getattr(args, 'quiet', False))
    if args.command is None:
        _parser().print_help()
        return EXIT_BAD_INPUT
    if args.command == 'run':
        if is_cryomodule_file(args.scenario):
            # local: start-up of vcav (the layers of a command load when it runs)
            from virtual_cavity.cli.cryomodule_run import cmd_run_cryomodule
            return cmd_run_cryomodule(args)
        return cmd_run(args)
    if args.command == 'report':
        return cmd_report(args)
    if args.command == 'bag':
        return cmd_bag(args)
    if args.command == 'replay':
        return replay_cmd.cmd_replay(args)
    if args.command == 'paper':
        return paper_cmd.cmd_paper(args)
    if args.command == 'calibrate':
        return calibrate_cmd.cmd_calibrate(args)
    if args.command == 'sweep':
        return sweep_cmd.cmd_sweep(args)
    return EXIT_BAD_INPUT

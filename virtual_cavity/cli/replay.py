"""``vcav replay``: its parser and its command (the replay itself:
:func:`virtual_cavity.orchestration.replay.run_replay`)."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from virtual_cavity.lockstep import topics as T
from virtual_cavity.orchestration.availability import ros2_missing
from virtual_cavity.orchestration.replay import (ROLES_INTO, ReplayError, node_scenario,
                                                 run_replay, scan_bag)
from virtual_cavity.sim.config import ConfigError, check_overrides, parse_override

__all__ = ['add_parser', 'cmd_replay']


def add_parser(sub) -> None:
    """The ``vcav replay`` sub-command on the argparse sub-parsers ``sub``."""
    p = sub.add_parser(
        'replay', help='play a recording back (into a live controller) and record it anew',
        description='Play a recording back onto the topics of the contract, with its recorded '
                    'stamps and /clock, as fast as possible (or paced), and record it into '
                    'OUT/bag.  --into llrf|tuner starts that controller (parameters: --params '
                    'FILE, else those of the recording, and --set) and feeds it the recorded '
                    'inputs instead of publishing its recorded answers (open-loop '
                    're-evaluation); the new bag holds its answers.')
    p.add_argument('bag', help='the recording (bag directory or .mcap file)')
    p.add_argument('--into', choices=ROLES_INTO, default=None,
                   help='controller to feed with the recorded inputs (its answers are recorded)')
    p.add_argument('--params', default=None, metavar='FILE',
                   help='scenario number or parameter file of that controller (default: the '
                        'resolved parameters recorded in the bag)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a parameter, e.g. --set llrf_node.kp=1e-6 (repeatable)')
    p.add_argument('--out', default=None, metavar='DIR',
                   help='output directory: DIR/bag, DIR/replay/, DIR/replay.json '
                        '(default: out/replay)')
    p.add_argument('--real-time-factor', type=float, default=0.0, metavar='X',
                   help='pace simulated time to X times wall time (default 0: as fast as '
                        'possible)')
    p.add_argument('--domain', type=int, default=None, metavar='ID',
                   help='ROS_DOMAIN_ID of the replay (default: ROS_DOMAIN_ID when set, '
                        'without one an own domain id with localhost discovery, printed)')
    p.add_argument('--quiet', action='store_true',
                   help='no progress display (a bar on a terminal, a line every 5 s in a log) '
                        'and no progress lines')


def _replay_realtime(args) -> int:
    """``vcav replay`` of a real-time recording: re-run it in-process with its recorded schedule
    of applied piezo commands and compare; exit 0 when bit-identical, 4 when not."""
    # local: start-up (a vector_sum module's cavity: the module re-run from its bags)
    from virtual_cavity.sim.rtvsum_replay import replay_cavity
    out = Path(args.out or 'out/replay')
    out.mkdir(parents=True, exist_ok=True)
    ser, rec, differ = replay_cavity(args.bag, progress=not args.quiet)
    ser.save(out / 'series.npz')
    print(f'vcav replay: {args.bag} is a real-time recording: re-ran {len(ser)} steps in-process '
          f'with its {_applied_count(args.bag)} recorded piezo applications -> {out / "series.npz"}')
    if differ:
        print(f'vcav replay: differs from the recording in: {", ".join(differ)}', file=sys.stderr)
        return 4
    print('vcav replay: bit-identical to the recorded series (every field)')
    return 0


def _applied_count(bag) -> int:
    """Messages on /cavity/piezo_applied of a real-time recording."""
    from virtual_cavity.storage.bag import bag_info  # local: start-up
    return bag_info(bag)['topics'][T.PIEZO_APPLIED]['count']


class UsageError(ValueError):
    """An option of ``vcav replay`` that cannot be used as given (exit 2, the message printed)."""


def cmd_replay(args) -> int:
    """``vcav replay``: exit 0 done, 2 bad input, 4 failed, 130 interrupted."""
    from virtual_cavity.storage.bag import BagError, bag_info  # local: start-up

    try:
        overrides, labels = {}, {}
        for item in args.set:
            k, v = parse_override(item)
            overrides[k] = v
            labels[k] = f'--set {item}'
        check_overrides(overrides, labels)      # each value's unit and range, named by its --set
        if args.real_time_factor < 0 or args.real_time_factor != args.real_time_factor:
            raise UsageError(f'--real-time-factor {args.real_time_factor}: must be >= 0')
        if args.domain is not None and not 0 <= args.domain <= 232:
            raise UsageError(f'--domain {args.domain}: must be 0..232')
        if args.into is None and (args.params or overrides):
            raise UsageError('--params / --set configure the controller of --into; give '
                              '--into llrf or --into tuner')
        if args.into is None and T.PIEZO_APPLIED in bag_info(args.bag)['topics']:
            return _replay_realtime(args)
        scan = scan_bag(args.bag)      # bad input is reported before anything starts
        if args.into is not None:       # and an override that the node does not use is said
            with tempfile.TemporaryDirectory(prefix='vcav-replay-') as tmp:
                node_scenario(scan, args.params, overrides, tmp, labels=labels,
                              warn=lambda s: print(f'vcav: warning: {s}', file=sys.stderr))
        why = ros2_missing()
        if why:
            raise UsageError(f'vcav replay plays the recording through ROS 2 nodes: {why}')
    except (BagError, ConfigError, UsageError) as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return 2
    out = Path(args.out or 'out/replay')

    # local: start-up
    from virtual_cavity.orchestration.orchestrate import Terminated, isolation, signals_stop_the_run

    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    # isolated as vcav run: an own domain id with localhost discovery unless ROS_DOMAIN_ID or
    # --domain says otherwise
    domain_id, discovery_range, note = isolation((), args.domain)
    print(f'vcav: {note}', file=sys.stderr)
    try:
        with signals_stop_the_run():
            res = run_replay(args.bag, args.into, args.params, overrides, out,
                             real_time_factor=args.real_time_factor, domain_id=domain_id,
                             discovery_range=discovery_range, log=say, progress=not args.quiet)
    except (BagError, ConfigError) as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return 2
    except ReplayError as e:
        print(f'vcav: error: replay failed: {e}', file=sys.stderr)
        if e.result is not None and Path(e.result.bag).is_dir():
            print(f'vcav: the new recording {e.result.bag} is finalised (status failed)',
                  file=sys.stderr)
        return 4
    except (KeyboardInterrupt, Terminated):
        print(f'vcav: interrupted; every node is stopped and {out / "bag"} is finalised',
              file=sys.stderr)
        return 130
    p = res.player
    print(f'replayed {res.steps} steps of {res.source} in {p.get("wall_s", 0.0):.2f} s '
          f'({p.get("steps_per_s", 0.0):.0f} steps/s)'
          + (f' into {res.into}' if res.into else '') + f': {res.status}'
          + (f' - {res.reason}' if res.reason else ''))
    c = res.comparison
    if c:
        print(f'  {c["topic"]}: {c["replayed"]} answers, {c["identical"]} of {c["recorded"]} '
              f'recorded messages byte-identical'
              + ('' if c['all_identical'] else
                 f' (largest difference {c["max_abs_difference"]:.6g} '
                 f'{T.UNITS.get(c["topic"], "")})'.replace(' )', ')')))
    print(f'  new recording: {res.bag} ({sum(res.counts.values())} messages); '
          f'summary: {out / "replay.json"}')
    return 0 if res.status == 'completed' else 4

"""Benchmark: the distributed lockstep rate of scenario 5 with and without the recorder_node.

Runs scenario 5 with ``run_distributed`` alternately without (``record=False``) and with
(``record=True``: a recorder_node records every topic into DIR/bag and the cavity node waits for
its acknowledgements) the recorder, ``--repeat`` pairs, the order inside a pair alternating, so
that a drift of the machine's load (other processes) hits both alike.  Both kinds of run use the
same DDS configuration (the recorded run's Fast DDS profile, ``recorder_node.FASTDDS_PROFILE``),
so the difference is the recorder alone: its process, the extra subscriber of every topic and
the acknowledgements.

Prints the lockstep rate (steps per wall second of the cavity node's loop) of every run, the
medians, the ratio (with / without; target >= 0.9: recording slows the loop by at most 10 %),
the recorder's CPU per message, and checks that every recorded bag has one message per step on
every per-step topic (and the /tuner/piezo, /clock counts of the schedule).
"""
import argparse
import json
import os
import re
import statistics
import sys
import tempfile
from pathlib import Path

from virtual_cavity.storage.bag import bag_info
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.launch.orchestrate import run_distributed
from virtual_cavity.ros.recorder_node import add_fastdds_profile


def one(args, variant, domain: int):
    """One run: without the recorder (variant None) or with it (variant: its parameters)."""
    record = variant is not None
    sc = load_scenario(5)
    with tempfile.TemporaryDirectory(prefix='vcav-bench-rec-') as out:
        env = dict(os.environ)
        add_fastdds_profile(env, out)
        over = {'recorder': dict(variant)} if record else None
        res = run_distributed(sc, args.duration, out, domain_id=domain,
                              discovery_range=args.discovery_range, env=env, record=record,
                              node_overrides=over)
        ls = res.lockstep
        n = ls['steps']
        r = {'mode': _mode(variant), 'rate': ls['steps_per_s'], 'steps': n,
             'cpu_us_per_step': {'cavity': 1e6 * ls.get('cpu_s', 0.0) / max(1, n)}}
        logs = Path(out) / 'distributed' / 'logs'
        for node in ('llrf_node', 'tuner_node') + (('recorder_node',) if record else ()):
            m = re.search(r'cpu ([0-9.]+) s', (logs / f'{node}.log').read_text())
            r['cpu_us_per_step'][node.split('_')[0]] = (1e6 * float(m.group(1)) / max(1, n)
                                                        if m else float('nan'))
        if record:
            info = bag_info(Path(out) / 'bag')
            counts = {t: v['count'] for t, v in info['topics'].items()}
            want = {t: n for t in counts}
            want['/tuner/piezo'] = -(-n // ls['tuner_rate_divider'])
            want['/clock'] = -(-n // 100)
            r['counts_ok'] = counts == want
            r['messages'] = info['message_count']
            r['recorder_window_waits'] = ls.get('recorder', {}).get('window_waits')
    return r


def _mode(variant) -> str:
    if variant is None:
        return 'without recorder'
    return 'with recorder' + (' (' + ', '.join(f'{k} {v}' for k, v in variant) + ')'
                              if variant else '')


def _variant(text):
    """'name:=value,name:=value' -> ((name, value), ...) of recorder parameters."""
    import yaml
    out = []
    for item in filter(None, (text or '').split(',')):
        k, _, v = item.partition(':=')
        out.append((k.strip(), yaml.safe_load(v)))
    return tuple(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=0.1,
                    help='simulated seconds of each run (default 0.1 = 10000 steps)')
    ap.add_argument('--repeat', type=int, default=3, help='rounds of runs (default 3)')
    ap.add_argument('--domain', type=int, default=98, help='ROS_DOMAIN_ID (default 98)')
    ap.add_argument('--discovery-range', default='LOCALHOST')
    ap.add_argument('--recorder', default='', metavar='NAME:=VALUE,...',
                    help='recorder_node parameters of the recorded runs (default: none)')
    ap.add_argument('--also', default=None, metavar='NAME:=VALUE,...',
                    help='a third kind of run: recorded with these recorder parameters')
    ap.add_argument('--json', default=None, metavar='FILE', help='also write the runs as JSON')
    ap.add_argument('--check', action='store_true',
                    help='exit 1 if the ratio is below 0.9 or a bag misses a message')
    args = ap.parse_args(argv)
    modes = [None, _variant(args.recorder)] + ([_variant(args.also)] if args.also else [])
    print('load average before: %.2f %.2f %.2f (cores: %d)' % (os.getloadavg() + (os.cpu_count(),)),
          flush=True)
    runs = []
    ratios = {m: [] for m in modes[1:]}
    for i in range(args.repeat):
        order = modes[i % len(modes):] + modes[:i % len(modes)]    # rotate the order
        rnd = {}
        for variant in order:
            r = one(args, variant, args.domain)
            runs.append(r)
            rnd[variant] = r
            cpu = ', '.join(f'{k} {v:.0f}' for k, v in r['cpu_us_per_step'].items())
            extra = ''
            if variant is not None:
                per_msg = r['cpu_us_per_step']['recorder'] * r['steps'] / r['messages']
                extra = (f'; {r["messages"]} messages, per topic = steps: {r["counts_ok"]}; '
                         f'recorder {per_msg:.1f} us/message; window waits '
                         f'{r["recorder_window_waits"]}')
            print(f'round {i + 1}, {_mode(variant)}: {r["steps"]} steps, {r["rate"]:,.0f} steps/s '
                  f'(cpu us/step: {cpu}){extra}; load {os.getloadavg()[0]:.2f}', flush=True)
        for m in modes[1:]:
            ratios[m].append(rnd[m]['rate'] / rnd[None]['rate'])
    med = {m: statistics.median(r['rate'] for r in runs if r['mode'] == _mode(m)) for m in modes}
    cpu = {m: {k: statistics.median(r['cpu_us_per_step'][k] for r in runs
                                   if r['mode'] == _mode(m))
               for k in runs[modes.index(m)]['cpu_us_per_step']} for m in modes}
    for m in modes:
        print(f'lockstep {_mode(m):26s} {med[m]:8,.0f} steps/s ({1e6 / med[m]:.0f} us/step); '
              f'median cpu us/step: ' + ', '.join(f'{k} {v:.0f}' for k, v in cpu[m].items())
              + f' (total {sum(cpu[m].values()):.0f})')
    for m in modes[1:]:
        ratio = statistics.median(ratios[m])
        print(f'ratio {_mode(m)} / without (median of {len(ratios[m])} rounds): {ratio:.3f} '
              f'(slow-down {100 * (1 - ratio):.1f} %, target <= 10 %); rounds: '
              + ', '.join(f'{x:.3f}' for x in ratios[m]))
    ok = all(r['counts_ok'] for r in runs if 'counts_ok' in r)
    print(f'every bag has one message per step per topic: {ok}')
    print('load average after: %.2f %.2f %.2f' % os.getloadavg())
    if args.json:
        Path(args.json).write_text(json.dumps({'runs': runs, 'ratios': {
            _mode(m): v for m, v in ratios.items()}}, indent=1))
    if args.check and (statistics.median(ratios[modes[1]]) < 0.9 or not ok):
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())

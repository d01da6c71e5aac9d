"""Benchmark: the distributed lockstep rate of scenario 5 with and without recording.

The time master (cavity_node) writes the bag itself (docs/distributed.md, "Recording").  Runs
scenario 5 with ``run_distributed`` alternately without (``record=False``) and with
(``record=True``) the bag, ``--repeat`` rounds, the order inside a round rotating, so that a
drift of the machine's load hits both alike; ``--also`` adds a third kind of recorded run with
other cavity-node bag parameters (for example ``bag_compression:=zstd``).

Prints the lockstep rate (steps per wall second of the cavity node's loop) of every run, the
medians, the ratio (with / without, median of the rounds; target >= 0.95: recording slows the
loop by at most 5 %), the CPU per step of each process (the cavity node's includes its bag
writer thread), the bag's size per simulated second, and checks that every bag has one message
per step on every per-step topic (and the /tuner/piezo, /clock counts of the schedule).
"""
import argparse
import json
import os
import re
import statistics
import sys
import tempfile
from pathlib import Path

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.recording import RECORDED_TOPICS
from virtual_cavity.storage.bag import bag_info
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.orchestration.orchestrate import run_distributed


def one(args, variant, domain: int):
    """One run: without the bag (variant None) or with it (variant: cavity-node parameters)."""
    record = variant is not None
    sc = load_scenario(5)
    with tempfile.TemporaryDirectory(prefix='vcav-bench-rec-') as out:
        over = {'cavity': dict(variant)} if record else None
        res = run_distributed(sc, args.duration, out, domain_id=domain,
                              discovery_range=args.discovery_range, record=record,
                              node_overrides=over)
        ls = res.lockstep
        n = ls['steps']
        r = {'mode': _mode(variant), 'rate': ls['steps_per_s'], 'steps': n,
             'cpu_us_per_step': {'cavity': 1e6 * ls.get('cpu_s', 0.0) / max(1, n)}}
        logs = Path(out) / 'distributed' / 'logs'
        for node in ('llrf_node', 'tuner_node'):
            m = re.search(r'cpu ([0-9.]+) s', (logs / f'{node}.log').read_text())
            r['cpu_us_per_step'][node.split('_')[0]] = (1e6 * float(m.group(1)) / max(1, n)
                                                        if m else float('nan'))
        if record:
            info = bag_info(Path(out) / 'bag')
            # the step schedule's topics (the bag also holds /cavity/status: 'running' and
            # 'finished', two messages; and any event topics, not per step)
            counts = {t: v['count'] for t, v in info['topics'].items() if t in RECORDED_TOPICS}
            want = {t: n for t in RECORDED_TOPICS if t in counts}
            r['status_messages'] = info['topics'].get(T.STATUS, {}).get('count', 0)
            want['/tuner/piezo'] = -(-n // ls['tuner_rate_divider'])
            want['/clock'] = -(-n // 100)
            r['counts_ok'] = counts == want
            r['messages'] = info['message_count']
            r['mb_per_sim_s'] = info['bag_size'] / 1e6 / (n * sc.plant.ts_s)
    return r


def _mode(variant) -> str:
    if variant is None:
        return 'without bag'
    return 'with bag' + (' (' + ', '.join(f'{k} {v}' for k, v in variant) + ')'
                              if variant else '')


def _variant(text):
    """'name:=value,name:=value' -> ((name, value), ...) of cavity-node parameters."""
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
    ap.add_argument('--bag', default='', metavar='NAME:=VALUE,...',
                    help='cavity-node parameters of the recorded runs (default: none)')
    ap.add_argument('--also', default=None, metavar='NAME:=VALUE,...',
                    help='a third kind of run: recorded with these cavity-node parameters')
    ap.add_argument('--json', default=None, metavar='FILE', help='also write the runs as JSON')
    ap.add_argument('--check', action='store_true',
                    help='exit 1 if the ratio is below 0.95 or a bag misses a message')
    args = ap.parse_args(argv)
    modes = [None, _variant(args.bag)] + ([_variant(args.also)] if args.also else [])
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
                extra = (f'; {r["messages"]} messages, per topic = steps: {r["counts_ok"]}; '
                         f'{r["mb_per_sim_s"]:.1f} MB per simulated s')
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
              f'(slow-down {100 * (1 - ratio):.1f} %, target <= 5 %); rounds: '
              + ', '.join(f'{x:.3f}' for x in ratios[m]))
    ok = all(r['counts_ok'] for r in runs if 'counts_ok' in r)
    print(f'every bag has one message per step per topic: {ok}')
    print('load average after: %.2f %.2f %.2f' % os.getloadavg())
    if args.json:
        Path(args.json).write_text(json.dumps({'runs': runs, 'ratios': {
            _mode(m): v for m, v in ratios.items()}}, indent=1))
    if args.check and (statistics.median(ratios[modes[1]]) < 0.95 or not ok):
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())

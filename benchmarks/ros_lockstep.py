"""Benchmark: the distributed lockstep rate (simulated steps per wall second), scenario 5.

Starts cavity_node (the benchmark's, ``benchmarks/pingpong_node.py``: the production lockstep
plus the baselines), llrf_node and tuner_node (the benchmark's, ``benchmarks/echo_node.py``: the
production nodes plus a ping echo) as separate processes (run_distributed) and, in
the same run and the same processes, measures two baselines with the same message type
(Vector3Stamped), QoS and waiting code as the lockstep, and no computation:

* pair:    a bare publish/echo round trip between two processes (cavity_node <-> llrf_node);
* pattern: the lockstep's message pattern without any computation: the cavity node pings
           both controllers at once and waits for both echoes (what one step of scenario 5
           needs at the very least: the tuner answers every sample, rate_divider = 1).

The baselines are measured in blocks interleaved with the run (before it, between its 10
segments, after it; the lockstep rate excludes those pauses), so that a drift of the machine's
load (other processes) affects both figures alike.  Prints the figures and the ratios; target: lockstep >= 0.8 x
baseline.  ``--repeat N`` repeats the whole measurement and prints the median.
"""
import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

from virtual_cavity.sim.config import load_scenario
from virtual_cavity.orchestration.orchestrate import run_distributed

#: the repository root: ``python -m benchmarks.pingpong_node`` is found from there
ROOT = Path(__file__).resolve().parents[1]
#: the benchmark's nodes (``benchmarks.pingpong_node.NODE_MODULES``, named here so that this
#: script imports no ROS 2 module): the cavity node with the baselines, the echoing controllers
NODE_MODULES = {'cavity': 'benchmarks.pingpong_node', 'llrf': 'benchmarks.llrf_echo_node',
                'tuner': 'benchmarks.tuner_echo_node'}


def node_env() -> dict:
    """The environment of the nodes: this one, with the repository root on PYTHONPATH."""
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(ROOT)] + [p for p in env.get('PYTHONPATH', '')
                                                       .split(os.pathsep) if p])
    return env


def one(args, domain):
    overrides = {}
    if args.rate_divider:
        overrides['tuner_node.rate_divider'] = args.rate_divider
    sc = load_scenario(5, overrides or None)
    with tempfile.TemporaryDirectory(prefix='vcav-bench-') as out:
        prefix = None
        if args.nice:
            prefix = {r: ['nice', '-n', str(args.nice)] for r in ('cavity', 'llrf', 'tuner')}
        cavity = {'baseline_round_trips': args.baseline}
        if args.tuner_lead is not None:
            cavity['tuner_lead_steps'] = args.tuner_lead
        if args.tuner_batch is not None:
            cavity['tuner_batch_steps'] = args.tuner_batch
        n = round(args.duration / sc.plant.ts_s)
        res = run_distributed(sc, args.duration, out, domain_id=domain,
                              discovery_range=args.discovery_range, node_prefix=prefix,
                              node_overrides={'cavity': cavity}, env=node_env(),
                              node_modules=NODE_MODULES,
                              run_timeout_s=90.0 + 2e-3 * (n + 2 * args.baseline))
    ls = res.lockstep
    b = ls['baseline']
    return {'lockstep': ls['steps_per_s'], 'pair': b['pair']['round_trips_per_s'],
            'pattern': b.get('pattern', b['pair'])['round_trips_per_s'],
            'steps': ls['steps'], 'rejected': sum(v for c in ls['rejected'].values()
                                                  for v in c.values()),
            'rate_divider': ls['tuner_rate_divider']}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=0.1,
                    help='simulated seconds of the lockstep run (default 0.1 = 10000 steps)')
    ap.add_argument('--baseline', type=int, default=8000,
                    help='round trips of each baseline (default 8000)')
    ap.add_argument('--repeat', type=int, default=1, help='repetitions (median printed)')
    ap.add_argument('--domain', type=int, default=97, help='ROS_DOMAIN_ID (default 97)')
    ap.add_argument('--discovery-range', default='LOCALHOST')
    ap.add_argument('--rate-divider', type=int, default=0,
                    help='override the tuner rate_divider (default: the scenario\'s)')
    ap.add_argument('--tuner-lead', type=int, default=None,
                    help="cavity_node tuner_lead_steps (default: the node's, -1 = the piezo "
                         'delay; 0 = wait for the tuner at every step)')
    ap.add_argument('--tuner-batch', type=int, default=None,
                    help="cavity_node tuner_batch_steps (default: the node's; 1 = no bursts)")
    ap.add_argument('--check', action='store_true', help='exit 1 if lockstep < 0.8 x pattern')
    ap.add_argument('--nice', type=int, default=0,
                    help='run the nodes with this niceness (e.g. -10 as root, to shield the '
                         'measurement from background jobs on a shared machine)')
    args = ap.parse_args(argv)
    runs = []
    print('load average before: %.2f %.2f %.2f (cores: %d)' % (os.getloadavg() + (os.cpu_count(),)))
    for i in range(args.repeat):
        r = one(args, args.domain)
        runs.append(r)
        print(f'run {i + 1}: {r["steps"]} steps, tuner rate_divider {r["rate_divider"]}: '
              f'lockstep {r["lockstep"]:,.0f} steps/s; baseline pair {r["pair"]:,.0f} '
              f'round trips/s, pattern {r["pattern"]:,.0f} round trips/s; ratio to pair '
              f'{r["lockstep"] / r["pair"]:.2f}, to pattern {r["lockstep"] / r["pattern"]:.2f}'
              f'; {r["rejected"]} answers rejected', flush=True)
    med = {k: statistics.median(r[k] for r in runs) for k in ('lockstep', 'pair', 'pattern')}
    ratio_pair = statistics.median(r['lockstep'] / r['pair'] for r in runs)
    ratio_pattern = statistics.median(r['lockstep'] / r['pattern'] for r in runs)
    print(f'baseline (pair, 2 processes, bare round trip): {med["pair"]:,.0f} round trips/s '
          f'({1e6 / med["pair"]:.0f} us)')
    print(f'baseline (pattern, both controllers echo):     {med["pattern"]:,.0f} round trips/s '
          f'({1e6 / med["pattern"]:.0f} us)')
    print(f'lockstep scenario 5:                           {med["lockstep"]:,.0f} steps/s '
          f'({1e6 / med["lockstep"]:.0f} us/step, {med["lockstep"] * 1e-5:.3f} x real time)')
    print('load average after: %.2f %.2f %.2f' % os.getloadavg())
    print(f'ratio lockstep / pattern baseline: {ratio_pattern:.2f} (target >= 0.8); '
          f'lockstep / pair baseline: {ratio_pair:.2f}')
    if args.check and ratio_pattern < 0.8:
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Throughput of `vcav sweep`: aggregate run-steps per second of a sweep of short closed-loop
runs, in one process, on a local pool of worker processes and on a Dask LocalCluster.

Prints, for each way of running, the run-steps/s of the whole sweep (wall time from the
submission of the first point to the last row written: the pool's start-up included; the
LocalCluster once with its start-up, once already running with its workers' kernels loaded,
as a cluster is) and whether its table is the one-process table bit for bit.

usage: .venv/bin/python benchmarks/sweep_rate.py [--points 64] [--duration 0.5] [--workers 2]
       [--no-dask] [--no-serial]
Target: >= 3 M run-steps/s on 2 cores (local pool).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from virtual_cavity.sim import sweep as S


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--points', type=int, default=64)
    ap.add_argument('--duration', type=float, default=0.5, help='simulated s per point')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--no-dask', action='store_true')
    ap.add_argument('--no-serial', action='store_true')
    args = ap.parse_args()
    n_kp = 8
    raw = {'scenario': 1, 'set': {'tuner_node.enable_s': 0.0}, 'duration_s': args.duration,
           'settle_s': min(0.1, args.duration / 2), 'parameters': {
               'tuner_node.kp': {'range': [0.1, 1.5], 'num': n_kp},
               'tuner_node.ki': {'range': [5.0, 400.0], 'num': max(1, args.points // n_kp),
                                 'scale': 'log'}}}
    spec = S.spec_from_mapping(raw, '<benchmark>')
    n = len(S.points(spec))
    S.run_point(spec.raw, spec.source, 0, S.points(spec)[0])      # kernels loaded here
    print(f'{n} points of {args.duration} s (scenario 1, tuner PI grid), '
          f'{n * args.duration / 1e-5 / 1e6:.2f} M run-steps')
    ways = []
    if not args.no_serial:
        ways.append(('one process', dict(workers=1)))
    ways.append((f'local pool of {args.workers} processes', dict(workers=args.workers)))
    cluster = None
    if not args.no_dask:
        ways.append((f'Dask LocalCluster of {args.workers} (started)',
                     dict(workers=args.workers, scheduler='local')))
        from dask.distributed import Client, LocalCluster
        cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        with Client(cluster) as c:                       # the workers load the kernels once
            c.run(S.run_point, spec.raw, spec.source, 0, S.points(spec)[0])
        ways.append((f'Dask cluster of {args.workers}, running', dict(
            workers=args.workers, scheduler=cluster.scheduler_address)))
    ref = None
    with tempfile.TemporaryDirectory() as tmp:
        for label, kw in ways:
            out = Path(tmp) / label.replace(' ', '_')
            t0 = time.perf_counter()
            s = S.run_sweep(spec, out, **kw)
            wall = time.perf_counter() - t0
            table = (out / 'results.csv').read_bytes()
            ref = ref or table
            print(f'{label:38s} {s["run_steps_per_s"] / 1e6:6.2f} M run-steps/s '
                  f'({wall:.2f} s wall; counts {s["counts"]}; '
                  f'table {"= " if table == ref else "!= "}the first)')
    if cluster is not None:
        cluster.close()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

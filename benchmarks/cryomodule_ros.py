"""Benchmark: the lockstep rate of the cryomodule over ROS 2 against one cavity's.

In pairs, alternating: ``run_distributed`` of cavity 0's scenario (the single-cavity lockstep:
cavity_node, llrf_node, tuner_node) and ``run_cryomodule_distributed`` of N cavities (the
cryomodule node and 2 N controllers), both of ``config/cryomodule.yaml``, the same duration.  The
rate of a run is the steps of a cavity over its lockstep's wall time (``cavity_run.json``:
``steps_per_s``; for the module the slowest cavity's: every cavity makes every step), without
the processes' start-up.  Each module run is checked against the in-process cryomodule bit for
bit (every field of every cavity).  The load average is printed beside each pair.

    python benchmarks/cryomodule_ros.py [--n 2 4 8] [--pairs 2] [--duration 0.05] [--domain 179]

``--controllers``: instead, pairs of module runs with the controllers a process each
(``per_cavity``) and in one process (``one_node``: ``cryomodule_controllers``), the order
alternating; each run's rate, its wall time from the call to the result (the processes'
start-up included) and its check against the in-process cryomodule.

    python benchmarks/cryomodule_ros.py --controllers --n 8 --pairs 3 --duration 0.05
"""
import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed
from virtual_cavity.orchestration.orchestrate import run_distributed
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_engine import run_cryomodule


def one_pair(n: int, duration: float, domain: int, tmp: Path) -> tuple[float, float, bool]:
    """(single-cavity steps/s, module steps/s, module bit-identical to in-process)."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': n})
    single = run_distributed(CM.cavity_scenarios(cms)[0], duration, tmp / 'single',
                             domain_id=domain, discovery_range='LOCALHOST')
    res = run_cryomodule_distributed(cms, duration, tmp / f'cm{n}', domain_id=domain)
    ref = run_cryomodule(cms, duration)
    same = all(np.array_equal(a.series.data[f], b.series.data[f])
               for a, b in zip(res.cavities, ref.cavities) for f in b.series.data)
    rate = min(c.lockstep['steps_per_s'] for c in res.cavities)
    return single.lockstep['steps_per_s'], rate, same


def module_run(cms, duration: float, domain: int, out: Path, controllers: str):
    """(module steps/s, wall time of the call [s], bit-identical to in-process) of one run."""
    t0 = time.monotonic()
    res = run_cryomodule_distributed(cms, duration, out, domain_id=domain,
                                     controllers=controllers)
    wall = time.monotonic() - t0
    ref = run_cryomodule(cms, duration)
    same = all(np.array_equal(a.series.data[f], b.series.data[f])
               for a, b in zip(res.cavities, ref.cavities) for f in b.series.data)
    return min(c.lockstep['steps_per_s'] for c in res.cavities), wall, same


def compare_controllers(n: int, pairs: int, duration: float, domain: int, tmp: Path) -> None:
    """Pairs of per_cavity and one_node runs of ``n`` cavities, the order alternating."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': n})
    ratios = []
    for k in range(pairs):
        order = ('per_cavity', 'one_node') if k % 2 == 0 else ('one_node', 'per_cavity')
        got = {}
        for mode in order:
            load = os.getloadavg()[0]
            got[mode] = module_run(cms, duration, domain, tmp / f'cm{n}-{mode}', mode) + (load,)
        ratios.append(got['one_node'][0] / got['per_cavity'][0])
        print(f'{n} cavities, pair {k + 1} ({order[0]} first): ' + '; '.join(
            f'{m} {r:.0f} steps/s, {w:.1f} s wall, bit-identical {s}, load {ld:.1f}'
            for m, (r, w, s, ld) in got.items()) + f'; one_node / per_cavity {ratios[-1]:.3f}',
            flush=True)
    print(f'{n} cavities: median one_node / per_cavity {statistics.median(ratios):.3f}',
          flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--n', type=int, nargs='+', default=[2, 4, 8])
    p.add_argument('--pairs', type=int, default=2)
    p.add_argument('--duration', type=float, default=0.05)
    p.add_argument('--domain', type=int, default=179)
    p.add_argument('--controllers', action='store_true',
                   help='pairs of module runs: per_cavity against one_node')
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix='vcav-cmros-') as d:
        for n in a.n:
            if a.controllers:
                compare_controllers(n, a.pairs, a.duration, a.domain, Path(d))
                continue
            ratios = []
            for k in range(a.pairs):
                one, mod, same = one_pair(n, a.duration, a.domain, Path(d))
                ratios.append(mod / one)
                print(f'{n} cavities, pair {k + 1}: one cavity {one:.0f} steps/s, module {mod:.0f} '
                      f'steps/s (ratio {mod / one:.3f}; x N = {n * mod / one:.2f} cavity-steps '
                      f'per single-cavity step); bit-identical {same}; load '
                      f'{os.getloadavg()[0]:.1f}', flush=True)
            print(f'{n} cavities: median ratio {statistics.median(ratios):.3f}', flush=True)


if __name__ == '__main__':
    main()

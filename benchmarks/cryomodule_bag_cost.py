"""Benchmark: what the bags cost an in-process cryomodule run (``vcav run cryomodule --engine
inprocess``, docs/cryomodule.md "Recording").

In pairs, the order alternating from pair to pair: the same run once with its bags (a bag per
cavity, out/bag/cav<i>) and once with ``--no-bag``, each a ``vcav run`` process of its own.  The
figure of a run is its ``wall_time_s`` (metrics.json: the run and its open-loop twin, the bags
finalised, without the start-up); the bytes of the bags and the load average (1 min) before
each run are printed beside it.

    python benchmarks/cryomodule_bag_cost.py [--pairs 4] [--duration 2] [--n 8]
        [--topology per_cavity] [--no-open-loop]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def one_run(out: Path, bag: bool, a) -> tuple[float, float, int]:
    """(wall time of the run [s], its CPU time [s], bytes of its bags)."""
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule', '--engine',
           'inprocess', '--duration', str(a.duration), '--quiet', '--no-figures', '--out',
           str(out), '--set', f'cryomodule.n_cavities={a.n}', '--set',
           f'cryomodule.topology={a.topology}']
    cmd += [] if bag else ['--no-bag']
    cmd += ['--no-open-loop'] if a.no_open_loop else []
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=3600)
    doc = json.loads((out / 'metrics.json').read_text())
    size = sum(f.stat().st_size for f in (out / 'bag').rglob('*') if f.is_file()) if bag else 0
    return doc['wall_time_s'], doc['cpu_time_s'], size


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--pairs', type=int, default=4)
    p.add_argument('--duration', type=float, default=2.0)
    p.add_argument('--n', type=int, default=8)
    p.add_argument('--topology', default='per_cavity')
    p.add_argument('--no-open-loop', action='store_true')
    a = p.parse_args()
    ratios = []
    with tempfile.TemporaryDirectory(prefix='vcav-cmbag-') as d:
        for k in range(a.pairs):
            order = (True, False) if k % 2 == 0 else (False, True)
            wall = {}
            for bag in order:
                load = os.getloadavg()[0]
                wall[bag], cpu, size = one_run(Path(d) / ('bag' if bag else 'nobag'), bag, a)
                print(f'pair {k + 1}: {"bag   " if bag else "no bag"} {wall[bag]:.2f} s wall, '
                      f'{cpu:.2f} s CPU, {size / 1e6:.0f} MB of bags (load {load:.1f})',
                      flush=True)
            ratios.append(wall[True] / wall[False])
            print(f'pair {k + 1}: with / without {ratios[-1]:.3f}', flush=True)
    print(f'median with / without: {statistics.median(ratios):.3f} ({a.pairs} pairs, '
          f'{a.n} cavities x {a.duration:g} s, {a.topology})')


if __name__ == '__main__':
    main()

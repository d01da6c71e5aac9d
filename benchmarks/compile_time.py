"""Benchmark: the compiled kernels' first-run compile time and the cached start-up.

Runs, in fresh processes with an empty kernel cache (a temporary NUMBA_CACHE_DIR):
1. ``compile_kernels()`` (every kernel with the argument types the engines use): compiles;
2. the same again: loads the cache;
and prints the time inside the process and the whole process wall (Python, numpy, scipy and
numba imports included).  The first run after an install or a change of the kernel sources pays
the compile time once; every later run and every node process the cached start-up.
"""
import argparse
import subprocess
import sys
import tempfile
import time
import os

CODE = ('import time; t = time.perf_counter(); from virtual_cavity.sim.engine import compile_kernels; '
        'ti = time.perf_counter() - t; print(ti, compile_kernels())')


def run(env):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, '-c', CODE], env=env, capture_output=True, text=True,
                       check=True)
    wall = time.perf_counter() - t0
    imports, kernels = (float(x) for x in r.stdout.split())
    return wall, imports, kernels


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--repeat', type=int, default=2, help='cold/warm pairs (default 2)')
    args = ap.parse_args()
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            cold = run(env)
            warm = run(env)
        print(f'round {i + 1}: first run (compiles): kernels {cold[2]:.2f} s, process {cold[0]:.2f} s; '
              f'cached: kernels {warm[2]:.3f} s, imports {warm[1]:.2f} s, process {warm[0]:.2f} s')


if __name__ == '__main__':
    main()

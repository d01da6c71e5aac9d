"""Benchmark: simulated seconds per wall second of the in-process engine (one core).

Scenario 5 (ADRC RF loop, PI + AFF tuner loop), 20 mechanical modes, Ts = 1e-5 s.  Prints the
rate and the per-step cost of each part (plant, LLRF controller, tuner controller) measured in
the same run, so that what dominates is visible.  Target (issue 2): >= 10 x real time.
"""
import argparse
import time

from virtual_cavity.config import load_scenario
from virtual_cavity.engine import make_objects, run_inprocess


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--duration', type=float, default=0.5, help='simulated seconds (default 0.5)')
    args = ap.parse_args()
    sc = load_scenario(5)
    n_modes = len(sc.plant.mechanics.omega_n_rad_s)
    t0 = time.perf_counter()
    res = run_inprocess(sc, args.duration)
    wall = time.perf_counter() - t0
    n = len(res.series)
    rate = n * sc.plant.ts_s / wall
    print(f'scenario 5, {n_modes} modes, Ts = {sc.plant.ts_s:g} s: {n} steps in {wall:.2f} s wall')
    print(f'in-process rate: {rate:.3f} simulated s per wall s '
          f'({n / wall:,.0f} steps/s, {wall / n * 1e6:.2f} us/step); target >= 10')
    # parts, same run conditions (single-threaded BLAS, as the engine runs)
    from threadpoolctl import threadpool_limits
    blas = threadpool_limits(limits=1, user_api='blas')
    plant, llrf, tuner = make_objects(sc)
    m = 50000
    t = time.perf_counter()
    for _ in range(m):
        s = plant.sample()
        plant.step(0.3, 1.0)
    tp = (time.perf_counter() - t) / m
    t = time.perf_counter()
    for k in range(m):
        llrf.step(k * 1e-5, 9e6, 1e3)
    tl = (time.perf_counter() - t) / m
    t = time.perf_counter()
    for k in range(m):
        tuner.step(k * 1e-5, 1.0)
    tt = (time.perf_counter() - t) / m
    blas.restore_original_limits()
    print(f'per step: plant {tp * 1e6:.2f} us, llrf {tl * 1e6:.2f} us, tuner {tt * 1e6:.2f} us, '
          f'engine loop overhead {(wall / n - tp - tl - tt) * 1e6:.2f} us')


if __name__ == '__main__':
    main()

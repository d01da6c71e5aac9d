"""Benchmark: the in-process engine's step, compiled, against the pure-Python reference loop.

Scenario 5 (ADRC RF loop, PI + AFF tuner loop), Ts = 1e-5 s, one core.  Measured in the same
run, each the best of ``--repeat`` rounds:

- the compiled closed loop (:func:`virtual_cavity.sim.blockloop.run_block`, blocks of 8192 steps,
  the microphonics normals drawn per block as the engine does), 20 modes and 100 modes;
- ``run_inprocess`` as ``vcav run`` calls it (series kept per block);
- the loop with controllers of the user's own (plain Python objects) around the compiled plant;
- the pure-Python reference loop: the dense numpy plant (reference_plant) with the controllers
  called from Python, as the engine ran before the compiled core.

The 100-mode table is given through the configuration, as a user would: a scenario file (a
copy of config/scenario5.yaml whose ``/**.mechanics`` lists have 100 entries, one per mode;
``--modes-file`` keeps it, ``vcav run FILE`` runs it), read on top of config/plant.yaml.

Targets (issue 10): compiled closed loop >= 25 x real time (<= 0.4 us/step); 100 modes at
most 2.5 x the 20-mode step.
"""
import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'test'))

from virtual_cavity.sim.config import load_scenario  # noqa: E402
from virtual_cavity.sim.engine import (DivergenceCheck, _compiled_block, make_objects,  # noqa: E402
                                   run_inprocess)
from virtual_cavity.sim.series import Series  # noqa: E402


def modes_file(path: Path, n: int, all_driven: bool = False) -> Path:
    """A scenario-5 file with ``n`` mechanical modes (the paper's 4 + n - 4 between 250 Hz and
    1.5 kHz), Lorentz couplings that keep 600 Hz static LFD at 9 MV; the microphonics drive the
    paper's 4 main modes, as the default table does (``all_driven``: every mode)."""
    rng = np.random.default_rng(7)
    base = load_scenario(5).plant.mechanics
    f_extra = np.linspace(250.0, 1500.0, n - 4)
    omega = list(base.omega_n_rad_s[:4]) + [round(2 * math.pi * f, 3) for f in f_extra]
    zeta = list(base.damping_ratio[:4]) + [round(float(z), 5) for z in rng.uniform(0.003, 0.006, n - 4)]
    kl_total = sum(base.lorentz_hz_per_mv_m2)
    kl = [round(kl_total / n, 6)] * n
    kp = list(base.piezo_hz_per_v[:4]) + [0.01 * (-1) ** i for i in range(n - 4)]
    w = [1.0] * n if all_driven else [1.0] * 4 + [0.0] * (n - 4)
    doc = yaml.safe_load((ROOT / 'config' / 'scenario5.yaml').read_text())
    shared = doc.setdefault('/**', {}).setdefault('ros__parameters', {})
    shared['mechanics'] = {k: [float(x) for x in v] for k, v in (
        ('omega_n_rad_s', omega), ('damping_ratio', zeta), ('lorentz_hz_per_mv_m2', kl),
        ('piezo_hz_per_v', kp), ('microphonics_weight', w))}
    path.write_text(f'# scenario 5 with {n} mechanical modes (benchmarks/inprocess_rate.py):\n'
                    f'# vcav run {path.name}\n' + yaml.safe_dump(doc, sort_keys=False))
    return path


def compiled_us_per_step(sc, steps: int, repeat: int) -> float:
    """Best µs per step of the compiled loop, in blocks of 8192, over ``repeat`` rounds."""
    best = math.inf
    for _ in range(repeat):
        plant, llrf, tuner = make_objects(sc)
        chk = DivergenceCheck(sc, 100, plant)
        step_block = _compiled_block(plant, llrf, tuner, sc, chk, np.zeros(0), steps)
        blk = Series.empty(8192, sc.plant.ts_s)
        done = 0
        t0 = time.perf_counter()
        while done < steps:
            m = min(8192, steps - done)
            k, code = step_block(blk, m)
            assert code == 0, code
            done += k
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def timed(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


class Wrapped:
    """A controller of the user's own: a plain Python object in front of the built-in one."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def step(self, *args):
        return self.ctrl.step(*args)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=2.0,
                    help='simulated seconds of the compiled runs (default 2)')
    ap.add_argument('--reference-duration', type=float, default=0.2,
                    help='simulated seconds of the pure-Python reference loop (default 0.2)')
    ap.add_argument('--repeat', type=int, default=5, help='rounds, the best counts (default 5)')
    ap.add_argument('--modes', type=int, default=100, help='size of the large mode table (100)')
    ap.add_argument('--modes-file', type=Path, default=None,
                    help='where to write the large mode table (default: a temporary file)')
    args = ap.parse_args()
    from test_stepcore import reference_run

    sc = load_scenario(5)
    ts = sc.plant.ts_s
    n = int(round(args.duration / ts))
    n20 = len(sc.plant.mechanics.omega_n_rad_s)
    tmp = tempfile.TemporaryDirectory()
    mf = args.modes_file or Path(tmp.name) / f'scenario5_{args.modes}modes.yaml'
    modes_file(mf, args.modes)
    sc_big = load_scenario(mf)
    sc_all = load_scenario(modes_file(Path(tmp.name) / 'all_driven.yaml', args.modes, True))
    run_inprocess(sc, 0.001)                      # compile (or load the cache) first
    run_inprocess(sc_big, 0.001)
    run_inprocess(sc_all, 0.001)

    t20 = compiled_us_per_step(sc, n, args.repeat)
    tbig = compiled_us_per_step(sc_big, n, args.repeat)
    tall = compiled_us_per_step(sc_all, n, args.repeat)
    t_eng = timed(lambda: len(run_inprocess(sc, args.duration).series), args.repeat)

    def user_loop():
        _, llrf, tuner = make_objects(sc)
        m = n // 4
        return len(run_inprocess(sc, m * ts, llrf=Wrapped(llrf), tuner=Wrapped(tuner)).series)
    t_user = timed(user_loop, args.repeat)
    m_ref = int(round(args.reference_duration / ts))
    t_ref = timed(lambda: len(reference_run(sc, m_ref)), 1)

    def line(name, us):
        print(f'  {name:<58} {us:7.3f} us/step  {ts / (us * 1e-6):7.2f} x real time')
    print(f'scenario 5, Ts = {ts:g} s, one core; best of {args.repeat} rounds '
          f'({args.duration:g} s simulated per compiled run)')
    line(f'compiled closed loop, {n20} modes (target >= 25 x)', t20)
    line(f'compiled closed loop, {args.modes} modes (from {mf.name})', tbig)
    line(f'  the same, microphonics into all {args.modes} modes', tall)
    line('run_inprocess (series kept, as vcav run)', t_eng)
    line('controllers of your own (Python objects) + compiled plant', t_user)
    line('pure-Python reference loop (dense numpy plant)', t_ref)
    print(f'  {args.modes} modes / {n20} modes: {tbig / t20:.2f} (target <= 2.5)')
    print(f'  compiled / reference: {t_ref / t20:.1f} x faster')


if __name__ == '__main__':
    main()

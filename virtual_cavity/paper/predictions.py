"""The linear predictions beside the simulations (:mod:`virtual_cavity.analysis.loop_analysis`):
the tunings (tuner ADRC by the one rule of :mod:`virtual_cavity.analysis.tuning`, the RF ADRC at
the RF PI's crossover), the linear RMS of a run, the suppression under other readings
of the paper's open points and the collocated variant of the PI tuner loop.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from scipy import optimize

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.analysis import tuning
from virtual_cavity.analysis.calibrate import design_crossover_of
from virtual_cavity.model.mechanics import Mechanics
from virtual_cavity.paper.pool import TaskQueue
from virtual_cavity.paper.specs import (ADRC_BOUNDS_HZ, ADRC_FO_HZ, ADRC_KC_HZ, NO_DELAY, TWO_PI,
                                        RunSpec, load_spec, paper_scenario, rf_adrc_overrides)
from virtual_cavity.sim.engine import open_loop_variant


def _adrc_evaluator(delay: bool):
    """(evaluate, check) of the tuner ADRC of scenario 3 at a point (``fo_hz``, ``kc_hz``):
    evaluate gives the spectral radius, the growth rate [1/s] of an unstable loop and the
    stationary RMS [Hz] (random + the line, the score) of a stable one; check its margins and
    whether the rule of :mod:`virtual_cavity.analysis.tuning` admits it."""
    base = paper_scenario(3, None if delay else NO_DELAY)
    plant = la.piezo_path(base.plant, base.plant.piezo.delay_s, measured=True)
    mic = base.plant.microphonics
    loops = {}

    def loop(p):
        tu = dataclasses.replace(base.tuner, observer_pole_hz=float(p['fo_hz']),
                                 adrc_kc_rad_s=float(TWO_PI * p['kc_hz']))
        return la.tuner_loop(dataclasses.replace(base, tuner=tu), plant=plant)

    def evaluate(p):
        lp = loops[(p['fo_hz'], p['kc_hz'])] = loop(p)
        rho = lp.spectral_radius
        row = {'stable': rho < 1.0, 'spectral_radius': rho,
               'growth_per_s': math.log(rho) / base.plant.ts_s if rho >= 1.0 else 0.0}
        if rho >= 1.0:
            return {**row, 'score': math.nan, 'admissible': False, 'why': 'unstable'}
        line = lp.line_amplitude_hz(mic.line_hz, mic.line_amplitude_hz)
        rms = math.hypot(lp.stationary_rms_hz(), line / math.sqrt(2))
        return {**row, 'rms_hz': rms, 'line_hz': line, 'score': rms}

    def check(row):
        m = loops[(row['fo_hz'], row['kc_hz'])].margins()
        ok, why = tuning.admits(m)
        return {'admissible': ok, 'why': why, 'gain_margin_db': m['gain_margin_db_scan'],
                'phase_margin_deg': m['phase_margin_deg']}
    return evaluate, check


def adrc_tuning(delay: bool) -> dict[str, object]:
    """The tuner ADRC tuned by the rule of :mod:`virtual_cavity.analysis.tuning` on the linear
    model (no realisation: no seed both tunes and scores): the grid (extended at an edge), the
    tuned point, whether it is interior, and the paper's own point (observer 50 Hz, kc 2 pi 50)."""
    evaluate, check = _adrc_evaluator(delay)
    res = tuning.tune(evaluate, {'fo_hz': ADRC_FO_HZ, 'kc_hz': ADRC_KC_HZ},
                      bounds=ADRC_BOUNDS_HZ, check=check)
    paper = {'fo_hz': 50.0, 'kc_hz': 50.0}
    paper.update(evaluate(paper))
    paper.update(check(paper))
    return {'best': res.best, 'best_row': res.best_row, 'interior': res.interior,
            'at_bound': res.at_bound, 'extensions': res.extensions, 'axes': res.axes,
            'rows': sorted(res.rows, key=lambda r: (r['fo_hz'], r['kc_hz'])), 'paper': paper}


def rf_adrc_matched_kp() -> dict[str, float]:
    """The RF ADRC gain kp [rad/s] (Kp = diag(kp, kp)) at which its loop crosses over where the
    RF PI's does (scenario 2 vs scenario 1, the exact discrete loops; scipy's brentq), and both
    crossovers [Hz] at the paper's gains."""
    sc1, sc2 = paper_scenario(1), paper_scenario(2)
    # the crossovers lie between 1 and 3 kHz: a log grid over 100 Hz - 20 kHz resolves them
    f = np.geomspace(100.0, 20000.0, 2000)

    def crossover(sc, algorithm):
        lp = la.rf_loop(sc, algorithm)
        return la.margins_from_response(f, lp.loop_gain(f))['gain_crossover_hz']
    pi_hz = crossover(sc1, 'pi')
    paper_hz = crossover(sc2, 'adrc')
    k0 = sc2.llrf.adrc_kp_rad_s[0]

    def gap(k):
        sc = paper_scenario(2, rf_adrc_overrides(k))
        return crossover(sc, 'adrc') - pi_hz
    k = optimize.brentq(gap, 0.2 * k0, k0 * 1.0, xtol=0.1)
    return {'kp_rad_s': float(k), 'paper_kp_rad_s': float(k0), 'pi_crossover_hz': pi_hz,
            'paper_adrc_crossover_hz': paper_hz,
            'matched_crossover_hz': pi_hz + gap(k)}


#: the linear tasks that need no run: the tunings, and the analyses of other readings
LINEAR_TASKS = ('adrc_delay', 'adrc_no_delay', 'rf_adrc_matched', 'alternatives', 'collocated')


def _tuning(name: str):
    """One task of :data:`LINEAR_TASKS` by name (a task of the process pool)."""
    if name == 'rf_adrc_matched':
        return rf_adrc_matched_kp()
    if name == 'alternatives':
        return alternatives_table()
    if name == 'collocated':
        return collocated_variant()
    return adrc_tuning(name == 'adrc_delay')


def queue_tunings(q: TaskQueue, done: Callable[[dict], None]) -> None:
    """Queue every task of :data:`LINEAR_TASKS` on ``q``, ahead of any run; ``done(results)``
    (by name) runs once all have ended."""
    got: dict[str, object] = {}

    def one(name):
        def end(result):
            got[name] = result
            if len(got) == len(LINEAR_TASKS):
                done({n: got[n] for n in LINEAR_TASKS})
        return end
    for n in LINEAR_TASKS:
        q.add(math.inf, _tuning, n, one(n))


def tunings(jobs: int = 1) -> dict[str, object]:
    """Every tuning of the reproduction (the tuner ADRC with and without the delay, the RF ADRC
    at the RF PI's crossover) and the linear analyses that need no run (``alternatives``,
    ``collocated``); on ``jobs`` worker processes (fresh interpreters) when above 1."""
    out: dict[str, object] = {}
    q = TaskQueue(jobs)
    queue_tunings(q, out.update)
    q.run()
    return out


def linear_prediction(spec: RunSpec, t0_s: float, t1_s: float) -> dict[str, float]:
    sc = load_spec(spec)
    lp = la.tuner_loop(sc)
    mic = sc.plant.microphonics
    out = {'stable': lp.stable, 'spectral_radius': lp.spectral_radius}
    if lp.stable:
        line = lp.line_amplitude_hz(mic.line_hz, mic.line_amplitude_hz)
        out['stationary_random_rms_hz'] = lp.stationary_rms_hz()
        out['window_random_rms_hz'] = lp.window_rms_hz(t0_s, t1_s)
        out['line_amplitude_hz'] = line
        out['window_total_rms_hz'] = math.hypot(out['window_random_rms_hz'], line / math.sqrt(2))
        out['stationary_total_rms_hz'] = math.hypot(out['stationary_random_rms_hz'],
                                                    line / math.sqrt(2))
    return out


def alternatives_table() -> list[dict[str, object]]:
    """Predicted PI-tuner suppression under other readings of the open points (linear model)."""
    sc = paper_scenario(1)
    p = sc.plant
    mech = Mechanics(p.mechanics, p.piezo, p.ts_s, 1.7)
    eq_rms = [float(1 / math.sqrt(v)) for v in mech.var_unit[:4]] + [0.0] * 16
    b = 1.0 / 3.5714e-5 / TWO_PI
    weights = [('equal force on modes 1-4 (the model)', None),
               ('equal RMS per mode, modes 1-4', eq_rms),
               ('mode 1 (41.7 Hz) only', [1.0] + [0.0] * 19),
               ('modes 1 and 2 only', [1.0, 1.0] + [0.0] * 18),
               ('equal force on all 20 modes', [1.0] * 20)]
    rows = []
    for name, w in weights:
        for k in (4.0, 8.0, 20.0):
            ov = {'piezo.static_hz_per_v': k, 'piezo.corner_hz': b / (TWO_PI * k)}
            if w is not None:
                ov['mechanics.microphonics_weight'] = w
            s = paper_scenario(1, ov)
            lp = la.tuner_loop(s)
            lo = la.tuner_loop(open_loop_variant(s))
            mic = s.plant.microphonics
            row = {'weights': name, 'k': k, 'stable': lp.stable,
                   'design_crossover_hz': design_crossover_of(s)}
            if lp.stable:
                line = lp.line_amplitude_hz(mic.line_hz, mic.line_amplitude_hz)
                cl = math.hypot(lp.stationary_rms_hz(), line / math.sqrt(2))
                op = math.hypot(lo.stationary_rms_hz(), mic.line_amplitude_hz / math.sqrt(2))
                row['suppression_random'] = lo.stationary_rms_hz() / lp.stationary_rms_hz()
                row['suppression_total'] = op / cl
            rows.append(row)
    return rows


def collocated_variant() -> dict[str, dict[str, float]]:
    """PI tuner loop with the modal piezo couplings given the sign of the quasi-static path."""
    out = {}
    for name, ov in (('model (signed couplings)', {}),
                     ('collocated (|KP|, all positive)',
                      {'mechanics.piezo_hz_per_v':
                       [abs(x) for x in paper_scenario(1).plant.mechanics.piezo_hz_per_v]})):
        lp = la.tuner_loop(paper_scenario(1, ov or None))
        m = lp.margins()
        out[name] = {'gain_margin_db': m['gain_margin_db_scan'],
                     'phase_margin_deg': m['phase_margin_deg'],
                     'max_sensitivity_db': m['max_sensitivity_db'],
                     'max_sensitivity_hz': m['max_sensitivity_hz'],
                     'random_rms_hz': lp.stationary_rms_hz()}
    return out


"""The linear predictions beside the simulations (:mod:`virtual_cavity.analysis.loop_analysis`):
the tuner-ADRC stability scan, the linear RMS of a run, the suppression under other readings
of the paper's open points and the collocated variant of the PI tuner loop.
"""
from __future__ import annotations

import dataclasses
import math

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.analysis.calibrate import design_crossover_of
from virtual_cavity.model.mechanics import Mechanics
from virtual_cavity.paper.specs import (ADRC_FO_HZ, ADRC_KC_HZ, NO_DELAY, TWO_PI, RunSpec, load_spec,
                                        paper_scenario)
from virtual_cavity.sim.engine import open_loop_variant


def adrc_scan(delay: bool) -> list[dict[str, object]]:
    """Linear stability and predicted RMS of the tuner ADRC over (observer pole, kc) grids."""
    base = paper_scenario(3, None if delay else NO_DELAY)
    plant = la.piezo_path(base.plant)
    rows = []
    for fo in ADRC_FO_HZ:
        for kc in ADRC_KC_HZ:
            tu = dataclasses.replace(base.tuner, observer_pole_hz=float(fo),
                                     adrc_kc_rad_s=float(TWO_PI * kc))
            lp = la.tuner_loop(dataclasses.replace(base, tuner=tu), plant=plant)
            rho = lp.spectral_radius
            row = {'fo_hz': fo, 'kc_hz': kc, 'stable': rho < 1.0,
                   'growth_per_s': math.log(rho) / base.plant.ts_s if rho >= 1.0 else 0.0}
            if rho < 1.0:
                row['rms_hz'] = lp.stationary_rms_hz()
                row['line_hz'] = lp.line_amplitude_hz(base.plant.microphonics.line_hz,
                                                      base.plant.microphonics.line_amplitude_hz)
                row['gain_factor'] = la.critical_gain_factor(lp.plant, lp.controller)
            rows.append(row)
    return rows


def best_adrc(rows: list[dict[str, object]], min_gain_factor: float = 2.0) -> tuple[float, float]:
    ok = [r for r in rows if r['stable'] and r.get('gain_factor', 0) >= min_gain_factor]
    r = min(ok, key=lambda r: r['rms_hz'])
    return float(r['fo_hz']), float(r['kc_hz'])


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


"""The latency a tuner loop can take: the critical loop delay and the margins with measured
communication latencies added to the piezo delay."""
from __future__ import annotations

import math

from virtual_cavity.analysis.loop_analysis.tuner import tuner_loop
from virtual_cavity.sim.scenario import Scenario


def critical_delay_s(sc: Scenario, d_max_s: float = 0.05, rel_tol: float = 1e-3,
                     modes: bool = True) -> float:
    """Smallest loop delay [s] (piezo delay plus latency) at which the scenario's linearised
    tuner loop is unstable, by bisection on the spectral radius (the loop is assumed stable
    below it); ``inf`` if stable up to ``d_max_s``, 0 if unstable with no delay at all.

    The delay margin of the loop: for a real-time run, ``critical_delay_s - piezo delay`` is
    the latency the tuner loop can take.
    """
    def stable(d):
        return tuner_loop(sc, delay_s=d, modes=modes).stable
    lo, hi = 0.0, max(sc.plant.piezo.delay_s, sc.plant.ts_s)
    if not stable(lo):
        return 0.0
    while stable(hi):
        lo, hi = hi, 2.0 * hi
        if hi > d_max_s:
            return math.inf
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


#: latencies above this are not analysed by :func:`latency_margins` [s]
MAX_LATENCY_S = 0.05


def latency_margins(sc: Scenario, latencies_s: dict[str, float]) -> dict[str, object]:
    """The scenario's tuner loop with measured communication latencies added to the piezo
    delay: for each named latency [s] (e.g. ``{'p50': ..., 'p99': ...}``) whether the
    linearised loop is stable and its margins (gain margin [dB], phase margin [deg], gain and
    phase crossover [Hz]); and ``latency_limit_s``, the latency [s] at which the loop becomes
    unstable (:func:`critical_delay_s` less the piezo delay; ``inf`` when none up to 50 ms).
    A latency above ``MAX_LATENCY_S`` is not analysed (``stable`` None, with a note).
    """
    pz = sc.plant.piezo.delay_s
    out: dict[str, object] = {'piezo_delay_s': pz}
    for name, lat in latencies_s.items():
        if lat is None or not math.isfinite(lat):
            continue
        if lat > MAX_LATENCY_S:
            # (a delay line of one state per tuner period: seconds of latency would take
            # minutes of eigenvalues, and no tuner loop here holds 50 ms)
            out[name] = {'latency_s': float(lat), 'stable': None,
                         'note': f'not analysed: beyond {1e3 * MAX_LATENCY_S:g} ms'}
            continue
        loop = tuner_loop(sc, delay_s=pz + max(0.0, float(lat)))
        m = loop.margins() if loop.stable else {}
        out[name] = {'latency_s': float(lat), 'stable': loop.stable,
                     'spectral_radius': loop.spectral_radius,
                     'gain_margin_db': m.get('gain_margin_db'),
                     'phase_margin_deg': m.get('phase_margin_deg'),
                     'gain_crossover_hz': m.get('gain_crossover_hz'),
                     'phase_crossover_hz': m.get('phase_crossover_hz')}
    crit = critical_delay_s(sc)
    out['latency_limit_s'] = crit - pz if math.isfinite(crit) and crit > 0 else (
        math.inf if not math.isfinite(crit) else 0.0)
    return out

"""Closing a discrete loop ``y = P [V; n] + d``, ``V = C_eq y``: the closed-loop state space
and the critical gain factor (the gain margin by bisection on the spectral radius)."""
from __future__ import annotations

import math

import control as ct
import numpy as np


def critical_gain_factor(plant: ct.StateSpace, ctrl: ct.StateSpace, k_max: float = 1e4,
                         rel_tol: float = 1e-4) -> float:
    """Smallest factor ``K >= 0`` on the controller output at which the closed loop becomes
    unstable (spectral radius >= 1), by bisection: the gain margin as a number that does not
    depend on finding a phase crossover on a grid.  ``inf`` if stable up to ``k_max``; 0 if
    unstable for every K > 0 (an open-loop unstable plant)."""
    def rho(k):
        c = ct.ss(ctrl.A, ctrl.B, np.asarray(ctrl.C) * k, np.asarray(ctrl.D) * k, ctrl.dt)
        a = np.asarray(close_loop(plant, c).A)
        return float(np.max(np.abs(np.linalg.eigvals(a))))
    lo, hi = 0.0, 1.0
    while rho(hi) < 1.0:
        lo, hi = hi, hi * 2.0
        if hi > k_max:
            return math.inf
    if lo == 0.0:
        lo = 1e-6
        if rho(lo) >= 1.0:
            return 0.0
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if rho(mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def close_loop(plant: ct.StateSpace, ctrl: ct.StateSpace) -> ct.StateSpace:
    """Closed loop of ``y = P [V; n] + d``, ``V = C_eq y``; inputs [d, n], outputs [y, V].

    A plant with two outputs (:func:`~virtual_cavity.analysis.loop_analysis.estimator.
    with_estimate`: the truth and the estimate the controller gets) is closed on its last
    output; ``d`` is then added to that measurement, and the closed loop's output ``y`` is
    the true detuning (output 0)."""
    ap, bp, cp_all = np.asarray(plant.A), np.asarray(plant.B), np.asarray(plant.C)
    cp = cp_all[-1:]                # what the controller reads
    measured = cp_all.shape[0] > 1
    ac, bc, cc, dc = (np.asarray(ctrl.A), np.asarray(ctrl.B), np.asarray(ctrl.C),
                      float(np.asarray(ctrl.D)[0, 0]))
    bv, bn = bp[:, :1], bp[:, 1:]
    nx, nc, nn = ap.shape[0], ac.shape[0], bn.shape[1]
    A = np.zeros((nx + nc, nx + nc))
    A[:nx, :nx] = ap + bv @ (dc * cp)
    A[:nx, nx:] = bv @ cc
    A[nx:, :nx] = bc @ cp
    A[nx:, nx:] = ac
    B = np.zeros((nx + nc, 1 + nn))
    B[:nx, 0] = bv[:, 0] * dc
    B[nx:, 0] = bc[:, 0]
    B[:nx, 1:] = bn
    C = np.zeros((2, nx + nc))
    C[0, :nx] = cp_all[0]
    C[1, :nx] = dc * cp[0]
    C[1, nx:] = cc[0]
    D = np.zeros((2, 1 + nn))
    D[0, 0] = 0.0 if measured else 1.0
    D[1, 0] = dc
    return ct.ss(A, B, C, D, plant.dt, inputs=['d'] + list(plant.input_labels[1:]),
                 outputs=['detuning_hz', 'piezo_v'])

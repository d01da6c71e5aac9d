"""Frequency responses of discrete state-space systems, crossings and margins on a grid."""
from __future__ import annotations

import math

import control as ct
import numpy as np


def ss_response(sys: ct.StateSpace, f_hz: np.ndarray, inp: int = 0, out: int = 0) -> np.ndarray:
    """Frequency response of one channel of a discrete state-space system at ``f_hz`` [Hz].

    ``C (zI - A)^-1 B + D`` at ``z = exp(j 2 pi f dt)``, solved through the eigen-decomposition
    of ``A`` (one ``O(n^3)`` step, then ``O(n)`` per frequency); falls back to a direct solve
    per frequency when ``A`` is defective.
    """
    f = np.atleast_1d(np.asarray(f_hz, float))
    a = np.asarray(sys.A, float)
    b = np.asarray(sys.B, float)[:, inp]
    c = np.asarray(sys.C, float)[out, :]
    d = float(np.asarray(sys.D, float)[out, inp])
    z = np.exp(2j * math.pi * f * sys.dt) if sys.dt else 2j * math.pi * f
    if a.shape[0] == 0:
        return np.full(len(f), d, complex)
    lam, v = np.linalg.eig(a)
    if np.linalg.cond(v) < 1e8:
        cv = c @ v
        vb = np.linalg.solve(v, b)
        return np.sum((cv * vb)[None, :] / (z[:, None] - lam[None, :]), axis=1) + d
    # defective A (the delay line is a nilpotent Jordan block): batched direct solves
    n = a.shape[0]
    out = np.empty(len(z), complex)
    eye = np.eye(n)
    chunk = max(1, 4_000_000 // (n * n))
    for i in range(0, len(z), chunk):
        zz = z[i:i + chunk]
        m = zz[:, None, None] * eye[None] - a[None]
        x = np.linalg.solve(m, np.broadcast_to(b.astype(complex), (len(zz), n))[..., None])
        out[i:i + chunk] = x[..., 0] @ c + d
    return out


def crossings_hz(f_hz: np.ndarray, mag: np.ndarray, level: float = 1.0,
                 direction: str = 'down') -> list[float]:
    """Frequencies where ``mag`` crosses ``level`` ('down': from above, 'up': from below),
    linearly interpolated in log-magnitude."""
    lm = np.log(np.maximum(mag, 1e-300)) - math.log(level)
    out = []
    for i in range(len(f_hz) - 1):
        a, b = lm[i], lm[i + 1]
        if (direction == 'down' and a >= 0 > b) or (direction == 'up' and a < 0 <= b):
            out.append(float(f_hz[i] + (f_hz[i + 1] - f_hz[i]) * a / (a - b)))
    return out


def first_rise_above_hz(f_hz: np.ndarray, mag: np.ndarray, level: float) -> float:
    """First frequency where ``mag`` rises to ``level`` (NaN if never)."""
    c = crossings_hz(f_hz, mag, level, 'up')
    return c[0] if c else math.nan


def default_grid(f_min: float = 1.0, f_max: float = 5000.0, n: int = 6000) -> np.ndarray:
    """Log-spaced frequency grid [Hz] fine enough for the modal resonances (0.14 % steps)."""
    return np.logspace(math.log10(f_min), math.log10(f_max), n)


def margins_from_response(f_hz: np.ndarray, l_resp: np.ndarray) -> dict[str, float]:
    """Minimum gain/phase/stability margins of a loop gain given on a grid (python-control)."""
    w = 2 * math.pi * np.asarray(f_hz, float)
    gm, pm, sm, wpc, wgc, wms = ct.stability_margins(ct.frd(np.asarray(l_resp), w),
                                                     returnall=False)
    return {'gain_margin': float(gm), 'gain_margin_db': float(20 * math.log10(gm))
            if gm and math.isfinite(gm) and gm > 0 else math.inf,
            'phase_margin_deg': float(pm), 'stability_margin': float(sm),
            'phase_crossover_hz': float(wpc) / (2 * math.pi),
            'gain_crossover_hz': float(wgc) / (2 * math.pi),
            'max_sensitivity_db': float(-20 * math.log10(sm)) if sm > 0 else math.inf,
            'max_sensitivity_hz': float(wms) / (2 * math.pi)}

"""The tuner loop's plant: the piezo path (piezo voltage and microphonics noise -> detuning)
sampled exactly as the simulator samples it (ZOH, the fractional delay split in two input
matrices), and its fast frequency response."""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import control as ct
import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from virtual_cavity.analysis.loop_analysis.estimator import with_estimate
from virtual_cavity.analysis.loop_analysis.frequency import ss_response
from virtual_cavity.model.measurement import estimator_response
from virtual_cavity.model.mechanics import DelaySplit, Mechanics, mode_matrices, zoh
from virtual_cavity.model.params import MechanicsParams, PiezoParams, PlantParams

# --------------------------------------------------------------------------------------------
# the tuner loop's plant: piezo voltage (+ microphonics noise) -> detuning


def piezo_path(p: PlantParams, delay_s: float | None = None, modes: bool = True,
               noise: bool = True, measured: bool = False) -> ct.StateSpace:
    """Discrete state space (``dt = Ts``) of the piezo path, as sampled by the simulator.

    Inputs ``[piezo_v, noise_0, ...]`` (the piezo command of step k and, with ``noise``, one unit
    normal per microphonics mode, scaled as in :class:`~virtual_cavity.model.mechanics.Mechanics`);
    output the detuning [Hz] at ``t_k`` (no feedthrough: the command of step k acts over
    ``[t_k, t_k+1)``).  ``delay_s`` overrides ``p.piezo.delay_s``; ``modes=False`` keeps only
    the quasi-static path (the relative-order-one design model).  The optional actuator lag is
    the discrete first-order filter of :class:`virtual_cavity.model.piezo.PiezoActuator`.
    ``measured``: a second output, the LLRF's detuning estimate of ``p.measurement``
    (:func:`~virtual_cavity.analysis.loop_analysis.estimator.with_estimate`; none for an
    ideal front end).
    """
    ts = p.ts_s
    pz = p.piezo if delay_s is None else dataclasses.replace(p.piezo, delay_s=float(delay_s))
    m = p.mechanics
    phi, g_a, g_b, c_row, d = _discrete_core(_key(m), _key(pz), ts, modes)
    nx = phi.shape[0]
    core = _PathCore(phi, g_a, g_b, c_row, d,
                     math.exp(-ts / pz.lag_s) if pz.lag_s > 0 else 0.0, ts)
    g_a, g_b = g_a[:, None], g_b[:, None]
    c_x = c_row[None, :]

    # optional discrete lag (state: last lag output), then the delay line z_1..z_{d+1}
    has_lag = pz.lag_s > 0
    alpha = math.exp(-ts / pz.lag_s) if has_lag else 0.0
    nl = 1 if has_lag else 0
    nd = d + 1
    N = nx + nl + nd
    A = np.zeros((N, N))
    Bv = np.zeros((N, 1))
    A[:nx, :nx] = phi
    il = nx                       # lag state index
    iz = nx + nl                  # z_1 index: z_j[k] = v[k - j]
    # the signal entering the delay line at step k: v_k = alpha * lag_{k-1} + (1 - alpha) u_k
    v_row = np.zeros(N)
    if has_lag:
        v_row[il] = alpha
    v_u = 1.0 - alpha if has_lag else 1.0

    def add_v(rows: slice, gain: np.ndarray):
        A[rows, :] += gain @ v_row[None, :]
        Bv[rows, 0] += gain[:, 0] * v_u

    # x_{k+1} = phi x_k + g_a v_{k-d-1} + g_b v_{k-d}
    A[:nx, iz + d] += g_a[:, 0]
    if d >= 1:
        A[:nx, iz + d - 1] += g_b[:, 0]
    else:
        add_v(slice(0, nx), g_b)
    if has_lag:
        add_v(slice(il, il + 1), np.ones((1, 1)))
    add_v(slice(iz, iz + 1), np.ones((1, 1)))
    for j in range(1, nd):
        A[iz + j, iz + j - 1] = 1.0
    C = np.zeros((1, N))
    C[0, :nx] = c_x[0]

    inputs = ['piezo_v']
    B = Bv
    if noise and modes:
        mic_rms = p.microphonics.rms_hz if p.microphonics.enabled else 0.0
        cols = []
        for k, g, scale in _noise_columns(_key(m), ts, mic_rms):
            col = np.zeros((N, 1))
            col[2 * k:2 * k + 2, 0] = g * scale
            cols.append(col)
            inputs.append(f'noise_mode{k + 1}')
        if cols:
            B = np.hstack([Bv] + cols)
    D = np.zeros((1, B.shape[1]))
    sys = ct.ss(A, B, C, D, ts, inputs=inputs, outputs=['detuning_hz'])
    estimated = measured and not p.measurement.ideal
    if estimated:
        sys = with_estimate(sys, p.measurement)
    if len(_PATH_CORES) >= 256:
        _PATH_CORES.pop(next(iter(_PATH_CORES)))
    _PATH_CORES[id(sys)] = (sys, core, p.measurement if estimated else None)
    return sys


def _key(params) -> tuple:
    """A hashable key of a parameter dataclass (lists -> tuples)."""
    return tuple((f.name, tuple(v) if isinstance(v, list) else v)
                 for f in dataclasses.fields(params) for v in [getattr(params, f.name)])


def _from_key(cls, key: tuple):
    return cls(**{k: list(v) if isinstance(v, tuple) else v for k, v in key})


@functools.lru_cache(maxsize=64)
def _discrete_core(mech_key: tuple, piezo_key: tuple, ts: float, modes: bool):
    """(phi, g_a, g_b, c, d) of the piezo path: exact ZOH with the fractional delay split.

    Block-diagonal: each mode (and the quasi-static path) is discretised on its own."""
    m = _from_key(MechanicsParams, mech_key)
    pz = _from_key(PiezoParams, piezo_key)
    n = len(m.omega_n_rad_s) if modes else 0
    has_qs = pz.static_hz_per_v > 0
    nx = 2 * n + (1 if has_qs else 0)
    split = DelaySplit.of(pz.delay_s, ts)
    fr = split.frac
    phi = np.zeros((nx, nx))
    g_a = np.zeros(nx)
    g_b = np.zeros(nx)
    c = np.zeros(nx)
    blocks = []
    for k in range(n):
        a, b = mode_matrices(m.omega_n_rad_s[k], m.damping_ratio[k])
        blocks.append((slice(2 * k, 2 * k + 2), a, b * m.piezo_hz_per_v[k]))
        c[2 * k] = 1.0
    if has_qs:
        wc = 2 * math.pi * pz.corner_hz
        blocks.append((slice(nx - 1, nx), np.array([[-wc]]), np.array([[wc * pz.static_hz_per_v]])))
        c[nx - 1] = 1.0
    for sl, a, b in blocks:
        ph, _ = zoh(a, b, ts)
        ph_b, gb = zoh(a, b, (1.0 - fr) * ts)
        phi[sl, sl] = ph
        g_b[sl] = gb[:, 0]
        if fr > 0:
            g_a[sl] = (ph_b @ zoh(a, b, fr * ts)[1])[:, 0]
    return phi, g_a, g_b, c, split.whole


@functools.lru_cache(maxsize=64)
def _noise_columns(mech_key: tuple, ts: float, mic_rms: float):
    """(mode index, ZOH input column, force scale) of every microphonics mode, with the scale
    of :class:`~virtual_cavity.model.mechanics.Mechanics` (the simulator's own calibration)."""
    m = _from_key(MechanicsParams, mech_key)
    mech = Mechanics(m, PiezoParams(static_hz_per_v=0.0, delay_s=0.0), ts, mic_rms)
    out = []
    for k in mech.mic_modes:
        a, b = mode_matrices(m.omega_n_rad_s[k], m.damping_ratio[k])
        _, g = zoh(a, b, ts)
        out.append((k, g[:, 0].copy(), float(mech.noise_scale[k])))
    return tuple(out)


@dataclass
class _PathCore:
    """The piezo path before its delay line: ``x+ = phi x + g_a v[k-d-1] + g_b v[k-d]``."""
    phi: np.ndarray
    g_a: np.ndarray
    g_b: np.ndarray
    c: np.ndarray
    d: int
    alpha: float
    ts: float

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        """Exact discrete response piezo command -> detuning at ``f_hz`` (``O(n)`` per point:
        ``phi`` is diagonalisable, the delay line is the factor ``z^-d (g_b + g_a / z)``)."""
        z = np.exp(2j * math.pi * np.asarray(f_hz, float) * self.ts)
        lam, v = np.linalg.eig(self.phi)
        cv = self.c @ v
        va = np.linalg.solve(v, self.g_a)
        vb = np.linalg.solve(v, self.g_b)
        inner = np.sum(cv[None, :] * (vb[None, :] + va[None, :] / z[:, None])
                       / (z[:, None] - lam[None, :]), axis=1)
        out = inner * z ** (-self.d)
        if self.alpha:
            out *= (1.0 - self.alpha) / (1.0 - self.alpha / z)
        return out


#: fast responses of the systems piezo_path built (keyed by id, the system kept alive with it)
_PATH_CORES: dict[int, tuple] = {}


def system_response(sys: ct.StateSpace, f_hz, inp: int = 0, out: int = 0) -> np.ndarray:
    """Frequency response of ``sys``; the exact fast form for a :func:`piezo_path` system
    (with its estimate, output 1, when built with ``measurement``)."""
    hit = _PATH_CORES.get(id(sys))
    if hit is not None and hit[0] is sys and inp == 0 and out in (0, 1):
        f = np.atleast_1d(np.asarray(f_hz, float))
        r = hit[1].response(f)
        if out == 0:
            return r
        if hit[2] is not None:
            return r * estimator_response(hit[2], hit[1].ts, f)
    return ss_response(sys, f_hz, inp, out)


def open_loop_rms_hz(p: PlantParams) -> float:
    """Stationary RMS of the open-loop random detuning (should be microphonics.rms_hz)."""
    plant = piezo_path(p, noise=True)
    b = np.asarray(plant.B)[:, 1:]
    if b.size == 0:
        return 0.0
    a = np.asarray(plant.A)
    pinf = solve_discrete_lyapunov(a, b @ b.T)
    c = np.asarray(plant.C)[0]
    return float(math.sqrt(c @ pinf @ c))

"""Linearised control loops of the virtual cavity (python-control), exact in discrete time.

Tuner loop
----------
The plant of the tuner loop is the piezo path of :mod:`virtual_cavity.model.mechanics` (20 modes plus
the quasi-static path ``k / (1 + s / w_c)``) with the actuator's transport delay ``D``, sampled
exactly as the simulator does: zero-order hold over ``Ts`` and the fractional delay
``D = (d + f) Ts`` split into two input matrices (modified z-transform; :func:`piezo_path`).
So ``P(z)`` here *is* the simulator's piezo path (no Pade approximation), and the microphonics
noise enters through the same input matrices and scales (``Mechanics.noise_scale``).  The
feedback law ``C(z)`` (:func:`feedback_law`) is built from the controller objects themselves:
the PI of the paper's Eq. 1, the tuner ADRC's exact-ZOH ESO in its current-measurement form
with the applied voltage as ESO input, and the adaptive feedforward as its exact LTI equivalent
(:func:`aff_equivalent`, the filtered-x LMS with a fixed reference is a resonator at the line).

With ``V = C_eq(z) y`` (the sign of the negative feedback is inside ``C_eq``) the loop gain is
``L = -C_eq P``, the sensitivity ``S = 1 / (1 + L)`` maps an additive detuning disturbance
(microphonics, the 80 Hz line, an injected test signal) to the closed-loop detuning.

Definitions used in the reproduction report (``vcav paper``):

- *crossover* ``f_c``: where ``|L|`` crosses 1 from above (every crossing is returned; the
  modal resonances and anti-resonances of the piezo path give several);
- *-3 dB frequency* ``f_S``: the first frequency where ``|S|`` rises to ``1/sqrt(2)``;
- *design (relative-order-one) bandwidth*: the crossover of the loop with the quasi-static
  piezo path and the delay only (the 20 modes removed): the paper's tuner design model
  ("relative order one").  This is the figure calibrated to the paper's 350 Hz
  (:mod:`virtual_cavity.analysis.calibrate`).

Neglected in the linear model: the Lorentz-force feedback (the RF loop holds |V| within 1e-4,
so ``E^2`` varies by < 2e-4 of 600 Hz), the piezo voltage limits, the AFF amplitude clamp.

RF loop
-------
On resonance the baseband cavity decouples into two equal channels ``P(s) = B0 / (s + w_half)``
(ZOH-sampled exactly); :func:`rf_loop` gives the PI and ADRC loop gains, margins and
closed-loop poles (with their equivalent continuous damping).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import control as ct
import numpy as np
from scipy.linalg import solve_discrete_lyapunov

import llrf_controller
import tuner_controller
from tuner_controller.adrc import TunerAdrc
from tuner_controller.pi import TunerPi
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.mechanics import DelaySplit, Mechanics, mode_matrices, zoh
from virtual_cavity.model.params import MechanicsParams, PiezoParams, PlantParams, Scenario, TunerParams
from virtual_cavity.model.plant import b0_per_s as plant_b0
from virtual_cavity.sim.engine import tuner_plant_info

__all__ = ['piezo_path', 'held_rate', 'delayed_command', 'feedback_law', 'aff_equivalent', 'TunerLoop',
           'tuner_loop', 'critical_delay_s', 'latency_margins',
           'RfLoop', 'rf_loop', 'crossings_hz', 'first_rise_above_hz', 'design_crossover_hz',
           'ss_response']


# --------------------------------------------------------------------------------------------
# helpers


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


# --------------------------------------------------------------------------------------------
# the tuner loop's plant: piezo voltage (+ microphonics noise) -> detuning


def piezo_path(p: PlantParams, delay_s: float | None = None, modes: bool = True,
               noise: bool = True) -> ct.StateSpace:
    """Discrete state space (``dt = Ts``) of the piezo path, as sampled by the simulator.

    Inputs ``[piezo_v, noise_0, ...]`` (the piezo command of step k and, with ``noise``, one unit
    normal per microphonics mode, scaled as in :class:`~virtual_cavity.model.mechanics.Mechanics`);
    output the detuning [Hz] at ``t_k`` (no feedthrough: the command of step k acts over
    ``[t_k, t_k+1)``).  ``delay_s`` overrides ``p.piezo.delay_s``; ``modes=False`` keeps only
    the quasi-static path (the relative-order-one design model).  The optional actuator lag is
    the discrete first-order filter of :class:`virtual_cavity.model.piezo.PiezoActuator`.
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
    if len(_PATH_CORES) >= 256:
        _PATH_CORES.pop(next(iter(_PATH_CORES)))
    _PATH_CORES[id(sys)] = (sys, core)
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
    """Frequency response of ``sys``; the exact fast form for a :func:`piezo_path` system."""
    hit = _PATH_CORES.get(id(sys))
    if hit is not None and hit[0] is sys and inp == 0 and out == 0:
        return hit[1].response(np.atleast_1d(np.asarray(f_hz, float)))
    return ss_response(sys, f_hz, inp, out)


# --------------------------------------------------------------------------------------------
# the tuner's feedback law: detuning -> piezo voltage


def aff_equivalent(mu: float, phase_rad: float, w0_rad_s: float, ts_s: float) -> ct.StateSpace:
    """The filtered-x LMS of :class:`tuner_controller.aff.AdaptiveFeedforward` as an LTI filter.

    With ``W = A2 - j A1`` the update is ``W_n = W_{n-1} - mu e_n exp(-j(theta_n + phi))`` and
    the output ``v_n = Re{W_n exp(j theta_n)}``, ``theta_n = w0 n Ts``.  Hence exactly
    (no amplitude clamp)::

        F(z) = -mu (cos(phi) - cos(phi + w0 Ts) z^-1) / (1 - 2 cos(w0 Ts) z^-1 + z^-2)

    from the detuning ``e`` to the voltage ``v`` (a resonator at the line: infinite loop gain
    there, i.e. a notch of the sensitivity).
    """
    wt = w0_rad_s * ts_s
    num = [-mu * math.cos(phase_rad), mu * math.cos(phase_rad + wt), 0.0]
    den = [1.0, -2.0 * math.cos(wt), 1.0]
    return ct.ss(ct.tf(num, den, ts_s))


def _controller_objects(tuner: TunerParams, p: PlantParams):
    div = tuner.rate_divider
    return tuner_controller.make_controller(tuner, p.ts_s * div, tuner_plant_info(p, div))


def feedback_law(tuner: TunerParams, p: PlantParams) -> ct.StateSpace:
    """Discrete state space of the whole tuner controller, detuning [Hz] -> piezo voltage [V].

    Built from the objects ``tuner_controller.make_controller`` returns (same gains, same ESO
    matrices, same AFF path estimate), without the output limits.
    """

    ctrl = _controller_objects(tuner, p)
    ts = ctrl.ts_s
    fb = ctrl.feedback
    # feedback part with inputs [y_k, u_k (applied voltage)]: s_{k+1} = A s + By y + Bu u,
    # V_fb = Cf s + Dy y
    if isinstance(fb, TunerPi):
        Af = np.array([[1.0]])
        By = np.array([[-fb.pi.kits]])
        Bu = np.zeros((1, 1))
        Cf = np.array([[1.0]])
        Dy = -fb.pi.kp
    elif isinstance(fb, TunerAdrc):
        k = np.array([[fb.kc_rad_s / fb.b0_hz_per_s_v, 1.0 / fb.b0_hz_per_s_v]])
        ad, bd = fb.a_d, fb.b_d          # b_d columns: [V, detuning]
        Af = np.zeros((3, 3))
        Af[:2, :2] = ad
        Af[:2, 2] = bd[:, 0]
        By = np.zeros((3, 1))
        By[:2, 0] = bd[:, 1]
        Bu = np.zeros((3, 1))
        Bu[2, 0] = 1.0
        Cf = -k @ Af[:2, :]
        Dy = float(-(k @ bd[:, 1:2])[0, 0])
    elif hasattr(fb, 'lti'):         # the delay-aware laws (delayed ADRC, Smith predictor)
        Af, By, Bu, Cf, Dy = fb.lti()
    else:  # open loop
        Af = np.zeros((0, 0))
        By = np.zeros((0, 1))
        Bu = np.zeros((0, 1))
        Cf = np.zeros((1, 0))
        Dy = 0.0
    ff = ctrl.feedforward
    if ff is not None and hasattr(ff, 'lti'):
        # a feedforward that also sees the applied voltage (the Kalman canceller): one more
        # part of the law, V = Cf s + Ck q + (Dy + Dk) y
        Ak, Byk, Buk, Ck, Dk = ff.lti()
        ns, nk = Af.shape[0], Ak.shape[0]
        A2 = np.zeros((ns + nk, ns + nk))
        A2[:ns, :ns], A2[ns:, ns:] = Af, Ak
        Af, By, Bu = A2, np.vstack([By, Byk]), np.vstack([Bu, Buk])
        Cf, Dy = np.hstack([Cf, Ck]), Dy + Dk
        ff = None
    if ff is not None:
        mu = ff.gain * 2 * math.pi * ff.line_hz * ff.ts_s / ff.path_gain_hz_per_v
        f_ss = aff_equivalent(mu, ff.path_phase_rad, 2 * math.pi * ff.line_hz, ff.ts_s)
        Aw, Bw, Cw, Dw = (np.asarray(f_ss.A), np.asarray(f_ss.B), np.asarray(f_ss.C),
                          float(np.asarray(f_ss.D)[0, 0]))
    else:
        Aw, Bw, Cw, Dw = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 0.0
    ns, nw = Af.shape[0], Aw.shape[0]
    # u = Cf s + Cw w + (Dy + Dw) y
    A = np.zeros((ns + nw, ns + nw))
    A[:ns, :ns] = Af + Bu @ Cf
    A[:ns, ns:] = Bu @ Cw
    A[ns:, ns:] = Aw
    B = np.vstack([By + Bu * (Dy + Dw), Bw])
    C = np.hstack([Cf, Cw])
    D = np.array([[Dy + Dw]])
    return ct.ss(A, B, C, D, ts, inputs=['detuning_hz'], outputs=['piezo_v'])


# --------------------------------------------------------------------------------------------
# the closed tuner loop


@dataclass
class TunerLoop:
    """Plant ``P`` (piezo + noise -> detuning), controller ``C_eq`` and the closed loop.

    ``closed`` has inputs ``[d, noise...]`` (``d`` an additive detuning disturbance [Hz]) and
    outputs ``[detuning_hz, piezo_v]``.
    """
    plant: ct.StateSpace
    controller: ct.StateSpace
    closed: ct.StateSpace
    delay_s: float
    label: str = ''

    # ---- frequency domain ----------------------------------------------------------------
    def loop_gain(self, f_hz) -> np.ndarray:
        """``L = -C_eq P`` at ``f_hz`` [Hz] (loop broken at the detuning measurement)."""
        return -ss_response(self.controller, f_hz) * system_response(self.plant, f_hz)

    def sensitivity(self, f_hz) -> np.ndarray:
        """``S = 1 / (1 + L)``: additive detuning disturbance -> closed-loop detuning."""
        return 1.0 / (1.0 + self.loop_gain(f_hz))

    # ---- stability -----------------------------------------------------------------------
    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of the closed loop (< 1: stable)."""
        a = np.asarray(self.closed.A)
        return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def margins(self, f_hz: np.ndarray | None = None) -> dict[str, float]:
        """Gain/phase/stability margins from the exact frequency response (python-control);
        the default grid ends below the Nyquist frequency of the loop's sampling."""
        f = self.grid() if f_hz is None else np.asarray(f_hz, float)
        m = margins_from_response(f, self.loop_gain(f))
        kc = critical_gain_factor(self.plant, self.controller)
        m['critical_gain_factor'] = kc
        m['gain_margin_db_scan'] = float(20 * math.log10(kc)) if 0 < kc < math.inf else kc
        return m

    def grid(self) -> np.ndarray:
        """The default frequency grid [Hz]: 1 Hz to 5 kHz, or to 0.999 x the Nyquist frequency
        of a tuner sampled slower than 10 kHz."""
        return default_grid(f_max=min(5000.0, 0.999 * 0.5 / self.closed.dt))

    def bandwidths(self, f_hz: np.ndarray | None = None) -> dict[str, object]:
        """Crossovers of |L| = 1, the -3 dB and 0 dB rise of |S|, the peak of |S|."""
        f = self.grid() if f_hz is None else np.asarray(f_hz, float)
        lg = np.abs(self.loop_gain(f))
        s = np.abs(1.0 / (1.0 + self.loop_gain(f)))
        i = int(np.argmax(s))
        return {'crossovers_hz': crossings_hz(f, lg, 1.0, 'down'),
                's_minus3db_hz': first_rise_above_hz(f, s, 1 / math.sqrt(2)),
                's_0db_hz': first_rise_above_hz(f, s, 1.0),
                's_peak_db': float(20 * math.log10(s[i])), 's_peak_hz': float(f[i])}

    # ---- stationary and finite-window statistics -----------------------------------------
    def _noise_cov(self):
        b = np.asarray(self.closed.B)[:, 1:]
        return b @ b.T

    def _stationary_cov(self):
        """(A, P_inf, c) of the stable closed loop: P_inf = A P_inf A^T + B_n B_n^T; None if
        there is no noise input."""
        a = np.asarray(self.closed.A)
        q = self._noise_cov()
        if q.size == 0:
            return None
        return a, solve_discrete_lyapunov(a, q), np.asarray(self.closed.C)[0]

    def stationary_rms_hz(self) -> float:
        """RMS of the closed-loop random (microphonics) detuning in the stationary state."""
        if not self.stable:
            return math.inf
        cov = self._stationary_cov()
        if cov is None:
            return 0.0
        _, pinf, c = cov
        return float(math.sqrt(max(c @ pinf @ c, 0.0)))

    def window_rms_hz(self, t0_s: float, t1_s: float, points: int = 61) -> float:
        """Expected RMS of the random detuning over ``[t0, t1]`` for a start from rest at t = 0.

        The state covariance from rest is ``P_k = P_inf - A^k P_inf A^kT``; its output variance
        is averaged over ``points`` instants of the window (the ensemble mean of the window's
        mean square).
        """
        if not self.stable:
            return math.inf
        cov = self._stationary_cov()
        if cov is None:
            return 0.0
        a, pinf, c = cov
        ts = self.closed.dt
        ks = np.linspace(t0_s / ts, t1_s / ts, points).round().astype(int)
        ak = np.linalg.matrix_power(a, int(ks[0]))
        step = int(ks[1] - ks[0]) if len(ks) > 1 else 0
        a_step = np.linalg.matrix_power(a, step) if step else np.eye(a.shape[0])
        vals = []
        for _ in ks:
            ca = c @ ak
            vals.append(c @ pinf @ c - ca @ pinf @ ca)
            ak = a_step @ ak
        return float(math.sqrt(max(np.mean(vals), 0.0)))

    def line_amplitude_hz(self, line_hz: float, amplitude_hz: float) -> float:
        """Steady-state amplitude of an additive detuning line after the loop: ``|S| A``."""
        return float(abs(self.sensitivity(np.array([line_hz]))[0]) * amplitude_hz)


def critical_gain_factor(plant: ct.StateSpace, ctrl: ct.StateSpace, k_max: float = 1e4,
                         rel_tol: float = 1e-4) -> float:
    """Smallest factor ``K >= 0`` on the controller output at which the closed loop becomes
    unstable (spectral radius >= 1), by bisection: the gain margin as a number that does not
    depend on finding a phase crossover on a grid.  ``inf`` if stable up to ``k_max``; 0 if
    unstable for every K > 0 (an open-loop unstable plant)."""
    def rho(k):
        c = ct.ss(ctrl.A, ctrl.B, np.asarray(ctrl.C) * k, np.asarray(ctrl.D) * k, ctrl.dt)
        a = np.asarray(_close(plant, c).A)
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


def _close(plant: ct.StateSpace, ctrl: ct.StateSpace) -> ct.StateSpace:
    """Closed loop of ``y = P [V; n] + d``, ``V = C_eq y``; inputs [d, n], outputs [y, V]."""
    ap, bp, cp = np.asarray(plant.A), np.asarray(plant.B), np.asarray(plant.C)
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
    C[0, :nx] = cp[0]
    C[1, :nx] = dc * cp[0]
    C[1, nx:] = cc[0]
    D = np.zeros((2, 1 + nn))
    D[0, 0] = 1.0
    D[1, 0] = dc
    return ct.ss(A, B, C, D, plant.dt, inputs=['d'] + list(plant.input_labels[1:]),
                 outputs=['detuning_hz', 'piezo_v'])


def held_rate(plant: ct.StateSpace, n: int) -> ct.StateSpace:
    """The discrete system ``plant`` (``dt = Ts``) seen by a controller sampled every ``n``
    steps whose command is held for ``n`` steps (``dt = n Ts``).

    Input 0 (the command) is held: ``B_n = sum_{i<n} A^i B_0``, ``A_n = A^n``; the output is
    read every ``n``-th step (``C``, ``D`` unchanged).  The other inputs (unit white noise per
    step) enter as ``n`` independent draws: they are replaced by inputs of the same covariance
    over the held period, ``sum_{i<n} A^i B_w B_w^T A^iT`` (eigen-factored, rank kept), so that
    the closed loop's stationary RMS at the coarse instants is exact.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f'held_rate: n = {n}: must be >= 1')
    if n == 1:
        return plant
    a = np.asarray(plant.A, float)
    b = np.asarray(plant.B, float)
    c, d = np.asarray(plant.C, float), np.asarray(plant.D, float)
    an = np.eye(a.shape[0])
    bu = np.zeros((a.shape[0], 1))
    bw = b[:, 1:]
    q = np.zeros((a.shape[0], a.shape[0]))
    for _ in range(n):
        bu += an @ b[:, :1]
        if bw.size:
            g = an @ bw
            q += g @ g.T
        an = a @ an
    inputs = [plant.input_labels[0]]
    cols = [bu]
    if bw.size:
        lam, v = np.linalg.eigh(0.5 * (q + q.T))
        keep = lam > 1e-12 * max(float(lam.max()), 1e-300)
        cols.append(v[:, keep] * np.sqrt(lam[keep]))
        inputs += [f'noise_{i}' for i in range(int(keep.sum()))]
    bn = np.hstack(cols)
    dn = np.zeros((d.shape[0], bn.shape[1]))
    dn[:, 0] = d[:, 0]
    return ct.ss(an, bn, c, dn, plant.dt * n, inputs=inputs, outputs=list(plant.output_labels))


def delayed_command(plant: ct.StateSpace, q: int) -> ct.StateSpace:
    """``plant`` with its input 0 (the command) delayed by ``q`` whole samples (a delay line of
    ``q`` states ahead of it); the other inputs are unchanged."""
    q = int(q)
    if q <= 0:
        return plant
    a, b = np.asarray(plant.A, float), np.asarray(plant.B, float)
    c, d = np.asarray(plant.C, float), np.asarray(plant.D, float)
    nx, ni = a.shape[0], b.shape[1]
    A = np.zeros((nx + q, nx + q))
    A[:nx, :nx] = a
    A[:nx, nx + q - 1] = b[:, 0]           # the plant sees z_q = u[k - q]
    for j in range(1, q):
        A[nx + j, nx + j - 1] = 1.0
    B = np.zeros((nx + q, ni))
    B[:nx, 1:] = b[:, 1:]
    B[nx, 0] = 1.0                          # z_1 = u[k - 1]
    C = np.hstack([c, np.zeros((c.shape[0], q))])
    C[:, nx + q - 1] = d[:, 0]              # the feedthrough of u[k - q]
    D = d.copy()
    D[:, 0] = 0.0
    return ct.ss(A, B, C, D, plant.dt, inputs=list(plant.input_labels),
                 outputs=list(plant.output_labels))


def tuner_loop(sc: Scenario, delay_s: float | None = None, modes: bool = True,
               plant: ct.StateSpace | None = None) -> TunerLoop:
    """The linearised tuner loop of a scenario (its plant and its tuner controller).

    ``delay_s``: the loop's whole transport delay from the detuning sample to the piezo [s]
    (default the piezo's ``delay_s``; add a measured communication latency to it).  A tuner
    sampled every ``rate_divider`` steps sees the piezo path through :func:`held_rate` (its
    command held over its period), so the loop is exact at the tuner's own rate.  ``plant``
    (from :func:`piezo_path` of the same plant parameters and delay, at the tuner's rate) may
    be passed to avoid rebuilding it when only the controller changes.
    """
    p = sc.plant
    if plant is None:
        div = sc.tuner.rate_divider
        total = p.piezo.delay_s if delay_s is None else float(delay_s)
        # whole tuner periods of the delay as a delay line at the tuner's rate (exact, and far
        # smaller than the same delay at Ts), the rest inside the sampled piezo path
        q = int(math.floor(total / (div * p.ts_s) + 1e-9)) if div > 1 else 0
        plant = delayed_command(held_rate(piezo_path(p, total - q * div * p.ts_s, modes=modes,
                                                     noise=modes), div), q)
    ctrl = feedback_law(sc.tuner, p)
    if not math.isclose(plant.dt, ctrl.dt, rel_tol=1e-12):
        raise ValueError(f'tuner_loop: the plant is sampled every {plant.dt:g} s, the tuner '
                         f'every {ctrl.dt:g} s (rate_divider {sc.tuner.rate_divider}: pass a '
                         f'plant from held_rate)')
    d = p.piezo.delay_s if delay_s is None else float(delay_s)
    return TunerLoop(plant, ctrl, _close(plant, ctrl), d,
                     label=f'scenario {sc.name}' + (f' ({sc.description})' if sc.description else ''))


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


def design_crossover_hz(kp: float, ki: float, ts_s: float, b_hz_per_s_v: float,
                        corner_hz: float, delay_s: float) -> float:
    """Crossover of the relative-order-one design loop: PI (Eq. 1) times ``b / (s + w_c)``.

    The delay does not change ``|L|``; it is there for the phase (kept for symmetry with the
    margins).  ``corner_hz`` = 0 is the pure integrator ``b / s``.
    """
    f = np.logspace(0, 4, 20001)
    w = 2 * math.pi * f
    z = np.exp(1j * w * ts_s)
    c = kp + ki * ts_s / (z - 1.0)
    g = b_hz_per_s_v / (1j * w + 2 * math.pi * corner_hz) * np.exp(-1j * w * delay_s)
    cr = crossings_hz(f, np.abs(c * g), 1.0, 'down')
    return cr[-1] if cr else math.nan


# --------------------------------------------------------------------------------------------
# the RF loop


@dataclass
class RfLoop:
    """One I/Q channel of the RF loop on resonance: ``P(z)`` and the controller ``C_eq(z)``."""
    algorithm: str
    plant: ct.StateSpace
    controller: ct.StateSpace
    b0_per_s: float
    w_half_rad_s: float
    ts_s: float
    extra: dict[str, float] = field(default_factory=dict)

    def loop_gain(self, f_hz) -> np.ndarray:
        return -ss_response(self.controller, f_hz) * ss_response(self.plant, f_hz)

    def closed_poles(self) -> np.ndarray:
        cl = _close(self.plant, self.controller)
        return np.linalg.eigvals(np.asarray(cl.A))

    def summary(self) -> dict[str, float]:
        """Margins (python-control on the exact discrete response), dominant closed-loop pole."""
        f = default_grid(0.1, 0.5 / self.ts_s * 0.999, 8000)
        m = margins_from_response(f, self.loop_gain(f))
        # python-control directly on the (small) discrete LTI as a cross-check
        loop = ct.series(self.plant, -self.controller)
        gm, pm, sm, wpc, wgc, wms = ct.stability_margins(loop)
        m['pc_gain_margin_db'] = float(20 * math.log10(gm)) if gm and math.isfinite(gm) else math.inf
        m['pc_phase_margin_deg'] = float(pm)
        m['pc_gain_crossover_hz'] = float(wgc) / (2 * math.pi)
        z = self.closed_poles()
        z = z[np.abs(z) > 1e-12]
        s = np.log(z.astype(complex)) / self.ts_s
        i = int(np.argmax(np.abs(z)))
        m['spectral_radius'] = float(np.max(np.abs(z)))
        kc = critical_gain_factor(self.plant, self.controller)
        m['critical_gain_factor'] = kc
        m['gain_margin_db_scan'] = float(20 * math.log10(kc)) if 0 < kc < math.inf else kc
        m['dominant_pole_damping'] = float(-s[i].real / abs(s[i]))
        m['dominant_pole_wn_rad_s'] = float(abs(s[i]))
        # the pair that defines the transient: the least damped pole with |s| > 0
        zetas = -s.real / np.abs(s)
        j = int(np.argmin(zetas))
        m['least_damping'] = float(zetas[j])
        m['least_damped_wn_rad_s'] = float(abs(s[j]))
        if m['gain_crossover_hz'] > 0 and math.isfinite(m['phase_margin_deg']):
            m['delay_margin_s'] = float(math.radians(m['phase_margin_deg'])
                                        / (2 * math.pi * m['gain_crossover_hz']))
        m.update(self.extra)
        return m


def rf_loop(sc: Scenario, algorithm: str | None = None) -> RfLoop:
    """The RF loop of a scenario, one channel on resonance (``algorithm`` overrides the
    scenario's)."""

    p = sc.plant
    ts = p.ts_s
    cst = constants(p.electrical)
    b0, wh = cst.b0_per_s, cst.w_half_rad_s
    a_c = np.array([[-wh]])
    b_c = np.array([[b0]])
    phi, gam = zoh(a_c, b_c, ts)
    plant = ct.ss(phi, gam, [[1.0]], [[0.0]], ts)
    llrf = dataclasses.replace(sc.llrf, algorithm=algorithm or sc.llrf.algorithm)
    ctrl_obj = llrf_controller.make_controller(llrf, ts, plant_b0(p))
    extra = {}
    if llrf.algorithm == 'pi':
        kp, kits = ctrl_obj.kp, ctrl_obj.ki * ctrl_obj.ts_s
        ctrl = ct.ss([[1.0]], [[-kits]], [[1.0]], [[-kp]], ts)
        # continuous approximation: s^2 + (w_half + Kp B0) s + Ki B0
        wn = math.sqrt(llrf.ki * b0)
        extra['continuous_wn_rad_s'] = wn
        extra['continuous_damping'] = (wh + llrf.kp * b0) / (2 * wn)
    else:
        # channel I of the MIMO ESO: states (y_hat_I, f_hat_I), inputs (y_I, u_I)
        ad, bd = ctrl_obj.a_d, ctrl_obj.b_d
        idx = [0, 2]
        ad2 = ad[np.ix_(idx, idx)]
        by = bd[idx, 0]
        bu = bd[idx, 2]
        kb = ctrl_obj.b0_per_s
        k = np.array([[ctrl_obj.kp_rad_s[0] / kb, 1.0 / kb]])
        # state s_k = [x_hat_{k-1}; u_{k-1}], u_k = -K (A x + bu u_prev + by y_k)
        Af = np.zeros((3, 3))
        Af[:2, :2] = ad2
        Af[:2, 2] = bu
        Cf = -k @ Af[:2, :]
        Dy = float(-(k @ by[:, None])[0, 0])
        A = Af.copy()
        A[2, :] = Cf[0]
        B = np.zeros((3, 1))
        B[:2, 0] = by
        B[2, 0] = Dy
        ctrl = ct.ss(A, B, Cf, [[Dy]], ts)
        extra['observer_pole_hz'] = llrf.observer_pole_hz
        extra['adrc_kp_rad_s'] = ctrl_obj.kp_rad_s[0]
    return RfLoop(llrf.algorithm, plant, ctrl, b0, wh, ts, extra)

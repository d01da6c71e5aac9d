"""Mechanical model: N second-order modes plus an optional quasi-static piezo path.

Each mode k is a resonator whose output x_k is a detuning contribution in Hz:

    x_k'' + 2 zeta_k w_k x_k' + w_k^2 x_k = w_k^2 * (-KL_k E^2 + KP_k V_p(t) + s_k n_k(t))

with E the accelerating gradient [MV/m], KL_k the Lorentz coupling [Hz/(MV/m)^2], KP_k the
piezo coupling [Hz/V] (so the static response of a mode is -KL_k E^2 + KP_k V), V_p the piezo
voltage after the actuator delay [V] and n_k unit white noise (microphonics, scaled by s_k).
The quasi-static piezo path is q' = w_c (k_qs V_p - q): static gain k_qs [Hz/V], above the
corner w_c it acts as an integrator with gain b = k_qs w_c [Hz/s per V] ("relative order one").

The three sources are kept in three copies of the modal state so that the Lorentz,
microphonics and piezo parts of the detuning are known separately (superposition: the model is
linear).  Discretisation is exact for zero-order-hold inputs; a piezo delay of D = (d + f) Ts
(d whole samples, 0 <= f < 1) is exact too: within a step the delayed voltage is V[k-d-1] for
the first f Ts and V[k-d] for the rest, which gives two input matrices (modified z-transform).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from virtual_cavity.model.discretise import matmul
from virtual_cavity.model.discretise import solve_discrete_lyapunov as dlyap
from virtual_cavity.model.discretise import zoh as zoh_exact
from virtual_cavity.model.params import MechanicsParams, PiezoParams


def zoh(a: np.ndarray, b: np.ndarray, t_s: float):
    """Exact zero-order-hold discretisation over t_s: (Phi, Gamma) = (e^{A t}, int_0^t e^{A s} ds B).

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Continuous state matrix [1/s].
    b : ndarray, shape (n, m)
        Continuous input matrix [state unit / s per input unit].
    t_s : float
        Hold time [s].

    Returns
    -------
    phi, gamma : ndarray
        The discrete state matrix (n, n) and input matrix (n, m).
    """
    n, m = a.shape[0], b.shape[1]
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a * t_s
    blk[:n, n:] = b * t_s
    e = expm(blk)
    return e[:n, :n], e[:n, n:]


def mode_matrices(w: float, zeta: float):
    """Continuous state space of one mode, state [x, x'], unit static gain input.

    Parameters
    ----------
    w : float
        Natural angular frequency [rad/s].
    zeta : float
        Damping ratio [1].

    Returns
    -------
    a, b : ndarray
        The state matrix (2, 2) [1/s] and the input matrix (2, 1) [1/s^2].
    """
    a = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
    b = np.array([[0.0], [w * w]])
    return a, b


@dataclass(frozen=True)
class DelaySplit:
    """A delay of (whole + frac) samples.

    Attributes
    ----------
    whole : int
        Whole samples of the delay.
    frac : float
        The fraction of a sample left, 0 <= frac < 1.
    """
    whole: int
    frac: float

    @staticmethod
    def of(delay_s: float, ts_s: float) -> DelaySplit:
        """The split of a delay.

        Parameters
        ----------
        delay_s : float
            The delay [s].
        ts_s : float
            Sample time [s].

        Returns
        -------
        DelaySplit
            ``delay_s / ts_s`` as whole samples and a fraction (below 1e-9: 0).
        """
        n = delay_s / ts_s
        whole = int(math.floor(n + 1e-9))
        frac = n - whole
        if frac < 1e-9:
            frac = 0.0
        return DelaySplit(whole, frac)


@dataclass(frozen=True)
class ModeTables:
    """Exact per-step matrices of every mode (one decoupled 2x2 block each), state [x, x'].

    ``phi[k]`` (2x2) advances mode k over Ts; ``gam[k]`` is its response to a unit input held
    over the step (ZOH), ``gam_early[k]`` / ``gam_late[k]`` to a unit piezo voltage held over
    the first ``frac`` Ts / the rest of the step (delay ``(d + frac) Ts``, modified z-transform).
    ``noise_scale[k]`` scales the unit normal driving mode k (microphonics), ``var_unit[k]``
    is the stationary variance of x_k for a unit normal per step.  ``q_*``: the quasi-static
    piezo path (a first-order lag), zero when it is disabled.

    Attributes
    ----------
    phi : ndarray, shape (n, 2, 2)
        State transition of each mode over Ts.
    gam : ndarray, shape (n, 2)
        Response of each mode to a unit input held over the step.
    gam_early, gam_late : ndarray, shape (n, 2)
        Response to a unit piezo voltage [V] held over the first ``frac`` Ts / the rest.
    noise_scale : ndarray, shape (n,)
        Scale of the unit normal driving each mode [Hz].
    var_unit : ndarray, shape (n,)
        Stationary variance of x_k for a unit normal per step [Hz^2 per unit force^2].
    has_qs : bool
        The quasi-static piezo path is enabled.
    q_phi : float
        Quasi-static path: its state transition over Ts.
    q_gam_early, q_gam_late : float
        Quasi-static path: its response to a unit voltage over the first ``frac`` Ts / the
        rest [Hz/V].
    """
    phi: np.ndarray
    gam: np.ndarray
    gam_early: np.ndarray
    gam_late: np.ndarray
    noise_scale: np.ndarray
    var_unit: np.ndarray
    has_qs: bool
    q_phi: float
    q_gam_early: float
    q_gam_late: float


def mode_tables(m: MechanicsParams, pz: PiezoParams, ts_s: float,
                micro_rms_hz: float) -> ModeTables:
    """The per-mode discretisation shared by the compiled core and the dense reference.

    Computed without BLAS (:mod:`virtual_cavity.model.discretise`), sums with ``math.fsum``: the
    same constants on every CPU.

    Parameters
    ----------
    m : MechanicsParams
        The modes: natural frequencies [rad/s], damping ratios, couplings, microphonics weights.
    pz : PiezoParams
        The actuator (its delay [s] and quasi-static path [Hz/V, Hz]).
    ts_s : float
        Sample time [s].
    micro_rms_hz : float
        Open-loop RMS of the random microphonics detuning [Hz] the force is scaled to.

    Returns
    -------
    ModeTables
        The per-step matrices of every mode.
    """
    n = len(m.omega_n_rad_s)
    w = np.asarray(m.omega_n_rad_s, float)
    z = np.asarray(m.damping_ratio, float)
    weights = np.asarray(m.microphonics_weight, float)
    f = DelaySplit.of(pz.delay_s, ts_s).frac
    phi = np.zeros((n, 2, 2))
    gam = np.zeros((n, 2))
    gam_a = np.zeros((n, 2))
    gam_b = np.zeros((n, 2))
    var_unit = np.zeros(n)
    for k in range(n):
        a, b = mode_matrices(w[k], z[k])
        ph, g = zoh_exact(a, b, ts_s)
        ph_b, g_b = zoh_exact(a, b, (1.0 - f) * ts_s)
        g_f = zoh_exact(a, b, f * ts_s)[1] if f > 0 else np.zeros((2, 1))
        phi[k] = ph
        gam[k] = g[:, 0]
        gam_b[k] = g_b[:, 0]
        gam_a[k] = matmul(ph_b, g_f)[:, 0]
        var_unit[k] = dlyap(ph, np.outer(g[:, 0], g[:, 0]))[0, 0]
    # microphonics force scale per mode so that the open-loop random detuning has RMS
    # micro_rms_hz: var = sum_k (w_k s)^2 var_unit_k
    tot = math.fsum(weights ** 2 * var_unit)
    scale = micro_rms_hz / math.sqrt(tot) if tot > 0 and micro_rms_hz > 0 else 0.0
    has_qs = pz.static_hz_per_v > 0
    q_phi = q_early = q_late = 0.0
    if has_qs:
        w_c = 2 * math.pi * pz.corner_hz
        aq, bq = np.array([[-w_c]]), np.array([[w_c * pz.static_hz_per_v]])
        phq, _ = zoh_exact(aq, bq, ts_s)
        phq_b, gq_b = zoh_exact(aq, bq, (1.0 - f) * ts_s)
        gq_f = zoh_exact(aq, bq, f * ts_s)[1] if f > 0 else np.zeros((1, 1))
        q_phi = float(phq[0, 0])
        q_early = float(phq_b[0, 0] * gq_f[0, 0])
        q_late = float(gq_b[0, 0])
    return ModeTables(phi, gam, gam_a, gam_b, weights * scale, var_unit, has_qs,
                      q_phi, q_early, q_late)


class Mechanics:
    """Modal mechanics with Lorentz, microphonics and piezo inputs; exact per-step update.

    ``step(e2, v_early, v_late, noise_row)`` advances one sample: ``e2`` = E^2 [(MV/m)^2] held
    over the step, ``v_early`` / ``v_late`` = piezo voltage over the first ``frac`` / the rest of
    the step (equal when the delay is whole), ``noise_row`` = this step's precomputed microphonics
    input (from :meth:`noise_input`).  :meth:`parts` gives (lorentz, microphonics, piezo) Hz.

    Parameters
    ----------
    m : MechanicsParams
        The modes.
    pz : PiezoParams
        The piezo actuator (delay [s], quasi-static path).
    ts_s : float
        Sample time [s].
    micro_rms_hz : float
        Open-loop RMS of the random microphonics detuning [Hz].
    """

    def __init__(self, m: MechanicsParams, pz: PiezoParams, ts_s: float, micro_rms_hz: float):
        self.ts_s = ts_s
        self.n = n = len(m.omega_n_rad_s)
        self.kl = np.asarray(m.lorentz_hz_per_mv_m2, float)
        self.kp = np.asarray(m.piezo_hz_per_v, float)
        self.split = DelaySplit.of(pz.delay_s, ts_s)
        has_qs = pz.static_hz_per_v > 0
        self.k_qs = pz.static_hz_per_v
        self.w_c = 2 * math.pi * pz.corner_hz if has_qs else 0.0

        tab = mode_tables(m, pz, ts_s, micro_rms_hz)
        self.tables = tab
        phi = np.zeros((2 * n, 2 * n))
        gam = tab.gam.reshape(2 * n, 1)
        gam_a = tab.gam_early.reshape(2 * n, 1)
        gam_b = tab.gam_late.reshape(2 * n, 1)
        for k in range(n):
            phi[2 * k:2 * k + 2, 2 * k:2 * k + 2] = tab.phi[k]
        self._phi_mode, self._gam_mode = phi, gam
        self.noise_scale = tab.noise_scale
        self.var_unit = tab.var_unit

        # Big state S: [S_L (2n), S_M (2 n_m: only modes with microphonics), S_P (2n), q (0/1)]
        mic_modes = [k for k in range(n) if self.noise_scale[k] > 0]
        self.mic_modes = mic_modes
        nm = len(mic_modes)
        off_m, off_p = 2 * n, 2 * n + 2 * nm
        off_q = off_p + 2 * n
        N = off_q + (1 if has_qs else 0)
        self.size = N
        A = np.zeros((N, N))
        A[0:2 * n, 0:2 * n] = phi
        A[off_p:off_p + 2 * n, off_p:off_p + 2 * n] = phi
        for j, k in enumerate(mic_modes):
            A[off_m + 2 * j:off_m + 2 * j + 2, off_m + 2 * j:off_m + 2 * j + 2] = \
                phi[2 * k:2 * k + 2, 2 * k:2 * k + 2]
        G = np.zeros((N, 3))  # inputs: e2, v_early, v_late
        x_rows = np.arange(0, 2 * n, 2)
        G[0:2 * n, 0] = gam[:, 0] * np.repeat(-self.kl, 2)
        G[off_p:off_p + 2 * n, 1] = gam_a[:, 0] * np.repeat(self.kp, 2)
        G[off_p:off_p + 2 * n, 2] = gam_b[:, 0] * np.repeat(self.kp, 2)
        if has_qs:
            A[off_q, off_q] = tab.q_phi
            G[off_q, 1] = tab.q_gam_early
            G[off_q, 2] = tab.q_gam_late
        C = np.zeros((3, N))
        C[0, x_rows] = 1.0
        C[1, off_m + np.arange(0, 2 * nm, 2)] = 1.0
        C[2, off_p + x_rows] = 1.0
        if has_qs:
            C[2, off_q] = 1.0
        self.A, self.G, self.C = A, G, C
        # Augmented one-matrix update: [S'; parts'] = M @ [S; e2; v_early; v_late] (+ noise)
        M = np.zeros((N + 3, N + 3))
        M[:N, :N] = A
        M[:N, N:] = G
        M[N:, :N] = C @ A
        M[N:, N:] = C @ G
        self.M = M
        # noise input: unit normal per microphonics mode -> increment of [S; parts]
        Gn = np.zeros((nm, N + 3))
        for j, k in enumerate(mic_modes):
            Gn[j, off_m + 2 * j:off_m + 2 * j + 2] = gam[2 * k:2 * k + 2, 0] * self.noise_scale[k]
        Gn[:, N:] = Gn[:, :N] @ C.T
        self.Gn = Gn
        self.n_noise = nm
        self.reset()

    def reset(self) -> None:
        """All modes at rest (zero detuning)."""
        self._x = np.zeros(self.size + 3)
        self._y = np.zeros(self.size + 3)
        self._parts = (0.0, 0.0, 0.0)

    @property
    def s(self) -> np.ndarray:
        """The mechanical state S (copy)."""
        return self._x[:self.size].copy()

    def noise_input(self, normals: np.ndarray) -> np.ndarray:
        """Map a block of unit normals (steps x n_noise) to increments of [S; parts].

        Parameters
        ----------
        normals : ndarray, shape (steps, n_noise)
            Unit normals, one row per step.

        Returns
        -------
        ndarray, shape (steps, size + 3)
            The increments, one row per step (``noise_row`` of :meth:`step`).
        """
        return normals @ self.Gn

    def step(self, e2: float, v_early: float, v_late: float, noise_row=None) -> None:
        """Advance one sample with the inputs held over the step.

        Parameters
        ----------
        e2 : float
            Squared gradient E^2 [(MV/m)^2].
        v_early, v_late : float
            Delayed piezo voltage over the first ``frac`` Ts / the rest of the step [V].
        noise_row : ndarray, optional
            This step's microphonics increment (a row of :meth:`noise_input`).
        """
        x, y, n = self._x, self._y, self.size
        x[n] = e2
        x[n + 1] = v_early
        x[n + 2] = v_late
        np.dot(self.M, x, out=y)
        if noise_row is not None:
            np.add(y, noise_row, out=y)
        self._parts = tuple(y[n:].tolist())
        self._x, self._y = y, x

    def parts(self):
        """The detuning parts of the current state.

        Returns
        -------
        tuple of float
            (lorentz_hz, microphonics_hz, piezo_hz) [Hz].
        """
        return self._parts

    # ---- analysis helpers (not on the hot path) ----------------------------------------

    def static_lorentz_hz(self, gradient_mv_m: float) -> float:
        """Static Lorentz detuning at a gradient: -sum(KL) E^2.

        Parameters
        ----------
        gradient_mv_m : float
            Accelerating gradient E [MV/m].

        Returns
        -------
        float
            The static Lorentz detuning [Hz].
        """
        return -float(np.sum(self.kl)) * gradient_mv_m ** 2


def piezo_frequency_response(m: MechanicsParams, pz: PiezoParams, f_hz) -> np.ndarray:
    """Continuous frequency response piezo voltage -> detuning [Hz/V], delay and lag included.

    Parameters
    ----------
    m : MechanicsParams
        The modes.
    pz : PiezoParams
        The actuator (delay [s], lag [s], quasi-static path).
    f_hz : float or array_like
        Frequencies [Hz].

    Returns
    -------
    ndarray of complex
        The response at ``f_hz`` [Hz/V].
    """
    f = np.atleast_1d(np.asarray(f_hz, float))
    s = 2j * math.pi * f
    h = np.zeros_like(s)
    for w, z, kp in zip(m.omega_n_rad_s, m.damping_ratio, m.piezo_hz_per_v):
        h += kp * w * w / (s * s + 2 * z * w * s + w * w)
    if pz.static_hz_per_v > 0:
        wc = 2 * math.pi * pz.corner_hz
        h += pz.static_hz_per_v * wc / (s + wc)
    if pz.lag_s > 0:
        h /= (1 + s * pz.lag_s)
    return h * np.exp(-s * pz.delay_s)


def piezo_hf_gain_hz_per_s_v(pz: PiezoParams) -> float:
    """High-frequency gain b of the quasi-static path: d(detuning)/dt per volt [Hz/s/V].

    Parameters
    ----------
    pz : PiezoParams
        The actuator (static gain [Hz/V], corner [Hz]).

    Returns
    -------
    float
        b = k_qs 2 pi f_c [Hz/s/V].
    """
    return pz.static_hz_per_v * 2 * math.pi * pz.corner_hz

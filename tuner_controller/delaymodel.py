"""The delay and the plant model that the delay-aware tuner controllers assume.

The piezo's transport delay ``D`` [s] is, at the tuner period ``Ts``, ``D = (d + f) Ts`` with
``d`` whole periods and ``0 <= f < 1``: a voltage held over ``[t_j, t_j + Ts)`` acts on the
cavity over ``[t_j + D, t_j + D + Ts)``, so over the period ``[t_k, t_k + Ts)`` the delayed
input is ``V[k-d-1]`` for the first ``f Ts`` and ``V[k-d]`` for the rest (the modified
z-transform, as the plant: docs/model.md, "Piezo actuator").  Every discretisation below splits
the period that way, so it is exact for the whole and the fractional part of the delay.

The plant model of the Smith predictor and of the Kalman canceller is the quasi-static piezo
path ``G_m(s) = k w_c / (s + w_c) e^{-s D}`` (``k`` [Hz/V], ``w_c = 2 pi corner_hz``), the
relative-order-one design model of the paper; the 20 modes are not in it.
"""
from __future__ import annotations

import math

import numpy as np

from virtual_cavity.control.eso import zoh
from virtual_cavity.model.mechanics import DelaySplit

from . import kernels as kn

__all__ = ['DelaySplit', 'split_delay', 'FirstOrderModel', 'split_input_matrices',
           'history_shift', 'delayed_model_rows', 'push_applied', 'move_model_history',
           'reset_model_history']


def split_delay(delay_s: float, ts_s: float) -> DelaySplit:
    """Split ``delay_s`` [s] into whole tuner periods and a fraction; ``ValueError`` when the
    history of :mod:`tuner_controller.kernels` (``NBUF`` periods) cannot hold it.

    Parameters
    ----------
    delay_s : float
        The assumed delay [s], >= 0.
    ts_s : float
        Tuner period [s].

    Returns
    -------
    DelaySplit
        Whole periods and the fraction.
    """
    if not delay_s >= 0.0:
        raise ValueError(f'assumed delay must be >= 0 s, got {delay_s}')
    split = DelaySplit.of(delay_s, ts_s)
    if split.whole + 2 >= kn.NBUF:
        raise ValueError(f'assumed delay {delay_s} s is {delay_s / ts_s:.1f} tuner periods; at most '
                         f'{kn.NBUF - 3} are supported')
    return split


def split_input_matrices(a_c: np.ndarray, b_c: np.ndarray, ts_s: float, frac: float):
    """``(A_d, B_early, B_late)`` of ``dx/dt = A x + B u(t - D)`` over one period ``ts_s``.

    ``x_{k+1} = A_d x_k + B_early V[k-d-1] + B_late V[k-d]``: ``B_late = Gamma((1 - f) Ts)``,
    ``B_early = e^{A (1 - f) Ts} Gamma(f Ts)`` (``Gamma(t) = int_0^t e^{A s} ds B``).

    Parameters
    ----------
    a_c : ndarray, shape (n, n)
        Continuous state matrix [1/s].
    b_c : ndarray, shape (n, m)
        Continuous input matrix.
    ts_s : float
        Period [s].
    frac : float
        Fractional part f of the delay in periods, 0 <= f < 1.

    Returns
    -------
    a_d, b_early, b_late : ndarray
        The discrete state matrix and the two input matrices.
    """
    a_d, _ = zoh(a_c, b_c, ts_s)
    late_t = (1.0 - frac) * ts_s
    phi_l, b_late = zoh(a_c, b_c, late_t)
    if frac > 0.0:
        _, g_e = zoh(a_c, b_c, frac * ts_s)
        b_early = np.array([[sum(phi_l[i, j] * g_e[j, c] for j in range(phi_l.shape[1]))
                             for c in range(g_e.shape[1])] for i in range(phi_l.shape[0])])
    else:
        b_early = np.zeros_like(b_late)
    return a_d, b_early, b_late


class FirstOrderModel:
    """``k w_c / (s + w_c)``, with and without the delay ``D``, exact at the tuner period.

    ``m_u[k+1] = a m_u[k] + b V[k]`` (undelayed), ``m_d[k+1] = a m_d[k] + g_a V[k-d-1] +
    g_b V[k-d]`` (delayed): ``a = exp(-w_c Ts)``, ``b = k (1 - a)``,
    ``g_b = k (1 - exp(-w_c (1 - f) Ts))``, ``g_a = k (1 - exp(-w_c f Ts)) exp(-w_c (1 - f) Ts)``.

    Parameters
    ----------
    static_hz_per_v : float
        Static gain ``k`` [Hz/V], > 0.
    corner_hz : float
        Corner ``w_c / (2 pi)`` [Hz], > 0.
    delay_s : float
        Assumed delay ``D`` [s].
    ts_s : float
        Tuner period [s].
    """

    def __init__(self, static_hz_per_v: float, corner_hz: float, delay_s: float,
                 ts_s: float) -> None:
        if not static_hz_per_v > 0.0 or not corner_hz > 0.0:
            raise ValueError('the plant model needs a quasi-static piezo path: static gain '
                             f'{static_hz_per_v} Hz/V and corner {corner_hz} Hz must be > 0')
        self.k = float(static_hz_per_v)
        self.wc = 2.0 * math.pi * float(corner_hz)
        self.ts_s = float(ts_s)
        self.split = split_delay(delay_s, ts_s)
        f = self.split.frac
        self.a = math.exp(-self.wc * ts_s)
        self.b = self.k * (1.0 - self.a)
        late = math.exp(-self.wc * (1.0 - f) * ts_s)
        self.g_b = self.k * (1.0 - late)
        self.g_a = self.k * (1.0 - math.exp(-self.wc * f * ts_s)) * late

    def bind(self, prm) -> None:
        """Write the model into ``prm``."""
        prm[kn.DLY] = float(self.split.whole)
        prm[kn.MA] = self.a
        prm[kn.MB] = self.b
        prm[kn.MGA] = self.g_a
        prm[kn.MGB] = self.g_b

    def responses(self, z: complex) -> tuple[complex, complex]:
        """``(P_u(z), P_d(z))``: the undelayed and the delayed model from V to the output."""
        d = self.split.whole
        den = 1.0 - self.a / z
        p_u = self.b / z / den
        p_d = (self.g_a * z ** (-d - 2) + self.g_b * z ** (-d - 1)) / den
        return p_u, p_d


def history_shift(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A shift register of the applied voltage: ``h_{k+1} = S h_k + e_1 u_k``, ``h_j = u[k-j]``
    (``j = 1..n``); for the state-space forms of the analysis.

    Parameters
    ----------
    n : int
        Length of the register [periods].

    Returns
    -------
    s : ndarray, shape (n, n)
        The shift matrix.
    e : ndarray, shape (n, 1)
        The input vector e_1.
    """
    s = np.zeros((n, n))
    for j in range(1, n):
        s[j, j - 1] = 1.0
    e = np.zeros((n, 1))
    e[0, 0] = 1.0
    return s, e


def delayed_model_rows(model: FirstOrderModel, a: np.ndarray, b_u: np.ndarray, row: int) -> None:
    """Write the delayed model output and the history into the state-space form of a law.

    The state ``row`` is ``m_d`` (``m_d[k+1] = a m_d[k] + g_a u[k-d-1] + g_b u[k-d]``), the
    states after it the register of the applied voltage ``h_j = u[k-j]``, ``j = 1 .. n``
    (:func:`history_shift`, ``n`` up to the end of ``a``): the part of the ``lti`` forms of
    the Smith predictor and the Kalman canceller that they share.

    Parameters
    ----------
    model : FirstOrderModel
        The plant model (its pole, delayed input gains and whole delay ``d``).
    a : ndarray, shape (n_s, n_s)
        The state matrix, written in place (rows ``row`` and below, from column ``row``).
    b_u : ndarray, shape (n_s, 1)
        The input vector of the applied voltage ``u_k``, added to in place.
    row : int
        Index of the ``m_d`` state; the register follows it.
    """
    d = model.split.whole
    h0 = row + 1
    a[row, row] = model.a
    a[row, h0 + d] += model.g_a                 # u_{k-d-1} = h_{d+1}
    if d >= 1:
        a[row, h0 + d - 1] += model.g_b         # u_{k-d} = h_d
    else:
        b_u[row, 0] += model.g_b
    shift, e1 = history_shift(a.shape[0] - h0)
    a[h0:, h0:] = shift
    b_u[h0:, :] += e1


def push_applied(st: np.ndarray, v_applied: float) -> None:
    """Append the applied voltage to the history of the state array ``st``
    (:mod:`tuner_controller.kernels`: the ring buffer ``BUF`` and its index ``POS``).

    Parameters
    ----------
    st : ndarray
        The tuner loop's state array, changed in place.
    v_applied : float
        The voltage applied this sample [V].
    """
    pos = int(st[kn.POS]) + 1
    pos = 0 if pos == kn.NBUF else pos
    st[kn.POS] = pos
    st[kn.BUF + pos] = float(v_applied)


def move_model_history(old: np.ndarray, new: np.ndarray) -> None:
    """Copy the model outputs (``M_U``, ``M_D``) and the history (``POS``, ``BUF``) from the
    state array ``old`` into ``new`` (a law bound to other arrays keeps its state).

    Parameters
    ----------
    old, new : ndarray
        The state arrays (:mod:`tuner_controller.kernels`); ``new`` is written.
    """
    new[kn.POS:kn.M_D + 1] = old[kn.POS:kn.M_D + 1]
    new[kn.BUF:] = old[kn.BUF:]


def reset_model_history(st: np.ndarray) -> None:
    """Zero the model outputs and the history of the state array ``st``.

    Parameters
    ----------
    st : ndarray
        The state array (:mod:`tuner_controller.kernels`), changed in place.
    """
    st[kn.POS:kn.M_D + 1] = 0.0
    st[kn.BUF:] = 0.0

r"""Kalman narrowband canceller: a steady-state Kalman filter of the microphonics line on a
disturbance estimate, cancelled through the path at the line (beside the LMS feedforward).

References: R. E. Kalman, "A new approach to linear filtering and prediction problems",
J. Basic Engineering 82 (1960) 35-45; the line as a harmonic-oscillator state estimated by a
Kalman filter: R. G. Brown and P. Y. C. Hwang, "Introduction to Random Signals and Applied
Kalman Filtering" (Wiley, 4th ed. 2012), ch. 4 and 7; the disturbance estimate from the
measurement minus the model of the actuator's effect is the disturbance observer
(K. Ohnishi, "A new servo method in mechatronics", Trans. Jpn. Soc. Elect. Eng. 107-D (1987)
83-86).  Applied to SRF microphonics the LMS feedforward (:mod:`tuner_controller.aff`) and
Kalman/RLS estimators are the usual alternatives (e.g. Neumann et al., Phys. Rev. ST Accel.
Beams 13, 082001 (2010) for the adaptive feedforward).

Per tuner sample ``k`` (period ``Ts``, line ``w0 = 2 pi aff_line_hz``):

1. disturbance estimate ``d_k = Delta f_k - m_{d,k}``: the detuning minus the delayed plant
   model driven by the applied voltage (:class:`~tuner_controller.delaymodel.FirstOrderModel`,
   the same model as the Smith predictor's);
2. line oscillator ``x_{k+1} = R x_k + w``, ``R`` the rotation by ``w0 Ts``, ``d_k = x_{k,0} +
   v`` (``x = a [cos theta, sin theta]``); ``Q = q I``, ``r = 1``, ``q`` = ``kalman_q_ratio``;
   the steady-state gain ``K = P c^T / (c P c^T + 1)`` with ``P`` the prediction covariance of
   the discrete algebraic Riccati equation (:func:`steady_state_gain`, solved by doubling in
   plain arithmetic: the same bits on every CPU);
3. ``x^-_k = R x_{k-1}``, ``x_k = x^-_k + K (d_k - x^-_{k,0})``;
4. ``v_ff = O x_k``, ``O = -[cos phi, sin phi] / |P|`` with ``P = |P| e^{j phi}`` the held
   open-loop path at the line (:func:`tuner_controller.aff.feedforward_path` without feedback:
   the estimate ``d`` is the disturbance before the loop, so cancelling it needs the path from
   the plant's input, ``P v_ff = -d`` at the line).

``q`` sets the bandwidth of the estimator around the line (about ``q^(1/4)`` rad per sample
for small ``q``): smaller is narrower and slower.  Linear and time invariant: its transfer
function is in :meth:`KalmanCanceller.lti`.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernels as kn
from .delaymodel import (FirstOrderModel, delayed_model_rows, move_model_history,
                         reset_model_history)

__all__ = ['KalmanCanceller', 'steady_state_gain']


def _mm(a, b):
    return ((a[0][0] * b[0][0] + a[0][1] * b[1][0], a[0][0] * b[0][1] + a[0][1] * b[1][1]),
            (a[1][0] * b[0][0] + a[1][1] * b[1][0], a[1][0] * b[0][1] + a[1][1] * b[1][1]))


def _add(a, b):
    return ((a[0][0] + b[0][0], a[0][1] + b[0][1]), (a[1][0] + b[1][0], a[1][1] + b[1][1]))


def _tr(a):
    return ((a[0][0], a[1][0]), (a[0][1], a[1][1]))


def _inv(a):
    det = a[0][0] * a[1][1] - a[0][1] * a[1][0]
    return ((a[1][1] / det, -a[0][1] / det), (-a[1][0] / det, a[0][0] / det))


def prediction_covariance(r_mat, q: float, r: float = 1.0):
    """``P = R P R^T - R P c^T (c P c^T + r)^-1 c P R^T + q I`` (``c = [1, 0]``), by the
    structure-preserving doubling algorithm (quadratic convergence, 2x2 arithmetic).

    Parameters
    ----------
    r_mat : 2x2 nested sequence
        The oscillator's transition matrix R (a rotation by 2 pi f Ts).
    q : float
        Process-noise variance of each state per period [relative to r].
    r : float
        Measurement-noise variance.

    Returns
    -------
    2x2 tuple of float
        The stationary prediction covariance P.
    """
    a = _tr(r_mat)                                  # the dual (control) DARE with A = R^T
    g = ((1.0 / r, 0.0), (0.0, 0.0))                # B R^-1 B^T, B = c^T
    h = ((q, 0.0), (0.0, q))
    eye = ((1.0, 0.0), (0.0, 1.0))
    for _ in range(200):
        w_inv = _inv(_add(eye, _mm(g, h)))
        a_w = _mm(a, w_inv)
        a1 = _mm(a_w, a)
        g1 = _add(g, _mm(_mm(a_w, g), _tr(a)))
        h1 = _add(h, _mm(_mm(_tr(a), h), _mm(w_inv, a)))
        change = max(abs(h1[i][j] - h[i][j]) for i in range(2) for j in range(2))
        a, g, h = a1, g1, h1
        if change <= 1e-15 * max(abs(h[0][0]), abs(h[1][1])):
            break
    return h


def steady_state_gain(line_hz: float, ts_s: float, q_ratio: float) -> tuple[float, float]:
    """The steady-state Kalman gain ``K`` (2) of the line oscillator (module notes).

    Parameters
    ----------
    line_hz : float
        Line frequency [Hz].
    ts_s : float
        Tuner period [s].
    q_ratio : float
        Process over measurement noise variance per period (> 0).

    Returns
    -------
    k1, k2 : float
        The gain of the two oscillator states [1].
    """
    if not q_ratio > 0.0:
        raise ValueError(f'kalman_q_ratio must be > 0, got {q_ratio}')
    wt = 2.0 * math.pi * line_hz * ts_s
    c, s = math.cos(wt), math.sin(wt)
    p = prediction_covariance(((c, -s), (s, c)), float(q_ratio))
    den = p[0][0] + 1.0
    return p[0][0] / den, p[1][0] / den


class KalmanCanceller:
    """Kalman narrowband canceller at one line (the feedforward of the tuner loop).

    Parameters
    ----------
    line_hz : float
        Line frequency [Hz].
    q_ratio : float
        Process-noise variance of each oscillator state per tuner period over the measurement
        noise variance (dimensionless, > 0).
    ts_s : float
        Tuner period [s].
    path_hz_per_v : complex
        The held open-loop path at the line [Hz/V], non-zero.
    model : FirstOrderModel
        The plant model of the disturbance estimate.
    """

    def __init__(self, line_hz: float, q_ratio: float, ts_s: float, path_hz_per_v: complex,
                 model: FirstOrderModel) -> None:
        if not abs(path_hz_per_v) > 0.0:
            raise ValueError('the path at the line must be non-zero')
        self.line_hz = float(line_hz)
        self.q_ratio = float(q_ratio)
        self.ts_s = float(ts_s)
        self.path_hz_per_v = complex(path_hz_per_v)
        self.model = model
        wt = 2.0 * math.pi * self.line_hz * self.ts_s
        c, s = math.cos(wt), math.sin(wt)
        self.r_mat = np.array([[c, -s], [s, c]])
        self.gain = np.array(steady_state_gain(self.line_hz, self.ts_s, self.q_ratio))
        phi = math.atan2(self.path_hz_per_v.imag, self.path_hz_per_v.real)
        mag = abs(self.path_hz_per_v)
        self.out_row = np.array([-math.cos(phi) / mag, -math.sin(phi) / mag])
        self.st = None
        self.bind(np.zeros(kn.PRM_SIZE), np.zeros(kn.ST_SIZE))

    def bind(self, prm, st) -> None:
        """Write the filter and the model into ``prm``; keep the state in ``st``."""
        prm[kn.FF] = kn.FF_KALMAN
        prm[kn.HIST] = 1.0
        prm[kn.KR:kn.KR + 4] = self.r_mat.ravel()
        prm[kn.KK:kn.KK + 2] = self.gain
        prm[kn.KO:kn.KO + 2] = self.out_row
        self.model.bind(prm)
        if self.st is not None:
            st[kn.KX:kn.KX + 2] = self.st[kn.KX:kn.KX + 2]
            move_model_history(self.st, st)
        self.prm, self.st = prm, st

    @property
    def line_estimate(self) -> tuple[float, float]:
        """The oscillator state ``x_k`` [Hz] (line = ``x_0``)."""
        return float(self.st[kn.KX]), float(self.st[kn.KX + 1])

    def reset(self) -> None:
        """Zero the oscillator state, the model and the history."""
        self.st[kn.KX:kn.KX + 2] = 0.0
        reset_model_history(self.st)

    def lti(self):
        """``(A, B_y, B_u, C, D_y)`` with ``v_ff = C s + D_y y``; state ``[x_{k-1}, m_d,
        u_{k-1} .. u_{k-d-1}]`` (as :meth:`TunerDelayedAdrc.lti`)."""
        m = self.model
        d = m.split.whole
        nh = d + 1
        n = 3 + nh
        kcol = self.gain.reshape(2, 1)
        c_row = np.array([[1.0, 0.0]])
        f = (np.eye(2) - kcol @ c_row) @ self.r_mat          # x_k = F x_{k-1} + K y - K m_d
        a = np.zeros((n, n))
        b_y = np.zeros((n, 1))
        b_u = np.zeros((n, 1))
        a[:2, :2] = f
        a[:2, 2] = -kcol[:, 0]
        b_y[:2, 0] = kcol[:, 0]
        delayed_model_rows(m, a, b_u, 2)
        o = self.out_row.reshape(1, 2)
        c = np.zeros((1, n))
        c[0, :2] = (o @ f)[0]
        c[0, 2] = -(o @ kcol)[0, 0]
        d_y = float((o @ kcol)[0, 0])
        return a, b_y, b_u, c, d_y

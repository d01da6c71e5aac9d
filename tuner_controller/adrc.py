"""Tuner ADRC: first-order ESO on (detuning, total disturbance) and a proportional law.

Model: ``d(detuning_hz)/dt = f + b0 V`` with ``V`` the piezo voltage and ``f`` the total
disturbance [Hz/s] (relative order one, the paper).  ESO state ``[det_hat, f_hat]`` [Hz, Hz/s]:

.. math::

    \\dot{\\hat x} = \\begin{bmatrix} -l_1 & 1 \\\\ -l_2 & 0 \\end{bmatrix} \\hat x
    + \\begin{bmatrix} b_0 & l_1 \\\\ 0 & l_2 \\end{bmatrix}
      \\begin{bmatrix} V \\\\ \\Delta f \\end{bmatrix},
    \\qquad l_1 = 2 w_o, \\; l_2 = w_o^2, \\; w_o = 2 \\pi f_o

(paper, 50 Hz: ``l1 = 628``, ``l2 = 98696``).  The input matrix is the standard ESO one; the
paper's equation multiplies ``l1`` and ``l2`` by ``B0`` as well.  That leaves the poles alone
but scales the measurement input: its observer would converge to ``B0 * detuning`` (DC gain of
the ``y -> det_hat`` path ``B0`` instead of 1), so it is read as a typo.

Control law: ``V = (kc (0 - det_hat) - f_hat) / b0``, ``kc`` in rad/s.

``b0`` [Hz/s per V] (:func:`resolve_b0`): 'plant' -> the piezo path's high-frequency gain;
'paper' -> the paper's ``B0 = 3.5714e-5`` read as ``1/b`` with the detuning in rad/s, i.e.
``b = 1/3.5714e-5 = 28000 rad/s^2/V = 4456 Hz/s/V``; 'value' -> ``b0_value_hz_per_s_v``.

Discretisation and timing: exact ZOH at the tuner period, current-measurement form as in the RF
ADRC (:mod:`llrf_controller.adrc`): ``x_hat_k = A_d x_hat_{k-1} + B_{d,V} V_{k-1} + B_{d,y} y_k``,
with ``V_{k-1}`` the voltage actually applied (after clipping, feedforward included: the ESO's
input is what drives the piezo), so the ESO needs no separate anti-windup.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from virtual_cavity.control.eso import eso_gains, zoh

from . import kernels as kn

__all__ = ['TunerAdrc', 'EsoLawBase', 'resolve_b0', 'PAPER_B0', 'PAPER_B_HZ_PER_S_V']

#: the paper's tuner "B0" [s^2 V / rad], read as 1/b with detuning in rad/s
PAPER_B0 = 3.5714e-5
#: b = 1/PAPER_B0 [rad/s^2 per V] expressed with the detuning in Hz [Hz/s per V] (~4456)
PAPER_B_HZ_PER_S_V = 1.0 / PAPER_B0 / (2.0 * math.pi)


def resolve_b0(b0_source: str, plant_b_hf_hz_per_s_v: float, value_hz_per_s_v: float) -> float:
    """The ADRC's ``b0`` [Hz/s per V] from the configured source.

    Parameters
    ----------
    b0_source : {'plant', 'paper', 'value'}
        Where ``b0`` comes from.
    plant_b_hf_hz_per_s_v : float
        High-frequency gain of the plant's piezo path [Hz/s per V] (used by 'plant').
    value_hz_per_s_v : float
        Explicit value [Hz/s per V] (used by 'value').

    Returns
    -------
    float
        ``b0`` [Hz/s per V].

    Raises
    ------
    ValueError
        An unknown source, or a ``b0`` not above 0.
    """
    if b0_source == 'plant':
        b0 = plant_b_hf_hz_per_s_v
    elif b0_source == 'paper':
        b0 = PAPER_B_HZ_PER_S_V
    elif b0_source == 'value':
        b0 = value_hz_per_s_v
    else:
        raise ValueError(f"unknown b0_source {b0_source!r} (expected 'plant', 'paper' or 'value')")
    if not b0 > 0.0:
        raise ValueError(f'tuner ADRC b0 from {b0_source!r} must be > 0, got {b0}')
    return float(b0)


class EsoLawBase:
    """The ESO and the law that the tuner ADRC (:class:`TunerAdrc`) and the delayed-input
    ADRC (:class:`~tuner_controller.dadrc.TunerDelayedAdrc`) share: the continuous ESO
    ``(a_o, b_o)`` on ``[det_hat, f_hat]``, the law ``V = -(kc det_hat + f_hat) / b0`` and
    the estimate ``x_hat`` in ``st``.  A subclass calls :meth:`_eso`, then discretises
    (``a_d``) and binds its arrays.
    """

    def _eso(self, kc_rad_s: float, observer_pole_hz: float, b0_hz_per_s_v: float,
             ts_s: float) -> None:
        """Check ``b0`` and set the gains, the ESO matrices and the law's coefficients."""
        if not b0_hz_per_s_v > 0.0:
            raise ValueError(f'b0_hz_per_s_v must be > 0, got {b0_hz_per_s_v}')
        self.kc_rad_s = float(kc_rad_s)
        self.b0_hz_per_s_v = float(b0_hz_per_s_v)
        self.ts_s = float(ts_s)
        self.l1, self.l2 = eso_gains(observer_pole_hz)
        self.a_o = np.array([[-self.l1, 1.0], [-self.l2, 0.0]])
        self.b_o = np.array([[self.b0_hz_per_s_v, self.l1], [0.0, self.l2]])
        self._k_det = self.kc_rad_s / self.b0_hz_per_s_v
        self._k_f = 1.0 / self.b0_hz_per_s_v

    @property
    def x_hat(self) -> tuple:
        """``(det_hat [Hz], f_hat [Hz/s])`` after the last update."""
        return float(self.st[kn.X_HAT]), float(self.st[kn.X_HAT + 1])

    def _law_through_observer(self, z: complex) -> tuple[complex, complex]:
        """``K M`` at ``z``: ``M = (I - A_d / z)^-1``, ``K = [kc, 1] / b0`` (the law seen
        through the observer's recursion, for the frequency responses)."""
        # M = (I - A_d / z)^-1 of the 2x2, written out (no LAPACK: the same bits on every CPU)
        (a00, a01), (a10, a11) = self.a_d / z
        m00, m01, m10, m11 = 1.0 - a00, -a01, -a10, 1.0 - a11
        det = m00 * m11 - m01 * m10
        i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det
        k0, k1 = self._k_det, self._k_f
        return k0 * i00 + k1 * i10, k0 * i01 + k1 * i11


class TunerAdrc(EsoLawBase):
    """First-order ADRC feedback law of the tuner loop (two-phase step: ``update``, ``commit``).

    Parameters
    ----------
    kc_rad_s : float
        Closed-loop (controller) gain ``kc`` [rad/s] (default 314.16 = 2 pi 50 Hz; the paper
        does not state it).
    observer_pole_hz : float
        Both ESO poles at ``-2 pi observer_pole_hz`` [Hz] (paper: 50).
    b0_hz_per_s_v : float
        Model input gain ``b0`` [Hz/s per V], > 0.
    ts_s : float
        Tuner sampling period [s].

    Attributes
    ----------
    l1, l2 : float
        ESO gains [1/s], [1/s^2].
    a_o, b_o : ndarray
        Continuous ESO matrices; ``b_o`` columns act on ``[V, detuning_hz]``.
    a_d, b_d : ndarray
        Exact ZOH discretisation at ``ts_s``.
    x_hat : tuple of 2 floats
        ``(det_hat [Hz], f_hat [Hz/s])`` after the last update.
    """

    def __init__(self, kc_rad_s: float, observer_pole_hz: float, b0_hz_per_s_v: float,
                 ts_s: float) -> None:
        self._eso(kc_rad_s, observer_pole_hz, b0_hz_per_s_v, ts_s)
        self.a_d, self.b_d = zoh(self.a_o, self.b_o, self.ts_s)
        self.st = None
        self.bind(np.zeros(kn.PRM_SIZE), np.zeros(kn.ST_SIZE))

    kind = kn.ADRC

    def bind(self, prm, st) -> None:
        """Write the ESO and the law into ``prm`` and keep the state in ``st`` (it moves)."""
        prm[kn.FB] = kn.ADRC
        prm[kn.AD:kn.AD + 4] = self.a_d.ravel()
        prm[kn.BD:kn.BD + 4] = self.b_d.ravel()
        prm[kn.K_DET] = self._k_det
        prm[kn.K_F] = self._k_f
        if self.st is not None:
            st[kn.X_HAT:kn.V_PREV + 1] = self.st[kn.X_HAT:kn.V_PREV + 1]
        self.prm, self.st = prm, st

    def reset(self) -> None:
        """Zero the ESO state and the remembered applied voltage."""
        self.st[kn.X_HAT:kn.V_PREV + 1] = 0.0

    def update(self, detuning_hz: float) -> float:
        """ESO update with the detuning sample [Hz]; return the requested voltage [V]."""
        return kn.adrc_update(self.prm, self.st, float(detuning_hz))

    def commit(self, v_applied: float, v_requested: float) -> None:
        """Remember the voltage actually applied this sample [V] (the ESO input of the next)."""
        kn.adrc_commit(self.prm, self.st, float(v_applied))

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]:
        """Linear response ``(c_y, c_u)`` at ``f_hz``: ``V_fb = c_y * detuning + c_u * V_applied``.

        From the recursion above, with ``M = (I - A_d / z)^-1`` and ``K = [kc, 1] / b0``:
        ``c_y = -K M B_{d,y}`` and ``c_u = -K M B_{d,V} / z``, ``z = exp(j 2 pi f Ts)``.
        """
        z = cmath.exp(2j * math.pi * float(f_hz) * self.ts_s)
        km0, km1 = self._law_through_observer(z)
        c_y = -complex(km0 * self.b_d[0, 1] + km1 * self.b_d[1, 1])
        c_u = -complex(km0 * self.b_d[0, 0] + km1 * self.b_d[1, 0]) / z
        return (c_y, c_u)

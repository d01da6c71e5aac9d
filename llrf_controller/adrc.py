"""MIMO ADRC field controller: the paper's extended state observer and control law.

Model and observer
------------------
The baseband cavity ``dy/dt = A y + B0 u + B0 d`` (y = [V_I, V_Q], u the drive) is rewritten as
``dy/dt = f + B0 u`` with ``f`` the total disturbance (decay, detuning rotation, beam, model
error).  The ESO state is ``x_hat = [y_hat_I, y_hat_Q, f_hat_I, f_hat_Q]`` and, as in the paper,

.. math::

    \\dot{\\hat x} = \\underbrace{\\begin{bmatrix} -L_1 & I \\\\ -L_2 & 0 \\end{bmatrix}}_{A_o}
    \\hat x + \\underbrace{\\begin{bmatrix} L_1 & B_0 I \\\\ L_2 & 0 \\end{bmatrix}}_{B_o}
    \\begin{bmatrix} y \\\\ u \\end{bmatrix}

with ``L1 = l1 I``, ``L2 = l2 I`` (the paper's ``l12 = l21 = l32 = l41 = 0``) and all four poles
at ``-w_o = -2 pi observer_pole_hz`` (:func:`eso_gains`: ``l1 = 2 w_o``, ``l2 = w_o^2``; 3000 Hz
gives the paper's ``12000 pi`` and ``36e6 pi^2``).

Control law (the paper's Eq. for u), ``Kp`` a 2x2 matrix [rad/s]:

.. math::  u = \\left(K_p (r - \\hat y) - \\hat f\\right) / B_0 .

Discretisation and timing (decision)
------------------------------------
The observer is discretised exactly (ZOH, :func:`zoh`): ``A_d = expm(A_o Ts)``, so the discrete
observer poles are ``exp(-w_o Ts)``.  It is run in the *current-measurement* form

.. math::  \\hat x_k = A_d \\hat x_{k-1} + B_{d,y} y_k + B_{d,u} u_{k-1}, \\qquad
           u_k = (K_p (r_k - \\hat y_k) - \\hat f_k) / B_0 ,

i.e. the update over ``[t_{k-1}, t_k]`` uses the drive actually applied on that interval
(``u_{k-1}``, exact: the drive is piecewise constant) and the newest probe sample ``y_k`` (the
probe is continuous; either end of the interval is a one-sample approximation).  The
alternative *predictive* form (``x_hat_{k+1} = A_d x_hat_k + B_{d,y} y_k + B_{d,u} u_k``,
``u_k`` from ``x_hat_k``) puts one more sample of delay in the loop.  With the test cavity
(``w_half = 204 rad/s``, ``B0 = 5e9 V/s``, ``Ts = 1e-5 s``, ``Kp = 2 pi 1 kHz``, 3 kHz observer)
both are stable with the same nominal spectral radius (0.94), but the loop stays stable for a
plant ``B0`` up to 66x the controller's in the current form against 7x in the predictive one.
The steady state of both is that of the continuous observer (``A_o x + B_o [y; u] = 0``), so a
constant set point is tracked and a constant disturbance rejected without error.

Drive limit: with ``drive_limit > 0`` the drive magnitude is clipped (phase kept) and the ESO is
fed the clipped drive, so it stays consistent with the plant (no windup).

The step is compiled (:func:`llrf_controller.kernels.adrc_step`, 16 + 16 multiply-adds).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import kernels as kn
from .base import RfControllerBase
from virtual_cavity.control.eso import eso_gains, zoh
from .setpoint import Setpoint

__all__ = ['RfAdrc', 'rf_eso_matrices']


def rf_eso_matrices(observer_pole_hz: float, b0_per_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous MIMO ESO matrices ``(A_o, B_o)`` of the paper.

    Parameters
    ----------
    observer_pole_hz : float
        All four observer poles at ``-2 pi observer_pole_hz`` [Hz].
    b0_per_s : float
        Input gain ``B0`` [V/s per drive unit].

    Returns
    -------
    a_o : (4, 4) ndarray
        State matrix on ``[y_hat_I, y_hat_Q, f_hat_I, f_hat_Q]`` [1/s].
    b_o : (4, 4) ndarray
        Input matrix on ``[y_I, y_Q, u_I, u_Q]``.
    """
    l1, l2 = eso_gains(observer_pole_hz)
    eye = np.eye(2)
    a_o = np.block([[-l1 * eye, eye], [-l2 * eye, np.zeros((2, 2))]])
    b_o = np.block([[l1 * eye, b0_per_s * eye], [l2 * eye, np.zeros((2, 2))]])
    return a_o, b_o


class RfAdrc(RfControllerBase):
    """MIMO ADRC (ESO + proportional law with disturbance cancellation) of the cavity field.

    Parameters
    ----------
    kp_rad_s : sequence of 4 floats
        ``Kp`` row-major ``[k11, k12, k21, k22]`` [rad/s]; ``k11 = k22 = 2 pi 1 kHz`` gives a
        1 kHz first-order closed loop for the nominal plant.
    observer_pole_hz : float
        Observer bandwidth [Hz] (paper: 3000).
    b0_per_s : float
        Controller's ``B0`` [V/s per drive unit] (paper: ``R_L w_half / m``), > 0.
    ts_s : float
        Sampling period [s].
    setpoint : Setpoint
        The field set point ``r(t)``.
    drive_limit : float, optional
        Drive magnitude limit [drive units]; 0 (default) = none.

    Attributes
    ----------
    l1, l2 : float
        Observer gains ``l11 = l22`` [1/s] and ``l31 = l42`` [1/s^2].
    a_o, b_o : ndarray
        Continuous observer matrices (:func:`rf_eso_matrices`).
    a_d, b_d : ndarray
        Their exact ZOH discretisation at ``ts_s``; ``b_d`` columns act on ``[y_I, y_Q, u_I, u_Q]``.
    x_hat : list of 4 floats
        ``[y_hat_I, y_hat_Q, f_hat_I, f_hat_Q]`` after the last step [V, V, V/s, V/s].
    """

    def __init__(self, kp_rad_s: Sequence[float], observer_pole_hz: float, b0_per_s: float,
                 ts_s: float, setpoint: Setpoint, drive_limit: float = 0.0) -> None:
        if len(kp_rad_s) != 4:
            raise ValueError(f'kp_rad_s must have 4 entries (row-major 2x2), got {len(kp_rad_s)}')
        if not b0_per_s > 0.0:
            raise ValueError(f'b0_per_s must be > 0, got {b0_per_s}')
        if drive_limit < 0.0:
            raise ValueError(f'drive_limit must be >= 0, got {drive_limit}')
        self.kp_rad_s = [float(k) for k in kp_rad_s]
        self.observer_pole_hz = float(observer_pole_hz)
        self.b0_per_s = float(b0_per_s)
        self.ts_s = float(ts_s)
        self.setpoint = setpoint
        self.drive_limit = float(drive_limit)
        self.l1, self.l2 = eso_gains(observer_pole_hz)
        self.a_o, self.b_o = rf_eso_matrices(observer_pole_hz, self.b0_per_s)
        self.a_d, self.b_d = zoh(self.a_o, self.b_o, self.ts_s)
        self._arrays(setpoint, self.drive_limit)
        self.prm[kn.AD:kn.AD + 16] = self.a_d.ravel()
        self.prm[kn.BD:kn.BD + 16] = self.b_d.ravel()
        inv_b0 = 1.0 / self.b0_per_s
        self.prm[kn.KB:kn.KB + 4] = [k * inv_b0 for k in self.kp_rad_s]
        self.prm[kn.INV_B0] = inv_b0

    #: the compiled kind (llrf_controller.kernels.ADRC)
    kind = kn.ADRC

    @property
    def x_hat(self) -> list:
        """``[y_hat_I, y_hat_Q, f_hat_I, f_hat_Q]`` after the last step [V, V, V/s, V/s]."""
        return [float(v) for v in self.st[kn.X_HAT:kn.X_HAT + 4]]

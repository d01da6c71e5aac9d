"""Extended-state-observer design helpers shared by the RF and the tuner ADRC.

A second-order ESO per channel (state ``[y_hat, f_hat]``, ``f`` the total disturbance of
``dy/dt = f + b0 u``) has the error dynamics

.. math::  \\dot{\\tilde x} = \\begin{bmatrix} -l_1 & 1 \\\\ -l_2 & 0 \\end{bmatrix} \\tilde x,
           \\qquad \\det(sI - A_o) = s^2 + l_1 s + l_2 .

Placing both poles at ``s = -w_o`` (bandwidth parameterisation, Gao 2003) gives
``l1 = 2 w_o`` and ``l2 = w_o^2``.  With ``w_o = 2 pi * 3000 Hz`` this is the paper's RF
``l11 = 12000 pi`` and ``l31 = 36e6 pi^2``; with ``w_o = 2 pi * 50 Hz`` the paper's tuner
``l1 = 628`` and ``l2 = 98696``.

The observers are discretised exactly, with a zero-order hold on their inputs:
``A_d = expm(A_o Ts)``, ``B_d = int_0^Ts expm(A_o s) ds B_o`` (:func:`zoh`), so the discrete
observer poles are ``exp(-w_o Ts)``.
"""
from __future__ import annotations

import math

import numpy as np
from virtual_cavity.model import discretise

__all__ = ['eso_gains', 'zoh']


def eso_gains(observer_pole_hz: float) -> tuple[float, float]:
    """Gains ``(l1, l2)`` of a 2nd-order ESO with both poles at ``-2 pi observer_pole_hz``.

    Parameters
    ----------
    observer_pole_hz : float
        Observer bandwidth ``f_o`` [Hz], > 0.

    Returns
    -------
    l1 : float
        ``2 w_o`` [1/s], ``w_o = 2 pi f_o``.
    l2 : float
        ``w_o^2`` [1/s^2].

    Examples
    --------
    >>> l1, l2 = eso_gains(50.0)
    >>> round(l1), round(l2)
    (628, 98696)
    """
    if not observer_pole_hz > 0.0:
        raise ValueError(f'observer_pole_hz must be > 0, got {observer_pole_hz}')
    w_o = 2.0 * math.pi * float(observer_pole_hz)
    return 2.0 * w_o, w_o * w_o


def zoh(a_c: np.ndarray, b_c: np.ndarray, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(A_d, B_d)`` of ``dx/dt = A_c x + B_c w``.

    :func:`virtual_cavity.model.discretise.zoh`: the contract of :func:`scipy.signal.cont2discrete`
    (method ``'zoh'``), computed without BLAS so that the constants are the same on every CPU.

    Parameters
    ----------
    a_c : (n, n) array_like
        Continuous state matrix [1/s].
    b_c : (n, m) array_like
        Continuous input matrix.
    ts_s : float
        Sampling period [s].

    Returns
    -------
    a_d, b_d : ndarray
        The discrete state and input matrices.
    """
    return discretise.zoh(a_c, b_c, ts_s)

"""The paper's Eq. 1, the discrete PI of the RF (I/Q) and the tuner loops: its frequency
response (the loop analysis, the Smith predictor's design).

The paper's controller is the transfer function (error in, action out)

.. math::  g(z) = K_p + \\frac{K_i T_s}{z - 1}

realised in the state-space form (``x`` is the integrator state)

.. math::

    u_k     &= K_p e_k + x_k \\\\
    x_{k+1} &= x_k + K_i T_s e_k

so that the integrator's contribution at sample ``k`` uses the errors up to ``k - 1`` only (the
``1/(z - 1)`` form, a forward-Euler integrator) while the proportional part acts on ``e_k`` without
delay.  The loops step in the compiled kernels only (``llrf_controller/kernels.py``,
``tuner_controller/kernels.py``: ``kp`` and ``ki * ts`` in their parameter arrays), with their
limits and anti-windup; this module steps nothing.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

__all__ = ['eq1_frequency_response']


def eq1_frequency_response(kp: float, ki: float, ts_s: float, f_hz):
    """Discrete frequency response ``g(exp(j 2 pi f ts))`` of Eq. 1 at the frequencies ``f_hz``.

    Parameters
    ----------
    kp : float
        Proportional gain [action unit per error unit].
    ki : float
        Integral gain [action unit per (error unit * s)].
    ts_s : float
        Sampling period [s], > 0.
    f_hz : float or array_like
        Frequencies [Hz].

    Returns
    -------
    complex or ndarray of complex
        A complex scalar for a scalar ``f_hz``, else a complex array.

    Examples
    --------
    >>> g = eq1_frequency_response(2.0, 10.0, 0.1, 5.0)     # z = -1: g = kp - ki ts / 2
    >>> round(g.real, 12), round(abs(g.imag), 12)
    (1.5, 0.0)
    """
    if not ts_s > 0.0:
        raise ValueError(f'ts_s must be > 0, got {ts_s}')
    kits = float(ki) * float(ts_s)
    if np.ndim(f_hz) == 0:
        z = cmath.exp(2j * math.pi * float(f_hz) * ts_s)
        return float(kp) + kits / (z - 1.0)
    z = np.exp(2j * np.pi * np.asarray(f_hz, dtype=float) * ts_s)
    return float(kp) + kits / (z - 1.0)

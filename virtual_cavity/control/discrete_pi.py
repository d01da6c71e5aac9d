"""The discrete PI of the paper's Eq. 1 (gains, transfer function), shared by the RF (I/Q) and the
tuner loops.

The paper's controller is the transfer function (error in, action out)

.. math::  g(z) = K_p + \\frac{K_i T_s}{z - 1}

realised here in the state-space form (``x`` is the integrator state)

.. math::

    u_k     &= K_p e_k + x_k \\\\
    x_{k+1} &= x_k + K_i T_s e_k

so that the integrator's contribution at sample ``k`` uses the errors up to ``k - 1`` only (the
``1/(z - 1)`` form, a forward-Euler integrator) while the proportional part acts on ``e_k`` without
delay.

This class holds the gains and gives the transfer function and the frequency response (the
loop analysis, the Smith predictor's design); the loops themselves step in the compiled kernels
(``llrf_controller/kernels.py``, ``tuner_controller/kernels.py``: ``kp`` and ``kits`` go into
their parameter arrays), with their limits and anti-windup.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

__all__ = ['DiscretePI']


class DiscretePI:
    """Discrete PI controller ``g(z) = kp + ki*ts_s/(z - 1)`` (the paper's Eq. 1).

    Parameters
    ----------
    kp : float
        Proportional gain [action unit per error unit].
    ki : float
        Integral gain [action unit per (error unit * s)].
    ts_s : float
        Sampling period [s], > 0.

    Attributes
    ----------
    kp : float
        Proportional gain.
    kits : float
        ``ki * ts_s``, the integrator increment per unit error and sample.
    x : float
        Integrator state ``x_k`` [action unit] (the start value of a kernel's integrator).

    Notes
    -----
    The sign convention is that of a feedback controller acting on the error ``e = r - y``:
    ``u = g(z) e``.  A loop closed around a plant with positive gain is then a negative-feedback
    loop.

    Examples
    --------
    >>> pi = DiscretePI(kp=2.0, ki=10.0, ts_s=0.1)
    >>> pi.kits
    1.0
    >>> [float(c) for c in pi.transfer_function()[0]]
    [2.0, -1.0]
    """

    __slots__ = ('kp', 'ki', 'ts_s', 'kits', 'x')

    def __init__(self, kp: float, ki: float, ts_s: float) -> None:
        if not ts_s > 0.0:
            raise ValueError(f'ts_s must be > 0, got {ts_s}')
        self.kp = float(kp)
        self.ki = float(ki)
        self.ts_s = float(ts_s)
        self.kits = self.ki * self.ts_s
        self.x = 0.0

    def reset(self, x0: float = 0.0) -> None:
        """Set the integrator state.

        Parameters
        ----------
        x0 : float
            The integrator state (in the unit of the action).
        """
        self.x = float(x0)

    # ----------------------------------------------------------------------------- analysis
    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients ``(b, a)`` of ``g`` in powers of ``z^-1`` (``scipy.signal.lfilter`` form).

        ``g(z) = (kp + (ki*ts - kp) z^-1) / (1 - z^-1)``.
        """
        return (np.array([self.kp, self.kits - self.kp]), np.array([1.0, -1.0]))

    def frequency_response(self, f_hz) -> np.ndarray | complex:
        """Discrete frequency response ``g(exp(j 2 pi f ts))`` at the frequencies ``f_hz`` [Hz].

        Returns a complex scalar for a scalar input, else a complex array.
        """
        if np.ndim(f_hz) == 0:
            z = cmath.exp(2j * math.pi * float(f_hz) * self.ts_s)
            return self.kp + self.kits / (z - 1.0)
        z = np.exp(2j * np.pi * np.asarray(f_hz, dtype=float) * self.ts_s)
        return self.kp + self.kits / (z - 1.0)

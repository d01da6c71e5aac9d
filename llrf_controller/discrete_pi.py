"""Discrete PI core of the paper's Eq. 1, shared by the RF (I/Q) and the tuner loops.

The paper's controller is the transfer function (error in, action out)

.. math::  g(z) = K_p + \\frac{K_i T_s}{z - 1}

realised here in the state-space form (``x`` is the integrator state)

.. math::

    u_k     &= K_p e_k + x_k \\\\
    x_{k+1} &= x_k + K_i T_s e_k

so that the integrator's contribution at sample ``k`` uses the errors up to ``k - 1`` only (the
``1/(z - 1)`` form, a forward-Euler integrator) while the proportional part acts on ``e_k`` without
delay.

The arithmetic is split into :meth:`DiscretePI.output` (no state change) and
:meth:`DiscretePI.integrate` so that a caller that limits the action can decide whether to
integrate (clamping anti-windup); :meth:`DiscretePI.step` does both for the unlimited case.
Every per-sample method works on python floats only (no numpy): this runs 1e5+ times per
simulated second.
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
        Integrator state ``x_k`` [action unit]; public so that a vector anti-windup (the I/Q PI
        with a magnitude limit) can apply a modified increment.

    Notes
    -----
    The sign convention is that of a feedback controller acting on the error ``e = r - y``:
    ``u = g(z) e``.  A loop closed around a plant with positive gain is then a negative-feedback
    loop.

    Examples
    --------
    >>> pi = DiscretePI(kp=2.0, ki=10.0, ts_s=0.1)
    >>> pi.step(1.0), pi.step(1.0), pi.step(0.0)
    (2.0, 3.0, 2.0)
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

    def output(self, e: float) -> float:
        """Action ``u_k = kp*e_k + x_k`` for the error ``e_k``; the state is not changed."""
        return self.kp * e + self.x

    def integrate(self, e: float) -> None:
        """Advance the integrator with the error of this sample: ``x_{k+1} = x_k + ki*ts*e_k``."""
        self.x += self.kits * e

    def step(self, e: float) -> float:
        """One unlimited sample: return ``u_k`` and advance the integrator with ``e_k``.

        Parameters
        ----------
        e : float
            Error of this sample.

        Returns
        -------
        float
            The action ``u_k = kp e_k + x_k``.
        """
        u = self.kp * e + self.x
        self.x += self.kits * e
        return u

    def integrate_unless_limited(self, e: float, u_applied: float, u_requested: float) -> None:
        """Clamping anti-windup: integrate ``e`` unless the action is limited in that direction.

        Parameters
        ----------
        e : float
            Error of this sample.
        u_applied : float
            Action actually output (after a limit).
        u_requested : float
            Action before the limit (``output(e)`` plus any feedforward).

        Notes
        -----
        The integrator is frozen only when ``u_applied != u_requested`` and the increment
        ``ki*ts*e`` has the sign of the excess ``u_requested - u_applied`` (conditional
        integration); an increment that brings the action back inside the limits is applied.
        """
        d = self.kits * e
        if u_applied != u_requested and d * (u_requested - u_applied) > 0.0:
            return
        self.x += d

    def step_clamped(self, e: float, u_min: float, u_max: float) -> float:
        """One sample with the action clipped to ``[u_min, u_max]`` and clamping anti-windup."""
        u = self.kp * e + self.x
        v = u_max if u > u_max else (u_min if u < u_min else u)
        self.integrate_unless_limited(e, v, u)
        return v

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

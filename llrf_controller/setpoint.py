"""RF field set point: amplitude, phase and an optional ramp from 0 (linear or raised cosine).

The set point is the complex envelope ``r(t) = a(t) * exp(j phi)`` [V], returned as the pair
``(r_i, r_q)``, with

.. math::  a(t) = A \\cdot \\min(1, t / T_{ramp}) \\quad (t \\ge 0), \\qquad a(t) = 0 \\quad (t < 0)

and ``a(t) = A`` for every ``t >= 0`` when ``T_ramp = 0`` (a step at ``t = 0``).  With
``shape='cosine'`` the ramp is ``a(t) = A (1 - cos(pi t / T_ramp)) / 2``: its slope is zero at
both ends, so it excites the mechanical modes (through the Lorentz force) far less than a
linear ramp or a step (residual ringing ~ pi^2 / (w T_ramp)^2 of a mode's static response).  Shared by the
PI and the ADRC field controllers.
"""
from __future__ import annotations

import math

from . import kernels as kn

__all__ = ['Setpoint']


class Setpoint:
    """Field set point ``r(t)`` in I/Q [V].

    Parameters
    ----------
    amplitude_v : float
        Final amplitude ``A`` [V] (the paper: 9 MV).
    phase_deg : float
        Phase ``phi`` of the set point [deg].
    ramp_s : float
        Duration of the ramp from 0 to ``A`` [s]; 0 means a step at ``t = 0``.
    shape : {'linear', 'cosine'}
        Shape of the ramp (raised cosine: zero slope at both ends).

    Examples
    --------
    >>> r = Setpoint(9e6, 0.0, 1e-3)
    >>> r(0.5e-3)
    (4500000.0, 0.0)
    """

    __slots__ = ('amplitude_v', 'phase_deg', 'ramp_s', 'shape', '_ri', '_rq', '_cos')

    def __init__(self, amplitude_v: float, phase_deg: float = 0.0, ramp_s: float = 0.0,
                 shape: str = 'linear') -> None:
        if ramp_s < 0.0:
            raise ValueError(f'ramp_s must be >= 0, got {ramp_s}')
        if shape not in ('linear', 'cosine'):
            raise ValueError(f"shape must be 'linear' or 'cosine', got {shape!r}")
        self.shape = shape
        self._cos = shape == 'cosine'
        self.amplitude_v = float(amplitude_v)
        self.phase_deg = float(phase_deg)
        self.ramp_s = float(ramp_s)
        phi = math.radians(self.phase_deg)
        self._ri = self.amplitude_v * math.cos(phi)
        self._rq = self.amplitude_v * math.sin(phi)

    def pack_into(self, prm) -> None:
        """Write the set point into a compiled controller's parameters (llrf_controller.kernels)."""
        prm[kn.SP_RI] = self._ri
        prm[kn.SP_RQ] = self._rq
        prm[kn.SP_RAMP] = self.ramp_s
        prm[kn.SP_COS] = 1.0 if self._cos else 0.0

    def __call__(self, t_s: float) -> tuple[float, float]:
        """Set point ``(r_i, r_q)`` [V] at time ``t_s`` [s]."""
        if t_s >= self.ramp_s:
            if t_s < 0.0:
                return (0.0, 0.0)
            return (self._ri, self._rq)
        if t_s <= 0.0:
            return (0.0, 0.0)
        frac = float(t_s) / self.ramp_s
        if self._cos:
            frac = 0.5 * (1.0 - math.cos(math.pi * frac))
        return (self._ri * frac, self._rq * frac)

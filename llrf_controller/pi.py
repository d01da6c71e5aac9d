"""I/Q PI field controller: the paper's Eq. 1, one loop for I and one for Q.

Each channel is the discrete PI ``g(z) = Kp + Ki Ts / (z - 1)`` (:class:`DiscretePI`) acting on
the error ``e = r - y`` of that channel, ``r`` the set point (:class:`Setpoint`) and ``y`` the
probe sample of the same instant:

.. math::

    u_{I,k} = K_p e_{I,k} + x_{I,k}, \\qquad x_{I,k+1} = x_{I,k} + K_i T_s e_{I,k}

and the same for Q.  The drive ``u = u_I + j u_Q`` is in drive units (line-side current, A).

Drive limit and anti-windup
---------------------------
With ``drive_limit > 0`` the drive magnitude is clipped, ``u <- u * min(1, limit / |u|)``,
keeping its phase.  While clipped, the outward radial component of the integrator increment
(the part along ``u`` that would grow ``|u|``) is removed and the tangential part kept: the
integrators cannot wind up in amplitude, but the loop keeps correcting the phase.
"""
from __future__ import annotations

from .discrete_pi import DiscretePI
from .drive_limit import limit_magnitude
from .setpoint import Setpoint

__all__ = ['IqPiController']


class IqPiController:
    """Two decoupled discrete PI loops on the I and Q parts of the field error.

    Parameters
    ----------
    kp : float
        Proportional gain [drive unit / V] (paper: 2e-6).
    ki : float
        Integral gain [drive unit / (V s)] (paper: 5e-3).
    ts_s : float
        Sampling period [s] (paper: 1e-5).
    setpoint : Setpoint
        The field set point ``r(t)``.
    drive_limit : float, optional
        Limit of the drive magnitude [drive units]; 0 (default) = none.

    Notes
    -----
    The controller is called at ``t_k`` with the probe sample of ``t_k`` and its drive acts on
    ``[t_k, t_k + Ts)`` (docs/interfaces.md); there is no delay in the proportional path.
    """

    def __init__(self, kp: float, ki: float, ts_s: float, setpoint: Setpoint,
                 drive_limit: float = 0.0) -> None:
        if drive_limit < 0.0:
            raise ValueError(f'drive_limit must be >= 0, got {drive_limit}')
        self.pi_i = DiscretePI(kp, ki, ts_s)
        self.pi_q = DiscretePI(kp, ki, ts_s)
        self.setpoint = setpoint
        self.ts_s = float(ts_s)
        self.drive_limit = float(drive_limit)

    def reset(self) -> None:
        """Zero both integrators."""
        self.pi_i.reset()
        self.pi_q.reset()

    def step(self, t_s: float, probe_i_v: float, probe_q_v: float) -> tuple[float, float]:
        """One sample: probe ``(I, Q)`` [V] at ``t_s`` [s] -> drive ``(I, Q)`` [drive units]."""
        r_i, r_q = self.setpoint(t_s)
        e_i = r_i - float(probe_i_v)
        e_q = r_q - float(probe_q_v)
        pi_i = self.pi_i
        pi_q = self.pi_q
        u_i = pi_i.output(e_i)
        u_q = pi_q.output(e_q)
        limit = self.drive_limit
        if limit > 0.0:
            u_i, u_q, clipped = limit_magnitude(u_i, u_q, limit)
            if clipped:
                # anti-windup: drop the outward radial part of the increment
                d_i = pi_i.kits * e_i
                d_q = pi_q.kits * e_q
                radial = (d_i * u_i + d_q * u_q) / (limit * limit)
                if radial > 0.0:
                    d_i -= radial * u_i
                    d_q -= radial * u_q
                pi_i.x += d_i
                pi_q.x += d_q
                return (u_i, u_q)
        pi_i.integrate(e_i)
        pi_q.integrate(e_q)
        return (u_i, u_q)

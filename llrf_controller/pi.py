"""I/Q PI field controller: the paper's Eq. 1, one loop for I and one for Q.

Each channel is the discrete PI ``g(z) = Kp + Ki Ts / (z - 1)`` (:mod:`virtual_cavity.control.eq1`) acting on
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

from . import kernels as kn
from .base import RfControllerBase
from .setpoint import Setpoint

__all__ = ['IqPiController']


class IqPiController(RfControllerBase):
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
        if not ts_s > 0.0:
            raise ValueError(f'ts_s must be > 0, got {ts_s}')
        self.kp = float(kp)
        self.ki = float(ki)
        self.setpoint = setpoint
        self.ts_s = float(ts_s)
        self.drive_limit = float(drive_limit)
        self._arrays(setpoint, self.drive_limit)
        self.prm[kn.PI_KP] = self.kp
        self.prm[kn.PI_KITS] = self.ki * self.ts_s

    #: the compiled kind (llrf_controller.kernels.PI)
    kind = kn.PI

    @property
    def integrators(self) -> tuple[float, float]:
        """The integrator states (x_I, x_Q) [drive units]."""
        return float(self.st[kn.PI_XI]), float(self.st[kn.PI_XQ])

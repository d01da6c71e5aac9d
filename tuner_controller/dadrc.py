r"""Delayed-input ADRC (the "modified ADRC" for time-delay plants): the tuner ADRC whose ESO is
fed the applied voltage delayed by the actuator's delay.

Reference: S. Zhao and Z. Gao, "Modified active disturbance rejection control for time-delay
systems", ISA Transactions 53 (2014) 882-888: with a plant ``y' = f + b0 u(t - tau)`` the
ordinary ESO, fed ``u(t)``, is out of step with the measured ``y`` by ``tau`` and its
disturbance estimate carries the controller's own recent action; feeding the ESO ``u(t - tau)``
instead keeps the observer's model and the measurement synchronous, so that ``f_hat`` is the
disturbance again (the paper's own remedy for the delay of the tuner loop, its "open problem").

Model: ``d(detuning_hz)/dt = f + b0 V(t - D)``.  ESO state ``[det_hat, f_hat]`` [Hz, Hz/s], the
same matrices as :mod:`tuner_controller.adrc` (``l1 = 2 w_o``, ``l2 = w_o^2``), discretised
exactly at the tuner period with the delayed voltage split as the plant splits it
(:func:`tuner_controller.delaymodel.split_input_matrices`, ``D = (d + f) Ts``), in the
current-measurement form:

.. math::

    \hat x_k = A_d \hat x_{k-1} + B_e V_{k-2-d} + B_l V_{k-1-d} + B_y y_k, \qquad
    V_k = -(k_c \hat x_{k,0} + \hat x_{k,1}) / b_0 .

``V`` is the voltage actually applied (after the limits, feedforward included), kept in the
controller's history of applied voltages.  With ``D = 0`` it is :class:`~tuner_controller.adrc.
TunerAdrc` exactly (``B_e = 0``, ``B_l`` its voltage column).  ``D`` is the delay the
controller assumes (``tuner_node.delay_source``: the plant's ``piezo.delay_s`` or
``delay_value_s``).
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from virtual_cavity.control.eso import zoh

from . import kernels as kn
from .adrc import EsoLawBase
from .delaymodel import history_shift, push_applied, split_delay, split_input_matrices

__all__ = ['TunerDelayedAdrc']


class TunerDelayedAdrc(EsoLawBase):
    """ADRC with the delayed-input ESO (two-phase step: ``update``, ``commit``).

    Parameters
    ----------
    kc_rad_s : float
        Controller gain ``kc`` [rad/s].
    observer_pole_hz : float
        Both ESO poles at ``-2 pi observer_pole_hz`` [Hz].
    b0_hz_per_s_v : float
        Model input gain ``b0`` [Hz/s per V], > 0.
    ts_s : float
        Tuner period [s].
    delay_s : float
        The delay ``D`` the ESO assumes [s] (at most ``kernels.NBUF - 3`` tuner periods).
    """

    kind = kn.DADRC

    def __init__(self, kc_rad_s: float, observer_pole_hz: float, b0_hz_per_s_v: float,
                 ts_s: float, delay_s: float) -> None:
        self._eso(kc_rad_s, observer_pole_hz, b0_hz_per_s_v, ts_s)
        self.delay_s = float(delay_s)
        self.split = split_delay(self.delay_s, self.ts_s)
        a_d, b_e, b_l = split_input_matrices(self.a_o, self.b_o, self.ts_s, self.split.frac)
        self.a_d = a_d
        #: columns [V, detuning]: the V column is that of V[k-1-d] (late part of the period)
        self.b_d = b_l.copy()
        self.b_d[:, 1] = self._b_y()
        #: input column of V[k-2-d] (early part of the period)
        self.b_early = b_e[:, 0].copy()
        self.st = None
        self.bind(np.zeros(kn.PRM_SIZE), np.zeros(kn.ST_SIZE))

    def _b_y(self):
        """The measurement column: the ZOH of the ESO over the whole period (no delay)."""
        return zoh(self.a_o, self.b_o, self.ts_s)[1][:, 1]

    def bind(self, prm, st) -> None:
        """Write the ESO and the law into ``prm``; keep the state in ``st`` (it moves)."""
        prm[kn.FB] = kn.DADRC
        prm[kn.HIST] = 1.0
        prm[kn.AD:kn.AD + 4] = self.a_d.ravel()
        prm[kn.BD:kn.BD + 4] = self.b_d.ravel()
        prm[kn.EA:kn.EA + 2] = self.b_early
        prm[kn.K_DET] = self._k_det
        prm[kn.K_F] = self._k_f
        prm[kn.DLY] = float(self.split.whole)
        if self.st is not None:
            st[kn.X_HAT:kn.X_HAT + 2] = self.st[kn.X_HAT:kn.X_HAT + 2]
            st[kn.POS] = self.st[kn.POS]
            st[kn.BUF:] = self.st[kn.BUF:]
        self.prm, self.st = prm, st

    def reset(self) -> None:
        """Zero the ESO state and the history of applied voltages."""
        self.st[kn.X_HAT:kn.X_HAT + 2] = 0.0
        self.st[kn.POS] = 0.0
        self.st[kn.BUF:] = 0.0

    def update(self, detuning_hz: float) -> float:
        """ESO update with the detuning sample [Hz]; the requested voltage [V]."""
        return kn.dadrc_update(self.prm, self.st, float(detuning_hz))

    def commit(self, v_applied: float, v_requested: float) -> None:
        """Append the applied voltage [V] to the history (the ESO's delayed input)."""
        push_applied(self.st, v_applied)

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]:
        """``(c_y, c_u)`` at ``f_hz``: ``V_fb = c_y * detuning + c_u * V_applied``.

        ``M = (I - A_d / z)^-1``, ``K = [kc, 1] / b0``: ``c_y = -K M B_y``,
        ``c_u = -K M (B_e z^(-2-d) + B_l z^(-1-d))``, ``z = exp(j 2 pi f Ts)``.
        """
        z = cmath.exp(2j * math.pi * float(f_hz) * self.ts_s)
        km0, km1 = self._law_through_observer(z)
        d = self.split.whole
        bu0 = self.b_early[0] * z ** (-2 - d) + self.b_d[0, 0] * z ** (-1 - d)
        bu1 = self.b_early[1] * z ** (-2 - d) + self.b_d[1, 0] * z ** (-1 - d)
        c_y = -complex(km0 * self.b_d[0, 1] + km1 * self.b_d[1, 1])
        c_u = -(km0 * bu0 + km1 * bu1)
        return (c_y, complex(c_u))

    def lti(self):
        """``(A, B_y, B_u, C, D_y)`` of ``s_{k+1} = A s + B_y y_k + B_u u_k``,
        ``V_fb = C s + D_y y_k`` (``u_k`` the applied voltage); state ``[x_hat_{k-1},
        u_{k-1} .. u_{k-d-2}]``."""
        d = self.split.whole
        nh = d + 2
        kvec = np.array([[self._k_det, self._k_f]])
        shift, e1 = history_shift(nh)
        a = np.zeros((2 + nh, 2 + nh))
        a[:2, :2] = self.a_d
        a[:2, 2 + d] += self.b_d[:, 0]          # u_{k-1-d} = h_{d+1}
        a[:2, 2 + d + 1] += self.b_early        # u_{k-2-d} = h_{d+2}
        a[2:, 2:] = shift
        b_y = np.zeros((2 + nh, 1))
        b_y[:2, 0] = self.b_d[:, 1]
        b_u = np.zeros((2 + nh, 1))
        b_u[2:, :] = e1
        c = -kvec @ a[:2, :]
        d_y = float(-(kvec @ self.b_d[:, 1:2])[0, 0])
        return a, b_y, b_u, c, d_y

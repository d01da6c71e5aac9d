r"""Smith predictor PI of the tuner loop: the paper's PI (Eq. 1) closed around a delay-free
model of the piezo path.

Reference: O. J. M. Smith, "Closer control of loops with dead time", Chemical Engineering
Progress 53 (1957) 217-219; the discrete form as in K. J. Astrom and T. Hagglund, "Advanced
PID Control" (ISA, 2006), section 7.4 (dead-time compensation).

With the model ``G_m = k w_c / (s + w_c)`` of the quasi-static path, ``P_u`` its exact ZOH
form and ``P_d`` the same with the delay ``D`` (:class:`tuner_controller.delaymodel.
FirstOrderModel`), the PI acts on the predicted, delay-free detuning:

.. math::

    e_k = -(\Delta f_k + m_{u,k} - m_{d,k}), \qquad V_k = K_p e_k + x_k, \qquad
    x_{k+1} = x_k + K_i T_s e_k

with ``m_u = P_u V``, ``m_d = P_d V`` driven by the voltage actually applied (after the
limits, feedforward included).  When the model is right the delay leaves the characteristic
equation: ``1 + C P_u = 0`` instead of ``1 + C P_d = 0``, so the PI may be tuned as if there
were no delay; the price is that the disturbance is still seen ``D`` late and that the
model's error (here: the 20 modes) enters the loop.  Anti-windup: conditional integration as
:class:`~tuner_controller.pi.TunerPi`.  With ``D = 0`` it is the PI exactly.

The linear response: ``V_fb = -g(z) (y + (P_u - P_d) V)`` with ``g`` Eq. 1, i.e.
``c_y = -g``, ``c_u = -g (P_u - P_d)``; detuning to voltage ``-g / (1 + g (P_u - P_d))``.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from virtual_cavity.control.eq1 import eq1_frequency_response

from . import kernels as kn
from .delaymodel import (FirstOrderModel, delayed_model_rows, move_model_history,
                         push_applied, reset_model_history)
from .pi import PiLawBase

__all__ = ['TunerSmithPi']


class TunerSmithPi(PiLawBase):
    """Smith predictor PI (two-phase step: ``update``, ``commit``).

    Parameters
    ----------
    kp, ki, ts_s : float
        Gains [V/Hz], [V/(Hz s)] and tuner period [s], as :class:`~tuner_controller.pi.TunerPi`.
    model : FirstOrderModel
        The plant model with the assumed delay.
    """

    kind = kn.SMITH_PI

    def __init__(self, kp: float, ki: float, ts_s: float, model: FirstOrderModel) -> None:
        self.model = model
        super().__init__(kp, ki, ts_s)

    def bind(self, prm, st) -> None:
        """Write the gains and the model into ``prm``; keep the state in ``st`` (it moves)."""
        prm[kn.HIST] = 1.0
        self.model.bind(prm)
        if self.st is not None:
            move_model_history(self.st, st)
        super().bind(prm, st)

    def reset(self) -> None:
        """Zero the integrator, the model and the history."""
        super().reset()
        reset_model_history(self.st)

    def update(self, detuning_hz: float) -> float:
        """Requested voltage [V] for the detuning sample [Hz]."""
        return kn.smith_update(self.prm, self.st, float(detuning_hz))

    def commit(self, v_applied: float, v_requested: float) -> None:
        """Integrate (conditionally), append the applied voltage, advance the model."""
        kn.pi_commit(self.prm, self.st, float(v_applied), float(v_requested))
        push_applied(self.st, v_applied)
        kn.model_commit(self.prm, self.st)

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]:
        """``(c_y, c_u) = (-g, -g (P_u - P_d))`` at ``f_hz`` (module notes)."""
        z = cmath.exp(2j * math.pi * float(f_hz) * self.ts_s)
        g = complex(eq1_frequency_response(self.kp, self.ki, self.ts_s, float(f_hz)))
        p_u, p_d = self.model.responses(z)
        return (-g, -g * (p_u - p_d))

    def lti(self):
        """``(A, B_y, B_u, C, D_y)`` (as :meth:`TunerDelayedAdrc.lti`); state ``[x, m_u, m_d,
        u_{k-1} .. u_{k-d-1}]``."""
        m = self.model
        d = m.split.whole
        nh = d + 1
        n = 3 + nh
        kp, kits = self.kp, self.kits
        # e = -(y + m_u - m_d); V = kp e + x
        e_row = np.zeros((1, n))
        e_row[0, 1], e_row[0, 2] = -1.0, 1.0
        a = np.zeros((n, n))
        b_y = np.zeros((n, 1))
        b_u = np.zeros((n, 1))
        a[0, :] += kits * e_row[0]
        a[0, 0] += 1.0
        b_y[0, 0] = -kits
        a[1, 1] = m.a
        b_u[1, 0] = m.b
        delayed_model_rows(m, a, b_u, 2)
        c = kp * e_row
        c[0, 0] += 1.0
        return a, b_y, b_u, c, -kp

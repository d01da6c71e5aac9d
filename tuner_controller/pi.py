"""Tuner PI: the paper's Eq. 1 on the detuning [Hz] with a 0 Hz set point, output piezo [V].

Sign convention
---------------
The plant's quasi-static piezo path has a positive gain (a positive piezo voltage raises the
cavity frequency, i.e. the detuning ``f_cavity - f_RF``).  The loop is closed on the error
``e = r - y = 0 - detuning_hz``:

.. math::  V_k = K_p e_k + x_k, \\qquad x_{k+1} = x_k + K_i T_s e_k, \\qquad e_k = -\\Delta f_k

so ``V = -g(z) * detuning``: a positive detuning drives the piezo negative, which lowers the
detuning (negative feedback for a positive-gain path).  ``Kp`` is in V/Hz, ``Ki`` in V/(Hz s)
(paper: 0.55 and 20).

Anti-windup: when the applied voltage (feedback + feedforward, clipped to the piezo range by
the caller) differs from the requested one, the integrator is not advanced if that would drive
it further into the limit (conditional integration).
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.control.eq1 import eq1_frequency_response

from . import kernels as kn

__all__ = ['TunerPi', 'PiLawBase']


class PiLawBase:
    """The PI part of a tuner feedback law (:class:`TunerPi`, and the Smith predictor PI of
    :mod:`tuner_controller.smith`): Eq. 1's gains in ``prm``, its integrator and last error
    in ``st``.

    Parameters
    ----------
    kp, ki, ts_s : float
        Gains [V/Hz], [V/(Hz s)] and tuner period [s], as :class:`TunerPi`.
    """

    #: the compiled feedback kind (tuner_controller.kernels); set by the subclass
    kind: int

    def __init__(self, kp: float, ki: float, ts_s: float) -> None:
        #: Eq. 1's gains [V/Hz], [V/(Hz s)] and the tuner period [s]
        self.kp, self.ki, self.ts_s = float(kp), float(ki), float(ts_s)
        #: ``ki * ts_s``, the integrator's increment per Hz of error
        self.kits = self.ki * self.ts_s
        self.st = None
        self.bind(np.zeros(kn.PRM_SIZE), np.zeros(kn.ST_SIZE))

    def bind(self, prm, st) -> None:
        """Write the kind and the gains into ``prm`` and keep the state in ``st`` (the current
        state moves)."""
        prm[kn.FB] = self.kind
        prm[kn.PI_KP] = self.kp
        prm[kn.PI_KITS] = self.kits
        if self.st is not None:
            st[kn.PI_X:kn.PI_E + 1] = self.st[kn.PI_X:kn.PI_E + 1]
        self.prm, self.st = prm, st

    @property
    def integrator_v(self) -> float:
        """The integrator state x [V]."""
        return float(self.st[kn.PI_X])

    def reset(self) -> None:
        """Zero the integrator (and the remembered error)."""
        self.st[kn.PI_X:kn.PI_E + 1] = 0.0


class TunerPi(PiLawBase):
    """Discrete PI feedback law of the tuner loop (two-phase step: ``update`` then ``commit``).

    Parameters
    ----------
    kp : float
        Proportional gain [V/Hz].
    ki : float
        Integral gain [V/(Hz s)].
    ts_s : float
        Tuner sampling period [s] (``rate_divider * plant Ts``).

    Notes
    -----
    The state lives in the compiled tuner loop's arrays (:mod:`tuner_controller.kernels`);
    :class:`~tuner_controller.loop.TunerController` binds the law to its own arrays.
    """

    kind = kn.PI

    def update(self, detuning_hz: float) -> float:
        """Requested voltage [V] for the detuning sample ``detuning_hz`` [Hz] (state unchanged)."""
        return kn.pi_update(self.prm, self.st, float(detuning_hz))

    def commit(self, v_applied: float, v_requested: float) -> None:
        """Advance the integrator, unless the output is limited in the integrating direction.

        Parameters
        ----------
        v_applied : float
            Voltage actually output this sample (after the total was clipped) [V].
        v_requested : float
            Total voltage before clipping [V].
        """
        kn.pi_commit(self.prm, self.st, float(v_applied), float(v_requested))

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]:
        """Linear response ``(c_y, c_u)`` at ``f_hz``: ``V_fb = c_y * detuning + c_u * V_applied``.

        For the PI ``c_y = -g(exp(j 2 pi f Ts))`` and ``c_u = 0``.
        """
        return (-complex(eq1_frequency_response(self.kp, self.ki, self.ts_s, float(f_hz))), 0j)

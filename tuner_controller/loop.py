"""The tuner loop's output stage: feedback law + optional feedforward, clipped to the piezo range.

Per tuner sample ``k`` (period ``Ts``, called with the detuning of ``t_k``):

1. ``V_fb = feedback.update(detuning)`` (PI, ADRC, or 0 for the open loop);
2. ``V_req = V_fb + V_ff`` with ``V_ff`` the AFF output (if any);
3. ``V = clip(V_req, v_min, v_max)``, applied over ``[t_k, t_k + Ts)``;
4. ``feedback.commit(V, V_req)``: the PI integrates conditionally (anti-windup), the ADRC's ESO
   takes ``V`` as its input; ``V`` joins the history of applied voltages and the plant model of
   the delay-aware parts (Smith predictor, Kalman canceller) advances.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from . import kernels as kn
from .aff import AdaptiveFeedforward

__all__ = ['FeedbackLaw', 'OpenLoop', 'TunerController']


class FeedbackLaw(Protocol):
    """Two-phase feedback law of the tuner loop."""

    def reset(self) -> None:
        """Zero the law's state."""

    def update(self, detuning_hz: float) -> float: ...

    def commit(self, v_applied: float, v_requested: float) -> None: ...

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]: ...


class OpenLoop:
    """No feedback (algorithm 'none'): ``V_fb = 0``."""

    kind = kn.NONE

    def bind(self, prm, st) -> None:
        """No parameters, no state."""
        prm[kn.FB] = kn.NONE

    def reset(self) -> None:
        """Nothing to reset."""

    def update(self, detuning_hz: float) -> float:
        """Always 0 V."""
        return 0.0

    def commit(self, v_applied: float, v_requested: float) -> None:
        """Nothing to remember."""

    def frequency_response(self, f_hz: float) -> tuple[complex, complex]:
        """``(0, 0)``: no feedback."""
        return (0j, 0j)


class TunerController:
    """Feedback + feedforward + output limits; ``step(t_s, detuning_hz) -> piezo_v``.

    Parameters
    ----------
    feedback : FeedbackLaw
        The feedback law (:class:`~tuner_controller.pi.TunerPi`,
        :class:`~tuner_controller.adrc.TunerAdrc` or :class:`OpenLoop`).
    feedforward : AdaptiveFeedforward, KalmanCanceller or None
        Added to the feedback output before the limits.
    v_min, v_max : float
        Output limits [V].
    ts_s : float
        Tuner period [s] (for information).
    enable_s : float
        Time at which the loop closes [s]: before it the output is 0 V and neither the feedback
        law nor the feedforward is stepped (they start from their reset state at ``enable_s``).
    """

    def __init__(self, feedback: FeedbackLaw, feedforward: AdaptiveFeedforward | None,
                 v_min: float, v_max: float, ts_s: float, enable_s: float = 0.0) -> None:
        if not v_max > v_min:
            raise ValueError(f'v_max ({v_max}) must be above v_min ({v_min})')
        self.feedback = feedback
        self.feedforward = feedforward
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.ts_s = float(ts_s)
        #: the loop closes at this time [s]; before it: 0 V and no state update
        self.enable_s = float(enable_s)
        #: the path estimate the AFF uses [Hz/V] (None without AFF); set by make_controller
        self.aff_path_hz_per_v: complex | None = None
        #: parameters and state of the compiled step (tuner_controller.kernels), shared with
        #: the feedback law and the feedforward
        self.prm = np.zeros(kn.PRM_SIZE)
        self.st = np.zeros(kn.ST_SIZE)
        self.prm[kn.V_MIN] = self.v_min
        self.prm[kn.V_MAX] = self.v_max
        self.prm[kn.ENABLE_S] = self.enable_s
        feedback.bind(self.prm, self.st)
        if feedforward is not None:
            feedforward.bind(self.prm, self.st)

    def reset(self) -> None:
        """Reset the feedback law, the feedforward and the history of applied voltages."""
        self.feedback.reset()
        if self.feedforward is not None:
            self.feedforward.reset()
        self.st[kn.POS:] = 0.0

    def step(self, t_s: float, detuning_hz: float) -> float:
        """One tuner sample: detuning at ``t_s`` -> piezo voltage.

        Parameters
        ----------
        t_s : float
            Time of the sample [s].
        detuning_hz : float
            Measured detuning f_cavity - f_RF [Hz].

        Returns
        -------
        float
            The piezo voltage command [V]: feedback plus feedforward within [v_min, v_max]; 0
            before ``enable_s``.
        """
        return kn.tuner_step(self.prm, self.st, float(t_s), float(detuning_hz))

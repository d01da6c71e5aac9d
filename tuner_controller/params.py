"""Typed parameters of the tuner controller (SI units, unit in every name): the ``tuner_node``
section of the files in ``config/``, validated once by :mod:`virtual_cavity.sim.config`."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TunerParams:
    """Resonance (piezo) loop.  Input detuning in Hz, output piezo voltage in V.

    Attributes
    ----------
    algorithm : str
        'pi', 'adrc', 'none' (open loop), 'dadrc' (delayed-input ESO), 'smith_pi' (Smith predictor).
    feedforward : str
        'aff' (LMS), 'kalman' (Kalman narrowband canceller) or 'none'.
    rate_divider : int
        The tuner runs every rate_divider RF samples.
    enable_s : float
        The tuner loop closes at this time [s]; before it the controller is idle and outputs 0 V (CW
        start-up: the field is ramped with the motor pre-tune, then the piezo loop closes).
    kp : float
        Proportional gain of the PI (the paper's Eq. 1 form) on the detuning [V/Hz].
    ki : float
        PI integral gain [V/(Hz s)].
    observer_pole_hz : float
        ADRC: first-order ESO poles at -2 pi observer_pole_hz [Hz] (paper: 50 Hz, l1 = 628, l2 =
        98696).
    adrc_kc_rad_s : float
        ADRC closed-loop (controller) gain [rad/s].
    b0_source : str
        ADRC b0: 'plant' (high-frequency gain of the piezo path, Hz/s per V) or 'paper' (the paper's
        3.5714e-5 read as 1/b with detuning in rad/s; see docs/model.md) or 'value'.
    b0_value_hz_per_s_v : float
        The b0 when ``b0_source`` is 'value' [Hz/s/V].
    aff_line_hz : float
        Frequency of the line the adaptive feedforward (filtered-x LMS) or the Kalman canceller
        cancels [Hz].
    aff_gain : float
        LMS step size [1].
    aff_path_auto : bool
        Derive the phase of the piezo-to-detuning path at the line from the plant model and the
        feedback law (else ``aff_path_phase_deg``).
    aff_path_phase_deg : float
        Phase of the piezo-to-detuning path at the line when not derived [deg].
    aff_path_gain_hz_per_v : float
        Gain of that path [Hz/V].
    v_min : float
        Lower output limit [V] (the plant clips as well).
    v_max : float
        Upper output limit [V].
    delay_source : str
        The delay assumed by dadrc, smith_pi and kalman: 'plant' (piezo.delay_s) or 'value' [s].
    delay_value_s : float
        The delay assumed when ``delay_source`` is 'value' [s].
    kalman_q_ratio : float
        Kalman canceller (at aff_line_hz): process over measurement noise variance per period [1].
    """
    algorithm: str = 'pi'
    feedforward: str = 'none'
    rate_divider: int = 1
    enable_s: float = 0.0
    kp: float = 0.55
    ki: float = 20.0
    observer_pole_hz: float = 50.0
    adrc_kc_rad_s: float = 314.16
    b0_source: str = 'plant'
    b0_value_hz_per_s_v: float = 0.0
    aff_line_hz: float = 80.0
    aff_gain: float = 0.1
    aff_path_auto: bool = True
    aff_path_phase_deg: float = 0.0
    aff_path_gain_hz_per_v: float = 1.0
    v_min: float = -200.0
    v_max: float = 200.0
    delay_source: str = 'plant'
    delay_value_s: float = 0.0
    kalman_q_ratio: float = 1.0e-6

"""Typed parameters of the tuner controller (SI units, unit in every name): the ``tuner_node``
section of the files in ``config/``, validated once by :mod:`virtual_cavity.sim.config`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from virtual_cavity.paramspec import param, when

#: the algorithms of the ADRC gains
ADRC_ALGS = ('adrc', 'dadrc')
#: where the gains of each algorithm and feedforward are used
PI = when(algorithm=('pi', 'smith_pi'))
ADRC = when(algorithm=ADRC_ALGS)
AFF = when(feedforward='aff')
AFF_GIVEN = when(feedforward='aff', aff_path_auto=False)
#: the controllers that assume a delay (delay_source)
DELAY_AWARE = (when(algorithm=('dadrc', 'smith_pi')), when(feedforward='kalman'))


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
    algorithm: Literal['pi', 'adrc', 'none', 'dadrc', 'smith_pi'] = param(
        'pi', '-', text="tuner feedback: 'pi', 'adrc', 'none', 'dadrc' or 'smith_pi'")
    feedforward: Literal['aff', 'none', 'kalman'] = param(
        'none', '-', text="feedforward: 'aff' (LMS), 'kalman' or 'none'")
    rate_divider: int = param(1, 'RF samples', 1, 100000, 'the tuner runs every N RF samples')
    enable_s: float = param(0.0, 's', 0.0, 1e6, 'the tuner loop closes at this time (0 V before)')
    kp: float = param(0.55, 'V/Hz', 0.0, 100.0, 'PI proportional gain', live=True, used=PI)
    ki: float = param(20.0, 'V/(Hz s)', 0.0, 1e5, 'PI integral gain', live=True, used=PI)
    observer_pole_hz: float = param(50.0, 'Hz', 0.1, 1e5, 'ADRC observer bandwidth', live=True,
                                    used=ADRC)
    adrc_kc_rad_s: float = param(314.16, 'rad/s', 0.0, 1e6, 'ADRC closed-loop bandwidth',
                                 live=True, used=ADRC)
    b0_source: Literal['plant', 'paper', 'value'] = param(
        'plant', '-', text="ADRC b0: 'plant', 'paper' or 'value'", used=ADRC)
    b0_value_hz_per_s_v: float = param(0.0, 'Hz/(s V)', 0.0, 1e12, "ADRC b0 when b0_source is "
                                       "'value' (> 0 then)", used=when(algorithm=ADRC_ALGS,
                                                                       b0_source='value'))
    aff_line_hz: float = param(80.0, 'Hz', 0.1, 1e4, 'line frequency of the feedforward (below '
                               'the tuner Nyquist)', used=when(feedforward=('aff', 'kalman')))
    aff_gain: float = param(0.1, '1', 0.0, 10.0, 'adaptation gain of the LMS feedforward',
                            live=True, used=AFF)
    aff_path_auto: bool = param(True, '-', text='derive the feedforward path from the plant '
                                'model', used=AFF)
    aff_path_phase_deg: float = param(0.0, 'deg', -360.0, 360.0, 'feedforward path phase '
                                      '(aff_path_auto false)', used=AFF_GIVEN)
    aff_path_gain_hz_per_v: float = param(1.0, 'Hz/V', 1e-6, 1e3, 'feedforward path gain '
                                          '(aff_path_auto false)', used=AFF_GIVEN)
    v_min: float = param(-200.0, 'V', -1e9, 1e9, 'lower output limit (-1e9: none)')
    v_max: float = param(200.0, 'V', -1e9, 1e9, 'upper output limit (above v_min; 1e9: none)')
    delay_source: Literal['plant', 'value'] = param(
        'plant', '-', text="delay assumed by dadrc, smith_pi, kalman: 'plant' or 'value'",
        used=DELAY_AWARE)
    delay_value_s: float = param(0.0, 's', 0.0, 0.01, "assumed delay when delay_source is "
                                 "'value'", used=tuple(a | when(delay_source='value')
                                                       for a in DELAY_AWARE))
    kalman_q_ratio: float = param(1.0e-6, '1', 1e-15, 1.0, 'Kalman canceller: process over '
                                  'measurement noise per period', live=True,
                                  used=when(feedforward='kalman'))

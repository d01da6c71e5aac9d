"""Typed parameter sets of the plant (SI units, unit in every name).

The controllers' parameters are their packages' own (``llrf_controller.params.LlrfParams``,
``tuner_controller.params.TunerParams``); a whole scenario (plant, controllers, run) is
:class:`virtual_cavity.sim.scenario.Scenario`.

These dataclasses are the only place defaults live.  They are filled from the YAML files in
``config/`` by :mod:`virtual_cavity.sim.config`, which validates every value once, at the edge;
code that receives one of these objects may trust it.

Nested dataclasses map to nested YAML mappings (ROS 2 parameter-file form flattens them to
dotted names such as ``electrical.ql``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from virtual_cavity.paramspec import param, when

# The 4 modes listed in the paper (Table 2) followed by 16 modes that the paper does not list.
# omega_n is read as rad/s (see docs/model.md, "Mechanical modes").  The 16 unlisted modes are
# spread between 250 Hz and 1 kHz; their Lorentz couplings are a calibration to the paper's
# "about 600 Hz at 9 MV" (docs/model.md), their piezo couplings are small and of alternating
# sign (non-collocated actuator).
_PAPER_OMEGA = [262.0, 589.0, 1079.0, 1216.0]
_PAPER_ZETA = [0.0025, 0.0045, 0.0036, 0.0047]
_PAPER_KL = [0.5, 0.5, 0.5, 0.5]
_PAPER_KP = [-0.008, 0.048, -0.052, 0.038]

_EXTRA_F_HZ = [250.0, 280.0, 315.0, 350.0, 390.0, 430.0, 475.0, 520.0,
               570.0, 620.0, 680.0, 740.0, 800.0, 865.0, 930.0, 1000.0]
_EXTRA_ZETA = [0.004, 0.005, 0.004, 0.006, 0.005, 0.004, 0.006, 0.005,
               0.004, 0.006, 0.005, 0.004, 0.006, 0.005, 0.004, 0.006]
# Sum of all 20 Lorentz couplings = 7.980 Hz/(MV/m)^2 -> 600 Hz at 9 MV over 1.038 m.
_EXTRA_KL = [0.37386] * 16
_EXTRA_KP = [0.01, -0.01, 0.01, -0.01, 0.01, -0.01, 0.01, -0.01,
             0.01, -0.01, 0.01, -0.01, 0.01, -0.01, 0.01, -0.01]


DEFAULT_OMEGA_RAD_S = _PAPER_OMEGA + [round(2.0 * math.pi * f, 3) for f in _EXTRA_F_HZ]


@dataclass
class ElectricalParams:
    """Baseband cavity: dV/dt = (-w_half + i 2 pi detuning_hz) V + B0 u + R_L w_half I_beam.

    Attributes
    ----------
    f_rf_hz : float
        RF frequency [Hz].
    q0 : float
        Unloaded quality factor at low field [1].
    ql : float
        Loaded quality factor [1].
    r_over_q_ohm : float
        R/Q [Ohm] in the convention of ``r_over_q_convention``.
    r_over_q_convention : str
        'linac' (V^2 / (w W), TESLA 1036 Ohm) or 'circuit' (V^2 / (2 w W), TESLA 518 Ohm).
    length_m : float
        Active length used for the gradient E = abs(V) / length_m [m] (9 cells x lambda/2).
    coupler_ratio : float
        Coupler transformation ratio m [1]: the line-side drive current u enters as u / m.
    detuning_offset_hz : float
        Static detuning set by the slow (motor) tuner [Hz], added to everything else.
    pretune_field_v : float
        The motor tuner pre-tunes the cavity so that the static Lorentz detuning at this field [V]
        is cancelled (0 = no pre-tune).  See docs/model.md "Static Lorentz detuning".
    q0_slope_field_mv_m : float
        Medium-field Q-slope [MV/m]: 1/Q0(E) = (1/q0) (1 + (E / q0_slope_field_mv_m)^2) (q0 is the
        low-field value; 0 = no Q-slope).
    """
    f_rf_hz: float = param(1.3e9, 'Hz', 1e7, 1e11, 'RF frequency')
    q0: float = param(5.0e10, '1', 1e5, 1e12, 'unloaded quality factor Q0 (low field)')
    ql: float = param(2.0e7, '1', 1e5, 1e9, 'loaded quality factor QL (below Q0)')
    r_over_q_ohm: float = param(900.0, 'Ohm', 1.0, 1e4, 'R/Q of the accelerating mode')
    r_over_q_convention: Literal['linac', 'circuit'] = param(
        'linac', '-', text="convention of R/Q: 'linac' (V^2/(w W)) or 'circuit' (V^2/(2 w W))")
    length_m: float = param(1.038, 'm', 0.01, 10.0, 'active length for the gradient E = |V| / '
                            'length')
    coupler_ratio: float = param(368.0, '1', 1.0, 1e5, 'coupler transformation ratio m (B0 = '
                                 'R_L w_half / m)')
    detuning_offset_hz: float = param(0.0, 'Hz', -1e5, 1e5, 'static detuning of the motor tuner')
    pretune_field_v: float = param(9.0e6, 'V', 0.0, 1e8, 'field whose static Lorentz detuning '
                                   'the motor tuner cancels (0 = no pre-tune)')
    q0_slope_field_mv_m: float = param(0.0, 'MV/m', 1.0, 1e3, 'Q-slope field: 1/Q0(E) = (1/q0)'
                                       '(1 + (E/this)^2) (0 = none)', off=0.0)


@dataclass
class MechanicsParams:
    """N second-order mechanical modes, each a detuning contribution in Hz.

    Attributes
    ----------
    omega_n_rad_s : list of float
        Natural angular frequency of each mode [rad/s].
    damping_ratio : list of float
        Damping ratio of each mode [1].
    lorentz_hz_per_mv_m2 : list of float
        Lorentz coupling KL of each mode [Hz/(MV/m)^2] (static response -KL E^2).
    piezo_hz_per_v : list of float
        Piezo coupling KP of each mode [Hz/V].
    microphonics_weight : list of float
        Relative weight of the microphonics force on each mode (the total is scaled to
        microphonics.rms_hz).  Default: the paper's 4 "main" modes only, equal force.
    """
    omega_n_rad_s: list[float] = param(lambda: list(DEFAULT_OMEGA_RAD_S), 'rad/s', 1.0, 1e6,
                                       'natural angular frequency of each mechanical mode '
                                       '(omega * ts_s < 0.5)')
    damping_ratio: list[float] = param(lambda: _PAPER_ZETA + _EXTRA_ZETA, '1', 1e-6, 0.99,
                                       'damping ratio of each mode (underdamped)')
    lorentz_hz_per_mv_m2: list[float] = param(lambda: _PAPER_KL + _EXTRA_KL, 'Hz/(MV/m)^2',
                                              -100.0, 100.0, 'Lorentz-force coupling of each '
                                              'mode')
    piezo_hz_per_v: list[float] = param(lambda: _PAPER_KP + _EXTRA_KP, 'Hz/V', -1e3, 1e3,
                                        'piezo coupling of each mode')
    microphonics_weight: list[float] = param(lambda: [1.0] * 4 + [0.0] * 16, '1', 0.0, 1e3,
                                             'relative microphonics force on each mode')


@dataclass
class PiezoParams:
    """Saclay-style piezo tuner: transport delay, optional lag, voltage limits, quasi-static path.

    Attributes
    ----------
    delay_s : float
        Transport delay of the actuator [s].
    lag_s : float
        Time constant of an optional first-order lag of the actuator [s] (0 = none).
    v_min : float
        Lower voltage limit [V] (commands are clipped and counted).
    v_max : float
        Upper voltage limit [V].
    static_hz_per_v : float
        Static gain of the quasi-static piezo path G(s) = static_hz_per_v / (1 + s / (2 pi
        corner_hz)) [Hz/V]; 0 disables it.
    corner_hz : float
        Corner frequency of the quasi-static path [Hz].
    """
    delay_s: float = param(114e-6, 's', 0.0, 0.01, 'transport delay of the piezo actuator')
    lag_s: float = param(0.0, 's', 0.0, 0.1, 'first-order lag of the actuator (0 = none)')
    v_min: float = param(-200.0, 'V', -1e9, 1e9, 'lower voltage limit of the piezo (-1e9: none)')
    v_max: float = param(200.0, 'V', -1e9, 1e9, 'upper voltage limit of the piezo (above v_min; '
                         '1e9: none)')
    static_hz_per_v: float = param(4.0, 'Hz/V', 0.0, 1e3, 'quasi-static piezo path gain (0 = '
                                   'none)')
    corner_hz: float = param(177.3, 'Hz', 0.01, 1e5, 'corner of the quasi-static piezo path '
                             '(0: only without a gain)', off=0.0)


@dataclass
class MicrophonicsParams:
    """Microphonics: seeded white noise into the modes plus a sinusoidal line, or a replayed recording.

    Attributes
    ----------
    enabled : bool
        Microphonics on.
    source : str
        'model' (seeded noise into the modes + line) or 'bag' (replay the microphonics part of a
        recorded run, /cavity/detuning_parts y, so that different controllers face the identical
        perturbation).
    bag_path : str
        The recording to replay when source is 'bag' (a bag directory written by vcav run).
    rms_hz : float
        RMS of the open-loop random detuning [Hz] (Gaussian; 3 sigma = 5.1 Hz).
    line_hz : float
        Frequency of the sinusoidal line added to the detuning [Hz].
    line_amplitude_hz : float
        Amplitude of the line [Hz] (0 = none).
    line_phase_deg : float
        Phase of the line at t = 0 [deg].
    """
    enabled: bool = param(True, '-', text='microphonics on')
    source: Literal['model', 'bag'] = param('model', '-', text="'model' (seeded noise and line) "
                                            "or 'bag' (replay a recorded run)")
    bag_path: str = param('', '-', text="recording replayed when source is 'bag'",
                          used=when(source='bag'))
    rms_hz: float = param(1.7, 'Hz', 0.0, 1e3, 'RMS of the random open-loop detuning')
    line_hz: float = param(80.0, 'Hz', 0.0, 1e4, 'frequency of the sinusoidal line')
    line_amplitude_hz: float = param(2.0, 'Hz', 0.0, 1e3, 'amplitude of the line (0 = none)')
    line_phase_deg: float = param(0.0, 'deg', -360.0, 360.0, 'phase of the line')


@dataclass
class AmplifierParams:
    """RF amplifier (klystron/IOT/SSA) between the controller and the cavity.

    Default: a CW solid-state amplifier of 3.8 kW saturated output (docs/model.md "RF
    amplifier"): Rapp AM/AM curve of smoothness 2, 1 MHz bandwidth, one sample of loop latency.

    Attributes
    ----------
    bandwidth_hz : float
        First-order bandwidth (-3 dB) [Hz]; 0 = ideal.  The low pass's end-of-step value is
        applied over the whole step (half a sample ahead of the continuous filter at kHz
        bandwidths; docs/model.md "RF amplifier").
    saturation_power_w : float
        Saturated output power [W] of the forward wave (the asymptote of the AM/AM curve); sets the
        drive magnitude of saturation from the coupler (0 = use ``saturation``).
    saturation : float
        Drive magnitude of saturation [drive units], used when saturation_power_w is 0; 0 = none.
    rapp_smoothness : float
        AM/AM curve: Rapp |y| = |x| / (1 + (|x|/sat)^(2p))^(1/(2p)) with p = rapp_smoothness; 0 =
        sat tanh(|x|/sat).
    latency_samples : int
        Loop latency: whole samples between the controller's answer and its effect.
    """
    bandwidth_hz: float = param(1.0e6, 'Hz', 1e3, 1e9, 'first-order bandwidth of the amplifier '
                                '(0 = ideal)', off=0.0)
    saturation_power_w: float = param(3800.0, 'W', 1.0, 1e7, 'saturated forward power (0 = use '
                                      'saturation)', off=0.0)
    saturation: float = param(0.0, 'drive units', 1e-3, 1e3, 'drive magnitude of saturation (0 '
                              '= none)', off=0.0)
    rapp_smoothness: float = param(2.0, '1', 0.1, 100.0, 'Rapp AM/AM smoothness p (0 = tanh '
                                   'curve)', off=0.0)
    latency_samples: int = param(1, 'samples', 0, 1000, 'loop latency between the answer and '
                                 'its effect')


@dataclass
class BeamParams:
    """Beam current: a DC current switched on at ``on_s`` and off at ``off_s``.

    Attributes
    ----------
    current_a : float
        DC beam current [A] (the RF component is twice it); 0 = no beam.
    on_s : float
        Time the beam is switched on [s].
    off_s : float
        Time the beam is switched off [s] (0 = never).
    phase_deg : float
        Beam phase relative to the cavity field [deg] (180 = on crest: the RF current opposes
        the field, the beam is accelerated and takes power from it; 0 decelerates the beam).
    """
    current_a: float = param(0.0, 'A', 0.0, 1.0, 'beam current (0 = no beam)')
    on_s: float = param(0.0, 's', 0.0, 1e6, 'beam on at this time')
    off_s: float = param(0.0, 's', 0.0, 1e6, 'beam off at this time (0 = never)')
    phase_deg: float = param(180.0, 'deg', -360.0, 360.0, 'beam phase relative to the field (180 '
                             '= on crest, accelerated)')


@dataclass
class QuenchParams:
    """Quench: once the gradient has been at or above ``field_mv_m`` for ``dwell_s``, 1/Q0 rises
    linearly to 1/q0_quenched within ``time_s`` and stays there (docs/model.md "Quench").

    Attributes
    ----------
    field_mv_m : float
        Quench gradient [MV/m] (0 = no quench).
    dwell_s : float
        Time the gradient must stay at or above field_mv_m before the quench starts [s].
    time_s : float
        Collapse time of Q0 [s] (0 = at once).
    q0_quenched : float
        Q0 of the quenched cavity (a normal-conducting zone) [1].
    """
    field_mv_m: float = param(0.0, 'MV/m', 0.1, 100.0, 'quench gradient (0 = no quench)',
                              off=0.0)
    dwell_s: float = param(0.0, 's', 0.0, 1e6, 'time at or above the quench gradient before the '
                           'quench')
    time_s: float = param(1.0e-3, 's', 0.0, 10.0, 'collapse time of Q0')
    q0_quenched: float = param(1.0e7, '1', 1e3, 1e12, 'Q0 of the quenched cavity (not above q0)')


#: the measurement chain's parameters act unless it is ideal
MEASURED = when(ideal=False)


@dataclass
class MeasurementParams:
    """The LLRF's front end: how the controllers measure the cavity (docs/model.md,
    "Measurement chain").

    The receivers add white noise to the probe, forward and reflected signals (relative to the
    channel's level at the nominal operating point: the field ``reference_field_v`` on
    resonance), the forward and reflected couplers mix the two waves (forward_m = a F + b R,
    reflected_m = c F + d R: the calibration errors), an optional ADC quantises every channel,
    and the LLRF computes the detuning and the half bandwidth from the measured probe and
    forward with the cavity equation, low-passed by ``detuning_filter_hz``.

    Attributes
    ----------
    ideal : bool
        True: the controllers get the plant's truth (no noise, no errors; the tuner gets the
        true detuning): the paper's idealised reading.
    reference_field_v : float
        The field of the nominal operating point [V], to which the noise levels refer.
    probe_noise_rel_rms : float
        RMS of the probe receiver's complex noise per sample, relative to the probe's level
        at the operating point [1] (-150 dBc/Hz over 50 kHz: 7.07e-6).
    forward_noise_rel_rms, reflected_noise_rel_rms : float
        The same for the forward and reflected receivers [1] (-140 dBc/Hz: 2.24e-5).
    adc_bits : int
        ADC resolution of every channel [bits] (0 = no quantisation); full scale
        ``adc_headroom`` x the channel's level at the operating point.
    adc_headroom : float
        ADC full scale over the channel's level at the operating point [1].
    cal_a_mag, cal_a_deg, cal_b_mag, cal_b_deg : float
        Forward coupler: forward_m = a F + b R, a and b as magnitude [1] and phase [deg].
    cal_c_mag, cal_c_deg, cal_d_mag, cal_d_deg : float
        Reflected coupler: reflected_m = c F + d R.
    detuning_filter_hz : float
        Corner of the first-order low pass of the detuning and half-bandwidth estimates [Hz]
        (0 = none).
    min_field_v : float
        Below this measured field [V] the estimates hold their last value (0 before).
    """
    ideal: bool = param(False, '-', text="true: the controllers get the plant's truth (no "
                        "receivers, no estimator)")
    reference_field_v: float = param(9.0e6, 'V', 1e5, 1e8, 'the field of the operating point '
                                     'the noise levels refer to', used=MEASURED)
    probe_noise_rel_rms: float = param(7.07e-6, '1', 0.0, 0.1, 'probe receiver noise, complex '
                                       'RMS per sample relative to the probe level',
                                       used=MEASURED)
    forward_noise_rel_rms: float = param(2.24e-5, '1', 0.0, 0.1, 'forward receiver noise '
                                         '(relative RMS)', used=MEASURED)
    reflected_noise_rel_rms: float = param(2.24e-5, '1', 0.0, 0.1, 'reflected receiver noise '
                                           '(relative RMS)', used=MEASURED)
    adc_bits: int = param(0, 'bits', 0, 32, 'ADC resolution (0 = none)', used=MEASURED)
    adc_headroom: float = param(1.5, '1', 1.0, 10.0, 'ADC full scale over the operating level',
                                used=MEASURED)
    cal_a_mag: float = param(1.02, '1', 0.5, 2.0, 'forward coupler: gain a of F (forward_m = a '
                             'F + b R)', used=MEASURED)
    cal_a_deg: float = param(1.5, 'deg', -180.0, 180.0, 'phase of a', used=MEASURED)
    cal_b_mag: float = param(0.05, '1', 0.0, 0.5, 'forward coupler: leak b of R', used=MEASURED)
    cal_b_deg: float = param(30.0, 'deg', -180.0, 180.0, 'phase of b', used=MEASURED)
    cal_c_mag: float = param(0.05, '1', 0.0, 0.5, 'reflected coupler: leak c of F (reflected_m '
                             '= c F + d R)', used=MEASURED)
    cal_c_deg: float = param(-120.0, 'deg', -180.0, 180.0, 'phase of c', used=MEASURED)
    cal_d_mag: float = param(0.97, '1', 0.5, 2.0, 'reflected coupler: gain d of R', used=MEASURED)
    cal_d_deg: float = param(-2.0, 'deg', -180.0, 180.0, 'phase of d', used=MEASURED)
    detuning_filter_hz: float = param(1.0e4, 'Hz', 0.0, 5e4, 'low pass of the detuning and '
                                      'half-bandwidth estimates (0 = none; below the Nyquist '
                                      'frequency)', used=MEASURED)
    min_field_v: float = param(5.0e5, 'V', 0.0, 1e8, 'below this measured field the estimates '
                               'hold', used=MEASURED)


@dataclass
class PlantParams:
    """The plant: sample time and every part of the virtual cavity.

    Attributes
    ----------
    ts_s : float
        Sample time [s].
    electrical : ElectricalParams
        The cavity.
    mechanics : MechanicsParams
        The mechanical modes.
    piezo : PiezoParams
        The piezo actuator.
    microphonics : MicrophonicsParams
        The microphonics.
    amplifier : AmplifierParams
        The RF amplifier.
    beam : BeamParams
        The beam.
    quench : QuenchParams
        The quench model.
    measurement : MeasurementParams
        The LLRF's front end (what the controllers measure).
    """
    ts_s: float = param(1e-5, 's', 1e-8, 1e-3, 'RF sample period of the plant and the RF loop')
    electrical: ElectricalParams = field(default_factory=ElectricalParams)
    mechanics: MechanicsParams = field(default_factory=MechanicsParams)
    piezo: PiezoParams = field(default_factory=PiezoParams)
    microphonics: MicrophonicsParams = field(default_factory=MicrophonicsParams)
    amplifier: AmplifierParams = field(default_factory=AmplifierParams)
    beam: BeamParams = field(default_factory=BeamParams)
    quench: QuenchParams = field(default_factory=QuenchParams)
    measurement: MeasurementParams = field(default_factory=MeasurementParams)

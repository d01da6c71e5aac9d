"""What every parameter of the nodes is: its unit, its meaning, its range, and whether it may be
changed while a run goes on.  The ROS 2 nodes declare their parameters with these
(``ParameterDescriptor``: ``ros2 param describe``); :func:`info` is the one place to look up.

Keys are the dotted parameter names as a node sees them: the shared plant and run parameters
(``electrical.ql``, ``run.seed``, ...), the controllers' own (``llrf_node`` / ``tuner_node``
sections: ``kp``, ...) and the nodes' runtime parameters (``reply_timeout_s``, ...).

Ranges follow the checks of :func:`virtual_cavity.sim.config.validate` (``lo``/``hi`` inclusive,
None = unbounded; ``lo_open`` marks a bound the value must exceed, e.g. > 0).  A parameter is
``live`` when a node applies a new value during a run (the controllers' gains and set point, at
the next step boundary, recorded); every other parameter shaped what the node built at start
and a change is refused with the reason.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ParamInfo:
    """Unit, meaning, range and liveness of one parameter."""
    unit: str
    text: str
    lo: float | None = None
    hi: float | None = None
    #: the value must be above ``lo`` (the range shows the closed hull)
    lo_open: bool = False
    #: the value must be below ``hi``
    hi_open: bool = False
    #: a node applies a change during a run
    live: bool = False

    def range_text(self) -> str:
        """'> 0', '0 .. 1 (exclusive)', '>= 0', '' (no bound)."""
        if self.lo is None and self.hi is None:
            return ''
        if self.hi is None:
            return f'{">" if self.lo_open else ">="} {self.lo:g}'
        if self.lo is None:
            return f'{"<" if self.hi_open else "<="} {self.hi:g}'
        lo = '(' if self.lo_open else '['
        hi = ')' if self.hi_open else ']'
        return f'{lo}{self.lo:g}, {self.hi:g}{hi}'


def _p(unit, text, live=False):            # > 0
    return ParamInfo(unit, text, 0.0, None, lo_open=True, live=live)


def _n(unit, text, live=False):            # >= 0
    return ParamInfo(unit, text, 0.0, None, live=live)


def _a(unit, text, live=False):            # any value
    return ParamInfo(unit, text, live=live)


#: the shared section ('/**'): plant, run, scenario
SHARED = {
    'ts_s': ParamInfo('s', 'RF sample period of the plant and the RF loop', 0.0, 1e-3,
                      lo_open=True),
    'electrical.f_rf_hz': _p('Hz', 'RF frequency'),
    'electrical.q0': _p('1', 'unloaded quality factor Q0 (low field)'),
    'electrical.ql': _p('1', 'loaded quality factor QL (below Q0)'),
    'electrical.r_over_q_ohm': _p('Ohm', 'R/Q of the accelerating mode'),
    'electrical.r_over_q_convention': _a('-', "convention of R/Q: 'linac' (V^2/(w W)) or "
                                         "'circuit' (V^2/(2 w W))"),
    'electrical.length_m': _p('m', 'active length for the gradient E = |V| / length'),
    'electrical.coupler_ratio': _p('1', 'coupler transformation ratio m (B0 = R_L w_half / m)'),
    'electrical.detuning_offset_hz': _a('Hz', 'static detuning of the motor tuner'),
    'electrical.pretune_field_v': _n('V', 'field whose static Lorentz detuning the motor tuner '
                                     'cancels (0 = no pre-tune)'),
    'electrical.q0_slope_field_mv_m': _n('MV/m', 'Q-slope field: 1/Q0(E) = (1/q0)(1 + (E/this)^2) '
                                         '(0 = none)'),
    'mechanics.omega_n_rad_s': _a('rad/s', 'natural angular frequency of each mechanical mode '
                                  '(> 0, omega * ts_s < 0.5)'),
    'mechanics.damping_ratio': _a('1', 'damping ratio of each mode, in (0, 1)'),
    'mechanics.lorentz_hz_per_mv_m2': _a('Hz/(MV/m)^2', 'Lorentz-force coupling of each mode'),
    'mechanics.piezo_hz_per_v': _a('Hz/V', 'piezo coupling of each mode'),
    'mechanics.microphonics_weight': _a('1', 'relative microphonics force on each mode (>= 0)'),
    'piezo.delay_s': _n('s', 'transport delay of the piezo actuator'),
    'piezo.lag_s': _n('s', 'first-order lag of the actuator (0 = none)'),
    'piezo.v_min': _a('V', 'lower voltage limit of the piezo'),
    'piezo.v_max': _a('V', 'upper voltage limit of the piezo (above v_min)'),
    'piezo.static_hz_per_v': _n('Hz/V', 'quasi-static piezo path gain (0 = none)'),
    'piezo.corner_hz': _n('Hz', 'corner of the quasi-static piezo path (> 0 with a gain)'),
    'microphonics.enabled': _a('-', 'microphonics on'),
    'microphonics.source': _a('-', "'model' (seeded noise and line) or 'bag' (replay a recorded "
                              'run)'),
    'microphonics.bag_path': _a('-', "recording replayed when source is 'bag'"),
    'microphonics.rms_hz': _n('Hz', 'RMS of the random open-loop detuning'),
    'microphonics.line_hz': _n('Hz', 'frequency of the sinusoidal line'),
    'microphonics.line_amplitude_hz': _n('Hz', 'amplitude of the line (0 = none)'),
    'microphonics.line_phase_deg': _a('deg', 'phase of the line'),
    'amplifier.bandwidth_hz': _n('Hz', 'first-order bandwidth of the amplifier (0 = ideal)'),
    'amplifier.saturation_power_w': _n('W', 'saturated forward power (0 = use saturation)'),
    'amplifier.saturation': _n('drive units', 'drive magnitude of saturation (0 = none)'),
    'amplifier.rapp_smoothness': _n('1', 'Rapp AM/AM smoothness p (0 = tanh curve)'),
    'amplifier.latency_samples': _n('samples', 'loop latency between the answer and its effect'),
    'beam.current_a': _n('A', 'beam current (0 = no beam)'),
    'beam.on_s': _n('s', 'beam on at this time'),
    'beam.off_s': _n('s', 'beam off at this time (0 = never)'),
    'beam.phase_deg': _a('deg', 'beam phase relative to the field (180 = on crest)'),
    'quench.field_mv_m': _n('MV/m', 'quench gradient (0 = no quench)'),
    'quench.dwell_s': _n('s', 'time at or above the quench gradient before the quench'),
    'quench.time_s': _n('s', 'collapse time of Q0'),
    'quench.q0_quenched': _p('1', 'Q0 of the quenched cavity (not above q0)'),
    'run.seed': _a('-', 'seed of the microphonics'),
    'run.duration_s': _p('s', 'simulated duration of the run'),
    'run.settle_s': _n('s', 'start of the metrics window'),
    'run.divergence_field_factor': _p('1', '|V| above this x the set point stops the run as '
                                      'unstable'),
    'run.divergence_detuning_hz': _p('Hz', '|detuning| above this stops the run as unstable'),
    'run.saturation_limit_s': _n('s', 'piezo at its limits for longer (in 3 x this) is unstable '
                                 '(0 = off)'),
    'scenario.name': _a('-', 'scenario name'),
    'scenario.description': _a('-', 'scenario description'),
}

#: the llrf_node section (LlrfParams)
LLRF = {
    'algorithm': _a('-', "RF controller: 'pi' or 'adrc'"),
    'setpoint_v': _n('V', 'field set point (amplitude)', live=True),
    'setpoint_phase_deg': _a('deg', 'set point phase', live=True),
    'setpoint_ramp_s': _n('s', 'set point ramp from 0 (0 = step)'),
    'setpoint_ramp_shape': _a('-', "'cosine' or 'linear' ramp"),
    'kp': _n('drive units/V', 'PI proportional gain (Eq. 1)', live=True),
    'ki': _n('drive units/(V s)', 'PI integral gain (Eq. 1)', live=True),
    'observer_pole_hz': _p('Hz', 'ADRC observer bandwidth (all four poles)', live=True),
    'adrc_kp_rad_s': _a('rad/s', 'ADRC gain matrix Kp, row-major [k11, k12, k21, k22]',
                        live=True),
    'b0_per_s': _n('V/s per drive unit', 'ADRC B0 (0 = from the plant)', live=True),
    'drive_limit': _n('drive units', 'drive magnitude limit (0 = none)'),
    'quench_detector': _a('-', 'quench detector on (switches the drive off)'),
    'quench_ql_ratio': ParamInfo('1', 'quench detector trips below this x the nominal QL',
                                 0.0, 1.0, lo_open=True, hi_open=True),
    'quench_filter_s': _n('s', 'time constant of the quench estimate'),
    'quench_min_field_rel': _n('1', 'quench estimate only above this fraction of the set point'),
}

#: the tuner_node section (TunerParams)
TUNER = {
    'algorithm': _a('-', "tuner feedback: 'pi', 'adrc', 'none', 'dadrc' or 'smith_pi'"),
    'feedforward': _a('-', "feedforward: 'aff' (LMS), 'kalman' or 'none'"),
    'rate_divider': ParamInfo('RF samples', 'the tuner runs every N RF samples', 1.0, None),
    'enable_s': _n('s', 'the tuner loop closes at this time (0 V before)'),
    'kp': _n('V/Hz', 'PI proportional gain', live=True),
    'ki': _n('V/(Hz s)', 'PI integral gain', live=True),
    'observer_pole_hz': _p('Hz', 'ADRC observer bandwidth', live=True),
    'adrc_kc_rad_s': _n('rad/s', 'ADRC closed-loop bandwidth', live=True),
    'b0_source': _a('-', "ADRC b0: 'plant', 'paper' or 'value'"),
    'b0_value_hz_per_s_v': _n('Hz/(s V)', "ADRC b0 when b0_source is 'value' (> 0 then)"),
    'aff_line_hz': _p('Hz', 'line frequency of the feedforward (below the tuner Nyquist)'),
    'aff_gain': _n('1', 'adaptation gain of the LMS feedforward', live=True),
    'aff_path_auto': _a('-', 'derive the feedforward path from the plant model'),
    'aff_path_phase_deg': _a('deg', 'feedforward path phase (aff_path_auto false)'),
    'aff_path_gain_hz_per_v': _p('Hz/V', 'feedforward path gain (aff_path_auto false)'),
    'v_min': _a('V', 'lower output limit'),
    'v_max': _a('V', 'upper output limit (above v_min)'),
    'delay_source': _a('-', "delay assumed by dadrc, smith_pi, kalman: 'plant' or 'value'"),
    'delay_value_s': _n('s', "assumed delay when delay_source is 'value'"),
    'kalman_q_ratio': _p('1', 'Kalman canceller: process over measurement noise per period',
                         live=True),
}

#: the runtime parameters of the controller nodes (common_node.ControllerNode.OWN)
CONTROLLER_RUNTIME = {
    'idle_timeout_s': _n('s', 'exit when no sample came for this long (0 = never)'),
    'start_timeout_s': _n('s', 'exit when no first sample within this (0 = wait forever)'),
    'latest_only': _a('-', 'answer only the newest queued sample (the real-time mode)'),
    'parameter_schedule_file': _a('-', 'JSON [[k, {name: value}], ...]: live parameters set '
                                  'from step k (a replay of a recording with sets)'),
    'rt_priority': _n('1', 'SCHED_FIFO priority of every thread of the node (0 = not asked; '
                      'the real-time mode: one below the cavity loop)'),
}

#: the runtime parameters of the cavity node (cavity_node.OWN_PARAMETERS; its docstring)
CAVITY_RUNTIME = {
    'controllers': _a('-', "roles whose answers are awaited: llrf, tuner ('none' = open loop)"),
    'tuner_rate_divider': ParamInfo('RF samples', 'the tuner answers every Nth sample', 1.0, None),
    'reply_timeout_s': _p('s', 'wall-clock wait for the answers of one step'),
    'discovery_timeout_s': _p('s', 'wall-clock wait for the controllers to be discovered'),
    'discovery_settle_s': _n('s', 'watch this long for a second publisher on a reply topic'),
    'resend_s': _n('s', 're-publish the current sample after this without an answer (0 = never)'),
    'clock_every': _n('steps', 'publish /clock every N steps (0 = never)'),
    'real_time_factor': _n('1', 'pace simulated time to this x wall time (0 = flat out)'),
    'check_every': ParamInfo('steps', 'divergence check period', 1.0, None),
    'out_dir': _a('-', 'directory for series.npz and cavity_run.json'),
    'linger_s': _n('s', "stay up after 'finished' so that it reaches everyone"),
    'recorder': _a('-', 'a recorder_node takes part (acknowledgement handshake)'),
    'recorder_window': ParamInfo('steps', 'at most 2 x this many steps unacknowledged', 1.0, None),
    'tuner_lead_steps': ParamInfo('steps', 'steps the plant may run ahead of the tuner (-1 = the '
                                  'piezo delay)', -1.0, None),
    'tuner_batch_steps': _n('steps', 'detuning samples in bursts of N steps (0 = auto)'),
    'bag': _a('-', 'record the run into this bag directory'),
    'bag_compression': _a('-', "chunk compression: '', 'zstd', 'lz4'"),
    'bag_analysis_topics': _a('-', 'record forward, reflected and detuning parts too'),
    'bag_block_steps': ParamInfo('steps', 'steps handed to the bag writer per block', 1.0, None),
    'provenance_file': _a('-', "JSON file of the bag's run_provenance record"),
    'abort_reason_file': _a('-', 'reason of a stop by the orchestrator'),
    'real_time': _a('-', 'the real-time mode (plant and RF loop at wall-clock pace)'),
    'rt_block_steps': ParamInfo('steps', 'real-time mode: steps per block', 1.0, None),
    'monitor_every': _n('steps', 'real-time mode: live-view period (0 = never)'),
    'rt_priority': _n('1', 'real-time mode: SCHED_FIFO priority (0 = not asked)'),
    'rt_mlock': _a('-', 'real-time mode: mlockall'),
    'scenario_file': _a('-', "real-time mode: the run's parameter file"),
}

#: the runtime parameters of the player node (player_node.OWN_PARAMETERS; its docstring)
PLAYER_RUNTIME = {
    'bag': _a('-', 'the recording to play'),
    'into': _a('-', 'controller roles that answer (llrf, tuner)'),
    'tuner_rate_divider': ParamInfo('RF samples', 'the tuner answers every Nth sample', 1.0, None),
    'reply_timeout_s': _p('s', 'wall-clock wait for an answer'),
    'discovery_timeout_s': _p('s', 'wall-clock wait for the answering nodes'),
    'resend_s': _n('s', 're-publish the current input after this without an answer (0 = never)'),
    'real_time_factor': _n('1', 'pace simulated time to this x wall time (0 = flat out)'),
    'recorder': _a('-', "wait for a recorder_node's acknowledgements"),
    'recorder_window': ParamInfo('steps', 'at most 2 x this many steps unacknowledged', 1.0, None),
    'linger_s': _n('s', "stay up after 'finished' so that it reaches everyone"),
    'out_dir': _a('-', 'directory for player_run.json'),
    'record_bag': _a('-', 'record the replay into this bag directory'),
    'bag_block_steps': ParamInfo('steps', 'steps handed to the bag writer per block', 1.0, None),
    'provenance_file': _a('-', "JSON file of the new bag's run_provenance record"),
    'abort_reason_file': _a('-', 'reason of a stop by the orchestrator'),
}

#: the runtime parameters of the recorder node (recorder_node.OWN_PARAMETERS; its docstring)
RECORDER_RUNTIME = {
    'bag': _a('-', 'bag directory to create'),
    'topics': _a('-', "topics to record ('all': the contract's)"),
    'tuner_rate_divider': _n('RF samples', '/tuner/piezo every N steps (0 = from params_file)'),
    'clock_every': _n('steps', '/clock every N steps (0 = none expected)'),
    'params_file': _a('-', 'resolved parameter file of the run (Ts, provenance)'),
    'provenance_file': _a('-', "JSON file of the bag's run_provenance record"),
    'ts_s': _n('s', 'sample period when neither file gives it'),
    'engine': _a('-', "engine name in the bag's provenance"),
    'abort_reason_file': _a('-', 'reason of a stop by the orchestrator'),
    'ack_every': ParamInfo('steps', 'acknowledge every N complete steps', 1.0, None),
    'batch_s': _n('s', 'while messages arrive, take them every batch_s'),
    'idle_timeout_s': _n('s', "finalise as 'failed' after this without a message (0 = never)"),
    'start_timeout_s': _n('s', 'the same before the first message (0 = wait forever)'),
    'drain_s': _n('s', "after 'finished': take messages until idle this long"),
    'nice': _n('1', 'raise the niceness of every thread by this much'),
    'sched_idle': _a('-', 'run every thread under SCHED_IDLE'),
    'extra_topics': _a('-', 'record these foreign topics instead'),
    'extra_ready_file': _a('-', 'written once every extra topic is subscribed and matched'),
}

#: the tables of each section a node reads
SECTIONS = {'/**': SHARED, 'llrf_node': LLRF, 'tuner_node': TUNER}


def info(section: str, name: str) -> ParamInfo | None:
    """The ParamInfo of ``name`` in ``section`` ('/**', 'llrf_node', 'tuner_node',
    'controller', 'cavity_node', 'player_node' or 'recorder_node' for the runtime
    parameters), None when unknown."""
    table = {'controller': CONTROLLER_RUNTIME, 'cavity_node': CAVITY_RUNTIME,
             'player_node': PLAYER_RUNTIME, 'recorder_node': RECORDER_RUNTIME}.get(section)
    if table is None:
        table = SECTIONS.get(section, {})
    return table.get(name)


def live_names(section: str) -> tuple[str, ...]:
    """The parameters of ``section`` a node applies during a run."""
    return tuple(k for k, v in SECTIONS.get(section, {}).items() if v.live)

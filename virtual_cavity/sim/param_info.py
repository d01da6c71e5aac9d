"""What every parameter of the nodes is: its unit, its meaning, its range, and whether it may be
changed while a run goes on.  The ROS 2 nodes declare their parameters with these
(``ParameterDescriptor``: ``ros2 param describe``); :func:`info` is the one place to look up.

Keys are the dotted parameter names as a node sees them: the shared plant and run parameters
(``electrical.ql``, ``run.seed``, ...), the controllers' own (``llrf_node`` / ``tuner_node``
sections: ``kp``, ...) and the nodes' runtime parameters (``reply_timeout_s``, ...).

The tables of the scenario parameters (:data:`SHARED`, :data:`LLRF`, :data:`TUNER`) are
generated from the declarations of the parameter classes (:func:`virtual_cavity.paramspec.param`
next to each field: unit, range, meaning, liveness), which the validation of
:mod:`virtual_cavity.sim.config` uses as well; ``docs/parameters.md`` is :func:`markdown`
(``python -m virtual_cavity.sim.param_info > docs/parameters.md``, a test compares).  The tables
of the nodes' runtime parameters are written here (``lo``/``hi`` inclusive, None = unbounded;
``lo_open`` marks a bound the value must exceed, e.g. > 0).  A parameter is ``live`` when a node
applies a new value during a run (the controllers' gains and set point, at the next step
boundary, recorded); every other parameter shaped what the node built at start and a change is
refused with the reason.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity import paramspec as PS
from virtual_cavity.model.params import PlantParams
from virtual_cavity.sim.scenario import RunParams, Scenario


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
    #: the range as the validation states it (a declared parameter: '0 or 1e3 .. 1e9')
    range: str = ''

    def range_text(self) -> str:
        """'> 0', '0 .. 1 (exclusive)', '>= 0', '' (no bound)."""
        if self.range:
            return self.range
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


def _from_spec(spec: PS.Spec) -> ParamInfo:
    lo, hi = spec.hull()
    return ParamInfo(spec.unit, spec.text, lo, hi, live=spec.live, range=spec.range_text())


def _table(cls: type, prefix: str = '') -> dict[str, ParamInfo]:
    """{dotted name: ParamInfo} of every declared parameter of ``cls``."""
    out = {}
    for name, _owner, f in PS.walk(cls):
        spec = f.metadata.get(PS.KEY)
        if spec is None:
            raise TypeError(f'{cls.__name__}.{name} is not declared with paramspec.param')
        out[prefix + name] = _from_spec(spec)
    return out


def _scenario_meta() -> dict[str, ParamInfo]:
    """'scenario.name', 'scenario.description' (fields of Scenario)."""
    return {f'scenario.{f.name}': _from_spec(f.metadata[PS.KEY])
            for f in dataclasses.fields(Scenario) if f.name in ('name', 'description')}


#: the shared section ('/**'): plant, run, scenario
SHARED = {**_table(PlantParams), **_table(RunParams, 'run.'), **_scenario_meta()}

#: the llrf_node section (LlrfParams)
LLRF = _table(LlrfParams)

#: the tuner_node section (TunerParams)
TUNER = _table(TunerParams)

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


def _default_text(f: dataclasses.Field) -> str:
    if f.default_factory is not dataclasses.MISSING:
        v = f.default_factory()
        return f'{len(v)} values' if len(v) > 4 else '[' + ', '.join(PS.num(x) for x in v) + ']'
    v = f.default
    if isinstance(v, str):
        return v or "''"
    return PS.num(v)


def _rows(cls: type, prefix: str) -> list[str]:
    rows = []
    for name, owner, f in PS.walk(cls):
        spec: PS.Spec = f.metadata[PS.KEY]
        allowed = PS.choices(owner, f.name)
        rng = ', '.join(allowed) if allowed else spec.range_text()
        unit = '' if spec.unit == '-' else spec.unit
        used = '; '.join(', '.join(f'{k} {" or ".join(PS.num(x) if not isinstance(x, str) else x for x in vals)}'
                                   for k, vals in alt.items()) for alt in spec.used)
        rows.append(f'| `{prefix}{name}` | {_default_text(f)} | {unit} | {rng} | '
                    f'{"yes" if spec.live else ""} | {used} | {spec.text.replace("|", "&#124;")} |')
    return rows


def markdown() -> str:
    """``docs/parameters.md``: every scenario parameter with its default, unit, allowed range or
    choices, liveness, where it is used and its meaning (generated from the declarations)."""
    head = ('| key | default | unit | allowed | live | used with | meaning |\n'
            '|---|---|---|---|---|---|---|')
    parts = [
        '# Parameters',
        '',
        '<!-- generated by `python -m virtual_cavity.sim.param_info > docs/parameters.md` from the',
        '     declarations of the parameter classes (virtual_cavity.paramspec.param);',
        '     test/test_param_spec.py checks that this file is what it generates -->',
        '',
        'Every parameter of a scenario, as the files in `config/` and `--set` name it.  A value',
        'outside its range is refused before anything runs (exit 2, one line naming the file, the',
        'key, the unit and the range: `config/s.yaml: /**.piezo.delay_s = 114: expected seconds in',
        '0 .. 0.01`).  "0 or a .. b": 0 means off, none or derived (the meaning says which).',
        'The ranges are physical plausibility (a TESLA-like SRF cavity and its controllers, with',
        'room for mistuning), not stability: a gain in range may still make the loop unstable,',
        'which the run then reports.  A voltage limit of +-1e9 V stands for "no limit" (the',
        "paper's linear runs).  Conditions between parameters (v_min < v_max, QL < Q0, a mode below",
        'the Nyquist frequency, a delay the delay-aware tuners can hold) are checked as well.',
        '"live": `ros2 param set` applies it during a run (docs/distributed.md).  "used with": the',
        'choices of its section under which it has an effect; a parameter given otherwise (in a',
        'scenario file or by `--set`) draws a warning naming it (`vcav run --strict`: an error).',
        '',
        '## Shared (`/**`): the plant and the run',
        '', head, *_rows(PlantParams, '/**.'), *_rows(RunParams, '/**.run.'),
        '',
        '## `llrf_node`: the RF controller',
        '', head, *_rows(LlrfParams, 'llrf_node.'),
        '',
        '## `tuner_node`: the tuner controller',
        '', head, *_rows(TunerParams, 'tuner_node.'),
        '',
    ]
    return '\n'.join(parts)


if __name__ == '__main__':
    print(markdown(), end='')

"""What every parameter of the nodes is: its unit, its meaning, its range, and whether it may be
changed while a run goes on.  The ROS 2 nodes declare their parameters with these
(``ParameterDescriptor``: ``ros2 param describe``); :func:`info` is the one place to look up.

Keys are the dotted parameter names as a node sees them: the shared plant and run parameters
(``electrical.ql``, ``run.seed``, ...), the controllers' own (``llrf_node`` / ``tuner_node``
sections: ``kp``, ...) and the nodes' runtime parameters (``reply_timeout_s``, ...).

Every table is generated from the declarations of the parameter classes
(:func:`virtual_cavity.paramspec.param` next to each field: unit, range, meaning, liveness):
the scenario's (:data:`SHARED`, :data:`LLRF`, :data:`TUNER`), which the validation of
:mod:`virtual_cavity.sim.config` uses as well, and the nodes' runtime parameters
(:mod:`virtual_cavity.sim.node_params`, whose defaults and checks the nodes use);
``docs/parameters.md`` is :func:`markdown` (``python -m virtual_cavity.sim.param_info >
docs/parameters.md``, a test compares).  No range is written here.  A parameter is ``live``
when a node applies a new value during a run (the controllers' gains and set point, at the next
step boundary, recorded); every other parameter shaped what the node built at start and a
change is refused with the reason.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity import paramspec as PS
from virtual_cavity.model.params import PlantParams
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.cryomodule import CryomoduleParams
from virtual_cavity.sim.scenario import RunParams, Scenario


@dataclass(frozen=True)
class ParamInfo:
    """Unit, meaning, range and liveness of one parameter (:func:`_from_spec` of its
    declaration)."""
    unit: str
    text: str
    #: the closed range of the allowed values (None = unbounded): the ROS 2 descriptor's
    lo: float | None = None
    hi: float | None = None
    #: a node applies a change during a run
    live: bool = False
    #: the range as the validation states it ('0 or 1e3 .. 1e9'; '' = none)
    range: str = ''

    def range_text(self) -> str:
        """'0.001 .. 1e6', '0 or 1e3 .. 1e9', '' (no bound)."""
        return self.range


def _from_spec(spec: PS.Spec) -> ParamInfo:
    lo, hi = spec.hull()
    return ParamInfo(spec.unit, spec.text, lo, hi, live=spec.live, range=spec.range_text())


def table(cls: type, prefix: str = '') -> dict[str, ParamInfo]:
    """{dotted name: ParamInfo} of every declared parameter of the dataclass ``cls`` (nested
    dataclasses followed), ``prefix`` before each name."""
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
SHARED = {**table(PlantParams), **table(RunParams, 'run.'), **_scenario_meta()}

#: the llrf_node section (LlrfParams)
LLRF = table(LlrfParams)

#: the tuner_node section (TunerParams)
TUNER = table(TunerParams)

#: the runtime parameters of the controller nodes (common_node.ControllerNode)
CONTROLLER_RUNTIME = table(NP.ControllerNodeParams)

#: the runtime parameters of the cavity node (cavity_master.CavityNode)
CAVITY_RUNTIME = table(NP.CavityNodeParams)

#: the runtime parameters of the player node (player_node.PlayerNode)
PLAYER_RUNTIME = table(NP.PlayerNodeParams)

#: the runtime parameters of the recorder node (recorder_node.RecorderNode)
RECORDER_RUNTIME = table(NP.RecorderNodeParams)

#: the runtime parameters of the epics node (epics_node.EpicsNode)
EPICS_RUNTIME = table(NP.EpicsNodeParams)

#: (title in docs/parameters.md, declaration) of the nodes' runtime parameters
RUNTIME_TABLES = (('`llrf_node`, `tuner_node` (the controllers)', NP.ControllerNodeParams),
                  ('`cavity_node`', NP.CavityNodeParams), ('`player_node`', NP.PlayerNodeParams),
                  ('`recorder_node`', NP.RecorderNodeParams), ('`epics_node`', NP.EpicsNodeParams),
                  ('`cryomodule_node` (a cryomodule over ROS 2; each cavity\'s node: its cavity '
                   'file)', NP.CryomoduleNodeParams),
                  ('`cryomodule_controllers` (one node serving every controller of a cryomodule; '
                   "each controller's: its cavity file)", NP.ControllersNodeParams))

#: the tables of each section a node reads
SECTIONS = {'/**': SHARED, 'llrf_node': LLRF, 'tuner_node': TUNER}


def info(section: str, name: str) -> ParamInfo | None:
    """The ParamInfo of ``name`` in ``section`` ('/**', 'llrf_node', 'tuner_node',
    'controller', 'cavity_node', 'player_node', 'recorder_node' or 'epics_node' for the
    runtime parameters), None when unknown."""
    table = {'controller': CONTROLLER_RUNTIME, 'cavity_node': CAVITY_RUNTIME,
             'player_node': PLAYER_RUNTIME, 'recorder_node': RECORDER_RUNTIME,
             'epics_node': EPICS_RUNTIME}.get(section)
    if table is None:
        table = SECTIONS.get(section, {})
    return table.get(name)


def live_names(section: str) -> tuple[str, ...]:
    """The parameters of ``section`` a node applies during a run."""
    return tuple(k for k, v in SECTIONS.get(section, {}).items() if v.live)


def _default_text(f: dataclasses.Field) -> str:
    if f.default_factory is not dataclasses.MISSING:
        v = f.default_factory()
        return f'{len(v)} values' if len(v) > 4 else '[' + ', '.join(
            repr(x) if isinstance(x, str) else PS.num(x) for x in v) + ']'
    v = f.default
    if isinstance(v, str):
        return v or "''"
    return PS.num(v)


def _rows(cls: type, prefix: str, runtime: bool = False) -> list[str]:
    """The table rows of ``cls``'s parameters (``runtime``: without the live and used
    columns)."""
    rows = []
    for name, owner, f in PS.walk(cls):
        spec: PS.Spec = f.metadata[PS.KEY]
        allowed = PS.choices(owner, f.name)
        rng = ', '.join(allowed) if allowed else spec.range_text()
        unit = '' if spec.unit == '-' else spec.unit
        used = '; '.join(', '.join(f'{k} {" or ".join(PS.num(x) if not isinstance(x, str) else x for x in vals)}'
                                   for k, vals in alt.items()) for alt in spec.used)
        live = '' if runtime else f' {"yes" if spec.live else ""} | {used} |'
        rows.append(f'| `{prefix}{name}` | {_default_text(f)} | {unit} | {rng} |{live} '
                    f'{spec.text.replace("|", "&#124;")} |')
    return rows


def markdown() -> str:
    """``docs/parameters.md``: every scenario parameter with its default, unit, allowed range or
    choices, liveness, where it is used and its meaning (generated from the declarations)."""
    head = ('| key | default | unit | allowed | live | used with | meaning |\n'
            '|---|---|---|---|---|---|---|')
    runtime_head = '| name | default | unit | allowed | meaning |\n|---|---|---|---|---|'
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
        '"live": `ros2 param set` applies it during a run (docs/distributed.md); write a double with a',
        'dot, `ros2 param set /llrf_node kp 1.0e-5`: ros2cli reads the value as YAML 1.1, where `1e-5`',
        "is the string '1e-5', which rclpy refuses for a double parameter (\"Wrong parameter type\")",
        "before a node's callbacks see it.  The nodes take such a string that reads as a number for a",
        'double parameter (a pre-set callback, with a warning in their log), so `1e-5` works too.',
        '"used with": the',
        'choices of its section under which it has an effect; a parameter given otherwise (in a',
        'scenario file or by `--set`) draws a warning naming it (`vcav run --strict`: an error).',
        '',
        '## Shared (`/**`): the plant and the run',
        '', head, *_rows(PlantParams, '/**.'), *_rows(RunParams, '/**.run.'),
        '',
        '## `/**.cryomodule`: the cavities of a cryomodule',
        '',
        'Only in a cryomodule file (`config/cryomodule.yaml`, docs/cryomodule.md); `--set',
        'cryomodule.NAME=VALUE` with `vcav run cryomodule`.',
        '', head, *_rows(CryomoduleParams, '/**.cryomodule.'),
        '',
        '## `llrf_node`: the RF controller',
        '', head, *_rows(LlrfParams, 'llrf_node.'),
        '',
        '## `tuner_node`: the tuner controller',
        '', head, *_rows(TunerParams, 'tuner_node.'),
        '',
        "## The nodes' runtime parameters",
        '',
        'How a node runs, not what it simulates: `vcav run` and `vcav replay` set them, a node',
        'started by hand takes them as `-p NAME:=VALUE`.  Each is checked at start against its',
        'range (the node exits with status 2 naming it); none is live.  Declared in',
        '`virtual_cavity/sim/node_params.py`, with the longer meaning of each.',
        *(x for title, cls in RUNTIME_TABLES for x in (
            '', f'### {title}', '', runtime_head, *_rows(cls, '', runtime=True))),
        '',
    ]
    return '\n'.join(parts)


if __name__ == '__main__':
    print(markdown(), end='')

"""Load and validate the YAML configuration (ROS 2 parameter-file form) into typed dataclasses.

File layout (every file is a valid ``--params-file`` for the nodes)::

    /**:                      # shared: the plant model and run parameters, known to every node
      ros__parameters:
        ts_s: 1.0e-5
        electrical: {ql: 2.0e7, ...}     # PlantParams sub-mappings
        mechanics: {...}
        piezo: {...}
        microphonics: {...}
        amplifier: {...}
        beam: {...}
        run: {seed: 1, duration_s: 0.5, ...}
        scenario: {name: "5", description: "..."}
    llrf_node:
      ros__parameters: {algorithm: adrc, ...}   # LlrfParams fields
    tuner_node:
      ros__parameters: {algorithm: pi, feedforward: aff, ...}   # TunerParams fields

A scenario is read on top of the packaged ``plant.yaml``: the plant file gives every plant value,
the scenario file the controllers and any plant override.  Every value is checked once, here: an
unknown key, a wrong type, a missing or non-physical value is a :class:`ConfigError` that names
the file and the key (and the allowed values where there is a choice).
"""
from __future__ import annotations

import dataclasses
import math
import sys
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity import paramspec as PS
from virtual_cavity.model import params as P
from virtual_cavity.sim.scenario import RunParams, Scenario
from virtual_cavity.storage.layout import load_yaml

#: node sections a parameter file may contain
NODE_SECTIONS = ('/**', 'cavity_node', 'llrf_node', 'tuner_node', 'recorder_node', 'player_node')
#: keys every ROS node accepts and we ignore
_ROS_KEYS = {'use_sim_time', 'start_type_description_service', 'qos_overrides'}
#: packaged scenario files not named scenario*.yaml (a cryomodule: virtual_cavity.sim.cryomodule)
OTHER_SCENARIOS = ('cryomodule', 'cryomodule_realtime')
#: ConfigError without a value
_NO_VALUE = object()



class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or non-physical.

    ``str()`` is ``'SOURCE: KEY: MESSAGE'``, or with the offending ``value`` ``'SOURCE: KEY =
    VALUE: MESSAGE'`` (``config/s.yaml: /**.piezo.delay_s = 114: expected seconds in 0 ..
    0.01``).
    """

    def __init__(self, source: str, key: str, message: str, value: Any = _NO_VALUE):
        key = str(key) if str(key).strip() else repr(str(key))  # an empty key is shown as ''
        self.source, self.key, self.message, self.value = source, key, message, value
        shown = key if value is _NO_VALUE else f'{key} = {_show(value)}'
        super().__init__(f'{source}: {shown}: {message}')


def _show(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(_show(x) for x in v) + ']'
    if isinstance(v, (int, float)):
        return PS.num(v)
    return repr(v)


def _choices_table() -> dict[tuple[str, str], tuple]:
    """{(dataclass name, field): allowed values} of every ``Literal`` field of a scenario."""
    out = {}
    for cls in (P.PlantParams, *(c for _, c in _SECTION_CLASSES)):
        for _name, owner, f in PS.walk(cls):
            allowed = PS.choices(owner, f.name)
            if allowed:
                out[(owner.__name__, f.name)] = allowed
    return out


#: the dataclass of each controller section and of the run ('/**.run')
_SECTION_CLASSES = (('llrf_node', LlrfParams), ('tuner_node', TunerParams), ('/**.run', RunParams))

#: allowed values of the string choices, by (dataclass, field): derived from the ``Literal``
#: annotations of the parameter classes (virtual_cavity.paramspec)
CHOICES = _choices_table()


def config_dir() -> Path:
    """Directory holding the packaged YAML files (source tree, pip prefix or ament share)."""
    here = Path(__file__).resolve().parent      # virtual_cavity/sim
    candidates = [here.parent.parent / 'config',
                  Path(sys.prefix) / 'share' / 'virtual_cavity' / 'config']
    try:  # a colcon install on a ROS 2 system
        # local: the ament index exists only on a ROS 2 install (optional)
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('virtual_cavity')) / 'config')
    except Exception:  # noqa: BLE001 - ament index absent or package not in it
        pass
    for c in candidates:
        if (c / 'plant.yaml').is_file():
            return c
    raise FileNotFoundError('cannot find the virtual_cavity config directory (plant.yaml); '
                            f'looked in: {", ".join(str(c) for c in candidates)}')


def scenario_path(scenario: str | int | Path) -> Path:
    """Resolve a scenario given as a number 1-5, a packaged name (``scenario5``, with or without
    ``.yaml``) or a path to a YAML file."""
    s = str(scenario)
    packaged = sorted(x.stem for x in config_dir().glob('scenario*.yaml'))
    numbers = ', '.join(sorted((n[len('scenario'):] for n in packaged if n[len('scenario'):].isdigit()),
                               key=int))
    if s.isdigit():
        p = config_dir() / f'scenario{s}.yaml'
        if not p.is_file():
            raise ConfigError(s, 'scenario', f'no packaged scenario {s} (have: {numbers})')
        return p
    p = Path(s)
    if p.is_file():
        return p
    for q in (config_dir() / s, config_dir() / f'{s}.yaml', config_dir() / f'scenario_{s}.yaml'):
        if (q.name.startswith('scenario') or q.stem in OTHER_SCENARIOS) and q.is_file():
            return q
    named = ', '.join([n[len('scenario_'):] for n in packaged if n.startswith('scenario_')]
                      + list(OTHER_SCENARIOS))
    raise ConfigError(s, 'scenario', f'no such file (give a packaged scenario, {numbers}'
                      + (f', {named}' if named else '') + ', by number or name, or a path to a '
                      'YAML file)')


# --------------------------------------------------------------------------------------------
# reading files


def read_param_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read a ROS 2 parameter file; return {section: nested parameter mapping}."""
    src = str(path)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(src, '<file>', f'cannot read: {e.strerror or e}') from None
    try:
        doc = load_yaml(text)
    except yaml.YAMLError as e:
        raise ConfigError(src, '<file>', f'not valid YAML: {e}') from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(src, '<top level>', 'expected a mapping of node names '
                          f'({", ".join(NODE_SECTIONS)})')
    out: dict[str, dict[str, Any]] = {}
    for node, body in doc.items():
        node_s = str(node)
        if node_s not in NODE_SECTIONS:
            raise ConfigError(src, node_s, 'unknown node section (allowed: '
                              + ', '.join(NODE_SECTIONS) + ')')
        if not isinstance(body, dict) or set(body) != {'ros__parameters'}:
            raise ConfigError(src, node_s, "expected exactly one key 'ros__parameters'")
        prm = body['ros__parameters'] or {}
        if not isinstance(prm, dict):
            raise ConfigError(src, f'{node_s}.ros__parameters', 'expected a mapping')
        out[node_s] = _nest(prm, src, node_s)
    return out


def _nest(prm: Mapping[str, Any], src: str, prefix: str) -> dict[str, Any]:
    """Turn dotted keys ('electrical.ql') into nested mappings; keep nested ones."""
    out: dict[str, Any] = {}
    for k, v in prm.items():
        parts = str(k).split('.')
        d = out
        for part in parts[:-1]:
            d = d.setdefault(part, {})
            if not isinstance(d, dict):
                raise ConfigError(src, f'{prefix}.{k}', 'conflicts with a scalar of the same name')
        if isinstance(v, dict):
            d[parts[-1]] = _merge(d.get(parts[-1], {}), _nest(v, src, f'{prefix}.{k}'))
        else:
            d[parts[-1]] = v
    return out


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


# --------------------------------------------------------------------------------------------
# typed conversion


def _convert(value: Any, typ: Any, src: str, key: str) -> Any:
    origin = typing.get_origin(typ)
    if origin is typing.Literal:
        allowed = typing.get_args(typ)
        val = _convert(value, type(allowed[0]), src, key)
        if val not in allowed:
            raise ConfigError(src, key, f'{val!r} is not allowed (allowed: '
                              f'{", ".join(map(str, allowed))})')
        return val
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(src, key, f'expected true or false, got {value!r}')
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(src, key, f'expected a whole number, got {value!r}')
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            if isinstance(value, str):
                try:  # YAML 1.1 reads 1e-5 (no dot) as a string
                    return float(value)    # finite and in range: check_value
                except ValueError:
                    pass
            raise ConfigError(src, key, f'expected a number, got {value!r}')
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(src, key, f'expected a string, got {value!r}')
        return value
    if origin in (list, list):
        (inner,) = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(src, key, f'expected a list, got {value!r}')
        return [_convert(v, inner, src, f'{key}[{i}]') for i, v in enumerate(value)]
    raise TypeError(f'unsupported field type {typ!r} for {key}')


def build(cls: type, mapping: Mapping[str, Any], src: str, prefix: str) -> Any:
    """Build dataclass ``cls`` from ``mapping`` over its defaults; reject unknown keys."""
    hints = PS.type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for k, v in mapping.items():
        key = f'{prefix}.{k}' if prefix else str(k)
        if k not in fields:
            raise ConfigError(src, key, 'unknown key (allowed: ' + ', '.join(sorted(fields)) + ')')
        typ = hints[k]
        if dataclasses.is_dataclass(typ):
            if not isinstance(v, dict):
                raise ConfigError(src, key, 'expected a mapping of ' + ', '.join(
                    f.name for f in dataclasses.fields(typ)))
            kwargs[k] = build(typ, v, src, key)
        else:
            val = _convert(v, typ, src, key)
            check_value(src, key, val, fields[k].metadata.get(PS.KEY), typ)
            kwargs[k] = val
    return cls(**kwargs)


def check_value(src: str, key: str, value: Any, spec: PS.Spec | None, typ: Any = float) -> None:
    """Raise a :class:`ConfigError` naming ``src``, ``key``, the value, the unit and the range
    when ``value`` (every element of a list) is outside the declared range ``spec``."""
    if spec is None or (spec.lo is None and spec.hi is None):
        for i, x in enumerate(value if isinstance(value, (list, tuple)) else [value]):
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigError(src, key if x is value else f'{key}[{i}]', 'must be finite', x)
        return
    integer = typ is int or (typing.get_origin(typ) is list and typing.get_args(typ) == (int,))
    items = list(enumerate(value)) if isinstance(value, (list, tuple)) else [(None, value)]
    for i, x in items:
        if not spec.admits(x):
            raise ConfigError(src, key if i is None else f'{key}[{i}]', spec.expected(integer), x)


def _update(obj: Any, mapping: Mapping[str, Any], src: str, prefix: str) -> Any:
    """Return a copy of dataclass ``obj`` with ``mapping`` applied (recursively)."""
    cls = type(obj)
    fields = {f.name for f in dataclasses.fields(cls)}
    hints = PS.type_hints(cls)
    changes: dict[str, Any] = {}
    for k, v in mapping.items():
        key = f'{prefix}.{k}' if prefix else str(k)
        if k not in fields:
            raise ConfigError(src, key, 'unknown key (allowed: ' + ', '.join(sorted(fields)) + ')')
        if dataclasses.is_dataclass(hints[k]):
            if not isinstance(v, dict):
                raise ConfigError(src, key, 'expected a mapping')
            changes[k] = _update(getattr(obj, k), v, src, key)
        else:
            changes[k] = getattr(build(cls, {k: v}, src, prefix), k)
    return dataclasses.replace(obj, **changes)


# --------------------------------------------------------------------------------------------
# physical validation


def scenario_fields(sc: Scenario):
    """(dotted key as in the files, owning dataclass instance, field) of every parameter of
    ``sc``: ``/**.piezo.delay_s``, ``/**.run.seed``, ``llrf_node.kp``, ``tuner_node.kp``."""
    roots = (('/**.', sc.plant), ('/**.run.', sc.run), ('llrf_node.', sc.llrf),
             ('tuner_node.', sc.tuner))
    for prefix, root in roots:
        for name, owner, f in PS.walk(type(root)):
            obj = root
            for part in name.split('.')[:-1]:
                obj = getattr(obj, part)
            yield prefix + name, obj, f


def validate(sc: Scenario, src: str) -> None:
    """Check the physical sense of a complete scenario; raise ConfigError naming the key.

    First every value against its declared unit and range (the ``param`` declarations of the
    parameter classes; a value read from a file was checked as it was read, with its file),
    then the conditions between values, in this order: the sample time and the cavity, the
    mechanics (modes, piezo, microphonics), the amplifier, quench and beam, the measurement
    chain, the RF controller, the tuner controller, the run.
    """
    for key, obj, f in scenario_fields(sc):
        typ = PS.type_hints(type(obj))[f.name]
        check_value(src, key, getattr(obj, f.name), f.metadata.get(PS.KEY), typ)
    _validate_cavity(sc.plant, src)
    _validate_mechanics(sc.plant, src)
    _validate_amplifier_quench_beam(sc.plant, src)
    _validate_measurement(sc.plant, src)
    _validate_controllers(sc, src)
    _validate_delay(sc, src)
    r = sc.run
    if int(round(r.duration_s / sc.plant.ts_s)) < 1:
        raise ConfigError(src, '/**.run.duration_s', f'shorter than one sample (ts_s = '
                          f'{PS.num(sc.plant.ts_s)} s)', r.duration_s)


def _validate_cavity(p: P.PlantParams, src: str) -> None:
    """The cavity: QL below Q0."""
    e = p.electrical
    if e.ql >= e.q0:
        raise ConfigError(src, '/**.electrical.ql', f'loaded Q {e.ql:g} must be below Q0 {e.q0:g}')


def _validate_mechanics(p: P.PlantParams, src: str) -> None:
    """The mechanical modes (one entry per mode, below Nyquist), the piezo and the
    microphonics."""
    m = p.mechanics
    n = len(m.omega_n_rad_s)
    if n == 0:
        raise ConfigError(src, '/**.mechanics.omega_n_rad_s', 'needs at least one mode')
    for name in ('damping_ratio', 'lorentz_hz_per_mv_m2', 'piezo_hz_per_v', 'microphonics_weight'):
        if len(getattr(m, name)) != n:
            raise ConfigError(src, f'/**.mechanics.{name}', f'has {len(getattr(m, name))} entries, '
                              f'mechanics.omega_n_rad_s has {n}: one per mode')
    for i, w in enumerate(m.omega_n_rad_s):
        if w * p.ts_s > 0.5:
            raise ConfigError(src, f'/**.mechanics.omega_n_rad_s[{i}]', f'{w} rad/s is too fast '
                              f'for ts_s = {p.ts_s} (omega * ts must be < 0.5)')
    z = p.piezo
    if not z.v_min < z.v_max:
        raise ConfigError(src, '/**.piezo.v_max', f'must be above piezo.v_min ({z.v_min})', z.v_max)
    if z.static_hz_per_v > 0 and not z.corner_hz > 0:
        raise ConfigError(src, '/**.piezo.corner_hz', 'must be > 0 with a quasi-static path '
                          '(piezo.static_hz_per_v > 0)', z.corner_hz)
    mic = p.microphonics
    if mic.enabled and mic.source == 'bag':
        if not mic.bag_path:
            raise ConfigError(src, '/**.microphonics.bag_path',
                              "needed when microphonics.source is 'bag'")
        if not Path(mic.bag_path).exists():
            raise ConfigError(src, '/**.microphonics.bag_path', f'no such bag: {mic.bag_path}')
    if mic.enabled and mic.rms_hz > 0 and not any(w > 0 for w in m.microphonics_weight):
        raise ConfigError(src, '/**.mechanics.microphonics_weight',
                          'all zero: no mode to carry microphonics.rms_hz')


def _validate_amplifier_quench_beam(p: P.PlantParams, src: str) -> None:
    """The amplifier's saturation given once, a quench that lowers Q0, the beam's times."""
    a = p.amplifier
    if a.saturation_power_w > 0 and a.saturation > 0:
        raise ConfigError(src, '/**.amplifier.saturation', 'give the saturation as a power '
                          '(amplifier.saturation_power_w) or in drive units, not both')
    qp = p.quench
    if qp.q0_quenched > p.electrical.q0:
        raise ConfigError(src, '/**.quench.q0_quenched', f'must not exceed electrical.q0 '
                          f'({p.electrical.q0:g}): a quench lowers Q0', qp.q0_quenched)
    b = p.beam
    if b.current_a > 0 and b.off_s and b.off_s <= b.on_s:
        raise ConfigError(src, '/**.beam.off_s', f'must be after beam.on_s ({b.on_s}) or 0 '
                          '(never)', b.off_s)


def _validate_measurement(p: P.PlantParams, src: str) -> None:
    """The LLRF's front end: its estimator's low pass below the Nyquist frequency (each value's
    range is its declaration's)."""
    m = p.measurement
    if m.detuning_filter_hz >= 0.5 / p.ts_s:
        raise ConfigError(src, '/**.measurement.detuning_filter_hz', f'must be below the Nyquist '
                          f'frequency {PS.num(0.5 / p.ts_s)} Hz', m.detuning_filter_hz)


def _validate_controllers(sc: Scenario, src: str) -> None:
    """The RF controller's gain matrix, the tuner's b0, limits and line (below the tuner loop's
    Nyquist frequency)."""
    ll = sc.llrf
    if len(ll.adrc_kp_rad_s) != 4:
        raise ConfigError(src, 'llrf_node.adrc_kp_rad_s',
                          f'expected 4 numbers (2x2 row-major), got {len(ll.adrc_kp_rad_s)}')
    t = sc.tuner
    if t.b0_source == 'value' and not t.b0_value_hz_per_s_v > 0:
        raise ConfigError(src, 'tuner_node.b0_value_hz_per_s_v', "must be > 0 with b0_source "
                          "'value'", t.b0_value_hz_per_s_v)
    if not t.v_min < t.v_max:
        raise ConfigError(src, 'tuner_node.v_max', f'must be above v_min ({t.v_min})', t.v_max)
    tuner_ts = t.rate_divider * sc.plant.ts_s
    if t.aff_line_hz * tuner_ts >= 0.5:
        raise ConfigError(src, 'tuner_node.aff_line_hz', f'{t.aff_line_hz} Hz is above the '
                          f'Nyquist frequency of the tuner loop ({0.5 / tuner_ts:g} Hz)')


def _validate_delay(sc: Scenario, src: str) -> None:
    """The delay the delay-aware tuner controllers can hold, and their plant model."""
    z, t = sc.plant.piezo, sc.tuner
    tuner_ts = t.rate_divider * sc.plant.ts_s
    if t.algorithm in ('dadrc', 'smith_pi') or t.feedforward == 'kalman':
        # local: the compiled kernels (numba) only for these algorithms: the CLI reads the
        # configuration at start-up without them
        from tuner_controller.kernels import NBUF
        key = '/**.piezo.delay_s' if t.delay_source == 'plant' else 'tuner_node.delay_value_s'
        assumed = z.delay_s if t.delay_source == 'plant' else t.delay_value_s
        if assumed / tuner_ts + 2 >= NBUF - 1e-9:
            raise ConfigError(src, key, f'{assumed} s is {assumed / tuner_ts:.1f} tuner periods: '
                              f'the delay-aware tuner controllers hold at most {NBUF - 3}')
        if (t.algorithm == 'smith_pi' or t.feedforward == 'kalman') and not z.static_hz_per_v > 0:
            raise ConfigError(src, '/**.piezo.static_hz_per_v', 'must be > 0 for '
                              'tuner_node.algorithm smith_pi and feedforward kalman (their plant '
                              'model)')


def unused_parameters(sc: Scenario, keys) -> list[tuple[str, str]]:
    """(key, why) of every parameter of ``keys`` (dotted, as in ``--set``: ``llrf_node.kp``,
    ``/**.piezo.delay_s``, ``run.seed``) that the scenario's choices do not use (``kp`` on an
    ADRC loop): a value given for it changes nothing."""
    by_key = {k: (obj, f) for k, obj, f in scenario_fields(sc)}
    out = []
    for key in keys:
        full = full_key(key)
        hit = by_key.get(full)
        if hit is None or PS.is_used(hit[0], hit[1].name):
            continue
        obj, f = hit
        conds = sorted({k for alt in f.metadata[PS.KEY].used for k in alt})
        here = ', '.join(f'{k} {PS.num(getattr(obj, k)) if not isinstance(getattr(obj, k), str) else getattr(obj, k)}'
                         for k in conds)
        out.append((full, f'has no effect: used with {PS.used_text(obj, f.name)} (here: {here})'))
    return out


# --------------------------------------------------------------------------------------------
# scenarios


def _apply_sections(sc: Scenario, sections: Mapping[str, Mapping[str, Any]], src: str) -> Scenario:
    shared = dict(sections.get('/**', {}))
    cavity = dict(sections.get('cavity_node', {}))
    for d in (shared, cavity):
        for k in _ROS_KEYS:
            d.pop(k, None)
    plant_keys = {f.name for f in dataclasses.fields(P.PlantParams)}
    for section_name, d in (('/**', shared), ('cavity_node', cavity)):
        meta = d.pop('scenario', None)
        if meta is not None:
            if not isinstance(meta, dict):
                raise ConfigError(src, f'{section_name}.scenario', 'expected {name, description}')
            for k, v in meta.items():
                if k not in ('name', 'description'):
                    raise ConfigError(src, f'{section_name}.scenario.{k}',
                                      'unknown key (allowed: description, name)')
                if not isinstance(v, (str, int, float)):
                    raise ConfigError(src, f'{section_name}.scenario.{k}', 'expected a string')
            sc = dataclasses.replace(sc, name=str(meta.get('name', sc.name)),
                                     description=str(meta.get('description', sc.description)))
        run = d.pop('run', None)
        if run is not None:
            if not isinstance(run, dict):
                raise ConfigError(src, f'{section_name}.run', 'expected a mapping')
            sc = dataclasses.replace(sc, run=_update(sc.run, run, src, f'{section_name}.run'))
        unknown = set(d) - plant_keys
        if 'cryomodule' in unknown:
            raise ConfigError(src, f'{section_name}.cryomodule', 'a cryomodule section: a '
                              'multi-cavity scenario (vcav run reads it; in Python '
                              'virtual_cavity.sim.cryomodule.load_cryomodule)')
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(src, f'{section_name}.{k}', 'unknown key (allowed: ' + ', '.join(
                sorted(plant_keys | {'run', 'scenario', 'use_sim_time'})) + ')')
        sc = dataclasses.replace(sc, plant=_update(sc.plant, d, src, section_name))
    for section_name, attr in (('llrf_node', 'llrf'), ('tuner_node', 'tuner')):
        d = dict(sections.get(section_name, {}))
        for k in _ROS_KEYS:
            d.pop(k, None)
        sc = dataclasses.replace(sc, **{attr: _update(getattr(sc, attr), d, src, section_name)})
    return sc


def load_scenario(scenario: str | int | Path | None = None,
                  overrides: Mapping[str, Any] | None = None,
                  plant_file: str | Path | None = None, *,
                  labels: Mapping[str, str] | None = None,
                  warn: Callable[[str], None] | None = None, strict: bool = False,
                  skip_sections: tuple[str, ...] = ()) -> Scenario:
    """Load the plant file, then a scenario file, then ``overrides``; validate; return it.

    ``scenario`` is a number 1-5, a file name in ``config/`` or a path (None: plant only).
    ``overrides`` maps dotted names to values, each prefixed by its section, e.g.
    ``{'llrf_node.kp': 1e-6, '/**.run.seed': 3, '/**.electrical.ql': 3e7}``; a bare name
    without a section prefix means ``/**``.  ``labels`` names where an override came from in
    an error ({key: '--set llrf_node.kp=1e-6'}; default '<overrides>').

    A parameter given by the scenario file or an override that the scenario's choices do not
    use (``llrf_node.kp`` on an ADRC loop, :func:`unused_parameters`) is said to ``warn`` (one
    line naming the source and the key), or is a :class:`ConfigError` with ``strict``; a
    resolved file (every parameter listed, :func:`write_ros_params_file`) gives no key so.
    ``skip_sections``: mappings of the file's ``/**`` section read elsewhere (``cryomodule``:
    :func:`virtual_cavity.sim.cryomodule.load_cryomodule`).
    """
    plant_path = Path(plant_file) if plant_file else config_dir() / 'plant.yaml'
    sc = Scenario()
    sc = _apply_sections(sc, read_param_file(plant_path), str(plant_path))
    sources = [str(plant_path)]
    src = str(plant_path)
    given: dict[str, str] = {}          # {key given: its source} (for unused_parameters)
    if scenario is not None:
        path = scenario_path(scenario)
        src = str(path)
        sections = read_param_file(path)
        for key in skip_sections:
            sections.get('/**', {}).pop(key, None)
        sc = _apply_sections(sc, sections, src)
        keys = _given_keys(sections)
        if not {k for k, _o, _f in scenario_fields(sc)} <= set(keys):
            # a resolved file (every parameter listed, as write_ros_params_file writes it)
            # gives no key for the warning: it did not choose them
            given.update(dict.fromkeys(keys, src))
        sources.append(src)
    if overrides:
        labels = labels or {}
        groups: dict[str, dict[str, Any]] = {}
        for k, v in overrides.items():
            groups.setdefault(labels.get(k, '<overrides>'), {})[k] = v
            given[full_key(k)] = labels.get(k, '<overrides>')
        for label, group in groups.items():
            sc = _apply_sections(sc, _override_sections(group, label), label)
        sources.append('<overrides>')
        src = f'{src} + ' + (', '.join(groups) if labels else 'overrides')
    validate(sc, src)
    if warn is not None or strict:
        for key, why in unused_parameters(sc, given):
            origin = given[key]
            if strict:
                raise ConfigError(origin, key, why + ' (refused with --strict)')
            warn(f'{origin}: {key} {why}')
    return dataclasses.replace(sc, sources=sources)


def check_overrides(overrides: Mapping[str, Any], labels: Mapping[str, str] | None = None) -> None:
    """Check the type and the declared range of each override on its own (no scenario needed:
    before a recording's parameters are read); a :class:`ConfigError` names its label
    (``--set KEY=VALUE``).  Unknown keys and conditions between values are left to
    :func:`load_scenario`."""
    for k, v in overrides.items():
        if _declared(k) is not None:
            check_like((labels or {}).get(k, '<overrides>'), full_key(k), v, k)


def _declared(key: str):
    """(owning dataclass, field) of the scenario parameter ``key`` (as ``--set`` names it),
    None when there is none."""
    for k, obj, f in scenario_fields(Scenario()):
        if k == full_key(key):
            return type(obj), f
    return None


def check_like(src: str, key: str, value: Any, like: str) -> Any:
    """``value``, given as ``key`` of ``src``, converted and checked as the scenario parameter
    ``like`` (named as for ``--set``: ``run.duration_s``) is: the same type, unit and range
    (a sweep's ``duration_s`` is a run's).  Returns the converted value; a
    :class:`ConfigError` names ``src``, ``key``, the value, the unit and the range."""
    hit = _declared(like)
    if hit is None:
        raise KeyError(f'{like} is not a declared scenario parameter')
    cls, f = hit
    typ = PS.type_hints(cls)[f.name]
    val = _convert(value, typ, src, key)
    check_value(src, key, val, f.metadata.get(PS.KEY), typ)
    return val


def _override_sections(overrides: Mapping[str, Any], src: str) -> dict[str, dict[str, Any]]:
    """Dotted overrides -> {section: nested mapping}."""
    sections: dict[str, dict[str, Any]] = {}
    for k, v in overrides.items():
        sec, rest = _split_section(str(k))
        sections.setdefault(sec, {})[rest] = v
    return {s: _nest(d, src, s) for s, d in sections.items()}


def _given_keys(sections: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The dotted keys (``llrf_node.kp``, ``/**.piezo.delay_s``) a parameter file gives."""
    out = []

    def leaves(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                leaves(v, f'{prefix}{k}.')
            elif k not in _ROS_KEYS:
                out.append(f'{prefix}{k}')
    for sec, body in sections.items():
        leaves(body, f'{"/**" if sec == "cavity_node" else sec}.')
    return out


def full_key(key: str) -> str:
    """A dotted name as ``--set`` takes it (``run.seed``, ``cavity_node.ts_s``) in the form of
    the errors: ``/**.run.seed``, ``/**.ts_s``, ``llrf_node.kp``."""
    sec, rest = _split_section(str(key))
    return f'{"/**" if sec == "cavity_node" else sec}.{rest}'


def _split_section(key: str):
    for sec in NODE_SECTIONS:
        if key.startswith(sec + '.'):
            return sec, key[len(sec) + 1:]
    return '/**', key


def parse_override(text: str) -> tuple:
    """Parse ``name=value`` (value in YAML syntax) from the command line."""
    if '=' not in text:
        raise ConfigError('<command line>', text, "expected name=value, e.g. llrf_node.kp=1e-6")
    k, v = text.split('=', 1)
    return k.strip(), yaml.safe_load(v)


def scenario_from_ros_params(params: Mapping[str, Any], source: str = '<ros parameters>',
                             section: str = '/**') -> Scenario:
    """Build a validated Scenario from the flattened parameters a node received.

    ``params`` are the dotted parameter names of one node (e.g. 'electrical.ql',
    'algorithm'); the node's own parameters (its section, e.g. 'llrf_node') and the shared ones
    arrive mixed, so the known plant/run keys go to '/**' and the rest to ``section``.
    """
    shared: dict[str, Any] = {}
    own: dict[str, Any] = {}
    shared_roots = {f.name for f in dataclasses.fields(P.PlantParams)} | {'run', 'scenario'}
    for k, v in params.items():
        root = k.split('.', 1)[0]
        if root in _ROS_KEYS:
            continue
        (shared if root in shared_roots else own)[k] = v
    sections = {'/**': _nest(shared, source, '/**')}
    if own:
        if section == '/**':
            k = sorted(own)[0]
            raise ConfigError(source, k, 'unknown parameter')
        sections[section] = _nest(own, source, section)
    sc = _apply_sections(Scenario(), sections, source)
    validate(sc, source)
    return dataclasses.replace(sc, sources=[source])


def to_sections(sc: Scenario) -> dict[str, dict[str, Any]]:
    """The resolved scenario as a ROS 2 parameter-file mapping (all values explicit)."""
    plant = dataclasses.asdict(sc.plant)
    shared = dict(plant)
    shared['run'] = dataclasses.asdict(sc.run)
    shared['scenario'] = {'name': sc.name, 'description': sc.description}
    shared['use_sim_time'] = True
    return {
        '/**': {'ros__parameters': _floats_explicit(shared)},
        'llrf_node': {'ros__parameters': _floats_explicit(dataclasses.asdict(sc.llrf))},
        'tuner_node': {'ros__parameters': _floats_explicit(dataclasses.asdict(sc.tuner))},
    }


def _floats_explicit(d: Any) -> Any:
    # ROS 2 parameters are strictly typed: keep ints as ints and floats as floats.
    if isinstance(d, dict):
        return {k: _floats_explicit(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_floats_explicit(v) for v in d]
    return d


def write_ros_params_file(sc: Scenario, path: str | Path) -> Path:
    """Write the resolved scenario as a parameter file that every node accepts."""
    return write_sections(path, f'resolved scenario {sc.name!r} from: {", ".join(sc.sources)}',
                          to_sections(sc))


def write_sections(path: str | Path, comment: str, sections: dict) -> Path:
    """Write a ROS 2 parameter file: ``# comment`` and the mapping ``sections`` (node name ->
    ``{'ros__parameters': ...}``) as YAML, in its order, the directories made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(sections_text(comment, sections))
    return path


def sections_text(comment: str, sections: dict) -> str:
    """The text :func:`write_sections` writes: ``# comment`` and the YAML of ``sections``."""
    text = yaml.safe_dump(sections, sort_keys=False, default_flow_style=None, width=100)
    return f'# {comment}\n' + text


def ros_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(ros_value(x) for x in v) + ']'
    if isinstance(v, str):
        return v if v and _reads_as(v) else "'" + v.replace("'", "''") + "'"
    return str(v)


def _reads_as(text: str) -> bool:
    """True when the YAML of ``text`` unquoted is the string ``text`` (``VCAV:`` is not: YAML
    reads a mapping)."""
    try:
        return yaml.safe_load(text) == text
    except yaml.YAMLError:
        return False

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
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from virtual_cavity.model import params as P
from virtual_cavity.sim.param_info import SHARED as PARAM_INFO
from virtual_cavity.sim.scenario import Scenario

#: node sections a parameter file may contain
NODE_SECTIONS = ('/**', 'cavity_node', 'llrf_node', 'tuner_node', 'recorder_node', 'player_node')
#: keys every ROS node accepts and we ignore
_ROS_KEYS = {'use_sim_time', 'start_type_description_service', 'qos_overrides'}

#: allowed values of the string choices, by (dataclass, field)
CHOICES = {
    ('ElectricalParams', 'r_over_q_convention'): ('linac', 'circuit'),
    ('MicrophonicsParams', 'source'): ('model', 'bag'),
    ('LlrfParams', 'algorithm'): ('pi', 'adrc'),
    ('LlrfParams', 'setpoint_ramp_shape'): ('cosine', 'linear'),
    ('TunerParams', 'algorithm'): ('pi', 'adrc', 'none', 'dadrc', 'smith_pi'),
    ('TunerParams', 'feedforward'): ('aff', 'none', 'kalman'),
    ('TunerParams', 'delay_source'): ('plant', 'value'),
    ('TunerParams', 'b0_source'): ('plant', 'paper', 'value'),
}


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or non-physical."""

    def __init__(self, source: str, key: str, message: str):
        key = str(key) if str(key).strip() else repr(str(key))  # an empty key is shown as ''
        self.source, self.key, self.message = source, key, message
        super().__init__(f'{source}: {key}: {message}')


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
        if q.name.startswith('scenario') and q.is_file():
            return q
    named = ', '.join(n[len('scenario_'):] for n in packaged if n.startswith('scenario_'))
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
        doc = yaml.safe_load(text)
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
                    return _finite(float(value), src, key)
                except ValueError:
                    pass
            raise ConfigError(src, key, f'expected a number, got {value!r}')
        return _finite(float(value), src, key)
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


def _finite(x: float, src: str, key: str) -> float:
    if not math.isfinite(x):
        raise ConfigError(src, key, f'must be finite, got {x!r}')
    return x


def build(cls: type, mapping: Mapping[str, Any], src: str, prefix: str) -> Any:
    """Build dataclass ``cls`` from ``mapping`` over its defaults; reject unknown keys."""
    hints = typing.get_type_hints(cls)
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
            allowed = CHOICES.get((cls.__name__, k))
            if allowed and val not in allowed:
                raise ConfigError(src, key, f'{val!r} is not allowed (allowed: {", ".join(allowed)})')
            kwargs[k] = val
    return cls(**kwargs)


def _update(obj: Any, mapping: Mapping[str, Any], src: str, prefix: str) -> Any:
    """Return a copy of dataclass ``obj`` with ``mapping`` applied (recursively)."""
    cls = type(obj)
    fields = {f.name for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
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


def _positive(src, key, x):
    if not x > 0:
        raise ConfigError(src, key, f'must be > 0, got {x!r}')


def _nonneg(src, key, x):
    if not x >= 0:
        raise ConfigError(src, key, f'must be >= 0, got {x!r}')


def validate(sc: Scenario, src: str) -> None:
    """Check the physical sense of a complete scenario; raise ConfigError naming the key.

    The checks, in this order (the first one that fails is reported): the sample time and the
    cavity, the mechanics (modes, piezo, microphonics), the amplifier, quench and beam, the
    measurement chain, the RF controller, the tuner controller, the run.
    """
    _validate_cavity(sc.plant, src)
    _validate_mechanics(sc.plant, src)
    _validate_amplifier_quench_beam(sc.plant, src)
    _validate_measurement(sc.plant, src)
    _validate_llrf(sc, src)
    _validate_tuner(sc, src)
    _validate_run(sc, src)


def _validate_cavity(p: P.PlantParams, src: str) -> None:
    """The sample time and the cavity (``plant.electrical``)."""
    _positive(src, 'ts_s', p.ts_s)
    if p.ts_s > 1e-3:
        raise ConfigError(src, 'ts_s', f'{p.ts_s} s is too coarse for a 1.3 GHz cavity loop '
                          '(use <= 1e-3 s; the paper uses 1e-5 s)')
    e = p.electrical
    for name in ('f_rf_hz', 'q0', 'ql', 'r_over_q_ohm', 'length_m', 'coupler_ratio'):
        _positive(src, f'electrical.{name}', getattr(e, name))
    if e.ql >= e.q0:
        raise ConfigError(src, 'electrical.ql', f'loaded Q {e.ql:g} must be below Q0 {e.q0:g}')
    _nonneg(src, 'electrical.pretune_field_v', e.pretune_field_v)


def _validate_mechanics(p: P.PlantParams, src: str) -> None:
    """The mechanical modes, the piezo and the microphonics."""
    m = p.mechanics
    n = len(m.omega_n_rad_s)
    if n == 0:
        raise ConfigError(src, 'mechanics.omega_n_rad_s', 'needs at least one mode')
    for name in ('damping_ratio', 'lorentz_hz_per_mv_m2', 'piezo_hz_per_v', 'microphonics_weight'):
        if len(getattr(m, name)) != n:
            raise ConfigError(src, f'mechanics.{name}', f'has {len(getattr(m, name))} entries, '
                              f'mechanics.omega_n_rad_s has {n}: one per mode')
    for i, w in enumerate(m.omega_n_rad_s):
        _positive(src, f'mechanics.omega_n_rad_s[{i}]', w)
        if w * p.ts_s > 0.5:
            raise ConfigError(src, f'mechanics.omega_n_rad_s[{i}]', f'{w} rad/s is too fast for '
                              f'ts_s = {p.ts_s} (omega * ts must be < 0.5)')
    for i, z in enumerate(m.damping_ratio):
        if not 0 < z < 1:
            raise ConfigError(src, f'mechanics.damping_ratio[{i}]',
                              f'must be in (0, 1) (an underdamped mode), got {z}')
    for i, w in enumerate(m.microphonics_weight):
        _nonneg(src, f'mechanics.microphonics_weight[{i}]', w)
    z = p.piezo
    _nonneg(src, 'piezo.delay_s', z.delay_s)
    _nonneg(src, 'piezo.lag_s', z.lag_s)
    if not z.v_min < z.v_max:
        raise ConfigError(src, 'piezo.v_max', f'must be above piezo.v_min ({z.v_min}), got {z.v_max}')
    _nonneg(src, 'piezo.static_hz_per_v', z.static_hz_per_v)
    if z.static_hz_per_v > 0:
        _positive(src, 'piezo.corner_hz', z.corner_hz)
    mic = p.microphonics
    _nonneg(src, 'microphonics.rms_hz', mic.rms_hz)
    _nonneg(src, 'microphonics.line_hz', mic.line_hz)
    _nonneg(src, 'microphonics.line_amplitude_hz', mic.line_amplitude_hz)
    if mic.enabled and mic.source == 'bag':
        if not mic.bag_path:
            raise ConfigError(src, 'microphonics.bag_path', "needed when microphonics.source is 'bag'")
        bp = Path(mic.bag_path)
        if not bp.exists():
            raise ConfigError(src, 'microphonics.bag_path', f'no such bag: {mic.bag_path}')
    if mic.enabled and mic.rms_hz > 0 and not any(w > 0 for w in m.microphonics_weight):
        raise ConfigError(src, 'mechanics.microphonics_weight',
                          'all zero: no mode to carry microphonics.rms_hz')


def _validate_amplifier_quench_beam(p: P.PlantParams, src: str) -> None:
    """The amplifier, the Q0 slope, the quench and the beam."""
    a = p.amplifier
    _nonneg(src, 'amplifier.bandwidth_hz', a.bandwidth_hz)
    _nonneg(src, 'amplifier.saturation', a.saturation)
    _nonneg(src, 'amplifier.saturation_power_w', a.saturation_power_w)
    if a.saturation_power_w > 0 and a.saturation > 0:
        raise ConfigError(src, 'amplifier.saturation', 'give the saturation as a power '
                          '(amplifier.saturation_power_w) or in drive units, not both')
    _nonneg(src, 'amplifier.rapp_smoothness', a.rapp_smoothness)
    _nonneg(src, 'amplifier.latency_samples', a.latency_samples)
    _nonneg(src, 'electrical.q0_slope_field_mv_m', p.electrical.q0_slope_field_mv_m)
    qp = p.quench
    _nonneg(src, 'quench.field_mv_m', qp.field_mv_m)
    _nonneg(src, 'quench.dwell_s', qp.dwell_s)
    _nonneg(src, 'quench.time_s', qp.time_s)
    _positive(src, 'quench.q0_quenched', qp.q0_quenched)
    if qp.q0_quenched > p.electrical.q0:
        raise ConfigError(src, 'quench.q0_quenched', f'must not exceed electrical.q0 '
                          f'({p.electrical.q0:g}): a quench lowers Q0')
    b = p.beam
    _nonneg(src, 'beam.current_a', b.current_a)
    _nonneg(src, 'beam.on_s', b.on_s)
    if b.current_a > 0 and b.off_s and b.off_s <= b.on_s:
        raise ConfigError(src, 'beam.off_s', f'must be after beam.on_s ({b.on_s}) or 0 (never)')


def _validate_measurement(p: P.PlantParams, src: str) -> None:
    """The LLRF's front end: every value within its range (sim.param_info)."""
    m = p.measurement
    for name in ('reference_field_v', 'probe_noise_rel_rms', 'forward_noise_rel_rms',
                 'reflected_noise_rel_rms', 'adc_bits', 'adc_headroom', 'cal_a_mag',
                 'cal_a_deg', 'cal_b_mag', 'cal_b_deg', 'cal_c_mag', 'cal_c_deg', 'cal_d_mag',
                 'cal_d_deg', 'detuning_filter_hz', 'min_field_v'):
        key = f'measurement.{name}'
        info, x = PARAM_INFO[key], getattr(m, name)
        if not info.lo <= x <= info.hi:
            raise ConfigError(src, key, f'= {x}: expected {info.unit} in {info.lo:g} .. '
                              f'{info.hi:g}')
    if m.detuning_filter_hz >= 0.5 / p.ts_s:
        raise ConfigError(src, 'measurement.detuning_filter_hz',
                          f'= {m.detuning_filter_hz}: must be below the Nyquist frequency '
                          f'{0.5 / p.ts_s:g} Hz')


def _validate_llrf(sc: Scenario, src: str) -> None:
    """The RF controller (``llrf_node``)."""
    ll = sc.llrf
    _nonneg(src, 'llrf_node.setpoint_v', ll.setpoint_v)
    _nonneg(src, 'llrf_node.setpoint_ramp_s', ll.setpoint_ramp_s)
    _nonneg(src, 'llrf_node.kp', ll.kp)
    _nonneg(src, 'llrf_node.ki', ll.ki)
    _positive(src, 'llrf_node.observer_pole_hz', ll.observer_pole_hz)
    if len(ll.adrc_kp_rad_s) != 4:
        raise ConfigError(src, 'llrf_node.adrc_kp_rad_s',
                          f'expected 4 numbers (2x2 row-major), got {len(ll.adrc_kp_rad_s)}')
    _nonneg(src, 'llrf_node.b0_per_s', ll.b0_per_s)
    _nonneg(src, 'llrf_node.drive_limit', ll.drive_limit)
    if not 0.0 < ll.quench_ql_ratio < 1.0:
        raise ConfigError(src, 'llrf_node.quench_ql_ratio',
                          f'must be in (0, 1) (a fraction of the nominal QL), got {ll.quench_ql_ratio}')
    _nonneg(src, 'llrf_node.quench_filter_s', ll.quench_filter_s)
    _nonneg(src, 'llrf_node.quench_min_field_rel', ll.quench_min_field_rel)


def _validate_tuner(sc: Scenario, src: str) -> None:
    """The tuner controller (``tuner_node``), with the tuner loop's Nyquist frequency and
    the delay the delay-aware controllers can hold."""
    p, z = sc.plant, sc.plant.piezo
    t = sc.tuner
    if t.rate_divider < 1:
        raise ConfigError(src, 'tuner_node.rate_divider', f'must be >= 1, got {t.rate_divider}')
    _nonneg(src, 'tuner_node.kp', t.kp)
    _nonneg(src, 'tuner_node.ki', t.ki)
    _positive(src, 'tuner_node.observer_pole_hz', t.observer_pole_hz)
    _nonneg(src, 'tuner_node.adrc_kc_rad_s', t.adrc_kc_rad_s)
    if t.b0_source == 'value':
        _positive(src, 'tuner_node.b0_value_hz_per_s_v', t.b0_value_hz_per_s_v)
    _positive(src, 'tuner_node.aff_line_hz', t.aff_line_hz)
    _nonneg(src, 'tuner_node.aff_gain', t.aff_gain)
    if not t.v_min < t.v_max:
        raise ConfigError(src, 'tuner_node.v_max', f'must be above v_min ({t.v_min}), got {t.v_max}')
    tuner_ts = t.rate_divider * p.ts_s
    if t.aff_line_hz * tuner_ts >= 0.5:
        raise ConfigError(src, 'tuner_node.aff_line_hz', f'{t.aff_line_hz} Hz is above the '
                          f'Nyquist frequency of the tuner loop ({0.5 / tuner_ts:g} Hz)')

    _nonneg(src, 'tuner_node.delay_value_s', t.delay_value_s)
    _positive(src, 'tuner_node.kalman_q_ratio', t.kalman_q_ratio)
    if t.algorithm in ('dadrc', 'smith_pi') or t.feedforward == 'kalman':
        # local: the compiled kernels (numba) only for these algorithms: the CLI reads the
        # configuration at start-up without them
        from tuner_controller.kernels import NBUF
        key = 'piezo.delay_s' if t.delay_source == 'plant' else 'tuner_node.delay_value_s'
        assumed = z.delay_s if t.delay_source == 'plant' else t.delay_value_s
        if assumed / tuner_ts + 2 >= NBUF - 1e-9:
            raise ConfigError(src, key, f'{assumed} s is {assumed / tuner_ts:.1f} tuner periods: '
                              f'the delay-aware tuner controllers hold at most {NBUF - 3}')
        if (t.algorithm == 'smith_pi' or t.feedforward == 'kalman') and not z.static_hz_per_v > 0:
            raise ConfigError(src, 'piezo.static_hz_per_v', 'must be > 0 for tuner_node.algorithm '
                              "smith_pi and feedforward kalman (their plant model)")


def _validate_run(sc: Scenario, src: str) -> None:
    """The run section, and when the tuner loop closes."""
    t = sc.tuner
    r = sc.run
    _positive(src, 'run.duration_s', r.duration_s)
    _nonneg(src, 'run.settle_s', r.settle_s)
    _positive(src, 'run.divergence_field_factor', r.divergence_field_factor)
    _positive(src, 'run.divergence_detuning_hz', r.divergence_detuning_hz)
    _nonneg(src, 'run.saturation_limit_s', r.saturation_limit_s)
    _nonneg(src, 'tuner_node.enable_s', t.enable_s)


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
                  plant_file: str | Path | None = None) -> Scenario:
    """Load the plant file, then a scenario file, then ``overrides``; validate; return it.

    ``scenario`` is a number 1-5, a file name in ``config/`` or a path (None: plant only).
    ``overrides`` maps dotted names to values, each prefixed by its section, e.g.
    ``{'llrf_node.kp': 1e-6, '/**.run.seed': 3, '/**.electrical.ql': 3e7}``; a bare name
    without a section prefix means ``/**``.
    """
    plant_path = Path(plant_file) if plant_file else config_dir() / 'plant.yaml'
    sc = Scenario()
    sc = _apply_sections(sc, read_param_file(plant_path), str(plant_path))
    sources = [str(plant_path)]
    src = str(plant_path)
    if scenario is not None:
        path = scenario_path(scenario)
        src = str(path)
        sc = _apply_sections(sc, read_param_file(path), src)
        sources.append(src)
    if overrides:
        sections: dict[str, dict[str, Any]] = {}
        for k, v in overrides.items():
            sec, rest = _split_section(str(k))
            sections.setdefault(sec, {})[rest] = v
        nested = {s: _nest(d, '<overrides>', s) for s, d in sections.items()}
        sc = _apply_sections(sc, nested, '<overrides>')
        sources.append('<overrides>')
        src = f'{src} + overrides'
    validate(sc, src)
    return dataclasses.replace(sc, sources=sources)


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(to_sections(sc), sort_keys=False, default_flow_style=None, width=100)
    path.write_text(f'# resolved scenario {sc.name!r} from: {", ".join(sc.sources)}\n' + text)
    return path


def ros_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return '[' + ','.join(ros_value(x) for x in v) + ']'
    if isinstance(v, str):
        return v if v else "''"
    return str(v)

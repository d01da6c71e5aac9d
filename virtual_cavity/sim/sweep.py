"""Parameter sweeps: a grid or a random sample over any parameters, each point a short closed-loop
run of the in-process engine with its metrics and a stability verdict (``vcav sweep``).

Spec file (YAML)::

    scenario: 1                  # the base scenario (number, packaged name or path)
    set: {tuner_node.enable_s: 0.0, /**.run.settle_s: 0.1}   # fixed overrides of every point
    duration_s: 0.3              # each point's run [s]
    settle_s: 0.1                # metrics over t >= settle_s [s]
    mode: grid                   # grid (every combination) or random (samples points)
    samples: 64                  # random only
    seed: 0                      # random only: the sampler's seed
    line_hz: 80.0                # the line of line_amplitude_hz [Hz] (default: the plant's)
    parameters:                  # any parameter of a scenario, named as for --set
      tuner_node.kp: {values: [0.2, 0.55, 1.0]}
      tuner_node.ki: {range: [5, 500], num: 5, scale: log}   # grid: num points; random: drawn
      /**.run.seed: {values: [1, 2, 3]}
      # a list parameter takes values only, e.g. /**.mechanics.piezo_hz_per_v: {values: [[...]]}
    maps: [[tuner_node.kp, tuner_node.ki]]   # stability maps (default: the first two)

Every point is ``run_inprocess`` of the base scenario with ``set`` and the point's values
(validated as a scenario file is: a bad value makes the point a row with status ``invalid``).
A row holds the point's parameters as columns and: ``status`` (``completed``, ``unstable``
with the engine's reason, ``saturated`` / ``limit_cycle`` by the rule of
:mod:`virtual_cavity.sim.verdict`, ``failed`` with the exception, ``invalid``), ``stable``
(completed and finite), ``detuning_rms_hz`` (about zero), ``detuning_peak_hz``,
``line_amplitude_hz`` (lock-in at ``line_hz`` over the window), ``piezo_peak_v`` over
``t >= settle_s``, ``steps`` (samples run), ``open_loop_detuning_rms_hz`` (the same point with
the tuner loop open: run once per process for every distinct plant, RF controller and run
section, the tuner's parameters apart, which an open loop does not use),
``piezo_at_limit_fraction`` and ``amplifier_compressed_fraction`` (of the window), ``reason``.
The metrics are summed in the engine's blocks in a fixed order, so a point gives the same
bits wherever it runs (one process, a pool, a Dask cluster).

Output directory: ``spec.yaml`` (the spec as read), ``points.jsonl`` (one line per finished
point, appended as it finishes: what ``--resume`` keeps), ``results.csv`` (every row, by
point; ``results.parquet`` too when pyarrow is installed), ``sweep.json`` (counts, wall time,
aggregate run-steps/s) and the figures (:mod:`virtual_cavity.analysis.sweep_figures`).

A spec whose ``scenario`` is a cryomodule file (``scenario: cryomodule``: a scenario file with a
``/**.cryomodule`` section, :mod:`virtual_cavity.sim.cryomodule`) is a linac: every point is one
whole cryomodule run in one process, its row the figures over its cavities of
:mod:`virtual_cavity.sim.linac` (its :data:`~virtual_cavity.sim.linac.METRICS` in place of
:data:`METRICS`); ``set`` and ``parameters`` also take the section's parameters
(``cryomodule.n_cavities``, ``/**.cryomodule.ql_rel_spread``, ...), and ``/**.run.seed`` gives
each cryomodule its own seeds and spreads.  A run-step is then a step of one cavity, and
``sweep.json`` adds the simulated cavity-seconds per wall second.
"""
from __future__ import annotations

import concurrent.futures as cf
import csv
import dataclasses
import hashlib
import itertools
import json
import logging
import math
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim import config as C
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim import linac as L
from virtual_cavity.sim.config import ConfigError
from virtual_cavity.sim.series import BLOCK_STEPS
from virtual_cavity.sim.verdict import WindowCounts, judge

log = logging.getLogger(__name__)

__all__ = ['SweepSpec', 'ParamSpec', 'load_spec', 'points', 'run_point', 'run_sweep',
           'apply_overrides', 'value_of', 'METRICS', 'SweepInterrupted']

SPEC_KEYS = ('scenario', 'set', 'duration_s', 'settle_s', 'mode', 'samples', 'seed', 'line_hz',
             'parameters', 'maps')
PARAM_KEYS = ('values', 'range', 'num', 'scale')
#: the metric columns of a row, after the parameters and status
METRICS = ('detuning_rms_hz', 'detuning_peak_hz', 'line_amplitude_hz', 'piezo_peak_v', 'steps',
           'open_loop_detuning_rms_hz', 'piezo_at_limit_fraction', 'amplifier_compressed_fraction')
STATUS_COLUMNS = ('status', 'stable')
#: the whole-number columns of a cryomodule row (int64 in the Parquet table)
INT_COLUMNS = ('n_cavities', 'cavities_completed', 'worst_cavity')


class SweepInterrupted(Exception):
    """A sweep stopped before its end (Ctrl-C, a dead pool); the finished points are kept."""


@dataclass
class ParamSpec:
    name: str
    values: list | None = None
    lo: float = math.nan
    hi: float = math.nan
    num: int = 0
    scale: str = 'linear'
    integer: bool = False

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        if self.scale == 'log':
            v = np.logspace(math.log10(self.lo), math.log10(self.hi), self.num)
        else:
            v = np.linspace(self.lo, self.hi, self.num)
        v[0] = self.lo                      # the ends exactly as given
        if self.num > 1:
            v[-1] = self.hi
        return [self._typed(x) for x in v]

    def draw(self, rng: np.random.Generator):
        if self.values is not None:
            return self.values[int(rng.integers(len(self.values)))]
        u = float(rng.random())
        if self.scale == 'log':
            x = math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        else:
            x = self.lo + u * (self.hi - self.lo)
        return self._typed(x)

    def _typed(self, x):
        return int(round(float(x))) if self.integer else float(x)


@dataclass
class SweepSpec:
    source: str
    scenario: str
    fixed: dict[str, Any]
    duration_s: float
    settle_s: float
    mode: str
    samples: int
    seed: int
    line_hz: float
    parameters: list[ParamSpec]
    maps: list[tuple[str, str]]
    #: the spec as read (YAML mapping), for the output directory and the workers
    raw: dict = field(default_factory=dict)
    #: the base is a cryomodule (every point one cryomodule run, :mod:`virtual_cavity.sim.linac`)
    cryomodule: bool = False

    @property
    def metrics(self) -> tuple[str, ...]:
        """The metric columns of a row."""
        return L.METRICS if self.cryomodule else METRICS

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    def digest(self) -> str:
        """A hash of the spec's content (what --resume checks)."""
        return hashlib.sha256(json.dumps(self.raw, sort_keys=True, default=str).encode()
                              ).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# scenarios of the points


def load_base(scenario) -> Scenario | CM.CryomoduleScenario:
    """The base of a spec's ``scenario``: a scenario, or a cryomodule for a cryomodule file."""
    if CM.is_cryomodule_file(scenario):
        return CM.load_cryomodule(scenario)
    return C.load_scenario(scenario)


def single(base: Scenario | CM.CryomoduleScenario) -> Scenario:
    """The single-cavity scenario of a base (a cryomodule's: the one its cavities start from)."""
    return base.base if isinstance(base, CM.CryomoduleScenario) else base


def apply_overrides(sc: Scenario | CM.CryomoduleScenario, overrides: dict[str, Any], src: str):
    """``sc`` with dotted overrides (as ``--set``: ``tuner_node.kp``, ``/**.run.seed``, a bare
    name meaning ``/**``; of a cryomodule also ``cryomodule.NAME``, to its section), validated;
    a :class:`ConfigError` names ``src`` and the key."""
    if isinstance(sc, CM.CryomoduleScenario):
        return _apply_cryomodule(sc, overrides, src)
    sections: dict[str, dict[str, Any]] = {}
    for k, v in overrides.items():
        sec, rest = C._split_section(str(k))
        sections.setdefault(sec, {})[rest] = v
    nested = {s: C._nest(d, src, s) for s, d in sections.items()}
    sc = C._apply_sections(sc, nested, src)
    C.validate(sc, src)
    return sc


_CM_PREFIX = f'/**.{CM.SECTION}.'


def _apply_cryomodule(cms: CM.CryomoduleScenario, overrides: dict[str, Any], src: str):
    """:func:`apply_overrides` of a cryomodule: ``cryomodule.NAME`` to its section, the rest to
    its base; validated as a cryomodule file is."""
    section, rest = {}, {}
    for k, v in overrides.items():
        full = C.full_key(str(k))
        if full.startswith(_CM_PREFIX):
            section[full[len(_CM_PREFIX):]] = v
        else:
            rest[k] = v
    prefix = _CM_PREFIX[:-1]
    cm = C._update(cms.cm, C._nest(section, src, prefix), src, prefix) if section else cms.cm
    out = CM.CryomoduleScenario(apply_overrides(cms.base, rest, src) if rest else cms.base, cm)
    CM.validate(out, src)
    return out


def value_of(sc: Scenario | CM.CryomoduleScenario, name: str):
    """The value of the dotted parameter ``name`` in ``sc`` (``tuner_node.kp`` -> sc.tuner.kp,
    ``/**.piezo.delay_s`` or ``piezo.delay_s`` -> sc.plant.piezo.delay_s; of a cryomodule
    ``cryomodule.n_cavities`` -> sc.cm.n_cavities, the others its base's); None if unknown."""
    if isinstance(sc, CM.CryomoduleScenario):
        full = C.full_key(name)
        if full.startswith(_CM_PREFIX):
            return getattr(sc.cm, full[len(_CM_PREFIX):], None)
        return value_of(sc.base, name)
    sec, rest = C._split_section(name)
    parts = rest.split('.')
    if sec == 'llrf_node':
        obj = sc.llrf
    elif sec == 'tuner_node':
        obj = sc.tuner
    elif parts[0] == 'run':
        obj, parts = sc.run, parts[1:]
    else:
        obj = sc.plant
    for p in parts:
        if not dataclasses.is_dataclass(obj) or not hasattr(obj, p):
            return None
        obj = getattr(obj, p)
    return obj


# --------------------------------------------------------------------------------------------
# the spec


def _err(src, key, msg):
    return ConfigError(src, key, msg)


def _number(src, key, v):
    """``v`` as a finite float (an end of a swept range)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise _err(src, key, f'expected a number, got {v!r}') from None
    v = float(v)
    if not math.isfinite(v):
        raise _err(src, key, f'must be finite, got {v!r}')
    return v


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec; a bad one is a :class:`ConfigError` naming the key."""
    src = str(path)
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise _err(src, '<file>', f'cannot read: {e.strerror or e}') from None
    except yaml.YAMLError as e:
        raise _err(src, '<file>', f'not valid YAML: {e}') from None
    return spec_from_mapping(raw, src)


def spec_from_mapping(raw: Any, src: str = '<spec>') -> SweepSpec:
    """:func:`load_spec` of an already parsed mapping."""
    if not isinstance(raw, dict):
        raise _err(src, '<top level>', 'expected a mapping with ' + ', '.join(SPEC_KEYS))
    for k in raw:
        if k not in SPEC_KEYS:
            raise _err(src, str(k), 'unknown key (allowed: ' + ', '.join(SPEC_KEYS) + ')')
    if 'scenario' not in raw:
        raise _err(src, 'scenario', 'missing: the base scenario of the points')
    scenario = str(raw['scenario'])
    fixed = raw.get('set') or {}
    if not isinstance(fixed, dict):
        raise _err(src, 'set', 'expected a mapping of parameter: value')
    try:
        base = load_base(scenario)
        base = apply_overrides(base, fixed, f'{src}: set')
    except ConfigError as e:
        where = 'set' if e.source.endswith('set') else 'scenario'
        raise ConfigError(src, where if e.key == where else f'{where}: {e.key}', e.message,
                          e.value) from None
    # the spec's own numbers are a run's: the same unit and range ('duration_s = 0: expected
    # seconds in 1e-6 .. 1e6')
    duration = C.check_like(src, 'duration_s', raw.get('duration_s', 0.3), 'run.duration_s')
    plant = single(base).plant
    if int(round(duration / plant.ts_s)) < 1:
        raise ConfigError(src, 'duration_s', f'shorter than one sample (ts_s = '
                          f'{plant.ts_s:g} s)', duration)
    settle = C.check_like(src, 'settle_s', raw.get('settle_s', min(0.1, duration / 2)),
                          'run.settle_s')
    if settle >= duration:
        raise _err(src, 'settle_s', f'{settle} s leaves no metrics window in duration_s = '
                   f'{duration} s')
    mode = raw.get('mode', 'grid')
    if mode not in ('grid', 'random'):
        raise _err(src, 'mode', f'{mode!r} is not allowed (allowed: grid, random)')
    samples = raw.get('samples', 0)
    if mode == 'random':
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise _err(src, 'samples', f'a random sweep needs a whole number >= 1, got {samples!r}')
    seed = C.check_like(src, 'seed', raw.get('seed', 0), 'run.seed')
    line_hz = C.check_like(src, 'line_hz', raw.get('line_hz', plant.microphonics.line_hz),
                           'microphonics.line_hz')
    prm = raw.get('parameters')
    if not isinstance(prm, dict) or not prm:
        raise _err(src, 'parameters', 'expected a non-empty mapping of parameter: {values: [...]}'
                   ' or {range: [lo, hi], num: N, scale: linear|log}')
    params = [_param(src, str(name), body, base, mode) for name, body in prm.items()]
    names = [p.name for p in params]
    maps_raw = raw.get('maps')
    if maps_raw is None:
        maps = [(names[0], names[1])] if len(names) >= 2 else []
    else:
        if not isinstance(maps_raw, list):
            raise _err(src, 'maps', 'expected a list of [x, y] parameter pairs')
        maps = []
        for i, m in enumerate(maps_raw):
            if (not isinstance(m, (list, tuple)) or len(m) != 2
                    or any(str(x) not in names for x in m)):
                raise _err(src, f'maps[{i}]', f'expected two swept parameters (of: '
                           f'{", ".join(names)}), got {m!r}')
            maps.append((str(m[0]), str(m[1])))
    return SweepSpec(src, scenario, dict(fixed), duration, settle, mode, int(samples), seed,
                     line_hz, params, maps, raw=raw,
                     cryomodule=isinstance(base, CM.CryomoduleScenario))


def _param(src: str, name: str, body: Any, base, mode: str) -> ParamSpec:
    key = f'parameters.{name}'
    current = value_of(base, name)
    if current is None or dataclasses.is_dataclass(current):
        raise _err(src, key, 'unknown parameter (name it as for --set: tuner_node.kp, '
                   '/**.piezo.delay_s, /**.run.seed, ...' + (
                       ', cryomodule.n_cavities, ...)' if isinstance(base, CM.CryomoduleScenario)
                       else ')'))
    if not isinstance(body, dict):
        raise _err(src, key, 'expected {values: [...]} or {range: [lo, hi], num: N}')
    for k in body:
        if k not in PARAM_KEYS:
            raise _err(src, f'{key}.{k}', 'unknown key (allowed: ' + ', '.join(PARAM_KEYS) + ')')
    if isinstance(current, list) and 'values' not in body:
        raise _err(src, key, 'a list parameter (e.g. the modal couplings) is swept over '
                   'values: [[...], [...]] only')
    integer = isinstance(current, int) and not isinstance(current, bool)
    if 'values' in body:
        if 'range' in body:
            raise _err(src, key, 'give values or range, not both')
        vals = body['values']
        if not isinstance(vals, list) or not vals:
            raise _err(src, f'{key}.values', 'empty: expected a non-empty list')
        ps = ParamSpec(name, values=list(vals), integer=integer)
    elif 'range' in body:
        rng = body['range']
        if not isinstance(rng, list) or len(rng) != 2:
            raise _err(src, f'{key}.range', f'expected [lo, hi], got {rng!r}')
        lo = _number(src, f'{key}.range', rng[0])
        hi = _number(src, f'{key}.range', rng[1])
        if not hi > lo:
            raise _err(src, f'{key}.range', f'empty range [{lo}, {hi}]: hi must be above lo')
        scale = body.get('scale', 'linear')
        if scale not in ('linear', 'log'):
            raise _err(src, f'{key}.scale', f'{scale!r} is not allowed (allowed: linear, log)')
        if scale == 'log' and not lo > 0:
            raise _err(src, f'{key}.range', f'a log scale needs lo > 0, got {lo}')
        num = body.get('num', 0 if mode == 'grid' else 1)
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            if mode == 'grid':
                raise _err(src, f'{key}.num', f'a grid range needs num >= 1, got {num!r}')
        ps = ParamSpec(name, lo=lo, hi=hi, num=int(num) if isinstance(num, int) else 1,
                       scale=scale, integer=integer)
    else:
        raise _err(src, key, 'expected values: [...] or range: [lo, hi]')
    # every value of a list, and the ends of a range, must make a valid scenario
    probe = ps.values if ps.values is not None else [ps._typed(ps.lo), ps._typed(ps.hi)]
    for v in probe:
        try:
            apply_overrides(base, {name: v}, src)
        except ConfigError as e:
            raise ConfigError(src, key, e.message, v) from None
    return ps


def points(spec: SweepSpec) -> list[dict[str, Any]]:
    """The points of the sweep, in order (index = position)."""
    if spec.mode == 'grid':
        return [dict(zip(spec.names, combo))
                for combo in itertools.product(*(p.grid() for p in spec.parameters))]
    rng = np.random.default_rng(spec.seed)
    return [{p.name: p.draw(rng) for p in spec.parameters} for _ in range(spec.samples)]


# --------------------------------------------------------------------------------------------
# one point


class _WindowMetrics:
    """A sink of the engine: the metrics over t >= settle_s, summed block by block."""

    def __init__(self, ts_s: float, settle_s: float, line_hz: float) -> None:
        self.k0 = int(round(settle_s / ts_s))
        self.ts = ts_s
        self.w = 2.0 * math.pi * line_hz
        self.sum2 = 0.0
        self.peak = 0.0
        self.lock = 0j
        self.count = 0
        self.piezo_peak = 0.0
        self.steps = 0

    def write_block(self, blk, k0: int) -> None:
        n = len(blk)
        self.steps = k0 + n
        start = max(0, self.k0 - k0)
        if start >= n:
            return
        det = blk.data['detuning_hz'][start:]
        pv = blk.data['piezo_v'][start:]
        t = blk.data['t_s'][start:]
        self.sum2 += float(np.dot(det, det))
        self.peak = max(self.peak, float(np.max(np.abs(det))))
        self.piezo_peak = max(self.piezo_peak, float(np.max(np.abs(pv))))
        self.lock += complex(np.sum(det * np.exp(-1j * self.w * t)))
        self.count += len(det)

    def result(self) -> dict[str, float]:
        if self.count == 0:
            return {'detuning_rms_hz': math.nan, 'detuning_peak_hz': math.nan,
                    'line_amplitude_hz': math.nan, 'piezo_peak_v': math.nan, 'steps': self.steps}
        return {'detuning_rms_hz': math.sqrt(self.sum2 / self.count),
                'detuning_peak_hz': self.peak,
                'line_amplitude_hz': 2.0 * abs(self.lock) / self.count,
                'piezo_peak_v': self.piezo_peak, 'steps': self.steps}


_BASE_CACHE: dict[str, tuple[str, Scenario | CM.CryomoduleScenario]] = {}
#: the open loop's detuning RMS [Hz] of a point, by its plant, RF controller and run sections
#: and the window (the tuner's parameters are not used with the loop open)
_OPEN_LOOP_CACHE: dict[str, float] = {}


def _open_loop_rms(sc: Scenario, duration: float, settle: float, line_hz: float) -> float:
    """The detuning RMS [Hz] over the window of ``sc`` with the tuner loop open (cached)."""
    # local: the engine (numba kernels) only when a point runs
    from virtual_cavity.sim.engine import open_loop_variant, run_inprocess
    key = json.dumps([dataclasses.asdict(sc.plant), dataclasses.asdict(sc.llrf),
                      dataclasses.asdict(sc.run), duration, settle], sort_keys=True, default=str)
    if key not in _OPEN_LOOP_CACHE:
        if len(_OPEN_LOOP_CACHE) > 64:
            _OPEN_LOOP_CACHE.clear()
        sink = _WindowMetrics(sc.plant.ts_s, settle, line_hz)
        res = run_inprocess(open_loop_variant(sc), duration_s=duration, sinks=[sink],
                            keep_series=False, block_steps=BLOCK_STEPS)
        _OPEN_LOOP_CACHE[key] = (sink.result()['detuning_rms_hz'] if res.status == 'completed'
                                 else math.nan)
    return _OPEN_LOOP_CACHE[key]


def _base(raw: dict, src: str) -> Scenario | CM.CryomoduleScenario:
    key = json.dumps(raw, sort_keys=True, default=str)
    hit = _BASE_CACHE.get(src)
    if hit is None or hit[0] != key:
        spec = spec_from_mapping(raw, src)
        base = apply_overrides(load_base(spec.scenario), spec.fixed, f'{src}: set')
        _BASE_CACHE[src] = hit = (key, base)
    return hit[1]


def run_point(raw: dict, src: str, index: int, values: dict[str, Any]) -> dict[str, Any]:
    """Run one point of the spec ``raw`` (the parsed YAML): its row.  Never raises for a point
    that fails: the row says so.  A pure function of its arguments (any process, any host)."""
    # local: the engine (numba kernels) only when a point runs: vcav builds its parser from this
    # module
    from virtual_cavity.sim.engine import run_inprocess

    base = _base(raw, src)
    duration = float(raw.get('duration_s', 0.3))
    settle = float(raw.get('settle_s', min(0.1, duration / 2)))
    line_hz = float(raw.get('line_hz', single(base).plant.microphonics.line_hz))
    row: dict[str, Any] = {'point': index, **values}
    cryomodule = isinstance(base, CM.CryomoduleScenario)
    try:
        sc = apply_overrides(base, values, f'point {index}')
    except ConfigError as e:
        return row | {'status': 'invalid', 'stable': False, 'reason': f'{e.key}: {e.message}'} \
            | {m: math.nan for m in (L.METRICS if cryomodule else METRICS)}
    if cryomodule:
        return row | _cryomodule_point(sc, duration, settle)
    sink = _WindowMetrics(sc.plant.ts_s, settle, line_hz)
    counts = WindowCounts(sc, expected_n=int(round(duration / sc.plant.ts_s)), settle_s=settle)
    ol_rms = math.nan
    try:
        res = run_inprocess(sc, duration_s=duration, sinks=[sink, counts], keep_series=False,
                            block_steps=BLOCK_STEPS)
        status, reason = res.status, res.reason
        if sc.tuner.algorithm != 'none':        # (every such row has the reference)
            ol_rms = _open_loop_rms(sc, duration, settle, line_hz)
    except Exception as e:  # noqa: BLE001 - a failing point is a row, not a crash of the sweep
        status, reason = 'failed', f'{type(e).__name__}: {e}'
    m = sink.result() | {'open_loop_detuning_rms_hz': ol_rms} | counts.result()
    status, reason = judge(status, reason, m, sc.run)
    stable = status == 'completed' and all(
        math.isfinite(m[k]) for k in ('detuning_rms_hz', 'detuning_peak_hz'))
    return row | {'status': status, 'stable': stable, 'reason': reason} | m


def _cryomodule_point(cms: CM.CryomoduleScenario, duration: float, settle: float) -> dict:
    """The status, stable, reason and metrics of a cryomodule point (never raises)."""
    try:
        r = L.cryomodule_row(cms, duration, settle)
    except Exception as e:  # noqa: BLE001 - a failing point is a row, not a crash of the sweep
        r = {'status': 'failed', 'reason': f'{type(e).__name__}: {e}'} | {
            m: math.nan for m in L.METRICS}
    stable = r['status'] == 'completed' and all(
        math.isfinite(r[k]) for k in ('detuning_rms_hz_worst', 'amplitude_error_rel_rms_worst'))
    return {'status': r['status'], 'stable': stable, 'reason': r['reason']} | {
        m: r[m] for m in L.METRICS}


def run_points(raw: dict, src: str, items: list) -> list[dict[str, Any]]:
    """:func:`run_point` of every ``(index, values)`` of ``items``: one task of a pool or a
    cluster (a few points per task: the task overhead of Dask is about a millisecond)."""
    return [run_point(raw, src, i, p) for i, p in items]


def _chunks(todo: list, workers: int) -> list[list]:
    size = max(1, min(8, len(todo) // max(1, 4 * workers)))
    return [todo[i:i + size] for i in range(0, len(todo), size)]


# --------------------------------------------------------------------------------------------
# the sweep


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the sweep (which keeps the finished points and stops them)."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _executor_local(workers: int):

    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context('fork'),
                                  initializer=_ignore_sigint)


def run_sweep(spec: SweepSpec, out: str | Path, workers: int = 2, scheduler: str | None = None,
              resume: bool = False, todo_limit: int | None = None) -> dict[str, Any]:
    """Run every point of ``spec`` not yet in ``out``; write the table; return the summary.

    ``workers``: processes of the local pool (1: in this process); ``scheduler``: a Dask
    scheduler address (``tcp://HOST:8786``) or ``'local'`` (a LocalCluster of ``workers``
    processes).  ``resume``: keep the rows of ``out/points.jsonl`` written by the same spec and
    run only the others (without it the directory's sweep is started afresh).
    ``todo_limit``: stop after that many new points (tests: an interrupted sweep).
    Raises :class:`SweepInterrupted` (after writing the table of the finished points) on
    Ctrl-C or a broken pool.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / 'points.jsonl'
    meta = out / 'sweep.json'
    pts = points(spec)
    done: dict[int, dict] = {}
    if resume and jsonl.exists():
        old = json.loads(meta.read_text()) if meta.exists() else {}
        if old.get('spec_digest') != spec.digest():
            raise ConfigError(spec.source, '<file>', f'--resume: {out} holds a sweep of another '
                              'spec (spec_digest differs); use another --out or drop --resume')
        for line in jsonl.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue                     # a line cut by a kill
            done[int(row['point'])] = row
    else:
        jsonl.write_text('')
    (out / 'spec.yaml').write_text(yaml.safe_dump(spec.raw, sort_keys=False))
    todo = [(i, p) for i, p in enumerate(pts) if i not in done]
    if todo_limit is not None:
        todo = todo[:todo_limit]
    summary = {'spec': spec.source, 'spec_digest': spec.digest(), 'points': len(pts),
               'resumed_points': len(done), 'scheduler': scheduler or f'local ({workers})'}
    meta.write_text(json.dumps(summary | {'finished': False}, indent=2))
    log.info('sweep %s: %d points (%d kept), %d to run on %s', spec.source, len(pts), len(done),
             len(todo), f'Dask {scheduler}' if scheduler else f'{workers} local worker(s)')
    t0 = time.perf_counter()
    new_steps = 0
    interrupted = None
    with open(jsonl, 'a') as fh:
        def record(row):
            nonlocal new_steps
            done[int(row['point'])] = row
            fh.write(json.dumps(row, default=_json_default) + '\n')
            fh.flush()
            new_steps += _cavity_steps(row)
        try:
            for row in _results(spec, todo, workers, scheduler):
                record(row)
        except KeyboardInterrupt:
            interrupted = 'interrupted (Ctrl-C)'
        except SweepInterrupted as e:
            interrupted = str(e)
    wall = time.perf_counter() - t0
    rows = [done[i] for i in sorted(done)]
    write_table(out / 'results.csv', spec.names, rows, spec.metrics)
    write_parquet(out / 'results.parquet', spec.names, rows, spec.metrics)
    ts = single(_base(spec.raw, spec.source)).plant.ts_s
    summary |= {'finished_points': len(rows), 'new_points': len(rows) - summary['resumed_points'],
                'new_run_steps': new_steps, 'wall_s': wall,
                'run_steps_per_s': new_steps / wall if wall > 0 else math.nan,
                'simulated_cavity_s': new_steps * ts,
                'cavity_s_per_wall_s': new_steps * ts / wall if wall > 0 else math.nan,
                'load_average_1min': os.getloadavg()[0],
                'counts': _counts(rows), 'finished': len(rows) == len(pts) and not interrupted}
    meta.write_text(json.dumps(summary, indent=2, default=_json_default))
    if interrupted:
        raise SweepInterrupted(f'{interrupted}: {len(rows)} of {len(pts)} points done, kept in '
                               f'{jsonl}; run again with --resume to continue')
    return summary


def _cavity_steps(row: dict) -> int:
    """The steps of one cavity a row ran (its ``steps`` x its ``n_cavities``, 1 without)."""
    steps, n = row.get('steps'), row.get('n_cavities', 1)
    ok = all(isinstance(x, (int, float)) and math.isfinite(x) for x in (steps, n))
    return int(steps) * int(n) if ok else 0


def _counts(rows):
    c: dict[str, int] = {}
    for r in rows:
        c[r['status']] = c.get(r['status'], 0) + 1
    return c


def _results(spec: SweepSpec, todo, workers: int, scheduler: str | None) -> Iterable[dict]:
    raw, src = spec.raw, spec.source
    if scheduler:
        yield from _results_dask(raw, src, todo, workers, scheduler)
        return
    if workers <= 1 or len(todo) <= 1:
        for i, p in todo:
            yield run_point(raw, src, i, p)
        return

    _preload(raw, src)                      # the forked workers inherit it
    ex = _executor_local(workers)
    try:
        futs = [ex.submit(run_points, raw, src, c) for c in _chunks(todo, workers)]
        for f in cf.as_completed(futs):
            try:
                yield from f.result()
            except BrokenProcessPool:
                raise SweepInterrupted('a worker process died') from None
    finally:
        ex.shutdown(wait=False, cancel_futures=True)


def _preload(raw, src) -> None:
    """Read what every point needs once: the base scenario and a replayed disturbance."""
    # local: the engine only when a sweep runs (start-up of the CLI, as in run_point)
    from virtual_cavity.sim import engine

    plant = single(_base(raw, src)).plant
    if plant.microphonics.enabled and plant.microphonics.source == 'bag':
        engine.read_recorded(plant.microphonics.bag_path, plant.ts_s)


def _results_dask(raw, src, todo, workers, scheduler) -> Iterable[dict]:
    try:
        # local: dask is optional (extra 'sweep')
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ConfigError('--scheduler', scheduler, 'needs dask.distributed: pip install '
                          '"dask[distributed]" (or the package extra virtual_cavity[sweep])') from None
    cluster = None
    if scheduler == 'local':
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    elif scheduler == 'local-threads':                 # tests: no process start-up
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=False,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        n = max(workers, len(client.scheduler_info().get('workers', {})) or workers)
        futs = [client.submit(run_points, raw, src, c, pure=False) for c in _chunks(todo, n)]
        for f in as_completed(futs):
            yield from f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    raise TypeError(f'not JSON serialisable: {type(x).__name__}')


def write_table(path: Path, names: list[str], rows: list[dict],
                metrics: tuple[str, ...] = METRICS) -> Path:
    """The results as CSV: ``point``, the parameters, status, stable, ``metrics`` (a cryomodule
    sweep's: :data:`virtual_cavity.sim.linac.METRICS`), reason; floats with repr (17
    significant digits: the table gives the bits back)."""
    cols = ['point', *names, *STATUS_COLUMNS, *metrics, 'reason']
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([repr(v) if isinstance(v, float) else v for v in (r.get(c, '') for c in cols)])
    return path


def write_parquet(path: Path, names: list[str], rows: list[dict],
                  metrics: tuple[str, ...] = METRICS) -> Path | None:
    """The table of :func:`write_table` as Parquet (the same columns, typed: float64 metrics
    and parameters, int64 point and steps, bool stable), when pyarrow is installed (extra
    'sweep'); None without it."""
    try:
        # local: pyarrow is optional (extra 'sweep')
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    cols = ['point', *names, *STATUS_COLUMNS, *metrics, 'reason']
    data = {c: [r.get(c) for r in rows] for c in cols}
    for c in ('point', 'steps', *(x for x in INT_COLUMNS if x in metrics)):
        data[c] = [int(v) if isinstance(v, (int, float)) and math.isfinite(v) else None
                   for v in data[c]]
    pq.write_table(pa.table(data), path)
    return path


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """Rows of :func:`write_table` (numbers back as int/float, ``stable`` as bool)."""
    out = []
    with open(path, newline='') as fh:
        for r in csv.DictReader(fh):
            row: dict[str, Any] = {}
            for k, v in r.items():
                if k == 'stable':
                    row[k] = v == 'True'
                elif k in ('status', 'reason'):
                    row[k] = v
                else:
                    row[k] = _parse_number(v)
            out.append(row)
    return out


def _parse_number(v: str):
    try:
        return int(v)
    except ValueError:
        try:
            return float(v)
        except ValueError:
            return v

"""``vcav paper``: reproduce the paper's scenarios, figures and claims P1-P7 in one command.

    vcav paper --out DIR [--engine inprocess|distributed] [--duration S] [--jobs N]

What it runs (all on the same microphonics seed, ``run.seed`` of the scenarios):

- scenarios 1-5 with the 114 us piezo delay and without it (``piezo.delay_s = 0``, the paper's
  Fig. 6), plus the tuner-ADRC variants the claims need (raised observer poles; the best ADRC
  tuning the linear analysis finds with and without the delay);
- the tuner-open-loop baselines (``engine.open_loop_variant``) for the PI and the ADRC RF loop;
- the filling runs: a step set point (``llrf_node.setpoint_ramp_s = 0``), 10 ms, PI and ADRC in
  the RF loop, with each tuner controller and with the tuner open (claims P1, P2);
- an injection run per tuner controller: a band-limited white detuning disturbance (2 Hz RMS,
  4th-order Butterworth at 2 kHz, its own seed) added to the physical detuning, with the loop
  closed and open; the sensitivity is the cross-spectral ratio of the closed- to the open-loop
  detuning (H1 estimate, exact for a linear loop on identical inputs);
- ADRC-tuner combinations the linear model predicts unstable, with the nominal piezo limits and
  with the limits removed (claim P6).

It writes ``DIR/reproduction.md`` (the claims table and every figure it rests on, with their
definitions) and the PNG figures, and prints the wall time of every run.  The linear loop
analysis (:mod:`virtual_cavity.analysis.loop_analysis`) runs next to the simulations and its predictions
are shown beside the measurements.

The in-process runs go to a pool of ``--jobs`` worker processes (default: the number of CPUs,
at most 2).  With ``--engine distributed`` the scenario and filling runs go through
``virtual_cavity.launch.orchestrate.run_distributed`` one after the other; the injection runs use an
in-process loop in any case (they add a signal inside the plant step, which only the in-process
loop can).
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Sequence

import numpy as np
from scipy import signal

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.analysis import metrics as mx
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import RunResult, open_loop_variant, run_inprocess
from virtual_cavity.model.params import Scenario

DEFAULT_DURATION_S = 1.0
FILL_S = 0.01
STABILITY_S = 0.3
TIME_FIG_SPAN_S = 0.2
#: line styles of the spectra (runs that coincide stay visible)
SPEC_STYLES = ('-', '-', (0, (5, 3)), '-', (0, (5, 3)), (0, (1, 2)), '-', (0, (5, 3)))
INJ_RMS_HZ = 2.0
INJ_BAND_HZ = 2000.0
INJ_SEED = 1001
EXTRA_SEEDS = (2, 3)
NPERSEG = 2 ** 14
#: paper's figures
PAPER_SUPPRESSION = 5.0
PAPER_BANDWIDTH_HZ = 350.0
#: ADRC grids of the linear scan
ADRC_FO_HZ = (50, 100, 200, 300, 500, 700, 1000, 1500, 2000)
ADRC_KC_HZ = (25, 50, 100, 200, 300, 500, 1000, 2000)
#: the tuner ADRC combination used to show a clear instability (claim P6)
FAST_FO_HZ, FAST_KC_HZ = 2000.0, 2000.0
NO_DELAY = {'piezo.delay_s': 0.0}
#: the default plant's amplifier (plant.yaml: a 3.8 kW CW solid-state amplifier), which the
#: paper's scenario files replace by an ideal one: claim P1 is also read with it
REAL_AMP = {'amplifier.saturation_power_w': 3800.0, 'amplifier.latency_samples': 1,
            'amplifier.bandwidth_hz': 1.0e6}
#: and the LLRF's drive limit matched to it (1.2 x its saturation drive, anti-windup)
REAL_AMP_LIMIT = {**REAL_AMP, 'llrf_node.drive_limit': 0.8114}
#: P2's other reading: the motor tuner sets the resonance at zero field (no +600 Hz pre-tune)
PRETUNE_ZERO = {'electrical.pretune_field_v': 0.0}
#: P3a's other reading: no 80 Hz line
NO_LINE = {'microphonics.line_amplitude_hz': 0.0}
TWO_PI = 2 * math.pi
CTRL = {'1': ('PI', 'PI'), '2': ('ADRC', 'PI'), '3': ('ADRC', 'ADRC'), '4': ('PI', 'ADRC'),
        '5': ('ADRC', 'PI + AFF')}


def single_thread_blas():
    """Single-threaded BLAS inside the ``with`` block: the linear analysis works on small
    matrices (2x2 .. 90x90), where a multi-threaded BLAS only adds thread hand-offs (up to 100x
    slower on a loaded 2-core machine).  The engine does the same for its runs."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(limits=1, user_api='blas')


# --------------------------------------------------------------------------------------------
# what to run


@dataclass(frozen=True)
class RunSpec:
    key: str
    scenario: int
    overrides: tuple[tuple[str, object], ...]
    duration_s: float
    kind: str               # 'main' | 'open' | 'quiet' | 'fill' | 'inject' | 'stability'
    label: str
    open_loop: bool = False
    engine: str = 'inprocess'


def _ov(**kw) -> tuple[tuple[str, object], ...]:
    return tuple(sorted(kw.items()))


def _ovd(d: dict[str, object]) -> tuple[tuple[str, object], ...]:
    return tuple(sorted(d.items()))


def scenario_label(n: int, extra: str = '') -> str:
    rf, tu = CTRL[str(n)]
    return f'scenario {n} (RF {rf} / tuner {tu})' + (f', {extra}' if extra else '')


def adrc_overrides(fo_hz: float, kc_hz: float) -> dict[str, object]:
    return {'tuner_node.observer_pole_hz': float(fo_hz),
            'tuner_node.adrc_kc_rad_s': float(TWO_PI * kc_hz)}


QUIET = {'microphonics.enabled': False}
#: key suffix of the in-process copy of a run made on another engine
CHECK_SUFFIX = '_inprocess'


def twin_key(key: str) -> str:
    """The microphonics-free twin of a run (seed-independent: the seed only drives the
    microphonics)."""
    base = key.split('_seed')[0]
    return base + '_q'


def build_specs(duration_s: float, best_delay: tuple[float, float],
                best_nodelay: tuple[float, float], engine: str = 'inprocess') -> list[RunSpec]:
    d = duration_s
    specs: list[RunSpec] = []

    def add(spec: RunSpec, twin: bool = False):
        specs.append(spec)
        if twin and '_seed' not in spec.key:
            ov = dict(spec.overrides)
            ov.update(QUIET)
            specs.append(dataclasses.replace(
                spec, key=twin_key(spec.key), overrides=_ovd(ov), kind='quiet',
                label=spec.label + ', no microphonics'))
    # open-loop baselines (the delay is irrelevant with the tuner open)
    add(RunSpec('ol_pi', 1, (), d, 'open', 'tuner open loop (RF PI)', open_loop=True), twin=True)
    add(RunSpec('ol_adrc', 2, (), d, 'open', 'tuner open loop (RF ADRC)', open_loop=True), twin=True)
    for n in range(1, 6):
        add(RunSpec(f's{n}', n, (), d, 'main', scenario_label(n)), twin=True)
        add(RunSpec(f's{n}_nd', n, _ovd(NO_DELAY), d, 'main', scenario_label(n, 'no delay')), twin=True)
    # tuner ADRC variants (claim P5): raised observer poles, and the best tuning found
    add(RunSpec('s3_fo500', 3, _ovd(adrc_overrides(500, 50)), d, 'main',
                scenario_label(3, 'observer 500 Hz')), twin=True)
    add(RunSpec('s3_fo500_nd', 3, _ovd({**adrc_overrides(500, 50), **NO_DELAY}), d, 'main',
                scenario_label(3, 'observer 500 Hz, no delay')), twin=True)
    add(RunSpec('s3_best', 3, _ovd(adrc_overrides(*best_delay)), d, 'main',
                scenario_label(3, f'best ADRC (observer {best_delay[0]:g} Hz, '
                                  f'kc 2 pi {best_delay[1]:g} Hz)')), twin=True)
    add(RunSpec('s3_best_nd', 3, _ovd({**adrc_overrides(*best_nodelay), **NO_DELAY}), d, 'main',
                scenario_label(3, f'best ADRC, no delay (observer {best_nodelay[0]:g} Hz, '
                                  f'kc 2 pi {best_nodelay[1]:g} Hz)')), twin=True)
    # P3a under another reading of the open points: without the 80 Hz line
    for n in (1, 2, 5):
        add(RunSpec(f's{n}_noline', n, _ovd(NO_LINE), d, 'main',
                    scenario_label(n, 'no 80 Hz line')), twin=True)
    # seeds (spread of the measured suppression); their twins are those of seed 1
    for sd in EXTRA_SEEDS:
        add(RunSpec(f'ol_pi_seed{sd}', 1, _ov(**{'run.seed': sd}), d, 'open',
                    f'tuner open loop (RF PI), seed {sd}', open_loop=True))
        add(RunSpec(f's1_seed{sd}', 1, _ov(**{'run.seed': sd}), d, 'main',
                    scenario_label(1, f'seed {sd}')))
    # filling: step set point
    # the tuner loop closed from t = 0 (not at flat top as in the scenarios): claim P2 asks how
    # the tuner loop affects the filling
    step = {'llrf_node.setpoint_ramp_s': 0.0, 'tuner_node.enable_s': 0.0}
    for n in range(1, 6):
        add(RunSpec(f'fill_s{n}', n, _ovd(step), FILL_S, 'fill', scenario_label(n, 'step')))
    add(RunSpec('fill_ol_pi', 1, _ovd(step), FILL_S, 'fill', 'RF PI, tuner open, step',
                open_loop=True))
    add(RunSpec('fill_ol_adrc', 2, _ovd(step), FILL_S, 'fill', 'RF ADRC, tuner open, step',
                open_loop=True))
    # P1 with the default plant's 3.8 kW amplifier (without and with the matched drive limit)
    for n in (1, 2):
        add(RunSpec(f'fill_amp_s{n}', n, _ovd({**step, **REAL_AMP}), FILL_S, 'fill',
                    scenario_label(n, 'step, 3.8 kW amplifier')))
        add(RunSpec(f'fill_amplim_s{n}', n, _ovd({**step, **REAL_AMP_LIMIT}), FILL_S, 'fill',
                    scenario_label(n, 'step, 3.8 kW amplifier, drive limit')))
    # P2 under the other reading: no motor pre-tune (resonance at zero field)
    for n in (1, 2):
        add(RunSpec(f'fill_pt0_s{n}', n, _ovd({**step, **PRETUNE_ZERO}), FILL_S, 'fill',
                    scenario_label(n, 'step, no pre-tune')))
    add(RunSpec('fill_pt0_ol_pi', 1, _ovd({**step, **PRETUNE_ZERO}), FILL_S, 'fill',
                'RF PI, tuner open, step, no pre-tune', open_loop=True))
    add(RunSpec('fill_pt0_ol_adrc', 2, _ovd({**step, **PRETUNE_ZERO}), FILL_S, 'fill',
                'RF ADRC, tuner open, step, no pre-tune', open_loop=True))
    # injection (measured sensitivity): always in-process; the response to the injection is
    # the injected run minus the same run without it (s1, s3, s5, s1_nd)
    add(RunSpec('inj_ol', 1, (), d, 'inject', 'injection, tuner open loop', open_loop=True))
    add(RunSpec('inj_s1', 1, (), d, 'inject', 'injection, ' + scenario_label(1)))
    add(RunSpec('inj_s3', 3, (), d, 'inject', 'injection, ' + scenario_label(3)))
    add(RunSpec('inj_s5', 5, (), d, 'inject', 'injection, ' + scenario_label(5)))
    add(RunSpec('inj_s1_nd', 1, _ovd(NO_DELAY), d, 'inject',
                'injection, ' + scenario_label(1, 'no delay')))
    # instability (claim P6): fast tuner ADRC, both RF controllers; nominal and removed limits
    fast = {**adrc_overrides(FAST_FO_HZ, FAST_KC_HZ), 'tuner_node.enable_s': 0.0}
    wide = {'piezo.v_min': -1e9, 'piezo.v_max': 1e9, 'tuner_node.v_min': -1e9,
            'tuner_node.v_max': 1e9}
    st = min(STABILITY_S, d)
    for n in (4, 3):
        add(RunSpec(f'fast_s{n}', n, _ovd(fast), st, 'stability',
                    scenario_label(n, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz')))
        add(RunSpec(f'fast_s{n}_wide', n, _ovd({**fast, **wide}), st, 'stability',
                    scenario_label(n, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz, no piezo limits')))
    add(RunSpec('fast_s4_wide_nd', 4, _ovd({**fast, **wide, **NO_DELAY}), st, 'stability',
                scenario_label(4, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz, no piezo limits, '
                                  'no delay')))
    if engine != 'inprocess':
        # the paper's scenario and filling runs on the requested engine; each also in-process,
        # to check the engines agree (bit-identical); every auxiliary run in-process
        chosen = {f's{n}' for n in range(1, 6)} | {f's{n}_nd' for n in range(1, 6)} | {
            sp.key for sp in specs if sp.kind == 'fill'}
        out = []
        for sp in specs:
            if sp.key in chosen:
                out.append(dataclasses.replace(sp, engine=engine))
                out.append(dataclasses.replace(sp, key=sp.key + CHECK_SUFFIX))
            else:
                out.append(sp)
        specs = out
    return specs


def load_spec(spec: RunSpec) -> Scenario:
    sc = load_scenario(spec.scenario, dict(spec.overrides) or None)
    return open_loop_variant(sc) if spec.open_loop else sc


# --------------------------------------------------------------------------------------------
# running


def injection_signal(n: int, ts_s: float, rms_hz: float = INJ_RMS_HZ,
                     band_hz: float = INJ_BAND_HZ, seed: int = INJ_SEED) -> np.ndarray:
    """Band-limited white noise [Hz]: 4th-order Butterworth low pass, scaled to ``rms_hz``."""
    rng = np.random.Generator(np.random.PCG64(seed))
    w = rng.standard_normal(n)
    sos = signal.butter(4, band_hz, fs=1.0 / ts_s, output='sos')
    x = signal.sosfilt(sos, w)
    x *= rms_hz / math.sqrt(np.mean(x ** 2))
    x[0] = 0.0
    return x


def run_with_injection(sc: Scenario, duration_s: float, injection_hz: np.ndarray) -> RunResult:
    """The in-process loop of :func:`virtual_cavity.sim.engine.run_inprocess` with an additive
    detuning ``injection_hz[k]`` (k >= 1) in the plant, through its static offset
    ``Plant.offset_hz``, so the cavity and the tuner both see it.  With a zero injection the
    series is bit-identical to the engine's (a test checks it)."""
    return run_inprocess(sc, duration_s, detuning_injection_hz=injection_hz)


def _distributed(sc: Scenario, duration_s: float):
    try:
        from virtual_cavity.launch import orchestrate
        fn = orchestrate.run_distributed
    except (ImportError, AttributeError) as e:  # pragma: no cover - depends on the install
        raise RuntimeError(f'the distributed engine is not available ({e})') from None
    with tempfile.TemporaryDirectory(prefix='vcav_paper_') as tmp:
        return fn(sc, duration_s, tmp)


def execute(spec: RunSpec) -> dict[str, object]:
    """Run one spec; return a compact, picklable result (metrics, spectra, arrays)."""
    t0 = time.perf_counter()
    sc = load_spec(spec)
    ts = sc.plant.ts_s
    if spec.kind == 'inject':
        n = int(round(spec.duration_s / ts))
        inj = injection_signal(n, ts)
        res = run_with_injection(sc, spec.duration_s, inj)
    elif spec.engine == 'distributed':
        res = _distributed(sc, spec.duration_s)
        inj = None
    else:
        res = run_inprocess(sc, spec.duration_s)
        inj = None
    wall = time.perf_counter() - t0
    ser = res.series
    line_hz = sc.plant.microphonics.line_hz if sc.plant.microphonics.enabled else 0.0
    m = mx.compute(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg, sc.run.settle_s, line_hz,
                   forward_w_per_v2=mx.forward_w_per_v2(sc.plant))
    out: dict[str, object] = {
        'key': spec.key, 'label': spec.label, 'kind': spec.kind, 'status': res.status,
        'reason': res.reason, 'stopped_at_s': res.stopped_at_s, 'clips': res.piezo_clip_count,
        'wall_s': wall, 'sim_s': len(ser) * ts, 'ts_s': ts, 'metrics': m,
        'engine': getattr(res, 'engine', spec.engine) if spec.kind != 'inject' else 'inprocess',
        'seed': sc.run.seed}
    t = ser.t_s
    t0w = m.get('settle_s', 0.0)
    det = ser.detuning_hz
    vmax = min(abs(sc.tuner.v_min), abs(sc.tuner.v_max), abs(sc.plant.piezo.v_min),
               abs(sc.plant.piezo.v_max))
    out['saturated_samples'] = int(np.count_nonzero(np.abs(ser.piezo_v) >= vmax * (1 - 1e-9)))
    out['t0_window_s'] = t0w
    if spec.kind in ('main', 'open', 'inject', 'quiet'):
        out['det_full'] = det.copy()
        if inj is not None:
            out['injection'] = inj[:len(det)].copy()
    if spec.kind == 'fill':
        amp, ph = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
        out['fill'] = {'t_s': t.copy(), 'v_abs': np.abs(ser.probe), 'amp': amp, 'ph': ph,
                       'det': det.copy(), 'piezo_v': ser.piezo_v.copy()}
    if spec.kind == 'stability':
        late = det[t >= min(0.1, 0.5 * t[-1])] if len(t) else det
        n_half = len(late) // 2
        rms = lambda x: float(np.sqrt(np.mean(x ** 2))) if len(x) else math.nan  # noqa: E731
        out['det_rms_first_half'] = rms(late[:n_half])
        out['det_rms_second_half'] = rms(late[n_half:])
        out['det_peak'] = float(np.max(np.abs(late))) if len(late) else math.nan
        out['piezo_peak'] = float(np.max(np.abs(ser.piezo_v))) if len(det) else math.nan
    return out


def run_all(specs: Sequence[RunSpec], jobs: int, log: Callable[[str], None]) -> dict[str, dict]:
    """Run every spec (in-process ones in a process pool, distributed ones one by one)."""
    results: dict[str, dict] = {}

    def done(r):
        results[r['key']] = r
        extra = f" - {r['reason']}" if r['reason'] else ''
        log(f"  {r['wall_s']:6.2f} s wall  {r['sim_s']:.3g} s simulated  [{r['engine']}] "
            f"{r['label']}: {r['status']}{extra}")

    pool_specs = [s for s in specs if s.engine == 'inprocess' or s.kind == 'inject']
    seq_specs = [s for s in specs if s not in pool_specs]
    # longest first keeps both workers busy to the end
    pool_specs.sort(key=lambda s: -s.duration_s)
    if jobs > 1 and len(pool_specs) > 1:
        # fresh interpreters (no state shared with the parent's numpy/BLAS threads)
        ctx = multiprocessing.get_context('spawn')
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
            futs = [ex.submit(execute, s) for s in pool_specs]
            for fut in cf.as_completed(futs):
                done(fut.result())
    else:
        for s in pool_specs:
            done(execute(s))
    for s in seq_specs:
        done(execute(s))
    return results


# --------------------------------------------------------------------------------------------
# analysis helpers


def h1_sensitivity(x_open: np.ndarray, y_closed: np.ndarray, ts_s: float,
                   nperseg: int = NPERSEG):
    """Sensitivity estimate from the open- and closed-loop detuning of identical inputs.

    Returns ``(f, H1, ratio)`` with ``H1 = P_xy / P_xx`` (cross-spectral, complex) and
    ``ratio = sqrt(P_yy / P_xx)`` (plain spectra ratio), Welch, Hann, 50 % overlap.
    """
    n = min(len(x_open), len(y_closed))
    x, y = x_open[:n], y_closed[:n]
    nper = min(nperseg, n)
    f, pxx = signal.welch(x, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    _, pyy = signal.welch(y, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    _, pxy = signal.csd(x, y, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    with np.errstate(divide='ignore', invalid='ignore'):
        return f, pxy / pxx, np.sqrt(pyy / pxx)


def band_median(f: np.ndarray, mag: np.ndarray, centres: np.ndarray,
                frac_octave: float = 1 / 3) -> np.ndarray:
    """Median of ``mag`` in fractional-octave bands around ``centres`` (nearest bin if empty)."""
    out = np.empty(len(centres))
    half = 2 ** (frac_octave / 2)
    for i, fc in enumerate(centres):
        sel = (f >= fc / half) & (f <= fc * half)
        out[i] = np.median(mag[sel]) if np.any(sel) else mag[np.argmin(np.abs(f - fc))]
    return out


BAND_CENTRES = np.logspace(math.log10(2.0), math.log10(2000.0), 240)
#: frequencies between the modes of the model, where measured and linear |S| are compared
CHECK_F_HZ = (20.0, 60.0, 130.0, 220.0, 452.0, 710.0)
FINE_F = np.arange(0.25, 3000.0, 0.25)


def broadband_minus3db_hz(f: np.ndarray, mag: np.ndarray) -> float:
    """The broadband -3 dB frequency: first band centre (>= 2 Hz) where the 1/3-octave median
    of |S| reaches 1/sqrt(2)."""
    b = band_median(f, mag, BAND_CENTRES)
    return la.first_rise_above_hz(BAND_CENTRES, b, 1 / math.sqrt(2))


def fill_settling(t: np.ndarray, x: np.ndarray, tol: float) -> float:
    """First time after which |x| stays below tol to the end (NaN: not within the run)."""
    bad = np.flatnonzero(np.abs(x) > tol)
    if not len(bad):
        return float(t[0])
    return float(t[bad[-1] + 1]) if bad[-1] + 1 < len(t) else math.nan


def _fmt(x, spec='{:.3g}', none='n/a') -> str:
    if x is None:
        return none
    try:
        if isinstance(x, float) and math.isnan(x):
            return none
    except TypeError:
        pass
    if isinstance(x, float) and math.isinf(x):
        return 'inf'
    return spec.format(x)


def _db(x: float) -> float:
    return 20 * math.log10(x) if x > 0 else -math.inf


# --------------------------------------------------------------------------------------------
# the linear analysis


def adrc_scan(delay: bool) -> list[dict[str, object]]:
    """Linear stability and predicted RMS of the tuner ADRC over (observer pole, kc) grids."""
    base = load_scenario(3, None if delay else NO_DELAY)
    plant = la.piezo_path(base.plant)
    rows = []
    for fo in ADRC_FO_HZ:
        for kc in ADRC_KC_HZ:
            tu = dataclasses.replace(base.tuner, observer_pole_hz=float(fo),
                                     adrc_kc_rad_s=float(TWO_PI * kc))
            lp = la.tuner_loop(dataclasses.replace(base, tuner=tu), plant=plant)
            rho = lp.spectral_radius
            row = {'fo_hz': fo, 'kc_hz': kc, 'stable': rho < 1.0,
                   'growth_per_s': math.log(rho) / base.plant.ts_s if rho >= 1.0 else 0.0}
            if rho < 1.0:
                row['rms_hz'] = lp.stationary_rms_hz()
                row['line_hz'] = lp.line_amplitude_hz(base.plant.microphonics.line_hz,
                                                      base.plant.microphonics.line_amplitude_hz)
                row['gain_factor'] = la.critical_gain_factor(lp.plant, lp.controller)
            rows.append(row)
    return rows


def best_adrc(rows: list[dict[str, object]], min_gain_factor: float = 2.0) -> tuple[float, float]:
    ok = [r for r in rows if r['stable'] and r.get('gain_factor', 0) >= min_gain_factor]
    r = min(ok, key=lambda r: r['rms_hz'])
    return float(r['fo_hz']), float(r['kc_hz'])


def linear_prediction(spec: RunSpec, t0_s: float, t1_s: float) -> dict[str, float]:
    sc = load_spec(spec)
    lp = la.tuner_loop(sc)
    mic = sc.plant.microphonics
    out = {'stable': lp.stable, 'spectral_radius': lp.spectral_radius}
    if lp.stable:
        line = lp.line_amplitude_hz(mic.line_hz, mic.line_amplitude_hz)
        out['stationary_random_rms_hz'] = lp.stationary_rms_hz()
        out['window_random_rms_hz'] = lp.window_rms_hz(t0_s, t1_s)
        out['line_amplitude_hz'] = line
        out['window_total_rms_hz'] = math.hypot(out['window_random_rms_hz'], line / math.sqrt(2))
        out['stationary_total_rms_hz'] = math.hypot(out['stationary_random_rms_hz'],
                                                    line / math.sqrt(2))
    return out


def alternatives_table() -> list[dict[str, object]]:
    """Predicted PI-tuner suppression under other readings of the open points (linear model)."""
    from virtual_cavity.model.mechanics import Mechanics
    sc = load_scenario(1)
    p = sc.plant
    mech = Mechanics(p.mechanics, p.piezo, p.ts_s, 1.7)
    eq_rms = [float(1 / math.sqrt(v)) for v in mech.var_unit[:4]] + [0.0] * 16
    b = 1.0 / 3.5714e-5 / TWO_PI
    weights = [('equal force on modes 1-4 (the model)', None),
               ('equal RMS per mode, modes 1-4', eq_rms),
               ('mode 1 (41.7 Hz) only', [1.0] + [0.0] * 19),
               ('modes 1 and 2 only', [1.0, 1.0] + [0.0] * 18),
               ('equal force on all 20 modes', [1.0] * 20)]
    rows = []
    for name, w in weights:
        for k in (4.0, 8.0, 20.0):
            ov = {'piezo.static_hz_per_v': k, 'piezo.corner_hz': b / (TWO_PI * k)}
            if w is not None:
                ov['mechanics.microphonics_weight'] = w
            s = load_scenario(1, ov)
            lp = la.tuner_loop(s)
            lo = la.tuner_loop(open_loop_variant(s))
            mic = s.plant.microphonics
            from virtual_cavity.analysis.calibrate import design_crossover_of
            row = {'weights': name, 'k': k, 'stable': lp.stable,
                   'design_crossover_hz': design_crossover_of(s)}
            if lp.stable:
                line = lp.line_amplitude_hz(mic.line_hz, mic.line_amplitude_hz)
                cl = math.hypot(lp.stationary_rms_hz(), line / math.sqrt(2))
                op = math.hypot(lo.stationary_rms_hz(), mic.line_amplitude_hz / math.sqrt(2))
                row['suppression_random'] = lo.stationary_rms_hz() / lp.stationary_rms_hz()
                row['suppression_total'] = op / cl
            rows.append(row)
    return rows


def collocated_variant() -> dict[str, dict[str, float]]:
    """PI tuner loop with the modal piezo couplings given the sign of the quasi-static path."""
    out = {}
    for name, ov in (('model (signed couplings)', {}),
                     ('collocated (|KP|, all positive)',
                      {'mechanics.piezo_hz_per_v':
                       [abs(x) for x in load_scenario(1).plant.mechanics.piezo_hz_per_v]})):
        lp = la.tuner_loop(load_scenario(1, ov or None))
        m = lp.margins()
        out[name] = {'gain_margin_db': m['gain_margin_db_scan'],
                     'phase_margin_deg': m['phase_margin_deg'],
                     'max_sensitivity_db': m['max_sensitivity_db'],
                     'max_sensitivity_hz': m['max_sensitivity_hz'],
                     'random_rms_hz': lp.stationary_rms_hz()}
    return out


# --------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


DPI = 90


def fig_filling(R: dict[str, dict], path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    curves = [('fill_s1', scenario_label(1), 'C0', '-'), ('fill_s2', scenario_label(2), 'C1', '-'),
              ('fill_ol_pi', 'RF PI, tuner open loop', 'C0', ':'),
              ('fill_ol_adrc', 'RF ADRC, tuner open loop', 'C1', ':')]
    for key, lab, col, ls in curves:
        fl = R[key]['fill']
        t = fl['t_s'] * 1e3
        a1.plot(t, fl['v_abs'] / 1e6, color=col, ls=ls, lw=1.2, label=lab)
        a2.plot(t, fl['ph'], color=col, ls=ls, lw=1.0, label=lab)
    a1.axhline(9.0, color='k', lw=0.5)
    a1.set_ylabel('|V| [MV]')
    a1.set_title('Cavity filling, step set point 9 MV at t = 0 (Lorentz force on)')
    a1.legend(fontsize=8, loc='lower right')
    a1.grid(alpha=0.3)
    a2.set_ylabel('phase error [deg]')
    a2.set_xlabel('time [ms]')
    a2.set_ylim(-10, 10)
    a2.set_title('phase error (axis clipped at +-10 deg; the first 1 ms reaches more)', fontsize=9)
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_detuning_time(R: dict[str, dict], W: dict[str, dict], path: Path) -> None:
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    groups = [(['ol_pi', 's1', 's2', 's5'], 'response to the microphonics, PI in the tuner loop '
               '(scenarios 1, 2, 5)', 'resp'),
              (['ol_pi', 's3', 's4'], 'response to the microphonics, ADRC in the tuner loop '
               '(scenarios 3, 4)', 'resp'),
              (['ol_pi', 's1', 's3'], 'start-up transient alone (the same runs without '
               'microphonics)', 'quiet')]
    for ax, (keys, title, what) in zip(axs, groups):
        for i, k in enumerate(keys):
            w = W[k]
            t, d = w['t_dec'], w['resp_dec'] if what == 'resp' else w['quiet_dec']
            sel = t <= t[0] + TIME_FIG_SPAN_S
            t, d = t[sel], d[sel]
            lab = R[k]['label'] + (', no microphonics' if what == 'quiet' else '')
            ax.plot(t, d, lw=0.8 if i == 0 else 0.6, color='0.6' if i == 0 else f'C{i - 1}',
                    label=lab)
        ax.set_ylabel('detuning [Hz]')
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc='upper right', ncol=2)
    axs[2].set_xlabel('time [s]')
    fig.suptitle(f'Microphonics control in the time domain (114 us piezo delay; the first '
                 f'{TIME_FIG_SPAN_S:g} s of the metrics window)', fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_spectra(R: dict[str, dict], W: dict[str, dict], keys: Sequence[str], path: Path,
                title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, k in enumerate(keys):
        f, a = W[k]['resp_spectrum']
        sel = (f > 0) & (f <= 500)
        ax.semilogy(f[sel], a[sel], lw=1.4 if i == 0 else 1.0, ls=SPEC_STYLES[i % len(SPEC_STYLES)],
                    color='0.5' if i == 0 else f'C{i - 1}', label=R[k]['label'])
    ax.set_xlabel('frequency [Hz]')
    ax.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    ax.set_title(title + '\n(response to the microphonics: run minus its microphonics-free twin)',
                 fontsize=9)
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=6.5, loc='upper left', bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_sensitivity(S: dict[str, object], path: Path) -> None:
    plt = _plt()
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 10.5), sharex=True)
    sel_f = FINE_F >= 5

    def curve(ax, name, col, measured=True):
        d = S['curves'][name]
        if measured:
            fm, hm = d['measured']
            sel = (fm >= 5) & (fm <= 2000)
            ax.semilogx(fm[sel], 20 * np.log10(np.abs(hm[sel])), color=col, lw=0.8, alpha=0.75,
                        label=f"measured (injection): {d['label']}")
        ax.semilogx(FINE_F[sel_f], 20 * np.log10(np.abs(d['linear'][sel_f])), color=col, lw=1.3,
                    ls='--', label=f"linearised: {d['label']}")
    curve(a1, 'pi', 'C0')
    curve(a1, 'adrc', 'C3')
    fm, hm = S['mic']
    sel = (fm >= 5) & (fm <= 2000)
    a1.semilogx(fm[sel], 20 * np.log10(np.abs(hm[sel])), color='0.55', lw=0.6,
                label='measured (microphonics: scenario 1 vs open loop)')
    a1.semilogx(FINE_F[sel_f], 20 * np.log10(np.abs(S['design'][sel_f])), color='k', lw=1.0,
                ls=':', label='design loop (quasi-static path + delay, no modes)')
    a1.set_title('Tuner-loop sensitivity |S| (closed / open detuning), 114 us delay', fontsize=10)
    curve(a2, 'pi', 'C0', measured=False)
    curve(a2, 'pi_nd', 'C4')
    curve(a2, 'aff', 'C2')
    a2.set_title('PI with and without the delay; PI + AFF (notch at 80 Hz)', fontsize=10)
    for ax in (a1, a2):
        ax.axhline(-3, color='k', lw=0.5)
        ax.axhline(0, color='k', lw=0.5, ls=':')
        ax.set_ylim(-45, 12)
        ax.set_ylabel('|S| [dB]')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=6.5, loc='lower right')
    for fmode in (41.7, 93.7, 171.7, 193.5):
        for ax in (a1, a2, a3):
            ax.axvline(fmode, color='0.8', lw=0.5)
    fo, ao = S['asd_open']
    fc, ac = S['asd_closed']
    sel = (fo >= 5) & (fo <= 2000)
    a3.loglog(fo[sel], ao[sel], color='0.5', lw=1.0, label='tuner open loop (RF PI), measured')
    a3.loglog(fc[sel], ac[sel], color='C0', lw=1.0, label=scenario_label(1) + ', measured')
    a3.loglog(fo[sel], ao[sel] * np.abs(S['linear_on_welch'][sel]), color='C1', lw=1.0, ls='--',
              label='open loop x |S| of the linearised loop')
    a3.set_xlabel('frequency [Hz]')
    a3.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    a3.set_title('Response to the microphonics: the 4 driven modes (grey lines) against |S|',
                 fontsize=10)
    a3.grid(True, which='both', alpha=0.3)
    a3.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# the report


def run_paper(out_dir, engine: str = 'inprocess', duration_s: float = DEFAULT_DURATION_S,
              jobs: int | None = None, log: Callable[[str], None] = print) -> dict[str, object]:
    """Run everything, write ``out_dir/reproduction.md`` and the figures; return the numbers."""
    with single_thread_blas():
        return _run_paper(out_dir, engine, duration_s, jobs, log)


def _run_paper(out_dir, engine, duration_s, jobs, log) -> dict[str, object]:
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if engine == 'distributed':
        try:
            from virtual_cavity.launch import orchestrate  # noqa: F401
            getattr(orchestrate, 'run_distributed')
        except (ImportError, AttributeError) as e:
            log(f'vcav paper: the distributed engine is not available ({e}); '
                'running in-process instead')
            engine = 'inprocess'
    jobs = jobs or min(2, os.cpu_count() or 1)

    log('linear analysis: tuner ADRC stability scan (with and without the delay) ...')
    t0 = time.perf_counter()
    scan_d, scan_nd = adrc_scan(True), adrc_scan(False)
    best_d, best_nd = best_adrc(scan_d), best_adrc(scan_nd)
    log(f'  {time.perf_counter() - t0:.1f} s: best ADRC with delay observer {best_d[0]:g} Hz, '
        f'kc 2 pi {best_d[1]:g} Hz; without delay {best_nd[0]:g} Hz, {best_nd[1]:g} Hz')

    specs = build_specs(duration_s, best_d, best_nd, engine)
    log(f'{len(specs)} runs ({sum(s.duration_s for s in specs):.1f} simulated s), '
        f'{jobs} worker(s), engine {engine}:')
    t0 = time.perf_counter()
    R = run_all(specs, jobs, log)
    wall_runs = time.perf_counter() - t0
    by_key = {s.key: s for s in specs}

    log('analysis and figures ...')
    t0 = time.perf_counter()
    A = analyse(R, by_key, scan_d, scan_nd, best_d, best_nd)
    write_figures(R, A, out)
    wall_total = time.perf_counter() - t_start
    A['timing'] = {'runs_wall_s': wall_runs, 'total_wall_s': wall_total, 'jobs': jobs,
                   'engine': engine,
                   'per_run': {k: (R[k]['wall_s'], R[k]['sim_s']) for k in R}}
    (out / 'reproduction.md').write_text(report(R, A, engine, duration_s))
    summary = {k: v for k, v in A.items() if k not in ('W', 'sens')}
    (out / 'reproduction.json').write_text(json.dumps(_jsonable(summary), indent=1) + '\n')
    log(f'analysis {time.perf_counter() - t0:.1f} s; total {wall_total:.1f} s wall; '
        f'report: {out / "reproduction.md"}')
    return A


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, np.ndarray):
        return None
    return x


def lockin(x: np.ndarray, ts_s: float, f_hz: float) -> float:
    """Amplitude of the f_hz component of x by projection over the whole periods it holds."""
    per = 1.0 / (f_hz * ts_s)
    n = int(round(math.floor(len(x) / per) * per))
    if n < per:
        return math.nan
    t = np.arange(n) * ts_s
    xs = x[:n]
    c = 2.0 / n * np.dot(xs, np.cos(TWO_PI * f_hz * t))
    sn = 2.0 / n * np.dot(xs, np.sin(TWO_PI * f_hz * t))
    return float(math.hypot(c, sn))


def window_stats(R: dict[str, dict], key: str, line_hz: float) -> dict[str, object]:
    """Raw and microphonics-only figures of a run over its window (t >= settle).

    The microphonics response is the run minus its microphonics-free twin (same scenario and
    overrides): the model is linear and the two runs clip the piezo on the same samples (checked),
    so the difference is exactly the closed loop's response to the microphonics from rest.
    """
    r = R[key]
    ts = r['ts_s']
    det = r['det_full']
    i0 = int(math.ceil(r['t0_window_s'] / ts - 1e-9))
    q = R[twin_key(key)]
    qd = q['det_full'][:len(det)]
    resp = det - qd
    w, wq, wr = det[i0:], qd[i0:], resp[i0:]
    f, a = mx.spectrum(wr, ts, NPERSEG)
    fq, aq = mx.spectrum(wq, ts, NPERSEG)
    k = f <= 3000
    t = np.arange(len(det)) * ts
    dec = 5
    return {'raw_rms': float(np.sqrt(np.mean(w ** 2))),
            'resp_rms': float(np.sqrt(np.mean(wr ** 2))),
            'transient_rms': float(np.sqrt(np.mean(wq ** 2))),
            'raw_line': lockin(w, ts, line_hz), 'resp_line': lockin(wr, ts, line_hz),
            'resp_spectrum': (f[k], a[k]),
            't_dec': t[i0::dec], 'resp_dec': resp[i0::dec], 'quiet_dec': qd[i0::dec],
            'same_saturation': r['saturated_samples'] == q['saturated_samples'],
            'transient_peak_hz': float(fq[1:][np.argmax(aq[1:])]) if len(fq) > 1 else math.nan,
            'saturated_samples': r['saturated_samples'], 'window': (i0 * ts, len(det) * ts)}


def analyse(R, by_key, scan_d, scan_nd, best_d, best_nd) -> dict[str, object]:
    A: dict[str, object] = {'best_adrc_delay': best_d, 'best_adrc_no_delay': best_nd,
                            'scan_delay': scan_d, 'scan_no_delay': scan_nd}
    # runs made on another engine against their in-process copies
    check = {}
    for k in R:
        if k.endswith(CHECK_SUFFIX):
            a, b = R[k[:-len(CHECK_SUFFIX)]], R[k]
            arr = lambda r: r['det_full'] if 'det_full' in r else r['fill']['det']  # noqa: E731
            check[k[:-len(CHECK_SUFFIX)]] = {
                'engine': a['engine'], 'identical': bool(np.array_equal(arr(a), arr(b))),
                'max_abs_diff_hz': float(np.max(np.abs(arr(a) - arr(b)))) if len(arr(a)) == len(arr(b)) else math.inf,
                'wall_s': a['wall_s'], 'wall_inprocess_s': b['wall_s']}
    A['engine_check'] = check
    R = {k: v for k, v in R.items() if not k.endswith(CHECK_SUFFIX)}
    sc1 = load_scenario(1)
    ts = sc1.plant.ts_s
    line_hz = sc1.plant.microphonics.line_hz
    # ---- per-run numbers (raw and microphonics response) and linear predictions
    W, rows = {}, {}
    for k, r in R.items():
        if r['kind'] not in ('main', 'open'):
            continue
        W[k] = window_stats(R, k, line_hz)
        m = r['metrics']
        w = W[k]
        row = {'label': r['label'], 'status': r['status'], 'raw_rms': w['raw_rms'],
               'resp_rms': w['resp_rms'], 'transient_rms': w['transient_rms'],
               'raw_line': w['raw_line'], 'resp_line': w['resp_line'],
               'phase_rms': m.get('phase_error_deg_rms'),
               'amp_rms': m.get('amplitude_error_rel_rms'),
               'piezo_peak': m.get('piezo_v_peak'), 'saturated': w['saturated_samples'],
               'same_saturation': w['same_saturation'], 'window': w['window']}
        row['linear'] = linear_prediction(by_key[k], *w['window'])
        rows[k] = row
    A['rows'], A['W'] = rows, W

    def base_of(k):
        if k.startswith('s1_seed'):
            return 'ol_pi_seed' + k.split('_seed')[1]
        return 'ol_adrc' if k.startswith(('s2', 's3', 's5')) else 'ol_pi'
    sup, sup_raw = {}, {}
    for k in rows:
        if k.startswith('ol'):
            continue
        b = base_of(k)
        sup[k] = rows[b]['resp_rms'] / rows[k]['resp_rms']
        sup_raw[k] = rows[b]['raw_rms'] / rows[k]['raw_rms']
    A['suppression'], A['suppression_raw'] = sup, sup_raw
    A['suppression_s1_seeds'] = [sup['s1']] + [sup[f's1_seed{s}'] for s in EXTRA_SEEDS]
    A['suppression_raw_s1_seeds'] = [sup_raw['s1']] + [sup_raw[f's1_seed{s}'] for s in EXTRA_SEEDS]
    lo, l1 = rows['ol_pi']['linear'], rows['s1']['linear']
    A['pred_suppression_s1'] = {
        'window': lo['window_total_rms_hz'] / l1['window_total_rms_hz'],
        'stationary': lo['stationary_total_rms_hz'] / l1['stationary_total_rms_hz'],
        'stationary_random': lo['stationary_random_rms_hz'] / l1['stationary_random_rms_hz']}

    # ---- tuner loop linear analysis (PI, delay)
    lp1 = la.tuner_loop(sc1)
    m1 = lp1.margins()
    bw1 = lp1.bandwidths()
    design = la.tuner_loop(sc1, modes=False)
    from virtual_cavity.analysis.calibrate import design_crossover_of
    A['tuner_pi'] = {'margins': m1, 'bandwidths': bw1, 'design_bandwidths': design.bandwidths(),
                     'design_crossover_hz': design_crossover_of(sc1),
                     'smoothed_crossover_linear_hz': la.crossings_hz(
                         BAND_CENTRES, band_median(FINE_F, np.abs(lp1.loop_gain(FINE_F)),
                                                   BAND_CENTRES), 1.0, 'down')}
    ev = np.log(np.linalg.eigvals(np.asarray(lp1.closed.A)).astype(complex)) / ts
    near = ev[(ev.imag > TWO_PI * 150) & (ev.imag < TWO_PI * 200)]
    weakest = near[np.argmin(-near.real / np.abs(near))]
    A['pi_weakest_pole'] = {'f_hz': float(weakest.imag / TWO_PI),
                            'damping': float(-weakest.real / abs(weakest))}
    fband = np.linspace(10.0, 300.0, 2901)
    A['design_min_s_10_300'] = float(np.min(np.abs(design.sensitivity(fband))))
    fm_ = (41.7, 80.0, 93.7, 171.7, 193.5)
    A['s_at_modes'] = {f: float(abs(lp1.sensitivity(np.array([f]))[0])) for f in fm_}
    A['design_s_at_modes'] = {f: float(abs(design.sensitivity(np.array([f]))[0])) for f in fm_}

    # ---- measured sensitivities: response to the injection = injected run - the same run
    inj = R['inj_ol']['injection']
    i0 = int(math.ceil(R['inj_ol']['t0_window_s'] / ts - 1e-9))
    A['injection_open_loop_check_hz'] = float(np.max(np.abs(
        (R['inj_ol']['det_full'] - R['ol_pi']['det_full']) - inj)[i0:]))
    curves = {}
    fchk = np.array(CHECK_F_HZ)

    def meas(key_inj, key_run, loop, label, name):
        y = R[key_inj]['det_full'] - R[key_run]['det_full']
        f, h1, ratio = h1_sensitivity(inj[i0:], y[i0:], ts)
        lin_fine = loop.sensitivity(FINE_F)
        c = {'measured': (f, h1), 'ratio': ratio, 'linear': lin_fine, 'label': label,
             'broadband_minus3db_measured_hz': broadband_minus3db_hz(f[1:], np.abs(h1[1:])),
             'broadband_minus3db_linear_hz': broadband_minus3db_hz(FINE_F, np.abs(lin_fine)),
             'check_f': fchk,
             'check_db': 20 * np.log10(np.interp(fchk, f, np.abs(h1))
                                       / np.abs(loop.sensitivity(fchk))),
             'same_saturation': R[key_inj]['saturated_samples'] == R[key_run]['saturated_samples']}
        # whole-band agreement 10 Hz .. 1 kHz in 1/3-octave medians
        cen = BAND_CENTRES[(BAND_CENTRES >= 20) & (BAND_CENTRES <= 1000)]
        ratio_db = 20 * np.log10(band_median(f[1:], np.abs(h1[1:]), cen)
                                 / band_median(FINE_F, np.abs(lin_fine), cen))
        c['band_rms_db'] = float(np.sqrt(np.mean(ratio_db ** 2)))
        curves[name] = c
    meas('inj_s1', 's1', lp1, scenario_label(1), 'pi')
    meas('inj_s3', 's3', la.tuner_loop(load_scenario(3)), scenario_label(3), 'adrc')
    meas('inj_s5', 's5', la.tuner_loop(load_scenario(5)), scenario_label(5), 'aff')
    meas('inj_s1_nd', 's1_nd', la.tuner_loop(sc1, delay_s=0.0), scenario_label(1, 'no delay'),
         'pi_nd')
    S = {'curves': curves, 'design': design.sensitivity(FINE_F)}
    xo = R['ol_pi']['det_full'] - R['ol_pi_q']['det_full']
    yc = R['s1']['det_full'] - R['s1_q']['det_full']
    fm, hm, _ = h1_sensitivity(xo[i0:], yc[i0:], ts)
    S['mic'] = (fm, hm)
    S['asd_open'] = W['ol_pi']['resp_spectrum']
    S['asd_closed'] = W['s1']['resp_spectrum']
    S['linear_on_welch'] = lp1.sensitivity(np.maximum(S['asd_open'][0], 1e-3))
    A['sens'] = S

    # ---- ADRC tuner loops with the paper's parameters
    A['adrc_paper'] = {}
    for name, ov in (('delay', None), ('no delay', NO_DELAY)):
        lp = la.tuner_loop(load_scenario(3, ov))
        mm = lp.margins()
        A['adrc_paper'][name] = {'stable': lp.stable, 'rms': lp.stationary_rms_hz(),
                                 'gain_factor': mm['critical_gain_factor'],
                                 'phase_margin_deg': mm['phase_margin_deg']}

    def first_unstable(scan, kc):
        for r in scan:
            if r['kc_hz'] == kc and not r['stable']:
                return r['fo_hz'], r['growth_per_s']
        return None, None
    A['adrc_first_unstable'] = {'delay': first_unstable(scan_d, 50),
                                'no delay': first_unstable(scan_nd, 50)}

    # ---- RF loops
    A['rf'] = {a: la.rf_loop(sc1, a).summary() for a in ('pi', 'adrc')}

    # ---- filling
    fills = {}
    fill_keys = [k for k in ('fill_s1', 'fill_s2', 'fill_s3', 'fill_s4', 'fill_s5', 'fill_ol_pi',
                             'fill_ol_adrc', 'fill_amp_s1', 'fill_amp_s2', 'fill_amplim_s1',
                             'fill_amplim_s2', 'fill_pt0_s1', 'fill_pt0_s2', 'fill_pt0_ol_pi',
                             'fill_pt0_ol_adrc') if k in R]
    for k in fill_keys:
        fl = R[k]['fill']
        t = fl['t_s']
        fills[k] = {
            'amp_settle_1e-3_s': fill_settling(t, fl['amp'], 1e-3),
            'amp_settle_1e-2_s': fill_settling(t, fl['amp'], 1e-2),
            'phase_settle_1deg_s': fill_settling(t, fl['ph'], 1.0),
            'phase_settle_0.1deg_s': fill_settling(t, fl['ph'], 0.1),
            'amp_overshoot': float(np.max(fl['amp'])),
            'phase_peak_after_2ms_deg': float(np.max(np.abs(fl['ph'][t >= 2e-3]))),
            'amp_rms_after_3ms': float(np.sqrt(np.mean(fl['amp'][t >= 3e-3] ** 2))),
            'phase_rms_last_2ms_deg': float(np.sqrt(np.mean(fl['ph'][t >= t[-1] - 2e-3] ** 2))),
            'det_min_hz': float(np.min(fl['det'])),
            'piezo_peak_v': float(np.max(np.abs(fl['piezo_v']))),
            'v_final_mv': float(fl['v_abs'][-1] / 1e6),
            'forward_peak_w': float(R[k]['metrics'].get('forward_power_peak_w', math.nan)),
            'saturated_samples': R[k]['saturated_samples']}

    def diff(a, b):
        fa, fb = R[a]['fill'], R[b]['fill']
        dph = fa['ph'] - fb['ph']
        return {'amp_max_diff': float(np.max(np.abs(fa['amp'] - fb['amp']))),
                'phase_rms_diff_deg': float(np.sqrt(np.mean(dph ** 2))),
                'phase_rms_deg': float(np.sqrt(np.mean(fb['ph'] ** 2))),
                'phase_rel_diff': float(np.sqrt(np.mean(dph ** 2))
                                        / np.sqrt(np.mean(fb['ph'] ** 2)))}
    A['fills'] = fills
    A['fill_diffs'] = {'RF PI: tuner PI vs open': diff('fill_s1', 'fill_ol_pi'),
                       'RF PI: tuner ADRC vs open': diff('fill_s4', 'fill_ol_pi'),
                       'RF ADRC: tuner PI vs open': diff('fill_s2', 'fill_ol_adrc'),
                       'RF ADRC: tuner ADRC vs open': diff('fill_s3', 'fill_ol_adrc'),
                       'RF ADRC: tuner PI + AFF vs open': diff('fill_s5', 'fill_ol_adrc'),
                       'no pre-tune, RF PI: tuner PI vs open': diff('fill_pt0_s1', 'fill_pt0_ol_pi'),
                       'no pre-tune, RF ADRC: tuner PI vs open': diff('fill_pt0_s2',
                                                                      'fill_pt0_ol_adrc')}

    # ---- stability runs
    stab = {}
    for k, r in R.items():
        if r['kind'] != 'stability':
            continue
        lp = la.tuner_loop(load_spec(by_key[k]))
        stab[k] = {'label': r['label'], 'status': r['status'], 'reason': r['reason'],
                   'stopped_at_s': r['stopped_at_s'], 'saturated': r['saturated_samples'],
                   'rms_first_half': r['det_rms_first_half'],
                   'rms_second_half': r['det_rms_second_half'], 'det_peak': r['det_peak'],
                   'piezo_peak': r['piezo_peak'], 'sim_s': r['sim_s'],
                   'linear_growth_per_s': (math.log(lp.spectral_radius) / ts
                                           if lp.spectral_radius >= 1 else 0.0)}
    A['stability'] = stab

    # ---- other readings (why 5x is not reached), non-collocation
    A['alternatives'] = alternatives_table()
    A['collocated'] = collocated_variant()
    A['verdicts'] = verdicts(A)
    return A


def write_figures(R, A, out: Path) -> None:
    W = A['W']
    fig_filling(R, out / 'filling.png')
    fig_detuning_time(R, W, out / 'detuning_time.png')
    fig_spectra(R, W, ['ol_pi', 's1', 's2', 's3', 's4', 's5'], out / 'detuning_spectra_delay.png',
                'Microphonics control in the frequency domain (114 us piezo delay)')
    fig_spectra(R, W, ['ol_pi', 's1_nd', 's2_nd', 's3_nd', 's4_nd', 's5_nd', 's3_fo500_nd',
                       's3_best_nd'], out / 'detuning_spectra_no_delay.png',
                'Microphonics control in the frequency domain without tuner time delay')
    fig_sensitivity(A['sens'], out / 'sensitivity.png')


# --------------------------------------------------------------------------------------------
# verdicts


def _v(verdict: str, why: str, rule: str, assumptions: str, changes: str) -> dict[str, str]:
    """One verdict: what was measured, the rule applied, the assumptions it rests on and what
    would change it."""
    return {'verdict': verdict, 'why': why, 'rule': rule, 'assumptions': assumptions,
            'changes': changes}


#: the claims, each part with its own verdict (the paper's statement)
CLAIMS = {
    'P1a': 'Filling: amplitude error negligible with PI and with ADRC',
    'P1b': 'Filling: ADRC settles faster than PI',
    'P1c': 'ADRC final phase error < 0.01 deg',
    'P2': 'The tuner loop barely affects the filling (only scenarios 1 and 2 shown)',
    'P3a': 'Best detuning results with PI in the tuner loop (scenarios 1, 2, 5); Fig. 4: ADRC-PI, '
           'PI-PI and ADRC-PI/AFF overlap',
    'P3b': 'The PI reduces the detuning about 5x in the time domain against open loop',
    'P3c': 'Tuner PI loop bandwidth about 350 Hz',
    'P4': 'AFF (scenario 5) cancels the 80 Hz line',
    'P5a': 'Tuner ADRC (observer 50 Hz) is limited',
    'P5b': '... by the 114 us delay: without the delay it does very well',
    'P6': 'One ADRC-tuner combination (scenario 4 in the text) is unstable',
    'P7': 'The non-collocated configuration still works with these controllers',
}


def verdicts(A) -> dict[str, dict[str, str]]:
    V: dict[str, dict[str, str]] = {}
    rows, fills = A['rows'], A['fills']
    f1, f2 = fills['fill_s1'], fills['fill_s2']
    ms = lambda x, none='not in 10 ms': _fmt(x * 1e3, '{:.2f}', none)  # noqa: E731
    real = {n: fills.get(f'fill_amp_s{n}') for n in (1, 2)}
    reall = {n: fills.get(f'fill_amplim_s{n}') for n in (1, 2)}
    amp_txt = ('' if real[1] is None else
               f" With the default plant's 3.8 kW amplifier (the ideal one asks "
               f"{f1['forward_peak_w'] / 1e6:.2f} MW (PI) / {f2['forward_peak_w'] / 1e6:.2f} MW "
               f"(ADRC) for this step, against 1.14 kW in CW) neither fills: after 10 ms "
               f"|V| = {real[1]['v_final_mv']:.2f} MV (PI) / {real[2]['v_final_mv']:.2f} MV (ADRC), "
               f"with the matched drive limit {reall[1]['v_final_mv']:.2f} / "
               f"{reall[2]['v_final_mv']:.2f} MV: the +600 Hz pre-tuned cavity stays on the lower "
               f"branch of its Lorentz-detuned resonance (docs/model.md \"RF amplifier\").")
    # ---- P1a
    amp_small = f1['amp_rms_after_3ms'] < 1e-3 and f2['amp_rms_after_3ms'] < 1e-3
    real_fills = real[1] is not None and min(real[1]['v_final_mv'], real[2]['v_final_mv']) > 8.91
    V['P1a'] = _v(
        ('depends on assumptions' if amp_small and real[1] is not None and not real_fills else
         'reproduced' if amp_small else 'not'),
        f"Step to 9 MV at t = 0 (10 ms), ideal amplifier: RMS amplitude error 3-10 ms "
        f"{f2['amp_rms_after_3ms']:.1e} (ADRC) / {f1['amp_rms_after_3ms']:.1e} (PI); the PI "
        f"overshoots {100 * f1['amp_overshoot']:.1f} % on the way (ADRC "
        f"{100 * f2['amp_overshoot']:.1f} %)." + amp_txt,
        'reproduced when the RMS amplitude error from 3 to 10 ms is below 1e-3 for both; '
        '"depends on assumptions" when that holds only with the ideal amplifier',
        'an ideal amplifier (no power limit: the paper models none); the step set point; QL 2e7 '
        'and m 368 (B0)',
        'a real amplifier (3.8 kW): not reproduced, the field does not reach 9 MV; "negligible" '
        'read as including the overshoot: not for the PI (12.8 %)')
    # ---- P1b
    adrc_faster_amp = f2['amp_settle_1e-3_s'] < f1['amp_settle_1e-3_s'] or (
        math.isnan(f1['amp_settle_1e-3_s']) and not math.isnan(f2['amp_settle_1e-3_s']))
    p1, p2 = f1['phase_settle_1deg_s'], f2['phase_settle_1deg_s']
    adrc_faster_ph = (not math.isnan(p2)) and (math.isnan(p1) or p2 < p1)
    faster = adrc_faster_amp and adrc_faster_ph
    V['P1b'] = _v(
        ('depends on assumptions' if faster and real[1] is not None else
         'reproduced' if faster else 'not'),
        f"ideal amplifier: amplitude within 1e-3 after {ms(f2['amp_settle_1e-3_s'])} ms (ADRC) vs "
        f"{ms(f1['amp_settle_1e-3_s'])} ms (PI); phase within 1 deg after "
        f"{ms(f2['phase_settle_1deg_s'])} ms (ADRC) vs "
        f"{ms(f1['phase_settle_1deg_s'], 'more than 10')} ms (PI). The ADRC is faster because it "
        f"asks for more power at once: peak forward power {f2['forward_peak_w'] / 1e6:.2f} MW "
        f"against the PI's {f1['forward_peak_w'] / 1e6:.2f} MW, both unavailable from a CW "
        f"amplifier." + ('' if real[1] is None else
                         f" With 3.8 kW, amplitude within 1e-3: ADRC "
                         f"{ms(real[2]['amp_settle_1e-3_s'], 'not in 10 ms')}, PI "
                         f"{ms(real[1]['amp_settle_1e-3_s'], 'not in 10 ms')} (ms): neither is "
                         f"faster, the amplifier sets the pace."),
        'reproduced when the ADRC reaches 1e-3 in amplitude and 1 deg in phase before the PI; '
        '"depends on assumptions" when that holds only with the ideal amplifier',
        'an ideal amplifier (MW of forward power for 1 ms); the step set point',
        'any power limit of a real amplifier: the speed is then set by the amplifier, not the '
        'controller; a ramped set point (the CW start-up of the scenarios)')
    # ---- P1c
    ph_adrc, ph_pi = rows['s2']['phase_rms'], rows['s1']['phase_rms']
    adrc_final = ph_adrc < 0.01
    V['P1c'] = _v(
        'reproduced' if adrc_final else 'not',
        f"measured on the 1 s scenario runs (0.1 s ramp, RMS over t >= "
        f"{rows['s2']['window'][0]:g} s with microphonics), not on the filling: ADRC "
        f"{ph_adrc:.4f} deg ({'<' if adrc_final else '>='} 0.01), PI {ph_pi:.4f} deg. In the "
        f"10 ms step filling neither is within 0.1 deg at 10 ms (RMS of the last 2 ms: ADRC "
        f"{f2['phase_rms_last_2ms_deg']:.2f} deg, PI {f1['phase_rms_last_2ms_deg']:.2f} deg): the "
        f"step rings the modes through the Lorentz force (detuning +600 -> "
        f"{f2['det_min_hz']:.0f} Hz within 1 ms)",
        'reproduced when the ADRC\'s phase-error RMS over the metrics window of scenario 2 is '
        'below 0.01 deg',
        '"final" read as the CW flat top after a ramped start-up (the paper\'s filling figure is '
        'not in our text); the microphonics reading (1.7 Hz RMS into modes 1-4, a 2 Hz line)',
        'reading "final" as the end of the 10 ms step filling: not reproduced (about 1 deg)')
    # ---- P2
    dif = A['fill_diffs']
    d_adrc = max(dif['RF PI: tuner ADRC vs open']['phase_rel_diff'],
                 dif['RF ADRC: tuner ADRC vs open']['phase_rel_diff'])
    d_pi = max(dif['RF PI: tuner PI vs open']['phase_rel_diff'],
               dif['RF ADRC: tuner PI vs open']['phase_rel_diff'])
    a_pi = max(dif['RF PI: tuner PI vs open']['amp_max_diff'],
               dif['RF ADRC: tuner PI vs open']['amp_max_diff'])
    small = lambda rel: rel < 0.2  # noqa: E731
    alt = [dif[k]['phase_rel_diff'] for k in dif if k.startswith('no pre-tune')]
    alt_txt = ('' if not alt else
               f" The other pre-tune reading, the motor tuner setting the resonance at zero field: "
               f"the PI tuner changes the phase trace by {100 * max(alt):.0f} % of its RMS "
               f"({'small' if small(max(alt)) else 'not small'}: it now follows the Lorentz "
               f"detuning of the step, 0 -> -600 Hz). So with the PI tuner the claim holds only if "
               f"the tuner loop is closed after the filling (as in the scenarios, where it cannot "
               f"affect it); with the ADRC tuner it holds.")
    both = small(d_pi) and small(d_adrc) and all(small(x) for x in alt)
    V['P2'] = _v(
        'reproduced' if both else 'depends on assumptions',
        f"filling traces with the tuner loop closed from t = 0 vs open (same RF controller), the "
        f"motor pre-tune for 9 MV (+600 Hz at zero field): ADRC tuner {100 * d_adrc:.0f} % of the "
        f"phase-error RMS; PI tuner {100 * d_pi:.0f} % (amplitude up to {a_pi:.1e}): at zero field "
        f"it sees the +600 Hz, drives the piezo to its {fills['fill_s1']['piezo_peak_v']:.0f} V "
        f"limit and its quasi-static path moves the detuning (min {f1['det_min_hz']:.0f} Hz vs "
        f"{fills['fill_ol_pi']['det_min_hz']:.0f} Hz open)." + alt_txt + " (figure: filling.png)",
        'reproduced when closing the tuner loop changes the phase-error trace by < 20 % of its '
        'RMS for both tuner controllers under every reading; "depends on assumptions" when it '
        'holds under some readings of the open points (when the loop closes, the pre-tune) only',
        'two assumptions the paper does not state: the +600 Hz motor pre-tune at zero field (for '
        '9 MV) and a tuner loop closed from t = 0 during the filling',
        'no pre-tune (see the other reading), or the tuner loop closed only at flat top (as the '
        'scenarios do: then it cannot affect the filling at all)')
    # ---- P3a
    det = {k: rows[k]['resp_rms'] for k in ('s1', 's2', 's3', 's4', 's5')}
    best_pi = max(det['s1'], det['s2'], det['s5']) < min(det['s3'], det['s4'])
    spread = (max(det['s1'], det['s2'], det['s5']) - min(det['s1'], det['s2'], det['s5'])) / det['s2']
    nl = {k: rows[f'{k}_noline']['resp_rms'] for k in ('s1', 's2', 's5') if f'{k}_noline' in rows}
    nl_spread = ((max(nl.values()) - min(nl.values())) / nl['s2']) if len(nl) == 3 else math.nan
    line2 = rows['s2']['resp_line']
    V['P3a'] = _v(
        ('reproduced' if best_pi and spread < 0.1 else
         'depends on assumptions' if best_pi else 'not'),
        'RMS of the response to the microphonics (run minus its microphonics-free twin, t >= '
        f"{rows['s1']['window'][0]:g} s): " + ', '.join(f'scenario {k[1]} {v:.3f} Hz'
                                                      for k, v in det.items())
        + ('; PI tuner (1, 2, 5) lowest' if best_pi else '')
        + f". They do not overlap: scenario 5 is {100 * (1 - det['s5'] / det['s2']):.0f} % below "
          f"scenario 2, because the AFF removes the 80 Hz line, whose assumed 2 Hz amplitude "
          f"leaves {line2:.2f} Hz of line under the PI alone, comparable to the 1.7 Hz random "
          f"part."
        + ('' if not nl else
           " Without the line (the reading under which they overlap): "
           + ', '.join(f'scenario {k[1]} {v:.3f} Hz' for k, v in nl.items())
           + f", spread {100 * nl_spread:.1f} %."),
        'reproduced when the PI-tuner scenarios (1, 2, 5) have the three lowest responses and lie '
        'within 10 % of each other; "depends on assumptions" when they are lowest but overlap only '
        'under another reading',
        'the 80 Hz line\'s amplitude (2 Hz, not given by the paper); the microphonics '
        'distribution (equal force on modes 1-4)',
        'a line amplitude well below the random part: they overlap (see the no-line runs); a '
        'different microphonics distribution can change the ranking only through the PI/ADRC '
        'gap, which is 2.4x here')
    # ---- P3b
    sup = A['suppression']['s1']
    seeds = A['suppression_s1_seeds']
    pr = A['pred_suppression_s1']
    in_band = 0.7 * PAPER_SUPPRESSION <= sup <= 1.3 * PAPER_SUPPRESSION
    sm = A['s_at_modes']
    others = {k: [r['suppression_total'] for r in A['alternatives']
                  if r['k'] == k and r['stable'] and not r['weights'].endswith('(the model)')]
              for k in (4.0, 8.0)}
    V['P3b'] = _v(
        'reproduced' if in_band else ('partly' if sup >= 3.5 else 'not'),
        f"suppression = RMS open loop / RMS closed loop of the microphonics response, same seed: "
        f"{sup:.2f} (seeds 1-3: {', '.join(f'{x:.2f}' for x in seeds)}); linear model "
        f"{pr['window']:.2f} for this window, {pr['stationary']:.2f} stationary; raw run RMS ratio "
        f"{', '.join(f'{x:.2f}' for x in A['suppression_raw_s1_seeds'])}. |S| is "
        f"{sm[41.7]:.2f} / {sm[93.7]:.2f} / {sm[171.7]:.2f} / {sm[193.5]:.2f} at the driven modes "
        f"41.7 / 93.7 / 171.7 / 193.5 Hz (13 / 16 / 38 / 33 % of the variance), mode 3 at an "
        f"anti-resonance of the piezo path. This holds under the equal-force microphonics "
        f"assumption only: the other distributions of 'Why not 5x' give "
        f"{min(others[4.0]):.1f}-{max(others[4.0]):.1f}x at k = 4 Hz/V and up to "
        f"{max(others[8.0]):.1f}x at k = 8 Hz/V (mode 1 or modes 1-2 only), so the verdict "
        f"'not' is that of the equal-force reading; no reading reaches 5x",
        'reproduced within 5x +- 30 %; partly for >= 3.5x',
        'the microphonics drive modes 1-4 with equal force (the paper does not say where); the '
        'piezo static gain k = 4 Hz/V (calibrated to 350 Hz); the 2 Hz line',
        'a microphonics spectrum concentrated in the lowest modes (3.1x at k = 4 Hz/V, 4.3-4.4x '
        'with k = 8 Hz/V: partly); no reading reaches 5x')
    # ---- P3c
    bw = A['tuner_pi']
    C = A['sens']['curves']
    V['P3c'] = _v(
        'used for calibration',
        f"the piezo static gain k is calibrated so that the relative-order-one design loop crosses "
        f"over at 350 Hz (config k = 4 Hz/V gives {bw['design_crossover_hz']:.1f} Hz). Measured "
        f"(injection) broadband -3 dB frequency of |S|: "
        f"{_fmt(C['pi']['broadband_minus3db_measured_hz'], '{:.0f}')} Hz, linear "
        f"{_fmt(C['pi']['broadband_minus3db_linear_hz'], '{:.0f}')} Hz; the unsmoothed |S| first "
        f"reaches -3 dB at {bw['bandwidths']['s_minus3db_hz']:.1f} Hz (mode 3 anti-resonance)",
        'a figure used to fix a parameter is never "reproduced"',
        '"bandwidth" read as the design loop\'s crossover',
        'another definition of bandwidth (the -3 dB rise of |S|: 169 Hz) would not fix k')
    # ---- P4
    l2, l5 = rows['s2']['resp_line'], rows['s5']['resp_line']
    red = _db(l2 / l5) if l5 else math.inf
    V['P4'] = _v(
        'reproduced' if red >= 20 else ('partly' if red >= 6 else 'not'),
        f"80 Hz line amplitude of the microphonics response (lock-in over whole periods of t >= "
        f"{rows['s5']['window'][0]:g} s): scenario 2 (PI alone) {l2:.3f} Hz, scenario 5 (PI + AFF) "
        f"{l5:.4f} Hz: {red:.1f} dB lower (raw runs: {rows['s2']['raw_line']:.3f} / "
        f"{rows['s5']['raw_line']:.4f} Hz); open loop {rows['ol_adrc']['resp_line']:.2f} Hz; "
        f"without the delay scenario 5 {rows['s5_nd']['resp_line']:.4f} Hz",
        'reproduced for >= 20 dB line reduction against PI alone; partly for >= 6 dB',
        'a stationary line of known frequency (80 Hz) added to the detuning; the AFF\'s path '
        'phase from the plant model',
        'a drifting line frequency or a wrong path phase (not tested here)')
    # ---- P5
    r3, r3n = rows['s3']['resp_rms'], rows['s3_nd']['resp_rms']
    rb, rbn = rows['s3_best']['resp_rms'], rows['s3_best_nd']['resp_rms']
    fu = A['adrc_first_unstable']
    limited = r3 > 1.5 * min(det['s1'], det['s2'])
    delay_matters = r3n < 0.8 * r3 or rbn < 0.8 * rb
    good_nd = min(rbn, r3n) <= 1.1 * det['s2']
    V['P5a'] = _v(
        'reproduced' if limited else 'not',
        f"with the paper's 50 Hz observer the tuner ADRC is poor: {r3:.3f} Hz vs {det['s2']:.3f} "
        f"Hz for the PI (scenario 2), suppression {A['suppression']['s3']:.2f}x",
        'reproduced when the tuner ADRC\'s response is more than 1.5x the PI tuner\'s',
        'kc = 2 pi 50 Hz (not given by the paper); b0 from the plant (the paper\'s B0 read as 1/b)',
        'a faster kc with a faster observer: the best tuning found (observer 200 Hz, kc 2 pi '
        '2000 Hz) comes within 5 % of the PI')
    V['P5b'] = _v(
        'reproduced' if delay_matters and good_nd else 'not reproduced',
        f"removing the delay changes little: {r3:.3f} -> {r3n:.3f} Hz (50 Hz observer), "
        f"{rows['s3_fo500']['resp_rms']:.3f} -> {rows['s3_fo500_nd']['resp_rms']:.3f} Hz (500 Hz), "
        f"{rb:.3f} -> {rbn:.3f} Hz (best tuning with / without the delay). At kc = 2 pi 50 Hz the "
        f"first unstable observer pole is {fu['delay'][0]} Hz with the delay and "
        f"{fu['no delay'][0]} Hz without, both a slow instability at the 170 Hz anti-resonance of "
        f"the non-collocated mode 3: the observer and kc choice limit the ADRC, not the delay, "
        f"which only adds fast instabilities at kHz bandwidths (see 'Tuner ADRC')",
        'reproduced when removing the delay gains > 20 % and the no-delay ADRC comes within 10 % '
        'of the PI; the causal claim needs both',
        'the non-collocated mode couplings (signs -, +, -, + of the paper, the 16 unlisted modes '
        'at +-0.01 Hz/V); kc; the 11.4-sample delay exact',
        'a collocated piezo (all couplings positive) or a plant without the mode-3 '
        'anti-resonance might let a fast observer use the gain the delay takes; not found here')
    # ---- P6
    st = A['stability']
    s3s, s4s = rows['s3']['status'], rows['s4']['status']
    paper_unstable = s3s != 'completed' or s4s != 'completed' or not rows['s4']['linear']['stable']
    f3, f4, f4w, f4n = st['fast_s3'], st['fast_s4'], st['fast_s4_wide'], st['fast_s4_wide_nd']
    both = f3['status'] == f4['status']
    V['P6'] = _v(
        'reproduced' if paper_unstable else 'not',
        f"with the paper's parameters scenarios 3 and 4 are stable (linear spectral radius "
        f"{rows['s4']['linear']['spectral_radius']:.7f}; runs {s3s} / {s4s}, microphonics "
        f"response {rows['s3']['resp_rms']:.3f} / {rows['s4']['resp_rms']:.3f} Hz). Unstable "
        f"ADRC-tuner combinations exist only with raised gains, equally with PI and ADRC in the "
        f"RF loop: observer {FAST_FO_HZ:g} Hz, kc 2 pi {FAST_KC_HZ:g} Hz grows at "
        f"{f4['linear_growth_per_s']:.0f} /s with the delay and {f4n['linear_growth_per_s']:.0f} /s "
        f"without; without piezo limits the engine stops it as '{f4w['status']}'; with the "
        f"+-200 V limits the clipping bounds it to a limit cycle, which the saturation check "
        f"(more than 20 ms at a limit within a sliding 60 ms) reports as '{f4['status']}' (RF PI, "
        f"{f4['saturated']} samples at the limit) and '{f3['status']}' (RF ADRC, "
        f"{f3['saturated']} samples)" + ('' if both else ': the two differ (!)'),
        'reproduced only for an unstable run or linear loop with the paper\'s parameters',
        'kc = 2 pi 50 Hz for the tuner ADRC (the paper gives the observer only); the paper\'s '
        '"scenario 4" read as the PI/ADRC combination of its list',
        'another kc: the linear scan (Tuner ADRC) shows which (observer, kc) are unstable; with '
        'kc = 2 pi 50 Hz the first unstable observer is at 2000 Hz')
    # ---- P7
    allok = all(rows[k]['status'] == 'completed' and rows[k]['linear']['stable']
                for k in ('s1', 's2', 's3', 's4', 's5'))
    col = A['collocated']
    mod, clo = col['model (signed couplings)'], col['collocated (|KP|, all positive)']
    works = allok and A['suppression']['s3'] >= 2.0 and A['suppression']['s1'] >= 2.0
    V['P7'] = _v(
        ('reproduced' if works else 'stability only' if allok else 'not'),
        f"the model is non-collocated by construction (microphonics drive modes 1-4 with equal "
        f"force; the piezo couples with signs -, +, -, + and mostly through its quasi-static "
        f"path); all five scenarios run stable - evidence of stability only: the PI tuner "
        f"suppresses {A['suppression']['s1']:.2f}x, the ADRC tuner "
        f"{A['suppression']['s3']:.2f}x. The price of non-collocation in the PI loop: gain margin "
        f"{mod['gain_margin_db']:.1f} dB, |S| peak {mod['max_sensitivity_db']:.1f} dB at "
        f"{mod['max_sensitivity_hz']:.1f} Hz (mode 3 anti-resonance), against "
        f"{clo['gain_margin_db']:.1f} dB and {clo['max_sensitivity_db']:.1f} dB with all modal "
        f"couplings positive (stationary random RMS {mod['random_rms_hz']:.3f} vs "
        f"{clo['random_rms_hz']:.3f} Hz)",
        '"works" needs every scenario stable and both tuner controllers suppressing at least 2x; '
        '"stability only" when they are stable but one suppresses less',
        'the sign pattern of the modal piezo couplings (paper) and of the 16 unlisted modes '
        '(assumed alternating); equal-force microphonics',
        'a tuner ADRC tuning with >= 2x suppression (the best one found gives 2.4x) would make '
        'it "reproduced"')
    return V


def report(R, A, engine: str, duration_s: float) -> str:
    rows, V = A['rows'], A['verdicts']
    L: list[str] = []
    add = L.append
    t0w = rows['s1']['window'][0]
    add('# Reproduction of Jugo, Elejaga, Echevarria: "Control algorithm tests using a virtual CW '
        'SRF cavity"')
    add('')
    add(f'Generated by `vcav paper --engine {engine} --duration {duration_s:g}` (seed 1 unless noted; '
        f'windows t >= {t0w:g} s). The model and its reading of the paper\'s open points are in '
        '`docs/model.md`, the claims in `../shared/reference/paper_notes.md`; all figures are in '
        'this directory and regenerated by the same command.')
    add('')
    add('**Calibration in force** (`vcav calibrate`, `docs/model.md` "Calibration"): Lorentz '
        'couplings of the 16 unlisted modes from 600 Hz at 9 MV; microphonics force from 1.7 Hz '
        'RMS (discrete Lyapunov); piezo high-frequency gain b = 1/(2 pi B0) = 4456 Hz/s/V from the '
        'tuner ADRC\'s B0; piezo static gain k = 4 Hz/V from the ONE closed-loop figure, the '
        '350 Hz tuner-loop bandwidth (design-loop crossover) - claim P3c is therefore "used for '
        'calibration"; RF coupler ratio m = 368 (critically damped RF PI, a design assumption).')
    add('')
    tq = A['W']['s1']
    add('**How the detuning is measured.** Every scenario run starts from rest: the set point is '
        'ramped to 9 MV in 0.1 s (raised cosine) with the motor pre-tune set for 9 MV, and the piezo '
        'loop closes at 0.12 s, at flat top (`docs/model.md` "Start-up"). Closing the loop at zero '
        'field instead would make the PI see the +600 Hz pre-tune offset and kick the piezo to its '
        'limit, ringing the modes (claim P2 shows it). What is left of the start-up in the window '
        f"t >= {t0w:g} s is {tq['transient_rms']:.3f} Hz RMS in scenario 1 (piezo saturated on "
        f"{rows['s1']['saturated']} samples). Each run still has a *twin* without microphonics, and "
        'the *microphonics response* is the run minus its twin (exact: the model is linear and both '
        'clip on the same samples, checked below). '
        'Claims P3-P5 use the microphonics response; the raw figures are given next to it. '
        'The paper\'s reading of the amplifier: ideal (no power limit, bandwidth or latency; '
        'scenario files 1-5); the default plant\'s 3.8 kW amplifier is used for claim P1\'s '
        'second reading only (`docs/model.md` "RF amplifier").')
    add('')
    add('## Claims')
    add('')
    add('| id | the paper | measured here (definition) | verdict |')
    add('|---|---|---|---|')
    for k, claim in CLAIMS.items():
        add(f"| {k} | {claim} | {V[k]['why']} | **{V[k]['verdict']}** |")
    add('')
    add('Verdicts: *reproduced*, *partly*, *not* (*not reproduced*: the data refute the claim), '
        '*used for calibration* (the figure fixed a parameter), *depends on assumptions* (one '
        'reading of the paper\'s open points gives the claim, another does not: both are shown), '
        '*stability only* (the runs are stable, the evidence for "works" is missing).')
    add('')
    add('### Assumptions behind each verdict')
    add('')
    add('| id | verdict | rule | assumptions it rests on | what would change it |')
    add('|---|---|---|---|---|')
    for k in CLAIMS:
        v = V[k]
        add(f"| {k} | {v['verdict']} | {v['rule']} | {v['assumptions']} | {v['changes']} |")
    add('')

    # ---------------- scenario table
    add('## Scenarios: detuning and field')
    add('')
    add('Columns: *microphonics response* RMS (run minus twin) and its linear prediction '
        '(`loop_analysis`: expected RMS for this window from rest, ensemble mean of the random '
        'part, with the steady 80 Hz line |S(80 Hz)| x 2 Hz / stationary value); suppression '
        'against the open loop with the same seed and RF controller; the raw run RMS and the '
        'twin\'s (start-up transient) RMS; the 80 Hz line of the response (lock-in; linear '
        'prediction); phase and amplitude error RMS of the raw run.')
    add('')
    add('| run | status | response RMS [Hz] | lin. window / stat. [Hz] | suppression (raw) | '
        'raw RMS / twin RMS [Hz] | 80 Hz line [Hz] (lin.) | phase err. [deg] | amp. err. | '
        'piezo peak [V] |')
    add('|---|---|---|---|---|---|---|---|---|---|')
    order = ['ol_pi', 'ol_adrc', 's1', 's2', 's3', 's4', 's5', 's1_nd', 's2_nd', 's3_nd', 's4_nd',
             's5_nd', 's3_fo500', 's3_fo500_nd', 's3_best', 's3_best_nd', 's1_noline',
             's2_noline', 's5_noline', 'ol_pi_seed2', 's1_seed2', 'ol_pi_seed3', 's1_seed3']
    for k in order:
        r = rows[k]
        lin = r['linear']
        sp, spr = A['suppression'].get(k), A['suppression_raw'].get(k)
        flag = '' if r['same_saturation'] else ' (!)'
        add(f"| {r['label']} | {r['status']} | {r['resp_rms']:.3f} | "
            f"{_fmt(lin.get('window_total_rms_hz'), '{:.3f}')} / "
            f"{_fmt(lin.get('stationary_total_rms_hz'), '{:.3f}')} | {_fmt(sp, '{:.2f}')} "
            f"({_fmt(spr, '{:.2f}')}) | {r['raw_rms']:.3f} / {r['transient_rms']:.3f}{flag} | "
            f"{_fmt(r['resp_line'], '{:.3g}')} ({_fmt(lin.get('line_amplitude_hz'), '{:.3g}')}) | "
            f"{_fmt(r['phase_rms'], '{:.4f}')} | {_fmt(r['amp_rms'], '{:.1e}')} | "
            f"{_fmt(r['piezo_peak'], '{:.2f}')} |")
    add('')
    same = all(r['same_saturation'] for r in rows.values())
    add('The piezo saturates on the same number of samples in every run and its twin' if same else
        'Runs marked (!) saturate the piezo on a different number of samples than their twin (one '
        'or two at the start): there the difference is the microphonics response only to within '
        'that clipping difference')
    add(f"(PI tuner: {rows['s1']['saturated']} samples at the start). Open loop without the "
        'delay is the same run as with it (the piezo is idle), so the no-delay rows share the '
        'baselines. Seeds 2 and 3 share the twins of seed 1 (without microphonics the seed '
        'has no effect).')
    add('')
    add('![detuning in time](detuning_time.png)')
    add('')
    add('![spectra with delay](detuning_spectra_delay.png)')
    add('')
    add('![spectra without delay](detuning_spectra_no_delay.png)')
    add('')

    # ---------------- bandwidth
    tp = A['tuner_pi']
    m, bwl, bwd = tp['margins'], tp['bandwidths'], tp['design_bandwidths']
    C = A['sens']['curves']
    add('## Tuner-loop bandwidth and sensitivity: measured and linearised')
    add('')
    add(f'Measured: band-limited white noise (2 Hz RMS, 4th-order Butterworth at 2 kHz, seed '
        f'{INJ_SEED}) added to the plant\'s detuning (through its static offset, so cavity and '
        'tuner see it). The response to it is the injected run minus the same run without '
        'injection; in open loop that difference is the injection itself (checked: max deviation '
        f"{A['injection_open_loop_check_hz']:.1e} Hz in the window: the Lorentz-force response to "
        'the field perturbation the injection causes). S = P_dy / P_dd (H1: d the injection, y '
        'the closed-loop response; Welch 2^14, Hann, 50 % overlap, t >= the window start). '
        'Linearised: `loop_analysis.tuner_loop`, the exact discrete loop (ZOH, 11.4-sample '
        'fractional delay, 20 modes, quasi-static path, the controller objects\' own matrices), '
        'evaluated at z = exp(j 2 pi f Ts).')
    add('')
    add('Definitions: *crossover*: |L| = 1 with L = -C_eq P; *design crossover*: that of the '
        'relative-order-one design loop (quasi-static path b/(s + w_c) and the delay, no modes); '
        '*broadband -3 dB*: the first frequency where the 1/3-octave median of |S| reaches -3 dB '
        '(insensitive to the narrow modal features, applied identically to the measured and the '
        'linear |S|); *first -3 dB rise*: the same on the unsmoothed linear |S|.')
    add('')
    add('| quantity | PI tuner (scenario 1) |')
    add('|---|---|')
    add(f"| design crossover (calibrated: 350 Hz) | {tp['design_crossover_hz']:.1f} Hz |")
    add(f"| design loop: -3 dB rise of \\|S\\| / max \\|S\\| | {bwd['s_minus3db_hz']:.1f} Hz / "
        f"{bwd['s_peak_db']:.2f} dB |")
    add(f"| full loop: all crossovers of \\|L\\| | {', '.join(f'{x:.0f}' for x in bwl['crossovers_hz'])} Hz |")
    add(f"| full loop: crossover of the 1/3-octave median \\|L\\| | "
        f"{', '.join(f'{x:.0f}' for x in tp['smoothed_crossover_linear_hz'])} Hz |")
    add(f"| full loop: first -3 dB rise of \\|S\\| | {bwl['s_minus3db_hz']:.1f} Hz (mode 3 anti-resonance) |")
    add(f"| broadband -3 dB of \\|S\\|, linear / measured | "
        f"{_fmt(C['pi']['broadband_minus3db_linear_hz'], '{:.0f}')} Hz / "
        f"{_fmt(C['pi']['broadband_minus3db_measured_hz'], '{:.0f}')} Hz |")
    add(f"| max \\|S\\| (linear) | {m['max_sensitivity_db']:.2f} dB at {m['max_sensitivity_hz']:.1f} Hz |")
    add(f"| gain margin (critical gain factor) | {m['gain_margin_db_scan']:.2f} dB "
        f"(x{m['critical_gain_factor']:.2f}; phase crossover {m['phase_crossover_hz']:.1f} Hz) |")
    add(f"| phase margin (python-control, smallest over the crossovers) | "
        f"{m['phase_margin_deg']:.1f} deg at {m['gain_crossover_hz']:.0f} Hz |")
    add('')
    add('Measured minus linear |S| [dB] at frequencies away from the modes, the RMS of that '
        'difference over 1/3-octave bands 20 Hz - 1 kHz, and the broadband -3 dB frequencies:')
    add('')
    add('| loop | ' + ' | '.join(f'{f:g} Hz' for f in C['pi']['check_f'])
        + ' | band RMS [dB] | -3 dB lin. / meas. [Hz] |')
    add('|---|' + '---|' * (len(C['pi']['check_f']) + 2))
    for name in ('pi', 'adrc', 'aff', 'pi_nd'):
        c = C[name]
        add(f"| {c['label']} | " + ' | '.join(f'{x:+.2f}' for x in c['check_db'])
            + f" | {c['band_rms_db']:.2f} | {_fmt(c['broadband_minus3db_linear_hz'], '{:.0f}')} / "
              f"{_fmt(c['broadband_minus3db_measured_hz'], '{:.0f}')} |")
    add('')
    add('![sensitivity](sensitivity.png)')
    add('')

    # ---------------- why not 5x
    add('## Why not 5x (claim P3b)')
    add('')
    sm, dm = A['s_at_modes'], A['design_s_at_modes']
    add('The microphonics are white noise into the 4 listed modes with equal force (model '
        'assumption); a mode\'s stationary variance grows as omega_n / zeta, so 71 % of the random '
        'detuning sits in modes 3 and 4 (171.7 and 193.5 Hz). The time-domain suppression is the '
        '|S|-weighted average over that spectrum (lower panel of the sensitivity figure):')
    add('')
    add('| frequency | 41.7 Hz | 80 Hz (line) | 93.7 Hz | 171.7 Hz | 193.5 Hz |')
    add('|---|---|---|---|---|---|')
    add('| \\|S\\| full loop | ' + ' | '.join(f'{sm[f]:.3f}' for f in (41.7, 80.0, 93.7, 171.7, 193.5)) + ' |')
    add('| \\|S\\| design loop (no modes) | '
        + ' | '.join(f'{dm[f]:.3f}' for f in (41.7, 80.0, 93.7, 171.7, 193.5)) + ' |')
    add('')
    add('Exactly at a mode |S| is small (the mode\'s pole is a zero of S), but mode 3\'s piezo '
        'coupling (-0.052 Hz/V, Q = 139) is opposite to the quasi-static path: beside the mode the '
        f"piezo path has an anti-resonance, |S| rises above 1 there ({m['max_sensitivity_db']:+.1f} "
        f"dB at {m['max_sensitivity_hz']:.1f} Hz) and the "
        f"closed loop has its least damped pole at {A['pi_weakest_pole']['f_hz']:.1f} Hz with a "
        f"damping ratio of {A['pi_weakest_pole']['damping']:.4f}, less than mode 3's own 0.0036: "
        'the loop cannot damp mode 3, it moves and sharpens its peak. Even without the modes, '
        'Kp = 0.55 V/Hz on k = 4 Hz/V is a loop gain of about 2.2 below the 177 Hz corner: the '
        f"design loop's |S| stays above {A['design_min_s_10_300']:.2f} from 10 to 300 Hz, at most "
        f"{1 / A['design_min_s_10_300']:.1f}x for any disturbance in that band. Predicted "
        'suppression (linear, stationary, with the 80 Hz line) under other readings of the open '
        'points:')
    add('')
    add('| microphonics distribution | k = 4 Hz/V | k = 8 Hz/V | k = 20 Hz/V |')
    add('|---|---|---|---|')
    alts = A['alternatives']
    names: list[str] = []
    for r in alts:
        if r['weights'] not in names:
            names.append(r['weights'])
    for nm in names:
        cells = [f"{r['suppression_total']:.2f} ({r['suppression_random']:.2f})" if r['stable']
                 else 'unstable' for r in alts if r['weights'] == nm]
        add(f'| {nm} | ' + ' | '.join(cells) + ' |')
    add('')
    crs = ' / '.join(f"{r['design_crossover_hz']:.0f}" for r in alts if r['weights'] == names[0])
    add('Cells: total (random part only). b stays 4456 Hz/s/V, so the corner is b/(2 pi k) and the '
        f'design crossover {crs} Hz: all three "about 350 Hz". A larger k raises the '
        'low-frequency loop gain, but also the loop gain at the mode-3 anti-resonance, where the '
        'gain margin is lost: k = 8 amplifies mode 3, k = 20 is unstable. Only a disturbance in '
        'the two lowest modes approaches 5x (with k = 8).')
    add('')

    # ---------------- ADRC
    add('## Tuner ADRC (claims P5, P6)')
    add('')
    ap = A['adrc_paper']
    add(f"With the paper's parameters (observer 50 Hz: l1 = 628, l2 = 98696; b0 = 4456 Hz/s/V; "
        f"kc = 2 pi 50 Hz, which the paper does not give) the loop is stable with and without the "
        f"delay (critical gain factor {ap['delay']['gain_factor']:.1f} / "
        f"{ap['no delay']['gain_factor']:.1f}); predicted stationary random RMS "
        f"{ap['delay']['rms']:.3f} / {ap['no delay']['rms']:.3f} Hz. Linear scan over the observer "
        f"pole fo and the controller gain kc: stationary random RMS [Hz] / 80 Hz line [Hz], or "
        f"`U g` for unstable with growth rate g [1/s]:")
    add('')
    for name, scan in (('with the 114 us delay', A['scan_delay']),
                       ('without the delay', A['scan_no_delay'])):
        add(f'*{name}* (rows fo [Hz], columns kc / 2 pi [Hz]):')
        add('')
        add('| fo \\ kc | ' + ' | '.join(f'{k:g}' for k in ADRC_KC_HZ) + ' |')
        add('|---|' + '---|' * len(ADRC_KC_HZ))
        for fo in ADRC_FO_HZ:
            cells = [f"{r['rms_hz']:.3f} / {r['line_hz']:.2f}" if r['stable']
                     else f"U {r['growth_per_s']:.2g}" for r in scan if r['fo_hz'] == fo]
            add(f'| {fo:g} | ' + ' | '.join(cells) + ' |')
        add('')
    bd, bn = A['best_adrc_delay'], A['best_adrc_no_delay']
    add(f"The unstable cells at moderate gains grow slowly (< 50 /s): a lightly damped closed-loop "
        f"pole near 170 Hz (mode 3) or near 740-990 Hz (modes 17-20) crosses the unit circle, with "
        f"or without the delay. Fast instabilities (hundreds per second) need observer and "
        f"controller bandwidths of kHz, and only those are due to the delay. Best stable ADRC with "
        f"a gain margin of at least 6 dB: observer {bd[0]:g} Hz, kc 2 pi {bd[1]:g} Hz with the delay "
        f"(run: {rows['s3_best']['resp_rms']:.3f} Hz); observer {bn[0]:g} Hz, kc 2 pi {bn[1]:g} Hz "
        f"without (run: {rows['s3_best_nd']['resp_rms']:.3f} Hz); PI (scenario 2) "
        f"{rows['s2']['resp_rms']:.3f} Hz.")
    add('')
    add('Instability runs (claim P6; RF PI in scenario 4, RF ADRC in scenario 3). Statistics of the '
        'detuning after 0.1 s; "saturated": samples with the piezo command at its limit:')
    add('')
    add('| run | status | linear growth [1/s] | RMS 1st / 2nd half [Hz] | peak [Hz] | piezo peak [V] '
        '| saturated |')
    add('|---|---|---|---|---|---|---|')
    for k, s in A['stability'].items():
        stt = s['status'] + (f" at {s['stopped_at_s']:.4f} s ({s['reason']})" if s['reason'] else '')
        add(f"| {s['label']} | {stt} | {s['linear_growth_per_s']:.1f} | "
            f"{_fmt(s['rms_first_half'], '{:.3g}')} / {_fmt(s['rms_second_half'], '{:.3g}')} | "
            f"{_fmt(s['det_peak'], '{:.3g}')} | {_fmt(s['piezo_peak'], '{:.3g}')} | {s['saturated']} |")
    add('')
    add('The field and detuning bounds of the divergence check (|V| above 3x the set point, '
        '|detuning| above 1e5 Hz) cannot see an unstable tuner loop whose piezo the +-200 V limits '
        'clip: the detuning stays bounded (a limit cycle). The saturation check sees it: more than '
        'run.saturation_limit_s (20 ms) worth of steps at a piezo limit within a sliding window of '
        '60 ms (`docs/model.md` "Unstable runs"; the former rule, "most steps of every 1 ms period '
        'for 20 ms in a row", let the RF-ADRC variant, at the limit about half of the time, '
        'complete). The linear spectral radius, the saturation count and the detuning RMS are the '
        'evidence beside the status.')
    add('')

    # ---------------- RF loop
    add('## RF loop margins (one I/Q channel on resonance, exact discrete loop)')
    add('')
    add('| | PI (Kp 2e-6, Ki 5e-3) | ADRC (observer 3 kHz, Kp 2 pi 1 kHz) |')
    add('|---|---|---|')
    p, a = A['rf']['pi'], A['rf']['adrc']
    add(f"| gain margin (critical gain factor) | {p['gain_margin_db_scan']:.1f} dB "
        f"(x{p['critical_gain_factor']:.1f}) | "
        f"{a['gain_margin_db_scan']:.1f} dB (x{a['critical_gain_factor']:.1f}) |")
    add(f"| phase margin at the crossover | {p['phase_margin_deg']:.1f} deg at {p['gain_crossover_hz']:.0f} Hz | "
        f"{a['phase_margin_deg']:.1f} deg at {a['gain_crossover_hz']:.0f} Hz |")
    add(f"| delay margin | {1e6 * p['delay_margin_s']:.0f} us | {1e6 * a['delay_margin_s']:.0f} us |")
    add(f"| closed-loop spectral radius | {p['spectral_radius']:.4f} | {a['spectral_radius']:.4f} |")
    add(f"| continuous approximation | w_n {p['continuous_wn_rad_s']:.0f} rad/s, damping "
        f"{p['continuous_damping']:.3f} | - |")
    add('')
    add('B0 = 4.99e9 V/s per drive unit (QL 2e7, m 368). No further calibration is needed: the '
        'paper\'s PI is critically damped (damping 1 exactly at m = 383) with 26 dB gain margin, so '
        'no result depends on the exact m (`vcav calibrate`).')
    add('')

    # ---------------- filling
    add('## Filling (claims P1, P2): step set point at t = 0, 10 ms')
    add('')
    add('| run | amplitude within 1e-2 / 1e-3 [ms] | overshoot | phase within 1 / 0.1 deg [ms] | '
        'phase peak after 2 ms [deg] | amp. RMS 3-10 ms | detuning min [Hz] | piezo peak [V] |')
    add('|---|---|---|---|---|---|---|---|')
    nin = 'not in 10 ms'
    for k, f in A['fills'].items():
        add(f"| {R[k]['label']} | {_fmt(f['amp_settle_1e-2_s'] * 1e3, '{:.2f}', nin)} / "
            f"{_fmt(f['amp_settle_1e-3_s'] * 1e3, '{:.2f}', nin)} | {100 * f['amp_overshoot']:.1f} % | "
            f"{_fmt(f['phase_settle_1deg_s'] * 1e3, '{:.2f}', nin)} / "
            f"{_fmt(f['phase_settle_0.1deg_s'] * 1e3, '{:.2f}', nin)} | "
            f"{f['phase_peak_after_2ms_deg']:.2f} | {f['amp_rms_after_3ms']:.1e} | "
            f"{f['det_min_hz']:.0f} | {f['piezo_peak_v']:.0f} |")
    add('')
    add('Effect of the tuner loop on the filling (tuner closed vs open, same RF controller):')
    add('')
    add('| comparison | max amplitude difference | phase RMS difference [deg] | relative to the phase RMS |')
    add('|---|---|---|---|')
    for k, d in A['fill_diffs'].items():
        add(f"| {k} | {d['amp_max_diff']:.1e} | {d['phase_rms_diff_deg']:.3f} | "
            f"{100 * d['phase_rel_diff']:.1f} % |")
    add('')
    add('![filling](filling.png)')
    add('')

    # ---------------- engines
    if A['engine_check']:
        add('## Engines')
        add('')
        add('The scenario and filling runs were made on the distributed engine (ROS 2 nodes in '
            'lockstep) and repeated in-process; every other run is in-process.')
        add('')
        add('| run | engine | identical to in-process | max difference [Hz] | wall [s] / in-process [s] |')
        add('|---|---|---|---|---|')
        for k, c in A['engine_check'].items():
            add(f"| {R[k]['label']} | {c['engine']} | {'yes' if c['identical'] else 'NO'} | "
                f"{c['max_abs_diff_hz']:.1e} | {c['wall_s']:.1f} / {c['wall_inprocess_s']:.1f} |")
        add('')

    # ---------------- timing
    T = A['timing']
    add('## Timing')
    add('')
    add(f"{len(T['per_run'])} runs, {sum(v[1] for v in T['per_run'].values()):.1f} simulated s on "
        f"{T['jobs']} worker process(es): {T['runs_wall_s']:.1f} s wall for the runs, "
        f"{T['total_wall_s']:.1f} s in total (with the linear analysis and the figures).")
    add('')
    add('| run | wall [s] | simulated [s] |')
    add('|---|---|---|')
    for k, (w, s_) in sorted(T['per_run'].items(), key=lambda kv: -kv[1][0]):
        add(f"| {R[k]['label']} | {w:.2f} | {s_:.3g} |")
    add('')
    return '\n'.join(L) + '\n'


# --------------------------------------------------------------------------------------------
# command line


def add_arguments(ap) -> None:
    ap.add_argument('--out', default='out/paper', metavar='DIR',
                    help='output directory (default out/paper)')
    ap.add_argument('--engine', choices=('inprocess', 'distributed'), default='inprocess',
                    help='engine of the scenario and filling runs (injection runs: in-process)')
    ap.add_argument('--duration', type=float, default=DEFAULT_DURATION_S, metavar='S',
                    help=f'simulated duration of each scenario run (default {DEFAULT_DURATION_S:g})')
    ap.add_argument('--jobs', type=int, default=None, metavar='N',
                    help='worker processes for the in-process runs (default: CPUs, at most 2)')


def run(args) -> int:
    run_paper(args.out, args.engine, args.duration, args.jobs)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='vcav paper', description=__doc__.split('\n')[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())

"""What ``vcav paper`` runs: the run specifications and the constants of the reproduction.

:func:`build_specs` lists every run (scenarios with and without the piezo delay, their
microphonics-free twins, open-loop baselines, fillings, injections, instability runs);
:func:`load_spec` turns one into a :class:`~virtual_cavity.model.params.Scenario`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import open_loop_variant

DEFAULT_DURATION_S = 10.0
#: the seeds every scenario run is repeated on (microphonics and receivers' noise); the ADRC
#: tunings come from the linear model, which uses no realisation, so no seed both tunes and
#: scores
SEEDS = tuple(range(1, 11))
#: the metrics window starts here [s]: three decay times of mode 1 (1.5 s amplitude decay, so
#: the microphonics variance is within 2 % of stationary: 1 - exp(-2 x 3 / 1.5) = 0.98)
SETTLE_S = 3.0
FILL_S = 0.01
#: the real start-up (ramp 0.1 s, drive limit) runs this long [s]; its metrics window (and the
#: status rule's) starts after the ramp, at START_SETTLE_S: on the ramp the drive is at its limit
#: by design, the amplifier compressed
START_S = 0.3
START_SETTLE_S = 0.2
STABILITY_S = 3.0
INJ_RMS_HZ = 2.0
INJ_BAND_HZ = 2000.0
INJ_SEED = 1001
#: paper's figures (its 350 Hz bandwidth: analysis.calibrate.PAPER_BANDWIDTH_HZ)
PAPER_SUPPRESSION = 5.0
#: ADRC grids of the linear scan (extended at an edge optimum: analysis.tuning)
ADRC_FO_HZ = (50, 100, 200, 300, 500, 700, 1000, 1500, 2000)
ADRC_KC_HZ = (25, 50, 100, 200, 300, 500, 1000, 2000)
#: the parameter bounds an edge extension stops at [Hz] (observer pole, kc / 2 pi)
ADRC_BOUNDS_HZ = {'fo_hz': (5.0, 20000.0), 'kc_hz': (5.0, 20000.0)}
#: the tuner ADRC combination used to show a clear instability (claim P6)
FAST_FO_HZ, FAST_KC_HZ = 2000.0, 2000.0
NO_DELAY = {'piezo.delay_s': 0.0}
#: the paper's idealised reading of what the controllers see (the plant's truth): no longer
#: used by the reproduction, which runs on the default measurement chain (docs/model.md
#: "Measurement chain"); kept for comparisons
IDEAL_MEASUREMENT = {'measurement.ideal': True}
#: the default plant's amplifier (plant.yaml: a 3.8 kW CW solid-state amplifier), which the
#: paper's scenario files replace by an ideal one: claim P1 is also read with it
REAL_AMP = {'amplifier.saturation_power_w': 3800.0, 'amplifier.latency_samples': 1,
            'amplifier.bandwidth_hz': 1.0e6}
#: and the LLRF's drive limit matched to it (1.2 x its saturation drive, anti-windup)
REAL_AMP_LIMIT = {**REAL_AMP, 'llrf_node.drive_limit': 0.8114}
#: P2's other reading: the motor tuner sets the resonance at zero field (no +600 Hz pre-tune)
PRETUNE_ZERO = {'electrical.pretune_field_v': 0.0}
#: the project's working start-up with a real amplifier (docs/model.md "Start-up with a real
#: amplifier"): no pre-tune, the piezo loop closed from t = 0 following the Lorentz detuning up
#: the 0.1 s ramp, the drive limited to the amplifier's range
REAL_START = {**REAL_AMP_LIMIT, **PRETUNE_ZERO, 'tuner_node.enable_s': 0.0}
#: P3a's other reading: no 80 Hz line
NO_LINE = {'microphonics.line_amplitude_hz': 0.0}
#: the twin of a run: no microphonics and noise-free receivers (seed-independent), so run -
#: twin is the response to the disturbances (microphonics and the front end's noise)
QUIET = {'microphonics.enabled': False, 'measurement.probe_noise_rel_rms': 0.0,
         'measurement.forward_noise_rel_rms': 0.0, 'measurement.reflected_noise_rel_rms': 0.0}
TWO_PI = 2 * math.pi
CTRL = {'1': ('PI', 'PI'), '2': ('ADRC', 'PI'), '3': ('ADRC', 'ADRC'), '4': ('PI', 'ADRC'),
        '5': ('ADRC', 'PI + AFF')}


@dataclass(frozen=True)
class RunSpec:
    """One run of the reproduction: a scenario, its overrides, duration [s] and role.

    ``config`` names the configuration a run repeats on several seeds (its row of the report;
    ``key`` = ``config`` + ``_seed<n>``); ``seed`` None: the scenario's own seed (one run)."""
    key: str
    scenario: int
    overrides: tuple[tuple[str, object], ...]
    duration_s: float
    kind: str               # 'main' | 'open' | 'quiet' | 'fill' | 'start' | 'inject' | 'stability'
    label: str
    open_loop: bool = False
    engine: str = 'inprocess'
    config: str = ''
    seed: int | None = None


def _ovd(d: dict[str, object]) -> tuple[tuple[str, object], ...]:
    return tuple(sorted(d.items()))


def scenario_label(n: int, extra: str = '') -> str:
    rf, tu = CTRL[str(n)]
    return f'scenario {n} (RF {rf} / tuner {tu})' + (f', {extra}' if extra else '')


def adrc_overrides(fo_hz: float, kc_hz: float) -> dict[str, object]:
    return {'tuner_node.observer_pole_hz': float(fo_hz),
            'tuner_node.adrc_kc_rad_s': float(TWO_PI * kc_hz)}


def rf_adrc_overrides(kp_rad_s: float) -> dict[str, object]:
    """The RF ADRC's gain matrix Kp = diag(kp_rad_s, kp_rad_s) [rad/s] (the paper's 2 pi x
    1 kHz by default)."""
    return {'llrf_node.adrc_kp_rad_s': [float(kp_rad_s), 0.0, 0.0, float(kp_rad_s)]}


#: key suffix of the in-process copy of a run made on another engine
CHECK_SUFFIX = '_inprocess'
#: the configurations whose twin is another one's (the twin has no microphonics, so the line
#: or its absence changes nothing)
_SAME_TWIN = '_noline'


def seed_key(config: str, seed: int) -> str:
    """The key of ``config``'s run on ``seed``."""
    return f'{config}_seed{seed}'


def config_of(key: str) -> str:
    """The configuration of a run key (the key without its ``_seed<n>``)."""
    return key.split('_seed')[0]


def twin_key(key: str) -> str:
    """The twin of a run: no microphonics, noise-free receivers, seed-independent (so one twin
    serves every seed, and a no-line run shares its line run's)."""
    return config_of(key).replace(_SAME_TWIN, '') + '_q'


def settle_for(duration_s: float) -> float:
    """The metrics window's start [s]: :data:`SETTLE_S`, or 30 % of a run shorter than twice
    that (the short runs of the tests)."""
    return SETTLE_S if duration_s >= 2 * SETTLE_S else 0.3 * duration_s


def _seeded(bd: tuple[float, float] | None, bn: tuple[float, float] | None) -> list[tuple]:
    """The seeded configurations: (config, scenario, overrides, kind, label, open loop); ``bd``,
    ``bn``: the tuned tuner ADRC with and without the delay (observer, kc / 2 pi [Hz]; None:
    not known yet, its configuration left out)."""
    rows = [('ol_pi', 1, {}, 'open', 'tuner open loop (RF PI)', True),
            ('ol_adrc', 2, {}, 'open', 'tuner open loop (RF ADRC)', True)]
    rows += [(f's{n}', n, {}, 'main', scenario_label(n), False) for n in range(1, 6)]
    rows += [('s1_nd', 1, NO_DELAY, 'main', scenario_label(1, 'no delay'), False),
             ('s3_nd', 3, NO_DELAY, 'main', scenario_label(3, 'no delay'), False)]
    if bd is not None:
        rows.append(('s3_best', 3, adrc_overrides(*bd), 'main',
                     scenario_label(3, f'tuned ADRC (observer {bd[0]:g} Hz, kc 2 pi {bd[1]:g} '
                                       'Hz)'), False))
    if bn is not None:
        rows.append(('s3_best_nd', 3, {**adrc_overrides(*bn), **NO_DELAY}, 'main',
                     scenario_label(3, f'tuned ADRC, no delay (observer {bn[0]:g} Hz, kc 2 pi '
                                       f'{bn[1]:g} Hz)'), False))
    rows += [(f's{n}_noline', n, NO_LINE, 'main', scenario_label(n, 'no 80 Hz line'), False)
             for n in (1, 2, 5)]
    rows += [('ol_pi_noline', 1, NO_LINE, 'open', 'tuner open loop (RF PI), no 80 Hz line', True),
             ('ol_adrc_noline', 2, NO_LINE, 'open', 'tuner open loop (RF ADRC), no 80 Hz line',
              True)]
    return rows


def build_specs(duration_s: float, best_delay: tuple[float, float] | None,
                best_nodelay: tuple[float, float] | None, engine: str = 'inprocess',
                seeds=SEEDS, rf_matched_kp_rad_s: float | None = None) -> list[RunSpec]:
    """Every run of the reproduction.

    Parameters
    ----------
    duration_s : float
        Simulated duration of each scenario run [s].
    best_delay, best_nodelay : tuple or None
        The tuned tuner ADRC (observer [Hz], kc / 2 pi [Hz]) with and without the delay; None:
        its runs are left out (the runs that need no tuning, :func:`runs_after_tuning`).
    engine : str
        Engine of the scenario (seed 1) and filling runs; the rest runs in-process.
    seeds : sequence of int
        The seeds of the scenario runs.
    rf_matched_kp_rad_s : float, optional
        The RF ADRC gain whose crossover is the RF PI's (claim P1b's matched comparison);
        None: no matched runs.
    """
    d = duration_s
    win = {'run.settle_s': settle_for(d)}
    specs: list[RunSpec] = []
    twins = set()
    for cfg, n, ov, kind, label, ol in _seeded(best_delay, best_nodelay):
        for sd in seeds:
            specs.append(RunSpec(seed_key(cfg, sd), n, _ovd({**ov, **win, 'run.seed': sd}), d,
                                 kind, f'{label}, seed {sd}', open_loop=ol, config=cfg, seed=sd))
        tk = twin_key(cfg)
        if tk not in twins:
            twins.add(tk)
            base = {k: v for k, v in ov.items() if k not in NO_LINE}
            specs.append(RunSpec(tk, n, _ovd({**base, **win, **QUIET}), d, 'quiet',
                                 label + ', twin (no microphonics, noise-free receivers)',
                                 open_loop=ol, config=tk))
    specs += _fill_specs(rf_matched_kp_rad_s)
    specs += _injection_specs(d, win)
    specs += _stability_specs(min(STABILITY_S, d))
    if engine != 'inprocess':
        specs = _on_engine(specs, engine, seeds[0])
    return specs


def runs_after_tuning(specs: list[RunSpec], first: list[RunSpec]) -> list[RunSpec]:
    """The specs of ``specs`` (with the tunings) that ``first`` (without them:
    ``build_specs(d, None, None, ..., rf_matched_kp_rad_s=None)``) does not hold: the runs that
    wait for a tuning."""
    keys = {s.key for s in first}
    return [s for s in specs if s.key not in keys]


def _fill_specs(matched: float | None) -> list[RunSpec]:
    """The step fillings (claims P1, P2: 10 ms, the tuner closed from t = 0) and the real
    start-up (:data:`REAL_START`, 0.3 s)."""
    step = {'llrf_node.setpoint_ramp_s': 0.0, 'tuner_node.enable_s': 0.0}
    out = []

    def add(key, n, ov, label, open_loop=False, kind='fill', dur=FILL_S):
        out.append(RunSpec(key, n, _ovd(ov), dur, kind, label, open_loop=open_loop, config=key))
    for n in range(1, 6):
        add(f'fill_s{n}', n, step, scenario_label(n, 'step'))
    add('fill_ol_pi', 1, step, 'RF PI, tuner open, step', True)
    add('fill_ol_adrc', 2, step, 'RF ADRC, tuner open, step', True)
    # P2 under the other reading: no motor pre-tune (resonance at zero field)
    for n in (1, 2, 3):
        add(f'fill_pt0_s{n}', n, {**step, **PRETUNE_ZERO}, scenario_label(n, 'step, no pre-tune'))
    add('fill_pt0_ol_pi', 1, {**step, **PRETUNE_ZERO}, 'RF PI, tuner open, step, no pre-tune', True)
    add('fill_pt0_ol_adrc', 2, {**step, **PRETUNE_ZERO},
        'RF ADRC, tuner open, step, no pre-tune', True)
    # P1 with the real start-up (3.8 kW amplifier, no pre-tune, piezo following, drive limit)
    start = {**REAL_START, 'run.settle_s': START_SETTLE_S}
    for n in (1, 2, 3, 4):
        add(f'start_s{n}', n, start, scenario_label(n, 'real start-up'), kind='start',
            dur=START_S)
    if matched is not None:
        m = rf_adrc_overrides(matched)
        add('fill_s2_xo', 2, {**step, **m},
            scenario_label(2, f'step, RF ADRC at the PI\'s crossover (kp {matched:.0f} rad/s)'))
        add('start_s2_xo', 2, {**start, **m},
            scenario_label(2, 'real start-up, RF ADRC at the PI\'s crossover'), kind='start',
            dur=START_S)
    return out


def _injection_specs(d: float, win: dict) -> list[RunSpec]:
    """The injection runs (always in-process, seed 1): the response to the injection is the
    injected run minus the same run without it (s1, s3, s5, s1_nd and the open loop)."""
    base = {'ol_pi': (1, {}, True), 's1': (1, {}, False), 's3': (3, {}, False),
            's5': (5, {}, False), 's1_nd': (1, NO_DELAY, False)}
    out = []
    for cfg, (n, ov, ol) in base.items():
        key = 'inj_ol' if cfg == 'ol_pi' else f'inj_{cfg}'
        lab = 'tuner open loop' if ol else scenario_label(n, 'no delay' if ov else '')
        out.append(RunSpec(key, n, _ovd({**ov, **win, 'run.seed': 1}), d, 'inject',
                           'injection, ' + lab.rstrip(', '), open_loop=ol, config=key, seed=1))
    return out


def _stability_specs(st: float) -> list[RunSpec]:
    """Claim P6: the fast tuner ADRC with both RF controllers, closed at t = 0 (on the +600 Hz
    pre-tune) and after the filling (0.12 s, at flat top), with the nominal and with removed
    piezo limits; and the control runs, the same with the paper's ADRC gains."""
    fast = adrc_overrides(FAST_FO_HZ, FAST_KC_HZ)
    wide = {'piezo.v_min': -1e9, 'piezo.v_max': 1e9, 'tuner_node.v_min': -1e9,
            'tuner_node.v_max': 1e9}
    out = []
    for n in (4, 3):
        for when, en in (('t0', {'tuner_node.enable_s': 0.0}), ('late', {})):
            at = 'closed at t = 0' if when == 't0' else 'closed at flat top'
            for name, ov, lab in (
                    (f'fast_s{n}_{when}', fast, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz, {at}'),
                    (f'ctrl_s{n}_{when}', {}, f"the paper's ADRC, {at}")):
                out.append(RunSpec(name, n, _ovd({**ov, **en}), st, 'stability',
                                   scenario_label(n, lab), config=name))
    for when, en in (('t0', {'tuner_node.enable_s': 0.0}), ('late', {})):
        at = 'closed at t = 0' if when == 't0' else 'closed at flat top'
        out.append(RunSpec(f'fast_s4_wide_{when}', 4, _ovd({**fast, **wide, **en}), st,
                           'stability', scenario_label(
                               4, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz, no piezo limits, {at}'),
                           config=f'fast_s4_wide_{when}'))
    out.append(RunSpec('fast_s4_wide_nd_late', 4, _ovd({**fast, **wide, **NO_DELAY}), st,
                       'stability', scenario_label(
                           4, f'ADRC {FAST_FO_HZ:g}/{FAST_KC_HZ:g} Hz, no piezo limits, '
                              'no delay, closed at flat top'), config='fast_s4_wide_nd_late'))
    return out


def _on_engine(specs: list[RunSpec], engine: str, seed: int) -> list[RunSpec]:
    """The paper's scenario runs of ``seed`` and the fillings on ``engine``, each also
    in-process (key + :data:`CHECK_SUFFIX`) to check the engines agree bit for bit; every
    other run in-process."""
    chosen = {seed_key(f's{n}', seed) for n in range(1, 6)} | {
        sp.key for sp in specs if sp.kind == 'fill'}
    out = []
    for sp in specs:
        if sp.key in chosen:
            out.append(dataclasses.replace(sp, engine=engine))
            out.append(dataclasses.replace(sp, key=sp.key + CHECK_SUFFIX))
        else:
            out.append(sp)
    return out


def paper_scenario(name, overrides: dict | None = None) -> Scenario:
    """Scenario ``name`` of the reproduction (the default measurement chain) under
    ``overrides``."""
    return load_scenario(name, dict(overrides or {}))


def load_spec(spec: RunSpec) -> Scenario:
    sc = paper_scenario(spec.scenario, dict(spec.overrides))
    return open_loop_variant(sc) if spec.open_loop else sc

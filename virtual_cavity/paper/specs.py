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

DEFAULT_DURATION_S = 1.0
FILL_S = 0.01
STABILITY_S = 0.3
INJ_RMS_HZ = 2.0
INJ_BAND_HZ = 2000.0
INJ_SEED = 1001
EXTRA_SEEDS = (2, 3)
#: paper's figures (its 350 Hz bandwidth: analysis.calibrate.PAPER_BANDWIDTH_HZ)
PAPER_SUPPRESSION = 5.0
#: ADRC grids of the linear scan
ADRC_FO_HZ = (50, 100, 200, 300, 500, 700, 1000, 1500, 2000)
ADRC_KC_HZ = (25, 50, 100, 200, 300, 500, 1000, 2000)
#: the tuner ADRC combination used to show a clear instability (claim P6)
FAST_FO_HZ, FAST_KC_HZ = 2000.0, 2000.0
NO_DELAY = {'piezo.delay_s': 0.0}
#: the paper's reading of what the controllers see: the plant's truth (its idealised
#: measurement; docs/model.md "Measurement chain").  The reproduction is of this reading; the
#: issue "A reproduction a referee would accept" redoes it on the default measurement chain
PAPER_READING = {'measurement.ideal': True}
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


@dataclass(frozen=True)
class RunSpec:
    """One run of the reproduction: a scenario, its overrides, duration [s] and role."""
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


def paper_scenario(name, overrides: dict | None = None) -> Scenario:
    """Scenario ``name`` as the paper reads it: :data:`PAPER_READING` under ``overrides``."""
    return load_scenario(name, {**PAPER_READING, **(overrides or {})})


def load_spec(spec: RunSpec) -> Scenario:
    sc = paper_scenario(spec.scenario, dict(spec.overrides))
    return open_loop_variant(sc) if spec.open_loop else sc

"""What the studies tune and score with: one controller's runs on several seeds, the margins of
its linearised tuner loop, and the evaluation of a gain-grid point under the tuning rule
(:mod:`virtual_cavity.analysis.tuning`).

A *seed* is the scenario's ``run.seed``: it draws the microphonics (and the receivers' noise),
and the microphonics part of the detuning is the same for every controller on the same seed
(the piezo acts on the modes by superposition), so controllers compared on the same seeds face
the same perturbation and their differences are paired.  A point is tuned on
:data:`TRAINING_SEEDS` and scored on :data:`SCORING_SEEDS` (disjoint), with runs of
:data:`DURATION_S` and the metrics window ``t >= SETTLE_S``.

A run's row (:func:`run_seed`): ``seed``, ``status``/``reason`` (the engine's, then
:func:`virtual_cavity.sim.verdict.judge` with the open-loop twin of the same seed when it is
given: ``limit_cycle``, ``saturated``), ``stable`` (completed and finite), ``detuning_rms_hz``
(about zero), ``detuning_mean_hz``, ``detuning_peak_hz``, ``line_amplitude_hz`` (lock-in at the
plant's line), ``detuning_sd_hz`` (the standard deviation about that mean: :data:`SCORE`),
``piezo_peak_v``, ``wall_s``.

The studies tune and compare the detuning's standard deviation, not its RMS about zero: the
estimate the tuner closes on carries the front end's calibration bias (+1.72 Hz of true
detuning at the operating point, docs/model.md "Measurement chain"), the same for every
controller fed the estimate; an RMS score rewards a controller for the part of that offset a
slow integrator leaves uncorrected within the run (ki driven to its bound), which is no
property of the controller.  The mean stays reported beside it.  The runs use the scenario's measurement chain
(``config/plant.yaml``: the default front end, ``measurement.ideal: false``), and so does the
linearised loop (:func:`virtual_cavity.analysis.loop_analysis.tuner_loop` closes on the LLRF's
detuning estimate).
"""
from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing as mp
import signal
import time
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from virtual_cavity.analysis.loop_analysis import critical_gain_factor, tuner_loop
from virtual_cavity.analysis.tuning import MIN_GAIN_MARGIN_DB, admits
from virtual_cavity.sim import sweep as S
from virtual_cavity.sim.config import ConfigError
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.series import BLOCK_STEPS
from virtual_cavity.sim.verdict import WindowCounts, judge

#: the seeds a point is tuned on
TRAINING_SEEDS = (101, 102)
#: the seeds a tuned point is scored on (none of them a training seed)
SCORING_SEEDS = tuple(range(1, 11))
#: simulated time of a run [s]
DURATION_S = 10.0
#: the metrics window starts here [s] (the scenarios' CW start-up is over)
SETTLE_S = 0.3
SEED = '/**.run.seed'
#: the figure a point is tuned on and controllers are compared by [Hz] (module docstring)
SCORE = 'detuning_sd_hz'


class _Window(S._WindowMetrics):
    """The sweep's window metrics with the detuning's mean over the window [Hz]."""

    def __init__(self, ts_s: float, settle_s: float, line_hz: float) -> None:
        super().__init__(ts_s, settle_s, line_hz)
        self.total = 0.0

    def write_block(self, blk, k0: int) -> None:
        start = max(0, self.k0 - k0)
        if start < len(blk):
            self.total += float(np.sum(blk.data['detuning_hz'][start:]))
        super().write_block(blk, k0)

    def result(self) -> dict[str, float]:
        m = super().result()
        mean = self.total / self.count if self.count else math.nan
        sd = math.sqrt(max(m['detuning_rms_hz'] ** 2 - mean ** 2, 0.0))
        return m | {'detuning_mean_hz': mean, 'detuning_sd_hz': sd}


def with_overrides(sc: Scenario, overrides: Mapping[str, object], src: str = 'study') -> Scenario:
    """``sc`` with dotted overrides (as ``--set``); raises ConfigError for a bad value."""
    return S.apply_overrides(sc, dict(overrides), src) if overrides else sc


def run_seed(sc: Scenario, seed: int, duration_s: float = DURATION_S,
             settle_s: float = SETTLE_S, open_loop_rms_hz: float | None = None) -> dict:
    """One run of ``sc`` on ``seed``: its row (module docstring).  Never raises for a run that
    fails: the row says so."""
    sc = with_overrides(sc, {SEED: int(seed)}, f'seed {seed}')
    sink = _Window(sc.plant.ts_s, settle_s, sc.plant.microphonics.line_hz)
    counts = WindowCounts(sc, expected_n=int(round(duration_s / sc.plant.ts_s)), settle_s=settle_s)
    t0 = time.perf_counter()
    try:
        res = run_inprocess(sc, duration_s=duration_s, sinks=[sink, counts], keep_series=False,
                            block_steps=BLOCK_STEPS)
        status, reason = res.status, res.reason
    except Exception as e:  # noqa: BLE001 - a failing run is a row, not a crash of the study
        status, reason = 'failed', f'{type(e).__name__}: {e}'
    m = sink.result() | counts.result()
    if open_loop_rms_hz is not None and math.isfinite(open_loop_rms_hz):
        m['open_loop_detuning_rms_hz'] = open_loop_rms_hz
    status, reason = judge(status, reason, m, sc.run)
    stable = status == 'completed' and all(
        math.isfinite(m[k]) for k in ('detuning_rms_hz', 'detuning_peak_hz'))
    keep = ('detuning_rms_hz', 'detuning_mean_hz', 'detuning_sd_hz', 'detuning_peak_hz',
            'line_amplitude_hz', 'piezo_peak_v')
    return {'seed': int(seed), 'status': status, 'reason': reason, 'stable': stable,
            **{k: float(m[k]) for k in keep}, 'wall_s': time.perf_counter() - t0}


def run_seeds(sc: Scenario, seeds: Iterable[int], duration_s: float = DURATION_S,
              settle_s: float = SETTLE_S,
              open_loop: Mapping[int, float] | None = None) -> list[dict]:
    """:func:`run_seed` on every seed (``open_loop``: seed -> the open-loop twin's RMS)."""
    return [run_seed(sc, s, duration_s, settle_s, (open_loop or {}).get(int(s)))
            for s in seeds]


def open_loop_rows(sc: Scenario, seeds: Iterable[int], duration_s: float = DURATION_S,
                   settle_s: float = SETTLE_S) -> dict[int, dict[str, float]]:
    """seed -> ``{'detuning_rms_hz', 'detuning_sd_hz'}`` [Hz] of ``sc`` with the tuner loop
    open (NaN if the run failed): the RMS feeds the status rule's open-loop reference, the
    standard deviation the studies' comparisons."""
    ol = with_overrides(sc, {'tuner_node.algorithm': 'none', 'tuner_node.feedforward': 'none'})
    keys = ('detuning_rms_hz', SCORE)
    return {int(r['seed']): {k: r[k] if r['status'] == 'completed' else math.nan for k in keys}
            for r in run_seeds(ol, seeds, duration_s, settle_s)}


# --------------------------------------------------------------------------------------------
# the linearised loop

def linear_loop(sc: Scenario):
    """The linearised tuner loop of ``sc`` (``loop_analysis.tuner_loop``; its piezo path is
    built once per process and plant: ``loop_analysis.tuner.tuner_plant``)."""
    return tuner_loop(sc)


def loop_margins(sc: Scenario, min_gain_margin_db: float | None = None) -> dict[str, float]:
    """The margins of the linearised tuner loop of ``sc`` (``TunerLoop.margins``: the scanned
    gain margin [dB], the phase margin [deg], ...) and ``stable``, ``spectral_radius``; an
    unstable loop has NaN margins.  ``min_gain_margin_db``: a loop below it gets its gain
    margin only (the phase margin NaN: the frequency-response margins take 30 times longer)."""
    loop = linear_loop(sc)
    rho = loop.spectral_radius
    if not loop.stable:
        return {'stable': False, 'spectral_radius': rho, 'gain_margin_db_scan': math.nan,
                'phase_margin_deg': math.nan}
    if min_gain_margin_db is not None:
        kc = critical_gain_factor(loop.plant, loop.controller)
        gm = 20.0 * math.log10(kc) if 0 < kc < math.inf else kc
        if not gm >= min_gain_margin_db:
            return {'stable': True, 'spectral_radius': rho, 'critical_gain_factor': kc,
                    'gain_margin_db_scan': gm, 'phase_margin_deg': math.nan}
    m = loop.margins()
    return {'stable': True, 'spectral_radius': rho,
            **{k: float(v) for k, v in m.items() if isinstance(v, (int, float))}}


def admissibility(sc: Scenario) -> dict:
    """The margins of ``sc``'s loop and the rule's verdict: ``gain_margin_db``,
    ``phase_margin_deg`` (NaN when the gain margin already fails), ``admissible``, ``reason``
    ('' when admissible)."""
    m = loop_margins(sc, MIN_GAIN_MARGIN_DB)
    ok, why = admits(m)
    if not m['stable']:
        why = f'linearised loop unstable (spectral radius {m["spectral_radius"]:.6f})'
    return {'gain_margin_db': m['gain_margin_db_scan'], 'phase_margin_deg': m['phase_margin_deg'],
            'admissible': ok, 'reason': why}


def evaluator(base: Scenario, fixed: Mapping[str, object], seeds: Sequence[int] = TRAINING_SEEDS,
              duration_s: float = DURATION_S, settle_s: float = SETTLE_S,
              open_loop: Mapping[int, float] | None = None
              ) -> Callable[[dict[str, float]], dict]:
    """``evaluate(point)`` for :func:`virtual_cavity.analysis.tuning.tune`: ``base`` with
    ``fixed`` and the point's gains; admissible when its linearised loop passes the rule and
    its runs on ``seeds`` are stable (the runs only for a point the rule admits); ``score`` the
    mean :data:`SCORE` [Hz] over those runs, ``train_sd_hz`` each (``train_rms_hz`` beside)."""
    def evaluate(point: dict[str, float]) -> dict:
        try:
            sc = with_overrides(base, {**fixed, **point}, 'tuning point')
        except ConfigError as e:
            return {'admissible': False, 'reason': f'{e.key}: {e.message}', 'score': math.nan}
        row = admissibility(sc) | {'score': math.nan}
        if not row['admissible']:
            return row
        runs = run_seeds(sc, seeds, duration_s, settle_s, open_loop)
        row['train_rms_hz'] = [r['detuning_rms_hz'] for r in runs]
        row['train_sd_hz'] = [r[SCORE] for r in runs]
        bad = [r for r in runs if not r['stable']]
        if bad:
            return row | {'admissible': False,
                          'reason': f'seed {bad[0]["seed"]}: {bad[0]["status"]}'}
        return row | {'score': float(np.mean(row['train_sd_hz']))}
    return evaluate


# --------------------------------------------------------------------------------------------
# in parallel


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the study's process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def parallel(fn: Callable, items: Sequence, workers: int = 2,
             report: Callable[[object], None] | None = None) -> list:
    """``[fn(*item) for item in items]`` on ``workers`` forked processes (1: in this one), in
    the order of ``items``; ``report(result)`` as each finishes."""
    if workers <= 1:
        out = []
        for it in items:
            out.append(fn(*it))
            if report:
                report(out[-1])
        return out
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context('fork'),
                                initializer=_ignore_sigint) as ex:
        futs = {ex.submit(fn, *it): i for i, it in enumerate(items)}
        res: dict[int, object] = {}
        for f in cf.as_completed(futs):
            res[futs[f]] = f.result()
            if report:
                report(res[futs[f]])
    return [res[i] for i in range(len(items))]

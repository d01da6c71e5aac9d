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
definitions) and the PNG figures, and logs the wall time of every run (INFO: shown on stderr by
the command line unless ``--quiet``).  The linear loop
analysis (:mod:`virtual_cavity.analysis.loop_analysis`) runs next to the simulations and its predictions
are shown beside the measurements.

The tunings and the in-process runs go to one pool of ``--jobs`` worker processes (default:
the number of CPUs, at most 2; :mod:`.pool`): the runs that need no tuning start beside the
tunings, the tuned ones when their tuning is known.  With ``--engine distributed`` the
scenario and filling runs go through
``virtual_cavity.orchestration.orchestrate.run_distributed`` one after the other; the injection
runs use an in-process loop in any case (they add a signal inside the plant step, which only
the in-process loop can).

The package holds, one concept a module: :mod:`.specs` (what to run), :mod:`.runs` (running it,
the process pool), :mod:`.estimators` (sensitivity, settling, lock-in, window statistics),
:mod:`.predictions` (the linear analysis beside the runs), :mod:`.results` (the numbers of the
report), :mod:`.verdicts` (claims P1-P7), :mod:`.figures` and :mod:`.report` (the report from
``templates/report.md``).  This module runs the whole pipeline (:func:`run_paper`; the command:
``vcav paper``, :mod:`virtual_cavity.cli.paper`); it re-exports the names other code uses.
"""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path


from virtual_cavity.threads import single_thread_blas
from virtual_cavity.paper.estimators import (BAND_CENTRES, CHECK_F_HZ, FINE_F, NPERSEG, band_median,
                                             broadband_minus3db_hz, fill_settling, h1_sensitivity,
                                             lockin, window_stats)
from virtual_cavity.paper.figures import write_figures
from virtual_cavity.analysis.calibrate import PAPER_BANDWIDTH_HZ
from virtual_cavity.orchestration.availability import ros2_missing
from virtual_cavity.paper.pool import TaskQueue
from virtual_cavity.paper.predictions import (alternatives_table, collocated_variant,
                                              linear_prediction, queue_tunings, tunings)
from virtual_cavity.paper.report import jsonable, report
from virtual_cavity.paper.results import analyse
from virtual_cavity.paper.runs import (RunLog, execute, injection_signal, run_all,
                                       run_with_injection)
from virtual_cavity.paper.specs import (ADRC_FO_HZ, ADRC_KC_HZ, CHECK_SUFFIX, DEFAULT_DURATION_S,
                                        FAST_FO_HZ, FAST_KC_HZ, FILL_S, IDEAL_MEASUREMENT,
                                        INJ_BAND_HZ, INJ_RMS_HZ, INJ_SEED, NO_DELAY, NO_LINE,
                                        PAPER_SUPPRESSION, PRETUNE_ZERO, QUIET, REAL_AMP,
                                        REAL_AMP_LIMIT, REAL_START, SEEDS, STABILITY_S, RunSpec,
                                        adrc_overrides, build_specs, load_spec, paper_scenario,
                                        runs_after_tuning, scenario_label, seed_key, twin_key)
from virtual_cavity.paper.verdicts import CLAIMS, verdicts
from virtual_cavity.sim.engine import open_loop_variant

log = logging.getLogger(__name__)

__all__ = [
    'ADRC_FO_HZ', 'ADRC_KC_HZ', 'BAND_CENTRES', 'CHECK_F_HZ', 'CHECK_SUFFIX', 'CLAIMS',
    'DEFAULT_DURATION_S', 'FAST_FO_HZ', 'FAST_KC_HZ', 'FILL_S', 'FINE_F', 'IDEAL_MEASUREMENT',
    'INJ_BAND_HZ', 'INJ_RMS_HZ', 'INJ_SEED', 'NO_DELAY', 'NO_LINE', 'NPERSEG',
    'PAPER_BANDWIDTH_HZ', 'PAPER_SUPPRESSION', 'PRETUNE_ZERO', 'QUIET', 'REAL_AMP',
    'REAL_AMP_LIMIT', 'REAL_START', 'SEEDS', 'STABILITY_S', 'RunSpec', 'adrc_overrides',
    'alternatives_table', 'analyse', 'paper_scenario', 'band_median', 'broadband_minus3db_hz',
    'build_specs', 'collocated_variant', 'execute', 'fill_settling', 'h1_sensitivity',
    'injection_signal', 'linear_prediction', 'load_spec', 'lockin', 'open_loop_variant',
    'report', 'run_all', 'run_paper', 'run_with_injection', 'scenario_label', 'seed_key',
    'tunings', 'twin_key', 'verdicts', 'window_stats', 'write_figures']


def run_paper(out_dir, engine: str = 'inprocess', duration_s: float = DEFAULT_DURATION_S,
              jobs: int | None = None, progress: bool = False,
              seeds=SEEDS) -> dict[str, object]:
    """Run everything, write ``out_dir/reproduction.md`` and the figures; return the numbers.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (created).
    engine : {'inprocess', 'distributed'}
        Engine of the scenario and filling runs.
    duration_s : float
        Simulated duration of each scenario run [s].
    jobs : int, optional
        Worker processes of the in-process runs (default: the CPUs, at most 2).
    progress : bool
        Show the runs done (a bar on a terminal, a line every few seconds in a log).
    seeds : sequence of int
        The seeds every scenario configuration runs on (default :data:`SEEDS`, 1-10).

    Returns
    -------
    dict
        The numbers of the report (:func:`virtual_cavity.paper.results.analyse`, with
        ``'timing'``).
    """
    with single_thread_blas():
        return _run_paper(out_dir, engine, duration_s, jobs, progress, tuple(seeds))


def _run_paper(out_dir, engine, duration_s, jobs, progress, seeds) -> dict[str, object]:
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if engine == 'distributed':
        why = ros2_missing()
        if why:
            log.warning('vcav paper: the distributed engine is not available (%s); '
                        'running in-process instead', why)
            engine = 'inprocess'
    jobs = jobs or min(2, os.cpu_count() or 1)

    R, specs, tun, wall_tuning = _tunings_and_runs(duration_s, engine, seeds, jobs, progress)
    wall_runs = time.perf_counter() - t_start
    by_key = {s.key: s for s in specs}

    log.info('analysis and figures ...')
    t0 = time.perf_counter()
    A = analyse(R, by_key, tun)
    write_figures(R, A, out)
    wall_total = time.perf_counter() - t_start
    A['timing'] = {'runs_wall_s': wall_runs, 'tuning_wall_s': wall_tuning,
                   'total_wall_s': wall_total, 'jobs': jobs, 'cpus': os.cpu_count(),
                   'load_average_start': load_start, 'load_average_end': os.getloadavg()[0],
                   'engine': engine,
                   'per_run': {k: (R[k]['wall_s'], R[k]['sim_s']) for k in R}}
    (out / 'reproduction.md').write_text(report(R, A, engine, duration_s))
    summary = {k: v for k, v in A.items() if k not in ('W', 'sens')}
    (out / 'reproduction.json').write_text(json.dumps(jsonable(summary), indent=1) + '\n')
    log.info('analysis %.1f s; total %.1f s wall', time.perf_counter() - t0, wall_total)
    return A


def _tunings_and_runs(duration_s, engine, seeds, jobs, progress):
    """The tunings and the runs on one :class:`~virtual_cavity.paper.pool.TaskQueue`: the
    tunings first, the runs that need none beside them, the others (the tuned ADRC, the RF ADRC
    at the PI's crossover) queued when the tunings end.  Returns (results by key, every spec,
    the tunings, the wall time until the tunings ended [s])."""
    log.info('tunings (linear model: tuner ADRC with and without the delay, RF ADRC at the RF '
             'PI\'s crossover) on the pool beside the runs that need none ...')
    t0 = time.perf_counter()
    first = build_specs(duration_s, None, None, engine, seeds, None)
    n_runs = len(build_specs(duration_s, (1.0, 1.0), (1.0, 1.0), engine, seeds, 1.0))
    rec = RunLog(n_runs, progress)
    q = TaskQueue(jobs)
    here = rec.queue(q, first)
    got: dict[str, object] = {}

    def tuned(tun: dict) -> None:
        got['tun'], got['tuning_wall_s'] = tun, time.perf_counter() - t0
        bd, bn = (tuple(tun[k]['best'].values()) for k in ('adrc_delay', 'adrc_no_delay'))
        kp = tun['rf_adrc_matched']['kp_rad_s']
        log.info('  %.1f s: tuner ADRC with delay observer %g Hz, kc 2 pi %g Hz; without delay '
                 '%g Hz, %g Hz; RF ADRC kp %.0f rad/s', got['tuning_wall_s'], *bd, *bn, kp)
        got['specs'] = build_specs(duration_s, bd, bn, engine, seeds, kp)
        here.extend(rec.queue(q, runs_after_tuning(got['specs'], first)))
    queue_tunings(q, tuned)
    log.info('%d runs, %d worker(s), engine %s:', n_runs, jobs, engine)
    q.run()
    rec.run_here(here)
    return rec.results, got['specs'], got['tun'], got['tuning_wall_s']

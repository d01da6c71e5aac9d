"""``vcav run`` of a cryomodule file (``vcav run cryomodule``): the in-process cryomodule engine
(:mod:`virtual_cavity.sim.cryomodule_engine`) and its open-loop twin, side by side in two
threads as ``vcav run`` runs a cavity and its twin; ``metrics.json`` (per cavity, each judged
by the status rule of one cavity, the vector sum: :mod:`virtual_cavity.analysis.cryomodule`), ``series.npz`` (a leading
cavity axis), ``params.yaml`` and the figures.  ``--engine distributed``: the run over ROS 2
(:mod:`virtual_cavity.orchestration.cryomodule`, either topology), the twin in-process;
``--epics PREFIX`` serves it as EPICS PVs (one epics_node: every cavity under
``PREFIX CAV<i>:``, the module under PREFIX; docs/epics.md "A cryomodule").
Without ``--no-bag`` either engine records a bag per cavity, ``out/bag/cav<i>``, and the
vector_sum topology the vector sum's, ``out/bag/vector_sum``
(:mod:`virtual_cavity.sim.cryomodule_recording`)."""
from __future__ import annotations

import dataclasses
import json
import math
import signal as _signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from virtual_cavity.cli.exits import EXIT_BAD_INPUT, EXIT_INTERRUPTED, INTERRUPTED_REASON
from virtual_cavity.cli.outputs import exit_code
from virtual_cavity.cli.run import (bag_options_of, epics_options, run_overrides, set_options,
                                    warn_line, with_sets_described)
from virtual_cavity.sim.config import ConfigError
from virtual_cavity.sim.cryomodule import load_cryomodule, write_params_file
from virtual_cavity.sim.cryomodule_recording import VECTOR_SUM_BAG, CryomoduleBags, cavity_bags
from virtual_cavity.sim.cryomodule_series import save_cavities
from virtual_cavity.sim.linac import vector_sum_amplifier_counts
from virtual_cavity.sim.verdict import saturation_problems

def refused_options(args) -> str:
    """Why ``vcav run`` of a cryomodule refuses the options ('' when it takes them)."""
    vector_sum = getattr(args, 'topology', 'per_cavity') == 'vector_sum'
    if args.real_time and args.engine != 'distributed':
        return ('--real-time runs the cavities over ROS 2 (no --engine inprocess; '
                'docs/cryomodule.md "In real time")')
    if args.record_extra:
        return '--record-extra is a single-cavity option'
    if args.epics is not None and args.engine != 'distributed':
        return '--epics PREFIX serves a distributed run (no --engine inprocess)'
    # local: start-up of vcav (the PV table loads the analysis layer)
    from virtual_cavity.epics.cryomodule_pvs import prefix_problem
    if args.epics is not None and (why := prefix_problem(args.epics, args.n_cavities,
                                                         getattr(args, 'topology', 'per_cavity'))):
        return f'--epics {args.epics}: {why}'
    try:
        external = external_roles(args.external, args.n_cavities, vector_sum)
    except ValueError as e:
        return str(e)
    if external and args.engine != 'distributed':
        return '--external: the controllers of a distributed run (no --engine inprocess)'
    if args.controllers != 'per_cavity' and args.engine != 'distributed':
        return ('--controllers: the controllers of a run over ROS 2 (no --engine inprocess, '
                'whose controllers are objects in its loop)')
    if args.real_time and any(role == 'llrf' for _i, role in external):
        return ('--real-time: the RF loops run in the cryomodule node (no --external '
                'cavN.llrf)')
    return ''


def external_roles(names, n_cavities: int, vector_sum: bool) -> list[tuple[int, str]]:
    """The (cavity, role) pairs of ``--external`` (``cav3.llrf``, ``cav3.tuner``;
    ``vector_sum.llrf``: (-1, 'llrf'), the vector_sum topology's one RF controller); ValueError
    naming the option for any other."""
    out = []
    for name in names:
        where, _, role = name.partition('.')
        if where == 'vector_sum' and role == 'llrf' and vector_sum:
            out.append((-1, 'llrf'))
            continue
        digits = where[3:]
        ok = (where.startswith('cav') and digits.isdigit() and int(digits) < n_cavities
              and role in ('llrf', 'tuner') and not (vector_sum and role == 'llrf'))
        if not ok:
            llrf = 'vector_sum.llrf' if vector_sum else 'cavN.llrf'
            raise ValueError(f'--external {name}: a controller of this cryomodule is cavN.tuner or '
                             f'{llrf}, N from 0 to {n_cavities - 1}')
        out.append((int(digits), role))
    return out


def _load(args):
    overrides, labels = run_overrides(args)
    cms = load_cryomodule(args.scenario, overrides or None, labels=labels, warn=warn_line,
                          strict=getattr(args, 'strict', False))
    return dataclasses.replace(cms, base=with_sets_described(cms.base,
                                                             set_options(overrides, labels)))


def cmd_run_cryomodule(args) -> int:
    """``vcav run`` of a cryomodule file; the exit status of the module's status."""
    t_start = time.perf_counter()
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.model.microphonics import DisturbanceExhausted
    from virtual_cavity.sim.cryomodule_replay import check_recordings
    from virtual_cavity.storage.bag import BagError
    try:
        cms = _load(args)
        # the replayed recordings read and checked before anything runs (a single cavity's rule)
        check_recordings(cms, int(round(cms.base.run.duration_s / cms.base.plant.ts_s)))
    except (ConfigError, BagError, DisturbanceExhausted) as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    args.topology, args.n_cavities = cms.cm.topology, cms.n
    why = refused_options(args)
    if why:
        print(f'vcav: error: {why}', file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out or f'out/{cms.name}')
    out.mkdir(parents=True, exist_ok=True)
    write_params_file(cms, out / 'params.yaml')
    # local: start-up of vcav (the layers of a command load when it runs: the kernels)
    from virtual_cavity.sim.cryomodule_engine import open_loop_cryomodule, run_cryomodule
    _warm_up(cms, run_cryomodule)
    startup_s = time.perf_counter() - t_start
    twin = not args.no_open_loop and cms.base.tuner.algorithm != 'none'
    t0, cpu0 = time.perf_counter(), time.process_time()
    try:
        res, ol = _run_with_twin(cms, run_cryomodule, open_loop_cryomodule if twin else None,
                                 progress=not args.quiet,
                                 main=_main_run(args, out, run_cryomodule),
                                 after=args.real_time)
    except RuntimeError as e:       # the distributed run's DistributedRunError, a plant's refusal
        finalised = not args.no_bag and args.engine != 'distributed'   # _recorded_inprocess
        print(f'vcav: error: the {args.engine} run failed: {e}'
              + (f'; the recordings in {out / "bag"} are finalised (status failed)'
                 if finalised else ''), file=sys.stderr)
        return exit_code('failed')
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    doc = outputs(cms, res, ol, out, wall, cpu, figures=not args.no_figures,
                  external=tuple(args.external), recorded=not args.no_bag,
                  controllers=args.controllers if args.engine == 'distributed' else None)
    print(summary(doc, startup_s))
    if res.status == 'interrupted':
        return EXIT_INTERRUPTED
    return exit_code(doc['status'])


def _warm_up(cms, run_cryomodule) -> None:
    """Compile (or load from the cache) the kernels of this topology: 20 steps of 2 cavities
    (the types of the run's call for any n_cavities but 1), or of 1."""
    cm = dataclasses.replace(cms.cm, n_cavities=min(2, cms.n), beam_phase_deg=[],
                             drive_split_phase_deg=[], shared_weights=[], shared_source='model',
                             microphonics_bag_paths=[])
    run_cryomodule(dataclasses.replace(cms, cm=cm), 20 * cms.base.plant.ts_s)


def _bags(out: Path) -> list[str] | None:
    """The cavities' bags of a run (``out/bag/cav<i>``, in cavity order), None without any."""
    return [str(b) for b in cavity_bags(out / 'bag')] or None


def _vector_sum_bag(out: Path) -> str | None:
    """The vector-sum bag of a run (``out/bag/vector_sum``), None without one."""
    b = out / 'bag' / VECTOR_SUM_BAG
    return str(b) if (b / 'metadata.yaml').is_file() else None


def _recorded_inprocess(args, out: Path, run_cryomodule):
    """The in-process run recorded into ``out/bag``
    (:class:`virtual_cavity.sim.cryomodule_recording.CryomoduleBags`): ``main(cms, stop)``;
    the bags are finalised however the run ends (an error: 'failed', with it)."""
    opts = bag_options_of(args)

    def main(cms, stop):
        bags = CryomoduleBags(out / 'bag', cms, compression=opts['compression'],
                              analysis=opts['analysis'])
        try:
            res = run_cryomodule(cms, None, stop=stop, progress=not args.quiet, record=bags)
        except BaseException as e:
            bags.fail(f'{type(e).__name__}: {e}')
            raise
        bags.close(res)
        return res
    return main


def _main_run(args, out: Path, run_cryomodule=None):
    """The run (None: in-process without a bag, ``_run_with_twin``'s own): in-process with
    its bags (:func:`_recorded_inprocess`), or ``--engine distributed``, the cryomodule over
    ROS 2 (:func:`virtual_cavity.orchestration.cryomodule.run_cryomodule_distributed`), its
    files in ``out/distributed``; ``main(cms, stop)``."""
    if args.engine != 'distributed':
        return None if args.no_bag else _recorded_inprocess(args, out, run_cryomodule)
    # local: the distributed engine's orchestration only for a distributed run
    from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed

    def main(cms, stop):
        return run_cryomodule_distributed(
            cms, None, out, domain_id=args.domain, reply_timeout_s=args.reply_timeout,
            stop=stop, record=not args.no_bag, bag_options=bag_options_of(args),
            real_time=args.real_time, controllers=args.controllers,
            epics=epics_options(args),
            external=external_roles(args.external, cms.n, cms.cm.topology == 'vector_sum'),
            log=None if args.quiet else lambda s: print(f'vcav: {s}', file=sys.stderr))
    return main


def _run_with_twin(cms, run_cryomodule, twin_of, progress: bool, main=None, after=False):
    """The run (``main(cms, stop)``, default in-process) and (``twin_of`` not None) its
    open-loop twin (in-process) in a second thread, or after the run (``after``: a real-time
    run, whose loop the twin would slow down, as ``vcav run --real-time`` runs its twin);
    Ctrl-C / SIGTERM end both after their block ('interrupted')."""
    asked = []
    old = _signal.signal(_signal.SIGTERM, lambda *a: asked.append(1))
    old_int = _signal.signal(_signal.SIGINT, lambda *a: asked.append(1))
    try:
        with ThreadPoolExecutor(max_workers=1) as pool:
            fut = pool.submit(run_cryomodule, twin_of(cms), None, stop=lambda: bool(asked)) \
                if twin_of is not None and not after else None
            res = (run_cryomodule(cms, None, stop=lambda: bool(asked), progress=progress)
                   if main is None else main(cms, lambda: bool(asked)))
            ol = fut.result() if fut is not None else None
            if twin_of is not None and after and res.status != 'interrupted':
                ol = run_cryomodule(twin_of(cms), None, stop=lambda: bool(asked))
    finally:
        _signal.signal(_signal.SIGTERM, old)
        _signal.signal(_signal.SIGINT, old_int)
    if res.status == 'interrupted':
        res.reason = INTERRUPTED_REASON
    return res, ol


def outputs(cms, res, ol, out: Path, wall_s: float, cpu_s: float, figures: bool = True,
            external: tuple = (), recorded: bool = False,
            controllers: str | None = None) -> dict:
    """metrics.json, series.npz and the figures of a cryomodule run; returns the document.
    ``external``: the ``--external`` controllers of the run (named in the document);
    ``recorded``: the run wrote its bags (listed in the document: ``bag``, ``vector_sum_bag``);
    ``controllers``: how a run over ROS 2 ran them (``per_cavity`` / ``one_node``; None:
    in-process, not named).

    The metrics and the figures are the cryomodule analysis's
    (:func:`virtual_cavity.analysis.cryomodule.compute`, ``judged``, ``run_figures``), the
    series :func:`virtual_cavity.sim.cryomodule_series.save_cavities` with the vector-sum
    loop's drive and the shared disturbance as extra vector-sum arrays."""
    # local: start-up of vcav (the analysis layer loads when a run's outputs are written)
    from virtual_cavity.analysis import cryomodule as acm
    from virtual_cavity.analysis import metrics as mx  # local: as above
    from virtual_cavity.analysis.cryomodule_figures import run_figures  # local: as above
    cav = [r.series for r in res.cavities]
    scs = [r.scenario for r in res.cavities]
    settings = [acm.CavitySetting.of(sc) for sc in scs]
    cal = res.vector_sum['calibration']
    twin = (ol is not None and ol.status != 'interrupted'
            and all(len(a.series) == len(b) for a, b in zip(ol.cavities, cav)))
    m = acm.compute(cav, settings, cal, open_loop=[r.series for r in ol.cavities] if twin
                    else None)
    m['cavities'] = [mx.with_quench(x, r.quench) for x, r in zip(m['cavities'], res.cavities)]
    rts = real_time_figures(res)
    m = acm.judged(m, cav, scs, [r.status for r in res.cavities],
                   [r.reason for r in res.cavities], real_time=rts)
    vs_amp = vector_sum_amplifier_counts(cms, res)
    amp = saturation_problems(vs_amp, cms.base.run)
    if amp and m['status'] == 'completed':
        m['status'], m['reason'] = 'saturated', "the vector sum's amplifier: " + '; '.join(amp)
    dur = len(res.vector_sum['t_s']) * cms.base.plant.ts_s
    doc = {'scenario': cms.name, 'description': cms.base.description, 'engine': res.engine,
           'topology': cms.cm.topology, 'status': m['status'], 'reason': m['reason'],
           'stopped_at_s': res.stopped_at_s, 'seed': cms.base.run.seed,
           'ts_s': cms.base.plant.ts_s, 'duration_s': dur, 'wall_time_s': wall_s,
           'cpu_time_s': cpu_s, 'external': list(external), 'controllers': controllers,
           'simulated_s_per_wall_s': dur / wall_s if wall_s > 0 else None,
           'bag': _bags(out) if recorded else None,
           'vector_sum_bag': _vector_sum_bag(out) if recorded else None,
           'shared_weights': res.weights.tolist(),
           'shared_rms_hz': float(np.sqrt(np.mean(res.shared_hz ** 2))) if len(res.shared_hz)
           else None,
           'open_loop_reference': 'same cryomodule and seeds, every tuner loop open'
           if twin else 'none',
           'cavity_parameters': [{'cavity': c, 'seed': sc.run.seed, 'ql': sc.plant.electrical.ql,
                                  'detuning_offset_hz': sc.plant.electrical.detuning_offset_hz,
                                  'beam_phase_deg': sc.plant.beam.phase_deg,
                                  'piezo_clip_count': r.piezo_clip_count}
                                 for c, (sc, r) in enumerate(zip(scs, res.cavities))],
           **{k: v for k, v in m.items() if k not in ('status', 'reason')}}
    doc['vector_sum'] = {**doc['vector_sum'], **vs_amp}
    if rts is not None:
        doc['real_time'] = rts
    (out / 'metrics.json').write_text(json.dumps(doc, indent=2, default=_json) + '\n')
    save_cavities(out / 'series.npz', cav, cal, extra={
        'drive': res.vector_sum['drive'], 'shared_microphonics_hz': res.shared_hz})
    if figures and len(res.vector_sum['t_s']) > 1:
        run_figures(cav, settings, out, cal, title=f'{cms.name}: {cms.n} cavities, '
                    f'{cms.cm.topology}')
    return doc


def real_time_figures(res) -> list[dict | None] | None:
    """Each cavity's ``real_time`` figures of a real-time run (its cavity node's
    ``cavity_run.json``), None for any other run."""
    rts = [r.lockstep.get('real_time') if isinstance(getattr(r, 'lockstep', None), dict)
           else None for r in res.cavities]
    return rts if any(isinstance(x, dict) for x in rts) else None


def real_time_line(c: int, rt: dict) -> str:
    """One cavity's real-time figures in a line of the summary."""
    lat, ans, late = rt['tuner_latency'], rt['answers'], rt['lateness']
    pub = ans.get('published') or 0
    return (f"  cavity {c} real time x{rt['real_time_factor']:.4f}: {late['over_1ms']} of "
            f"{late['blocks']} blocks > 1 ms late (p99 {1e6 * late['p99_s']:.0f} us, max "
            f"{1e6 * late['max_s']:.0f} us); tuner {ans['applied']} answers applied, "
            f"{rt['missing']} of {pub} samples unanswered; latency p50 "
            f"{1e6 * lat['p50_s']:.0f} us, p99 {1e6 * lat['p99_s']:.0f} us")


def _json(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def summary(doc: dict, startup_s: float) -> str:
    """The printed summary: the module, each cavity in a line, the vector sum."""
    def g(x, fmt='{:.4g}'):
        return 'n/a' if x is None or (isinstance(x, float) and not math.isfinite(x)) \
            else fmt.format(x)
    lines = [f"scenario {doc['scenario']} ({doc['n_cavities']} cavities, {doc['topology']}), "
             f"{doc['engine']}: {doc['status']}" + (f" - {doc['reason']}" if doc['reason'] else ''),
             f"  {doc['duration_s']:g} s simulated in {doc['wall_time_s']:.2f} s "
             f"(x{g(doc['simulated_s_per_wall_s'])} real time; start-up {startup_s:.2f} s)"]
    for c in doc['cavities']:
        lines.append(f"  cavity {c['cavity']}: {c['status']}; amplitude error RMS "
                     f"{g(c.get('amplitude_error_rel_rms'))}, detuning RMS "
                     f"{g(c.get('detuning_rms_hz'))} Hz (open loop "
                     f"{g(c.get('open_loop_detuning_rms_hz'))} Hz)")
    for c, rt in enumerate(doc.get('real_time') or []):
        if isinstance(rt, dict):
            lines.append(real_time_line(c, rt))
    vs = doc['vector_sum']
    lines.append(f"  vector sum: amplitude error RMS {g(vs.get('amplitude_error_rel_rms'))}, "
                 f"phase error RMS {g(vs.get('phase_error_deg_rms'))} deg")
    if doc.get('bag'):
        lines.append(f"  recorded: a bag per cavity in {Path(doc['bag'][0]).parent}/ (cav0 .. "
                     f"cav{len(doc['bag']) - 1})" + (', the vector sum\'s in vector_sum'
                                                     if doc.get('vector_sum_bag') else ''))
    return '\n'.join(lines)

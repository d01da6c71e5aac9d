"""``vcav run``: a scenario run by the in-process or the distributed engine, recorded, its outputs
written (:mod:`virtual_cavity.cli.outputs`)."""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import signal as _signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from virtual_cavity.orchestration.availability import ros2_missing
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.config import ConfigError, load_scenario, parse_override, write_ros_params_file
from virtual_cavity.sim.series import Series
from virtual_cavity.cli.exits import EXIT_BAD_INPUT, EXIT_INTERRUPTED, INTERRUPTED_REASON
from virtual_cavity.cli.outputs import RAN, finish


def _load(args):
    """The scenario of ``vcav run`` with its ``--set``, ``--seed`` and ``--duration`` overrides,
    validated as the files are (an error names the option); a parameter that the scenario's
    choices do not use is a warning on stderr (an error with ``--strict``)."""
    overrides, labels = run_overrides(args)
    sc = load_scenario(args.scenario, overrides or None, labels=labels, warn=warn_line,
                       strict=getattr(args, 'strict', False))
    return with_sets_described(sc, set_options(overrides, labels))


def run_overrides(args) -> tuple[dict, dict]:
    """``vcav run``'s ``--set``, ``--seed`` and ``--duration`` as (overrides {key: value},
    labels {key: the option that gave it}: what an error names)."""
    overrides, labels = {}, {}
    for item in args.set:
        k, v = parse_override(item)
        overrides[k] = v
        labels[k] = f'--set {item}'
    for option, key, value in (('--seed', 'run.seed', args.seed),
                               ('--duration', 'run.duration_s', args.duration)):
        if value is not None:
            overrides[key] = value
            labels[key] = f'{option} {value:g}' if isinstance(value, float) else f'{option} {value}'
    return overrides, labels


def set_options(overrides: dict, labels: dict) -> list[str]:
    """The ``--set`` options among the overrides (what the run's description names)."""
    return [labels[k] for k in overrides if labels[k].startswith('--set')]


def with_sets_described(sc, sets: list[str]):
    """The scenario with its ``--set`` options appended to its description, which names what
    the scenario file set (``tuner at 1 kHz``) and would otherwise be wrong under, e.g.,
    ``--set tuner_node.rate_divider=10`` in every summary, figure title and recording."""
    if not sets:
        return sc
    text = f'{sc.description}; ' if sc.description else ''
    return dataclasses.replace(sc, description=f'{text}changed by {", ".join(sets)}')


def warn_line(text: str) -> None:
    """One warning line on stderr: 'vcav: warning: TEXT'."""
    print(f'vcav: warning: {text}', file=sys.stderr)


def cmd_run(args) -> int:
    t_start = time.perf_counter()

    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.model.microphonics import DisturbanceExhausted
    from virtual_cavity.storage.bag import BagError

    try:
        sc = _load(args)
        if sc.plant.microphonics.enabled and sc.plant.microphonics.source == 'bag':
            # local: start-up of vcav (the layers of a command load when it runs)
            from virtual_cavity.sim.recording import recorded_microphonics
            try:
                rec = recorded_microphonics(sc.plant.microphonics.bag_path, sc.plant.ts_s)
            except BagError as e:
                raise BagError(f'microphonics.bag_path {sc.plant.microphonics.bag_path}: '
                               f'{e}') from None
            need = int(round((sc.run.duration_s if args.duration is None else args.duration)
                             / sc.plant.ts_s))
            if len(rec) < need:
                raise DisturbanceExhausted(
                    f'microphonics.bag_path {sc.plant.microphonics.bag_path}: the recording has '
                    f'{len(rec)} samples, the run needs {need}')
    except (ConfigError, BagError, DisturbanceExhausted) as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    why = _bad_options(args)
    if why:
        print(f'vcav: error: {why}', file=sys.stderr)
        return EXIT_BAD_INPUT
    why = ros2_missing() if args.engine == 'distributed' else None
    if why:
        print(f'vcav: error: --engine distributed starts ROS 2 nodes: {why}; '
              '--engine inprocess runs without ROS 2', file=sys.stderr)
        return EXIT_BAD_INPUT
    if not (args.reply_timeout > 0 and math.isfinite(args.reply_timeout)):
        print(f'vcav: error: --reply-timeout {args.reply_timeout:g}: must be > 0 (seconds)',
              file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out or f'out/scenario{sc.name}')
    out.mkdir(parents=True, exist_ok=True)
    duration = sc.run.duration_s if args.duration is None else args.duration
    # the run's own duration goes into params.yaml and the recorded provenance
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=duration))
    external = tuple(getattr(args, 'external', ()) or ())
    if external:
        # the header, legend, metrics.json and the recorded provenance name the external node
        sc = dataclasses.replace(sc, description=external_description(sc.description, external))
    write_ros_params_file(sc, out / 'params.yaml')
    # start-up apart from the run: imports and the compiled kernels (loaded from their cache;
    # compiled on the first run after an install or a change of their sources)
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.sim.engine import compile_kernels
    compile_kernels()
    # local: imported here, in the start-up, not after the run: the metrics need scipy.signal
    # (about 0.5 s to import, 1.3 s on a loaded machine), which would delay the end of a run
    # stopped by Ctrl-C
    import virtual_cavity.analysis.metrics  # noqa: F401
    import mcap.reader  # noqa: F401  (local: the check of the bag at the end, likewise)
    startup_s = time.perf_counter() - t_start
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    metrics = None
    if args.engine == 'distributed':
        res = _run_distributed(sc, duration, out, record=not args.no_bag,
                               external=tuple(args.external),
                               real_time_factor=args.real_time_factor,
                               reply_timeout_s=args.reply_timeout, domain=args.domain,
                               bag_options=bag_options_of(args), real_time=args.real_time,
                               progress=not args.quiet, record_extra=args.record_extra,
                               epics=epics_options(args))
        if isinstance(res, int):
            return res
    # the open-loop twin runs the built-in RF controller: a run with an external RF controller
    # has no comparable open loop (its suppression factor would compare two RF controllers)
    twin = not args.no_open_loop and sc.tuner.algorithm != 'none' and 'llrf' not in external
    ol = None
    if args.engine != 'distributed':
        # the open-loop twin runs beside the run, on the other core (the compiled loop
        # releases the GIL)
        res, metrics, ol = _run_inprocess_streamed(sc, duration, out, bag=not args.no_bag,
                                                   progress=not args.quiet, twin=twin,
                                                   bag_options=bag_options_of(args))
    wall = time.perf_counter() - t0
    cpu_s = time.process_time() - cpu0
    open_loop = open_loop_spectrum = None
    done = res.status in RAN
    interrupted = False
    if twin and done and ol is None:
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.sim.engine import open_loop_variant
        ol_res, ol_metrics, _ = _run_inprocess_streamed(open_loop_variant(sc), duration, out,
                                                        bag=False, progress=not args.quiet,
                                                        main=False)
        ol = (ol_res, ol_metrics)
    if twin and done and ol is not None:
        ol_res, ol_metrics = ol
        if ol_res.status == 'interrupted':      # the run's own outputs, without the reference
            interrupted = True
        else:
            open_loop = ol_res.series
            open_loop_spectrum = ol_res.spectrum
            if metrics is not None:
                # local: start-up of vcav (the layers of a command load when it runs)
                from virtual_cavity.analysis.metrics import with_open_loop
                metrics = with_open_loop(metrics, ol_metrics)
    try:
        code = finish(sc, res, out, wall, open_loop, figures=not args.no_figures and done,
                      open_loop_spectrum=open_loop_spectrum,
                      metrics=metrics, startup_s=startup_s, external=external, cpu_s=cpu_s,
                      accept_degraded=args.accept_degraded)
    except KeyboardInterrupt:       # a second Ctrl-C while the outputs are written
        return EXIT_INTERRUPTED
    return EXIT_INTERRUPTED if interrupted else code


#: runs longer than this many samples keep only a decimated series in memory (and in
#: series.npz); metrics are streamed either way (virtual_cavity.analysis.streaming)
LONG_RUN_SAMPLES = 2_000_000


def external_description(description: str, external) -> str:
    """The scenario description with the external roles named: 'RF / tuner' descriptions get
    'external RF controller' or 'external tuner' in the place of the built-in one."""
    parts = description.split(' / ', 1)
    if len(parts) == 2:
        rf, tu = parts
        rf = 'external RF controller' if 'llrf' in external else rf
        tu = 'external tuner' if 'tuner' in external else tu
        return f'{rf} / {tu}'
    return (description + '; ' if description else '') + 'external: ' + ', '.join(external)


def _bad_options(args) -> str:
    """Why the options of ``vcav run`` do not go together ('' when they do)."""
    wrong = [r for r in args.external if r not in ('llrf', 'tuner')]
    if wrong:
        return (f'--external {wrong[0]}: a cavity\'s controller is llrf or tuner (cavN.llrf, '
                'cavN.tuner and vector_sum.llrf name those of a cryomodule)')
    if getattr(args, 'controllers', 'per_cavity') != 'per_cavity':
        return ('--controllers one_node: the controllers of a cryomodule\'s cavities in one '
                'process (vcav run cryomodule); a single cavity has one of each')
    bad_topics = [t for t in args.record_extra if not t.startswith('/') or t in T.TYPES]
    if args.record_extra and (args.engine != 'distributed' or args.no_bag or bad_topics):
        return ('--record-extra TOPIC...: records topics of other nodes into the bag '
                'of a distributed run (no --engine inprocess, no --no-bag); each an absolute name '
                'that the cavity node does not record already'
                + (f' (not: {", ".join(bad_topics)})' if bad_topics else ''))
    if args.epics is not None and args.engine != 'distributed':
        return '--epics PREFIX serves a distributed run (no --engine inprocess)'
    if args.real_time and (args.engine != 'distributed' or 'llrf' in args.external):
        return ('--real-time runs the distributed engine with the RF loop in the '
                'cavity node: no --engine inprocess, no --external llrf')
    return ''


def epics_options(args, env=None) -> dict | None:
    """The epics_node's parameters of ``vcav run --epics PREFIX`` (None without --epics): the
    prefix, the interfaces, the access file and the ports of the environment's EPICS server
    variables (their defaults without them)."""
    if args.epics is None:
        return None
    env = os.environ if env is None else env
    return {'prefix': args.epics, 'interfaces': args.epics_interfaces,
            'access_file': args.epics_access,
            'ca_port': int(env.get('EPICS_CAS_SERVER_PORT', env.get('EPICS_CA_SERVER_PORT', 5064))),
            'pva_port': int(env.get('EPICS_PVAS_SERVER_PORT', 5075)),
            'pva_udp_port': int(env.get('EPICS_PVAS_BROADCAST_PORT', 5076))}


def _run_distributed(sc, duration, out: Path, record: bool, external=(),
                     real_time_factor: float = 0.0, reply_timeout_s: float = 10.0,
                     domain: int | None = None, bag_options: dict | None = None,
                     real_time: bool = False, progress: bool = False, record_extra=(),
                     epics=None):
    """The distributed run (its time master, the cavity node, writes out/bag).  Ctrl-C / SIGTERM stop every
    node (the bag is finalised as 'interrupted'): exit code EXIT_INTERRUPTED.  A failure is
    reported (the bag is finalised as 'failed', with the reason); the partial result (status
    'failed'; no samples when the cavity node left none) is returned so that metrics.json
    says so."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.orchestration.orchestrate import (SUBDIR, DistributedRunError, Terminated, bag_problem,
                                                   collect_result, isolation, run_distributed,
                                                   signals_stop_the_run)

    domain_id, discovery_range, note = isolation(external, domain)
    try:
        with signals_stop_the_run():
            print(f'vcav: {note}', file=sys.stderr)
            if external:
                print(f"vcav: waiting for external node(s): {', '.join(external)} "
                      f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})", file=sys.stderr)
            opts = bag_options or {}
            over = {'cavity': {'bag_compression': opts.get('compression') or '',
                               'bag_analysis_topics': opts.get('analysis', True)}}
            return run_distributed(sc, duration, out, external=external, record=record,
                                   real_time_factor=real_time_factor,
                                   reply_timeout_s=reply_timeout_s, domain_id=domain_id,
                                   discovery_range=discovery_range,
                                   node_overrides=over if record else None,
                                   real_time=real_time, progress=progress,
                                   record_extra=tuple(record_extra), epics=epics)
    except (KeyboardInterrupt, Terminated):
        problem = bag_problem(out / 'bag') if record else ''
        print('vcav: interrupted; every node is stopped'
              + (f' and the recording in {out / "bag"} is finalised' if record and not problem
                 else '') + (f'; {problem}' if problem else ''), file=sys.stderr)
        # the steps done so far (the cavity node writes them when it is stopped)
        res = collect_result(sc, out / SUBDIR, {})
        if res is None:
            return EXIT_INTERRUPTED
        res.status, res.reason = 'interrupted', INTERRUPTED_REASON
        return res
    except DistributedRunError as e:
        print(f'vcav: error: the distributed run failed: {e}', file=sys.stderr)
        if record and not bag_problem(out / 'bag'):
            print(f'vcav: the recording in {out / "bag"} is finalised (status failed)',
                  file=sys.stderr)
        # metrics.json says so too (the reason without the log excerpts; no samples when the
        # cavity node left none)
        res = e.result
        if res is None:
            # local: start-up of vcav (the layers of a command load when it runs)
            from virtual_cavity.sim.result import RunResult
            res = RunResult(sc, Series.empty(0, sc.plant.ts_s), engine='distributed')
        res.status = 'failed'
        res.reason = ' '.join(
            x.strip() for x in str(e).splitlines()
            if x.strip() and not x.startswith('    ') and not x.strip().startswith('last lines'))
        return res


def _run_streamed(sc, duration, extra_sinks=(), progress: bool = False, stop=None):
    """``run_inprocess`` into the streamed metrics (and, for a long run, a decimated series) and
    ``extra_sinks``; returns ``(result, metrics)``, the result with its reason when interrupted
    and, for a long run, the decimated series and the streamed full-rate spectrum."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis.metrics import forward_w_per_v2
    from virtual_cavity.analysis.streaming import DecimatedSeries, StreamingMetrics
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.sim.verdict import WindowCounts

    n = int(round(duration / sc.plant.ts_s))
    mic = sc.plant.microphonics
    acc = StreamingMetrics(sc.plant.ts_s, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg,
                           sc.run.settle_s, mic.line_hz if mic.enabled else 0.0, expected_n=n,
                           forward_w_per_v2=forward_w_per_v2(sc.plant))
    dec = DecimatedSeries(sc.plant.ts_s) if n > LONG_RUN_SAMPLES else None
    counts = WindowCounts(sc, expected_n=n)
    sinks = [acc, counts] + ([dec] if dec is not None else []) + list(extra_sinks)
    res = run_inprocess(sc, duration, progress=progress, sinks=sinks, keep_series=dec is None,
                        stop=stop)
    if res.status == 'interrupted':
        res.reason = INTERRUPTED_REASON
    if dec is not None:
        res.series = dec.series()
        res.decimated = True
        res.spectrum = acc.spectrum()
    return res, {**acc.result(), **counts.result()}


def bag_options_of(args) -> dict:
    """The bag options of ``vcav run``: chunk compression and whether the analysis topics go in."""
    return {'compression': None if args.bag_compression == 'none' else args.bag_compression,
            'analysis': args.bag_topics == 'all'}


def _run_inprocess_streamed(sc, duration, out: Path, bag: bool, progress: bool,
                            twin: bool = False, main: bool = True, bag_options: dict | None = None):
    """In-process run streaming into out/bag and the metrics; returns (result, metrics, ol).

    ``twin``: the same scenario and seed with the tuner loop open runs at the same time in a
    second thread (metrics and series, no bag); ``ol`` is its ``(result, metrics)``, else
    None.  ``main`` False: the run is itself the twin (no bag, no progress, no message).
    Ctrl-C / SIGTERM end both runs after their current block: the result then has status
    'interrupted' and the samples computed so far, and the bag is finalised so.
    """

    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.sim.engine import open_loop_variant
    from virtual_cavity.sim.recording import BagSink

    # Ctrl-C / SIGTERM only raise a flag: the engine ends the run after its current block as
    # 'interrupted', and every sink gets every sample computed (installed before the bag is
    # created, so that a signal never leaves a bag without its end)
    asked = []

    def on_signal(signum, frame):
        asked.append(signum)
    old = _signal.signal(_signal.SIGTERM, on_signal)
    old_int = _signal.signal(_signal.SIGINT, on_signal)

    def restore():
        _signal.signal(_signal.SIGTERM, old)
        _signal.signal(_signal.SIGINT, old_int)
    bag_sink = None
    if bag:
        if (out / 'bag').exists():
            shutil.rmtree(out / 'bag')
        try:
            # local: start-up of vcav (the layers of a command load when it runs)
            from virtual_cavity.sim.recording import RUN_CHUNK_SIZE, recording_topics
            opts = bag_options or {}
            bag_sink = BagSink(out / 'bag', sc, 'inprocess', compression=opts.get('compression'),
                               topics=recording_topics(opts.get('analysis', True)),
                               chunk_size=RUN_CHUNK_SIZE, direct_io=True)
        except BaseException:
            restore()
            raise
    pool = ThreadPoolExecutor(max_workers=1) if twin else None
    ol_future = None

    def stop():
        return bool(asked)
    try:
        if pool is not None:
            ol_future = pool.submit(_run_streamed, open_loop_variant(sc), duration, stop=stop)
        res, metrics = _run_streamed(sc, duration, [bag_sink] if bag_sink else [],
                                     progress=progress and main, stop=stop)
        ol = ol_future.result() if ol_future is not None else None
    except BaseException as e:
        if ol_future is not None:
            asked.append('error')           # the twin stops after its block
        if bag_sink:
            bag_sink.close('failed', f'{type(e).__name__}: {e}')
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
        restore()
    if main:
        # the verdict (saturated, limit_cycle) before the bag is closed with it
        res.status, res.reason = _judged(sc, res, metrics, ol)
    if bag_sink:
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.sim.engine import clip_note, with_note
        bag_sink.close(res.status, with_note(res.reason, clip_note(res.piezo_clip_count)),
                       res.stopped_at_s)
    if res.status == 'interrupted' and main:
        print('vcav: interrupted' + (f'; the recording in {out / "bag"} is finalised'
                                     if bag_sink else ''), file=sys.stderr)
    return res, metrics, ol


def _judged(sc, res, metrics: dict, ol) -> tuple[str, str]:
    """The status and reason of an in-process run under the rule (virtual_cavity.sim.verdict),
    against its open-loop twin ``ol`` ((result, metrics) or None) when that ran to its end."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis.metrics import with_open_loop
    from virtual_cavity.sim.verdict import judge
    if ol is not None and ol[0].status != 'interrupted':
        metrics = with_open_loop(metrics, ol[1])
    return judge(res.status, res.reason, metrics, sc.run)

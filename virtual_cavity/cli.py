"""``vcav``: the command line of virtual_cavity.

    vcav run SCENARIO [--duration S] [--out DIR] [--engine inprocess|distributed] [--seed N]
                      [--set KEY=VALUE ...] [--no-open-loop] [--no-figures] [--no-bag] [--quiet]
    vcav report BAG [--out DIR]          metrics and figures recomputed from a recording alone
    vcav bag info BAG                    topics, types, counts, duration, run status
    vcav bag recover BAG --out DIR       rewrite a truncated recording as a valid bag
    vcav replay BAG [--into llrf|tuner] [--params FILE] [--set K=V ...] [--out DIR]
                    [--real-time-factor X]  play a recording back (into a live controller)

Exit status: 0 completed (or ended by a detected quench), 2 bad input (configuration or file), 3 unstable closed loop,
4 failed run, 130 interrupted (Ctrl-C / SIGTERM; the recording is finalised).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import signal as _signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from virtual_cavity import logconfig
# what the parser needs is loaded at start-up (light: no numba, scipy, mcap or matplotlib);
# the layers a command runs on are imported in its function ('# local: start-up')
from virtual_cavity.analysis.sweep_figures import add_parser as add_sweep_parser
from virtual_cavity.analysis.sweep_figures import cmd_sweep
from virtual_cavity.launch.replay import add_parser as add_replay_parser
from virtual_cavity.launch.replay import cmd_replay
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.config import ConfigError, load_scenario, parse_override, write_ros_params_file
from virtual_cavity.sim.series import Series
from virtual_cavity.wire.cdr import decode_vector3_stamped

EXIT_OK, EXIT_BAD_INPUT, EXIT_UNSTABLE, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130

_EPILOG = """\
scenarios (config/scenarioN.yaml, RF loop / tuner loop):
  1  PI / PI        2  ADRC / PI        3  ADRC / ADRC        4  PI / ADRC
  5  ADRC / PI + adaptive feedforward (80 Hz)
  beam, quench, realtime   (config/scenario_<name>.yaml: README, "Running scenarios")

outputs of `vcav run` in --out DIR:
  metrics.json     status and metrics (field errors, settling, detuning RMS/peak, 80 Hz line,
                   suppression against the tuner-open-loop run with the same seed)
  series.npz       every sample: t_s, probe, forward, reflected, drive (complex), detuning_hz,
                   lorentz_hz, microphonics_hz, piezo_hz, piezo_v
  params.yaml      the resolved parameters (a --params-file for the ROS 2 nodes)
  bag/             the recording: a rosbag2 bag (metadata.yaml + MCAP, ros2 profile, CDR) of
                   every topic of the contract, log time = simulated time (unless --no-bag)
  distributed/     distributed engine: the nodes' logs/, cavity_run.json, series.npz,
                   params.yaml and provenance.json given to the nodes
  filling.png, detuning_time.png, detuning_spectrum.png   (unless --no-figures)
  tuner_latency.png                                        (--real-time)

exit status: 0 completed, 2 bad input, 3 unstable closed loop, 4 failed run, 130 interrupted
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='vcav', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='virtual_cavity: a virtual CW 9-cell TESLA cavity (1.3 GHz) with LLRF and '
                    'piezo-tuner control loops.', epilog=_EPILOG)
    sub = p.add_subparsers(dest='command', metavar='COMMAND')
    r = sub.add_parser('run', help='run a scenario and write series, metrics and figures',
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_EPILOG)
    r.add_argument('scenario', help='scenario number 1-5 or path to a scenario YAML file')
    r.add_argument('--duration', type=float, default=None, metavar='S',
                   help='simulated duration in seconds (default: run.duration_s of the scenario)')
    r.add_argument('--out', default=None, metavar='DIR',
                   help='output directory (default: out/scenarioN)')
    r.add_argument('--engine', choices=('distributed', 'inprocess'), default='distributed',
                   help='distributed (default): the cavity, LLRF and tuner ROS 2 nodes as '
                        'separate processes in lockstep (about 2500 steps/s); inprocess: the same '
                        'objects in one loop, bit-identical and about 50x faster')
    r.add_argument('--external', action='append', default=[], choices=('llrf', 'tuner'),
                   metavar='ROLE', help='distributed engine: do not start this controller '
                   '(llrf or tuner) and wait for an external node that speaks the topic '
                   'contract (README); repeatable')
    r.add_argument('--domain', type=int, default=None, metavar='N',
                   help='distributed engine: ROS_DOMAIN_ID of the run (default: the environment\'s; '
                   'without one, an own domain id with localhost discovery, printed)')
    r.add_argument('--real-time', action='store_true',
                   help='distributed engine, real-time mode: the plant and the RF loop in the '
                        'cavity node at wall-clock pace, the tuner node over ROS 2 with its real '
                        'latency (README "Real-time mode"; try the scenario realtime)')
    r.add_argument('--real-time-factor', type=float, default=0.0, metavar='X',
                   help='distributed engine: pace simulated time to X times wall time '
                        '(0 = as fast as possible)')
    r.add_argument('--reply-timeout', type=float, default=10.0, metavar='S',
                   help='distributed engine: wall-clock wait for the answers of one step (and '
                        'the recorder\'s acknowledgements); a controller that is killed, hung or '
                        'gone fails the run after this long, naming it (default 10)')
    r.add_argument('--seed', type=int, default=None, help='microphonics seed (run.seed)')
    r.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a parameter, e.g. --set llrf_node.kp=1e-6 '
                        '--set electrical.ql=3e7 (repeatable; bare keys are plant/run keys)')
    r.add_argument('--no-open-loop', action='store_true',
                   help='skip the tuner-open-loop companion run (no suppression factor)')
    r.add_argument('--no-figures', action='store_true', help='do not write figures')
    r.add_argument('--no-bag', action='store_true', help='do not record DIR/bag/')
    r.add_argument('--bag-compression', choices=('none', 'zstd', 'lz4'), default='none',
                   help='chunk compression of DIR/bag/ (default none; zstd: about 3x smaller, '
                        'README "Recording")')
    r.add_argument('--bag-topics', choices=('all', 'control'), default='all',
                   help='all (default): every topic; control: leave out the analysis topics '
                        '/cavity/forward, /cavity/reflected, /cavity/detuning_parts')
    r.add_argument('--record-extra', nargs='+', default=[], metavar='TOPIC',
                   help='distributed engine: also record these topics of other nodes (e.g. a '
                        'foreign controller\'s diagnostics) into the bag, as a second storage '
                        'file (recorder_node; README, "Recording")')
    r.add_argument('--quiet', action='store_true', help='no progress display')
    rp = sub.add_parser('report', help='recompute metrics and figures from a recording alone')
    rp.add_argument('bag', help='bag directory (or .mcap file) written by vcav run')
    rp.add_argument('--out', default=None, metavar='DIR',
                    help='where to write metrics.json and figures (default: next to the bag)')
    rp.add_argument('--no-figures', action='store_true', help='do not write figures')
    rp.add_argument('--quiet', action='store_true', help='no progress display')
    b = sub.add_parser('bag', help='inspect or recover recordings')
    bsub = b.add_subparsers(dest='bag_command', metavar='BAG_COMMAND')
    bi = bsub.add_parser('info', help='topics, types, counts, duration, run status')
    bi.add_argument('bag')
    br = bsub.add_parser('recover', help='rewrite a truncated recording (killed time master) as a '
                                         'valid bag with every complete chunk')
    br.add_argument('bag')
    br.add_argument('--out', required=True, metavar='DIR', help='new bag directory')
    add_replay_parser(sub)
    add_sweep_parser(sub)
    pa = sub.add_parser('paper', help='reproduce the paper: scenarios 1-5, its figures and the '
                                      'claims P1-P7 (DIR/reproduction.md)')
    pa.add_argument('--out', default='out/paper', metavar='DIR', help='output directory')
    pa.add_argument('--engine', choices=('inprocess', 'distributed'), default='inprocess',
                    help='engine of the scenario and filling runs')
    pa.add_argument('--duration', type=float, default=1.0, metavar='S',
                    help='simulated duration of each scenario run (default 1)')
    pa.add_argument('--jobs', type=int, default=None, metavar='N',
                    help='worker processes (default: CPUs, at most 2)')
    pa.add_argument('--quiet', action='store_true',
                    help='no progress display and no line per run (warnings only)')
    ca = sub.add_parser('calibrate', help='calibrate the paper\'s open parameters and compare '
                                          'with config/plant.yaml')
    ca.add_argument('--scenario', default='1', help='scenario whose plant and PI gains are used')
    ca.add_argument('--json', default=None, metavar='FILE', help='also write the results as JSON')
    ca.add_argument('--check', action='store_true',
                    help='exit status 1 if a configured value differs from its calibration')
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # the library's diagnostics (module loggers) on stderr; --quiet: warnings only
    logconfig.configure(quiet=getattr(args, 'quiet', False))
    if args.command is None:
        _parser().print_help()
        return EXIT_BAD_INPUT
    if args.command == 'run':
        return cmd_run(args)
    if args.command == 'report':
        return cmd_report(args)
    if args.command == 'bag':
        return cmd_bag(args)
    if args.command == 'replay':
        return cmd_replay(args)
    if args.command == 'paper':
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.paper import reproduction as paper
        return paper.run(args)
    if args.command == 'calibrate':
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.analysis import calibrate
        return calibrate.run(args)
    if args.command == 'sweep':
        return cmd_sweep(args)
    return EXIT_BAD_INPUT


def _load(args):

    overrides = {}
    for item in args.set:
        k, v = parse_override(item)
        overrides[k] = v
    if args.seed is not None:
        overrides['run.seed'] = args.seed
    return load_scenario(args.scenario, overrides or None)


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
    bad_topics = [t for t in args.record_extra if not t.startswith('/') or t in T.TYPES]
    if args.record_extra and (args.engine != 'distributed' or args.no_bag or bad_topics):
        print('vcav: error: --record-extra TOPIC...: records topics of other nodes into the bag '
              'of a distributed run (no --engine inprocess, no --no-bag); each an absolute name '
              'that the cavity node does not record already'
              + (f' (not: {", ".join(bad_topics)})' if bad_topics else ''), file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.real_time and (args.engine != 'distributed' or 'llrf' in args.external):
        print('vcav: error: --real-time runs the distributed engine with the RF loop in the '
              'cavity node: no --engine inprocess, no --external llrf', file=sys.stderr)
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
                               bag_options=_bag_options(args), real_time=args.real_time,
                               progress=not args.quiet, record_extra=args.record_extra)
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
                                                   bag_options=_bag_options(args))
    wall = time.perf_counter() - t0
    cpu_s = time.process_time() - cpu0
    open_loop = open_loop_spectrum = None
    done = res.status in ('completed', 'unstable', 'quench')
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
                      metrics=metrics, startup_s=startup_s, external=external, cpu_s=cpu_s)
    except KeyboardInterrupt:       # a second Ctrl-C while the outputs are written
        return EXIT_INTERRUPTED
    return EXIT_INTERRUPTED if interrupted else code


#: runs longer than this many samples keep only a decimated series in memory (and in
#: series.npz); metrics are streamed either way (virtual_cavity.analysis.streaming)
LONG_RUN_SAMPLES = 2_000_000
#: the reason of a run stopped by Ctrl-C or SIGTERM (status 'interrupted')
INTERRUPTED_REASON = 'interrupted (Ctrl-C or SIGTERM)'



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


def _run_distributed(sc, duration, out: Path, record: bool, external=(),
                     real_time_factor: float = 0.0, reply_timeout_s: float = 10.0,
                     domain: int | None = None, bag_options: dict | None = None,
                     real_time: bool = False, progress: bool = False, record_extra=()):
    """The distributed run (its time master, the cavity node, writes out/bag).  Ctrl-C / SIGTERM stop every
    node (the bag is finalised as 'interrupted'): exit code EXIT_INTERRUPTED.  A failure is
    reported (the bag is finalised as 'failed', with the reason); the partial result (status
    'failed'; no samples when the cavity node left none) is returned so that metrics.json
    says so."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.launch.orchestrate import (SUBDIR, DistributedRunError, Terminated, bag_problem,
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
                                   record_extra=tuple(record_extra))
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
            from virtual_cavity.sim.engine import RunResult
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

    n = int(round(duration / sc.plant.ts_s))
    mic = sc.plant.microphonics
    acc = StreamingMetrics(sc.plant.ts_s, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg,
                           sc.run.settle_s, mic.line_hz if mic.enabled else 0.0, expected_n=n,
                           forward_w_per_v2=forward_w_per_v2(sc.plant))
    dec = DecimatedSeries(sc.plant.ts_s) if n > LONG_RUN_SAMPLES else None
    sinks = [acc] + ([dec] if dec is not None else []) + list(extra_sinks)
    res = run_inprocess(sc, duration, progress=progress, sinks=sinks, keep_series=dec is None,
                        stop=stop)
    if res.status == 'interrupted':
        res.reason = INTERRUPTED_REASON
    if dec is not None:
        res.series = dec.series()
        res.decimated = True
        res.spectrum = acc.spectrum()
    return res, acc.result()


def _bag_options(args) -> dict:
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
            from virtual_cavity.sim.recording import recording_topics
            opts = bag_options or {}
            bag_sink = BagSink(out / 'bag', sc, 'inprocess', compression=opts.get('compression'),
                               topics=recording_topics(opts.get('analysis', True)))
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
    if bag_sink:
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.sim.engine import clip_note, with_note
        bag_sink.close(res.status, with_note(res.reason, clip_note(res.piezo_clip_count)),
                       res.stopped_at_s)
    if res.status == 'interrupted' and main:
        print('vcav: interrupted' + (f'; the recording in {out / "bag"} is finalised'
                                     if bag_sink else ''), file=sys.stderr)
    return res, metrics, ol


def cmd_report(args) -> int:
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.sim.engine import RunResult
    from virtual_cavity.sim.recording import series_from_bag
    from virtual_cavity.storage.bag import BagError, bag_info

    try:
        info = bag_info(args.bag)
        ser = series_from_bag(args.bag, progress=not args.quiet)
    except BagError as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    prov = info['metadata'].get('run_provenance', {})
    st = info['metadata'].get('run_status', {})
    bag_path = Path(args.bag)
    out = Path(args.out) if args.out else (bag_path.parent if bag_path.is_dir() else bag_path.parent)
    out = out / 'report' if not args.out else out
    out.mkdir(parents=True, exist_ok=True)
    sc = None
    if prov.get('resolved_parameters'):
        tmp = out / 'params_from_bag.yaml'
        tmp.write_text(prov['resolved_parameters'])
        try:
            sc = load_scenario(tmp)
        except ConfigError as e:
            print(f'vcav: error: parameters recorded in {args.bag}: {e}', file=sys.stderr)
            return EXIT_BAD_INPUT
    if sc is None:
        sc = Scenario(name='unknown', description='no run_provenance record in the recording: '
                      'the default set point and metrics window')
        print(f'vcav report: {args.bag} has no run_provenance record (it went through another '
              f'tool?): the metrics use the default set point and settle window', file=sys.stderr)
    status = st.get('status')
    if status is None:
        print(f'vcav report: {args.bag} has no run_status record: the status of the run is '
              f'unknown', file=sys.stderr)
    res = RunResult(sc, ser, status or 'unknown', st.get('reason', ''),
                    engine=prov.get('engine', 'unknown'))
    rc = finish(sc, res, out, math.nan, None, figures=not args.no_figures, save_series=False,
                extra_files=('params_from_bag.yaml',) if prov.get('resolved_parameters') else ())
    # the report itself succeeded: a run of unknown status is not a failed report
    return EXIT_OK if status is None else rc


def cmd_bag(args) -> int:
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.storage.bag import BagError, format_bag_info, recover_bag

    try:
        if args.bag_command == 'info':
            print(format_bag_info(args.bag))
            return EXIT_OK
        if args.bag_command == 'recover':
            # local: start-up of vcav (the layers of a command load when it runs)
            from virtual_cavity.sim.recording import complete_steps
            rep = recover_bag(args.bag, args.out)
            print(f"recovered {rep.get('messages')} messages from {rep.get('chunks')} complete "
                  f"chunks of {args.bag} into {args.out}"
                  + (f" (dropped: {rep.get('reason')})" if rep.get('truncated') else ''))
            print(f'the recovered bag holds every message of steps 0 .. '
                  f'{complete_steps(args.out) - 1} ({complete_steps(args.out)} complete steps)')
            return EXIT_OK
    except BagError as e:
        print(f'vcav: error: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    print('vcav bag: give a command: info or recover', file=sys.stderr)
    return EXIT_BAD_INPUT


def finish(sc, res, out: Path, wall_s: float, open_loop=None, figures: bool = True,
           open_loop_spectrum=None,
           save_series: bool = True, metrics=None, startup_s: float | None = None,
           extra_files: tuple = ('params.yaml',), external: tuple = (),
           cpu_s: float | None = None) -> int:
    """Write series, metrics.json and figures of a run result; print a summary; exit code.

    ``metrics``: precomputed (streamed) metrics; else they are computed from the series.
    ``startup_s``: the start-up before the run (printed, not in metrics.json).  ``wall_s`` NaN:
    not known (a report from a recording).  ``extra_files``: the other files the command wrote
    into ``out`` (named in the list of outputs).  ``cpu_s``: the CPU time of this process
    over the run [core-s], every thread (the in-process engine's run, twin and bag writer).
    """
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis import metrics as mx

    if save_series:
        res.series.save(out / 'series.npz')
    m = metrics
    if m is None:
        m = mx.compute(res.series, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg,
                       sc.run.settle_s,
                       sc.plant.microphonics.line_hz if sc.plant.microphonics.enabled else 0.0,
                       open_loop=open_loop, forward_w_per_v2=mx.forward_w_per_v2(sc.plant))
    m = mx.with_quench(m, getattr(res, 'quench', None))
    doc = {
        'scenario': sc.name, 'description': sc.description, 'engine': res.engine,
        'status': res.status, 'reason': res.reason, 'stopped_at_s': res.stopped_at_s,
        'seed': sc.run.seed, 'ts_s': sc.plant.ts_s,
        'wall_time_s': wall_s if math.isfinite(wall_s) else None,
        'cpu_time_s': cpu_s,
        'simulated_s_per_wall_s': m['duration_s'] / wall_s if wall_s > 0 else None,
        'bag': str(out / 'bag') if (out / 'bag').is_dir() else None,
        'piezo_clip_count': res.piezo_clip_count,
        'rejected_answers': (getattr(res, 'lockstep', None) or {}).get('rejected'),
        'series_decimated': bool(getattr(res, 'decimated', False)),
        'real_time': (getattr(res, 'lockstep', None) or {}).get('real_time'),
        'external': list(external),
        'open_loop_reference': ('not comparable: the RF controller is external'
                                if 'llrf' in external else
                                'same scenario and seed, tuner loop open' if open_loop is not None
                                or 'suppression_factor' in m else 'none'),
        'metrics': m,
    }
    # the loop analysis with the measured latency, for a run whose tuner loop ran to its end
    # (not for one stopped by a fault or Ctrl-C: it would only delay the end)
    if doc['real_time'] and doc['real_time'].get('tuner_latency') and res.status in (
            'completed', 'unstable', 'quench'):
        doc['real_time'] = dict(doc['real_time'], tuner_loop=_latency_margins(sc, doc['real_time']))
    (out / 'metrics.json').write_text(json.dumps(doc, indent=2, default=_json_default) + '\n')
    if figures and len(res.series) > 1:
        # local: start-up of vcav (the layers of a command load when it runs)
        from virtual_cavity.analysis.figures import run_figures
        run_figures(res.series, sc, out, open_loop, spectrum=res.spectrum,
                    open_loop_spectrum=open_loop_spectrum)
    latency_png = figures and doc['real_time'] and doc['bag'] and _latency_figure(sc, doc, out)
    print(summary(doc, startup_s))
    names = ['metrics.json'] + (['series.npz'] if save_series else []) + list(extra_files) \
        + (['bag/'] if doc['bag'] else []) \
        + (['distributed/'] if res.engine == 'distributed' and (out / 'distributed').is_dir()
           else []) \
        + (['filling.png', 'detuning_time.png', 'detuning_spectrum.png']
           if figures and len(res.series) > 1 else []) + (['tuner_latency.png'] if latency_png else [])
    print(f'outputs in {out}/ ({", ".join(names)})')
    return {'completed': EXIT_OK, 'unstable': EXIT_UNSTABLE, 'quench': EXIT_OK,
            'interrupted': EXIT_INTERRUPTED}.get(res.status, EXIT_FAILED)


def _latency_margins(sc, rt: dict) -> dict:
    """The linearised tuner loop with the run's measured tuner latency (p50, p99) added to
    the piezo delay (analysis.loop_analysis.latency_margins), at the tuner rate of the run."""
    from virtual_cavity.threads import single_thread_blas  # local: start-up (threadpoolctl)
    from virtual_cavity.analysis.loop_analysis import latency_margins  # local: start-up (scipy)
    lat = rt['tuner_latency']
    sc_rt = dataclasses.replace(sc, tuner=dataclasses.replace(sc.tuner,
                                                              rate_divider=rt['rate_divider']))
    # small matrices: one BLAS thread (two threads on a loaded 2-core machine took 9x longer)
    with single_thread_blas():
        return latency_margins(sc_rt, {q: lat.get(f'{q}_s') for q in ('p50', 'p99')})


def _latency_figure(sc, doc, out: Path) -> bool:
    """tuner_latency.png of a recorded real-time run (the latencies of /cavity/piezo_applied)."""
    # local: start-up of vcav (the layers of a command load when it runs)
    from virtual_cavity.analysis.figures import latency_histogram
    from virtual_cavity.storage.bag import read_raw_messages
    lat = [decode_vector3_stamped(raw).z
           for _t, _ty, _ns, raw in read_raw_messages(doc['bag'], [T.PIEZO_APPLIED])]
    rate = 1.0 / (sc.plant.ts_s * doc['real_time']['rate_divider'])
    latency_histogram(lat, out / 'tuner_latency.png', rate,
                      f'scenario {sc.name} ({sc.description}), real-time mode: the tuner node '
                      f'at {rate / 1e3:g} kHz over ROS 2' if sc.description else
                      f'scenario {sc.name}, real-time mode')
    return True


def summary(doc, startup_s: float | None = None) -> str:
    m = doc['metrics']
    lines = [f"scenario {doc['scenario']} ({doc['description']}), {doc['engine']}: "
             f"{doc['status']}" + (f" - {doc['reason']}" if doc['reason'] else '')]

    def g(k, fmt='{:.4g}'):
        v = m.get(k)
        return 'n/a' if v is None or (isinstance(v, float) and not math.isfinite(v)) \
            else fmt.format(v)

    def us(x) -> str:
        return f'{1e6 * x:.0f} us' if x is not None and math.isfinite(x) else 'n/a'
    rt = doc.get('real_time')
    if rt:
        lat = rt['tuner_latency']
        lines.append(f"  real-time mode: x{rt['real_time_factor']:.4f} real time; plant lateness "
                     f"max {1e3 * rt['lateness_max_s']:.2f} ms, {rt['blocks_late_over_1ms']} "
                     f"blocks > 1 ms; tuner latency p50 {us(lat['p50_s'])}, p99 "
                     f"{us(lat['p99_s'])}, max {us(lat['max_s'])}; "
                     f"{rt['answers']['late']} late, {rt['missing']} missing answers")
        tl = rt.get('tuner_loop')
        if tl:
            def at(q):
                r = tl.get(q)
                if not r:
                    return f'{q} n/a'
                if r['stable'] is None:
                    return f"{q} ({1e6 * r['latency_s']:.0f} us) {r['note']}"
                if not r['stable']:
                    return f"{q} ({1e6 * r['latency_s']:.0f} us) unstable"
                return (f"{q} ({1e6 * r['latency_s']:.0f} us) phase margin "
                        f"{r['phase_margin_deg']:.1f} deg, gain margin {r['gain_margin_db']:.1f} dB")
            lines.append(f"  tuner loop with the measured latency added to the piezo delay "
                         f"(linearised): {'; '.join(at(q) for q in ('p50', 'p99'))}; "
                         f"unstable from a latency of {1e3 * tl['latency_limit_s']:.3g} ms")
    wall = doc['wall_time_s']
    if wall is None or not math.isfinite(wall):
        lines.append(f"  simulated {g('duration_s')} s (from the recording)")
    else:
        lines.append(f"  simulated {g('duration_s')} s in {wall:.2f} s wall "
                     f"({doc['simulated_s_per_wall_s']:.3g} x real time"
                     + (f"; start-up before it {startup_s:.2f} s" if startup_s is not None else '')
                     + ")")
    if 'forward_power_peak_w' in m:
        lines.append(f"  forward power peak {m['forward_power_peak_w'] / 1e3:.4g} kW (the whole run)")
    lines.append(f"  field after {g('settle_s')} s: amplitude error RMS {g('amplitude_error_rel_rms')} "
                 f"(rel), phase error RMS {g('phase_error_deg_rms')} deg; settling time "
                 + (f"{g('settling_time_s')} s" if g('settling_time_s') != 'n/a'
                    else 'n/a (not settled within the run)'))
    lines.append(f"  detuning: RMS {g('detuning_rms_hz')} Hz, peak {g('detuning_peak_hz')} Hz, "
                 f"line {g('line_amplitude_hz')} Hz"
                 + (f"; open loop RMS {g('open_loop_detuning_rms_hz')} Hz, suppression "
                    f"x{g('suppression_factor', '{:.3g}')}" if 'suppression_factor' in m else ''))
    return '\n'.join(lines)


def _json_default(o):
    try:
        return float(o)
    except Exception:  # noqa: BLE001
        return str(o)


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())

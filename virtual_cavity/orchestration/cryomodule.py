"""A cryomodule over ROS 2 in lockstep: the cryomodule node (the one time master) and an
``llrf_node`` and a ``tuner_node`` per cavity, each in the cavity's namespace, as separate
processes (docs/cryomodule.md "Over ROS 2").

:func:`run_cryomodule_distributed` writes the resolved cryomodule file and one parameter file per
cavity (:func:`virtual_cavity.sim.cryomodule_lockstep.write_cavity_file`), starts the
controllers (``python -m llrf_controller.node --ros-args -r __ns:=/cm1/cav<i> --params-file
cav<i>.yaml``), then the cryomodule node, waits for it to end (bounded), stops every process
it started by pid (SIGTERM, SIGKILL after ``grace_s``) and assembles the module's result from
the cavities' series (:func:`virtual_cavity.sim.cryomodule_lockstep.assemble`).  Files, under
``<out_dir>/distributed/``: ``params.yaml`` (the cryomodule), ``cav<i>.yaml``, ``cav<i>/``
(each cavity node's ``series.npz`` and ``cavity_run.json``), ``logs/``.  The vector_sum
topology: one ``llrf_node`` in ``/cm1/vector_sum`` (its file ``vector_sum.yaml``, its arrays in
``vector_sum/vector_sum.npz``) instead of one per cavity; the cavities' nodes await their tuners
only.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np

from virtual_cavity.lockstep.protocol import n_steps
from virtual_cavity.lockstep.topics import namespace_arguments
from virtual_cavity.orchestration.orchestrate import (EPICS_WAIT_S, SUBDIR, DistributedRunError,
                                                      _code, _Proc, _wait_for_file, bag_problem,
                                                      collect_result, isolation, prepare_bag,
                                                      realtime_controller_params, realtime_env,
                                                      ros_env, stop_processes,
                                                      teardown_watchdog_fired)
from virtual_cavity.sim.config import write_ros_params_file, write_sections
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_lockstep import (VECTOR_SUM_FILE, VECTOR_SUM_NS,
                                                    VECTOR_SUM_SERIES, assemble, cavity_file,
                                                    controller_label,
                                                    namespaces, vector_sum_namespace,
                                                    write_cavity_file, write_vector_sum_file)
from virtual_cavity.sim.cryomodule_recording import (VECTOR_SUM_BAG, cavity_bag,
                                                     cavity_provenance, vector_sum_provenance,
                                                     vector_sum_scenario)
from virtual_cavity.sim.cryomodule_replay import check_recordings, shared_injection

#: the python module of each process
MODULES = {'llrf': 'llrf_controller.node', 'tuner': 'tuner_controller.node',
           'cryomodule': 'virtual_cavity.ros.cryomodule_node',
           'controllers': 'virtual_cavity.ros.cryomodule_controllers',
           'epics': 'virtual_cavity.ros.epics_node'}
#: how the controllers run (``controllers=``, ``vcav run --controllers``): a process per
#: controller in its cavity's namespace, or one process serving them all
#: (``cryomodule_controllers``, docs/cryomodule.md "One node serving all")
CONTROLLER_MODES = ('per_cavity', 'one_node')
#: the epics_node's parameter file and the file it writes once its IOC is up (in the run's dir)
EPICS_FILE, EPICS_READY = 'epics_node.yaml', 'epics_node.ready'


def write_epics_file(run_dir: Path, module_ns: str, epics: Mapping, real_time: bool,
                     node_params: Mapping | None) -> Path:
    """The parameter file of the run's one epics_node (``<module_ns>/epics_node``: every
    cavity's PVs and the module's, docs/epics.md "A cryomodule"): ``epics`` (prefix,
    interfaces, ports, access file) with the run's cryomodule file, mode, live-view period and
    ready file."""
    (run_dir / EPICS_READY).unlink(missing_ok=True)
    prm = {**dict(epics), 'cryomodule_file': str(run_dir / 'params.yaml'),
           'real_time': bool(real_time),
           'monitor_every': int((node_params or {}).get('monitor_every', 100)),
           'ready_file': str(run_dir / EPICS_READY)}
    return write_sections(run_dir / EPICS_FILE, f'the epics_node of the cryomodule in {module_ns}',
                          {f'{module_ns}/epics_node': {'ros__parameters': prm}})


def _start_epics(epics: Mapping | None, run_dir: Path, module_ns: str, real_time: bool,
                 node_params: Mapping | None, python: str, penv, procs, say) -> None:
    """The epics_node of ``epics`` (nothing when None; its file :func:`write_epics_file`),
    waited for until its IOC is up (at most ``EPICS_WAIT_S``): the run's processes start after
    it, so that its start-up is not taken from the run and the PVs exist from the first step."""
    if epics is None:
        return
    params_file = write_epics_file(run_dir, module_ns, epics, real_time, node_params)
    cmd = [python, '-m', MODULES['epics'], '--ros-args', '-r', f'__ns:={module_ns}',
           '--params-file', str(params_file)]
    procs['epics'] = p = _Proc('epics_node', cmd, penv, run_dir / 'logs' / 'epics_node.log')
    if not _wait_for_file(params_file.with_name(EPICS_READY), p, EPICS_WAIT_S):
        say(f"the epics_node's IOC is not up after {EPICS_WAIT_S:g} s (or it exited): the run "
            f'starts (its log: {p.log_path})')


def plan_files(cms: CM.CryomoduleScenario, run_dir: Path, module_ns: str, *,
               reply_timeout_s: float, discovery_timeout_s: float,
               clock_every: int = 100, bag_dir: Path | None = None,
               real_time: bool = False, node_params: Mapping | None = None,
               bag_options: Mapping | None = None) -> list[str]:
    """The run's files: the resolved cryomodule ``params.yaml`` and each cavity's file with its
    cavity node's runtime parameters (``out_dir`` ``cav<i>/``; ``/clock`` from cavity 0 only;
    with ``bag_dir`` its bag ``bag_dir/cav<i>``, the cryomodule in its provenance, and in the
    vector_sum topology its drive recorded (``bag_drive``) and the vector sum's bag
    ``bag_dir/vector_sum``: :mod:`virtual_cavity.sim.cryomodule_recording`) and its
    controllers'; returns the cavities' namespaces.  ``bag_options``: ``compression`` (None,
    'zstd', 'lz4') and ``analysis`` (the analysis topics recorded) of every bag.  ``real_time``: the cavity nodes in the
    real-time mode (the RF loop theirs, only the tuner a node; the scenario file of each,
    ``cav<i>_scenario.yaml``, configures its RF loop), the tuners as in a single cavity's
    real-time run (:func:`~virtual_cavity.orchestration.orchestrate.realtime_controller_params`).
    ``node_params``: more runtime parameters of every cavity node (``rt_block_steps``,
    ``monitor_every``, ...: :class:`virtual_cavity.sim.node_params.CavityNodeParams`)."""
    cm_file = CM.write_params_file(cms, run_dir / 'params.yaml')
    nss = namespaces(cms.n, module_ns)
    ctrl = {'start_timeout_s': float(discovery_timeout_s + 30.0),
            'idle_timeout_s': float(reply_timeout_s + 10.0)}
    vs = cms.cm.topology == 'vector_sum'
    opts = bag_options or {}
    recorded = {'bag_compression': opts.get('compression') or '',
                'bag_analysis_topics': bool(opts.get('analysis', True))}
    if vs:
        (run_dir / VECTOR_SUM_NS / VECTOR_SUM_SERIES).unlink(missing_ok=True)
        master = {'reply_timeout_s': float(reply_timeout_s),
                  'discovery_timeout_s': float(discovery_timeout_s),
                  'controllers': ['llrf'], 'out_dir': str(run_dir / VECTOR_SUM_NS)}
        if bag_dir is not None and not real_time:   # (real time: the series, no bag)
            (run_dir / VECTOR_SUM_NS).mkdir(parents=True, exist_ok=True)
            master.update(recorded)
            prepare_bag(vector_sum_scenario(cms), Path(bag_dir) / VECTOR_SUM_BAG,
                        run_dir / VECTOR_SUM_NS, master, provenance=vector_sum_provenance(
                            cms, cm_file.read_text(), 'distributed'))
        write_vector_sum_file(run_dir / VECTOR_SUM_FILE, cms, vector_sum_namespace(module_ns),
                              master, ctrl)
    for i, (sc, ns) in enumerate(zip(CM.cavity_scenarios(cms), nss)):
        cav = {'controllers': ['tuner'] if vs else ['llrf', 'tuner'],
               'tuner_rate_divider': sc.tuner.rate_divider,
               'reply_timeout_s': float(reply_timeout_s),
               'discovery_timeout_s': float(discovery_timeout_s),
               'clock_every': int(clock_every) if i == 0 else 0,
               'out_dir': str(run_dir / f'cav{i}')}
        ctrl_i = dict(ctrl)
        if real_time:
            cav['controllers'] = ['tuner']
            cav['real_time'] = True
            cav['scenario_file'] = str(write_ros_params_file(
                sc, run_dir / f'cav{i}_scenario.yaml'))
        cav.update(node_params or {})
        if real_time:
            ctrl_i.update(realtime_controller_params(cav))
        for stale in ('series.npz', 'cavity_run.json'):
            (run_dir / f'cav{i}' / stale).unlink(missing_ok=True)
        if bag_dir is not None:
            (run_dir / f'cav{i}').mkdir(parents=True, exist_ok=True)
            cav.update(recorded, bag_drive=vs and not real_time)
            prepare_bag(sc, cavity_bag(bag_dir, i), run_dir / f'cav{i}', cav,
                        provenance=cavity_provenance(sc, cm_file.read_text(), i,
                                                     'distributed'))
        write_cavity_file(cavity_file(run_dir, i), sc, ns, cav, ctrl_i)
    return nss


def run_cryomodule_distributed(cms: CM.CryomoduleScenario, duration_s: float | None = None,
                               out_dir: str | Path = 'out/cryomodule', *,
                               domain_id: int | None = None, module_ns: str = '/cm1',
                               env: Mapping[str, str] | None = None,
                               reply_timeout_s: float = 10.0, discovery_timeout_s: float = 60.0,
                               run_timeout_s: float | None = None, grace_s: float = 3.0,
                               python: str = sys.executable,
                               log: Callable[[str], None] | None = None,
                               on_started: Callable[[dict], None] | None = None,
                               stop: Callable[[], bool] | None = None,
                               external: Iterable[tuple[int, str]] = (),
                               record: bool = False, real_time: bool = False,
                               node_params: Mapping | None = None,
                               bag_options: Mapping | None = None,
                               controllers: str = 'per_cavity', epics: Mapping | None = None):
    """Run ``cms`` (either topology) over ROS 2 in lockstep; returns the
    :class:`~virtual_cavity.sim.cryomodule_engine.CryomoduleResult` (``engine`` 'distributed'),
    bit-identical to :func:`virtual_cavity.sim.cryomodule_engine.run_cryomodule` of the same
    cryomodule.  ``domain_id`` None: the isolation of ``vcav run`` (an own domain, localhost
    discovery: :func:`virtual_cavity.orchestration.orchestrate.isolation`).  ``stop()`` True
    (asked every 50 ms): every process is stopped, the cavities' series so far are returned
    'interrupted'.

    ``record``: every cavity node writes its cavity's bag, ``<out_dir>/bag/cav<i>`` (a
    single-cavity recording; its provenance names the cryomodule and the cavity, from which
    ``series_from_bag`` forms the true detuning with the shared disturbance); in the vector_sum
    topology with the drive its plant used, and the vector-sum lane writes
    ``<out_dir>/bag/vector_sum`` (:mod:`virtual_cavity.sim.cryomodule_recording`).
    ``bag_options``: :func:`plan_files`'s.

    ``real_time``: every cavity in one real-time loop of the cryomodule node, its RF loop (or
    the one vector-sum loop) inside, its tuner node over ROS 2 (docs/cryomodule.md "In real
    time"); with ``record`` each cavity's bag is a single cavity's real-time recording.
    ``node_params``: more runtime parameters of every cavity node (:func:`plan_files`).

    ``external``: (cavity, role) pairs ('llrf' / 'tuner') not started here, left to a node of
    your own in that cavity's namespace (one swapped at a time, or several): start it with
    :func:`virtual_cavity.lockstep.topics.namespace_arguments` and ``cav<i>.yaml``; the
    cavity's node waits for it up to ``discovery_timeout_s``.

    The vector_sum topology: one ``llrf_node`` in ``<module_ns>/vector_sum`` (``external``
    (-1, 'llrf') leaves it to yours), fed the vector sum; the cavities' tuners as above.

    ``controllers``: 'per_cavity' (a process per controller, as above) or 'one_node': one
    process, ``cryomodule_controllers``, serving every controller but the ``external`` ones on
    the same topics and services, with the same parameters and answers (docs/cryomodule.md "One
    node serving all").  ``epics``: its parameters (``prefix``, ports, ...) of one epics_node,
    started first, serving every cavity and the module (docs/epics.md "A cryomodule").

    Raises
    ------
    ValueError
        ``real_time`` with an external llrf; ``controllers`` not one of
        :data:`CONTROLLER_MODES`.
    BagError, DisturbanceExhausted
        A replayed recording unreadable, of another sample time or shorter than the run
        (:func:`virtual_cavity.sim.cryomodule_replay.check_recordings`: before anything starts).
    DistributedRunError
        A process died or the run did not end; the message names it and shows its log's end.
    """
    _refuse(cms, record, real_time, external, controllers)
    say = log or (lambda s: None)
    if duration_s is not None:
        cms = CM.CryomoduleScenario(dataclasses.replace(
            cms.base, run=dataclasses.replace(cms.base.run, duration_s=float(duration_s))),
            cms.cm)
    check_recordings(cms, n_steps(cms.base.run.duration_s, cms.base.plant.ts_s))
    run_dir = Path(out_dir) / SUBDIR
    logs = run_dir / 'logs'
    logs.mkdir(parents=True, exist_ok=True)
    nss = plan_files(cms, run_dir, module_ns, reply_timeout_s=reply_timeout_s,
                     discovery_timeout_s=discovery_timeout_s,
                     bag_dir=Path(out_dir) / 'bag' if record else None, real_time=real_time,
                     node_params=node_params, bag_options=bag_options)
    dom, rng, note = isolation((), domain_id)
    penv = ros_env(dom, rng, None, env)
    n = n_steps(cms.base.run.duration_s, cms.base.plant.ts_s)
    if real_time:
        realtime_env(penv)
    if run_timeout_s is None:
        run_timeout_s = discovery_timeout_s + 60.0 + (
            2 * n * cms.base.plant.ts_s if real_time else n * cms.n * 2e-3)
    say(note)
    procs: dict[str, _Proc] = {}
    try:
        _start_epics(epics, run_dir, module_ns, real_time, node_params, python, penv, procs, say)
        _start_processes(cms, controllers, real_time, external,
                         (run_dir, logs, nss, module_ns, python, penv, procs))
        if on_started is not None:
            on_started({name: p.pid for name, p in procs.items()})
        say(_started(procs, nss, controllers, external))
        rc, failure = _wait(procs, time.monotonic() + run_timeout_s, run_timeout_s, stop)
        died = _died(procs)
    finally:
        codes = stop_processes(procs, grace_s)
    interrupted = rc is None and failure == INTERRUPTED
    failure = '' if interrupted else failure
    cavities = []
    for i, sc in enumerate(CM.cavity_scenarios(cms)):
        r = collect_result(sc, run_dir / f'cav{i}', {})
        if r is None:
            failure = failure or f'cavity {i} ({nss[i]}) wrote no series in {run_dir}/cav{i}'
            break
        cavities.append(r)
    failure = failure or (_bag_problems(cms, Path(out_dir) / 'bag', real_time) if record else '')
    if rc == 1 and not failure and _only_teardown_hung(procs['cryomodule'], cavities, say):
        rc = 0
    if failure or (rc != 0 and not interrupted):
        master = procs['cryomodule']
        raise DistributedRunError(died + (failure or f'cryomodule_node exited with code '
                                          f'{_code(rc)}: ' + '; '.join(_errors(master))
                                          + '\n  last lines of '
                                          f'{master.log_path}:\n{master.tail()}'))
    say('stopped ' + ', '.join(f'{p.name} (exit {_code(codes[k])})' for k, p in procs.items()))
    if interrupted:
        for r in cavities:
            r.status, r.reason = 'interrupted', 'stopped by the caller'
    # (each cavity's result keeps its node's summary: ``res.cavities[i].lockstep``)
    return assemble(cms, cavities, shared_injection(cms, len(cavities[0].series)),
                    vs_arrays=_vector_sum_arrays(cms, run_dir))


def _only_teardown_hung(master: _Proc, cavities, say) -> bool:
    """Whether the cryomodule node's exit code 1 is its teardown watchdog's after every
    cavity's run was over (none failed, each series written; said as a warning): the DDS
    teardown livelocked, the run did not fail."""
    if any(r.status == 'failed' for r in cavities) or not teardown_watchdog_fired(master.tail(40)):
        return False
    say(f'warning: cryomodule_node (pid {master.pid}) ended with code 1 after the run: its '
        "teardown's watchdog (Fast DDS destroying the participant; its log)")
    return True


def _refuse(cms: CM.CryomoduleScenario, record: bool, real_time: bool, external,
            controllers: str) -> None:
    """ValueError for what :func:`run_cryomodule_distributed` does not run (see there)."""
    if real_time and any(role == 'llrf' for _c, role in external):
        raise ValueError('real_time: the RF loops run in the cryomodule node (no external '
                         'llrf)')
    if controllers not in CONTROLLER_MODES:
        raise ValueError(f'controllers {controllers!r}: one of {", ".join(CONTROLLER_MODES)}')


def _bag_problems(cms: CM.CryomoduleScenario, bag_dir: Path, real_time: bool = False) -> str:
    """What is wrong with the run's bags ('' when each is finalised and readable; a real-time
    run has no vector-sum bag)."""
    bags = [(f'cavity {i}', cavity_bag(bag_dir, i)) for i in range(cms.n)]
    if cms.cm.topology == 'vector_sum' and not real_time:
        bags.append(('the vector sum', bag_dir / VECTOR_SUM_BAG))
    return '; '.join(f'{who}: {b}' for who, d in bags if (b := bag_problem(d)))


def _vector_sum_arrays(cms: CM.CryomoduleScenario, run_dir: Path) -> dict | None:
    """The vector-sum lane's arrays (None in the per_cavity topology); DistributedRunError
    when the lane wrote none."""
    if cms.cm.topology != 'vector_sum':
        return None
    f = run_dir / VECTOR_SUM_NS / VECTOR_SUM_SERIES
    if not f.is_file():
        raise DistributedRunError(f'the vector-sum lane wrote no {f}')
    with np.load(f) as z:
        return {key: z[key] for key in z.files}


def _start(run_dir, logs, nss, module_ns, python, penv, procs, external,
           vector_sum: bool = False) -> None:
    """The controllers of every cavity in its namespace (but the ``external`` (cavity, role)
    pairs; ``vector_sum``: one llrf_node in the vector-sum namespace, cavity -1, none per
    cavity), then the cryomodule node."""
    if vector_sum and (-1, 'llrf') not in external:
        name = 'vector_sum_llrf_node'
        cmd = [python, '-m', MODULES['llrf'], '--ros-args',
               *namespace_arguments(vector_sum_namespace(module_ns)),
               '--params-file', str(run_dir / VECTOR_SUM_FILE)]
        procs[name] = _Proc(name, cmd, penv, logs / f'{name}.log')
    for i, ns in enumerate(nss):
        f = cavity_file(run_dir, i)
        for role in ('llrf', 'tuner'):
            if (i, role) in external or (vector_sum and role == 'llrf'):
                continue
            name = f'cav{i}_{role}_node'
            cmd = [python, '-m', MODULES[role], '--ros-args', *namespace_arguments(ns),
                   '--params-file', str(f)]
            procs[name] = _Proc(name, cmd, penv, logs / f'{name}.log')
    cmd = [python, '-m', MODULES['cryomodule'], '--ros-args', '-r', f'__ns:={module_ns}',
           '-p', f'cryomodule_file:={run_dir / "params.yaml"}',
           '-p', f'cavity_files_dir:={run_dir}']
    procs['cryomodule'] = _Proc('cryomodule_node', cmd, penv, logs / 'cryomodule_node.log')


def _start_processes(cms, controllers: str, real_time: bool, external, where) -> None:
    """Every process of the run (``where``: :func:`_start`'s first seven arguments): the
    controllers a process each, or (``controllers`` 'one_node') in one, then the cryomodule
    node; the RF loops of a real-time run are the cryomodule node's."""
    run_dir, logs, nss, module_ns, python, penv, procs = where
    if controllers == 'one_node':        # (real time: the vector-sum LLRF is the loop's)
        inside = {(-1, 'llrf')} if real_time and cms.cm.topology == 'vector_sum' else set()
        _start_one_node(run_dir, logs, module_ns, python, penv, procs, set(external) | inside)
        return
    inside = {(i, 'llrf') for i in range(-1, cms.n)} if real_time else set()
    _start(*where, set(external) | inside, cms.cm.topology == 'vector_sum')


def _started(procs, nss, controllers: str, external) -> str:
    """The log line of the started processes."""
    return (f'started {len(procs)} processes: cryomodule_node and the controllers of '
            f'{nss[0]} .. {nss[-1]}' + (' (one process)' if controllers == 'one_node' else '')
            + (' and the epics_node' if 'epics' in procs else '')
            + (f'; waiting for {len(set(external))} of your own' if external else ''))


def _start_one_node(run_dir, logs, module_ns, python, penv, procs, external) -> None:
    """The one process serving every controller (but the ``external`` (cavity, role) pairs),
    ``cryomodule_controllers`` in the module's namespace, then the cryomodule node."""
    labels = [controller_label(i, role) for i, role in sorted(set(external))] or ['none']
    cmd = [python, '-m', MODULES['controllers'], '--ros-args', '-r', f'__ns:={module_ns}',
           '-p', f'cryomodule_file:={run_dir / "params.yaml"}',
           '-p', f'cavity_files_dir:={run_dir}',
           '-p', 'external:=[' + ', '.join(f"'{x}'" for x in labels) + ']']
    procs['controllers'] = _Proc('cryomodule_controllers', cmd, penv,
                                 logs / 'cryomodule_controllers.log')
    _start(run_dir, logs, [], module_ns, python, penv, procs, set(), False)

#: what :func:`_wait` returns when the caller asked to stop
INTERRUPTED = 'interrupted'


def _wait(procs: Mapping[str, _Proc], deadline: float, run_timeout_s: float, stop=None):
    """Wait for the cryomodule node to exit: (its exit code, '') or (None, why)
    (:data:`INTERRUPTED` when ``stop()`` said so)."""
    master = procs['cryomodule']
    while True:
        if stop is not None and stop():
            master.terminate()        # it ends every cavity's run and writes their series
            try:
                master.popen.wait(10.0)
            except Exception:  # noqa: BLE001 - stopped with the others below
                pass
            return None, INTERRUPTED
        rc = master.poll()
        if rc is not None:
            t_end = time.monotonic() + 3.0      # the controllers exit on 'finished'
            while time.monotonic() < t_end and any(p.poll() is None for p in procs.values()):
                time.sleep(0.02)
            return rc, ''
        if time.monotonic() > deadline:
            return None, (f'the run did not finish within {run_timeout_s:.0f} s '
                          f'(run_timeout_s); cryomodule_node is stopped.\n'
                          f'  last lines of {master.log_path}:\n{master.tail()}')
        time.sleep(0.05)


def _died(procs: Mapping[str, _Proc]) -> str:
    """'<name> had exited with code ... during the run; ' for each controller process that
    had ended with an error before it was stopped (a killed tuner_node, the one
    cryomodule_controllers): the cavity node names only the answer it missed."""
    return ''.join(f'{p.name} had exited with code {_code(p.poll())} during the run; '
                   for k, p in procs.items() if k != 'cryomodule' and p.poll() not in (None, 0))


def _errors(p: _Proc) -> list[str]:
    """The 'error: ...' lines of a process's log (each failed cavity's reason), or its last."""
    try:
        lines = p.log_path.read_text(errors='replace').splitlines()
    except OSError:
        return ['(no log)']
    errs = [x[len('error:'):].strip() for x in lines if x.startswith('error:')]
    return errs or lines[-1:]

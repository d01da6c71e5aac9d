"""Distributed engine: the three nodes as separate processes, in lockstep over ROS 2 (DDS).

:func:`run_distributed` writes the resolved scenario as a ROS 2 parameter file, starts
``cavity_node``, ``llrf_node`` and ``tuner_node`` (each ``python -m <module> --ros-args
--params-file FILE -p ...``, in its own session, output to a log file), lets the cavity node
wait for discovery and run the lockstep, and collects the series the cavity node writes at the
end.  Every process it started is stopped by pid (SIGTERM, then SIGKILL after a grace period),
also on errors and on KeyboardInterrupt (a stopped process gets SIGCONT after SIGTERM).  A
controller that does not answer (killed, hung, or gone with its host) stops the run with a
:class:`DistributedRunError` whose message names the node and its topic: the cavity node
notices within ``reply_timeout_s``, ends the run as 'failed' after the recorder has every
completed step, and reports the end on ``/cavity/status``; when a process of the run dies, the
orchestrator waits for that (at most ``reply_timeout_s`` + 2 ``grace_s`` + 5 s) and names the
process and its exit code too.  A recording that is not finalised (the recorder was killed)
fails the run with the ``vcav bag recover`` command that repairs it.

Files (under ``<out_dir>/distributed/``): ``params.yaml`` (the resolved parameter file, usable
by hand), ``series.npz`` and ``cavity_run.json`` (written by the cavity node), ``logs/<node>.log``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterable, Mapping, Sequence

from virtual_cavity.orchestration.clock_watch import ClockProgress
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import n_steps
from virtual_cavity.sim.config import ros_value, write_ros_params_file
from virtual_cavity.sim.result import RunResult
from virtual_cavity.sim.recording import prepare_recording
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.series import Series
from virtual_cavity.storage.bag import BagError, bag_info
from virtual_cavity.storage.merge import add_storage_file
from virtual_cavity.threads import RT_PRIORITY

#: node of each role: (name, python module)
NODES = {
    'cavity': ('cavity_node', 'virtual_cavity.ros.cavity_node'),
    'llrf': ('llrf_node', 'llrf_controller.node'),
    'tuner': ('tuner_node', 'tuner_controller.node'),
    'recorder': ('recorder_node', 'virtual_cavity.ros.recorder_node'),
    'epics': ('epics_node', 'virtual_cavity.ros.epics_node'),
}
CONTROLLER_ROLES = ('llrf', 'tuner')
SUBDIR = 'distributed'


class DistributedRunError(RuntimeError):
    """The distributed run failed; ``result`` holds what was collected (may be None)."""

    def __init__(self, message: str, result: DistributedRunResult | None = None):
        super().__init__(message)
        self.result = result


@dataclass
class DistributedRunResult(RunResult):
    """A :class:`~virtual_cavity.sim.engine.RunResult` plus what the lockstep reported."""

    #: the cavity node's summary (cavity_run.json): steps, wall_s, steps_per_s, rejected
    #: answers by role and kind, pacing overruns, ...
    lockstep: dict[str, object] = field(default_factory=dict)
    #: files of the run: params, series, run json, logs
    files: dict[str, str] = field(default_factory=dict)


class _Proc:
    def __init__(self, name: str, cmd: list[str], env: Mapping[str, str], log_path: Path):
        self.name = name
        self.cmd = cmd
        self.log_path = log_path
        self._log = open(log_path, 'wb')
        self.popen = subprocess.Popen(cmd, env=dict(env), stdout=self._log,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True)
        self.pid = self.popen.pid
        self.stopped_by_us = False

    def poll(self) -> int | None:
        return self.popen.poll()

    def terminate(self) -> None:
        """SIGTERM (and SIGCONT: a stopped, SIGSTOP'ed process handles SIGTERM only once it
        runs again), if it still runs."""
        if self.popen.poll() is None:
            self.stopped_by_us = True
            try:
                self.popen.send_signal(signal.SIGTERM)
                self.popen.send_signal(signal.SIGCONT)
            except ProcessLookupError:      # it has just exited
                pass

    def stop(self, grace_s: float, deadline: float | None = None) -> int | None:
        """SIGTERM, wait until ``grace_s`` from now (or the monotonic ``deadline``), SIGKILL;
        returns the exit code."""
        self.terminate()
        if deadline is None:
            deadline = time.monotonic() + grace_s
        try:
            self.popen.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.popen.kill()
            try:
                self.popen.wait(5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - unkillable
                pass
        self._log.close()
        return self.popen.returncode

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log_path.read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join('    ' + x for x in lines[-n:])


class Terminated(Exception):
    """SIGINT or SIGTERM arrived while :func:`signals_stop_the_run` was in effect."""


@contextlib.contextmanager
def signals_stop_the_run():
    """While in effect, the first SIGINT / SIGTERM raises :class:`Terminated` and further ones
    are ignored, so that they cannot cut the cleanup (stopping every node by pid, the recorder
    last) short.  The previous handlers are back afterwards.  Main thread only."""
    def on_signal(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise Terminated()
    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def node_command(role: str, params_file: str | Path, overrides: Mapping[str, object] = (),
                 python: str = sys.executable, extra_ros_args: Sequence[str] = (),
                 module: str | None = None) -> list[str]:
    """The command line that starts the node of ``role`` ('cavity', 'llrf', 'tuner'):
    ``python -m <module>`` (default the role's, ``NODES``)."""
    name, default = NODES[role]
    module = module or default
    cmd = [python, '-m', module, '--ros-args', '--params-file', str(params_file)]
    # 'node:name:=value': a node-specific override beats the file's node section (a bare
    # '-p name:=value' is a '/**' rule, which a value in the node's own section overrides)
    for k, v in dict(overrides).items():
        cmd += ['-p', f'{name}:{k}:={ros_value(v)}']
    return cmd + list(extra_ros_args)


def isolation(external=(), domain: int | None = None, env=None, pid: int | None = None):
    """``(domain_id, discovery_range, note)`` of a distributed run or a replay (``vcav run``,
    ``vcav replay``): ``domain`` (--domain) or the environment's ROS_DOMAIN_ID when given, and
    also when a node of your own takes part (``external``: it is found on your shell's
    domain); otherwise an own domain id, 100 + the process id modulo 100, with localhost
    discovery unless ROS_AUTOMATIC_DISCOVERY_RANGE is set, so that a run does not meet other
    ROS 2 users on the network.  ``note`` is what to print."""
    env = os.environ if env is None else env
    if domain is not None:
        return int(domain), None, f'ROS_DOMAIN_ID={int(domain)} (--domain)'
    if 'ROS_DOMAIN_ID' in env or external:
        return None, None, f"ROS_DOMAIN_ID={env.get('ROS_DOMAIN_ID', '0')} (the environment's)"
    own = 100 + (os.getpid() if pid is None else pid) % 100
    rng = None if 'ROS_AUTOMATIC_DISCOVERY_RANGE' in env else 'LOCALHOST'
    return own, rng, (f'isolated run: ROS_DOMAIN_ID={own}, '
                      + ('localhost discovery' if rng else
                         f"discovery {env['ROS_AUTOMATIC_DISCOVERY_RANGE']} (the environment's)")
                      + ' (set ROS_DOMAIN_ID or --domain to choose)')


#: the DDS transports of a real-time run's nodes (Fast DDS's environment variable and value)
RT_TRANSPORTS_ENV, RT_TRANSPORTS = 'FASTDDS_BUILTIN_TRANSPORTS', 'UDPv4'


def ros_env(domain_id: int | None = None, discovery_range: str | None = None,
            static_peers: Iterable[str] | None = None,
            base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment of the node processes: ``base`` (default os.environ) plus the DDS settings."""
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        if not 0 <= int(domain_id) <= 232:
            raise ValueError(f'domain_id {domain_id}: must be 0..232')
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
    if discovery_range is not None:
        if discovery_range not in ('OFF', 'LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT'):
            raise ValueError(f'discovery_range {discovery_range!r}: must be OFF, LOCALHOST, '
                             'SUBNET or SYSTEM_DEFAULT')
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery_range
    if static_peers is not None:
        env['ROS_STATIC_PEERS'] = ';'.join(static_peers)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def run_distributed(scenario: Scenario, duration_s: float | None = None,
                    out_dir: str | Path | None = None, external: Iterable[str] = (),
                    domain_id: int | None = None, *,
                    discovery_range: str | None = None,
                    static_peers: Iterable[str] | None = None,
                    env: Mapping[str, str] | None = None,
                    reply_timeout_s: float = 10.0,
                    discovery_timeout_s: float = 30.0,
                    external_wait_s: float = 120.0,
                    real_time_factor: float = 0.0,
                    clock_every: int = 100,
                    run_timeout_s: float | None = None,
                    grace_s: float = 3.0,
                    node_overrides: Mapping[str, Mapping[str, object]] | None = None,
                    node_prefix: Mapping[str, Sequence[str]] | None = None,
                    node_modules: Mapping[str, str] | None = None,
                    python: str = sys.executable,
                    log: Callable[[str], None] | None = None,
                    on_started: Callable[[dict[str, int]], None] | None = None,
                    record: bool = False,
                    real_time: bool = False,
                    progress: bool = False,
                    record_extra: Sequence[str] = (),
                    epics: Mapping[str, object] | None = None,
                    ) -> DistributedRunResult:
    """Run ``scenario`` with the cavity, LLRF and tuner nodes as separate processes.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (``config.load_scenario``); its ``run.seed`` seeds the plant.
    duration_s : float, optional
        Simulated duration [s] (default ``scenario.run.duration_s``).
    out_dir : path, optional
        Directory of the run; the distributed files go to ``<out_dir>/distributed/``
        (default: a new temporary directory).
    external : iterable of 'llrf' / 'tuner'
        Roles NOT started here: the cavity node waits (``external_wait_s``) for another node
        that speaks the topic contract (e.g. ``examples/external_llrf_controller.py``).
    domain_id : int, optional
        ROS_DOMAIN_ID of every node (default: the caller's environment).
    discovery_range, static_peers
        ROS_AUTOMATIC_DISCOVERY_RANGE ('LOCALHOST', 'SUBNET', ...) and ROS_STATIC_PEERS of the
        nodes (default: the caller's environment).
    env : mapping, optional
        Base environment of the nodes (default ``os.environ``).
    reply_timeout_s, discovery_timeout_s, real_time_factor, clock_every
        The cavity node's parameters of the same names (see ``virtual_cavity.ros.cavity_node``).
    run_timeout_s : float, optional
        Wall-clock bound of the whole run (default: generous, from the number of steps).
    grace_s : float
        Time between SIGTERM and SIGKILL when stopping a process.
    node_overrides : {role: {parameter: value}}, optional
        Extra ``-p name:=value`` per node ('cavity', 'llrf', 'tuner').
    node_prefix : {role: [argv...]}, optional
        A command prefix per node, e.g. ``{'llrf': ['ip', 'netns', 'exec', 'ns1']}``.
    node_modules : {role: module}, optional
        Another python module for a role's node (``python -m <module>``), e.g. the
        benchmark's cavity node with its round-trip baselines (``benchmarks/pingpong_node.py``).
    python : str
        Interpreter of the nodes (default: this one).
    log : callable, optional
        Receives progress lines (default: silent).
    on_started : callable, optional
        Called with ``{node name: pid}`` once every process is started (tests, monitoring).
    real_time : bool
        The real-time mode (``virtual_cavity.ros.realtime_loop``): the cavity node runs the
        plant and the RF controller at wall-clock pace; only the tuner node is started (or
        awaited, ``external=('tuner',)``) and answers over ROS 2 with its real latency.
    progress : bool
        Show the run's progress, followed on ``/clock`` (``virtual_cavity.orchestration.clock_watch``):
        a bar on a terminal, a line every few seconds in a log (stderr).
    epics : mapping, optional
        Also start an ``epics_node`` (the run as EPICS PVs, docs/epics.md) with these of its
        parameters (``prefix``, ``interfaces``, ``ca_port``, ``pva_port``, ``pva_udp_port``,
        ``access_file``; the run's parameter file, mode and live-view period are given by
        the run); it starts first and is stopped with the run.
    record : bool
        Also start a ``recorder_node`` that records every topic into ``<out_dir>/bag``
        (rosbag2, see ``virtual_cavity.ros.recorder_node``); the cavity node waits for its
        acknowledgements (``recorder: true``), so the bag has every message of the run.  It
        is finalised when the run ends, fails (status 'failed' and why) or is interrupted.

    Returns
    -------
    DistributedRunResult
        ``engine='distributed'``, the series recorded by the cavity node (bit-identical to
        ``engine.run_inprocess`` for the same scenario), ``status`` 'completed' or 'unstable',
        and ``lockstep`` (the cavity node's summary).

    Raises
    ------
    DistributedRunError
        A node died, did not answer, or could not be discovered; the message names it (and
        shows the end of its log); ``.result`` holds the partial result when there is one.
    """
    say = log or (lambda s: None)
    plan = _plan_distributed(scenario, duration_s, out_dir, tuple(external), domain_id,
                             discovery_range, static_peers, env, reply_timeout_s,
                             discovery_timeout_s, external_wait_s, real_time_factor, clock_every,
                             run_timeout_s, node_overrides, record, real_time, record_extra,
                             epics)
    sc, files = plan.sc, plan.files
    procs: dict[str, _Proc] = {}
    failure = ''
    watch = None
    t_start = time.monotonic()
    try:
        _start_nodes(plan, procs, python, node_prefix, node_modules, say)
        if on_started is not None:
            on_started({NODES[r][0]: p.pid for r, p in procs.items()})
        if progress:
            watch = ClockProgress(plan.n, sc.plant.ts_s, f'scenario {sc.name}', plan.penv,
                                  python=python, log_path=plan.logs / 'progress.log',
                                  enabled=clock_every > 0)
        rc, dead, failure = _watch_time_master(procs, t_start + plan.run_timeout_s,
                                               plan.run_timeout_s, reply_timeout_s, grace_s, say)
        failure = failure or _failure_of(procs, rc, dead, grace_s)
    finally:
        if watch is not None:
            watch.close(_steps_done(plan.run_dir / 'cavity_run.json'))
        if failure and plan.abort_file is not None:  # why the run stops, for the bag's run_status
            plan.abort_file.write_text(failure)
        # every node at once (so that stopping takes the slowest node's time, not the sum:
        # Ctrl-C ends a run within about a second), the recorder last: it takes what the
        # others published before they stopped
        codes = stop_processes(procs, grace_s)
    say('stopped ' + ', '.join(f'{NODES[r][0]} (pid {procs[r].pid}, exit {_code(c)})'
                               for r, c in codes.items()))
    files['logs'] = str(plan.logs)
    result = collect_result(sc, plan.run_dir, files)
    if record:
        failure = _check_recording(plan.base, result, files, failure, codes, procs, record_extra,
                                   say)
    return _final_result(result, failure, plan.run_dir, codes, procs, say)


@dataclass
class _DistributedPlan:
    """What a distributed run starts, decided before any process does
    (:func:`_plan_distributed`).

    Attributes
    ----------
    external, roles : tuple of str
        The controller roles awaited from outside, and every controller role of the run.
    sc : Scenario
        The scenario with the run's duration.
    base, run_dir, logs : Path
        The output directory, the distributed files and the logs.
    params_file : Path
        The ROS 2 parameter file of the nodes.
    penv : dict
        The environment of the nodes.
    n : int
        Steps of the run.
    run_timeout_s : float
        Wall-clock bound of the run [s].
    overrides : dict
        Extra parameters by role.
    cavity_p, ctrl_p : dict
        The parameters of the cavity node and of the controller nodes.
    recorder_p : dict or None
        The extra-topics recorder's parameters (None: none is started).
    epics_p : dict or None
        The epics_node's parameters (None: none is started).
    ready : Path or None
        The file the extra-topics recorder writes once subscribed.
    abort_file : Path or None
        Where the orchestrator writes why it stops the run (the bag's run status).
    files : dict
        The files of the result by name (filled in as they are made).
    """

    external: tuple
    roles: tuple
    sc: Scenario
    base: Path
    run_dir: Path
    logs: Path
    params_file: Path
    penv: dict
    n: int
    run_timeout_s: float
    overrides: dict
    cavity_p: dict
    ctrl_p: dict
    recorder_p: dict | None
    epics_p: dict | None
    ready: Path | None
    abort_file: Path | None
    files: dict


def realtime_env(penv: dict) -> dict:
    """The environment of a real-time run's nodes: Fast DDS over UDPv4 unless set otherwise
    (its shared-memory transport made the loop's publications wait 1.4-5.4 ms, in steps of
    1 ms: a lock of the segment's port held by a descheduled peer, about every 100 ms at load
    8; over UDP on the loopback they did not).  ``penv`` changed and returned."""
    penv.setdefault(RT_TRANSPORTS_ENV, RT_TRANSPORTS)
    return penv


def realtime_controller_params(cavity_p: dict) -> dict:
    """The tuner node's parameters in a real-time run (``cavity_p``: the cavity node's):
    the newest sample only (no backlog, no old answers), under SCHED_FIFO one below the cavity
    node's loop (on a loaded machine an ordinary process beside it would delay its answers by
    its time slices)."""
    return {'latest_only': True,
            'rt_priority': max(0, int(cavity_p.get('rt_priority', RT_PRIORITY)) - 1)}


def _plan_distributed(scenario, duration_s, out_dir, external, domain_id, discovery_range,
                      static_peers, env, reply_timeout_s, discovery_timeout_s, external_wait_s,
                      real_time_factor, clock_every, run_timeout_s, node_overrides, record,
                      real_time, record_extra, epics=None) -> _DistributedPlan:
    """Check the roles (ValueError), make the run's directory and parameter file, the bag
    (``record``) and the parameters of every node (the arguments are
    :func:`run_distributed`'s)."""
    for r in external:
        if r not in CONTROLLER_ROLES:
            raise ValueError(f'external role {r!r}: must be one of {", ".join(CONTROLLER_ROLES)}')
    if real_time and 'llrf' in external:
        raise ValueError('real_time: the RF loop runs in the cavity node; no external llrf')
    roles = tuple(r for r in CONTROLLER_ROLES if not (real_time and r == 'llrf'))
    duration = scenario.run.duration_s if duration_s is None else float(duration_s)
    sc = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run,
                                                               duration_s=duration))
    base = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix='vcav-'))
    run_dir = base / SUBDIR
    logs = run_dir / 'logs'
    logs.mkdir(parents=True, exist_ok=True)
    for stale in ('series.npz', 'cavity_run.json'):
        (run_dir / stale).unlink(missing_ok=True)
    params_file = write_ros_params_file(sc, run_dir / 'params.yaml')
    penv = ros_env(domain_id, discovery_range, static_peers, env)
    if real_time:
        realtime_env(penv)
    n = n_steps(duration, sc.plant.ts_s)
    disc = max(discovery_timeout_s, external_wait_s) if external else discovery_timeout_s
    if run_timeout_s is None:
        per_step = 2e-3 if real_time_factor <= 0 else max(2e-3, 2 * sc.plant.ts_s / real_time_factor)
        if real_time:
            per_step = 2 * sc.plant.ts_s
        run_timeout_s = disc + 60.0 + n * per_step
    overrides = {r: dict((node_overrides or {}).get(r, {})) for r in NODES}
    cavity_p = {
        'controllers': list(roles),
        'real_time': bool(real_time),
        'scenario_file': str(params_file) if real_time else '',
        'tuner_rate_divider': sc.tuner.rate_divider,
        'reply_timeout_s': float(reply_timeout_s),
        'discovery_timeout_s': float(disc),
        'real_time_factor': float(real_time_factor),
        'clock_every': int(clock_every),
        'out_dir': str(run_dir),
    }
    cavity_p.update(overrides['cavity'])
    abort_file = None
    if record:
        # the time master writes the bag itself (docs/distributed.md, "Recording")
        abort_file = prepare_bag(sc, base / 'bag', run_dir, cavity_p)
    if record_extra and not record:
        raise ValueError('record_extra: the extra topics go into the run\'s bag (record=True)')
    recorder_p, ready = _plan_extra_recorder(base, run_dir, record_extra)
    ctrl_p = {'start_timeout_s': float(disc + 30.0),
              'idle_timeout_s': float(reply_timeout_s + 10.0)}
    if real_time:
        ctrl_p.update(realtime_controller_params(cavity_p))
    files = {'params': str(params_file), 'series': str(run_dir / 'series.npz'),
             'run': str(run_dir / 'cavity_run.json')}
    epics_p = None
    if epics is not None:
        ready = run_dir / 'epics_node.ready'
        ready.unlink(missing_ok=True)
        epics_p = {**dict(epics), 'scenario_file': str(params_file), 'real_time': bool(real_time),
                   'monitor_every': int(cavity_p.get('monitor_every', 100)),
                   'ready_file': str(ready)}
        epics_p.update(overrides['epics'])
    return _DistributedPlan(external, roles, sc, base, run_dir, logs, params_file, penv, n,
                            run_timeout_s, overrides, cavity_p, ctrl_p, recorder_p, epics_p,
                            ready, abort_file, files)


def _plan_extra_recorder(base: Path, run_dir: Path, record_extra) -> tuple[dict | None, Path | None]:
    """The parameters of the recorder of the foreign topics ``record_extra`` and the file it
    writes once subscribed ((None, None) without such topics).  It records beside the time
    master; its storage file is added to the run's bag when the run has ended
    (storage/merge.py)."""
    if not record_extra:
        return None, None
    extra_bag = base / EXTRA_BAG
    if extra_bag.exists():
        shutil.rmtree(extra_bag)
    ready = run_dir / 'extra_recorder.ready'
    ready.unlink(missing_ok=True)
    return ({'bag': str(extra_bag), 'extra_topics': list(record_extra), 'engine': 'distributed',
             'drain_s': 0.3, 'extra_ready_file': str(ready)}, ready)


def _start_nodes(plan: _DistributedPlan, procs: dict, python: str, node_prefix, node_modules,
                 say) -> None:
    """Start the extra-topics recorder (and wait until it is subscribed), the controller
    nodes not awaited from outside, then the cavity node, into ``procs`` (by role; filled as
    they start, so that the caller stops what did)."""
    params_file, penv, logs, files = plan.params_file, plan.penv, plan.logs, plan.files
    if plan.recorder_p is not None:
        procs['recorder'] = _start('recorder', params_file, plan.recorder_p, python, penv, logs,
                                   node_prefix, files)
        # the run starts once the extra topics are subscribed (their first messages are
        # not lost), or after EXTRA_WAIT_S when one of them has no publisher yet
        if not _wait_for_file(plan.ready, procs['recorder'], EXTRA_WAIT_S):
            say(f'not every extra topic has a publisher after {EXTRA_WAIT_S:g} s: the run '
                'starts; they are recorded from when they appear')
    if plan.epics_p is not None:
        # first, and the run's nodes once its IOC is up: its start-up (about 1.7 s of CPU)
        # would otherwise be taken from the run's first seconds (the lockstep measured 6-8 %
        # slower beside it in 4 s runs), and the PVs exist from the first step
        procs['epics'] = _start('epics', params_file, plan.epics_p, python, penv, logs,
                                node_prefix, files)
        if not _wait_for_file(Path(plan.epics_p['ready_file']), procs['epics'], EPICS_WAIT_S):
            say(f'the epics_node\'s IOC is not up after {EPICS_WAIT_S:g} s (or it exited): the '
                'run starts')
    for role in plan.roles:
        if role in plan.external:
            continue
        p = dict(plan.ctrl_p)
        p.update(plan.overrides[role])
        procs[role] = _start(role, params_file, p, python, penv, logs, node_prefix, files,
                             node_modules)
    procs['cavity'] = _start('cavity', params_file, plan.cavity_p, python, penv, logs,
                             node_prefix, files, node_modules)
    say(f'started {", ".join(f"{NODES[r][0]} (pid {p.pid})" for r, p in procs.items())}; '
        f'ROS_DOMAIN_ID={penv.get("ROS_DOMAIN_ID", "0 (default)")}'
        + (f'; waiting for external {", ".join(plan.external)} controller(s)'
           if plan.external else ''))


def _watch_time_master(procs: Mapping[str, _Proc], deadline: float, run_timeout_s: float,
                       reply_timeout_s: float, grace_s: float, say):
    """Wait for the cavity node (the time master) to exit, watching the other processes:
    ``(its exit code or None, (role, code) of the first other process that died or None,
    failure text or '')``.  A node that dies gives the cavity node ``reply_timeout_s`` (and
    the teardown) to notice by itself; the run's own deadline gives the failure text."""
    cav = procs['cavity']
    dead = None            # (role, exit code) of the first other process that died
    while True:
        rc = cav.poll()
        if rc is not None:
            return rc, dead, ''
        if dead is None:
            for role, p in procs.items():
                # a controller exits 0 by itself when the cavity node reports the end of
                # the run (slightly before the cavity node exits); an early exit 0
                # surfaces as the cavity node's reply timeout, which names the node
                if role != 'cavity' and p.poll() not in (None, 0):
                    dead = (role, p.poll())
                    # the cavity node notices by itself (no answer / no acknowledgement
                    # within reply_timeout_s): it then ends the run as 'failed', lets the
                    # recorder take every completed step and reports the end to everyone
                    deadline = min(deadline, time.monotonic() + reply_timeout_s
                                   + 2.0 * grace_s + 5.0)
                    say(f'{NODES[role][0]} (pid {p.pid}) exited with code '
                        f'{_code(p.poll())}; waiting for cavity_node to notice '
                        f'(reply_timeout_s = {reply_timeout_s:g} s)')
                    break
        if time.monotonic() > deadline:
            if dead is None:
                return None, None, (f'the run did not finish within {run_timeout_s:.0f} s '
                                    '(run_timeout_s); cavity_node is stopped.\n'
                                    f'  last lines of {cav.log_path}:\n{cav.tail()}')
            return None, dead, ''
        time.sleep(0.05)


def _failure_of(procs: Mapping[str, _Proc], rc, dead, grace_s: float) -> str:
    """What failed, from the cavity node's exit code ``rc`` and the first other process that
    died (``dead``), or '' after a clean end (then the controllers get ``grace_s`` to exit by
    themselves)."""
    cav = procs['cavity']
    if dead is not None and rc != 0:
        role, code = dead
        p = procs[role]
        what = f'{_role_text(role, p.pid)} exited with code {_code(code)} during the run'
        if rc is None:
            return (f'{what}; cavity_node did not stop by itself, it is stopped.\n'
                    f'  last lines of {p.log_path}:\n{p.tail()}')
        return (f'{what}; cavity_node (exit code {_code(rc)}): {_error_line(cav)}\n'
                f'  last lines of {p.log_path}:\n{p.tail()}')
    # (a process that died after the cavity node had every answer of the run does not
    # fail it; its exit code is reported below, the recorder's bag is checked; nor does the
    # cavity node's own teardown watchdog after its run: its result says how the run went)
    if rc != 0 and not (rc == 1 and teardown_watchdog_fired(cav.tail(40))):
        why = (f'killed by a signal ({_code(rc)}): the run is stopped' if rc < 0
               else _error_line(cav))
        return (f'cavity_node (pid {cav.pid}) exited with code {_code(rc)}: {why}\n'
                f'  last lines of {cav.log_path}:\n{cav.tail()}')
    # the controllers exit by themselves on 'finished'; give them a moment
    wait_for_exit(procs, 'cavity', grace_s)
    return ''


def _check_recording(base: Path, result, files: dict, failure: str, codes, procs,
                     record_extra, say) -> str:
    """After a recorded run: the bag's files in ``files``/``result``, the extra topics added
    to it, and the failure text extended when the bag is not finalised."""
    bag_error = bag_problem(base / 'bag')
    if (base / 'bag').is_dir():
        files['bag'] = str(base / 'bag')
        if result is not None:
            result.files['bag'] = files['bag']
    if record_extra and not bag_error:
        extra = add_extra_topics(base / 'bag', base / EXTRA_BAG)
        if result is not None:
            result.lockstep['extra_topics'] = extra
        say(f'extra topics in {base / "bag"}: {extra}')
    if bag_error:
        if result is not None:
            result.lockstep['bag_error'] = bag_error
        code = codes.get('cavity')
        failure = (failure + '\n' if failure else
                   f'the run ended but cavity_node (pid {procs["cavity"].pid}), which '
                   f'writes the recording, ended with code {_code(code)}: ') + bag_error
    return failure


def teardown_watchdog_fired(log_text: str) -> bool:
    """Whether a node's log ends with the teardown watchdog's dump
    (:func:`virtual_cavity.ros.node_process.run_main`: faulthandler's "Timeout (0:00:05)!" and
    a stack inside run_main's destroying of the nodes or rclpy's shutdown, after which the
    process ended with exit code 1): the node's run was over, its outputs written, and its
    exit code tells only that the DDS teardown livelocked."""
    _, found, dump = log_text.rpartition('Timeout (')
    return (bool(found) and 'in run_main' in dump and 'Traceback' not in dump
            and ('in destroy_node' in dump or 'in try_shutdown' in dump or 'in shutdown' in dump))


def _final_result(result, failure: str, run_dir: Path, codes, procs, say):
    """The result of a run, or DistributedRunError (with the partial result) when it failed."""
    if failure:
        if result is not None:
            result.status, result.reason = 'failed', failure
        raise DistributedRunError(failure, result)
    if result is None:
        raise DistributedRunError(f'cavity_node wrote no series in {run_dir}')
    if result.status == 'failed':
        raise DistributedRunError(result.reason, result)
    # the run is complete and its series collected: a node's exit code now only tells how its
    # teardown went (stopped by us after grace_s, or the DDS teardown watchdog: the cavity
    # node's too, _failure_of)
    result.lockstep['exit_codes'] = {NODES[r][0]: c for r, c in codes.items()}
    for r, c in codes.items():
        if c not in (0, None):
            say(f'warning: {NODES[r][0]} (pid {procs[r].pid}) ended with code {_code(c)} after '
                f'the run' + (' (stopped after grace_s)' if procs[r].stopped_by_us else '')
                + (" (its teardown's watchdog: its log)" if r == 'cavity' else ''))
    ls = result.lockstep
    say(f'{result.status}: {ls.get("steps")} steps in {ls.get("wall_s", 0):.2f} s '
        f'({ls.get("steps_per_s", 0):.0f} steps/s)')
    return result


@dataclass
class LaunchedNode:
    """One node of a run started by another launcher (``ros2 launch``,
    ``launch/virtual_cavity.launch.py``).

    Attributes
    ----------
    role : str
        'cavity', 'llrf' or 'tuner'.
    name : str
        Its node name (``NODES``).
    module : str
        Its python module (``python -m <module>`` without an ament index).
    executable : str
        Its console script in ``lib/virtual_cavity`` (setup.py entry points).
    params : dict
        The parameters beyond the parameter file (a node-specific override of it).
    """

    role: str
    name: str
    module: str
    executable: str
    params: dict


def plan_launch(scenario: Scenario, duration_s: float | None, out_dir: str | Path,
                external: Iterable[str] = (), reply_timeout_s: float = 10.0,
                ) -> tuple[_DistributedPlan, list[LaunchedNode]]:
    """What ``ros2 launch virtual_cavity virtual_cavity.launch.py`` starts: the plan of
    :func:`run_distributed` (the same parameter file, the same parameters of every node, the
    bag written by the cavity node into ``<out_dir>/bag``) for the caller's environment (its
    ROS_DOMAIN_ID), and the nodes to start, the cavity node last.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    duration_s : float, optional
        Simulated duration [s] (default ``scenario.run.duration_s``).
    out_dir : path
        Directory of the run (``<out_dir>/bag``, ``<out_dir>/distributed/``).
    external : iterable of 'llrf' / 'tuner'
        Roles left to the user's own nodes.
    reply_timeout_s : float
        The cavity node's wait for the answers of one step [s].

    Returns
    -------
    (plan, nodes)
        The plan (for :func:`launch_result`) and the nodes to start.
    """
    plan = _plan_distributed(scenario, duration_s, out_dir, tuple(external), domain_id=None,
                             discovery_range=None, static_peers=None, env=None,
                             reply_timeout_s=reply_timeout_s, discovery_timeout_s=30.0,
                             external_wait_s=120.0, real_time_factor=0.0, clock_every=100,
                             run_timeout_s=None, node_overrides=None, record=True,
                             real_time=False, record_extra=())
    nodes = []
    for role in (*[r for r in plan.roles if r not in plan.external], 'cavity'):
        params = dict(plan.cavity_p) if role == 'cavity' else dict(plan.ctrl_p)
        if role != 'cavity':
            params.update(plan.overrides[role])
        name, module = NODES[role]
        nodes.append(LaunchedNode(role, name, module, name, params))
    return plan, nodes


def launch_result(plan: _DistributedPlan, cavity_exit_code: int | None,
                  say: Callable[[str], None] | None = None) -> DistributedRunResult:
    """The result of a run of :func:`plan_launch` once its cavity node has exited with
    ``cavity_exit_code``: the series it wrote, the bag checked (as :func:`run_distributed`).

    Raises
    ------
    DistributedRunError
        The cavity node failed or left no finalised recording (the message says why).
    """
    say = say or (lambda s: None)
    failure = '' if cavity_exit_code == 0 else (
        f'cavity_node exited with code {_code(cavity_exit_code)}; its log: the launch output')
    result = collect_result(plan.sc, plan.run_dir, plan.files)

    class _Launched:                  # what _check_recording names: the pid is launch's
        pid = 'see ros2 launch'
    failure = _check_recording(plan.base, result, plan.files, failure,
                               {'cavity': cavity_exit_code}, {'cavity': _Launched}, (), say)
    return _final_result(result, failure, plan.run_dir, {'cavity': cavity_exit_code},
                         {'cavity': _Launched}, say)


def prepare_bag(sc: Scenario, bag_dir: Path, run_dir: Path, master_params: dict,
                engine: str = 'distributed', provenance: Mapping[str, str] | None = None) -> Path:
    """Set up the time master's recording into ``bag_dir``: remove an old one, write the
    run_provenance record to ``run_dir/provenance.json`` and add the ``bag``,
    ``provenance_file`` and ``abort_reason_file`` parameters to ``master_params``.  Returns the
    abort-reason file (where the orchestrator writes why it stops a failed run)."""
    prov_file, abort = prepare_recording(sc, bag_dir, run_dir, engine, provenance)
    master_params.update({'bag': str(bag_dir), 'provenance_file': str(prov_file),
                          'abort_reason_file': str(abort)})
    return abort


def _steps_done(run_json: Path) -> int | None:
    """The steps a time master reports in its summary file (None when unreadable)."""
    try:
        return int(json.loads(run_json.read_text()).get('steps'))
    except (OSError, ValueError, TypeError):
        return None


def stop_processes(procs: Mapping[str, _Proc], grace_s: float) -> dict[str, int | None]:
    """Stop every process of ``procs`` by pid: SIGTERM to all but the recorder at once, each
    given ``grace_s`` from then before SIGKILL; then the recorder.  Returns the exit codes."""
    first = [r for r in procs if r != 'recorder']
    for r in first:
        procs[r].terminate()
    deadline = time.monotonic() + grace_s
    codes = {r: procs[r].stop(grace_s, deadline) for r in first}
    if 'recorder' in procs:
        codes['recorder'] = procs['recorder'].stop(grace_s)
    return codes


def wait_for_exit(procs: Mapping[str, _Proc], master: str, grace_s: float) -> None:
    """Give the processes other than ``master`` up to ``grace_s`` to exit by themselves (they
    do on the master's 'finished' status)."""
    t_end = time.monotonic() + grace_s
    while time.monotonic() < t_end and any(
            p.poll() is None for r, p in procs.items() if r != master):
        time.sleep(0.02)


def _start(role, params_file, overrides, python, env, logs, node_prefix, files,
           node_modules=None) -> _Proc:
    name = NODES[role][0]
    cmd = list((node_prefix or {}).get(role, ())) + node_command(
        role, params_file, overrides, python, module=(node_modules or {}).get(role))
    log_path = logs / f'{name}.log'
    files[f'log_{role}'] = str(log_path)
    return _Proc(name, cmd, env, log_path)


def _role_text(role: str, pid: int) -> str:
    """'llrf_node (pid N, the llrf controller answering on /llrf/drive)' and the like."""
    if role in T.ROLES:
        what = f'the {role} controller answering on {T.ROLES[role][1]}'
    elif role == 'recorder':
        what = f'recording the run, acknowledging on {T.RECORDER_ACK}'
    elif role == 'epics':
        what = f'serving the run as EPICS PVs from {T.MONITOR}'
    else:
        what = role
    return f'{NODES[role][0]} (pid {pid}, {what})'


def _code(rc) -> str:
    if rc is None:
        return 'none (still running)'
    if rc < 0:
        try:
            return f'{rc} ({signal.Signals(-rc).name})'
        except ValueError:
            return str(rc)
    return str(rc)


def _error_line(p: _Proc) -> str:
    try:
        lines = p.log_path.read_text(errors='replace').splitlines()
    except OSError:
        return '(no log)'
    for line in reversed(lines):
        if line.startswith('error:'):
            return line[len('error:'):].strip()
    return lines[-1] if lines else '(empty log)'


def node_scheduling(log: Path) -> str:
    """Where and how a controller node of a real-time run ran, from its log ('on cpus [0];
    17 threads SCHED_FIFO 9'), or '' when the log does not say."""
    try:
        text = log.read_text(errors='replace')
    except OSError:
        return ''
    parts = []
    for key in ('real-time run: this node on ', 'scheduling: '):
        i = text.find(key)
        if i >= 0:
            parts.append(text[i + len(key):].split('\n', 1)[0].strip())
    return '; '.join(parts)


def collect_result(sc: Scenario, run_dir: Path,
                   files: dict[str, str]) -> DistributedRunResult | None:
    """The result a cavity node left in ``run_dir`` (series.npz, cavity_run.json), or None."""
    run_json, series = run_dir / 'cavity_run.json', run_dir / 'series.npz'
    if not (run_json.is_file() and series.is_file()):
        return None
    summary = json.loads(run_json.read_text())
    if isinstance(summary.get('real_time'), dict):
        where = node_scheduling(run_dir / 'logs' / 'tuner_node.log')
        if where:
            summary['real_time'].setdefault('os', {})['tuner_node'] = where
    ser = Series.load(series)
    return DistributedRunResult(
        scenario=sc, series=ser, status=summary.get('status', 'failed'),
        reason=summary.get('reason', ''), stopped_at_s=summary.get('stopped_at_s'),
        engine='distributed', piezo_clip_count=int(summary.get('piezo_clip_count', 0)),
        quench=summary.get('quench'), lockstep=summary, files=dict(files))


#: the recorder of extra topics writes here (beside the run's bag), until the merge
EXTRA_BAG = 'bag.extra'
#: how long a run waits for the extra topics to be subscribed before it starts [s]
EXTRA_WAIT_S = 10.0


#: seconds the run waits for the epics_node's IOC before it starts without it [s]
EPICS_WAIT_S = 30.0


def _wait_for_file(path: Path, proc: _Proc, timeout_s: float) -> bool:
    """True once ``path`` exists; False after ``timeout_s`` or when ``proc`` has exited."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def add_extra_topics(bag_dir: Path, extra_bag: Path) -> dict[str, object]:
    """Add the extra topics' storage file (``extra_bag``, the recorder's bag) to the run's bag
    ``bag_dir``; returns {topic: message count}, or {'error': why} when the recorder left no
    finalised bag (it is then kept where it is)."""
    try:
        topics = bag_info(extra_bag)['topics']
        add_storage_file(bag_dir, extra_bag)
    except BagError as e:
        return {'error': f'the extra topics were not added to {bag_dir}: {e}'}
    return {t: v['count'] for t, v in topics.items()}


def bag_problem(bag_dir: str | Path) -> str:
    """'' when ``bag_dir`` is a finalised, readable bag; else what is wrong and what to do."""
    bag_dir = Path(bag_dir)
    if not bag_dir.exists():
        return f'no recording was written ({bag_dir} does not exist)'
    try:
        bag_info(bag_dir)
    except BagError as e:
        return (f'the recording {bag_dir} is not finalised ({e}); `vcav bag recover {bag_dir} '
                '--out DIR` rewrites every complete chunk of it as a valid bag')
    return ''


def leftover_processes(pids: Iterable[int]) -> list[int]:
    """Those of ``pids`` that still exist (for tests)."""
    out = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        except PermissionError:
            pass
        # a zombie is gone for our purposes
        try:
            with open(f'/proc/{pid}/stat') as f:
                if f.read().split(')')[-1].split()[0] == 'Z':
                    continue
        except OSError:
            continue
        out.append(pid)
    return out

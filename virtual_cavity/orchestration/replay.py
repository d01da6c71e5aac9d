"""``vcav replay``: play a recording back, optionally into a live controller, and record it.

:func:`run_replay` checks the bag (readable, a run recording, every message's stamp), resolves
the parameters of the node under test (``--params FILE`` or the recording's own resolved
parameters, plus ``--set`` overrides), then starts, in one ROS domain, the controller node of
``into`` (``llrf_node`` or ``tuner_node``) if any, and a ``player_node`` that publishes the
recorded topics step by step with their recorded stamps (``/clock`` too) and, with ``into``,
waits for the controller's answer at every step instead of publishing the recorded one.  The
player, the time master of the replay, records it itself into the new bag ``OUT/bag`` (as the
cavity node records a run: no recorder process).  Every process is stopped by pid at the end
(SIGTERM, SIGKILL after a grace period), also on errors and Ctrl-C; the new bag is finalised in
every case.

Open-loop re-evaluation: ``into='llrf'`` feeds the recorded probe samples into a (possibly
different) LLRF controller; with the controller and parameters of the recording, the new
``/llrf/drive`` is the recorded one, byte for byte (``ReplayResult.comparison``).

Files under ``OUT/replay/``: ``params.yaml`` (the node's resolved parameters), ``logs/``,
``player_run.json``, ``provenance.json``; ``OUT/replay.json`` is the summary.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Mapping

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.config import (ConfigError, load_scenario, write_ros_params_file)
from virtual_cavity.wire.cdr import STAMP_OFFSET, STAMP_STRUCT, decode_vector3_stamped

# vcav imports this module at start-up (cli/replay.py, the parser): the layers a replay runs on
# are imported in the functions ('# local: start-up'; after `import virtual_cavity.cli`, 230 ms
# of CPU, storage.bag adds about 270 ms (numba, mcap), sim.recording 320 ms, orchestration.orchestrate
# 700 ms, sim.realtime 950 ms, orchestration.clock_watch 30 ms), and the player node's module (rclpy)
# only when a replay runs: vcav's other commands, and the in-process replay of a real-time
# recording, need no ROS 2 install

ROLES_INTO = ('llrf', 'tuner')


class ReplayError(RuntimeError):
    """The replay failed (a node died or did not answer); ``result`` holds what there is."""

    def __init__(self, message: str, result: ReplayResult | None = None):
        super().__init__(message)
        self.result = result


@dataclass
class ReplayResult:
    status: str
    reason: str
    bag: str                       # the new recording
    source: str                    # the replayed recording
    into: str | None
    steps: int
    player: dict[str, object] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    #: into: the answered topic against the recorded one (same stamps, identical bytes, ...)
    comparison: dict[str, object] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def scan_bag(path) -> dict[str, object]:
    """Check a run recording completely and describe it (BagError if it is not one).

    Reads every message (so that a corrupt chunk is found before anything starts): counts per
    topic, the sample period, the first step, and the period in steps of /tuner/piezo and
    /clock (the schedule of the replay).
    """
    from virtual_cavity.sim.recording import RECORDED_TOPICS, bag_ts_ns  # local: start-up
    from virtual_cavity.storage.bag import BagError, bag_info, read_raw_messages  # local: start-up

    info = bag_info(path)
    if T.PROBE not in info['topics']:
        raise BagError(f'{path}: no /cavity/probe topic: not a recording of a virtual_cavity run')
    for t, meta in info['topics'].items():
        if t in T.TYPES and meta['type'] and meta['type'] != T.TYPES[t]:
            raise BagError(f'{path}: topic {t} has type {meta["type"]}, the contract says '
                           f'{T.TYPES[t]}')
    ts_ns = bag_ts_ns(path, info)
    topics = [t for t in RECORDED_TOPICS if t in info['topics']]
    counts = {t: 0 for t in topics}
    first: dict[str, list[int]] = {t: [] for t in topics}
    for topic, _typ, t, raw in read_raw_messages(path, topics):
        try:
            sec, nsec = STAMP_STRUCT.unpack_from(raw, STAMP_OFFSET)
        except struct.error:
            raise BagError(f'{path}: message on {topic} at {t} ns is too short to be a '
                           f'{T.TYPES[topic]}') from None
        if sec * 1_000_000_000 + nsec != t:
            raise BagError(f'{path}: message on {topic}: stamp {sec}.{nsec:09d} differs from '
                           f'its log time {t} ns (not a run recording)')
        counts[topic] += 1
        if len(first[topic]) < 2:
            first[topic].append(t)
    if not counts[T.PROBE]:
        raise BagError(f'{path}: no /cavity/probe messages: nothing to replay')

    def period(topic) -> int:
        s = first.get(topic) or []
        return (s[1] - s[0]) // ts_ns if len(s) == 2 else 1

    return {'info': info, 'ts_ns': ts_ns, 'topics': topics, 'counts': counts,
            'first_step': first[T.PROBE][0] // ts_ns,
            'piezo_every': period(T.PIEZO), 'clock_every': period(T.CLOCK) if first.get(T.CLOCK)
            else 0}


def node_scenario(scan, params_file=None, overrides: Mapping[str, object] | None = None,
                  work_dir=None, **report):
    """The scenario of the node under test: ``params_file`` (a scenario number or file), or
    the recording's resolved parameters, with ``overrides``; ConfigError / BagError.
    ``report``: ``labels`` and ``warn`` of :func:`~virtual_cavity.sim.config.load_scenario`
    (an override the node's algorithm does not use is said)."""
    from virtual_cavity.storage.bag import BagError  # local: start-up

    if params_file is not None:
        return load_scenario(params_file, dict(overrides) if overrides else None, **report)
    prov = scan['info']['metadata'].get('run_provenance', {})
    text = prov.get('resolved_parameters')
    if not text:
        raise BagError(f'{scan["info"]["path"]}: the recording has no resolved parameters '
                       '(run_provenance); give --params FILE')
    d = Path(work_dir or tempfile.mkdtemp(prefix='vcav-replay-'))
    d.mkdir(parents=True, exist_ok=True)
    f = d / 'params_from_bag.yaml'
    f.write_text(text)
    return load_scenario(f, dict(overrides) if overrides else None, **report)


def replay_description(sc, into: str | None, source_prov: Mapping[str, str]) -> str:
    """The description of a replay's recording: the controller replayed ``into`` (its
    algorithm in ``sc``), open loop on the recorded signals of the source scenario, or the
    recorded answers played back (``into`` None)."""
    src = f"scenario {source_prov.get('scenario', '?')}"
    if source_prov.get('description'):
        src += f": {source_prov['description']}"
    if into is None:
        return f'replay of the recording ({src}), the recorded answers'
    role, alg = (('RF', sc.llrf.algorithm) if into == 'llrf' else ('tuner', sc.tuner.algorithm))
    return (f'{role} {alg.upper()} replayed open loop on the recording ({src}); the field is '
            'the recorded one')


def run_replay(bag, into: str | None = None, params_file=None,
               overrides: Mapping[str, object] | None = None, out_dir=None, *,
               real_time_factor: float = 0.0, domain_id: int | None = None,
               discovery_range: str | None = None, env: Mapping[str, str] | None = None,
               reply_timeout_s: float = 10.0, discovery_timeout_s: float = 30.0,
               run_timeout_s: float | None = None, grace_s: float = 3.0,
               python: str = sys.executable, log: Callable[[str], None] | None = None,
               on_started: Callable[[dict[str, int]], None] | None = None,
               progress: bool = False) -> ReplayResult:
    """Replay recording ``bag`` (into the controller ``into``) and record it in ``OUT/bag``.

    ``progress``: show the replay's progress, followed on the replayed ``/clock`` (on
    ``/cavity/probe`` when the recording has none; ``virtual_cavity.orchestration.clock_watch``).

    Raises BagError / ConfigError (bad input, nothing started), ReplayError (a node failed;
    ``.result``), KeyboardInterrupt (after stopping every process; the bag is finalised).
    """
    # local: start-up (see the top of the module); rclpy (the player node) when a replay runs
    from virtual_cavity.orchestration import orchestrate as O
    from virtual_cavity.orchestration.clock_watch import ClockProgress
    from virtual_cavity.ros import player_node

    say = log or (lambda s: None)
    plan = _plan_replay(bag, into, params_file, overrides, out_dir, real_time_factor,
                        domain_id, discovery_range, env, reply_timeout_s, discovery_timeout_s,
                        run_timeout_s)
    procs: dict[str, O._Proc] = {}
    failure = ''
    watch = None
    t_start = time.monotonic()
    try:
        _start_replay_nodes(plan, procs, bag, into, params_file is None and not overrides,
                            discovery_timeout_s, reply_timeout_s, python, say)
        if on_started is not None:
            on_started({p.name: p.pid for p in procs.values()})
        if progress:
            scan = plan.scan
            watch = ClockProgress(plan.n, scan['ts_ns'] / 1e9, f'replay of {Path(bag).name}',
                                  plan.penv, first_step=scan['first_step'], python=python,
                                  topic=T.CLOCK if scan['clock_every'] else T.PROBE,
                                  log_path=plan.logs / 'progress.log')
        failure = _watch_player(procs, t_start + plan.run_timeout_s, plan.run_timeout_s,
                                grace_s)
    finally:
        if watch is not None:
            watch.close(O._steps_done(plan.run_dir / player_node.RUN_FILE))
        if failure:
            plan.abort_file.write_text(failure)
        codes = {}
        # the player last: it finalises the bag with why the replay stopped
        for r in sorted(procs, key=lambda r: r == 'player'):
            codes[r] = procs[r].stop(grace_s)
    say('stopped ' + ', '.join(f'{procs[r].name} (exit {O._code(c)})' for r, c in codes.items()))
    res = _replay_result(bag, into, plan, failure)
    if res.status == 'failed':
        raise ReplayError(res.reason or 'the replay failed', res)
    return res


@dataclass
class _ReplayPlan:
    """What a replay runs, decided before any process starts (:func:`_plan_replay`).

    Attributes
    ----------
    scan : dict
        The replayed recording (:func:`scan_bag`).
    base, run_dir, logs, new_bag : Path
        The output directory, the replay's files, its logs and the new recording.
    files : dict
        The files of the result by name (filled in as they are made).
    penv : dict
        The environment of the nodes.
    play_p : dict
        The player node's parameters.
    abort_file : Path
        Where the orchestrator writes why it stops the replay (the new bag's run status).
    n : int
        Steps of the recording.
    run_timeout_s : float
        Wall-clock bound of the replay [s].
    """

    scan: dict
    base: Path
    run_dir: Path
    logs: Path
    new_bag: Path
    files: dict
    penv: dict
    play_p: dict
    abort_file: Path
    n: int
    run_timeout_s: float


def _plan_replay(bag, into, params_file, overrides, out_dir, real_time_factor, domain_id,
                 discovery_range, env, reply_timeout_s, discovery_timeout_s,
                 run_timeout_s) -> _ReplayPlan:
    """Check the input (BagError / ConfigError before anything starts), make the replay's
    directory, its parameters and provenance, and the player's parameters (the arguments are
    :func:`run_replay`'s)."""
    # local: start-up (see the top of the module)
    from virtual_cavity.orchestration import orchestrate as O
    from virtual_cavity.sim.recording import prepare_recording, provenance
    from virtual_cavity.sim.recording import ts_ns as ts_ns_of

    if into is not None and into not in ROLES_INTO:
        raise ConfigError('vcav replay', '--into', f'{into!r}: must be one of {", ".join(ROLES_INTO)}')
    scan = scan_bag(bag)
    base = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix='vcav-replay-'))
    run_dir = base / 'replay'
    logs = run_dir / 'logs'
    if run_dir.exists():
        shutil.rmtree(run_dir)
    logs.mkdir(parents=True, exist_ok=True)
    source_prov = dict(scan['info']['metadata'].get('run_provenance', {}))
    sc = None
    if into is not None or params_file is not None or overrides:
        sc = node_scenario(scan, params_file, overrides, run_dir)
        # the replay's recording names the controller that ran in it (vcav report's label)
        sc = dataclasses.replace(sc, description=replay_description(sc, into, source_prov))
        if ts_ns_of(sc.plant.ts_s) != scan['ts_ns']:
            raise ConfigError(str(params_file or bag), 'ts_s',
                              f'the parameters have {sc.plant.ts_s:g} s, the recording '
                              f'{scan["ts_ns"] / 1e9:g} s')
    files = {'source': str(bag)}
    new_bag = base / 'bag'
    if sc is not None:
        params = write_ros_params_file(sc, run_dir / 'params.yaml')
        files['params'] = str(params)
        prov = provenance(sc, 'replay')
    else:
        prov = dict(source_prov)
        prov['engine'] = 'replay'
        prov['description'] = replay_description(None, None, source_prov)
    prov.update({'replay_source': str(Path(bag).resolve()), 'replay_into': into or 'none',
                 'replay_source_engine': source_prov.get('engine', ''),
                 'replay_source_scenario': source_prov.get('scenario', '')})
    penv = O.ros_env(domain_id, discovery_range, None, env)
    div = sc.tuner.rate_divider if (sc is not None and into == 'tuner') else scan['piezo_every']
    # the player records the replay (the provenance of the replay, the old bag removed)
    prov_file, abort_file = prepare_recording(sc, new_bag, run_dir, 'replay', prov)
    play_p = {'bag': str(Path(bag).resolve()), 'tuner_rate_divider': div,
              'reply_timeout_s': float(reply_timeout_s),
              'discovery_timeout_s': float(discovery_timeout_s),
              'real_time_factor': float(real_time_factor),
              'out_dir': str(run_dir), 'record_bag': str(new_bag),
              'provenance_file': str(prov_file), 'abort_reason_file': str(abort_file)}
    if into:
        play_p['into'] = [into]
    n = scan['counts'][T.PROBE]
    if run_timeout_s is None:
        per_step = 2e-3 if real_time_factor <= 0 else max(2e-3, 2 * scan['ts_ns'] / 1e9
                                                          / real_time_factor)
        run_timeout_s = discovery_timeout_s + 60.0 + n * per_step
    return _ReplayPlan(scan, base, run_dir, logs, new_bag, files, penv, play_p, abort_file, n,
                       run_timeout_s)


def _start_replay_nodes(plan: _ReplayPlan, procs: dict, bag, into, apply_sets: bool,
                        discovery_timeout_s: float, reply_timeout_s: float, python: str,
                        say) -> None:
    """Start the controller replayed into (with the recording's parameter sets when
    ``apply_sets``), then the player, into ``procs`` (by role; filled as they start, so that
    the caller stops what did)."""
    # local: start-up (see the top of the module); rclpy (the player node) when a replay runs
    from virtual_cavity.orchestration import orchestrate as O
    from virtual_cavity.ros import player_node

    files, logs, penv = plan.files, plan.logs, plan.penv
    if into:
        ctrl_p = {'start_timeout_s': float(discovery_timeout_s + 30.0),
                  'idle_timeout_s': float(reply_timeout_s + 10.0)}
        sched = _recorded_sets(bag, into, apply_sets, plan.run_dir, say)
        if sched:
            ctrl_p['parameter_schedule_file'] = files['parameter_schedule'] = sched
        name = O.NODES[into][0]
        procs[into] = O._Proc(name, O.node_command(into, files['params'], ctrl_p, python),
                              penv, logs / f'{name}.log')
    procs['player'] = O._Proc('player_node', player_node.command(plan.play_p, python), penv,
                              logs / 'player_node.log')
    for r, p in procs.items():
        files[f'log_{r}'] = str(p.log_path)
    say(f'started {", ".join(f"{p.name} (pid {p.pid})" for p in procs.values())}; '
        f'ROS_DOMAIN_ID={penv.get("ROS_DOMAIN_ID", "0 (default)")}')


def _watch_player(procs: dict, deadline: float, run_timeout_s: float, grace_s: float) -> str:
    """Wait for the player to finish (then for it to exit), watching the controller and the
    ``deadline`` (monotonic [s]); returns why the replay failed ('' when it did not)."""
    # local: start-up (see the top of the module)
    from virtual_cavity.orchestration import orchestrate as O

    player = procs['player']
    failure = ''
    while True:
        rc = player.poll()
        if rc is not None:
            break
        for r, p in procs.items():
            if r != 'player' and p.poll() not in (None, 0):
                failure = (f'{p.name} (pid {p.pid}) exited with code {O._code(p.poll())} '
                           f'during the replay.\n  last lines of {p.log_path}:\n{p.tail()}')
                break
        if failure:
            break
        if time.monotonic() > deadline:
            failure = (f'the replay did not finish within {run_timeout_s:.0f} s; '
                       f'player_node is stopped.\n  last lines of {player.log_path}:\n'
                       f'{player.tail()}')
            break
        time.sleep(0.05)
    if not failure:
        if rc != 0:
            failure = (f'player_node (pid {player.pid}) exited with code {O._code(rc)}: '
                       f'{O._error_line(player)}\n  last lines of {player.log_path}:\n'
                       f'{player.tail()}')
        else:
            O.wait_for_exit(procs, 'player', grace_s)
    return failure


def _replay_result(bag, into, plan: _ReplayPlan, failure: str) -> ReplayResult:
    """The result of the replay from the player's summary and the new recording (its status,
    counts, and the answered topic against the recorded one), written to ``replay.json``;
    raises ReplayError when the replay failed (``failure`` or an unreadable new bag)."""
    # local: start-up (see the top of the module); rclpy (the player node) when a replay runs
    from virtual_cavity.ros import player_node
    from virtual_cavity.storage.bag import BagError, bag_info

    files, new_bag = plan.files, plan.new_bag
    files['logs'] = str(plan.logs)
    summary = {}
    pf = plan.run_dir / player_node.RUN_FILE
    if pf.is_file():
        summary = json.loads(pf.read_text())
    counts: dict[str, int] = {}
    status, reason = summary.get('status', 'failed'), summary.get('reason', '')
    comparison: dict[str, object] = {}
    if new_bag.is_dir():
        files['bag'] = str(new_bag)
        try:
            info = bag_info(new_bag)
            counts = {t: v['count'] for t, v in info['topics'].items()}
            st = info['metadata'].get('run_status', {})
            if st.get('status') and status == 'completed':
                status, reason = st['status'], st.get('reason', '')
            if into:
                comparison = compare_topic(bag, new_bag, T.ROLES[into][1])
        except BagError as e:
            failure = failure or f'the new recording {new_bag} is not readable: {e}'
    res = ReplayResult(status='failed' if failure else status, reason=failure or reason,
                       bag=str(new_bag), source=str(bag), into=into,
                       steps=int(summary.get('steps', 0)), player=summary, counts=counts,
                       comparison=comparison, files=files)
    (plan.base / 'replay.json').write_text(json.dumps(res.to_json(), indent=1, default=str))
    if failure:
        raise ReplayError(failure, res)
    return res


def _recorded_sets(bag, into: str, apply: bool, run_dir: Path, say) -> str:
    """The recording's parameter sets of the controller ``into`` as a schedule file for it
    (its path), when the replay runs it with the recorded parameters (``apply``); else ''
    (said when there are sets it will not apply)."""
    from virtual_cavity.sim.recording import parameter_changes  # local: start-up
    sets = parameter_changes(bag).get(into, [])
    if not sets:
        return ''
    what = '; '.join(f'step {k}: ' + ', '.join(f'{n} = {v!r}' for n, v in vals.items())
                     for k, vals in sets)
    if not apply:
        say(f'the recording has parameter sets of the {into} controller ({what}); not applied '
            '(--params / --set give the parameters)')
        return ''
    path = run_dir / f'parameter_schedule_{into}.json'
    path.write_text(json.dumps([[k, vals] for k, vals in sets]))
    say(f'applying the recorded parameter sets of the {into} controller: {what}')
    return str(path)


def compare_topic(recorded, replayed, topic: str) -> dict[str, object]:
    """The messages of ``topic`` in two bags, stamp by stamp: counts, stamps in both, how
    many payloads are byte-identical, the largest difference of x, y, z."""
    from virtual_cavity.storage.bag import read_raw_messages  # local: start-up

    a = {t: raw for _tp, _ty, t, raw in read_raw_messages(recorded, [topic])}
    b = {t: raw for _tp, _ty, t, raw in read_raw_messages(replayed, [topic])}
    common = sorted(set(a) & set(b))
    identical = sum(1 for t in common if a[t] == b[t])
    max_diff = 0.0
    for t in common:
        if a[t] != b[t]:
            xa, xb = decode_vector3_stamped(a[t])[3:], decode_vector3_stamped(b[t])[3:]
            max_diff = max(max_diff, max(abs(p - q) for p, q in zip(xa, xb)))
    return {'topic': topic, 'recorded': len(a), 'replayed': len(b), 'common_stamps': len(common),
            'identical': identical, 'all_identical': identical == len(a) == len(b),
            'max_abs_difference': max_diff}

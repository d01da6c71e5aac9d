"""What the three nodes share: parameter handling, stamps, and the controller node adapter.

Parameters: every node is created with ``automatically_declare_parameters_from_overrides``, so
whatever ``--params-file`` and ``-p name:=value`` give it is seen.  The node's own runtime
parameters (timeouts, ...) are taken out with their defaults; every other parameter goes to
:func:`virtual_cavity.sim.config.scenario_from_ros_params`, which validates the scenario in one
place (an unknown or invalid parameter stops the node with a message naming it).  Then every
parameter the node uses is declared with the value it uses and its descriptor, and a set is
applied (the live ones) or refused with the reason (:mod:`virtual_cavity.ros.parameters`).
"""
from __future__ import annotations

import array
import functools
import gc
import json
import time
from typing import Any
from collections.abc import Callable, Mapping

from geometry_msgs.msg import Vector3Stamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerGuardCondition
from std_msgs.msg import String

from virtual_cavity import paramspec as PS
from virtual_cavity.threads import fifo_threads, keep_off_realtime_cpu
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import AnswerCache, ts_ns_of
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.node_process import NodeError, after_imports, own_node, serve_parameters
from virtual_cavity.ros.parameters import SetGuard, declare_all, scenario_values
from virtual_cavity.ros.rclpy_private import wait_set
from virtual_cavity.sim import node_params as NP
from virtual_cavity.ros.service_poller import IdlePoller
from virtual_cavity.sim import param_info as PI
from virtual_cavity.sim.config import ConfigError, scenario_from_ros_params
from virtual_cavity.wire.cdr import Vector3StampedCodec
from virtual_cavity.wire.cdr import decode_vector3_stamped as decode_v3s

def plain(value: Any) -> Any:
    """ROS parameter value -> plain python (arrays become lists)."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    if hasattr(value, 'tolist'):
        return value.tolist()
    return value


def all_parameters(node: Node) -> dict[str, Any]:
    """Every declared parameter of ``node`` as {dotted name: plain value}."""
    return {name: plain(p.value) for name, p in node.get_parameters_by_prefix('').items()}


def take_own_parameters(node: Node, defaults: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split the node's parameters into (own runtime parameters with defaults, the rest).

    An own parameter given with a type other than its default's (e.g. an int where a float is
    expected) is converted when that is lossless, else :class:`NodeError`.
    """
    for name, default in defaults.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, default)
    params = all_parameters(node)
    own: dict[str, Any] = {}
    for name, default in defaults.items():
        v = params.pop(name)
        own[name] = _coerce(name, v, default)
    return own, params


def _coerce(name: str, v: Any, default: Any) -> Any:
    if isinstance(default, bool):
        if isinstance(v, bool):
            return v
    elif isinstance(default, float):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    elif isinstance(default, int):
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        if isinstance(v, float) and v.is_integer():
            return int(v)
    elif isinstance(default, str):
        if isinstance(v, str):
            return v
    elif isinstance(default, list):
        if isinstance(v, list):
            return v
        if isinstance(v, str):
            return [x.strip() for x in v.split(',') if x.strip()]
    raise NodeError(f'parameter {name!r}: expected {type(default).__name__}, got {v!r}')


class Waiter:
    """Wait for messages on a few subscriptions with one reusable rcl wait set.

    The pattern of ``rclpy.wait_for_message``: a wait set holding the subscriptions (and the
    SIGINT/SIGTERM guard condition), then ``take_message`` on the ready ones.  It avoids the
    executor's rebuilding of its wait set over every entity of the node at every wake-up,
    which is most of the CPU cost of a round trip in rclpy.  Messages are taken as serialized
    CDR bytes when the subscription was created with ``raw=True``.
    """

    def __init__(self, node: Node, subs):
        self.subs = list(subs)
        self.context = node.context
        self.sigint = SignalHandlerGuardCondition(context=self.context)
        self.sigint_handle = self.sigint.handle
        self.ws = wait_set(self.context, subscriptions=len(self.subs), guard_conditions=1)
        self.handles = [s.handle for s in self.subs]
        self.types = [s.msg_type for s in self.subs]
        self.raw = [bool(s.raw) for s in self.subs]
        self.index = {}
        for i, h in enumerate(self.handles):
            h.__enter__()
            self.index[h.pointer] = i
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            for h in self.handles:
                h.__exit__(None, None, None)
            self.sigint.destroy()

    def drain(self) -> None:
        """Take (and drop) every queued message of every subscription."""
        for i in range(len(self.subs)):
            while self.take(i) is not None:
                pass

    def linger(self, seconds: float) -> None:
        """Keep taking and dropping messages for ``seconds`` (a master stays up so that its
        last status reaches everyone); SIGINT/SIGTERM end it early."""
        t_end = time.monotonic() + seconds
        try:
            while time.monotonic() < t_end:
                self.wait(0.05)
                self.drain()
        except KeyboardInterrupt:
            pass

    def take(self, i: int):
        """Next message (or bytes) of subscription i, or None."""
        r = self.handles[i].take_message(self.types[i], self.raw[i])
        return None if r is None else r[0]

    def wait(self, timeout_s: float):
        """Block up to ``timeout_s``; return the indices of the ready subscriptions.

        Raises KeyboardInterrupt on SIGINT/SIGTERM (rclpy's signal handler) or shutdown.
        """
        ws = self.ws
        ws.clear_entities()
        for h in self.handles:
            ws.add_subscription(h)
        ws.add_guard_condition(self.sigint_handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        if ws.get_ready_entities('guard_condition'):
            raise KeyboardInterrupt
        ready = ws.get_ready_entities('subscription')
        if ready:
            index = self.index
            return [index[p] for p in ready]
        if not self.context.ok():
            raise KeyboardInterrupt
        return []


def missing_lockstep_peers(roles, pubs, reply_subs, contract=T) -> list:
    """What a time master still misses of its controllers: for each role a subscriber on its
    input topic and a publisher on its reply topic (``reply_subs[0]`` llrf, ``[1]`` tuner);
    ``contract``: the topics (a cavity's namespace: ``topics.in_namespace``)."""
    missing = []
    for role in roles:
        in_topic, out_topic, node_name = contract.ROLES[role]
        if pubs[in_topic].get_subscription_count() < 1:
            missing.append(f'no subscriber on {in_topic} ({node_name})')
        if reply_subs[0 if role == 'llrf' else 1].get_publisher_count() < 1:
            missing.append(f'no publisher on {out_topic} ({node_name})')
    return missing


def applied_text(changes: Mapping[str, Any], before: Mapping[str, Any], k: int,
                 ts_s: float) -> str:
    """The events topic's text of a set applied from step ``k``: ``parameters set: kp = 1e-06
    (was 2e-06); applied from step k=... (t = ... s)`` (what ``sim.recording.parameter_changes``
    reads back from a bag)."""
    parts = [f'{name} = {value!r} (was {before.get(name)!r})' for name, value in changes.items()]
    return (f'parameters set: {", ".join(parts)}; applied from step k={k} '
            f'(t = {k * ts_s:.9g} s)')


def scenario_of(node: Node, params: Mapping[str, Any], section: str):
    """The validated scenario from the node's non-runtime parameters (config errors -> NodeError)."""
    try:
        return scenario_from_ros_params(dict(params), f'{node.get_name()} parameters', section)
    except ConfigError as e:
        raise NodeError(f'invalid parameter: {e}') from None


class ControllerNode:
    """Adapter of a controller algorithm to the lockstep contract.

    It answers each input sample of its role (the LLRF every probe sample, the tuner the
    detuning samples with ``k % rate_divider == 0``) with ``compute(k, x, y, z)``, stamped as the
    sample; a repeated sample gets the previous answer (the algorithm is not stepped twice).
    No timer drives the control: a steady-clock timer only watches for the end of the run.
    With ``latest_only`` (the real-time mode) it answers only the newest of the samples queued
    when it wakes up.  It exits when the cavity node reports the end of the run on
    ``/cavity/status``, or when
    no sample arrived for ``idle_timeout_s`` (after the first one) or ``start_timeout_s``
    (before it; 0 = wait forever).

    ``node``: an rclpy node made by :func:`virtual_cavity.ros.node_process.early_node` before
    the controller package was imported (the node is then in the ROS graph while ``build``
    loads the kernels); its parameter services start at the end of ``__init__``, after its
    parameters are declared and its subscriptions and publishers exist.  Without it, the node
    is created here.
    """

    #: the node's own runtime parameters and their defaults (their declaration:
    #: virtual_cavity.sim.node_params.ControllerNodeParams)
    OWN = PS.defaults(NP.ControllerNodeParams)

    def __init__(self, role: str, node_name: str,
                 build: Callable[[Any], Callable[[int, float, float, float], tuple[float, float, float]]],
                 answers: Callable[[Any], Callable[[int], bool]] | None = None,
                 node: Node | None = None):
        self.role = role
        in_topic, out_topic, _ = T.ROLES[role]
        #: the rclpy node: ``node`` when given (made by node_process.early_node before the
        #: imports, its parameter services started here once every parameter is declared)
        self.node = node if node is not None else own_node(
            Node(node_name, automatically_declare_parameters_from_overrides=True))
        own, rest = take_own_parameters(self.node, self.OWN)
        why = PS.outside(NP.ControllerNodeParams, own)
        if why:
            raise NodeError(why)
        self.idle_timeout_s = own['idle_timeout_s']
        self.start_timeout_s = own['start_timeout_s']
        #: answer only the newest of the samples that have queued up (the real-time mode: an
        #: old sample's answer would only be overtaken); the others are counted as skipped
        self.latest_only = bool(own['latest_only'])
        #: SCHED_FIFO priority of every thread of the node during :meth:`spin` (0: not asked;
        #: the real-time mode: one below the cavity node's loop, on the other CPU)
        self.rt_priority = int(own['rt_priority'])
        self.skipped = 0
        self.scenario = scenario_of(self.node, rest, node_name)
        self.ts_s = self.scenario.plant.ts_s
        try:
            self.ts_ns = ts_ns_of(self.ts_s)
        except ValueError as e:
            raise NodeError(str(e)) from None
        self.compute = build(self.scenario)
        after_imports()        # build() loaded the kernels, numpy and scipy: one BLAS thread
        self.answers = answers(self.scenario) if answers is not None else None
        self.node_name = node_name
        #: (scenario, {name: (old, new)}) of an accepted ``ros2 param set``, applied before the
        #: next new sample is computed; the applications so far (name, value, step)
        self.pending = None
        self.applied: list[tuple[str, Any, int]] = []
        self._declare_parameters(own)
        #: [(k, {name: value})]: sets applied from step k (a replay of a recording with sets)
        self.schedule = self._load_schedule(own['parameter_schedule_file'])
        self.cache = AnswerCache()
        self.n_in = self._n_seen = 0
        self.bad_stamps = 0
        self.answered = 0
        self.done = ''
        self.t_last = None
        self.t_start = time.monotonic()

        q = Q.sample_qos()
        self.out_topic = out_topic
        self.frame_id = T.FRAME_IDS[out_topic]
        # relative names: the contract's topics in the node's namespace (the names themselves
        # in the root namespace; a cryomodule's cavity: /cm1/cav3/..., topics.Namespaced)
        self.pub = self.node.create_publisher(Vector3Stamped, T.relative(out_topic), q)
        self.publish = self.pub.publish
        self.encode = Vector3StampedCodec(self.frame_id).encode
        self.sample_sub = self.node.create_subscription(
            Vector3Stamped, T.relative(in_topic), self._on_sample,
            Q.realtime_reader_qos() if self.latest_only else q, raw=True)
        #: the subscriptions the sample loop waits on ([0] the samples) and their handlers
        self.hot = [self.sample_sub]
        self.handlers = [self._on_sample]
        self.status_sub = self.node.create_subscription(String, T.relative(T.STATUS),
                                                        self._on_status,
                                                        Q.status_qos())
        # events of the algorithm (``compute.events``: texts, e.g. the LLRF's quench detector)
        self.events = getattr(self.compute, 'events', None)
        self.events_pub = self.node.create_publisher(String, T.relative(T.EVENTS[role]),
                                                     Q.status_qos())
        self.String = String
        if node is not None:   # every parameter declared: ros2 param may ask from now on
            serve_parameters(self.node)
        self.node.get_logger().info(
            f'{role} controller ready: {self.sample_sub.topic_name} -> {self.pub.topic_name}, '
            f'scenario {self.scenario.name!r}')

    # --- parameters ----------------------------------------------------------------------

    def _declare_parameters(self, own: Mapping[str, Any]) -> None:
        """Declare every parameter the node uses (descriptors) and guard ``ros2 param set``."""
        section = self.node_name
        self.values = scenario_values(self.scenario, section)
        values = dict(self.values)
        values.update(own)

        def infos(name):
            if name in self.OWN:
                return PI.info('controller', name)
            return PI.info(section, name) or PI.info('/**', name)

        declare_all(self.node, values, infos, NodeError)
        live = tuple(getattr(self.compute, 'live', ()))
        fixed = [n for n in values if n not in live]
        unused = [n for n in PI.live_names(section) if n not in live]
        self.node.add_on_set_parameters_callback(SetGuard(
            section, fixed, live, self._on_set_live,
            how_to_change=(f'give another value at the start (vcav run ... --set '
                           f'{section}.NAME=VALUE)'),
            unused={n: f"not used by this node's algorithm ({self.scenario_algorithm()})"
                    for n in unused}))

    def scenario_algorithm(self) -> str:
        c = self.scenario.llrf if self.role == 'llrf' else self.scenario.tuner
        ff = getattr(c, 'feedforward', None)
        return c.algorithm + (f' + {ff}' if ff and ff != 'none' else '')

    def _on_set_live(self, params) -> str:
        """Validate a set of live parameters with the whole scenario; '' = accepted (applied
        before the next new sample), else the reason."""
        current = all_parameters(self.node)
        for name in self.OWN:
            current.pop(name, None)
        changes = {}
        for p in params:
            current[p.name] = plain(p.value)
            changes[p.name] = plain(p.value)
        try:
            sc2 = scenario_from_ros_params(current, f'{self.node_name} (ros2 param set)',
                                           self.node_name)
        except ConfigError as e:
            return str(e)
        if self.pending is not None:           # two sets before a step: both are applied
            changes = {**self.pending[1], **changes}
        self.pending = (sc2, changes)
        return ''

    def _load_schedule(self, path: str) -> list:
        """The sets of ``parameter_schedule_file`` (JSON: [[k, {name: value}], ...])."""
        if not path:
            return []
        where = f"parameter 'parameter_schedule_file' = {path!r}"
        try:
            doc = json.loads(open(path).read())
            sched = sorted((int(k), dict(v)) for k, v in doc)
        except (OSError, ValueError, TypeError) as e:
            raise NodeError(f'{where}: {e}') from None
        live = set(getattr(self.compute, 'live', ()))
        for k, values in sched:
            bad = [n for n in values if n not in live]
            if bad or k < 0:
                raise NodeError(f'{where}: step {k}: {", ".join(bad) or "negative step"}: '
                                f'not a live parameter of this node ({", ".join(sorted(live))})')
        return sched

    def _scheduled(self, k: int) -> None:
        """Set the scheduled parameters of step k (as ``ros2 param set`` would: validated,
        then applied from this step)."""
        while self.schedule and self.schedule[0][0] <= k:
            _k, values = self.schedule.pop(0)
            params = [Parameter(n, value=float(v) if isinstance(self.values.get(n), float)
                                and isinstance(v, int) else v) for n, v in values.items()]
            for r in self.node.set_parameters(params):
                if not r.successful:
                    raise NodeError(f'parameter_schedule_file: step {_k}: {r.reason}')

    def _apply_pending(self, k: int) -> None:
        """Apply the accepted set from step k (a step boundary) and say so on the events
        topic (the cavity node records it in its bag) and in the log."""
        sc2, changes = self.pending
        self.pending = None
        self.compute.retune(sc2)
        self.scenario = sc2
        text = applied_text(changes, self.values, k, self.ts_s)
        for name, value in changes.items():
            self.values[name] = value
            self.applied.append((name, value, k))
        self.events_pub.publish(self.String(data=text))
        self.node.get_logger().info(text)

    # --- extra inputs --------------------------------------------------------------------

    def add_input(self, topic: str, handler: Callable[[bytes], None]) -> None:
        """Also wait on ``topic`` (Vector3Stamped, the samples' QoS) in the sample loop and
        call ``handler`` with each message's serialized CDR bytes; a message counts as traffic
        for ``idle_timeout_s`` as a sample does.  Call it before :meth:`spin`.

        The node itself uses none: it is for a program that runs this node with another
        input beside the lockstep (e.g. a benchmark's echo).
        """
        def counted(data: bytes) -> None:
            self.n_in += 1
            handler(data)

        self.hot.append(self.node.create_subscription(Vector3Stamped, topic, counted,
                                                      Q.sample_qos(), raw=True))
        self.handlers.append(counted)

    # --- callbacks -----------------------------------------------------------------------

    def _on_sample(self, data: bytes) -> None:
        """Answer one input sample (serialized CDR bytes of Vector3Stamped)."""
        self.n_in += 1
        try:
            sec, nanosec, _frame, x, y, z = decode_v3s(data)
        except ValueError as e:
            self._bad(f'ignoring an undecodable sample: {e}')
            return
        ns = sec * 1_000_000_000 + nanosec
        k, rem = divmod(ns, self.ts_ns)
        if rem or ns < 0:
            self._bad(f'ignoring a sample stamped {ns} ns: not a multiple of Ts = {self.ts_ns} ns')
            return
        if self.answers is not None and not self.answers(k):
            return
        cache = self.cache
        last = cache.last_stamp
        if last is not None and ns <= last:
            if ns < last:          # older than the last answered sample: ignore
                cache.stale += 1
                return
            cache.repeats += 1     # repeated sample: the same answer, no new step
            reply = cache.last_reply
        else:
            if self.schedule and self.schedule[0][0] <= k:
                self._scheduled(k)
            if self.pending is not None:
                self._apply_pending(k)
            reply = self.compute(k, x, y, z)
            cache.last_stamp, cache.last_reply = ns, reply
            self.answered += 1
            if self.events:
                for text in self.events:
                    self.events_pub.publish(self.String(data=text))
                    self.node.get_logger().warning(text)
                self.events.clear()
        self.publish(self.encode(sec, nanosec, *reply))

    def _bad(self, text: str) -> None:
        self.bad_stamps += 1
        if self.bad_stamps <= 5:
            self.node.get_logger().warning(text)

    def _on_status(self, msg) -> None:
        if msg.data.startswith(T.STATUS_FINISHED_PREFIX):
            self.done = f'the cavity node reported: {msg.data}'

    def _watch(self) -> None:
        now = time.monotonic()
        if self.n_in != self._n_seen:       # something arrived since the last look
            self._n_seen = self.n_in
            self.t_last = now
            return
        if self.t_last is not None:
            if self.idle_timeout_s > 0 and now - self.t_last > self.idle_timeout_s:
                self.done = (f'no sample for {self.idle_timeout_s:g} s '
                             '(idle_timeout_s): the cavity node is gone')
        elif self.start_timeout_s > 0 and now - self.t_start > self.start_timeout_s:
            self.done = (f'no sample within {self.start_timeout_s:g} s (start_timeout_s): '
                         'no cavity node')

    # --- main loop -----------------------------------------------------------------------

    def spin(self, housekeeping_s: float = 0.2) -> int:
        """Answer samples until the end of the run (:func:`spin_controllers` of this node
        alone)."""
        return spin_controllers([self], housekeeping_s)

    def log_end(self, cpu_s: float) -> None:
        """The node's last log line: why it stops, what it answered, the CPU time."""
        self.node.get_logger().info(
            f'stopping: {self.done or "shutdown"}; answered {self.answered} samples, '
            f'{self.cache.repeats} repeated, {self.cache.stale} stale, '
            f'{self.bad_stamps} bad stamps'
            + (f', {self.skipped} skipped (latest_only)' if self.latest_only else '')
            + f'; cpu {cpu_s:.2f} s')

    def _housekeeping(self, ex) -> Callable[[], None]:
        """What serves the rest of the node now and then in :func:`spin_controllers`: the
        executor ``ex`` (four ``spin_once``), or with ``latest_only`` or ``ex`` None an
        :class:`~virtual_cavity.ros.service_poller.IdlePoller` (see there)."""
        if self.latest_only or ex is None:
            poller = IdlePoller(self.node, [(self.status_sub, self._on_status)])
            house = functools.partial(poller.poll, force=True)
            house.close = poller.close
            return house

        def spin_four() -> None:
            for _ in range(4):   # status, /clock (depth 1), parameter services
                ex.spin_once(timeout_sec=0)
        return spin_four


def spin_controllers(ctrls, housekeeping_s: float = 0.2) -> int:
    """Answer the samples of every controller of ``ctrls`` (:class:`ControllerNode`, each its
    rclpy node) in one loop until each one's run has ended; 130 when interrupted, else 0.

    The samples (and the inputs of :meth:`ControllerNode.add_input`) are taken by one
    :class:`Waiter` on every controller's subscriptions; every ``housekeeping_s`` the rest of
    each node is served without blocking (status, parameter services), one controller per
    turn (N controllers: a turn every ``housekeeping_s`` / N; one round of all 16 of a
    cryomodule at once took 0.3 ms, a stall of the samples): one controller alone by an
    executor (four ``spin_once``), several (one process serving many cavities:
    :mod:`virtual_cavity.ros.cryomodule_controllers`) or a ``latest_only`` one by an
    :class:`~virtual_cavity.ros.service_poller.IdlePoller` each (an executor's ``spin_once``
    rebuilds its wait set over every entity of every node it holds).  Both paths call the same
    callbacks.  With ``latest_only`` (the real-time mode) a controller answers only the newest
    of its queued samples: four ``spin_once`` of the executor took 1.6 ms every 0.2 s here,
    during which the samples of a 1 kHz tuner went unanswered.
    """
    ctrls = list(ctrls)
    ex = SingleThreadedExecutor() if len(ctrls) == 1 else None
    if ex is not None:
        ex.add_node(ctrls[0].node)
    owner, handlers, newest = [], [], []
    for c in ctrls:
        for j, h in enumerate(c.handlers):
            owner.append(c)
            handlers.append(h)
            newest.append(c.latest_only and j == 0)    # [0]: the controller's samples
    waiter = Waiter(ctrls[0].node, [s for c in ctrls for s in c.hot])
    houses = [c._housekeeping(ex) for c in ctrls]
    take, wait = waiter.take, waiter.wait
    t_house, turn = 0.0, 0
    cpu0 = time.process_time()
    gc.disable()   # the sample path makes no reference cycles; no collector pauses
    log = ctrls[0].node.get_logger()
    if any(c.latest_only for c in ctrls):   # a real-time run: the cavity loop owns its CPU
        log.info(f'real-time run: this node on {keep_off_realtime_cpu()}')
    prio = max(c.rt_priority for c in ctrls)
    if prio > 0:   # its DDS threads too: an ordinary process delays none
        log.info(f'scheduling: {fifo_threads(prio, skip_self=False)}')
    try:
        while not all(c.done for c in ctrls):
            for i in wait(housekeeping_s / len(ctrls)):
                data = take(i)
                if newest[i] and data is not None:
                    while True:            # the newest sample of the queue
                        newer = take(i)
                        if newer is None:
                            break
                        owner[i].skipped += 1
                        data = newer
                if data is not None:
                    handlers[i](data)
            now = time.monotonic()
            if now >= t_house:          # one controller per turn: each every housekeeping_s
                t_house = now + housekeeping_s / len(ctrls)
                houses[turn]()
                ctrls[turn]._watch()
                turn = (turn + 1) % len(ctrls)
    except (KeyboardInterrupt, ExternalShutdownException):
        for c in ctrls:
            c.done = c.done or 'interrupted'
        return 130
    finally:
        gc.enable()
        cpu_s = time.process_time() - cpu0
        for c in ctrls:
            c.log_end(cpu_s)
        waiter.close()
        for house in houses:
            getattr(house, 'close', lambda: None)()
        if ex is not None:
            ex.remove_node(ctrls[0].node)
            ex.shutdown(0)
    return 0

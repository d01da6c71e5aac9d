"""What the three nodes share: parameter handling, stamps, and the controller node adapter.

Parameters: every node is created with ``automatically_declare_parameters_from_overrides``, so
whatever ``--params-file`` and ``-p name:=value`` give it is declared.  The node's own runtime
parameters (timeouts, ...) are taken out with their defaults; every other parameter goes to
:func:`virtual_cavity.config.scenario_from_ros_params`, which validates the scenario in one
place (an unknown or invalid parameter stops the node with a message naming it).
"""
from __future__ import annotations

import array
import sys
import time
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from . import topics as T
from .lockstep import AnswerCache, join_ns, step_of_stamp, ts_ns_of

#: exit code of a node that stops on an error (bad parameters, timeout, lost peer)
EXIT_ERROR = 2


class NodeError(RuntimeError):
    """A node cannot go on; the message says why (printed, exit code EXIT_ERROR)."""


def plain(value: Any) -> Any:
    """ROS parameter value -> plain python (arrays become lists)."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    if hasattr(value, 'tolist'):
        return value.tolist()
    return value


def all_parameters(node: Node) -> Dict[str, Any]:
    """Every declared parameter of ``node`` as {dotted name: plain value}."""
    return {name: plain(p.value) for name, p in node.get_parameters_by_prefix('').items()}


def take_own_parameters(node: Node, defaults: Mapping[str, Any]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """Split the node's parameters into (own runtime parameters with defaults, the rest).

    An own parameter given with a type other than its default's (e.g. an int where a float is
    expected) is converted when that is lossless, else :class:`NodeError`.
    """
    for name, default in defaults.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, default)
    params = all_parameters(node)
    own: Dict[str, Any] = {}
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


def stamp_to_ns(stamp) -> int:
    return join_ns(stamp.sec, stamp.nanosec)


def set_stamp(stamp, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)


def steady_clock() -> Clock:
    return Clock(clock_type=ClockType.STEADY_TIME)


def run_main(factory: Callable[[Optional[list]], int], args=None) -> int:
    """Run a node's body with rclpy set up and torn down; map errors to exit codes."""
    argv = sys.argv if args is None else args
    if any(a in ('-h', '--help') for a in argv[1:]) and '--ros-args' not in argv[1:2]:
        print(factory.__doc__ or '')
        return 0
    rclpy.init(args=argv)
    try:
        return factory(argv)
    except NodeError as e:
        print(f'error: {e}', file=sys.stderr, flush=True)
        return EXIT_ERROR
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        try:
            rclpy.try_shutdown()
        except Exception:  # noqa: BLE001 - already shut down by a signal
            pass


def scenario_of(node: Node, params: Mapping[str, Any], section: str):
    """The validated scenario from the node's non-runtime parameters (config errors -> NodeError)."""
    from .config import ConfigError, scenario_from_ros_params

    try:
        return scenario_from_ros_params(dict(params), f'{node.get_name()} parameters', section)
    except ConfigError as e:
        raise NodeError(f'invalid parameter: {e}') from None


class ControllerNode:
    """Adapter of a controller algorithm to the lockstep contract.

    It answers each input sample of its role (the LLRF every probe sample, the tuner the
    detuning samples with ``k % rate_divider == 0``) with ``compute(k, msg)``, stamped as the
    sample; a repeated sample gets the previous answer (the algorithm is not stepped twice).
    No timer drives the control: a steady-clock timer only watches for the end of the run.
    It exits when the cavity node reports the end of the run on ``/cavity/status``, or when
    no sample arrived for ``idle_timeout_s`` (after the first one) or ``start_timeout_s``
    (before it; 0 = wait forever).
    """

    OWN = {'idle_timeout_s': 10.0, 'start_timeout_s': 0.0}

    def __init__(self, role: str, node_name: str,
                 build: Callable[[Any], Callable[[int, Any], Tuple[float, float, float]]],
                 answers: Callable[[Any], Callable[[int], bool]] = lambda sc: (lambda k: True)):
        self.role = role
        in_topic, out_topic, _ = T.ROLES[role]
        self.node = Node(node_name, automatically_declare_parameters_from_overrides=True)
        own, rest = take_own_parameters(self.node, self.OWN)
        self.idle_timeout_s = own['idle_timeout_s']
        self.start_timeout_s = own['start_timeout_s']
        self.scenario = scenario_of(self.node, rest, node_name)
        self.ts_s = self.scenario.plant.ts_s
        try:
            self.ts_ns = ts_ns_of(self.ts_s)
        except ValueError as e:
            raise NodeError(str(e)) from None
        self.compute = build(self.scenario)
        self.answers = answers(self.scenario)
        self.cache = AnswerCache()
        self.bad_stamps = 0
        self.answered = 0
        self.done = ''
        self.t_last = None
        self.t_start = time.monotonic()

        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import String

        q = T.sample_qos()
        self.out_topic = out_topic
        self.pub = self.node.create_publisher(Vector3Stamped, out_topic, q)
        self.pong = self.node.create_publisher(Vector3Stamped, T.PONG, q)
        self.out = Vector3Stamped()
        self.out.header.frame_id = T.FRAME_IDS[out_topic]
        self.node.create_subscription(Vector3Stamped, in_topic, self._on_sample, q)
        self.node.create_subscription(Vector3Stamped, T.PING, self._on_ping, q)
        self.node.create_subscription(String, T.STATUS, self._on_status, T.status_qos())
        self.node.create_timer(0.25, self._watch, clock=steady_clock())
        self.node.get_logger().info(
            f'{role} controller ready: {in_topic} -> {out_topic}, scenario {self.scenario.name!r}')

    # --- callbacks -----------------------------------------------------------------------

    def _on_sample(self, msg) -> None:
        self.t_last = time.monotonic()
        ns = stamp_to_ns(msg.header.stamp)
        k = step_of_stamp(ns, self.ts_ns)
        if k is None:
            self.bad_stamps += 1
            if self.bad_stamps <= 5:
                self.node.get_logger().warning(
                    f'ignoring a sample stamped {ns} ns: not a multiple of Ts = {self.ts_ns} ns')
            return
        if not self.answers(k):
            return
        reply, fresh = self.cache.answer(ns, lambda: self.compute(k, msg))
        if reply is None:
            return
        out = self.out
        out.header.stamp = msg.header.stamp
        v = out.vector
        v.x, v.y, v.z = reply
        self.pub.publish(out)
        self.answered += fresh

    def _on_ping(self, msg) -> None:
        if msg.header.frame_id == self.role:
            self.pong.publish(msg)

    def _on_status(self, msg) -> None:
        if msg.data.startswith(T.STATUS_FINISHED_PREFIX):
            self.done = f'the cavity node reported: {msg.data}'

    def _watch(self) -> None:
        now = time.monotonic()
        if self.t_last is not None:
            if self.idle_timeout_s > 0 and now - self.t_last > self.idle_timeout_s:
                self.done = (f'no sample for {self.idle_timeout_s:g} s '
                             '(idle_timeout_s): the cavity node is gone')
        elif self.start_timeout_s > 0 and now - self.t_start > self.start_timeout_s:
            self.done = (f'no sample within {self.start_timeout_s:g} s (start_timeout_s): '
                         'no cavity node')

    # --- main loop -----------------------------------------------------------------------

    def spin(self) -> int:
        ex = SingleThreadedExecutor()
        ex.add_node(self.node)
        try:
            while not self.done:
                ex.spin_once()
        finally:
            self.node.get_logger().info(
                f'stopping: {self.done or "shutdown"}; answered {self.answered} samples, '
                f'{self.cache.repeats} repeated, {self.cache.stale} stale, '
                f'{self.bad_stamps} bad stamps')
            ex.remove_node(self.node)
            self.node.destroy_node()
        return 0

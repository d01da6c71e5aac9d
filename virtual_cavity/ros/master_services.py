"""What a time master (the cavity node, the player node; the recorder node too) serves beside
its loop: its parameters (declared
with descriptors, every set refused with the reason: the plant and the run are built from
them), its parameter services during the run (:class:`~virtual_cavity.ros.service_poller.IdlePoller`,
called from the lockstep's wait loop), and, when it records, the parameter changes of the
other nodes into its bag: ``/parameter_events`` (rcl_interfaces/msg/ParameterEvent, the
events with changed parameters, as rclpy publishes them for every ``ros2 param set`` that a
node accepts) and the controllers' ``/llrf/events`` and ``/tuner/events`` (std_msgs/String:
which parameters were applied from which step, a quench detected), each logged at the
simulated time of the step the master was at when it took the message.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from rcl_interfaces.msg import ParameterEvent
from rclpy.qos import qos_profile_parameter_events
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from virtual_cavity.lockstep import topics as T
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.parameters import SetGuard, declare_all
from virtual_cavity.ros.service_poller import IdlePoller
from virtual_cavity.sim import param_info as PI

#: how often the lockstep serves the parameter services (and takes the events) at most [s]
IDLE_PERIOD_S = 0.05


class MasterServices:
    """Parameters, parameter services and event recording of the time master ``node``."""

    def __init__(self, node, node_name: str, values: Mapping[str, Any], own_names,
                 bag=None, ts_ns: int = 0, error_cls=ValueError,
                 period_s: float = IDLE_PERIOD_S, also_fixed=(), own_info=None,
                 live_values=None, apply=None):
        """``values``: the parameters to declare (the node's runtime ones, ``own_names``,
        described by param_info's table of ``node_name``, and the shared ones); ``also_fixed``:
        other declared parameters a set is refused for too; ``own_info``: {name: ParamInfo}
        of own parameters that the table does not have (a subclass's, e.g. a benchmark's);
        ``live_values``: parameters of the ``llrf_node`` section declared too and set live
        (the real-time mode's RF loop), handed to ``apply`` (``SetGuard``'s: '' = accepted)."""
        own_names = set(own_names)
        own_info = dict(own_info or {})
        live_values = dict(live_values or {})

        def infos(name):
            if name in own_names:
                return own_info.get(name) or PI.info(node_name, name)
            if name in live_values:
                return PI.info('llrf_node', name)
            return PI.info('/**', name)

        declare_all(node, {**values, **live_values}, infos, error_cls)
        node.add_on_set_parameters_callback(SetGuard(
            node_name, fixed=list(values) + list(also_fixed), live=list(live_values),
            apply=apply,
            how_to_change='give another value at the start (vcav run --set ..., or the '
                          "node's --params-file / -p)"))
        self.bag = bag
        self.ts_ns = int(ts_ns)
        #: the step the lockstep is at (the log time of what is recorded now)
        self.k = 0
        self.recorded = 0
        subs = []
        if bag is not None:
            subs.append((node.create_subscription(ParameterEvent, T.PARAMETER_EVENTS,
                                                  lambda m: None, qos_profile_parameter_events),
                         self._on_parameter_event))
            for topic in T.EVENTS.values():
                subs.append((node.create_subscription(String, topic, lambda m: None,
                                                      Q.status_qos(), raw=True),
                             self._recorder(topic)))
        self.poller = IdlePoller(node, subs, period_s)

    def idle(self, k: int, now: float | None = None, force: bool = False) -> int:
        """Serve what is pending (at most every period_s unless ``force``); ``k`` = the step
        the lockstep is at.  Returns the number of service requests served."""
        self.k = k
        return self.poller.poll(now, force)

    def waiting(self, wait: Callable[[float], list], step_of: Callable[[], int]
                ) -> Callable[[float], list]:
        """``wait`` (a Waiter's: block up to t seconds, return the ready indices) that serves
        the services first when they are due and blocks at most ``period_s``, so that a
        lockstep calling it at every step, or for a long time, serves them every period_s
        (the callers wait in a loop to their own deadlines).  ``step_of()``: the step now."""
        poller = self.poller
        period = poller.period_s
        monotonic = time.monotonic

        def wait_serving(timeout_s: float) -> list:
            now = monotonic()
            if now >= poller.t_next:
                self.idle(step_of(), now)
            return wait(timeout_s if timeout_s < period else period)

        return wait_serving

    def serving(self, fn: Callable, step_of: Callable[[], int]) -> Callable:
        """``fn`` (e.g. a sleep) that serves the services first when they are due."""
        poller = self.poller
        monotonic = time.monotonic

        def fn_serving(*args):
            now = monotonic()
            if now >= poller.t_next:
                self.idle(step_of(), now)
            return fn(*args)

        return fn_serving

    def each_step(self, publish: Callable[[int], object]) -> Callable[[int], object]:
        """A step source's ``publish(k)`` that serves the services first when they are due: a
        run that never waits (no controller awaited, flat out) serves them too."""
        poller = self.poller
        monotonic = time.monotonic

        def publish_serving(k: int):
            now = monotonic()
            if now >= poller.t_next:
                self.idle(k, now)
            return publish(k)

        return publish_serving

    def _write(self, topic: str, data: bytes) -> None:
        bag = self.bag
        if bag is None or bag.writer.closed:
            return
        bag.write_message(topic, data, self.k * self.ts_ns)
        self.recorded += 1

    def _on_parameter_event(self, msg) -> None:
        if not msg.changed_parameters:      # declarations at start-up: not a change
            return
        self._write(T.PARAMETER_EVENTS, serialize_message(msg))

    def _recorder(self, topic: str) -> Callable[[bytes], None]:
        return lambda data: self._write(topic, data)

    def close(self) -> None:
        self.poller.close()

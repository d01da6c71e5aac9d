"""Serve a node's parameter services (and a few subscriptions) without an executor.

The cavity node's lockstep takes its reply messages through its own wait sets and never spins
an executor during a run, so ``ros2 param list /cavity_node`` would hang.  :class:`IdlePoller`
is what its wait loop calls now and then (``poll``, every ``period_s`` at most): one wait set
with the node's parameter services (``list_parameters``, ``get_parameters``, ...) and the
given subscriptions, a zero wait, and for each ready service: take the request, call the
service's own callback (rclpy's ``ParameterService``: the on-set callbacks of the node run as
they would under an executor), send the response.  A poll with nothing to do costs one wait
set wake-up (a few microseconds).
"""
from __future__ import annotations

import time
from collections.abc import Iterable

from virtual_cavity.ros.rclpy_private import wait_set

#: the parameter services rclpy creates for every node (rclpy.parameter_service)
PARAMETER_SERVICES = ('describe_parameters', 'get_parameters', 'get_parameter_types',
                      'list_parameters', 'set_parameters', 'set_parameters_atomically')


def parameter_services(node) -> list:
    """The parameter services of ``node`` (rclpy Service objects)."""
    base = node.get_fully_qualified_name().rstrip('/')
    names = {f'{base}/{s}' for s in PARAMETER_SERVICES} | {
        f'{node.get_name()}/{s}' for s in PARAMETER_SERVICES}
    return [s for s in node.services if s.srv_name in names or
            s.srv_name.lstrip('/') in {n.lstrip('/') for n in names}]


class IdlePoller:
    """Serve ``node``'s parameter services and take the messages of ``subscriptions`` (pairs of
    subscription and handler) when :meth:`poll` is called, at most every ``period_s``."""

    def __init__(self, node, subscriptions: Iterable[tuple] = (), period_s: float = 0.05):
        self.services = parameter_services(node)
        if len(self.services) != len(PARAMETER_SERVICES):
            raise RuntimeError(f'{node.get_name()}: found {len(self.services)} of the '
                               f'{len(PARAMETER_SERVICES)} parameter services')
        self.subs = [s for s, _ in subscriptions]
        self.handlers = [h for _, h in subscriptions]
        self.period_s = float(period_s)
        self.t_next = 0.0
        self.served = 0
        self.ws = wait_set(node.context, subscriptions=len(self.subs),
                           services=len(self.services))
        self._entered = []
        for e in self.services + self.subs:
            e.handle.__enter__()
            self._entered.append(e.handle)
        self._srv_by_ptr = {s.handle.pointer: s for s in self.services}
        self._sub_by_ptr = {s.handle.pointer: i for i, s in enumerate(self.subs)}

    def due(self, now: float | None = None) -> bool:
        return (time.monotonic() if now is None else now) >= self.t_next

    def poll(self, now: float | None = None, force: bool = False) -> int:
        """Serve what is pending (if ``period_s`` has passed since the last poll, or
        ``force``); returns the number of requests served."""
        now = time.monotonic() if now is None else now
        if not force and now < self.t_next:
            return 0
        self.t_next = now + self.period_s
        ws = self.ws
        ws.clear_entities()
        for s in self.subs:
            ws.add_subscription(s.handle)
        for s in self.services:
            ws.add_service(s.handle)
        ws.wait(0)
        n = 0
        for ptr in ws.get_ready_entities('subscription'):
            i = self._sub_by_ptr[ptr]
            sub, handler = self.subs[i], self.handlers[i]
            while True:
                r = sub.handle.take_message(sub.msg_type, sub.raw)
                if r is None:
                    break
                handler(r[0])
        for ptr in ws.get_ready_entities('service'):
            srv = self._srv_by_ptr[ptr]
            while True:
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
                if header is None:
                    break
                response = srv.callback(request, srv.srv_type.Response())
                srv.send_response(response, header)
                n += 1
        self.served += n
        return n

    def close(self) -> None:
        while self._entered:
            self._entered.pop().__exit__(None, None, None)


"""rclpy's private API, behind this one module.

The lockstep takes its messages through rcl wait sets of its own instead of an executor (the
executor rebuilds its wait set over every entity of the node at every wake-up: most of the CPU
cost of a round trip, docs/distributed.md).  rclpy has no public wait-set API, so this uses
``rclpy.impl.implementation_singleton.rclpy_implementation`` (the C extension ``_rclpy_pybind11``):

* ``WaitSet(n_subscriptions, n_guard_conditions, n_timers, n_clients, n_services, n_events,
  context_handle)`` with ``clear_entities``, ``add_subscription``, ``add_service``,
  ``add_guard_condition``, ``wait(timeout_ns)`` and ``get_ready_entities(kind)`` (the
  ``pointer`` of each ready entity's handle);
* the handles of subscriptions and services (``.handle``: ``pointer``, ``__enter__`` /
  ``__exit__``, ``take_message(msg_type, raw)``, ``service_take_request``, ``service_send_response``).

Checked against rclpy 7.1 (ROS 2 Jazzy); test/test_rclpy_private.py fails, naming what is gone,
when an rclpy release changes any of it.
"""
from __future__ import annotations

from rclpy.impl.implementation_singleton import rclpy_implementation as _impl

#: what this package uses of the WaitSet type
WAIT_SET_METHODS = ('clear_entities', 'add_subscription', 'add_service', 'add_guard_condition',
                    'wait', 'get_ready_entities')


def wait_set(context, subscriptions: int = 0, guard_conditions: int = 0,
             services: int = 0):
    """A wait set of the rcl context of ``context`` (an rclpy Context) with room for that many
    subscriptions, guard conditions and services (no timers, clients or events)."""
    return _impl.WaitSet(int(subscriptions), int(guard_conditions), 0, 0, int(services), 0,
                         context.handle)

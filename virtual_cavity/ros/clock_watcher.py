"""The ``/clock`` watcher process of :class:`virtual_cavity.orchestration.clock_watch.ClockProgress`.

``python -m virtual_cavity.ros.clock_watcher --topic /clock --poll-s 0.5`` subscribes to
``/clock`` (or ``/cavity/probe``) best effort with a depth of 1 (it never holds the publisher
up, and a slow reader only drops samples) and prints the newest stamp, in ns, at most every
``poll_s`` seconds; it ends on SIGINT/SIGTERM or when its parent is gone.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from virtual_cavity.lockstep import topics as T
from virtual_cavity.ros.qos import message_class

MODULE = 'virtual_cavity.ros.clock_watcher'
#: node name of the watcher (a leading underscore hides it from ``ros2 node list``)
NODE_NAME = '_vcav_progress'


def _stamp_ns(msg, topic: str) -> int:
    s = msg.clock if topic == T.CLOCK else msg.header.stamp
    return s.sec * 1_000_000_000 + s.nanosec


def main(argv: list[str] | None = None) -> int:
    """The watcher process: print the newest stamp of ``--topic`` [ns], one line per poll."""
    ap = argparse.ArgumentParser(prog=MODULE, description=__doc__.split('\n')[0])
    ap.add_argument('--topic', default=T.CLOCK, choices=(T.CLOCK, T.PROBE))
    ap.add_argument('--poll-s', type=float, default=0.5)
    args = ap.parse_args(argv)

    rclpy.init(args=[])     # its default handlers: SIGINT / SIGTERM shut the context down
    # no parameter services, no /rosout: the least discovery traffic beside the run
    node = rclpy.create_node(NODE_NAME, start_parameter_services=False, enable_rosout=False)
    latest = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)
    node.create_subscription(message_class(args.topic), args.topic, latest.append, qos)
    parent = os.getppid()
    shown = None
    try:
        while rclpy.ok() and os.getppid() == parent:
            rclpy.spin_once(node, timeout_sec=args.poll_s)
            if latest:
                t = _stamp_ns(latest[-1], args.topic)
                latest.clear()
                if t != shown:
                    print(t, flush=True)
                    shown = t
                time.sleep(args.poll_s)     # at most one message a poll reaches Python
    except (KeyboardInterrupt, ExternalShutdownException, BrokenPipeError):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())

#!/usr/bin/env python3
"""A third-party RF field controller for the virtual cavity, written against the topic contract.

Standalone rclpy: it imports nothing from the virtual_cavity package.  It replaces ``llrf_node``:

    .venv/bin/vcav run 5 --external llrf ...          # starts everything but the LLRF node, then waits
    .venv/bin/python examples/external_llrf_controller.py --ros-args -p setpoint_v:=9.0e6

Run it with a Python that has rclpy: the project's ``.venv/bin/python`` (its ROS 2 wheels), or
``python3`` of a sourced ROS 2 Jazzy install; a plain ``python`` without rclpy fails on
``import rclpy``.

The contract (see docs/distributed.md):
  in:  /cavity/probe  geometry_msgs/msg/Vector3Stamped   x = I, y = Q of the cavity voltage [V]
  out: /llrf/drive    geometry_msgs/msg/Vector3Stamped   x = I, y = Q of the drive [drive units],
                      header.stamp = the stamp of the probe sample it answers
  end: /cavity/status std_msgs/msg/String (transient local): 'finished ...' ends the run
  QoS: reliable, keep-last (depth 1000), volatile.
One answer per probe sample, stamp echoed; a probe sample that arrives again with the same stamp
(the cavity node re-publishes when an answer was lost at start-up) is answered with the same
drive, without stepping the controller again.

The controller is a plain discrete PI on I and Q (u = kp e + x, x += ki Ts e) towards a set
point of magnitude ``setpoint_v`` at phase 0, with Ts taken from the stamps.  The set point
rises from 0 over ``setpoint_ramp_s`` (default 0.1 s, a raised cosine, as the scenarios'
start-up: ``llrf_controller.setpoint``), so the start-up asks no more forward power than the
scenarios' does; ``setpoint_ramp_s:=0.0`` is a step.

Diagnostics (not part of the contract; the cavity node does not see them): every
``diagnostics_every`` samples (0 = never) its integrator state on
/external_llrf/integrator (Vector3Stamped, stamp = the sample's, x = I, y = Q [drive units]).
Record them with the run: ``vcav run 5 --external llrf --record-extra /external_llrf/integrator``.
"""
import math
import sys

import rclpy
from geometry_msgs.msg import Vector3Stamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

SAMPLE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


class ExternalPi(Node):
    def __init__(self):
        super().__init__('external_llrf_controller')
        self.setpoint_v = float(self.declare_parameter('setpoint_v', 9.0e6).value)
        self.kp = float(self.declare_parameter('kp', 1.0e-5).value)
        self.ki = float(self.declare_parameter('ki', 0.05).value)
        #: raised-cosine ramp of the set point from 0 [s], from the first probe sample (0 = step)
        self.setpoint_ramp_s = float(self.declare_parameter('setpoint_ramp_s', 0.1).value)
        self.t0_stamp = None     # (sec, nanosec) of the first probe sample
        #: exit when no probe sample came for this long after the first one [s]
        self.idle_timeout_s = float(self.declare_parameter('idle_timeout_s', 10.0).value)
        self.diagnostics_every = int(self.declare_parameter('diagnostics_every', 10).value)
        self.xi = self.xq = 0.0
        self.last_stamp = None   # (sec, nanosec) of the last sample answered
        self.last_drive = (0.0, 0.0)
        self.ts_s = None
        self.answered = 0
        self.finished = ''
        self.t_last = None
        self.pub = self.create_publisher(Vector3Stamped, '/llrf/drive', SAMPLE_QOS)
        self.create_subscription(Vector3Stamped, '/cavity/probe', self.on_probe, SAMPLE_QOS)
        self.create_subscription(String, '/cavity/status', self.on_status, STATUS_QOS)
        self.out = Vector3Stamped()
        self.out.header.frame_id = 'drive'
        self.diag_pub = self.create_publisher(Vector3Stamped, '/external_llrf/integrator',
                                              SAMPLE_QOS)
        self.diag = Vector3Stamped()
        self.diag.header.frame_id = 'integrator'
        self.get_logger().info(f'external PI ready: set point {self.setpoint_v:g} V, '
                               f'kp {self.kp:g}, ki {self.ki:g}, ramp '
                               f'{self.setpoint_ramp_s:g} s')

    def on_probe(self, msg: Vector3Stamped) -> None:
        self.t_last = _now()
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if self.last_stamp is not None and stamp <= self.last_stamp:
            if stamp == self.last_stamp:   # repeated sample: same answer, no new step
                self.send(msg, *self.last_drive)
            return
        if self.last_stamp is not None and self.ts_s is None:
            self.ts_s = ((stamp[0] - self.last_stamp[0]) * 1e9
                         + stamp[1] - self.last_stamp[1]) * 1e-9
        if self.t0_stamp is None:
            self.t0_stamp = stamp
        t_s = (stamp[0] - self.t0_stamp[0]) + (stamp[1] - self.t0_stamp[1]) * 1e-9
        ts = self.ts_s if self.ts_s is not None else 1e-5
        (u_i, u_q), (self.xi, self.xq) = pi_law(
            self.setpoint_v * ramp_fraction(t_s, self.setpoint_ramp_s), msg.vector.x,
            msg.vector.y, (self.xi, self.xq), self.kp, self.ki, ts)
        self.last_stamp, self.last_drive = stamp, (u_i, u_q)
        self.send(msg, u_i, u_q)
        if self.diagnostics_every and self.answered % self.diagnostics_every == 0:
            self.diag.header.stamp = msg.header.stamp
            self.diag.vector.x, self.diag.vector.y = float(self.xi), float(self.xq)
            self.diag_pub.publish(self.diag)
        self.answered += 1

    def send(self, probe: Vector3Stamped, u_i: float, u_q: float) -> None:
        self.out.header.stamp = probe.header.stamp
        self.out.vector.x = float(u_i)
        self.out.vector.y = float(u_q)
        self.pub.publish(self.out)

    def on_status(self, msg: String) -> None:
        if msg.data.startswith('finished'):
            self.finished = msg.data


def pi_law(r_i: float, y_i: float, y_q: float, x: tuple[float, float], kp: float, ki: float,
           ts_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """One step of the I/Q PI towards (r_i, 0): ``(drive (u_i, u_q), new integrator)``."""
    e_i, e_q = r_i - y_i, 0.0 - y_q
    u = (kp * e_i + x[0], kp * e_q + x[1])
    return u, (x[0] + ki * ts_s * e_i, x[1] + ki * ts_s * e_q)


def ramp_fraction(t_s: float, ramp_s: float) -> float:
    """The set point's fraction at ``t_s`` [s] of a raised-cosine ramp of ``ramp_s`` [s]."""
    if t_s <= 0.0:
        return 0.0 if ramp_s > 0.0 else 1.0
    if t_s >= ramp_s:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * t_s / ramp_s))


def _now() -> float:
    import time
    return time.monotonic()


def main(args=None) -> int:
    rclpy.init(args=args)
    node = ExternalPi()
    try:
        while rclpy.ok() and not node.finished:
            rclpy.spin_once(node, timeout_sec=0.5)
            if node.t_last is not None and _now() - node.t_last > node.idle_timeout_s:
                node.finished = f'no probe sample for {node.idle_timeout_s:g} s'
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    node.get_logger().info(f'stopping ({node.finished or "interrupted"}); '
                           f'answered {node.answered} samples')
    # Fast DDS 2.14 can livelock while destroying a participant just as a remote one leaves;
    # a C-level watchdog ends the process (exit code 1) if the teardown hangs
    import faulthandler
    faulthandler.dump_traceback_later(5.0, exit=True)
    node.destroy_node()
    rclpy.try_shutdown()
    faulthandler.cancel_dump_traceback_later()
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""The rclpy side of the topic contract: the QoS of each kind of topic and the message class of
each topic (virtual_cavity.lockstep.topics holds the names, types and depths, without rclpy)."""
from __future__ import annotations

from geometry_msgs.msg import Vector3Stamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String

from virtual_cavity.lockstep.topics import (CLOCK_TYPE, MONITOR_TYPE, QOS_DEPTH, TYPES,
                                            VECTOR3_STAMPED)


def sample_qos():
    """QoS of every sample topic: reliable, keep-last QOS_DEPTH, volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QOS_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def realtime_reader_qos():
    """QoS of the readers on the real-time mode's path (the tuner node's samples with
    ``latest_only``, the cavity node's answers): best effort, keep-last QOS_DEPTH, volatile.

    A best-effort reader matches the contract's reliable writers and takes what arrives,
    without waiting for a repair: with reliable readers a real-time run's tuner got no sample
    for 0.52 s after its first answer (which took 0.35 s while the samples queued), and then
    none for 2-3 ms now and then; a lost sample is only a missing answer there, which the
    run counts (``real_time.missing_by_cause``).
    """
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QOS_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def clock_qos():
    """QoS of /clock: as the sample topics (rclpy's own /clock subscription is best effort or
    reliable depending on the version; a reliable publisher serves both)."""
    return sample_qos()


def status_qos():
    """QoS of /cavity/status: reliable, transient local (latched), depth 1."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def ack_qos():
    """QoS of /recorder/ack: reliable, transient local (a late subscriber gets the last ack),
    depth 1 (only the newest ack matters)."""
    return status_qos()


#: the depth of the live view's queues: a reader that stalls loses the oldest, never waits
MONITOR_DEPTH = 100


def monitor_qos():
    """QoS of the publisher of ``/cavity/monitor``: reliable (it matches any reader),
    keep-last MONITOR_DEPTH (it never waits for a reader), volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=MONITOR_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def monitor_reader_qos():
    """QoS of a reader of ``/cavity/monitor`` (the epics_node): best effort, so that the time
    master never repairs a sample for it; keep-last MONITOR_DEPTH, volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=MONITOR_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def message_class(topic: str):
    """The Python message class of a topic of the contract, also in a cavity's namespace
    (``/cm1/cav3/llrf/events``: the contract's topic it ends with, the longest); KeyError for
    any other."""
    t = TYPES.get(topic)
    if t is None:
        ends = [name for name in TYPES if topic.endswith(name)]
        if not ends:
            raise KeyError(topic)
        t = TYPES[max(ends, key=len)]
    if t == VECTOR3_STAMPED:
        return Vector3Stamped
    if t == CLOCK_TYPE:
        return Clock
    if t == MONITOR_TYPE:
        return Float64MultiArray
    return String

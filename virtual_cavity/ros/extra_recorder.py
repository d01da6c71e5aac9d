"""The recorder of extra topics: what the time master does not see.

The cavity node (the time master) writes the run's own topics into the bag itself.  A topic
that only a foreign node publishes, for example the diagnostics of an external controller
(an observer's estimate, an integrator state), is recorded by ``recorder_node`` with the
parameter ``extra_topics`` (``vcav run ... --record-extra TOPIC ...``): it subscribes each
topic once it appears in the ROS graph, with the type and the reliability its publisher
offers, takes the messages as serialized CDR (no decode), and writes them into a bag of its
own, which the orchestrator adds to the run's bag as a second storage file
(:func:`virtual_cavity.storage.merge.add_storage_file`), so that every reader sees one bag.

Log time of a message: its ``header.stamp`` when the type starts with a ``std_msgs/Header``
(the simulated time of the sample it belongs to, as the run's own topics), else the latest
``/clock`` received (simulated time, as ``ros2 bag record --use-sim-time``; 0 before the
first).  The recording ends when no extra message has come for ``drain_s`` after the time
master's 'finished' status (at most :data:`DRAIN_CAP_S` after it), or on SIGINT/SIGTERM; the
bag is finalised in every case.
"""
from __future__ import annotations

import importlib
import signal
import time
from pathlib import Path

from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import uninstall_signal_handlers
from std_msgs.msg import String

from virtual_cavity.lockstep import topics as T
from virtual_cavity.ros import qos as Q
from virtual_cavity.storage.bag import BagError, BagWriter, qos_profile_yaml
from virtual_cavity.wire.cdr import STAMP_OFFSET, STAMP_STRUCT, stamp_ns

#: queue depth of an extra topic's subscription
DEPTH = 1000
#: how often the ROS graph is looked at for extra topics not subscribed yet [s]
DISCOVER_EVERY_S = 0.2
#: the longest the recording goes on after the time master's 'finished' [s] (a topic that never goes
#: quiet)
DRAIN_CAP_S = 10.0


def message_class_of_type(type_name: str):
    """The Python class of a ROS 2 message type 'pkg/msg/Name' (ImportError if unknown; the
    class of a topic of the contract is ``virtual_cavity.ros.qos.message_class(topic)``)."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def has_header(cls) -> bool:
    """Whether the message type's first field is a std_msgs/Header."""
    fields = list(cls.get_fields_and_field_types().values())
    return bool(fields) and fields[0] == 'std_msgs/Header'


class ExtraRecording:
    """Record ``topics`` (foreign topics) of a run into the bag directory ``bag_dir``.

    Build inside a node process after rclpy.init (``node``: its rclpy node), then :meth:`run`.
    ``error_cls``: the node's error (a bag directory that exists and is not empty).
    """

    def __init__(self, node, topics, bag_dir: str, engine: str, drain_s: float, error_cls,
                 ready_file: str = ''):
        self.node, self.log = node, node.get_logger()
        #: written once every extra topic is subscribed and matched with a publisher (the
        #: orchestrator starts the run after it, so that the first messages are not lost)
        self.ready_file = ready_file
        self._ready = False
        self.topics = list(dict.fromkeys(t for t in topics if t))
        self.drain_s = float(drain_s)
        try:
            self.writer = BagWriter(bag_dir, metadata={'engine': engine,
                                                       'recorded_by': 'recorder_node (extra topics)'})
        except BagError as e:
            raise error_cls(str(e)) from None
        self.subs: dict[str, object] = {}
        self.counts = {t: 0 for t in self.topics}
        self.clock_ns = 0
        self.finished_at: float | None = None
        self.t_last_msg = 0.0                 # monotonic time of the last extra message
        self.stop_signal = ''
        node.create_subscription(String, T.STATUS, self._on_status, Q.status_qos())
        node.create_subscription(Q.message_class(T.CLOCK), T.CLOCK, self._on_clock,
                                 Q.clock_qos())
        self.log.info(f'recording the extra topics {", ".join(self.topics)} into {bag_dir}')

    # ---- callbacks ----------------------------------------------------------------------
    def _on_status(self, msg) -> None:
        if msg.data.startswith('finished') and self.finished_at is None:
            self.finished_at = time.monotonic()

    def _on_clock(self, msg) -> None:
        self.clock_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec

    def _writer_of(self, topic: str, stamped: bool):
        write, counts = self.writer.write, self.counts
        stamp_end = STAMP_OFFSET + STAMP_STRUCT.size

        def on_message(data: bytes) -> None:
            if stamped and len(data) >= stamp_end:
                t = stamp_ns(data)
            else:
                t = self.clock_ns
            write(topic, data, t)
            counts[topic] += 1
            self.t_last_msg = time.monotonic()
        return on_message

    # ---- discovery ----------------------------------------------------------------------
    def subscribe_new(self) -> None:
        """Subscribe every extra topic that has appeared in the graph (type and reliability
        of its first publisher; keep-last DEPTH)."""
        missing = [t for t in self.topics if t not in self.subs]
        if not missing:
            return
        graph = dict(self.node.get_topic_names_and_types())
        for topic in missing:
            types = graph.get(topic)
            pubs = self.node.get_publishers_info_by_topic(topic) if types else []
            if not types or not pubs:
                continue
            type_name = types[0]
            try:
                cls = message_class_of_type(type_name)
            except (ImportError, AttributeError, ValueError):
                self.log.warning(f'{topic}: message type {type_name} is not installed here; '
                                 'not recorded')
                self.subs[topic] = None
                continue
            offered = pubs[0].qos_profile
            best_effort = offered.reliability == ReliabilityPolicy.BEST_EFFORT
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                             reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                                          else ReliabilityPolicy.RELIABLE),
                             durability=DurabilityPolicy.VOLATILE)
            self.writer.add_topic(topic, type_name, qos_profile_yaml(
                depth=DEPTH, reliability='best_effort' if best_effort else 'reliable'))
            self.subs[topic] = self.node.create_subscription(
                cls, topic, self._writer_of(topic, has_header(cls)), qos, raw=True)
            self.log.info(f'recording {topic} ({type_name}'
                          f'{", best effort" if best_effort else ""})')

    def check_ready(self) -> bool:
        """True (and the ready file written, once) when every extra topic is subscribed and
        matched with at least one publisher."""
        if not self._ready and all(self.subs.get(t) is not None
                                   and self.subs[t].get_publisher_count() >= 1
                                   for t in self.topics):
            self._ready = True
            self.log.info('every extra topic is subscribed and matched')
            if self.ready_file:
                Path(self.ready_file).write_text('ready\n')
        return self._ready

    # ---- the loop -----------------------------------------------------------------------
    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signal.Signals(signum).name

    def drained(self, now: float) -> bool:
        """After 'finished': no extra message for ``drain_s`` (the foreign node's last ones may
        come after the time master's end: beside two busy processes the last 7 of 200
        diagnostics came more than 0.1 s after it), or :data:`DRAIN_CAP_S` since 'finished'
        (a topic published for ever)."""
        return (now - max(self.finished_at, self.t_last_msg) >= self.drain_s
                or now - self.finished_at >= DRAIN_CAP_S)

    def take_queued(self, ex) -> None:
        """Take what has come and waits in the subscriptions (the executor takes one message
        a turn): until three turns in a row took no extra message."""
        idle = 0
        while idle < 3:
            before = sum(self.counts.values())
            ex.spin_once(timeout_sec=0.0)
            idle = idle + 1 if sum(self.counts.values()) == before else 0

    def run(self) -> int:
        """Record until no extra message for ``drain_s`` after 'finished' (exit 0;
        :meth:`drained`) or SIGINT/SIGTERM (130); the bag is finalised in both cases."""
        uninstall_signal_handlers()
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        ex = SingleThreadedExecutor()
        ex.add_node(self.node)
        t_discover = 0.0
        try:
            while not self.stop_signal:
                now = time.monotonic()
                if now >= t_discover:
                    self.subscribe_new()
                    self.check_ready()
                    t_discover = now + (DISCOVER_EVERY_S if self.finished_at is None else 1e9)
                if self.finished_at is not None and self.drained(now):
                    self.take_queued(ex)
                    break
                ex.spin_once(timeout_sec=0.05)
        finally:
            self.writer.close()
            ex.remove_node(self.node)
        never = [t for t in self.topics if self.subs.get(t) is None]
        self.log.info('extra topics recorded: ' + ', '.join(f'{t} {n}' for t, n in
                                                               self.counts.items())
                      + (f'; never published: {", ".join(never)}' if never else ''))
        return 130 if self.stop_signal else 0

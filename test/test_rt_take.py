"""virtual_cavity.ros.rt_take: the real-time loop's answers taken by compiled code (rcl's
``rcl_take_serialized_message`` through its address), against rclpy's own raw take; with rclpy,
own ROS_DOMAIN_ID 34, discovery on LOCALHOST, in this process (no node started)."""
import os
import time

import pytest

pytest.importorskip('rclpy')
pytestmark = pytest.mark.ros


def _wait(cond, timeout_s=20.0):
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, 'timed out'
        time.sleep(0.01)


def test_the_compiled_take_gives_every_message_in_order_as_rclpy_and_keeps_what_does_not_fit():
    os.environ['ROS_DOMAIN_ID'] = '34'
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy  # local: rclpy's context is set up by this test only
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node

    from virtual_cavity.ros import qos as Q
    from virtual_cavity.ros.rt_take import Inbox, Inboxes, take_symbols
    from virtual_cavity.wire.cdr import Vector3StampedCodec

    rclpy.init()
    node = Node('rt_take_test')
    boxes = []
    try:
        syms = take_symbols()
        assert syms is not None
        pubs = [node.create_publisher(Vector3Stamped, f'/rtt/a{i}', Q.sample_qos())
                for i in range(2)]
        subs = [node.create_subscription(Vector3Stamped, f'/rtt/a{i}', lambda m: None,
                                         Q.sample_qos(), raw=True) for i in range(2)]
        _wait(lambda: all(p.get_subscription_count() == 1 for p in pubs))
        boxes = [Inbox(s, syms, capacity=4) for s in subs]
        take = Inboxes(boxes)
        assert take() == 0 and boxes[0].take() is None          # nothing has come
        enc = [Vector3StampedCodec('piezo').encode, Vector3StampedCodec('a much longer frame').encode]
        sent = [[enc[i](j, 10 * j, 0.5 * j, -1.0, float(i)) for j in range(7)] for i in range(2)]
        for j in range(7):
            for i in range(2):
                pubs[i].publish(sent[i][j])

        def full():                     # the inboxes fill to their 4 records, no further
            held = take()
            assert held <= 8
            return held == 8
        _wait(full)
        got = [[], []]

        def drain():
            take()
            for i in range(2):
                while (raw := boxes[i].take()) is not None:
                    got[i].append(raw)
            return all(len(g) == 7 for g in got)
        _wait(drain)
        assert got == sent                                      # every one, in order, as sent
        assert [b.failed for b in boxes] == [0, 0]
        # the same bytes as rclpy's raw take of another subscription of the topic
        sub2 = node.create_subscription(Vector3Stamped, '/rtt/a0', lambda m: None,
                                        Q.sample_qos(), raw=True)
        _wait(lambda: pubs[0].get_subscription_count() == 2)
        pubs[0].publish(enc[0](9, 9, 3.25, 1e-300, -0.0))
        theirs = []
        _wait(lambda: (r := sub2.handle.take_message(Vector3Stamped, True)) is not None
              and not theirs.append(r[0]))
        got[0] = []
        _wait(lambda: drain() or len(got[0]) == 1)
        assert got[0] == theirs == [enc[0](9, 9, 3.25, 1e-300, -0.0)]
    finally:
        for b in boxes:
            b.close()
        node.destroy_node()
        rclpy.shutdown()


def test_a_message_longer_than_the_records_is_refused_naming_the_topic():
    from virtual_cavity.ros.rt_take import TK_COUNT, Inbox

    box = Inbox.__new__(Inbox)          # its records alone (no subscription)
    import numpy as np  # local: the records of the stand-in
    box.rec, box.lens, box.pos = np.zeros((2, 8), np.uint8), np.array([9, 0]), 0
    box.d = np.zeros(10, np.int64)
    box.d[TK_COUNT] = 1
    box.sub = type('S', (), {'topic_name': '/cm1/cav2/piezo'})()
    with pytest.raises(ValueError, match='/cm1/cav2/piezo: a message of 9 bytes'):
        box.take()

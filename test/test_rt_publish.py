"""Tests of virtual_cavity.ros.rt_publish: the real-time loop's publications from a thread that
never takes the GIL.

The queue's kernel without ROS; with rclpy (own ROS_DOMAIN_ID 220, discovery on LOCALHOST): the
thread publishes every message handed over, in order and byte for byte, while the test's own
thread holds the GIL (a switch interval of 10 s: nothing else could run Python meanwhile), and
the messages handed over by its C sender (the compiled call's way in) too.
"""
import ctypes
import os
import sys
import time

import numpy as np
import pytest

from virtual_cavity.ros.rt_publish import DROPPED, HEAD, SLOT_BYTES, TAIL, enqueue


def test_the_queue_keeps_the_order_and_counts_what_does_not_fit():
    hdr = np.zeros((4, 2), np.int64)
    data = np.zeros((4, SLOT_BYTES), np.uint8)
    ctl = np.zeros(8, np.int64)
    msgs = [np.arange(n, dtype=np.uint8) for n in (5, 60, 1, SLOT_BYTES)]
    assert [enqueue(hdr, data, ctl, i, m) for i, m in enumerate(msgs)] == [1, 1, 1, 1]
    assert enqueue(hdr, data, ctl, 0, msgs[0]) == 0              # full: dropped, counted
    assert ctl[HEAD] == 4 and ctl[DROPPED] == 1
    for i, m in enumerate(msgs):
        assert hdr[i, 0] == i and hdr[i, 1] == len(m)
        assert np.array_equal(data[i, :len(m)], m)
    ctl[TAIL] = 2                                              # two published: room for two
    assert enqueue(hdr, data, ctl, 3, msgs[1]) == 1
    assert hdr[0, 0] == 3 and ctl[HEAD] == 5                   # the ring wraps
    too_long = np.zeros(SLOT_BYTES + 1, np.uint8)
    assert enqueue(hdr, data, ctl, 0, too_long) == 0 and ctl[DROPPED] == 2


def test_the_thread_publishes_every_message_in_order_while_another_holds_the_gil():
    pytest.importorskip('rclpy')
    os.environ['ROS_DOMAIN_ID'] = '220'
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy  # local: a ROS 2 install (the test above runs without it)
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    from virtual_cavity.ros import qos as Q
    from virtual_cavity.ros.common_node import Waiter
    from virtual_cavity.ros.rt_publish import PublishQueue
    from virtual_cavity.wire.cdr import Vector3StampedCodec, encode_clock

    rclpy.init()
    node = Node('rt_publish_test')
    queue = None
    try:
        pubs = [node.create_publisher(Vector3Stamped, '/rtp/v', Q.sample_qos()),
                node.create_publisher(Clock, '/rtp/clock', Q.sample_qos())]
        subs = [node.create_subscription(Vector3Stamped, '/rtp/v', lambda m: None,
                                         Q.sample_qos(), raw=True),
                node.create_subscription(Clock, '/rtp/clock', lambda m: None, Q.sample_qos(),
                                         raw=True)]
        waiter = Waiter(node, subs)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and any(p.get_subscription_count() < 1 for p in pubs):
            waiter.wait(0.05)
        queue = PublishQueue(pubs, 1)
        assert queue.thread is not None, queue.mode
        enc = Vector3StampedCodec('piezo').encode
        n = 400
        sent = ([enc(1, i, 0.5 * i, -1.0, 2.0) for i in range(n)],
                [encode_clock(i, 7) for i in range(n)])
        send = queue.sender(0), queue.sender(1)
        got = ([], [])
        switch = sys.getswitchinterval()
        sys.setswitchinterval(10.0)
        try:
            for i in range(n):
                send[0](sent[0][i])
                send[1](sent[1][i])
            queue.flush()
            # this thread keeps the GIL (pure Python, no call that releases it) until the
            # queue's thread has published everything, or 20 s
            t_end = time.monotonic() + 20.0
            while queue.ctl[TAIL] < 2 * n and time.monotonic() < t_end:
                pass
            published_meanwhile = int(queue.ctl[TAIL])
        finally:
            sys.setswitchinterval(switch)
        assert published_meanwhile == 2 * n, queue.counts
        t_end = time.monotonic() + 30
        while (len(got[0]) < n or len(got[1]) < n) and time.monotonic() < t_end:
            for i in waiter.wait(0.2):
                while (data := waiter.take(i)) is not None:
                    got[i].append(bytes(data))
        assert got[0] == sent[0] and got[1] == sent[1]
        assert queue.counts == {'published': 2 * n, 'failed': 0, 'dropped': 0}
        # the C sender (what the block's compiled call is given): rcl_publish_serialized_
        # message's signature, the message queued for its publisher and the thread woken
        table, fn = queue.c_sender(0)
        c_send = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int64, ctypes.c_void_p,
                                  ctypes.c_void_p)(fn)
        later = [enc(2, i, -0.25 * i, 3.0, 0.0) for i in range(50)]
        for m in later:
            buf = ctypes.create_string_buffer(m, len(m))
            words = (ctypes.c_int64 * 8)(ctypes.addressof(buf), len(m), len(m))
            assert c_send(table, ctypes.addressof(words), None) == 0
        more = []
        t_end = time.monotonic() + 30
        while len(more) < len(later) and time.monotonic() < t_end:
            if 0 in waiter.wait(0.2):
                while (data := waiter.take(0)) is not None:
                    more.append(bytes(data))
        assert more == later
        assert queue.counts == {'published': 2 * n + 50, 'failed': 0, 'dropped': 0}
        waiter.close()
        queue.close()
        assert not queue.thread.is_alive()
    finally:
        if queue is not None:
            queue.close()
        node.destroy_node()
        rclpy.shutdown()

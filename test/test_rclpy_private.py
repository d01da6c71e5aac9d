"""rclpy's private API (virtual_cavity/ros/rclpy_private.py) as this package uses it: fails
loudly, naming what changed, when an rclpy release changes it."""
import os
import time

import pytest

rclpy = pytest.importorskip('rclpy')

pytestmark = pytest.mark.ros


def test_the_private_wait_set_api_is_there_and_works():
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl

    from virtual_cavity.ros import qos as Q
    from virtual_cavity.ros.rclpy_private import WAIT_SET_METHODS, wait_set

    missing = [m for m in WAIT_SET_METHODS if not hasattr(impl.WaitSet, m)]
    assert not missing, f'rclpy changed: WaitSet has no {missing} (virtual_cavity/ros/rclpy_private.py)'
    old = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}
    os.environ.update(ROS_DOMAIN_ID='219', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('rclpy_private_check', context=ctx)
        qos = Q.sample_qos()
        pub = node.create_publisher(Vector3Stamped, '/rclpy_private_check', qos)
        sub = node.create_subscription(Vector3Stamped, '/rclpy_private_check', lambda m: None,
                                       qos, raw=True)
        for attr in ('pointer', 'take_message', '__enter__', '__exit__'):
            assert hasattr(sub.handle, attr), f'rclpy changed: a subscription handle has no {attr}'
        ws = wait_set(ctx, subscriptions=1)
        msg = Vector3Stamped()
        msg.vector.x = 1.25
        got = None
        t_end = time.monotonic() + 20.0
        with sub.handle:
            while got is None and time.monotonic() < t_end:
                pub.publish(msg)
                ws.clear_entities()
                ws.add_subscription(sub.handle)
                ws.wait(int(0.2e9))
                if sub.handle.pointer in ws.get_ready_entities('subscription'):
                    r = sub.handle.take_message(sub.msg_type, True)
                    got = None if r is None else r[0]
        assert isinstance(got, bytes), 'no message taken through the private wait set in 20 s'
        from rclpy.serialization import deserialize_message
        assert deserialize_message(got, Vector3Stamped).vector.x == 1.25
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

"""Benchmark: cross-process publish/echo round trips in rclpy, by waiting pattern.

The measurement that chose the lockstep's hot path (virtual_cavity.ros.common_node.Waiter).  A
master publishes geometry_msgs/msg/Vector3Stamped on /rt/ping (reliable, keep-last) and waits
for the echo on /rt/pong from a second process, for each pattern:

* executor:        master ``SingleThreadedExecutor.spin_once(timeout)`` until the echo's
                   callback ran; echo process ``executor.spin()`` with a callback (messages);
* waitset:         master: one reusable rcl wait set + ``take_message`` (the pattern of
                   ``rclpy.wait_for_message``); echo as above;
* waitset_raw:     both sides wait sets and serialized CDR bytes (``raw=True``,
                   ``publish(bytes)``): what the lockstep nodes do.

rclpy.experimental.EventsExecutor is deliberately not used (it busy-looped at 100 % CPU and
ignored SIGTERM on this machine).  Usage: ``python benchmarks/ros_roundtrip_patterns.py``.
"""
import argparse
import os
import subprocess
import sys
import time

MODES = ('executor', 'waitset', 'waitset_raw')


def _qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def echo(mode: str) -> None:
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node('rt_echo')
    raw = mode == 'waitset_raw'
    pub = node.create_publisher(Vector3Stamped, '/rt/pong', _qos())
    done = []

    def cb(m):
        if (m[:4] == b'STOP') if raw else (m.vector.z < 0):
            done.append(1)
            return
        pub.publish(m)
    sub = node.create_subscription(Vector3Stamped, '/rt/ping', cb, _qos(), raw=raw)
    if raw:
        from virtual_cavity.ros.common_node import Waiter
        w = Waiter(node, [sub])
        try:
            while not done:
                for i in w.wait(1.0):
                    m = w.take(i)
                    if m is not None:
                        cb(m)
        except KeyboardInterrupt:
            pass
    else:
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while not done:
            ex.spin_once(timeout_sec=1.0)
    node.destroy_node()
    rclpy.try_shutdown()


def master(mode: str, n: int) -> float:
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.executors import SingleThreadedExecutor

    from virtual_cavity.ros.common_node import Waiter
    from virtual_cavity.wire.cdr import Vector3StampedCodec, decode_vector3_stamped

    rclpy.init()
    node = rclpy.create_node('rt_master')
    raw = mode == 'waitset_raw'
    pub = node.create_publisher(Vector3Stamped, '/rt/ping', _qos())
    got = [0]
    sub = node.create_subscription(Vector3Stamped, '/rt/pong',
                                   lambda m: got.__setitem__(0, m.header.stamp.nanosec),
                                   _qos(), raw=raw)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    while pub.get_subscription_count() < 1 or sub.get_publisher_count() < 1:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.5)
    w = Waiter(node, [sub])
    enc = Vector3StampedCodec('ping').encode
    msg = Vector3Stamped()

    def run(count, base):
        for k in range(base, base + count):
            if raw:
                pub.publish(enc(0, k, 0.0, 0.0, 0.0))
            else:
                msg.header.stamp.nanosec = k
                pub.publish(msg)
            if mode == 'executor':
                while got[0] != k:
                    ex.spin_once(timeout_sec=1.0)
                continue
            while True:
                m = None
                for i in w.wait(1.0):
                    m = w.take(i)
                if m is None:
                    continue
                if (decode_vector3_stamped(m)[1] if raw else m.header.stamp.nanosec) == k:
                    break
    run(300, 1)
    t0 = time.perf_counter()
    run(n, 1000)
    rate = n / (time.perf_counter() - t0)
    if raw:
        pub.publish(b'STOP' + enc(0, 0, 0.0, 0.0, 0.0)[4:])
    else:
        msg.vector.z = -1.0
        pub.publish(msg)
    time.sleep(0.3)
    w.close()
    node.destroy_node()
    rclpy.try_shutdown()
    return rate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--n', type=int, default=5000, help='round trips per measurement')
    ap.add_argument('--repeat', type=int, default=2)
    ap.add_argument('--domain', type=int, default=96)
    ap.add_argument('--role', choices=('echo', 'master'), help=argparse.SUPPRESS)
    ap.add_argument('--mode', choices=MODES, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == 'echo':
        echo(args.mode)
        return 0
    if args.role == 'master':
        print(master(args.mode, args.n))
        return 0
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    for _ in range(args.repeat):
        for mode in MODES:
            me = [sys.executable, __file__, '--mode', mode]
            e = subprocess.Popen(me + ['--role', 'echo'], env=env)
            try:
                out = subprocess.run(me + ['--role', 'master', '--n', str(args.n)], env=env,
                                     capture_output=True, text=True, timeout=300)
                rate = float(out.stdout.strip().splitlines()[-1])
                print(f'{mode:12s}: {rate:7,.0f} round trips/s ({1e6 / rate:4.0f} us)',
                      flush=True)
            finally:
                try:
                    e.wait(10)
                except subprocess.TimeoutExpired:
                    e.kill()
                    e.wait(10)
    return 0


if __name__ == '__main__':
    sys.exit(main())

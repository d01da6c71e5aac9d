"""Benchmark: what the one process serving a cryomodule's controllers pays for an rclpy node per
controller (each in its cavity's namespace: ``cryomodule_controllers``) against one rclpy node
holding every controller's subscription and publisher.

Each variant in a fresh process (``--variant``, started by this script): rclpy set up, then
``--n`` controllers' endpoints made (a raw ``Vector3Stamped`` subscription on
``/cm1/cav<i>/cavity/detuning``, a publisher on ``/cm1/cav<i>/tuner/piezo``, the status
subscription), either on ``--n`` nodes (each with rclpy's parameter services, as a
``ControllerNode`` has them) or on one; measured: the wall time to make them, the resident
memory they add (``VmRSS``), the endpoints (publishers, subscriptions, services) of the process,
and the CPU of one housekeeping round (an ``IdlePoller`` per node serving its parameter services
and status, what ``common_node.spin_controllers`` does every 0.2 s), averaged over 2000 rounds.
The sample path (one wait set over every controller's samples) is the same in both.

    python benchmarks/controllers_rclpy_nodes.py [--n 16] [--domain 28] [--rounds 3]
"""
import argparse
import json
import os
import subprocess
import sys
import time


def rss_kib() -> int:
    """This process's resident memory [KiB] (``/proc/self/status`` VmRSS)."""
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    return -1


def measure(variant: str, n: int) -> dict:
    """The figures of one variant, in this process."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node
    from std_msgs.msg import String

    from virtual_cavity.ros import qos as Q
    from virtual_cavity.ros.service_poller import IdlePoller

    rclpy.init()
    rss0, t0 = rss_kib(), time.perf_counter()
    if variant == 'per_namespace':
        nodes = [Node(f'{r}_node', namespace=f'/cm1/cav{i // 2}')
                 for i, r in zip(range(n), ['llrf', 'tuner'] * n)]
        owners = nodes
    else:
        nodes = [Node('cryomodule_controllers', namespace='/cm1')]
        owners = nodes * n
    statuses = []
    for i, node in enumerate(owners):
        ns = f'/cm1/cav{i // 2}'
        node.create_subscription(Vector3Stamped, f'{ns}/cavity/detuning{i % 2}', lambda m: None,
                                 Q.sample_qos(), raw=True)
        node.create_publisher(Vector3Stamped, f'{ns}/tuner/piezo{i % 2}', Q.sample_qos())
        statuses.append(node.create_subscription(String, f'{ns}/cavity/status{i % 2}',
                                                 lambda m: None, Q.status_qos()))
    make_s = time.perf_counter() - t0
    rss = rss_kib() - rss0
    pollers = [IdlePoller(node, [(s, lambda m: None)] if variant == 'per_namespace' else
                          [(s, lambda m: None) for s in statuses])
               for node, s in zip(nodes, statuses)]
    rounds = 2000
    c0 = time.process_time()
    for _ in range(rounds):
        for p in pollers:
            p.poll(force=True)
    house_us = 1e6 * (time.process_time() - c0) / rounds
    out = {'variant': variant, 'controllers': n, 'rclpy_nodes': len(nodes),
           'make_s': make_s, 'rss_kib': rss, 'housekeeping_cpu_us_per_round': house_us,
           'publishers': sum(len(list(x.publishers)) for x in nodes),
           'subscriptions': sum(len(list(x.subscriptions)) for x in nodes),
           'services': sum(len(list(x.services)) for x in nodes)}
    for p in pollers:
        p.close()
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=16, help='controllers (default 16: 8 cavities)')
    ap.add_argument('--domain', type=int, default=28)
    ap.add_argument('--rounds', type=int, default=3, help='pairs, the order alternating')
    ap.add_argument('--variant', default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.variant:
        print(json.dumps(measure(a.variant, a.n)))
        return 0
    env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    print(f'load average {os.getloadavg()[0]:.2f}', flush=True)
    for k in range(a.rounds):
        order = ('per_namespace', 'one_node') if k % 2 == 0 else ('one_node', 'per_namespace')
        for v in order:
            p = subprocess.run([sys.executable, __file__, '--variant', v, '--n', str(a.n)],
                               env=env, capture_output=True, text=True, timeout=300)
            if p.returncode:
                print(p.stderr)
                return 1
            r = json.loads(p.stdout.strip().splitlines()[-1])
            print(f"round {k + 1}: {v}: {r['rclpy_nodes']} rclpy nodes, made in "
                  f"{1e3 * r['make_s']:.0f} ms, +{r['rss_kib'] / 1024:.1f} MiB, "
                  f"{r['publishers']} publishers, {r['subscriptions']} subscriptions, "
                  f"{r['services']} services; housekeeping {r['housekeeping_cpu_us_per_round']:.0f}"
                  f" us CPU per round; load {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())

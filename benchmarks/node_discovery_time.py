"""How soon another process sees a node in the ROS 2 graph: a controller node (llrf_node)
against a minimal rclpy node.

Two figures per node, each the median of ``--rounds`` rounds (own ROS_DOMAIN_ID, localhost
discovery; every process stopped by pid):

- listed after start: from the node process's start (Popen) until a watcher process that is
  already up finds its name with ``get_node_names()``;
- found by a new process: with the node up, a fresh rclpy process (as ``ros2 node list
  --no-daemon`` starts one) spins for ``--spin-s`` (0.5 s: ros2cli's default spin time) and
  says whether the name is in its graph, and how long it took to appear there.

    .venv/bin/python benchmarks/node_discovery_time.py --rounds 3
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from virtual_cavity.orchestration.orchestrate import ros_env  # noqa: E402

MINIMAL = ('import rclpy, time\nfrom rclpy.node import Node\nrclpy.init()\n'
           'n = Node("minimal_node")\n'
           'while rclpy.ok():\n    rclpy.spin_once(n, timeout_sec=0.5)\n')

#: a fresh process: spin up to WAIT s, print the time [s] the name appeared (or -1)
FINDER = ('import sys, time, rclpy\nfrom rclpy.node import Node\nt0 = time.monotonic()\n'
          'rclpy.init()\nn = Node("finder")\nname, wait = sys.argv[1], float(sys.argv[2])\n'
          't_init = time.monotonic()\nfound = -1.0\n'
          'while time.monotonic() - t_init < wait:\n'
          '    rclpy.spin_once(n, timeout_sec=0.02)\n'
          '    if name in n.get_node_names():\n'
          '        found = time.monotonic() - t_init\n        break\n'
          'print(found)\n')


def node_cmd(kind: str) -> list[str]:
    """The command line of the node ``kind`` ('llrf' or 'minimal')."""
    if kind == 'minimal':
        return [sys.executable, '-c', MINIMAL]
    return [sys.executable, '-m', 'llrf_controller.node', '--ros-args', '--params-file',
            str(ROOT / 'config' / 'plant.yaml'), '--params-file',
            str(ROOT / 'config' / 'scenario5.yaml'), '-p', 'start_timeout_s:=0.0']


def one_round(kind: str, domain: int, spin_s: float) -> tuple[float, float]:
    """(listed after start [s], found by a new process within spin_s [s], -1 = not)."""
    import rclpy
    from rclpy.node import Node

    env = ros_env(domain, 'LOCALHOST')
    name = 'minimal_node' if kind == 'minimal' else 'llrf_node'
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    watcher = Node('watcher', context=ctx)
    proc = None
    try:
        t0 = time.monotonic()
        proc = subprocess.Popen(node_cmd(kind), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        listed = -1.0
        while time.monotonic() - t0 < 60.0:
            time.sleep(0.02)
            if name in watcher.get_node_names():
                listed = time.monotonic() - t0
                break
        time.sleep(1.0)     # the node up and settled before the fresh process looks
        out = subprocess.run([sys.executable, '-c', FINDER, name, str(spin_s)], env=env,
                             capture_output=True, text=True, timeout=60).stdout.strip()
        return listed, float(out or -1)
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        watcher.destroy_node()
        rclpy.shutdown(context=ctx)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=3)
    ap.add_argument('--spin-s', type=float, default=0.5)
    ap.add_argument('--domain', type=int, default=161)
    a = ap.parse_args()
    for kind in ('minimal', 'llrf'):
        rows = [one_round(kind, a.domain, a.spin_s) for _ in range(a.rounds)]
        listed = [r[0] for r in rows]
        found = [r[1] for r in rows]
        print(f'{kind:8s} listed after start: median {statistics.median(listed):.2f} s '
              f'({", ".join(f"{x:.2f}" for x in listed)}); a new process found it within '
              f'{a.spin_s:g} s in {sum(f >= 0 for f in found)}/{len(found)} rounds '
              f'(at {", ".join(f"{x:.2f}" for x in found)} s)', flush=True)


if __name__ == '__main__':
    main()

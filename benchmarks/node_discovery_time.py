"""How soon another process sees a node in the ROS 2 graph: the nodes of the package
(llrf_node, tuner_node, cavity_node) against a minimal rclpy node.

Per node, each the median of ``--rounds`` rounds (own ROS_DOMAIN_ID, localhost discovery;
every process stopped by pid):

- listed: from the node process's start (Popen) until a watcher process that is already up
  finds its name with ``get_node_names()``;
- ready: from the start until the watcher sees the node's output endpoint (a publisher on
  /llrf/drive, /tuner/piezo, /cavity/probe), created once the node can answer (what the time
  master waits for); the minimal node has none;
- found by a new process: with the node up, a fresh rclpy process (as ``ros2 node list
  --no-daemon`` starts one) spins for ``--spin-s`` (0.5 s: ros2cli's default spin time) and
  says whether the name is in its graph, and how long it took to appear there.

``--trees A B``: the nodes of two source trees (e.g. a ``git archive`` of the base commit and
this one), run with ``PYTHONPATH`` and the working directory set to the tree, alternating
within each round (paired: the same load for both).  The load average is printed before and
after.

    .venv/bin/python benchmarks/node_discovery_time.py --rounds 3
    .venv/bin/python benchmarks/node_discovery_time.py --trees /tmp/base . --kinds llrf tuner
"""
from __future__ import annotations

import argparse
import os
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


#: the node name and the output topic (its publisher: the node is ready) of each kind
KINDS = {'minimal': ('minimal_node', None), 'llrf': ('llrf_node', '/llrf/drive'),
         'tuner': ('tuner_node', '/tuner/piezo'), 'cavity': ('cavity_node', '/cavity/probe')}
MODULES = {'llrf': 'llrf_controller.node', 'tuner': 'tuner_controller.node',
           'cavity': 'virtual_cavity.ros.cavity_node'}


def node_cmd(kind: str, tree: Path) -> list[str]:
    """The command line of the node ``kind`` (see KINDS) of the source tree ``tree``."""
    if kind == 'minimal':
        return [sys.executable, '-c', MINIMAL]
    extra = (['-p', 'discovery_timeout_s:=120.0'] if kind == 'cavity'
             else ['-p', 'start_timeout_s:=0.0'])
    return [sys.executable, '-m', MODULES[kind], '--ros-args', '--params-file',
            str(tree / 'config' / 'plant.yaml'), '--params-file',
            str(tree / 'config' / 'scenario5.yaml'), *extra]


def _wait_for(test, t0: float, timeout_s: float = 60.0) -> float:
    """Seconds from ``t0`` until ``test()`` is true (polled every 20 ms), -1 after timeout_s."""
    while time.monotonic() - t0 < timeout_s:
        if test():
            return time.monotonic() - t0
        time.sleep(0.02)
    return -1.0


def one_round(kind: str, tree: Path, domain: int, spin_s: float) -> tuple[float, float, float]:
    """(listed [s], ready [s] (nan: no endpoint), found by a new process within spin_s [s],
    -1 = not) for the node ``kind`` of ``tree``."""
    import rclpy
    from rclpy.node import Node

    env = ros_env(domain, 'LOCALHOST')
    env['PYTHONPATH'] = os.pathsep.join([str(tree)] + [p for p in [env.get('PYTHONPATH')] if p])
    name, topic = KINDS[kind]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    watcher = Node('watcher', context=ctx)
    proc = None
    try:
        t0 = time.monotonic()
        proc = subprocess.Popen(node_cmd(kind, tree), env=env, cwd=tree,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        listed = _wait_for(lambda: name in watcher.get_node_names(), t0)
        ready = float('nan') if topic is None else _wait_for(
            lambda: watcher.count_publishers(topic) > 0, t0)
        time.sleep(1.0)     # the node up and settled before the fresh process looks
        out = subprocess.run([sys.executable, '-c', FINDER, name, str(spin_s)], env=env,
                             capture_output=True, text=True, timeout=60).stdout.strip()
        return listed, ready, float(out or -1)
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


def _figures(rows, spin_s: float) -> str:
    listed, ready, found = ([r[i] for r in rows] for i in range(3))
    text = (f'listed after start: median {statistics.median(listed):.2f} s '
            f'({", ".join(f"{x:.2f}" for x in listed)})')
    if all(r == r for r in ready):
        text += (f'; ready (output publisher seen): median {statistics.median(ready):.2f} s '
                 f'({", ".join(f"{x:.2f}" for x in ready)})')
    return (text + f'; a new process found it within {spin_s:g} s in '
            f'{sum(f >= 0 for f in found)}/{len(found)} rounds '
            f'(at {", ".join(f"{x:.2f}" for x in found)} s)')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=3)
    ap.add_argument('--spin-s', type=float, default=0.5)
    ap.add_argument('--domain', type=int, default=161)
    ap.add_argument('--kinds', nargs='+', default=['minimal', 'llrf'], choices=sorted(KINDS))
    ap.add_argument('--trees', nargs='+', type=Path, default=[ROOT],
                    help='source trees whose nodes are run, alternating (default: this one)')
    a = ap.parse_args()
    trees = [t.resolve() for t in a.trees]
    print(f'load average before: {" ".join(f"{x:.2f}" for x in os.getloadavg())}', flush=True)
    for kind in a.kinds:
        rows = {t: [] for t in trees}
        for i in range(a.rounds):
            order = trees[:1] if kind == 'minimal' else trees if i % 2 == 0 else trees[::-1]
            for t in order:
                rows[t].append(one_round(kind, t, a.domain, a.spin_s))
        for t in (trees if kind != 'minimal' else trees[:1]):
            label = f'{kind:8s}' + (f' [{t}]' if len(trees) > 1 and kind != 'minimal' else '')
            print(f'{label} {_figures(rows[t], a.spin_s)}', flush=True)
    print(f'load average after: {" ".join(f"{x:.2f}" for x in os.getloadavg())}', flush=True)


if __name__ == '__main__':
    main()

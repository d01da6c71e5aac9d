"""The benchmark's cavity node: the lockstep run with bare ping/pong round-trip baselines.

``python -m benchmarks.pingpong_node --ros-args ...`` runs ``virtual_cavity.ros.cavity_master``'s
lockstep unchanged and, in the same process and with the same controller processes, measures
two baselines with the same message type (Vector3Stamped), QoS and waiting code as the
lockstep, and no computation (the benchmark's controller nodes, ``benchmarks/echo_node.py``,
echo ``/lockstep/<role>/ping`` on ``/lockstep/<role>/pong``):

* pair:    a bare publish/echo round trip between two processes (cavity node <-> llrf_node);
* pattern: the lockstep's message pattern without computation: both controllers pinged at once
           (the tuner at every rate_divider-th round trip), both echoes awaited.

The baselines run in blocks interleaved with the run (before it, between ``baseline_blocks``
segments of it, after it: the lockstep master's pause hook, whose time the run's rate does not
count), so that a drift of the machine's load affects both figures alike.  They are reported
in ``cavity_run.json`` under ``baseline``.  Used by ``benchmarks/ros_lockstep.py`` (through
``run_distributed(node_modules=NODE_MODULES)``: this node and the echoing controllers).

Extra parameters (besides the cavity node's; declared by :class:`PingPongParams`):
``baseline_round_trips`` (N > 0: N round trips of each baseline in all) and ``baseline_blocks``
(number of run segments the baseline blocks interleave).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

from geometry_msgs.msg import Vector3Stamped

from benchmarks.echo_node import ECHO_MODULES, PING_PONG
from virtual_cavity.paramspec import param
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.cavity_master import CavityNode, PlantSteps
from virtual_cavity.ros.common_node import Waiter
from virtual_cavity.ros.node_process import run_main
from virtual_cavity.ros.time_master import TimeMasterNode
from virtual_cavity.sim.node_params import CavityNodeParams
from virtual_cavity.wire.cdr import Vector3StampedCodec, decode_vector3_stamped

#: ``python -m`` name of this node (for run_distributed's node_modules)
MODULE = 'benchmarks.pingpong_node'
#: run_distributed's node_modules of the benchmark: this cavity node, the echoing controllers
NODE_MODULES = {'cavity': MODULE, **ECHO_MODULES}


@dataclass
class PingPongParams(CavityNodeParams):
    """The cavity node's runtime parameters and the baselines'.

    Attributes
    ----------
    baseline_round_trips : int
        N > 0: N round trips of each baseline in all (0 = none).
    baseline_blocks : int
        Number of run segments the baseline blocks interleave.
    """
    baseline_round_trips: int = param(0, 'round trips', 0, 10 ** 9, 'ping/pong baseline of the '
                                      'benchmark (0 = none)')
    baseline_blocks: int = param(10, '1', 1, 10 ** 6, 'run segments the baseline blocks '
                                 'interleave')


class PingPongCavityNode(CavityNode):
    """The cavity node with the baselines' ping publishers and pong subscriptions."""

    PARAMS = PingPongParams

    def __init__(self):
        super().__init__()
        # the ranges are checked by the cavity node (PingPongParams)
        if self.own['baseline_round_trips'] and 'llrf' not in self.roles:
            raise self.NodeError('baseline_round_trips needs the llrf controller in controllers')
        q = Q.sample_qos()
        n = self.node
        self.ping_pubs = {r: n.create_publisher(Vector3Stamped, PING_PONG[r][0], q)
                          for r in ('llrf', 'tuner')}
        self.pong_subs = [n.create_subscription(Vector3Stamped, PING_PONG[r][1],
                                                lambda m: None, q, raw=True)
                          for r in ('llrf', 'tuner')]

    def roles_baseline(self) -> list[str]:
        return [r for r in ('llrf', 'tuner') if r in self.roles]

    def _ping_missing(self) -> list[str]:
        """The ping/pong endpoints the baselines still miss."""
        T = self.T
        missing = []
        for role in self.roles_baseline():
            ping, pong = PING_PONG[role]
            if self.ping_pubs[role].get_subscription_count() < 1:
                missing.append(f'no subscriber on {ping} ({T.ROLES[role][2]})')
            if self.pong_subs[0 if role == 'llrf' else 1].get_publisher_count() < 1:
                missing.append(f'no publisher on {pong} ({T.ROLES[role][2]})')
        return missing

    def wait_for_discovery(self, waiter: Waiter) -> float:
        if not self.own['baseline_round_trips']:
            return super().wait_for_discovery(waiter)
        return TimeMasterNode.wait_for_discovery(self, waiter, self.own['discovery_settle_s'],
                                                 True, self._ping_missing)

    def baseline(self, waiter: Waiter, n: int, roles) -> dict[str, float]:
        """n bare ping/pong round trips with the nodes of ``roles``, all at once per round trip.

        Same processes, message type, QoS and waiting as the lockstep, no computation: with
        roles ('llrf',) it is the bare round trip between two processes; with every configured
        role it is the lockstep's message pattern (the tuner at every rate_divider-th round
        trip) without the plant, the controllers and the analysis topics.
        """
        encode = Vector3StampedCodec('ping').encode
        if n <= 0:
            return {'round_trips': 0, 'seconds': 0.0}
        div = self.schedule.rate_divider
        # the tuner is pinged at the lockstep's tuner steps only (i % rate_divider == 0)
        sets = {}
        for tuner_step in (False, True):
            rs = [r for r in roles if r == 'llrf' or tuner_step]
            sets[tuner_step] = ([self.ping_pubs[r] for r in rs],
                                {0 if r == 'llrf' else 1 for r in rs})
        timeout = self.own['reply_timeout_s']
        resend = self.own['resend_s'] or timeout
        take, wait = waiter.take, waiter.wait
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        for i in range(1, n + 1):
            data = encode(0, i, 0.0, 0.0, 0.0)
            pubs, want = sets[i % div == 0]
            for pub in pubs:
                pub.publish(data)
            now = time.monotonic()
            t_resend, deadline = now + resend, now + timeout
            pending = set(want)
            while pending:
                for j in wait(min(t_resend, deadline) - now):
                    m = take(j)
                    if m is not None and j in pending and decode_vector3_stamped(m)[1] == i:
                        pending.discard(j)
                if not pending:
                    break
                now = time.monotonic()
                if now > deadline:
                    who = ', '.join(PING_PONG['llrf' if j == 0 else 'tuner'][1]
                                    for j in sorted(pending))
                    raise self.NodeError(f'baseline: no pong on {who} within {timeout:g} s')
                if now > t_resend:
                    for pub in pubs:
                        pub.publish(data)
                    t_resend = now + resend
        return {'round_trips': n, 'seconds': time.perf_counter() - t0,
                'cpu_s': time.process_time() - cpu0}

    def baselines(self, waiter: Waiter, n: int) -> dict[str, dict[str, float]]:
        """Both baselines, n round trips each: 'pair' (llrf only) and 'pattern' (all roles)."""
        out = {}
        if n > 0:
            out['pair'] = self.baseline(waiter, n, ('llrf',))
            if len(self.roles_baseline()) > 1:
                out['pattern'] = self.baseline(waiter, n, tuple(self.roles_baseline()))
        return out

    def run(self) -> int:
        if self.own['real_time'] or not self.own['baseline_round_trips']:
            return super().run()
        master = self.make_master()
        steps = BaselineSteps(self, master)
        return master.run(steps, self._close_bag)


class BaselineSteps(PlantSteps):
    """The plant's steps, with the baseline blocks in the master's pauses."""

    def __init__(self, cav: PingPongCavityNode, master):
        super().__init__(cav, master)
        n = self.n
        nb = cav.own['baseline_round_trips']
        nblk = max(1, min(cav.own['baseline_blocks'], n))
        self.per_block = nb // (nblk + 1)
        self.blocks: list = []
        self.failed_run = False
        self.pong_waiter = Waiter(cav.node, cav.pong_subs)
        master.channels.append(self.pong_waiter)
        master.pause_every = (n + nblk - 1) // nblk
        master.on_pause = self.block

    def block(self, k: int) -> None:
        """One block of both baselines at step k (0: before the run, -1: after it)."""
        if k > 0:
            # the tuner's answers up to the step: none is left waiting during the block
            self.master.give(k - 1, k - 1, k, self.flush)
        self.blocks.append(self.cav.baselines(self.pong_waiter, self.per_block))

    def ready(self) -> None:
        super().ready()
        self.block(0)

    def failed(self, k_done: int, interrupted: bool) -> int:
        self.failed_run = True
        return super().failed(k_done, interrupted)

    def summary(self, summary: dict, k_done: int, wall_s: float) -> None:
        super().summary(summary, k_done, wall_s)
        blocks = [] if self.failed_run else self.blocks
        for kind in ('pair', 'pattern'):
            blocks_k = [b[kind] for b in blocks if kind in b]
            rt = sum(b['round_trips'] for b in blocks_k)
            if rt:
                secs = sum(b['seconds'] for b in blocks_k)
                summary.setdefault('baseline', {})[kind] = {
                    'round_trips': rt, 'seconds': secs, 'round_trips_per_s': rt / secs,
                    'cpu_us_per_round_trip': 1e6 * sum(b['cpu_s'] for b in blocks_k) / rt,
                    'blocks_per_s': [b['round_trips'] / b['seconds'] for b in blocks_k]}

    def final_line(self, summary: dict) -> str:
        return super().final_line(summary) + ''.join(
            f'; baseline {kind} {b["round_trips_per_s"]:.0f} round trips/s'
            for kind, b in summary.get('baseline', {}).items())


def _body(argv):
    """pingpong_node: the cavity node with the benchmark's round-trip baselines (ROS 2 node).

usage: python -m benchmarks.pingpong_node --ros-args --params-file FILE
       -p baseline_round_trips:=N [-p baseline_blocks:=10] [-p name:=value ...]
"""
    return PingPongCavityNode().run()


def main(args=None) -> int:
    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

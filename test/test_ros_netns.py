"""Across machines: the LLRF node in its own network namespace, the lockstep over a veth link.

The test makes two network namespaces of its own (A: cavity_node + tuner_node, B: llrf_node),
joins them with a veth pair addressed 10.231.<x>.1/24 and .2/24 (inside those namespaces
only; the host's network is not touched) and removes both at the end.  DDS runs over UDPv4
only (FASTDDS_BUILTIN_TRANSPORTS=UDPv4, so that no shared-memory shortcut bypasses the link),
with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET and ROS_STATIC_PEERS naming both addresses.
Needs root and `ip netns`; skipped otherwise.
"""
import os
import shutil
import subprocess
import uuid

import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.sim.config import load_scenario  # noqa: E402
from virtual_cavity.sim.engine import run_inprocess  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes, ros_env, run_distributed  # noqa: E402


def _ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_available():
    if os.geteuid() != 0:
        return 'needs root (ip netns add)'
    if shutil.which('ip') is None:
        return 'the ip command (iproute2) is not installed'
    probe = f'vcav_probe_{uuid.uuid4().hex[:6]}'
    r = _ip('netns', 'add', probe, check=False)
    if r.returncode != 0:
        return f'ip netns is not usable here: {r.stderr.strip()}'
    _ip('netns', 'del', probe, check=False)
    return ''


_WHY = _netns_available()


@pytest.fixture
def two_namespaces():
    tag = uuid.uuid4().hex[:6]
    a, b = f'vcav_a_{tag}', f'vcav_b_{tag}'
    net = 10 + int(tag[:2], 16) % 200
    ip_a, ip_b = f'10.231.{net}.1', f'10.231.{net}.2'
    made = []
    try:
        for ns in (a, b):
            _ip('netns', 'add', ns)
            made.append(ns)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
        r = _ip('-n', a, 'link', 'add', 'vcav0', 'type', 'veth', 'peer', 'name', 'vcav1',
                'netns', b, check=False)
        if r.returncode != 0:
            pytest.skip(f'cannot create a veth pair here: {r.stderr.strip()}')
        for ns, dev, addr in ((a, 'vcav0', ip_a), (b, 'vcav1', ip_b)):
            _ip('-n', ns, 'addr', 'add', f'{addr}/24', 'dev', dev)
            _ip('-n', ns, 'link', 'set', dev, 'up')
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)   # multicast discovery
        yield {'a': a, 'b': b, 'ip_a': ip_a, 'ip_b': ip_b}
    finally:
        for ns in made:
            _ip('netns', 'del', ns, check=False)   # also removes the veth pair


def _rx_packets(ns, dev):
    out = _ip('-n', ns, '-s', 'link', 'show', dev).stdout.split('\n')
    for i, line in enumerate(out):
        if line.strip().startswith('RX:'):
            return int(out[i + 1].split()[1])
    return 0


@pytest.mark.skipif(bool(_WHY), reason=_WHY or 'ok')
def test_llrf_node_in_another_network_namespace(tmp_path, two_namespaces):
    ns = two_namespaces
    sc = load_scenario(5)
    env = ros_env(base=dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS='UDPv4'))
    pids = {}
    rx0 = _rx_packets(ns['b'], 'vcav1')
    try:
        res = run_distributed(
            sc, 0.01, tmp_path, domain_id=60, env=env, discovery_range='SUBNET',
            static_peers=[ns['ip_a'], ns['ip_b']], run_timeout_s=120.0,
            discovery_timeout_s=60.0,
            node_prefix={'cavity': ['ip', 'netns', 'exec', ns['a']],
                         'tuner': ['ip', 'netns', 'exec', ns['a']],
                         'llrf': ['ip', 'netns', 'exec', ns['b']]},
            on_started=pids.update)
    finally:
        assert leftover_processes(pids.values()) == []
    assert res.series.equal(run_inprocess(sc, 0.01).series)
    # every probe sample and every drive answer crossed the veth link
    assert _rx_packets(ns['b'], 'vcav1') - rx0 >= 1000

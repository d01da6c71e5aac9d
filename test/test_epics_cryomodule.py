"""A cryomodule's EPICS face: one epics_node (one IOC) beside the cryomodule over ROS 2, every
cavity's PVs under ``<prefix>CAV<i>:``, the module's under the prefix, read and written by
pyepics (Channel Access, in a process of its own) and p4p (PV Access) as test/test_epics.py
does for one cavity.

The clients find the IOC through the test's own ports on 127.0.0.1, every automatic address
list off.  ROS_DOMAIN_ID 24 (per_cavity in lockstep), 25 (vector_sum), 26 (real time),
discovery on LOCALHOST; every process is stopped by pid and none may be left.
"""
import json
import os
import subprocess
import sys
import threading

import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')
pytest.importorskip('softioc')
pytest.importorskip('epics')
pytest.importorskip('p4p')

from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402

import ros_helpers as H  # noqa: E402

#: the test's own server ports (not test_epics.py's): CA, PVA (TCP), PVA search (UDP)
CA_PORT, PVA_PORT, PVA_UDP_PORT = 7264, 7275, 7276
CLIENT_ENV, SERVER = H.epics_ports(CA_PORT, PVA_PORT, PVA_UDP_PORT)
#: docs/cryomodule.md's settings of the vector-sum loop over ROS 2
VECTOR_SUM = CM.VECTOR_SUM_SETTINGS


#: the CA client, a process of its own: libca reads the environment once per process, when its
#: context is made, so a pyepics of the test process would keep the ports of whichever EPICS
#: test module ran first in it (test_epics.py's).  One request a line on stdin (JSON: [op,
#: name, value, as_string]), one answer a line on stdout (JSON: [ok, value or the error]).
CA_CLIENT = r"""
import json, sys
import epics
for line in sys.stdin:
    op, name, value, as_string = json.loads(line)
    try:
        if op == 'get':
            out = epics.caget(name, timeout=2.0, as_string=as_string)
        elif op == 'put':
            out = epics.caput(name, value, wait=True, timeout=10)
        else:
            out = epics.PV(name).wait_for_connection(value)
        print(json.dumps([True, out]), flush=True)
    except Exception as e:  # noqa: BLE001 - sent to the test
        print(json.dumps([False, f'{type(e).__name__}: {e}']), flush=True)
"""


class CaClient:
    """pyepics in a process of its own (:data:`CA_CLIENT`): :meth:`caget`, :meth:`caput`,
    :meth:`connects`."""

    def __init__(self):
        self.p = subprocess.Popen([sys.executable, '-c', CA_CLIENT], env={**os.environ,
                                                                         **CLIENT_ENV},
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)

    def _ask(self, op, name, value=None, as_string=False):
        self.p.stdin.write(json.dumps([op, name, value, as_string]) + '\n')
        self.p.stdin.flush()
        while True:
            line = self.p.stdout.readline()
            if not line:
                raise AssertionError('the CA client process ended')
            if line.startswith('['):      # (pyepics prints its warnings to stdout too)
                ok, out = json.loads(line)
                assert ok, out
                return out

    def caget(self, name, as_string=False):
        """The value of ``name`` (None when it does not connect within 2 s)."""
        return self._ask('get', name, as_string=as_string)

    def caput(self, name, value):
        """``caput(name, value, wait=True)``: 1 when done."""
        return self._ask('put', name, value)

    def connects(self, name, timeout_s: float) -> bool:
        """Whether a channel of ``name`` connects within ``timeout_s``."""
        return self._ask('connect', name, timeout_s)

    def close(self):
        self.p.stdin.close()
        self.p.wait(10)


@pytest.fixture(scope='module')
def clients():
    """(the CA client, a p4p Context) with the test's client environment."""
    from p4p.client.thread import Context
    old = {k: os.environ.get(k) for k in CLIENT_ENV}
    os.environ.update(CLIENT_ENV)
    ctx = Context('pva', nt=False)
    ca = CaClient()
    try:
        yield ca, ctx
    finally:
        ca.close()
        ctx.close()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_in_thread(cms, duration_s: float, out, pids: dict, domain: int, **kw):
    """``run_cryomodule_distributed`` with an epics_node started in a thread: ``(thread,
    result)``, ``result['res']`` the module's result or ``result['error']``."""
    result = {}

    def run():
        try:
            result['res'] = run_cryomodule_distributed(
                cms, duration_s, out, domain_id=domain, env=H.env(domain), run_timeout_s=300.0,
                on_started=pids.update, **kw)
        except BaseException as e:      # noqa: BLE001 - reported by the test
            result['error'] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, result


def _finish(th, result, pids, done=None):
    """The run's result once it has ended (``done`` set first: the test's checks are over)."""
    if done is not None:
        done.set()
    th.join(300)
    H.stop(pids.values())
    assert 'error' not in result, result
    assert leftover_processes(pids.values()) == [], pids
    return result['res']


def test_each_cavity_under_its_prefix_a_set_point_reaches_that_cavity_only(clients, tmp_path):
    """3 cavities in lockstep: the module PVs (N_CAVITIES 3, RUN:STATUS), each cavity's
    CAV:AMPL at 9 MV; a CA write of cavity 2's LLRF:AMPL_SP = 8.5 MV is accepted, cavity 2's
    field follows within 1 % (CA and PVA) while cavities 0 and 1 stay at 9 MV and their set
    points at 9; a PVA write of cavity 1's TUNE:KP changes cavity 1's only.  After the run:
    cavity 2's last field is 8.5 MV, the others' 9 MV (the series, not the PVs).  The run is
    stopped once the checks are done (its duration only a bound): 'interrupted'."""
    epics, ctx = clients
    pre = 'T28A:CM1:'
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3})
    pids, done = {}, threading.Event()
    th, result = run_in_thread(cms, 5.0, tmp_path, pids, domain=24, stop=done.is_set,
                               epics={'prefix': pre, **SERVER})
    try:
        for i in range(3):
            H.wait_until(lambda i=i: epics.caget(f'{pre}CAV{i}:CAV:AMPL'),
                       lambda v: abs(v - 9.0) < 0.09, 180)
        assert epics.caget(pre + 'N_CAVITIES') == 3
        assert epics.caget(pre + 'RUN:STATUS', as_string=True) == 'running'
        assert epics.caget(pre + 'TOPOLOGY', as_string=True) == 'per_cavity'
        kp = [epics.caget(f'{pre}CAV{i}:TUNE:KP') for i in range(3)]
        assert epics.caput(pre + 'CAV2:LLRF:AMPL_SP', 8.5) == 1
        assert 'accepted' in epics.caget(pre + 'CAV2:LLRF:AMPL_SP:MSG', as_string=True)
        H.wait_until(lambda: epics.caget(pre + 'CAV2:CAV:AMPL'),
                   lambda v: abs(v - 8.5) < 0.085, 60)
        assert abs(ctx.get(pre + 'CAV2:CAV:AMPL', timeout=5.0)['value'] - 8.5) < 0.085
        for i in (0, 1):
            assert abs(epics.caget(f'{pre}CAV{i}:CAV:AMPL') - 9.0) < 0.09, i
            assert epics.caget(f'{pre}CAV{i}:LLRF:AMPL_SP') == 9.0, i
        ctx.put(pre + 'CAV1:TUNE:KP', kp[1] / 2, wait=True, timeout=10)
        assert ctx.get(pre + 'CAV1:TUNE:KP', timeout=5.0)['value'] == kp[1] / 2
        # (pyepics' caget of a PV it monitors gives the monitor's value: it follows)
        H.wait_until(lambda: epics.caget(pre + 'CAV1:TUNE:KP'), lambda v: v == kp[1] / 2, 10)
        assert [epics.caget(f'{pre}CAV{i}:TUNE:KP') for i in (0, 2)] == [kp[0], kp[2]]
        assert th.is_alive(), 'the run ended before the writes were done: lengthen it'
    finally:
        res = _finish(th, result, pids, done)
    assert res.status == 'interrupted', (res.status, res.reason)
    last = [abs(c.series.probe[-1]) for c in res.cavities]
    assert abs(last[2] - 8.5e6) < 0.01 * 8.5e6 and all(abs(v - 9e6) < 0.01 * 9e6
                                                        for v in last[:2]), last
    log = H.read(tmp_path / 'distributed' / 'logs' / 'epics_node.log')
    assert f'{pre}CAV2:LLRF:AMPL_SP = 8.5 MV: /cm1/cav2/llrf_node setpoint_v set' in log, log
    assert "/cm1/cav1/tuner_node kp set" in log, log


def test_vector_sum_amplitude_and_its_set_point(clients, tmp_path):
    """2 cavities of the vector_sum topology: VSUM:AMPL at 9 MV; a CA write of VSUM:AMPL_SP =
    8.5 MV sets the vector-sum controller, VSUM:AMPL follows within 0.5 %; no cavity has an
    LLRF:AMPL_SP of its own; each cavity's LLRF:EVENT is the vector-sum controller's.  Stopped
    once the checks are done: 'interrupted'."""
    epics, _ctx = clients
    pre = 'T28B:'
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, **VECTOR_SUM})
    pids, done = {}, threading.Event()
    th, result = run_in_thread(cms, 5.0, tmp_path, pids, domain=25, stop=done.is_set,
                               epics={'prefix': pre, **SERVER})
    try:
        H.wait_until(lambda: epics.caget(pre + 'VSUM:AMPL'),
                   lambda v: abs(v - 9.0) < 0.045, 180)
        assert epics.caget(pre + 'TOPOLOGY', as_string=True) == 'vector_sum'
        assert epics.caput(pre + 'VSUM:AMPL_SP', 8.5) == 1
        H.wait_until(lambda: epics.caget(pre + 'VSUM:AMPL'),
                   lambda v: abs(v - 8.5) < 0.0425, 60)
        event = epics.caget(pre + 'VSUM:EVENT', as_string=True)
        assert 'setpoint_v = 8500000.0' in event, event
        H.wait_until(lambda: epics.caget(pre + 'CAV1:LLRF:EVENT', as_string=True),
                   lambda v: v == event, 10)
        assert not epics.connects(pre + 'CAV0:LLRF:AMPL_SP', 2.0)
        assert th.is_alive(), 'the run ended before the writes were done: lengthen it'
    finally:
        res = _finish(th, result, pids, done)
    assert res.status == 'interrupted', (res.status, res.reason)
    vs = abs(res.vector_sum['probe_measured'][-1])
    assert abs(vs - 8.5e6) < 0.005 * 8.5e6, vs


def test_real_time_a_cavitys_rf_set_point_is_live_and_its_own(clients, tmp_path):
    """2 cavities in real time (the RF loops in the cryomodule node): a CA write of cavity 1's
    LLRF:AMPL_SP = 8.5 MV is a parameter set of /cm1/cav1/cavity_node, applied at a block (its
    LLRF:EVENT says so), cavity 1's field follows within 1 %, cavity 0 stays at 9 MV."""
    epics, _ctx = clients
    pre = 'T28C:'
    cms = CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': 2})
    pids = {}
    th, result = run_in_thread(cms, 6.0, tmp_path, pids, domain=26, real_time=True,
                               epics={'prefix': pre, **SERVER})
    try:
        H.wait_until(lambda: epics.caget(pre + 'CAV1:CAV:AMPL'),
                   lambda v: abs(v - 9.0) < 0.09, 120)
        assert epics.caput(pre + 'CAV1:LLRF:AMPL_SP', 8.5) == 1
        H.wait_until(lambda: epics.caget(pre + 'CAV1:CAV:AMPL'),
                   lambda v: abs(v - 8.5) < 0.085, 10)
        H.wait_until(lambda: epics.caget(pre + 'CAV1:LLRF:EVENT', as_string=True),
                   lambda v: 'setpoint_v = 8500000.0' in v, 10)
        assert abs(epics.caget(pre + 'CAV0:CAV:AMPL') - 9.0) < 0.09
        assert epics.caget(pre + 'CAV0:LLRF:EVENT', as_string=True) == ''
        assert th.is_alive(), 'the run ended before the write was done: lengthen it'
    finally:
        res = _finish(th, result, pids)
    assert res.status in ('completed', 'degraded'), (res.status, res.reason)
    last = [abs(c.series.probe[-1]) for c in res.cavities]
    assert abs(last[1] - 8.5e6) < 0.01 * 8.5e6 and abs(last[0] - 9e6) < 0.01 * 9e6, last


def test_a_namespaced_contract_topic_has_its_message_class():
    """The real-time RF set of a cavity in /cm1/cav1 publishes on /cm1/cav1/llrf/events."""
    from std_msgs.msg import Float64MultiArray, String

    from virtual_cavity.ros import qos as Q
    assert Q.message_class('/cm1/cav1/llrf/events') is String
    assert Q.message_class('/cm1/cav1/cavity/monitor') is Float64MultiArray
    with pytest.raises(KeyError):
        Q.message_class('/cm1/cav1/no/such')

"""The EPICS face (issue 27): an epics_node beside a lockstep run, read and written by two
independent clients, pyepics (Channel Access) and p4p (PV Access), on this host only.

The clients find the IOC through the test's own server ports on 127.0.0.1 with every automatic
address list off (EPICS_CA_ADDR_LIST=127.0.0.1, EPICS_CA_AUTO_ADDR_LIST=NO, the PVA ones alike),
so that no other IOC and no other test is seen.  ROS_DOMAIN_ID 175, 176 and 177, discovery on
LOCALHOST (175 the real-time run); every process is stopped by pid and none may be left.
"""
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

from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim.config import load_scenario  # noqa: E402

import ros_helpers as H  # noqa: E402

#: the test's own server ports: CA (TCP/UDP), PVA (TCP), PVA search (UDP)
CA_PORT, PVA_PORT, PVA_UDP_PORT = 7164, 7175, 7176
CLIENT_ENV, SERVER = H.epics_ports(CA_PORT, PVA_PORT, PVA_UDP_PORT)


@pytest.fixture(scope='module')
def clients():
    """(pyepics module, p4p Context) with the test's client environment."""
    os.environ.update(CLIENT_ENV)
    import epics
    from p4p.client.thread import Context
    ctx = Context('pva', nt=False)
    yield epics, ctx
    ctx.close()


def pva_value(ctx, name):
    return ctx.get(name, timeout=5.0)['value']


def run_in_thread(sc, duration_s: float, out, pids: dict, **kw):
    """``run_distributed(sc, duration_s, out, ...)`` started in a thread (the test talks to the
    PVs meanwhile): ``(thread, result)``, ``result['res']`` its RunResult or ``result['error']``
    what it raised; ``pids`` gets the nodes' pids as they start."""
    from virtual_cavity.orchestration.orchestrate import run_distributed
    result = {}

    def run():
        try:
            result['res'] = run_distributed(sc, duration_s, out, record=True,
                                            on_started=pids.update, **kw, **H.RUN)
        except BaseException as e:      # noqa: BLE001 - reported by the test
            result['error'] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, result


def test_ca_and_pva_read_the_field_follow_a_set_point_and_refuse_what_is_refused(clients,
                                                                                  tmp_path):
    """During a lockstep run of scenario 1: both clients read CAV:AMPL within 1 % of 9 MV; a CA
    write of LLRF:AMPL_SP = 8.5 MV is accepted and the field follows it within 1 % (both
    clients); a PVA write of TUNE:KP is accepted; a value outside the parameter's range (CA) and
    one the node refuses (PVA: the ADRC gain on a PI loop) are refused, the value unchanged,
    MINOR alarm, the reason in :MSG.  The accepted sets are in the bag as any ros2 param set;
    the epics_node stops with the run, no process is left."""
    from virtual_cavity.sim.recording import parameter_changes
    epics, ctx = clients
    pre = 'T27A:'
    sc = load_scenario(1)
    out = tmp_path / 'run'
    pids = {}
    th, result = run_in_thread(sc, 0.4, out, pids, domain_id=176,
                               epics={'prefix': pre, **SERVER})
    try:
        ampl = H.wait_until(lambda: epics.caget(pre + 'CAV:AMPL', timeout=1.0),
                          lambda v: abs(v - 9.0) < 0.09, 120)
        assert abs(pva_value(ctx, pre + 'CAV:AMPL') - 9.0) < 0.09, ampl
        assert epics.caget(pre + 'RUN:STATUS', as_string=True) == 'running'
        assert epics.caput(pre + 'LLRF:AMPL_SP', 8.5, wait=True, timeout=10) == 1
        assert 'accepted' in epics.caget(pre + 'LLRF:AMPL_SP:MSG', as_string=True)
        H.wait_until(lambda: epics.caget(pre + 'CAV:AMPL', timeout=1.0),
                   lambda v: abs(v - 8.5) < 0.085, 60)
        assert abs(pva_value(ctx, pre + 'CAV:AMPL') - 8.5) < 0.085
        ctx.put(pre + 'TUNE:KP', 0.5, wait=True, timeout=10)
        assert pva_value(ctx, pre + 'TUNE:KP') == 0.5
        # refused by the record (outside 0.1 .. 100 MV) and by the node (not used by a PI)
        epics.caput(pre + 'LLRF:AMPL_SP', 500.0, wait=True, timeout=10)
        ctx.put(pre + 'LLRF:ADRC_KP', 1000.0, wait=True, timeout=10)
        for name, kept, why in (('LLRF:AMPL_SP', 8.5, 'outside the range'),
                                ('LLRF:ADRC_KP', 6283.2, 'not used by this node')):
            assert epics.caget(pre + name) == kept, name
            assert pva_value(ctx, pre + name) == kept, name
            assert why in epics.caget(pre + name + ':MSG', as_string=True), name
            H.wait_until(lambda: epics.caget(pre + name + '.SEVR'), lambda v: v == 1, 5)
        assert th.is_alive(), 'the run ended before the writes were done: lengthen it'
        th.join(240)
    finally:
        th.join(240)
        H.stop(pids.values())
    assert 'error' not in result, result
    res = result['res']
    assert res.status == 'completed', (res.status, res.reason)
    assert res.lockstep['exit_codes']['epics_node'] == 0
    assert leftover_processes(pids.values()) == [], pids
    # the run's nodes start once the IOC is up (its start-up is not taken from the run)
    t_ioc = H.ros_log_time(res.files['log_epics'], 'IOC up')
    t_cav = H.ros_log_time(res.files['log_cavity'], '.')
    assert t_ioc is not None and t_cav is not None and t_ioc < t_cav, (t_ioc, t_cav)
    changes = parameter_changes(res.files['bag'])
    (k_sp, sets), = changes['llrf']
    assert sets == {'setpoint_v': 8.5e6} and 0 < k_sp < res.lockstep['steps']
    assert [s for _k, s in changes['tuner']] == [{'kp': 0.5}]


NO_WRITER = """ASG(DEFAULT) { RULE(1, READ) }
ASG(READONLY) { RULE(1, READ) }
ASG(WRITERS) { RULE(1, READ) }
"""


def _ca_message(sock):
    """(command, data type, count, parameter 1, parameter 2, payload) of the next CA message."""
    import struct
    head = b''
    while len(head) < 16:
        head += sock.recv(16 - len(head))
    cmd, size, dtype, count, p1, p2 = struct.unpack('>HHHHII', head)
    body = b''
    while len(body) < size:
        body += sock.recv(size - len(body))
    return cmd, dtype, count, p1, p2, body


def raw_ca_write(port: int, name: str, value: float, user: str) -> tuple[int, int]:
    """A CA client of its own (the protocol's messages by hand, as caproto's client does) that
    sends a WRITE_NOTIFY of ``value`` (DBR_DOUBLE) whatever the access rights it was given,
    unlike libca (pyepics, caput), which refuses it itself: ``(access rights, ECA status)``."""
    import socket
    import struct

    def head(cmd, size=0, dtype=0, count=0, p1=0, p2=0):
        return struct.pack('>HHHHII', cmd, size, dtype, count, p1, p2)

    def text(t):
        b = t.encode() + b'\0'
        return b + b'\0' * (-len(b) % 8)
    u, h, n = text(user), text('anyhost'), text(name)
    with socket.create_connection(('127.0.0.1', port), timeout=10) as s:
        # VERSION 13, CLIENT_NAME, HOST_NAME, CREATE_CHAN (cid 1)
        s.sendall(head(0, 0, 0, 13) + head(20, len(u)) + u + head(21, len(h)) + h
                  + head(18, len(n), 0, 0, 1, 13) + n)
        sid = rights = None
        while sid is None:
            cmd, _t, _c, _p1, p2, _b = _ca_message(s)
            rights = p2 if cmd == 22 else rights         # ACCESS_RIGHTS
            sid = p2 if cmd == 18 else sid               # CREATE_CHAN's answer
        s.sendall(head(19, 8, 6, 1, sid, 7) + struct.pack('>d', value))   # WRITE_NOTIFY
        while True:
            cmd, _t, _c, p1, _p2, _b = _ca_message(s)
            if cmd in (19, 11):                          # WRITE_NOTIFY's answer, ERROR
                return rights, p1


#: CA status of a write refused for want of write access (caerr.h: ECA_NOWTACCESS)
ECA_NOWTACCESS = 376


def test_an_access_file_without_writers_refuses_every_write_and_logs_who(clients, tmp_path):
    """An epics_node with an access-security file that lists no writer: a CA write (pyepics),
    a CA write sent all the same by a client that ignores its access rights, and two PVA writes
    (p4p) of the writable PVs are refused by the server, the values unchanged; the node's log
    names each refused client (PV, user, host: 127.0.0.1 by IP) at connection, the raw CA write
    and the first PVA write of the channel (these two also in ``<PV>:MSG``), and no CA write of
    pyepics (libca sends none); SIGTERM stops it."""
    import getpass
    epics, ctx = clients
    pre = 'T27B:'
    acf = tmp_path / 'nobody.acf'
    acf.write_text(NO_WRITER)
    cmd = [sys.executable, '-m', 'virtual_cavity.ros.epics_node', '--ros-args',
           '-p', f"prefix:='{pre}'", '-p', f'access_file:={acf}']
    cmd += [x for k, v in SERVER.items() for x in ('-p', f'{k}:={v}')]
    log = tmp_path / 'epics_node.log'
    with open(log, 'wb') as f:
        p = subprocess.Popen(cmd, env=H.env(177), stdout=f, stderr=subprocess.STDOUT)
    try:
        assert H.wait_for_text(log, 'IOC up', 60, p), H.read(log)
        # the first connection waits on the condition (the IOC runs at nice 10); an IOC that is
        # up and never found is what a port taken by DDS gave (test_domain_ids.py): its log
        try:
            H.wait_until(lambda: epics.caget(pre + 'LLRF:AMPL_SP', timeout=1.0),
                       lambda v: v == 9.0, 120)
        except AssertionError as e:
            raise AssertionError(f'{e}; the epics_node log:\n{H.read(log)}') from None
        before = {n: epics.caget(pre + n, timeout=10) for n in ('TUNE:KP', 'LLRF:PHASE_SP')}
        pv = epics.PV(pre + 'LLRF:AMPL_SP')
        assert pv.wait_for_connection(10) and not pv.write_access
        with pytest.raises(Exception, match='[Ww]rite access denied'):
            epics.caput(pre + 'LLRF:AMPL_SP', 8.0, wait=True, timeout=5)
        assert before['TUNE:KP'] != 0.5
        assert raw_ca_write(CA_PORT, pre + 'TUNE:KP', 0.5, 'intruder') == (1, ECA_NOWTACCESS)
        for v in (8.0, 7.0):
            with pytest.raises(Exception, match='Put not permitted'):
                ctx.put(pre + 'LLRF:PHASE_SP', v, wait=True, timeout=5)
        assert epics.caget(pre + 'LLRF:AMPL_SP') == 9.0
        assert pva_value(ctx, pre + 'LLRF:AMPL_SP') == 9.0
        assert {n: epics.caget(pre + n) for n in before} == before
        me = getpass.getuser()
        for line in (f'{pre}LLRF:AMPL_SP: CA client {me}@127.0.0.1 connected with read access '
                     f'only', f'{pre}TUNE:KP: CA client intruder@127.0.0.1 connected with read',
                     f'{pre}TUNE:KP: CA write from intruder@127.0.0.1 refused by access',
                     f'{pre}LLRF:PHASE_SP: PVA write from 127.0.0.1 ({me}'):
            assert H.wait_for_text(log, line, 10, p), (line, H.read(log))
        msg = epics.caget(pre + 'LLRF:PHASE_SP:MSG', as_string=True)
        assert msg.startswith(f'PVA write from 127.0.0.1 ({me}') and 'refused' in msg, msg
        msg = epics.caget(pre + 'TUNE:KP:MSG', as_string=True)
        assert msg.startswith('CA write from intruder@127.0.0.1 refused'), msg
    finally:
        H.terminate(p, 10)
    assert p.returncode in (0, 130), H.read(log)
    assert leftover_processes([p.pid]) == []
    text = H.read(log)
    # one line per client: the second PVA write (same channel) is not seen (docs/epics.md)
    assert text.count(f'{pre}LLRF:PHASE_SP: PVA write') == 1, text
    assert f'{pre}LLRF:KP:' not in text, text      # no client of it
    # libca (pyepics) refused its write itself: the server saw none; the raw client's one write
    assert 'CA write from ' + me not in text and text.count('CA write from') == 1, text


def test_real_time_mode_rf_set_point_is_live_recorded_and_replayed_bit_for_bit(clients,
                                                                               tmp_path):
    """A real-time run (scenario realtime, the RF loop inside the cavity node): a CA write of
    LLRF:AMPL_SP = 8.5 MV is a parameter set of the cavity node, applied at the start of a
    block, said on /llrf/events and recorded; the field follows it within 1 %; vcav replay's
    re-run of the recording (the recorded piezo schedule and RF set) gives every recorded
    field bit for bit."""
    from virtual_cavity.sim.realtime import replay_realtime
    from virtual_cavity.sim.recording import parameter_changes
    epics, _ctx = clients
    pre = 'T27C:'
    sc = load_scenario('realtime')
    out = tmp_path / 'rt'
    pids = {}
    th, result = run_in_thread(sc, 5.0, out, pids, domain_id=175, real_time=True,
                               epics={'prefix': pre, **SERVER})
    try:
        H.wait_until(lambda: epics.caget(pre + 'CAV:AMPL', timeout=1.0),
                   lambda v: abs(v - 9.0) < 0.09, 60)
        assert epics.caput(pre + 'LLRF:AMPL_SP', 8.5, wait=True, timeout=10) == 1
        assert 'accepted' in epics.caget(pre + 'LLRF:AMPL_SP:MSG', as_string=True)
        H.wait_until(lambda: epics.caget(pre + 'CAV:AMPL', timeout=1.0),
                   lambda v: abs(v - 8.5) < 0.085, 10)
        assert 'setpoint_v = 8500000.0' in epics.caget(pre + 'LLRF:EVENT', as_string=True)
        assert th.is_alive(), 'the run ended before the write was done: lengthen it'
        th.join(120)
    finally:
        th.join(120)
        H.stop(pids.values())
    assert 'error' not in result, result
    res = result['res']
    assert res.status in ('completed', 'degraded'), (res.status, res.reason)
    assert leftover_processes(pids.values()) == [], pids
    bag = res.files['bag']
    (k_sp, sets), = parameter_changes(bag)['llrf']
    assert sets == {'setpoint_v': 8.5e6} and 0 < k_sp < len(res.series)
    assert abs(abs(res.series.probe[-1]) - 8.5e6) < 0.01 * 8.5e6
    _ser, rec, differ = replay_realtime(bag)
    assert differ == [] and len(rec) == len(res.series), differ

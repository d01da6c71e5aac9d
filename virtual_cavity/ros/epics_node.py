"""epics_node: a running virtual cavity served as EPICS PVs (Channel Access and PV Access) by an
embedded IOC (thin adapter; the PV table is :mod:`virtual_cavity.epics.pvs`, the IOC
:mod:`virtual_cavity.epics.ioc`, docs/epics.md says how to run it).

Inputs: the thinned live view ``/cavity/monitor`` (one message every ``monitor_every`` steps,
never the per-step topics), ``/cavity/status``, ``/llrf/events``, ``/tuner/events`` and
``/parameter_events`` (a set made by anyone, ``ros2 param set`` too, shows on the writable PV).
The read-backs are updated every ``update_period_s`` of wall time from the newest monitor
message (record time stamps: the wall clock; ``RUN:TIME``: the simulated time), the waveforms
from the monitor messages of the last 0.1 s of simulated time.

Writes: a value written to a writable PV (``LLRF:AMPL_SP``, ...) is a ROS 2 parameter set of the
controller node (``llrf_node``, ``tuner_node``; in the real-time mode the RF loop's parameters
are the ``cavity_node``'s, live there: ``virtual_cavity.ros.realtime_loop.RfLive``), through its
parameter service as ``ros2 param set`` does: the node
applies it at its next step, says so on its events topic, the time master records it in the bag
and a replay applies it at the same step.  The IOC's record waits for the answer: a value the
node refuses is refused by the record (its last accepted value kept, MINOR alarm, the reason in
``<PV>:MSG``).  A client that access security refuses to let write is a warning on the log (a
CA client at connection, a CA write sent anyway, a PVA write: :meth:`EpicsNode.log_refusals`).

A cryomodule (``cryomodule_file``, the node started in the module's namespace, ``-r
__ns:=/cm1``): one IOC serves every cavity, each a :class:`Face` of the cavity table under
``<prefix>CAV<i>:`` fed from its namespace ``/cm1/cav<i>`` and setting its own controllers
(``/cm1/cav<i>/llrf_node``, ...), and the module's PVs (:class:`ModuleFace`: the number of
cavities, the module's status, the vector sum and its set points;
:mod:`virtual_cavity.epics.cryomodule_pvs`, docs/epics.md "A cryomodule").  A single cavity's
node in a namespace (``-r __ns:=/cm1/cav3``) serves that namespace's cavity.

The node exits ``linger_s`` after the run's ``finished`` status (every cavity's), or on
SIGINT/SIGTERM; in a real-time run it runs on the CPUs the real-time loop does not own.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

from rcl_interfaces.msg import ParameterEvent
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64MultiArray, String

from virtual_cavity import paramspec as PS
from virtual_cavity.epics import access_watch
from virtual_cavity.epics import cryomodule_pvs as CPV
from virtual_cavity.epics import pvs as P
from virtual_cavity.lockstep import topics as T
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import plain, scenario_of, take_own_parameters
from virtual_cavity.ros.node_process import NodeError, own_node, run_main
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.cryomodule import calibration, cavity_scenarios, load_cryomodule
from virtual_cavity.sim.cryomodule_lockstep import vector_sum_namespace
from virtual_cavity.threads import (give_up_realtime_scheduling, keep_off_realtime_cpu,
                                    realtime_threads, realtime_threads_normal)

NODE_NAME = 'epics_node'


class _Follows:
    """What a face's writable PVs share: ``follow`` ({writable PV: value} set elsewhere,
    parameter events, for the next update) under ``lock``."""

    def take_follow(self) -> dict[str, float]:
        """The writable PVs set elsewhere since the last call (their records follow)."""
        with self.lock:
            follow, self.follow = self.follow, {}
        return follow


class Face(_Follows):
    """One cavity served: the PVs of the cavity table under ``prefix`` fed from the contract
    in namespace ``ns`` ('' = the root, a single cavity's run; ``/cm1/cav3``), its writable PVs
    ``settings`` set on the nodes ``targets`` ({role: the node's full name}).  ``llrf_events``:
    the topic of its RF controller's events (in the vector_sum topology the vector-sum
    controller's).  Its errors are against ``setpoint()`` ((MV, deg); default its own
    ``LLRF:AMPL_SP`` and ``LLRF:PHASE_SP``)."""

    #: monitor rows kept by step (the vector sum is formed at a step every cavity has sent)
    RECENT = 256

    def __init__(self, node: Node, lock, ns: str, prefix: str, scenario, settings, targets,
                 monitor_every: int, llrf_events: str = ''):
        self.ns, self.prefix, self.scenario, self.lock = ns, prefix, scenario, lock
        self.settings, self.targets = tuple(settings), dict(targets)
        self.ctx = P.Context.of(scenario)
        self.values = start_values(scenario, self.settings)
        self.setpoint = self._own_setpoint
        self.row = None            # the newest monitor message (its data)
        self.recent: dict[int, object] = {}
        self.n_monitor = 0
        self.window = P.Window(P.waveform_points(self.ctx.ts_s, monitor_every))
        self.status = ''
        self.quench = False
        self.events = {'llrf': '', 'tuner': ''}
        self.records = None
        #: the writable PVs whose write is being processed (their record is locked meanwhile)
        self.writing: set[str] = set()
        #: {writable PV: value} set elsewhere (parameter events), for the next update
        self.follow: dict[str, float] = {}
        t = T.in_namespace(ns)
        node.create_subscription(Float64MultiArray, t.MONITOR, self._on_monitor,
                                 Q.monitor_reader_qos())
        node.create_subscription(String, t.STATUS, self._on_status, Q.status_qos())
        for role, topic in (('llrf', llrf_events or t.EVENTS['llrf']),
                            ('tuner', t.EVENTS['tuner'])):
            node.create_subscription(String, topic,
                                     lambda m, role=role: self._on_event(role, m), Q.status_qos())

    def _own_setpoint(self) -> tuple[float, float]:
        return self.values.get('LLRF:AMPL_SP', 0.0), self.values.get('LLRF:PHASE_SP', 0.0)

    def _on_monitor(self, msg) -> None:
        """One or more rows of ``topics.MONITOR_FIELDS`` (the lockstep batches them)."""
        data, w = msg.data, len(T.MONITOR_FIELDS)
        if not data or len(data) % w:
            return
        with self.lock:
            for i in range(0, len(data), w):
                row = data[i:i + w]
                self.row = row
                self.recent[int(row[0])] = row
                if len(self.recent) > self.RECENT:
                    del self.recent[next(iter(self.recent))]
                self.n_monitor += 1
                self.window.append(self.readings(row))

    def readings(self, row) -> dict[str, float]:
        """The scalar read-backs of the monitor row ``row``."""
        return P.readings(row, self.ctx, *self.setpoint())

    def _on_status(self, msg) -> None:
        self.status = msg.data
        if msg.data.startswith(T.STATUS_FINISHED_PREFIX):
            self.quench = self.quench or T.parse_finished(msg.data)[0] == 'quench'

    def _on_event(self, role: str, msg) -> None:
        self.events[role] = msg.data
        if role == 'llrf' and msg.data.startswith('quench detected'):
            self.quench = True

    def finished(self) -> bool:
        """The run of this cavity has ended (its ``finished`` status came)."""
        return self.status.startswith(T.STATUS_FINISHED_PREFIX)

    def publish(self) -> None:
        """The read-backs from the newest monitor message, the waveforms, status and events."""
        rec = self.records
        with self.lock:
            row = self.row
            waves = self.window.arrays() if row is not None else None
            values = self.readings(row) if row is not None else None
        for name, v in self.take_follow().items():
            rec.set_quiet(name, v)
        if values is not None:
            for name, v in values.items():
                rec.set(name, v)
            for name, a in waves.items():
                rec.set(name, a)
        rec.set('CAV:QUENCH', int(self.quench))
        rec.set('RUN:STATUS', self.status[:P.LONG_STRING - 1])
        rec.set('LLRF:EVENT', self.events['llrf'][:P.LONG_STRING - 1])
        rec.set('TUNE:EVENT', self.events['tuner'][:P.LONG_STRING - 1])


class ModuleFace(_Follows):
    """A cryomodule's own PVs under the module's ``prefix`` (:mod:`virtual_cavity.epics.cryomodule_pvs`):
    the number of cavities, the topology, the module's run status and time from the cavity
    faces ``cavities``; in the vector_sum topology the vector sum of the cavities' measured
    probes (the calibration of ``cms``) and the vector-sum controller's set points, set on
    ``<module_ns>/vector_sum/llrf_node``, whose errors the cavities' are against."""

    def __init__(self, node: Node, lock, cms, module_ns: str, prefix: str, cavities: list[Face]):
        self.cms, self.prefix, self.cavities, self.lock = cms, prefix, cavities, lock
        self.scenario = cms.base
        self.vector_sum = cms.cm.topology == 'vector_sum'
        self.readbacks, self.settings = CPV.module_pvs(cms.cm.topology)
        vs_ns = vector_sum_namespace(module_ns)
        self.targets = {'llrf': f'{vs_ns}/llrf_node'}
        self.values = {s.name: s.from_param(getattr(cms.base.llrf, s.param))
                       for s in self.settings}
        self.cal = calibration(cms)
        self.event = ''
        self.records = None
        self.writing: set[str] = set()
        self.follow: dict[str, float] = {}
        if self.vector_sum:
            node.create_subscription(String, T.in_namespace(vs_ns).EVENTS['llrf'],
                                     self._on_event, Q.status_qos())
            base_deg = cms.base.llrf.setpoint_phase_deg
            for i, face in enumerate(cavities):
                face.setpoint = lambda i=i: self._cavity_setpoint(i, base_deg)

    def _on_event(self, msg) -> None:
        self.event = msg.data

    def _cavity_setpoint(self, i: int, base_deg: float) -> tuple[float, float]:
        deg = self.values['VSUM:PHASE_SP']
        return self.values['VSUM:AMPL_SP'], CPV.meant_phase_deg(self.cal[i:i + 1], deg,
                                                                base_deg)[0]

    def publish(self) -> None:
        """The module's read-backs (and the vector sum's) from the cavities' newest rows."""
        rec = self.records
        with self.lock:
            ks = [int(f.row[0]) for f in self.cavities if f.row is not None]
            k = min(ks) if len(ks) == len(self.cavities) else None
            rows = [f.recent.get(k) for f in self.cavities] if k is not None else []
        for name, v in self.take_follow().items():
            rec.set_quiet(name, v)
        rec.set('N_CAVITIES', len(self.cavities))
        rec.set('TOPOLOGY', self.cms.cm.topology)
        rec.set('RUN:STATUS', CPV.module_status(f.status for f in self.cavities)[
            :P.LONG_STRING - 1])
        if k is not None:
            rec.set('RUN:TIME', k * self.scenario.plant.ts_s)
        if self.vector_sum:
            rec.set('VSUM:EVENT', self.event[:P.LONG_STRING - 1])
            if rows and all(r is not None for r in rows):
                vs = CPV.vector_sum(rows, self.cal)
                for name, v in CPV.vector_sum_readings(vs, self.values['VSUM:AMPL_SP'],
                                                       self.values['VSUM:PHASE_SP']).items():
                    rec.set(name, v)


def start_values(sc, settings) -> dict[str, float]:
    """{writable PV: its value in the scenario ``sc``, in the PV's unit}."""
    return {s.name: s.from_param(getattr(sc.llrf if s.role == 'llrf' else sc.tuner, s.param))
            for s in settings}


class EpicsNode:
    """The node: parameters, the faces (one cavity, or a cryomodule's cavities and its module
    PVs), parameter clients and the IOC (started in :meth:`start_ioc`), then :meth:`spin`."""

    OWN = PS.defaults(NP.EpicsNodeParams)

    def __init__(self):
        self.node = own_node(Node(NODE_NAME, automatically_declare_parameters_from_overrides=True))
        own, rest = take_own_parameters(self.node, self.OWN)
        why = PS.outside(NP.EpicsNodeParams, own)
        if why:
            raise NodeError(why)
        self.own = own
        self.log = self.node.get_logger()
        self.lock = threading.Lock()
        self.done_at = None        # monotonic time of the last 'finished' status
        n = self.node
        ns = n.get_namespace().rstrip('/')
        if own['cryomodule_file']:
            self.faces, self.module = self._cryomodule_faces(own, ns or T.MODULE_NAMESPACE)
        else:
            why = CPV.prefix_problem(own['prefix'])
            if why:
                raise NodeError(f"parameter 'prefix': {why}")
            sc = self._scenario(own, rest)
            self.faces, self.module = [Face(n, self.lock, ns, own['prefix'], sc, P.SETTINGS,
                                            self._targets(ns), own['monitor_every'])], None
        n.create_subscription(ParameterEvent, T.PARAMETER_EVENTS, self._on_parameter_event, 100)
        targets = {t for f in self.served() for t in f.targets.values()}
        self.clients = {t: AsyncParameterClient(n, t) for t in sorted(targets)}
        #: the watch of the clients access security refuses (access_watch), made with the IOC
        self.watch = None

    def _targets(self, ns: str, roles=('llrf', 'tuner')) -> dict[str, str]:
        """{role: full name of the node its writable PVs set} in namespace ``ns``."""
        llrf = 'cavity_node' if self.own['real_time'] else 'llrf_node'
        return {r: f'{ns}/{llrf if r == "llrf" else "tuner_node"}' for r in roles}

    def _cryomodule_faces(self, own, module_ns: str):
        """The faces of the cryomodule of ``cryomodule_file``: one per cavity in
        ``<module_ns>/cav<i>`` under ``<prefix>CAV<i>:``, and the module's."""
        try:
            cms = load_cryomodule(own['cryomodule_file'])
        except ConfigError as e:
            raise NodeError(f"parameter 'cryomodule_file': {e}") from None
        topology = cms.cm.topology
        why = CPV.prefix_problem(own['prefix'], cms.n, topology)
        if why:
            raise NodeError(f"parameter 'prefix': {why}")
        vs = topology == 'vector_sum'
        vs_events = T.in_namespace(vector_sum_namespace(module_ns)).EVENTS['llrf'] if vs else ''
        faces = []
        for i, sc in enumerate(cavity_scenarios(cms)):
            ns = T.cavity_namespace(i, module_ns)
            faces.append(Face(self.node, self.lock, ns, CPV.cavity_prefix(own['prefix'], i), sc,
                              CPV.cavity_settings(topology),
                              self._targets(ns, ('tuner',) if vs else ('llrf', 'tuner')),
                              own['monitor_every'], vs_events))
        return faces, ModuleFace(self.node, self.lock, cms, module_ns, own['prefix'], faces)

    def served(self) -> list:
        """Every face with PVs: the cavities', then the module's."""
        return self.faces + ([self.module] if self.module is not None else [])

    def _scenario(self, own, rest):
        """The run's scenario: ``scenario_file`` (the controllers' sections with it), else the
        shared section given to this node with the controllers' defaults."""
        if own['scenario_file']:
            try:
                return load_scenario(own['scenario_file'])
            except ConfigError as e:
                raise NodeError(f"parameter 'scenario_file': {e}") from None
        return scenario_of(self.node, rest, '/**')

    # --- the IOC -------------------------------------------------------------------------

    def _records(self, ioc):
        """The records of every face (the factory :func:`virtual_cavity.epics.ioc.start`
        calls); each face gets its own."""
        for f in self.faces:
            f.records = ioc.Records(f.prefix, f.scenario, f.window.n, f.values,
                                    lambda s, v, f=f: self._on_write(f, s, v),
                                    settings=f.settings)
        m = self.module
        if m is not None:
            m.records = ioc.Records(m.prefix, m.scenario, 2, m.values,
                                    lambda s, v: self._on_write(m, s, v),
                                    readbacks=m.readbacks, waveforms=(), settings=m.settings)
        return [f.records for f in self.served()]

    def start_ioc(self) -> None:
        """The server's environment, the records, access security, ``iocInit``."""
        # local: softioc loads EPICS base at import; the node's --help needs none of it
        from virtual_cavity.epics import ioc
        own = self.own
        try:
            access = ioc.access_file(own['access_file'])
        except ValueError as e:
            raise NodeError(f"parameter 'access_file': {e}") from None
        os.environ.update(ioc.server_env(own['interfaces'], own['ca_port'], own['pva_port'],
                                         own['pva_udp_port']))
        # no SCHED_FIFO for the IOC's threads (EPICS gives them up to priority 70 when it may:
        # above the run's nodes, and above a real-time run's loop): the one made at softioc's
        # import back under SCHED_OTHER, then CAP_SYS_NICE dropped, so that EPICS makes none
        # (the order matters: without the capability a thread cannot leave SCHED_FIFO)
        moved = realtime_threads_normal()
        no_fifo = give_up_realtime_scheduling()
        recs, took, self.watch = ioc.start(lambda: self._records(ioc), access)
        # a real-time run's loop owns a CPU: keep off it (a lockstep has no such CPU); below
        # the run's nodes in any case
        cpus = f'; {keep_off_realtime_cpu()}' if own['real_time'] else ''
        cpus += f'; nice {os.nice(own["nice"])}'
        cpus += '; clients refused by access security logged' + ''.join(
            f'; not for {server}: {path}: {why}' for server, path, why in self.watch.missing)
        cpus += (f'; {moved} threads from SCHED_FIFO to SCHED_OTHER, CAP_SYS_NICE dropped: '
                 f'{no_fifo}; threads under SCHED_FIFO now: {realtime_threads()}')
        what = (f'{len(self.faces)} cavities of {self.module.cms.cm.topology} under '
                f'{own["prefix"]!r}CAV<i>: and the module\'s' if self.module else '')
        self.log.info(f'IOC up in {took:.2f} s: {sum(len(r.rec) for r in recs)} PVs under '
                      f'{own["prefix"]!r}{" (" + what + ")" if what else ""} on '
                      f'{own["interfaces"]} (CA port {own["ca_port"]}, '
                      f'PVA port {own["pva_port"]}); access security {access}{cpus}')
        if own['ready_file']:
            Path(own['ready_file']).write_text('')

    def _on_write(self, face, s: P.WritePv, value: float) -> str:
        """A write inside the PV's range (the IOC's server thread): the parameter set of the
        controller node, waited for; '' = accepted, else the reason."""
        target = face.targets[s.role]
        client = self.clients[target]
        pv = face.prefix + s.name
        if not client.services_are_ready():
            why = f'{value!r} {s.unit} refused: {target} does not answer (no run?)'
            self.log.warning(f'{pv}: {why}')
            return why
        done = threading.Event()
        with self.lock:
            face.writing.add(s.name)
        try:
            fut = client.set_parameters([Parameter(s.param, value=s.to_param(value))])
            fut.add_done_callback(lambda _f: done.set())
            answered = done.wait(_WRITE_WAIT_S)
        finally:
            with self.lock:
                face.writing.discard(s.name)
                face.follow.pop(s.name, None)
        if not answered:
            why = f'{value!r} {s.unit} refused: no answer from {target} within {_WRITE_WAIT_S:g} s'
        else:
            r = fut.result().results[0]
            why = '' if r.successful else f'{value!r} {s.unit} refused by {target}: {r.reason}'
        if why:
            self.log.warning(f'{pv}: {why}')
        else:
            self.log.info(f'{pv} = {value!r} {s.unit}: {target} {s.param} set')
            with self.lock:
                face.values[s.name] = value
        return why

    def log_refusals(self) -> int:
        """The clients that access security refuses to let write, since the last call, on the
        log (a refused write's reason in ``<PV>:MSG`` too, as a value refused by the node is);
        returns how many lines (docs/epics.md "Who may write")."""
        lines = access_watch.messages(self.watch.take(), '')
        # the longest prefix first: a module's prefix is the start of its cavities'
        faces = sorted(self.served(), key=lambda f: -len(f.prefix))
        for name, server, what in lines:
            self.log.warning(f'{name}: {what}')
            if server not in ('PVA', 'CA write'):
                continue
            for f in faces:
                rest = name[len(f.prefix):]
                if name.startswith(f.prefix) and rest + P.MSG in f.records.rec:
                    f.records.rec[rest + P.MSG].set(what[:P.LONG_STRING - 1])
                    break
        return len(lines)

    # --- inputs --------------------------------------------------------------------------

    def _on_parameter_event(self, ev) -> None:
        """A set accepted by a controller node (by us or anyone): the writable PV follows at
        the next update (not the one being written: its record is locked by the write, and it
        takes the value when the write is accepted)."""
        for face in self.served():
            for s in face.settings:
                if face.targets[s.role] != ev.node:
                    continue
                for p in ev.changed_parameters:
                    if p.name == s.param:
                        value = s.from_param(plain(Parameter.from_parameter_msg(p).value))
                        with self.lock:
                            face.values[s.name] = value
                            if s.name not in face.writing:
                                face.follow[s.name] = value

    # --- output --------------------------------------------------------------------------

    def publish(self) -> None:
        """Every face's read-backs (:meth:`Face.publish`, :meth:`ModuleFace.publish`)."""
        for f in self.served():
            f.publish()
        if self.done_at is None and all(f.finished() for f in self.faces):
            self.done_at = time.monotonic()

    def spin(self) -> int:
        """Serve until ``linger_s`` after the run's end (every cavity's ``finished``; or
        SIGINT/SIGTERM)."""
        ex = SingleThreadedExecutor()
        ex.add_node(self.node)
        period = self.own['update_period_s']
        t_next = t_threads = time.monotonic()
        updates = moved = refusals = 0
        try:
            while True:
                ex.spin_once(timeout_sec=min(period, 0.05))
                now = time.monotonic()
                if now >= t_next:
                    t_next = now + period
                    self.publish()
                    updates += 1
                    refusals += self.log_refusals()
                    if now >= t_threads:     # should one be SCHED_FIFO all the same
                        t_threads = now + THREADS_EVERY_S
                        moved = max(moved, realtime_threads())
                if self.done_at is not None and now - self.done_at > self.own['linger_s']:
                    break
        except (KeyboardInterrupt, ExternalShutdownException):
            return 130
        finally:
            status = (self.module and CPV.module_status(f.status for f in self.faces)
                      or self.faces[0].status)
            self.log.info(f'stopping: {status or "no status"}; '
                          f'{sum(f.n_monitor for f in self.faces)} monitor '
                          f'messages, {updates} updates; {refusals} refusals by access '
                          f'security; at most {moved} threads under '
                          f'SCHED_FIFO; cpu {time.process_time():.2f} s')
            ex.remove_node(self.node)
            ex.shutdown(0)
        return 0


#: how often the node counts its threads under SCHED_FIFO (none expected; the log says) [s]
THREADS_EVERY_S = 1.0
#: seconds a write waits for the controller node's answer (the tuner node answered its
#: parameter services in 0.29-0.42 s under the lockstep, machine loaded: docs/nodes.md)
_WRITE_WAIT_S = 5.0


def _body(argv):
    """epics_node: the virtual cavity as EPICS PVs (CA and PVA; ROS 2 node).

usage: epics_node --ros-args [--params-file FILE] -p prefix:=VCAV: [-p name:=value ...]

  reads /cavity/monitor (the thinned live view), /cavity/status, /llrf/events, /tuner/events,
  /parameter_events; serves PREFIX + CAV:AMPL, CAV:PHASE, CAV:DETUNING, ... (docs/epics.md);
  a write to LLRF:AMPL_SP, LLRF:KP, TUNE:KP, ... is a parameter set of the controller node.
  parameters: prefix, interfaces (127.0.0.1), ca_port, pva_port, pva_udp_port, access_file,
  scenario_file, cryomodule_file, real_time, monitor_every, update_period_s, linger_s, nice
  (docs/parameters.md).  A cryomodule: -r __ns:=/cm1 -p cryomodule_file:=FILE serves every
  cavity under PREFIX + CAV<i>: and the module's PVs under PREFIX (docs/epics.md).
"""
    node = EpicsNode()
    node.start_ioc()
    return node.spin()


def main(args=None) -> int:
    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())

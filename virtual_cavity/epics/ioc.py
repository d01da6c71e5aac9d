"""The epics_node's embedded IOC (pythonSoftIOC): the records of the PV table, served over
Channel Access and PV Access from the same records, with access security.

Why pythonSoftIOC: one IOC serves both protocols (CA through EPICS base's RSRV, PVA through
PVXS's QSRV) from the records' own fields (units, precision, alarm limits, time stamps), the way
a lab's IOCs do, and EPICS access security applies to both; caproto would have given CA only.
Its ``iocInit`` can happen once per process, so the IOC lives in a process of its own (the
epics_node).  What it needs before ``iocInit`` is in the environment (:func:`server_env`):
the interfaces served (``EPICS_CAS_INTF_ADDR_LIST``, ``EPICS_PVAS_INTF_ADDR_LIST``; default
127.0.0.1: this host only) and the ports.

Access security (:func:`access_file`): the ASG file ``vcav.acf`` next to this module (shipped to
``share/virtual_cavity/epics/`` too) lets everyone read and only 127.0.0.1 write the writable
PVs (``ASG(WRITERS)``); the read-backs are in ``ASG(READONLY)`` (no writer).  Hosts are
compared by IP address (``asCheckClientIP = 1``): the name a CA client reports is its own
choice.  Accepted writes are logged by the IOC (TRAPWRITE: client, host, PV, old and new value);
the clients access security refuses by the epics_node, from :mod:`virtual_cavity.epics.access_watch`
(installed by :func:`start` before ``iocInit``).

A value written to a writable PV is checked by :class:`Records`' validation hook: outside the
range the parameter declares it is refused at once; inside, ``on_write`` (the node: a ROS 2
parameter set of the controller node, waited for) accepts it or gives the reason.  A refused
value leaves the record at its last accepted value, in MINOR alarm (status WRITE), with the
reason in ``<PV>:MSG``.  The range is the record's LOPR/HOPR, not DRVL/DRVH: an ``ao`` record
clamps a value beyond DRVL/DRVH to the limit before any hook sees it, which would set the
limit instead of refusing the value.
"""
from __future__ import annotations

import atexit
import ctypes
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from epicscorelibs import path as epics_path
from epicscorelibs.ioc import Com, dbCore
from setuptools_dso.runtime import find_dso
from softioc import alarm, asyncio_dispatcher, builder, imports, softioc

from virtual_cavity.epics import access_watch
from virtual_cavity.epics import pvs as P

#: the default access-security file (readers everyone, writers 127.0.0.1)
DEFAULT_ACCESS_FILE = Path(__file__).with_name('vcav.acf')
#: the default interfaces served: this host only
LOCALHOST = '127.0.0.1'
#: seconds after a write's processing at which its alarm is set or cleared
ALARM_DELAY_S = 0.05


def server_env(interfaces: str = LOCALHOST, ca_port: int = 5064, pva_port: int = 5075,
               pva_udp_port: int = 5076) -> dict[str, str]:
    """The EPICS server variables of the IOC: the interfaces served (space separated
    addresses) and the ports of CA (TCP and UDP), PVA (TCP) and PVA's UDP search.  Beacons go
    to the served addresses only."""
    return {'EPICS_CAS_INTF_ADDR_LIST': interfaces, 'EPICS_CA_SERVER_PORT': str(ca_port),
            'EPICS_CAS_SERVER_PORT': str(ca_port), 'EPICS_CAS_BEACON_ADDR_LIST': interfaces,
            'EPICS_CAS_AUTO_BEACON_ADDR_LIST': 'NO',
            'EPICS_PVAS_INTF_ADDR_LIST': interfaces, 'EPICS_PVAS_SERVER_PORT': str(pva_port),
            'EPICS_PVAS_BROADCAST_PORT': str(pva_udp_port),
            'EPICS_PVAS_BEACON_ADDR_LIST': interfaces, 'EPICS_PVAS_AUTO_BEACON_ADDR_LIST': 'NO'}


def access_file(path: str | os.PathLike = '') -> Path:
    """The access-security file to use: ``path``, or the default; ValueError naming it when it
    is not a readable file."""
    p = Path(path) if path else DEFAULT_ACCESS_FILE
    if not p.is_file():
        raise ValueError(f'access-security file {str(p)!r}: not a file')
    return p.resolve()


def _limits_fields(lim: P.Limits | None) -> dict:
    if lim is None:
        return {}
    return {'LOLO': lim.lolo, 'LOW': lim.low, 'HIGH': lim.high, 'HIHI': lim.hihi,
            'LLSV': 'MAJOR', 'LSV': 'MINOR', 'HSV': 'MINOR', 'HHSV': 'MAJOR'}


class Records:
    """The records of the PV table for the scenario ``sc`` under ``prefix`` (verbatim), made
    and served by :meth:`start`; the node feeds them with :meth:`set` and the waveforms.
    ``readbacks``, ``waveforms``, ``settings``: the PVs (default the single cavity's table; a
    cryomodule's cavities and its module PVs: :mod:`virtual_cavity.epics.cryomodule_pvs`).

    ``on_write(pv, value)`` is called for a write inside the PV's range, from the CA/PVA
    server's thread (it may block: the node waits for the controller node's answer); it returns '' when the value is
    accepted, else the reason.  ``initial`` gives the writable PVs' starting values
    ({name: value in the PV's unit}).
    """

    def __init__(self, prefix: str, sc, n_wave: int, initial: dict[str, float],
                 on_write: Callable[[P.WritePv, float], str], readbacks=P.READBACKS,
                 waveforms=P.WAVEFORMS, settings=P.SETTINGS):
        self.prefix, self.on_write = prefix, on_write
        self.limits = P.alarm_limits(sc)
        builder.SetSimpleRecordNames(None, '')
        self.rec: dict[str, object] = {}
        #: the writable PVs in alarm after a refused write
        self.alarmed: set[str] = set()
        for p in readbacks:
            self.rec[p.name] = self._readback(p)
        for w in waveforms:
            self.rec[w.name] = builder.WaveformIn(prefix + w.name, length=n_wave, EGU=w.unit,
                                                  PREC=w.prec, DESC=w.text[:40], ASG='READONLY',
                                                  initial_value=np.zeros(0))
        for s in settings:
            self.rec[s.name + P.MSG] = builder.longStringIn(
                prefix + s.name + P.MSG, length=P.LONG_STRING, ASG='READONLY', initial_value='')
            self.rec[s.name] = self._setting(s, initial[s.name])

    def _readback(self, p: P.ReadPv):
        name, lim = self.prefix + p.name, self.limits.get(p.alarm) if p.alarm else None
        if p.record == 'longStringIn':
            return builder.longStringIn(name, length=P.LONG_STRING, ASG='READONLY',
                                        initial_value='')
        if p.record == 'longin':
            return builder.longIn(name, EGU=p.unit, DESC=p.text[:40], ASG='READONLY',
                                  initial_value=0)
        if p.record == 'bi':
            return builder.boolIn(name, ZNAM='no', ONAM='quench detected', OSV='MAJOR',
                                  ASG='READONLY', initial_value=0)
        return builder.aIn(name, EGU=p.unit, PREC=p.prec, DESC=p.text[:40], ASG='READONLY',
                           initial_value=0.0, **_limits_fields(lim))

    def _setting(self, s: P.WritePv, value: float):
        lo, hi = s.limits()
        return builder.aOut(self.prefix + s.name, EGU=s.unit, PREC=s.prec, DESC=s.text[:40],
                            LOPR=lo, HOPR=hi, ASG='WRITERS', initial_value=value,
                            validate=lambda rec, v, s=s: self._validate(s, rec, v))

    def _validate(self, s: P.WritePv, rec, value: float) -> bool:
        """The validation hook of a writable PV (see the module docstring)."""
        lo, hi = s.limits()
        if not lo <= value <= hi:
            why = (f'{value!r} {s.unit} refused: outside the range of {s.param} '
                   f'({lo:g} .. {hi:g} {s.unit})')
        else:
            why = self.on_write(s, value)
        msg = self.rec[s.name + P.MSG]
        # the alarm is set (or cleared) ALARM_DELAY_S after this processing (the record is
        # locked during it, and its value is the accepted one only once it has ended)
        if why:
            msg.set(why[:P.LONG_STRING - 1])
            self.alarmed.add(s.name)
            threading.Timer(ALARM_DELAY_S, rec.set_alarm,
                            (alarm.MINOR_ALARM, alarm.WRITE_ALARM)).start()
            return False
        msg.set(f'{value!r} {s.unit} accepted: {s.param} set')
        if s.name in self.alarmed:
            self.alarmed.discard(s.name)
            threading.Timer(ALARM_DELAY_S, rec.set_alarm,
                            (alarm.NO_ALARM, alarm.NO_ALARM)).start()
        return True

    def set(self, name: str, value) -> None:
        """The read-back ``name`` (after the prefix) to ``value`` (time stamp: now)."""
        self.rec[name].set(value)

    def set_quiet(self, name: str, value) -> None:
        """A writable PV to ``value`` without calling its hook (a set made elsewhere, e.g.
        ``ros2 param set``, seen on the parameter events)."""
        self.rec[name].set(value, process=False)


def start(records_factory: Callable[[], object],
          access: Path) -> tuple[object, float, access_watch.Watch]:
    """Make the records (``records_factory()``: a :class:`Records` or several), load them,
    install access security with write logging and the watch of the clients it refuses
    (:mod:`virtual_cavity.epics.access_watch`: CA and PVA), and start the IOC (``iocInit``,
    once per process); returns the records, the seconds it took and the watch."""
    t0 = time.monotonic()
    recs = records_factory()
    builder.LoadDatabase()
    ctypes.c_int.in_dll(dbCore, 'asCheckClientIP').value = 1
    imports.install_pv_logging(str(access))       # asSetFilename + the TRAPWRITE listener
    # QSRV's library, loaded here rather than in iocInit (as softioc does, RTLD_GLOBAL: the
    # same handle then), so that the watch is in place before any client can connect
    pvxs_ioc = find_dso('pvxslibs.lib.pvxsIoc')
    ctypes.CDLL(pvxs_ioc, ctypes.RTLD_GLOBAL)
    watch = access_watch.Watch(Com, {'CA': epics_path.get_lib('dbCore'), 'PVA': pvxs_ioc},
                               'WRITERS')
    atexit.register(watch.restore)
    softioc.iocInit(asyncio_dispatcher.AsyncioDispatcher())
    return recs, time.monotonic() - t0, watch

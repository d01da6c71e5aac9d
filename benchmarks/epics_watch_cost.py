"""Benchmark: what the epics_node's access watch (virtual_cavity/epics/access_watch.py) costs a
permitted write.  The watch's function runs at each CA write's check (RSRV's rsrvCheckPut) and
at each registration with access security, never per update.

Pairs of IOC processes, alternating (A: without the watch, B: with it; the order A B, B A, ...),
each with one ``ao`` record of ASG WRITERS under the shipped access-security file (this host may
write) and a client process that makes N CA puts (pyepics, ``wait=True``) and then N PVA puts
(p4p, ``wait=True``) on it: the seconds per put of each, the load average before and after.

    python benchmarks/epics_watch_cost.py [--pairs 2] [--puts 300]
"""
import argparse
import ctypes
import os
import statistics
import subprocess
import sys

#: the benchmark's own ports (no other IOC is met)
CA_PORT, PVA_PORT, PVA_UDP_PORT = 6964, 6975, 6976
PV = 'BW27:SP'

CLIENT = """
import sys, time, epics
from p4p.client.thread import Context
n = int(sys.argv[1])
pv = epics.PV({pv!r}); assert pv.wait_for_connection(10)
c = Context('pva', nt=False); c.get({pv!r}, timeout=10)
t0 = time.perf_counter()
for i in range(n): pv.put(1.0 + i % 2, wait=True)
t1 = time.perf_counter()
for i in range(n): c.put({pv!r}, 1.0 + i % 2, wait=True)
t2 = time.perf_counter()
print((t1 - t0) / n, (t2 - t1) / n)
"""


def server_env() -> dict:
    from virtual_cavity.epics.ioc import server_env as env
    return env('127.0.0.1', CA_PORT, PVA_PORT, PVA_UDP_PORT)


def client_env() -> dict:
    return dict(os.environ, EPICS_CA_ADDR_LIST='127.0.0.1', EPICS_CA_AUTO_ADDR_LIST='NO',
                EPICS_CA_SERVER_PORT=str(CA_PORT), EPICS_PVA_ADDR_LIST='127.0.0.1',
                EPICS_PVA_AUTO_ADDR_LIST='NO', EPICS_PVA_SERVER_PORT=str(PVA_PORT),
                EPICS_PVA_BROADCAST_PORT=str(PVA_UDP_PORT))


def serve(watch: bool, puts: int) -> None:
    """One IOC (this process), its client, the client's figures on stdout."""
    os.environ.update(server_env())
    from epicscorelibs import path as epics_path
    from epicscorelibs.ioc import Com, dbCore
    from setuptools_dso.runtime import find_dso
    from softioc import asyncio_dispatcher, builder, imports, softioc

    from virtual_cavity.epics import access_watch, ioc
    builder.SetSimpleRecordNames(None, '')
    builder.aOut(PV, ASG='WRITERS', initial_value=9.0)
    builder.LoadDatabase()
    ctypes.c_int.in_dll(dbCore, 'asCheckClientIP').value = 1
    imports.install_pv_logging(str(ioc.DEFAULT_ACCESS_FILE))
    pvxs_ioc = find_dso('pvxslibs.lib.pvxsIoc')
    ctypes.CDLL(pvxs_ioc, ctypes.RTLD_GLOBAL)
    if watch:
        w = access_watch.Watch(Com, {'CA': epics_path.get_lib('dbCore'), 'PVA': pvxs_ioc})
        assert not w.missing, w.missing
    softioc.iocInit(asyncio_dispatcher.AsyncioDispatcher())
    out = subprocess.run([sys.executable, '-c', CLIENT.format(pv=PV), str(puts)],
                         env=client_env(), capture_output=True, text=True, timeout=600)
    print(out.stdout.strip() or out.stderr.strip()[-500:], flush=True)
    os._exit(0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--pairs', type=int, default=2)
    ap.add_argument('--puts', type=int, default=300)
    ap.add_argument('--serve', choices=('A', 'B'), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve:
        serve(a.serve == 'B', a.puts)
    order = [m for i in range(a.pairs) for m in (('A', 'B') if i % 2 == 0 else ('B', 'A'))]
    res = {'A': [], 'B': []}
    print(f'load before {os.getloadavg()[0]:.2f}')
    for m in order:
        out = subprocess.run([sys.executable, __file__, '--serve', m, '--puts', str(a.puts)],
                             capture_output=True, text=True, timeout=900).stdout.split()
        ca, pva = float(out[-2]), float(out[-1])
        res[m].append((ca, pva))
        print(f'{m}: CA {ca * 1e3:.3f} ms, PVA {pva * 1e3:.3f} ms per put', flush=True)
    print(f'load after {os.getloadavg()[0]:.2f}')
    for m in 'AB':
        print(f'{m} mean: CA {statistics.mean(x[0] for x in res[m]) * 1e3:.3f} ms, '
              f'PVA {statistics.mean(x[1] for x in res[m]) * 1e3:.3f} ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())

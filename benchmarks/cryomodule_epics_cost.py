"""Benchmark: what serving a cryomodule as EPICS PVs costs its lockstep (docs/epics.md "A
cryomodule"), and whether one IOC for every cavity or one epics_node per cavity namespace
costs it less.

Runs of the same cryomodule (``config/cryomodule.yaml``, ``--n`` cavities, per_cavity, over
ROS 2 in lockstep, no bag) in rounds, each round one run of every mode, the order rotating
from round to round:

* ``none``: no epics_node;
* ``one``: ``run_cryomodule_distributed(..., epics=...)``, one epics_node (one IOC) serving
  every cavity and the module (what ``vcav run cryomodule --epics`` starts);
* ``per_cavity``: one single-cavity epics_node per cavity namespace (``-r __ns:=/cm1/cav<i>``,
  ports of its own: one host has one CA server per port), started by hand before the run as a
  user would, each waited for until its IOC is up.

With an epics_node a client process holds CA monitors of every cavity's ``CAV:AMPL`` and
``CAV:AMPL:WF`` (as a panel does).  The rate of a run: the slowest cavity's steps over its
lockstep's wall time (``cavity_run.json``, start-up excluded); the load average before and
after each run; the CPU time the epics_node(s) took (their logs' last line: start-up, about
1.7 s each, included).

    python benchmarks/cryomodule_epics_cost.py [--n 4] [--rounds 4] [--duration 0.05]
"""
import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from virtual_cavity.epics.cryomodule_pvs import cavity_prefix
from virtual_cavity.lockstep import topics as T
from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed
from virtual_cavity.orchestration.orchestrate import leftover_processes, ros_env
from virtual_cavity.sim import cryomodule as CM

#: the benchmark's own ports: the one IOC's, and cavity i's in per_cavity mode (+ 10 i)
CA, PVA, PVA_UDP = 6564, 6575, 6576
PREFIX = 'BENCH:CM1:'

#: the CA client (a process of its own): monitors of the names in argv[3:], until argv[2]
#: exists; it prints the updates it got
READER = """
import os, sys, time
import epics
n = [0]
def count(**kw):
    n[0] += 1
pvs = [epics.PV(name, callback=count, auto_monitor=True) for name in sys.argv[3:]]
stop = time.monotonic() + float(sys.argv[1])
while time.monotonic() < stop and not os.path.exists(sys.argv[2]):
    time.sleep(0.2)
print(n[0])
"""


def ports(i: int | None) -> dict:
    """The server ports of the one IOC (``i`` None) or of cavity i's epics_node."""
    d = 0 if i is None else 10 * (i + 1)
    return {'ca_port': CA + d, 'pva_port': PVA + d, 'pva_udp_port': PVA_UDP + d}


def start_per_cavity(n: int, domain: int, tmp: Path) -> list[subprocess.Popen]:
    """One single-cavity epics_node per cavity namespace, each waited for until its IOC is up
    (its ready file)."""
    procs = []
    for i in range(n):
        ready = tmp / f'epics{i}.ready'
        ready.unlink(missing_ok=True)
        cmd = [sys.executable, '-m', 'virtual_cavity.ros.epics_node', '--ros-args',
               '-r', f'__ns:={T.cavity_namespace(i)}',
               '-p', f"prefix:='{cavity_prefix(PREFIX, i)}'", '-p', f'ready_file:={ready}']
        cmd += [x for k, v in ports(i).items() for x in ('-p', f'{k}:={v}')]
        with open(tmp / f'epics{i}.log', 'wb') as log:
            procs.append(subprocess.Popen(cmd, env=ros_env(domain, 'LOCALHOST'), stdout=log,
                                          stderr=subprocess.STDOUT))
        procs[-1].ready = ready
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and not all(p.ready.exists() for p in procs):
        time.sleep(0.05)
    return procs


def reader(mode: str, n: int, done: Path) -> subprocess.Popen:
    """The client holding monitors of every cavity's amplitude and its waveform."""
    addrs = [ports(None)] if mode == 'one' else [ports(i) for i in range(n)]
    env = {**os.environ, 'EPICS_CA_AUTO_ADDR_LIST': 'NO',
           'EPICS_CA_ADDR_LIST': ' '.join(f'127.0.0.1:{p["ca_port"]}' for p in addrs)}
    names = [cavity_prefix(PREFIX, i) + s for i in range(n) for s in ('CAV:AMPL', 'CAV:AMPL:WF')]
    return subprocess.Popen([sys.executable, '-c', READER, '3600', str(done), *names], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def one(cms, mode: str, duration: float, domain: int, tmp: Path, k: int) -> dict:
    """One run of ``mode``: its rate, status, the client's updates and the load."""
    load0 = os.getloadavg()[0]
    out = tmp / f'{k}{mode}'
    done = out.with_suffix('.done')
    eps = start_per_cavity(cms.n, domain, tmp) if mode == 'per_cavity' else []
    rd = reader(mode, cms.n, done) if mode != 'none' else None
    try:
        res = run_cryomodule_distributed(
            cms, duration, out, domain_id=domain,
            epics={'prefix': PREFIX, **ports(None)} if mode == 'one' else None)
    finally:
        done.write_text('')
        updates = int((rd.communicate(timeout=30)[0].split() or ['0'])[-1]) if rd else 0
        for p in eps:
            p.terminate()
        for p in eps:
            p.wait(30)
        assert leftover_processes([p.pid for p in eps]) == []
    rates = [c.lockstep['steps_per_s'] for c in res.cavities]
    logs = ([out / 'distributed' / 'logs' / 'epics_node.log'] if mode == 'one' else
            [tmp / f'epics{i}.log' for i in range(cms.n)] if mode == 'per_cavity' else [])
    return {'mode': mode, 'status': res.status, 'steps_per_s': min(rates),
            'load': (load0, os.getloadavg()[0]), 'updates': updates,
            'epics_cpu_s': sum(epics_cpu_s(f) for f in logs)}


def epics_cpu_s(log: Path) -> float:
    """The CPU time an epics_node took, start-up included (its last log line: 'cpu N s')."""
    found = re.findall(r'; cpu ([0-9.]+) s', log.read_text(errors='replace'))
    return float(found[-1]) if found else float('nan')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--n', type=int, default=4, help='cavities')
    ap.add_argument('--rounds', type=int, default=4)
    ap.add_argument('--duration', type=float, default=0.05, help='simulated s per run')
    ap.add_argument('--modes', default='none,one,per_cavity')
    ap.add_argument('--domain', type=int, default=187)
    args = ap.parse_args()
    modes = args.modes.split(',')
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': args.n})
    table = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix='vcav-cm-epics-cost-') as tmp:
        for r in range(args.rounds):
            order = modes[r % len(modes):] + modes[:r % len(modes)]
            rows = {m: one(cms, m, args.duration, args.domain, Path(tmp), r) for m in order}
            for m in order:
                print(rows[m], flush=True)
                table[m].append(rows[m]['steps_per_s'])
            base = rows.get('none', {}).get('steps_per_s')
            print(f'round {r} ({" ".join(order)}): ' + ', '.join(
                f'{m} {rows[m]["steps_per_s"]:.0f}' + (f' ({rows[m]["steps_per_s"] / base:.3f})'
                                                       if base and m != 'none' else '')
                for m in modes), flush=True)
            time.sleep(1.0)
    for m in modes:
        print(f'{m}: steps/s median {statistics.median(table[m]):.0f}, '
              f'runs {", ".join(f"{x:.0f}" for x in table[m])}')
    if 'none' in table:
        for m in modes:
            if m != 'none':
                rs = [b / a for a, b in zip(table['none'], table[m])]
                print(f'{m} / none by round: {", ".join(f"{x:.3f}" for x in rs)}; median '
                      f'{statistics.median(rs):.3f}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""Benchmark: what an epics_node beside a run costs it (issue 27: the lockstep slowed by at most
5 %, no late blocks added to the real-time mode).

Paired runs, alternating (A: without, B: with ``epics={...}`` and a client process holding CA
monitors of CAV:AMPL and the amplitude waveform, as a panel would; the order A B, B A, A B,
...), the same scenario and
duration, recorded as ``vcav run`` records; each pair in the same minutes, with the load average
before and after.  The lockstep: the cavity node's steps per second of each run, their ratio
B / A per pair and the mean.  ``--real-time``: the real-time factor, the blocks more than 1 ms
late and the tuner's unanswered samples of each run.

    python benchmarks/epics_cost.py [--pairs 3] [--duration 0.3] [--scenario 1]
    python benchmarks/epics_cost.py --real-time --scenario realtime --duration 10 --pairs 2
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from virtual_cavity.orchestration.orchestrate import run_distributed
from virtual_cavity.sim.config import load_scenario

#: the benchmark's own ports (no other IOC is met) and the clients' environment
PORTS = {'ca_port': 7064, 'pva_port': 7075, 'pva_udp_port': 7076}
CLIENT_ENV = {'EPICS_CA_ADDR_LIST': '127.0.0.1', 'EPICS_CA_AUTO_ADDR_LIST': 'NO',
              'EPICS_CA_SERVER_PORT': str(PORTS['ca_port'])}


#: the CA client of a B run, a process of its own: monitors (subscriptions) of the amplitude
#: and its waveform, as a panel (Phoebus) holds them; it prints the updates it got.  (A
#: pyepics loop of caget every 0.1 s woke up 2600 times a second here: pyepics polls while it
#: waits for a get, which measured the client, not the IOC.)
READER = """
import os, sys, time
import epics
n = [0]
def count(**kw):
    n[0] += 1
pvs = [epics.PV(name, callback=count, auto_monitor=True)
       for name in ('BENCH:CAV:AMPL', 'BENCH:CAV:AMPL:WF')]
stop = time.monotonic() + float(sys.argv[1])
while time.monotonic() < stop and not os.path.exists(sys.argv[2]):
    time.sleep(0.2)
print(n[0])
"""


def one(sc, duration: float, out: Path, real_time: bool, epics: bool, domain: int,
        read: bool = True) -> dict:
    """One run: its figures (steps/s, or the real-time ones) and the load before/after."""
    load0 = os.getloadavg()[0]
    done = out.with_suffix('.done')
    rd = None
    if epics and read:
        rd = subprocess.Popen([sys.executable, '-c', READER, '3600', str(done)],
                              env={**os.environ, **CLIENT_ENV}, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    try:
        res = run_distributed(sc, duration, out, domain_id=domain, discovery_range='LOCALHOST',
                              record=True, real_time=real_time,
                              epics={'prefix': 'BENCH:', **PORTS} if epics else None)
    finally:
        done.write_text('')
        # the client's count is its last line (pyepics prints its warnings to stdout too)
        reads = int((rd.communicate(timeout=30)[0].split() or ['0'])[-1]) if rd else 0
    ls = res.lockstep
    row = {'epics': epics, 'status': res.status, 'steps_per_s': ls.get('steps_per_s', 0.0),
           'load': (load0, os.getloadavg()[0]), 'updates': reads}
    rt = ls.get('real_time') or {}
    if rt:
        row.update(factor=rt.get('real_time_factor'), late_1ms=rt.get('blocks_late_over_1ms'),
                   missing=rt.get('missing'), published=rt.get('answers', {}).get('published'))
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--pairs', type=int, default=3)
    ap.add_argument('--duration', type=float, default=0.3, help='simulated s per run')
    ap.add_argument('--scenario', default='1')
    ap.add_argument('--real-time', action='store_true')
    ap.add_argument('--domain', type=int, default=179)
    ap.add_argument('--no-reader', action='store_true', help='no CA client during B')
    args = ap.parse_args()
    os.environ.update(CLIENT_ENV)
    sc = load_scenario(args.scenario)
    ratios = []
    with tempfile.TemporaryDirectory(prefix='vcav-epics-cost-') as tmp:
        for i in range(args.pairs):
            order = (False, True) if i % 2 == 0 else (True, False)     # A B, B A, ...
            rows = {e: one(sc, args.duration, Path(tmp) / f'{i}{e}', args.real_time, e,
                           args.domain, not args.no_reader) for e in order}
            for e in order:
                print(rows[e], flush=True)
            a, b = rows[False]['steps_per_s'], rows[True]['steps_per_s']
            ratios.append(b / a if a else float('nan'))
            print(f'pair {i}: with / without = {ratios[-1]:.4f}', flush=True)
            time.sleep(1.0)
    print(f'steps/s with the epics_node / without: mean {statistics.fmean(ratios):.4f}, '
          f'pairs {", ".join(f"{r:.4f}" for r in ratios)}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

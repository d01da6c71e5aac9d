"""Benchmark: ``vcav run 5 --engine inprocess --duration 10`` end to end, and what bounds it.

Runs the command (fresh processes, kernels from their cache) three ways, in one benchmark run:
the full run (bag, streamed metrics, the open-loop twin beside it in a second thread), without
the bag, and without the bag and the twin; prints the rate ``vcav run`` reports (simulated s per
wall s of the run: the run, its bag, its metrics and the twin; the start-up before it is printed
apart) and the whole process wall (with series.npz and the figures).

It also prints the bound the recording puts on the rate: the bag's size per simulated second
against the write rate of the output disk, measured here (256 MB written and fsync'ed, as the
bag writer does when it closes), and the CPU of each command (the two cores bound a run that
needs more than 0.2 core-s per simulated second below 10 x real time).  Target (issue 10):
>= 10 x real time end to end.
"""
import argparse
import json
import os
import resource
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RATE = re.compile(r'simulated ([\d.]+) s in ([\d.]+) s wall \(([\d.]+) x real time; '
                  r'start-up before it ([\d.]+) s\)')


def vcav(out: Path, duration: float, *flags):
    """(rate the run reports, its start-up [s], process wall [s], process CPU [core-s], the
    run's CPU [core-s], metrics.json cpu_time_s)."""
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine', 'inprocess',
           '--duration', str(duration), '--out', str(out), '--quiet', *flags]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    m = RATE.search(r.stdout)
    run_cpu = json.loads((out / 'metrics.json').read_text()).get('cpu_time_s')
    return float(m.group(3)), float(m.group(4)), wall, cpu, run_cpu


def disk_rate_mb_s(where: Path, mb: int = 256) -> float:
    block = os.urandom(1 << 20)
    path = where / 'disk_rate.tmp'
    t0 = time.perf_counter()
    with open(path, 'wb') as f:
        for _ in range(mb):
            f.write(block)
        f.flush()
        os.fsync(f.fileno())
    rate = mb / (time.perf_counter() - t0)
    path.unlink()
    return rate


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--duration', type=float, default=10.0, help='simulated s (default 10)')
    ap.add_argument('--out', type=Path, default=None, help='where the runs write (default: tmp)')
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory(dir=args.out)
    base = Path(tmp.name)
    print(f'vcav run 5 --engine inprocess --duration {args.duration:g} (outputs in {base})')
    for name, flags in (('full: bag, metrics, open-loop twin', ()),
                        ('without the bag', ('--no-bag',)),
                        ('without the bag and the twin', ('--no-bag', '--no-open-loop'))):
        out = base / name.split(':')[0].replace(' ', '_')
        rate, startup, wall, cpu, run_cpu = vcav(out, args.duration, *flags)
        print(f'  {name:<38} {rate:6.2f} x real time (run); start-up {startup:.2f} s; '
              f'process {wall:.1f} s, CPU {cpu:.2f} core-s; the run alone '
              f'{run_cpu:.2f} core-s = {run_cpu / args.duration:.3f} core-s per simulated s: '
              f'on 2 cores at best {2 * args.duration / run_cpu:.1f} x real time')
        if not flags:
            mb = sum(f.stat().st_size for f in (out / 'bag').iterdir()) / 1e6
            mb_s = mb / args.duration
    disk = disk_rate_mb_s(base)
    print(f'  bag: {mb_s:.1f} MB per simulated second; this disk writes {disk:.0f} MB/s '
          f'(fsync): a recorded run is bounded at {disk / mb_s:.1f} x real time by the disk')


if __name__ == '__main__':
    main()

"""Benchmark: a recorded in-process run against the disk (issue 26, the writing part).

1. The figure of the issue: 5 s / (wall of ``vcav run 5 --engine inprocess --duration 6 --out
   A`` minus the wall of the same with ``--duration 1``), each the complete command (bag,
   open-loop twin, series.npz, figures), the kernel cache warm: the rate of the simulated
   seconds 1..6, without the start-up.  With ``--baseline DIR`` (a source tree of another
   version, e.g. ``git archive 21ef926 | tar -x -C DIR``) the same commands of that version run
   alternately with this one (paired: the machine's load is shared by both);
2. beside it the disk's own bound: the bag's MB per simulated second against this disk's
   write rate with fsync (256 MB);
3. the writer's CPU per step, by part: ``BagSink.write_block`` (in the foreground) of the
   6 s run's series, truth topics included, as a node records (256 KiB chunks through the
   page cache) and as ``vcav run`` records (``RUN_CHUNK_SIZE`` chunks, O_DIRECT): the chunk
   encoder, the CRC, the message indexes, the file writes, the rest (Python), in process CPU.

The load average is printed before and after (the machine may be shared).
"""
import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

from vcav_run_rate import disk_rate_mb_s

from virtual_cavity.sim.recording import RUN_CHUNK_SIZE, BagSink
from virtual_cavity.sim.series import Series
from virtual_cavity.storage import bag as B
from virtual_cavity.storage import crc, directio, mcap_writer

ROOT = Path(__file__).resolve().parent.parent


def command_wall(tree: Path, duration: float, out: Path) -> float:
    """Wall time [s] of the complete ``vcav run 5 --engine inprocess`` of the source ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '5', '--engine',
                    'inprocess', '--duration', f'{duration:g}', '--out', str(out), '--quiet'],
                   env=env, check=True, stdout=subprocess.DEVNULL, cwd=tree)
    return time.perf_counter() - t0


def marginal_rates(trees: dict, base: Path, repeat: int) -> dict:
    """{name: [5 s / (wall(6 s) - wall(1 s)), ...]}, the trees' commands alternating."""
    for name, tree in trees.items():            # warm: kernels compiled or loaded
        command_wall(tree, 0.2, base / f'warm_{name}')
    rates = {name: [] for name in trees}
    for _ in range(repeat):
        for name, tree in trees.items():
            w1 = command_wall(tree, 1, base / f'{name}_1')
            w6 = command_wall(tree, 6, base / f'{name}_6')
            rates[name].append(5.0 / (w6 - w1))
            print(f'  {name:<10} wall {w1:5.2f} s (1 s), {w6:5.2f} s (6 s): '
                  f'{rates[name][-1]:5.2f} x real time for the 5 s between', flush=True)
    return rates


class Parts:
    """Process CPU [s] spent in the writer's parts (wrapped functions), summed."""

    def __init__(self):
        self.cpu = {}
        self._undo = []

    def wrap(self, owner, attr: str, name: str) -> None:
        fn = getattr(owner, attr)

        def timed(*a, **k):
            t0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - t0
        setattr(owner, attr, timed)
        self._undo.append((owner, attr, fn))

    def undo(self) -> None:
        for owner, attr, fn in reversed(self._undo):
            setattr(owner, attr, fn)


def writer_parts(ser: Series, where: Path, chunk_size: int, direct_io: bool) -> dict:
    """CPU [us per step] of BagSink.write_block of ``ser`` by part, and the total."""
    parts = Parts()
    parts.wrap(mcap_writer, 'lay_template_rows', 'encoding (lay_template_rows)')
    parts.wrap(mcap_writer, 'lay_message_indexes', 'message indexes')
    parts.wrap(mcap_writer, 'crc32', 'chunk CRC')
    parts.wrap(mcap_writer._UnbufferedFile, 'writev', 'file writes (page cache)')
    parts.wrap(directio.DirectFile, 'writev', 'file writes (O_DIRECT: copy to the buffers)')
    try:
        sink = BagSink(where, None, background=False, rate_divider=1, provenance_record={},
                       ts_s=ser.ts_s, chunk_size=chunk_size, direct_io=direct_io)
        t0 = time.process_time()
        sink.write_block(ser, 0)
        sink.close('completed')
        total = time.process_time() - t0
    finally:
        parts.undo()
    n = len(ser)
    out = {k: v / n * 1e6 for k, v in parts.cpu.items()}
    out['rest (Python, table, close)'] = (total - sum(parts.cpu.values())) / n * 1e6
    out['total'] = total / n * 1e6
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--baseline', type=Path, default=None,
                    help='a source tree of another version, run alternately with this one')
    ap.add_argument('--repeat', type=int, default=2, help='pairs of commands (default 2)')
    ap.add_argument('--out', type=Path, default=None, help='where the runs write (default: tmp)')
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory(dir=args.out)
    base = Path(tmp.name)
    print(f'load average {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores')
    trees = {'this': ROOT}
    if args.baseline is not None:
        trees['baseline'] = args.baseline.resolve()
    print('vcav run 5 --engine inprocess, the 5 simulated s between --duration 1 and 6:')
    rates = marginal_rates(trees, base, args.repeat)
    bag = base / 'this_6' / 'bag'
    mb_s = sum(f.stat().st_size for f in bag.iterdir()) / 1e6 / 6.0
    disk = disk_rate_mb_s(base)
    topics = len(B.bag_info(bag)['topics'])
    for name, r in rates.items():
        print(f'  {name:<10} median {statistics.median(r):5.2f} x real time (issue 26: >= 8)')
    print(f'  the disk: {disk:.0f} MB/s with fsync; the bag {mb_s:.1f} MB per simulated s '
          f'({topics} topics): bounded at {disk / mb_s:.1f} x real time by the disk')
    ser = Series.load(base / 'this_6' / 'series.npz')
    print(f'writer CPU per step, BagSink.write_block of the 6 s series ({len(ser)} steps, '
          f'foreground), us per step (zlib {zlib.ZLIB_RUNTIME_VERSION}):')
    cases = (('256 KiB chunks, page cache (a node)', B.DEFAULT_CHUNK_SIZE, False),
             (f'{RUN_CHUNK_SIZE >> 20} MiB chunks, O_DIRECT (vcav run)', RUN_CHUNK_SIZE, True))
    head = Series(ser.ts_s, {f: a[:20_000] for f, a in ser.data.items()})
    impls = {crc.SOURCE: crc.crc32, 'zlib': zlib.crc32}     # the chunk CRC's, paired
    for label, size, direct in cases:
        writer_parts(head, base / f'warm_{size}_{direct}', size, direct)  # kernels loaded
        for name, fn in impls.items():
            mcap_writer.crc32 = fn
            try:
                parts = writer_parts(ser, base / f'w_{size}_{direct}_{name}', size, direct)
            finally:
                mcap_writer.crc32 = crc.crc32
            print(f'  {label}, CRC by {name}: {parts.pop("total"):.2f} us per step (issue 26: <= 1)')
            for k, v in sorted(parts.items(), key=lambda kv: -kv[1]):
                if v > 0.005 or k.startswith('rest'):
                    print(f'      {k:<46} {v:6.3f}')
    print(f'load average {os.getloadavg()[0]:.1f} (1 min)')


if __name__ == '__main__':
    main()

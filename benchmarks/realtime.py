"""Benchmark: real-time runs (``vcav run SCENARIO --real-time``) against the machine's floor.

The floor: ``benchmarks/rt_floor.c`` (compiled here with the system's ``cc``), a periodic loop
that sleeps to absolute deadlines every 100 us under SCHED_FIFO on the CPU the real-time loop
owns, with nothing else to do: how late this machine wakes a real-time thread.  It runs for
``--floor-s`` before the first run and after each run, so that every figure of a run is printed
next to the floor measured in the same minutes, with the load average.

For each scenario, tuner rate (``--dividers``: the tuner's rate_divider; 100 = 1 kHz, 10 =
10 kHz at Ts = 10 us) and number of busy processes beside it (``--busy``: 0,1 = alone, then
with one process spinning on the CPU), one real-time run of ``--duration`` simulated seconds
with the default settings of ``vcav run --real-time`` (recorded, as ``vcav run`` does; only
``--set tuner_node.rate_divider`` given), then prints what the cavity node measured: status
and exit code, the real-time factor, the blocks more than 1 ms late and the lateness
percentiles (against the floor's), the tuner's samples unanswered (by cause) and its latency
p50/p99, the loop's cost per 100 us block, and what was pinned and refused.  The last lines
hold each target of the issue against the figures: met, or not.

    python benchmarks/realtime.py [--duration 60] [--dividers 100,10] [--busy 0,1]
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from virtual_cavity.threads import RT_PRIORITY, realtime_cpu

HERE = Path(__file__).resolve().parent


def build_floor(tmp: Path) -> Path | None:
    """benchmarks/rt_floor.c compiled into ``tmp`` (None without a C compiler)."""
    cc = shutil.which('cc') or shutil.which('gcc')
    if cc is None:
        return None
    exe = tmp / 'rt_floor'
    subprocess.run([cc, '-O2', '-o', str(exe), str(HERE / 'rt_floor.c')], check=True)
    return exe


def floor(exe: Path | None, seconds: float) -> dict:
    """One measurement of the floor (rt_floor's JSON without its histogram), with the load."""
    if exe is None:
        return {'note': 'no C compiler: floor not measured'}
    cpu = realtime_cpu()
    r = subprocess.run([str(exe), str(seconds), '100000', str(RT_PRIORITY),
                        str(-1 if cpu is None else cpu)], capture_output=True, text=True,
                       check=True)
    doc = json.loads(r.stdout)
    doc.pop('hist_us', None)
    doc['load'] = os.getloadavg()
    doc['over_1ms_frac'] = doc['over_1ms'] / max(1, doc['wakeups'])
    return doc


def busy(n: int) -> list:
    """``n`` processes spinning on a CPU each (stopped by pid by the caller)."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass']) for _ in range(n)]


def one(scenario: str, div: int, duration: float, out: Path, domain: int) -> dict:
    """One real-time run with vcav run's defaults; its cavity_run.json and exit code."""
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', scenario, '--real-time',
           '--duration', str(duration), '--out', str(out), '--no-open-loop', '--no-figures',
           '--quiet', '--domain', str(domain), '--set', f'tuner_node.rate_divider={div}']
    load0 = os.getloadavg()
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    try:
        run = json.loads((out / 'distributed' / 'cavity_run.json').read_text())
    except (OSError, ValueError):
        return {'exit': r.returncode, 'status': 'no cavity_run.json', 'err': r.stderr[-2000:]}
    return {'exit': r.returncode, 'status': run['status'], 'steps': run['steps'],
            'rt': run['real_time'], 'load_before': load0, 'load_after': os.getloadavg()}


def _us(x) -> str:
    return f'{1e6 * x:.0f} us'


def report(label: str, r: dict, fl: dict) -> str:
    """The figures of one run next to the floor measured after it."""
    if 'rt' not in r:
        return f'{label}: {r["status"]}, exit {r["exit"]}: {r.get("err", "")}'
    rt, lat, a = r['rt'], r['rt']['tuner_latency'], r['rt']['answers']
    la, cost = rt['lateness'], rt['loop_us_per_block']
    miss = rt['missing'] / max(1, a['published'])
    causes = ', '.join(f'{v} {k}' for k, v in rt.get('missing_by_cause', {}).items() if v)
    fl_txt = (f"floor: p50 {fl['p50_us']:.0f} us, p99 {fl['p99_us']:.0f} us, p99.99 "
              f"{fl['p9999_us']:.0f} us, max {fl['max_us']:.0f} us, "
              f"{100 * fl['over_1ms_frac']:.3f} % > 1 ms" if 'p50_us' in fl else fl['note'])
    return (f"{label}: {r['status']}, exit {r['exit']}; real time x{rt['real_time_factor']:.4f}; "
            f"blocks > 1 ms late {100 * la['over_1ms'] / max(1, la['blocks']):.3f} % "
            f"({la['over_1ms']} of {la['blocks']}); lateness p50 {_us(la['p50_s'])}, p99 "
            f"{_us(la['p99_s'])}, p99.99 {_us(la['p9999_s'])}, max {_us(la['max_s'])} | {fl_txt} | "
            f"tuner: {100 * miss:.2f} % unanswered ({rt['missing']} of {a['published']}"
            + (f': {causes}' if causes else '') + f"), latency p50 {_us(lat['p50_s'])}, p99 "
            f"{_us(lat['p99_s'])}; loop per 100 us block: answers {cost['answers']:.0f} us, "
            f"plant+RF {cost['plant_and_rf']:.0f} us, publishing {cost['publishing']:.0f} us"
            + (f" (tuner samples {cost['tuner_samples']:.0f} us, of it "
               f"{cost['tuner_samples_in_call']:.0f} us in the block's call; live view "
               f"{cost['live_view']:.0f} us)" if 'tuner_samples' in cost else '') + '; '
            f"{rt.get('calls', 0)} calls; load {r['load_before'][0]:.2f} -> "
            f"{r['load_after'][0]:.2f}; os {rt['os']}")


def targets(label: str, r: dict, div: int) -> list[str]:
    """Each target of the issue for this run: met, or not, with the figure."""
    if 'rt' not in r:
        return [f'{label}: completed, exit 0: NOT MET ({r["status"]}, exit {r["exit"]})']
    rt, a = r['rt'], r['rt']['answers']
    miss = rt['missing'] / max(1, a['published'])
    la = rt['lateness']
    late = la['over_1ms'] / max(1, la['blocks'])
    f = rt['real_time_factor']
    rows = [('completed, exit 0', r['status'] == 'completed' and r['exit'] == 0,
             f"{r['status']}, exit {r['exit']}"),
            ('factor 1.00 +- 0.01', abs(f - 1.0) <= 0.01, f'x{f:.4f}')]
    if div == 100:
        rows += [('<= 0.1 % blocks > 1 ms late', late <= 1e-3, f'{100 * late:.3f} %'),
                 ('<= 1 % unanswered', miss <= 0.01, f'{100 * miss:.2f} %'),
                 ('tuner latency p99 <= 500 us', rt['tuner_latency']['p99_s'] <= 500e-6,
                  _us(rt['tuner_latency']['p99_s']))]
    else:
        rows += [('<= 5 % unanswered', miss <= 0.05, f'{100 * miss:.2f} %')]
    return [f"{label}: {name}: {'met' if ok else 'NOT MET'} ({fig})" for name, ok, fig in rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--scenarios', default='realtime', help='comma-separated (default realtime)')
    ap.add_argument('--dividers', default='100,10', help='tuner rate dividers (default 100,10)')
    ap.add_argument('--busy', default='0,1', help='busy processes beside a run (default 0,1)')
    ap.add_argument('--duration', type=float, default=60.0, help='simulated s (default 60)')
    ap.add_argument('--floor-s', type=float, default=10.0,
                    help='seconds of each floor measurement (default 10)')
    ap.add_argument('--domain', type=int, default=97)
    ap.add_argument('--json', default=None, metavar='FILE')
    args = ap.parse_args(argv)
    print('load average before: %.2f %.2f %.2f (cores: %d)' % (os.getloadavg() + (os.cpu_count(),)),
          flush=True)
    rows, lines = [], []
    with tempfile.TemporaryDirectory(prefix='vcav-bench-rt-') as tmp:
        exe = build_floor(Path(tmp))
        fl = floor(exe, args.floor_s)
        print(f'floor before the runs: {fl}', flush=True)
        for scenario in args.scenarios.split(','):
            for div in (int(x) for x in args.dividers.split(',')):
                for nbusy in (int(x) for x in args.busy.split(',')):
                    label = (f'{scenario}, tuner {100 / div:g} kHz'
                             + (f', {nbusy} busy' if nbusy else ''))
                    hogs = busy(nbusy)
                    try:
                        r = one(scenario, div, args.duration, Path(tmp) / f'{div}-{nbusy}',
                                args.domain)
                        fl = floor(exe, args.floor_s)
                    finally:
                        for h in hogs:
                            h.kill()
                            h.wait()
                    rows.append({'label': label, 'run': r, 'floor_after': fl})
                    print(report(label, r, fl), flush=True)
                    lines += targets(label, r, div)
    print('\n'.join(['targets:'] + lines), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())

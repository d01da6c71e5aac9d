"""Benchmark: real-time runs (``vcav run SCENARIO --real-time``) on this machine.

For each scenario and tuner rate (``--dividers``: the tuner's rate_divider, 10 = 10 kHz, 100 =
1 kHz at Ts = 10 us), one real-time run of ``--duration`` simulated seconds (recorded, as
``vcav run`` does), then prints what the cavity node measured: the achieved real-time factor
(target 1.00 +- 0.01), the plant's lateness against the wall clock (max, blocks more than 1 ms
late), the tuner latency (sample publication to application: p50, p99, max), late, stale and
missing answers, the cost of a 100 us block in the loop, which of SCHED_FIFO / mlockall were in
force, the run's status, its detuning RMS against the in-process (= lockstep) run of the
same scenario, seed and tuner rate, and the linearised tuner loop with the measured p50/p99
latency added to the piezo delay (stable or not, phase and gain margins, the latency limit).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess


def one(scenario: str, div: int, duration: float, out: Path, domain: int) -> dict:
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', scenario, '--real-time',
           '--duration', str(duration), '--out', str(out), '--no-open-loop', '--no-figures',
           '--quiet', '--domain', str(domain), '--set', f'tuner_node.rate_divider={div}']
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    run = json.loads((out / 'distributed' / 'cavity_run.json').read_text())
    metrics = json.loads((out / 'metrics.json').read_text()) if (out / 'metrics.json').is_file() \
        else {}
    ser = np.load(out / 'series.npz')
    half = len(ser['detuning_hz']) // 2
    det = ser['detuning_hz'][half:]
    sc = load_scenario(scenario, {'tuner_node.rate_divider': div})
    res = run_inprocess(sc, min(duration, len(ser['detuning_hz']) * sc.plant.ts_s))
    ref_det = res.series.detuning_hz[half:]
    return {'scenario': scenario, 'div': div, 'exit': r.returncode, 'status': run['status'],
            'steps': run['steps'], 'rt': run['real_time'],
            'rms_hz': float(np.sqrt(np.mean(det ** 2))) if len(det) else float('nan'),
            'lockstep_rms_hz': float(np.sqrt(np.mean(ref_det ** 2))) if len(ref_det) else float('nan'),
            'lockstep_status': res.status,
            'tuner_loop': (metrics.get('real_time') or {}).get('tuner_loop') or {}}


def _loop_text(tl: dict) -> str:
    """The linearised tuner loop with the measured latency (metrics.json real_time.tuner_loop)."""
    if not tl:
        return 'tuner loop analysis: n/a'
    parts = []
    for q in ('p50', 'p99'):
        r = tl.get(q)
        if r and r['stable'] is None:
            parts.append(f"{q} {r['note']}")
        elif r:
            parts.append(f"{q} {'stable' if r['stable'] else 'UNSTABLE'}"
                         + (f", PM {r['phase_margin_deg']:.0f} deg, GM {r['gain_margin_db']:.1f} dB"
                            if r['stable'] else ''))
    return (f"tuner loop with the latency: {'; '.join(parts)}; latency limit "
            f"{1e3 * tl['latency_limit_s']:.2f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--scenarios', default='realtime,1,5', help='comma-separated (default '
                    'realtime,1,5)')
    ap.add_argument('--dividers', default='10,100', help='tuner rate dividers (default 10,100)')
    ap.add_argument('--duration', type=float, default=60.0, help='simulated s (default 60)')
    ap.add_argument('--domain', type=int, default=97)
    ap.add_argument('--json', default=None, metavar='FILE')
    args = ap.parse_args(argv)
    print('load average before: %.2f %.2f %.2f (cores: %d)' % (os.getloadavg() + (os.cpu_count(),)),
          flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix='vcav-bench-rt-') as tmp:
        for scenario in args.scenarios.split(','):
            for div in (int(x) for x in args.dividers.split(',')):
                out = Path(tmp) / f'{scenario}-{div}'
                r = one(scenario, div, args.duration, out, args.domain)
                rows.append(r)
                rt, lat = r['rt'], r['rt']['tuner_latency']
                a = rt['answers']
                cost = rt['loop_us_per_block']
                print(f"scenario {scenario}, tuner {100 / div:g} kHz: {r['status']} after "
                      f"{r['steps'] * 1e-5:g} s; real time x{rt['real_time_factor']:.4f}; "
                      f"lateness max {1e3 * rt['lateness_max_s']:.2f} ms, "
                      f"{rt['blocks_late_over_1ms']} blocks > 1 ms; tuner latency p50 "
                      f"{1e6 * lat['p50_s']:.0f} us, p99 {1e6 * lat['p99_s']:.0f} us, max "
                      f"{1e6 * lat['max_s']:.0f} us; answers {a['answers']} of {a['published']} "
                      f"samples, applied {a['applied']}, late {a['late']}, stale {a['stale']}, "
                      f"missing {rt['missing']}; loop us/block: answers {cost['answers']:.0f}, "
                      f"plant+RF {cost['plant_and_rf']:.0f}, publishing {cost['publishing']:.0f}; "
                      f"detuning RMS (2nd half) {r['rms_hz']:.3f} Hz vs in-process "
                      f"{r['lockstep_rms_hz']:.3f} Hz ({r['lockstep_status']}); "
                      f"{_loop_text(r['tuner_loop'])}; os {rt['os']}; load "
                      f"{os.getloadavg()[0]:.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Benchmark: a cryomodule in real time (the cryomodule node's one loop over every cavity, a
tuner_node per cavity over ROS 2 at 1 kHz) against the machine's floor.

For each number of cavities (``--n``) and block length (``--block-steps``: the cavity nodes'
``rt_block_steps``, 10 = 100 us, the single cavity's default), one real-time run of
``--duration`` simulated seconds of ``cryomodule_realtime`` (no bag, no open-loop twin:
:func:`virtual_cavity.orchestration.cryomodule.run_cryomodule_distributed` with
``real_time=True``), then what each cavity node measured: the real-time factor, the blocks more
than 1 ms late and the lateness p99 / max, the tuner's samples unanswered (by cause), its
latency p50 / p99, the loop's cost per block, and the status rule of a single cavity's
real-time run on the unanswered samples and the latency (``sim.verdict.real_time_problems``;
the suppression against the open loop needs the twin: ``vcav run`` judges it).  The floor
(``benchmarks/rt_floor.c``, as ``benchmarks/realtime.py`` measures it) before the first run and
after each, with the load average.

``--controllers per_cavity,one_node`` runs each configuration with a tuner_node per cavity and
with one process serving every tuner (``cryomodule_controllers``), ``--pairs`` times, the order
alternating (per_cavity first in odd pairs): the tuners' CPU time (from their logs: the sum over
the tuner processes, or the one process's) is printed with each run, and a line per pair.
``--topology per_cavity,vector_sum`` pairs the two topologies the same way (vector_sum with
:data:`VECTOR_SUM_RT`, the vector sum's largest deviation from its set point printed).

    python benchmarks/cryomodule_realtime.py [--n 2,8] [--duration 10] [--block-steps 10]
    python benchmarks/cryomodule_realtime.py --n 8 --duration 10 --controllers per_cavity,one_node --pairs 3
    python benchmarks/cryomodule_realtime.py --n 8 --duration 10 --topology per_cavity,vector_sum --pairs 2
"""
import argparse
import json
import os
import re
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.verdict import real_time_problems

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import build_floor, floor  # noqa: E402  (benchmarks/realtime.py)


#: the vector_sum topology's settings of ``--topology vector_sum`` (docs/cryomodule.md "The
#: vector sum in real time": at the file's 9 MV its 1 kHz tuners do not hold the cavities)
VECTOR_SUM_RT = CM.VECTOR_SUM_REALTIME_SETTINGS
#: the vector sum's amplitude is judged from this time on [s] (after the ramp)
SETTLED_S = 0.3


def one(n: int, block_steps: int, duration: float, out: Path, domain: int,
        monitor_every: int, controllers: str = 'per_cavity', topology: str = 'per_cavity',
        sets: dict | None = None) -> dict:
    """One real-time run of ``n`` cavities; each cavity's ``real_time`` figures and status,
    the tuners' CPU time [s] and (vector_sum) the vector sum's largest relative deviation from
    its set point after ``SETTLED_S``."""
    cms = CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': n, **(sets or {}),
                                                     **(VECTOR_SUM_RT if topology == 'vector_sum'
                                                        else {})})
    load0 = os.getloadavg()
    res = run_cryomodule_distributed(
        cms, duration, out, domain_id=domain, real_time=True, controllers=controllers,
        node_params={'rt_block_steps': block_steps, 'monitor_every': monitor_every})
    cavs = []
    for i, r in enumerate(res.cavities):
        rt = r.lockstep['real_time']
        cavs.append({'cavity': i, 'status': r.status, 'rt': rt,
                     'problems': real_time_problems(rt, {}, r.scenario.run)})
    vs_dev = float('nan')
    if topology == 'vector_sum':
        k0 = int(SETTLED_S / cms.base.plant.ts_s)
        amp = np.abs(res.vector_sum['probe_measured'][k0:]) / cms.base.llrf.setpoint_v
        vs_dev = float(np.max(np.abs(amp - 1.0))) if len(amp) else float('nan')
    return {'status': res.status, 'cavities': cavs, 'load_before': load0,
            'load_after': os.getloadavg(), 'controllers': controllers, 'topology': topology,
            'vector_sum_max_dev': vs_dev,
            'tuner_cpu_s': tuner_cpu_s(out / 'distributed' / 'logs')}


def tuner_cpu_s(logs: Path) -> float:
    """The tuners' CPU time [s] from their 'stopping: ...; cpu X s' log lines: the sum over
    the tuner_node processes' logs, or the one process's (every controller of it logs the
    process's CPU time: the largest)."""
    def cpus(f):
        return [float(x) for x in re.findall(r'; cpu ([0-9.]+) s', f.read_text(errors='replace'))]
    one = logs / 'cryomodule_controllers.log'
    if one.is_file():
        return max(cpus(one), default=float('nan'))
    return sum(max(cpus(f), default=0.0) for f in sorted(logs.glob('cav*_tuner_node.log')))


def _us(x) -> str:
    return f'{1e6 * x:.0f} us'


def report(label: str, r: dict, fl: dict) -> list[str]:
    """The figures of one run, a line per cavity, then the module's line and the floor."""
    lines = []
    worst_late = worst_p99 = worst_max = 0.0
    total_cost = 0.0
    factors = []
    for c in r['cavities']:
        rt = c['rt']
        la, lat, a, cost = rt['lateness'], rt['tuner_latency'], rt['answers'], \
            rt['loop_us_per_block']
        frac = la['over_1ms'] / max(1, la['blocks'])
        worst_late, worst_p99 = max(worst_late, frac), max(worst_p99, la['p99_s'])
        worst_max = max(worst_max, la['max_s'])
        factors.append(rt['real_time_factor'])
        block_cost = cost['answers'] + cost['plant_and_rf'] + cost['publishing']
        total_cost += block_cost
        causes = ', '.join(f'{v} {k}' for k, v in rt.get('missing_by_cause', {}).items() if v)
        lines.append(
            f"  cavity {c['cavity']}: {c['status']}"
            + (f" (degraded: {'; '.join(c['problems'])})" if c['problems'] else '')
            + f"; x{rt['real_time_factor']:.4f}; blocks > 1 ms late {100 * frac:.3f} % "
            f"({la['over_1ms']} of {la['blocks']}); lateness p50 {_us(la['p50_s'])}, p99 "
            f"{_us(la['p99_s'])}, max {_us(la['max_s'])}; tuner {a['applied']} applied, "
            f"{rt['missing']} of {a['published']} unanswered"
            + (f' ({causes})' if causes else '')
            + f"; latency p50 {_us(lat['p50_s'])}, p99 {_us(lat['p99_s'])}; cost per block "
            f"{block_cost:.1f} us (plant+RF {cost['plant_and_rf']:.1f})")
    fl_txt = (f"floor after: p50 {fl['p50_us']:.0f} us, p99 {fl['p99_us']:.0f} us, max "
              f"{fl['max_us']:.0f} us, {100 * fl['over_1ms_frac']:.3f} % > 1 ms"
              if 'p50_us' in fl else fl['note'])
    head = (f"{label}: module {r['status']}; factor {min(factors):.4f} .. {max(factors):.4f}; "
            f"worst cavity: {100 * worst_late:.3f} % blocks > 1 ms late, lateness p99 "
            f"{_us(worst_p99)}, max {_us(worst_max)}; loop cost per block {total_cost:.0f} us "
            f"(all cavities); tuners ({r['controllers']}) cpu {r['tuner_cpu_s']:.2f} s; "
            + (f"vector sum max |A/A_set - 1| after {SETTLED_S:g} s "
               f"{r['vector_sum_max_dev']:.2e}; " if r['topology'] == 'vector_sum' else '')
            + f"load {r['load_before'][0]:.2f} -> {r['load_after'][0]:.2f} | "
            f"{fl_txt}")
    return [head] + lines


def pair_line(pair: int, order, runs: dict) -> str:
    """One pair's line: per mode, the tuners' latency p50 (median over the cavities, range) and
    p99 (worst), the unanswered samples (all cavities), the blocks > 1 ms late (worst cavity),
    the tuners' CPU, the load."""
    parts = []
    for mode in order:
        r = runs[mode]
        lat = [c['rt']['tuner_latency'] for c in r['cavities']]
        p50 = [x['p50_s'] for x in lat]
        p99 = [x['p99_s'] for x in lat]
        miss = sum(c['rt']['missing'] for c in r['cavities'])
        pub = sum(c['rt']['answers']['published'] for c in r['cavities'])
        late = max(c['rt']['lateness']['over_1ms'] / max(1, c['rt']['lateness']['blocks'])
                   for c in r['cavities'])
        parts.append(f"{mode}: latency p50 median {_us(statistics.median(p50))} "
                     f"({_us(min(p50))}-{_us(max(p50))}), p99 worst {_us(max(p99))}; "
                     f"unanswered {miss} of {pub}; worst cavity {100 * late:.2f} % blocks > 1 ms "
                     f"late; tuners cpu {r['tuner_cpu_s']:.2f} s; load "
                     f"{r['load_before'][0]:.2f} -> {r['load_after'][0]:.2f}")
    return f'PAIR {pair}: ' + ' | '.join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--n', default='2,8', help='numbers of cavities (default 2,8)')
    ap.add_argument('--block-steps', default='10', help='rt_block_steps values (default 10)')
    ap.add_argument('--monitor-every', type=int, default=100,
                    help="the cavity nodes' live view period [steps] (default 100)")
    ap.add_argument('--duration', type=float, default=10.0, help='simulated s (default 10)')
    ap.add_argument('--floor-s', type=float, default=5.0,
                    help='seconds of each floor measurement (default 5)')
    ap.add_argument('--domain', type=int, default=98)
    ap.add_argument('--controllers', default='per_cavity',
                    help='per_cavity, one_node or both (per_cavity,one_node: paired, the order '
                    'alternating; default per_cavity)')
    ap.add_argument('--topology', default='per_cavity',
                    help='per_cavity, vector_sum or both (paired with --controllers, the order '
                    'alternating; vector_sum with VECTOR_SUM_RT; default per_cavity)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help="an override of every run's module (as vcav run's --set; the "
                    "vector_sum runs' own VECTOR_SUM_RT on top)")
    ap.add_argument('--pairs', type=int, default=1,
                    help='rounds of --controllers x --topology (default 1)')
    ap.add_argument('--json', default=None, metavar='FILE')
    args = ap.parse_args(argv)
    sets = {k: yaml.safe_load(v) for k, _eq, v in (x.partition('=') for x in args.set)}
    print('load average before: %.2f %.2f %.2f (cores: %d)' % (os.getloadavg() + (os.cpu_count(),)),
          flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix='vcav-bench-cmrt-') as tmp:
        exe = build_floor(Path(tmp))
        fl = floor(exe, args.floor_s)
        print(f'floor before the runs: {fl}', flush=True)
        modes = [(c, t) for t in args.topology.split(',') for c in args.controllers.split(',')]
        for bs in (int(x) for x in args.block_steps.split(',')):
            for n in (int(x) for x in args.n.split(',')):
                for pair in range(args.pairs):
                    order = modes if pair % 2 == 0 else modes[::-1]
                    runs = {}
                    for ctl, topo in order:
                        mode = ctl if topo == 'per_cavity' else f'{ctl}, {topo}'
                        label = (f'{n} cavities, blocks of {bs} steps ({10 * bs} us), tuners '
                                 f'1 kHz ({mode}), {args.duration:g} s, pair {pair + 1}')
                        r = one(n, bs, args.duration, Path(tmp) / f'{n}-{bs}-{ctl}-{topo}',
                                args.domain, args.monitor_every, ctl, topo, sets)
                        fl = floor(exe, args.floor_s)
                        rows.append({'label': label, 'run': r, 'floor_after': fl})
                        runs[mode] = r
                        print('\n'.join(report(label, r, fl)), flush=True)
                    if len(runs) > 1:
                        print(pair_line(pair + 1, list(runs), runs), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())

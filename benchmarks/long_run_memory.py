"""Benchmark: memory of a long in-process run (default 60 s simulated, scenario 5).

Streams the run into the metrics accumulator and a decimated series (as `vcav run` does above
LONG_RUN_SAMPLES) and prints the peak resident memory and what a full in-memory series would
have taken.  Optional --bag DIR records it too (about 67 MB per simulated second).
"""
import argparse
import resource
import time

from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.analysis.streaming import DecimatedSeries, StreamingMetrics


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--duration', type=float, default=60.0)
    ap.add_argument('--bag', default=None)
    a = ap.parse_args()
    sc = load_scenario(5)
    n = int(round(a.duration / sc.plant.ts_s))
    acc = StreamingMetrics(sc.plant.ts_s, 9e6, 0.0, sc.run.settle_s, 80.0, expected_n=n)
    dec = DecimatedSeries(sc.plant.ts_s)
    sinks = [acc, dec]
    if a.bag:
        from virtual_cavity.sim.recording import BagSink
        bag = BagSink(a.bag, sc)
        sinks.append(bag)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    res = run_inprocess(sc, a.duration, sinks=sinks, keep_series=False, progress=True)
    wall = time.perf_counter() - t
    if a.bag:
        bag.close(res.status)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    m = acc.result()
    full_mb = n * (6 * 8 + 4 * 16) / 1e6
    print(f'{a.duration:g} s simulated in {wall:.1f} s wall ({a.duration / wall:.2f} x real time)')
    print(f'peak RSS {rss:.0f} MB (at start {rss0:.0f} MB); a full in-memory series would be '
          f'{full_mb:.0f} MB; decimated series kept: {len(dec.series())} samples')
    print(f"detuning RMS {m['detuning_rms_hz']:.4f} Hz, line {m['line_amplitude_hz']:.4f} Hz, "
          f"phase error RMS {m['phase_error_deg_rms']:.5f} deg")


if __name__ == '__main__':
    main()

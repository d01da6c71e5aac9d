"""The paper's five scenarios with the ideal and the default measurement chain, side by side.

Each scenario runs twice with the same seed: ``measurement.ideal: true`` (the controllers get
the plant's truth: the paper's idealised reading) and the default front end of
``config/plant.yaml`` (receiver noise, forward/reflected calibration errors, the detuning
estimated from the measured probe and forward).  Reported over each run's metrics window:

- the true field's amplitude and phase error RMS (the field stability a beam would see) and
  those of the measured probe (what the LLRF loop sees and regulates), next to a published CW
  field-stability figure (:data:`PUBLISHED`);
- the true detuning's RMS, mean and standard deviation, and the estimate's error RMS and mean against the truth of
  the step it estimates (the estimate of step k is of step k - 1);
- the run's status.

``python -m virtual_cavity.analysis.measurement_study --out docs/measurement`` writes
``measurement.json``, ``measurement.md`` and ``measurement.png``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from virtual_cavity.analysis import metrics as mx
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.series import Series

SCENARIOS = ('1', '2', '3', '4', '5')
DURATION_S = 1.0
#: a published CW field-stability figure: the LCLS-II LLRF requirement, 0.01 % amplitude and
#: 0.01 deg phase RMS (L. Doolittle et al., "The LCLS-II LLRF System", IPAC 2015)
PUBLISHED = {'amplitude_rel_rms': 1e-4, 'phase_deg_rms': 0.01,
             'source': 'LCLS-II LLRF requirement (Doolittle et al., IPAC 2015)'}


def meets_published(field: dict) -> bool:
    """True when both true field figures (``amplitude_rel_rms``, ``phase_deg_rms``) are at
    most the published ones (:data:`PUBLISHED`); NaN never meets."""
    return bool(field['amplitude_rel_rms'] <= PUBLISHED['amplitude_rel_rms']
                and field['phase_deg_rms'] <= PUBLISHED['phase_deg_rms'])


def with_ideal(sc: Scenario, ideal: bool) -> Scenario:
    """``sc`` with ``measurement.ideal`` set."""
    meas = dataclasses.replace(sc.plant.measurement, ideal=ideal)
    return dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, measurement=meas))


def _field(ser: Series, sc: Scenario, probe: np.ndarray) -> dict[str, float]:
    """Amplitude [rel] and phase [deg] error RMS of ``probe`` over the metrics window."""
    s = Series(ser.ts_s, {**ser.data, 'probe': probe})
    m = mx.compute(s, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg, sc.run.settle_s)
    return {'amplitude_rel_rms': m['amplitude_error_rel_rms'],
            'phase_deg_rms': m['phase_error_deg_rms'], 'window_from_s': m['settle_s']}


def _estimate_error(ser: Series, t0_s: float) -> dict[str, float]:
    """RMS and mean [Hz] of estimate_k - truth_(k-1) over t >= t0_s."""
    k = np.flatnonzero(ser.t_s >= t0_s)
    k = k[k >= 1]
    err = ser.detuning_estimate_hz[k] - ser.detuning_hz[k - 1]
    return {'estimate_error_rms_hz': float(np.sqrt(np.mean(err ** 2))),
            'estimate_error_mean_hz': float(np.mean(err))}


def study_run(name: str, ideal: bool, duration_s: float = DURATION_S) -> dict[str, object]:
    """One run of scenario ``name``: its figures (module docstring) and its series."""
    sc = with_ideal(load_scenario(name), ideal)
    res = run_inprocess(sc, duration_s)
    ser = res.series
    truth = _field(ser, sc, ser.probe)
    seen = _field(ser, sc, ser.probe_measured)
    w = ser.t_s >= truth['window_from_s']
    out = {'scenario': name, 'description': sc.description, 'ideal': ideal,
           'status': res.status, 'reason': res.reason, 'field': truth, 'field_measured': seen,
           'detuning_rms_hz': float(np.sqrt(np.mean(ser.detuning_hz[w] ** 2))),
           'detuning_mean_hz': float(np.mean(ser.detuning_hz[w])),
           'detuning_std_hz': float(np.std(ser.detuning_hz[w]))}
    out.update(_estimate_error(ser, truth['window_from_s']))
    return {'figures': out, 'series': ser, 'scenario': sc}


def _figure(runs: list[dict], path: Path) -> None:
    """Amplitude error and detuning against time, ideal and default chain, per scenario."""
    # local: matplotlib only for the figure
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(SCENARIOS), 2, figsize=(11, 2.2 * len(SCENARIOS)),
                             squeeze=False)
    for run in runs:
        f, ser, sc = run['figures'], run['series'], run['scenario']
        row = SCENARIOS.index(f['scenario'])
        w = ser.t_s >= f['field']['window_from_s']
        amp, _ = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
        label = 'ideal (truth fed back)' if f['ideal'] else 'default measurement chain'
        z = 3 if f['ideal'] else 2
        axes[row, 0].plot(ser.t_s[w], 100 * amp[w], label=label, lw=0.5, alpha=0.8, zorder=z)
        axes[row, 1].plot(ser.t_s[w], ser.detuning_hz[w], label=label, lw=0.5, alpha=0.8, zorder=z)
        axes[row, 0].set_ylabel(f"scenario {f['scenario']}\n|V| error [%]")
        axes[row, 1].set_ylabel('true detuning [Hz]')
    axes[0, 0].legend(fontsize=7, loc='upper right')
    for ax in axes[-1]:
        ax.set_xlabel('t [s]')
    fig.suptitle('Paper scenarios 1-5: the controllers fed the truth vs the default front end '
                 '(true field and detuning over the metrics window)', fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(f: dict) -> str:
    fl, fm = f['field'], f['field_measured']
    return (f"{100 * fl['amplitude_rel_rms']:.2g} % / {fl['phase_deg_rms']:.2g} deg "
            f"(seen: {100 * fm['amplitude_rel_rms']:.2g} % / {fm['phase_deg_rms']:.2g} deg)")


def _table(figs: list[dict]) -> list[str]:
    lines = ['| scenario | chain | status | field RMS, true (as measured) | detuning RMS / mean '
             '/ std [Hz] | estimate error RMS / mean [Hz] |', '|---|---|---|---|---|---|']
    for f in figs:
        chain = 'ideal' if f['ideal'] else 'default'
        est = ('- (the truth)' if f['ideal'] else
               f"{f['estimate_error_rms_hz']:.3g} / {f['estimate_error_mean_hz']:+.3g}")
        lines.append(f"| {f['scenario']} ({f['description']}) | {chain} | {f['status']} | "
                     f"{_cell(f)} | {f['detuning_rms_hz']:.3g} / {f['detuning_mean_hz']:+.3g} / "
                     f"{f['detuning_std_hz']:.3g} "
                     f"| {est} |")
    return lines


def _markdown(figs: list[dict], duration_s: float) -> str:
    pub = PUBLISHED
    head = [
        '# The paper\'s scenarios with the ideal and the default measurement chain', '',
        'Generated by `.venv/bin/python -m virtual_cavity.analysis.measurement_study --out '
        f'docs/measurement` (module docstring: the method); {duration_s:g} s per run, the '
        'scenarios\' own seeds and metrics windows.', '',
        f"Published CW field stability for comparison: {100 * pub['amplitude_rel_rms']:.2g} % "
        f"amplitude and {pub['phase_deg_rms']:.2g} deg phase RMS ({pub['source']}).  A run "
        'meets it when both true figures are below.', '']
    meets = [f"- scenario {f['scenario']}, {'ideal' if f['ideal'] else 'default'} chain: "
             f"{'meets' if meets_published(f['field']) else 'does not meet'} it" for f in figs]
    return '\n'.join(head + _table(figs) + [''] + meets +
                     ['', '![ideal vs default chain](measurement.png)', ''])


def run_study(out_dir, duration_s: float = DURATION_S) -> list[dict]:
    """Run the ten runs and write ``measurement.json``, ``.md`` and ``.png`` into ``out_dir``;
    returns the figures of each run."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [study_run(name, ideal, duration_s) for name in SCENARIOS for ideal in (True, False)]
    figs = [r['figures'] for r in runs]
    (out / 'measurement.json').write_text(json.dumps(
        {'duration_s': duration_s, 'published': PUBLISHED, 'runs': figs}, indent=1,
        default=lambda x: None if isinstance(x, float) and not math.isfinite(x) else x))
    (out / 'measurement.md').write_text(_markdown(figs, duration_s))
    _figure(runs, out / 'measurement.png')
    return figs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/measurement', help='output directory')
    p.add_argument('--duration', type=float, default=DURATION_S, help='seconds per run')
    a = p.parse_args(argv)
    for f in run_study(a.out, a.duration):
        print(f"scenario {f['scenario']} {'ideal' if f['ideal'] else 'default'}: {_cell(f)}; "
              f"detuning {f['detuning_rms_hz']:.3g} Hz RMS; {f['status']}")
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

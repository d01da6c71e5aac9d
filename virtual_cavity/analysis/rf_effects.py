"""Figures and figures-of-merit of the RF effects: beam loading (RF PI against RF ADRC) and the
quench with the LLRF's quench detector.

    .venv/bin/python -m virtual_cavity.analysis.rf_effects --out docs/rf_effects

- The figures: ``scenario_beam`` with RF ADRC and with RF PI on the scenario's seed (the
  controllers called step by step, so that the ADRC's extended state is recorded; the
  scenario's 1 s) and ``scenario_quench``: ``beam_loading.png``, ``quench.png``.
- The figures of merit, on the 10 scoring seeds 1..10 (:mod:`virtual_cavity.analysis.seeded`)
  with runs of 10 s (the beam on at 0.4 s and off at 0.7 s as configured, then 9.3 s without
  it): per RF controller the amplitude and phase peaks after the beam switches on and off, the
  time back within 1e-4, the forward power before, with and after the beam, the amplitude and
  phase RMS over t >= 0.3 s, each as mean +- sd over the seeds; PI minus ADRC paired by seed
  with its 95 % confidence interval (``tuning.paired_difference``).  The quench run ends at the
  quench (its 10 s are not reached); its onset and detection time over the seeds.
- The RF controllers are those of the scenarios (the paper's RF gains), not tuned here: this
  study shows what beam loading and a quench do to the configured loops (their gains are the
  paper reproduction's); their linearised RF loops (``loop_analysis.rf_loop``) are checked
  against the tuning rule of :mod:`virtual_cavity.analysis.tuning` and the report says whether
  they pass.  The ADRC's ``f_hat`` step is that of the figure's run (one seed: it is not a
  compared figure).

All runs are on the default measurement chain of ``config/plant.yaml`` (the controllers get the
measured probe and forward).  Writes ``OUT/rf_effects.md`` (with the study's wall time),
``OUT/rf_effects.json``, ``OUT/beam_loading.png`` and ``OUT/quench.png`` (docs/model.md "Beam
loading", "Q-slope and quench").
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from virtual_cavity.analysis import metrics as mx
from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.analysis.loop_analysis import rf_loop
from virtual_cavity.model import cavity as cav
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import make_objects, run_inprocess
from virtual_cavity.sim.series import Series

#: the RF controllers compared on the beam
RF_ALGORITHMS = ('adrc', 'pi')
#: samples of the forward power's averages before and with the beam, and at the end [1]
AVERAGE_SAMPLES = 1000


class _Recorder:
    """The built-in controller behind a Python object that records the ADRC's extended state."""

    def __init__(self, ctrl, n: int):
        self.ctrl = ctrl
        self.f_hat = np.zeros(n, complex)
        self.i = 0

    def step(self, t_s, y_i, y_q):
        d = self.ctrl.step(t_s, y_i, y_q)
        if self.i < len(self.f_hat) and hasattr(self.ctrl, 'x_hat'):
            x = self.ctrl.st
            self.f_hat[self.i] = complex(x[2], x[3])
        self.i += 1
        return d


def beam_runs(duration_s: float | None = None) -> dict:
    """scenario_beam with RF ADRC and RF PI: series, ADRC f_hat, the beam's forcing."""
    out = {}
    for alg in ('adrc', 'pi'):
        sc = load_scenario('scenario_beam', {'llrf_node.algorithm': alg})
        d = sc.run.duration_s if duration_s is None else duration_s
        n = int(round(d / sc.plant.ts_s))
        _, llrf, tuner = make_objects(sc)
        rec = _Recorder(llrf, n)
        r = run_inprocess(sc, d, llrf=rec, tuner=tuner)
        c = cav.constants(sc.plant.electrical)
        b = sc.plant.beam
        forcing = c.beam_gain_per_s * 2 * b.current_a * complex(math.cos(math.radians(b.phase_deg)),
                                                                math.sin(math.radians(b.phase_deg)))
        out[alg] = {'sc': sc, 'res': r, 'f_hat': rec.f_hat[:len(r.series)], 'forcing': forcing,
                    'fw': forward_w_per_v2(sc)}
    return out


def window_numbers(ser: Series, sc, fw: float) -> dict:
    """Amplitude and phase peaks in the 50 ms after the beam switches on and off and the time
    back within 1e-4; the forward power [W] over the :data:`AVERAGE_SAMPLES` before each
    switching (``ser`` from t = 0 to at least 50 ms after the beam's end)."""
    amp, ph = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
    t = ser.t_s
    pf = fw * np.abs(ser.forward) ** 2
    b = sc.plant.beam
    row = {}
    for name, t0 in (('on', b.on_s), ('off', b.off_s)):
        m = (t >= t0) & (t < t0 + 0.05)
        k = np.flatnonzero(m & (np.abs(amp) > 1e-4))
        row[name] = {'amplitude_peak': float(np.max(np.abs(amp[m]))),
                     'phase_peak_deg': float(np.max(np.abs(ph[m]))),
                     'back_within_1e-4_s': float(t[k[-1]] - t0) if len(k) else 0.0}
    k_on, k_off = (int(round(v / sc.plant.ts_s)) for v in (b.on_s, b.off_s))
    n = AVERAGE_SAMPLES
    row['forward_w'] = {'before': float(pf[k_on - n:k_on].mean()),
                        'with beam': float(pf[k_off - n:k_off].mean())}
    return row


def beam_numbers(runs: dict) -> dict:
    """Per controller of :func:`beam_runs`: :func:`window_numbers`, the forward power at the
    end, and the ADRC's f_hat step per beam forcing."""
    res = {}
    for alg, x in runs.items():
        ser, sc = x['res'].series, x['sc']
        row = window_numbers(ser, sc, x['fw'])
        row['forward_w']['after'] = float((x['fw'] * np.abs(ser.forward[-AVERAGE_SAMPLES:]) ** 2
                                           ).mean())
        if alg == 'adrc':
            b = sc.plant.beam
            k_on, k_off = (int(round(v / sc.plant.ts_s)) for v in (b.on_s, b.off_s))
            fh = x['f_hat']
            row['f_hat_step_per_forcing'] = complex((fh[k_off - 100] - fh[k_on - 100])
                                                    / x['forcing'])
        res[alg] = row
    return res


class BeamSink:
    """A sink of the engine: the series at full rate up to ``keep_s``, the field errors' sums
    over t >= ``settle_s`` and the forward power of the last :data:`AVERAGE_SAMPLES`.

    Parameters
    ----------
    sc : Scenario
        The run's scenario (set point, sampling).
    keep_s : float
        The series is kept for t < keep_s [s].
    settle_s : float
        Start of the RMS window [s].
    fw : float
        Forward power per |forward|^2 [W/V^2].
    """

    def __init__(self, sc, keep_s: float, settle_s: float, fw: float) -> None:
        self.sc, self.keep_n = sc, int(round(keep_s / sc.plant.ts_s))
        self.k_settle, self.fw = int(round(settle_s / sc.plant.ts_s)), fw
        self.parts: list[Series] = []
        self.sums = np.zeros(2)
        self.count = 0
        self.tail = np.zeros(0)

    def write_block(self, blk: Series, k0: int) -> None:
        n = len(blk)
        if k0 < self.keep_n:           # a copy: the engine may reuse the block's arrays
            m = min(n, self.keep_n - k0)
            self.parts.append(Series(blk.ts_s, {k: v[:m].copy() for k, v in blk.data.items()}))
        start = max(0, self.k_settle - k0)
        if start < n:
            amp, ph = mx.field_errors(blk, self.sc.llrf.setpoint_v,
                                      self.sc.llrf.setpoint_phase_deg)
            self.sums += (float(np.dot(amp[start:], amp[start:])),
                          float(np.dot(ph[start:], ph[start:])))
            self.count += n - start
        pf = self.fw * np.abs(blk.forward) ** 2
        self.tail = np.concatenate([self.tail, pf])[-AVERAGE_SAMPLES:]

    def numbers(self) -> dict:
        """:func:`window_numbers`, the forward power at the end, the RMS of the amplitude error
        [1] and the phase error [deg] over the window."""
        row = window_numbers(Series.concatenate(self.parts, self.sc.plant.ts_s), self.sc, self.fw)
        row['forward_w']['after'] = float(self.tail.mean())
        row['rms'] = {'amplitude': math.sqrt(self.sums[0] / self.count),
                      'phase_deg': math.sqrt(self.sums[1] / self.count)}
        return row


def forward_w_per_v2(sc) -> float:
    """Forward power per |forward wave|^2 [W/V^2]: 1 / (R/Q Q_ext)."""
    c = cav.constants(sc.plant.electrical)
    return 1.0 / (c.r_over_q_linac_ohm * c.q_ext)


def beam_seed(alg: str, seed: int, duration_s: float) -> dict:
    """``scenario_beam`` with RF ``alg`` on ``seed`` for ``duration_s`` (the compiled loop):
    its status and :meth:`BeamSink.numbers`, flattened ('on.amplitude_peak', ...)."""
    sc = load_scenario('scenario_beam', {'llrf_node.algorithm': alg, SD.SEED: int(seed)})
    sink = BeamSink(sc, sc.plant.beam.off_s + 0.06, SD.SETTLE_S, forward_w_per_v2(sc))
    r = run_inprocess(sc, duration_s, sinks=[sink], keep_series=False)
    flat = {f'{k}.{q}': v for k, d in sink.numbers().items() for q, v in d.items()}
    return {'alg': alg, 'seed': int(seed), 'status': r.status, **flat}


def quench_seed(seed: int, duration_s: float) -> dict:
    """``scenario_quench`` on ``seed``: status, onset and detection time [s]."""
    sc = load_scenario('scenario_quench', {SD.SEED: int(seed)})
    r = run_inprocess(sc, duration_s, keep_series=False)
    q = r.quench or {}
    return {'alg': 'quench', 'seed': int(seed), 'status': r.status,
            'onset_s': q.get('onset_s', math.nan),
            'detection_time_s': q.get('detection_time_s', math.nan)}


def quench_run() -> dict:
    sc = load_scenario('scenario_quench')
    r = run_inprocess(sc)
    return {'sc': sc, 'res': r}


def _plt():
    # local: matplotlib (Agg backend) only when a figure is drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def fig_beam(runs: dict, path: Path) -> None:
    """Beam on and off: amplitude error [1e-3, relative], forward power [kW] and the ADRC's
    estimated disturbance f_hat, RF PI against RF ADRC (tuner PI, scenario beam)."""
    plt = _plt()
    fig, axs = plt.subplots(3, 2, figsize=(10, 8.5), sharex='col')
    sc0 = runs['adrc']['sc']
    for col, t0 in enumerate((sc0.plant.beam.on_s, sc0.plant.beam.off_s)):
        for alg, color in (('adrc', 'C1'), ('pi', 'C0')):
            x = runs[alg]
            ser, sc = x['res'].series, x['sc']
            t = ser.t_s
            m = (t >= t0 - 1e-3) & (t < t0 + 4e-3)
            amp, ph = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
            tm = (t[m] - t0) * 1e3
            axs[0, col].plot(tm, amp[m] * 1e3, color=color, label=f'RF {alg.upper()}')
            axs[1, col].plot(tm, x['fw'] * np.abs(ser.forward[m]) ** 2 / 1e3, color=color,
                             label=f'RF {alg.upper()}')
            if alg == 'adrc':
                axs[2, col].plot(tm, x['f_hat'][m].real / 1e8,
                                 color=color, label='ADRC f_hat, I part')
                d0 = x['f_hat'][np.flatnonzero(m)[0]].real
                step = x['forcing'].real if col == 0 else -x['forcing'].real
                axs[2, col].axhline((d0 + step) / 1e8, color='k', ls=':', lw=0.8,
                                    label='before + the beam\'s forcing R_L w_half I_b')
        axs[0, col].axhline(0.0, color='0.5', lw=0.6)
        axs[0, col].set_title(f"beam {'on' if col == 0 else 'off'} at {t0:g} s")
        axs[2, col].set_xlabel('time from the switching [ms]')
        for a in axs[:, col]:
            a.axvline(0.0, color='0.4', ls='--', lw=0.7)
            a.grid(alpha=0.3)
    axs[0, 0].set_ylabel('amplitude error [1e-3]\n(|V| - 9 MV) / 9 MV')
    axs[1, 0].set_ylabel('forward power [kW]')
    axs[2, 0].set_ylabel('f_hat, I part [1e8 V/s]')
    axs[0, 0].legend(fontsize=8, loc='lower right')
    axs[2, 0].legend(fontsize=8, loc='center right')
    axs[2, 1].text(0.98, 0.05, 'the rest of the step: the amplifier\'s compression',
                   transform=axs[2, 1].transAxes, ha='right', va='bottom', fontsize=7,
                   color='0.3')
    b = sc0.plant.beam
    fig.suptitle(f'scenario {sc0.name}: a {b.current_a * 1e3:g} mA beam on crest, '
                 f'{sc0.llrf.setpoint_v / 1e6:g} MV, '
                 f'{sc0.plant.amplifier.saturation_power_w / 1e3:g} kW amplifier, tuner '
                 f'{sc0.tuner.algorithm.upper()}: RF PI against RF ADRC')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_quench(q: dict, path: Path) -> None:
    """The quench: field [MV] with its set point, forward and reflected power [kW], the drive,
    from 2 ms before the onset to the end of the run; the onset and the detector's trip
    marked."""
    plt = _plt()
    r, sc = q['res'], q['sc']
    ser = r.series
    t = ser.t_s
    on = r.quench['onset_s']
    m = t >= on - 2e-3
    tm = (t[m] - on) * 1e3
    c = cav.constants(sc.plant.electrical)
    fw = 1.0 / (c.r_over_q_linac_ohm * c.q_ext)
    det_ms = r.quench['detection_time_s'] * 1e3
    fig, axs = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True)
    axs[0].plot(tm, np.abs(ser.probe[m]) / 1e6, label='|V|')
    axs[0].axhline(sc.llrf.setpoint_v / 1e6, color='C1', ls='--', lw=0.8,
                   label=f'set point {sc.llrf.setpoint_v / 1e6:g} MV')
    axs[0].set_ylabel('|V| [MV]')
    axs[1].plot(tm, fw * np.abs(ser.forward[m]) ** 2 / 1e3, label='forward')
    axs[1].plot(tm, fw * np.abs(ser.reflected[m]) ** 2 / 1e3, label='reflected')
    axs[1].set_ylabel('power [kW]')
    axs[2].plot(tm, np.abs(ser.drive[m]), label='|drive|')
    axs[2].set_ylabel('|drive| [drive units]')
    axs[2].set_xlabel('time from the quench onset [ms]')
    axs[1].legend(fontsize=7, loc='upper left')
    for a in axs:
        a.axvline(0.0, color='r', ls=':', lw=0.8, label='quench onset')
        a.axvline(det_ms, color='k', ls='--', lw=0.8,
                  label=f'detector trips, drive off (+{det_ms * 1e3:.0f} us)')
        a.grid(alpha=0.3)
    axs[0].legend(fontsize=7, loc='lower left')
    axs[0].set_title(f"scenario {sc.name} ({sc.description})\nquench at {on:.4f} s "
                     f"(Q0 -> {sc.plant.quench.q0_quenched:g} in "
                     f"{sc.plant.quench.time_s * 1e3:g} ms); detected and drive off after "
                     f"{r.quench['detection_time_s'] * 1e6:.0f} us", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rf_margins() -> dict:
    """name -> the linearised RF loop's margins of ``scenario_beam`` with that RF controller and
    the tuning rule's verdict."""
    sc = load_scenario('scenario_beam')
    out = {}
    for alg in RF_ALGORITHMS:
        m = rf_loop(sc, alg).summary()
        ok, why = tu.admits(m)
        out[alg] = {'gain_margin_db': m['gain_margin_db_scan'],
                    'phase_margin_deg': m['phase_margin_deg'], 'admissible': ok, 'reason': why}
    return out


#: the compared figures of the beam: key, label, scale, unit
BEAM_FIGURES = (('on.amplitude_peak', 'beam on: amplitude peak', 1e3, '1e-3'),
                ('on.phase_peak_deg', 'beam on: phase peak', 1.0, 'deg'),
                ('on.back_within_1e-4_s', 'beam on: back within 1e-4', 1e3, 'ms'),
                ('off.amplitude_peak', 'beam off: amplitude peak', 1e3, '1e-3'),
                ('off.phase_peak_deg', 'beam off: phase peak', 1.0, 'deg'),
                ('off.back_within_1e-4_s', 'beam off: back within 1e-4', 1e3, 'ms'),
                ('forward_w.before', 'forward power before the beam', 1.0, 'W'),
                ('forward_w.with beam', 'forward power with the beam', 1.0, 'W'),
                ('forward_w.after', 'forward power at the end of the run', 1.0, 'W'),
                ('rms.amplitude', 'amplitude error RMS, t >= 0.3 s', 1e6, '1e-6'),
                ('rms.phase_deg', 'phase error RMS, t >= 0.3 s', 1e3, 'mdeg'))


def seed_figures(rows: list[dict]) -> dict:
    """The beam's figures over the seeds (mean, sd per controller; PI - ADRC paired) and the
    quench's."""
    by = {a: sorted((r for r in rows if r['alg'] == a), key=lambda r: r['seed'])
          for a in (*RF_ALGORITHMS, 'quench')}
    beam = {}
    for key, *_ in BEAM_FIGURES:
        ok = all(r['status'] == 'completed' for a in RF_ALGORITHMS for r in by[a])
        beam[key] = {a: tu.mean_sd([r[key] for r in by[a]]) for a in RF_ALGORITHMS}
        if ok:
            beam[key]['pi_minus_adrc'] = tu.paired_difference(
                [r[key] for r in by['pi']], [r[key] for r in by['adrc']])
    q = by['quench']
    return {'beam': beam, 'statuses': {a: sorted({r['status'] for r in by[a]}) for a in by},
            'quench': {'onset_s': tu.mean_sd([r['onset_s'] for r in q]),
                       'detection_time_s': tu.mean_sd([r['detection_time_s'] for r in q]),
                       'runs': len(q)}}


def report_lines(fig: dict, margins: dict, meta: dict) -> list[str]:
    """The Markdown report."""
    lines = ['# RF effects: beam loading and the quench', '',
             'Generated by `.venv/bin/python -m virtual_cavity.analysis.rf_effects --out '
             'docs/rf_effects` (module docstring: the method).  The default measurement chain; '
             f'{meta["runs"]} runs on the seeds {meta["seeds"][0]}..{meta["seeds"][-1]} '
             f'({len(meta["seeds"])}), {meta["duration_s"]:g} s each (the quench runs end at the '
             f'quench); wall time {meta["wall_s"] / 60:.1f} min on {meta["workers"]} worker '
             'processes.  Run statuses: ' + '; '.join(
                 f'{a}: {", ".join(v)}' for a, v in fig['statuses'].items()) + '.', '',
             'The RF controllers are the scenarios\' (the paper\'s RF gains, not tuned here); '
             'their linearised RF loops under the tuning rule (gain margin >= '
             f'{tu.MIN_GAIN_MARGIN_DB:g} dB, phase margin >= {tu.MIN_PHASE_MARGIN_DEG:g} deg): '
             + '; '.join(f'RF {a.upper()} {m["gain_margin_db"]:.2f} dB / '
                         f'{m["phase_margin_deg"]:.1f} deg ('
                         + ('passes' if m['admissible'] else f'fails: {m["reason"]}') + ')'
                         for a, m in margins.items()) + '.', '',
             '## Beam loading (scenario beam: 0.1 mA on crest from 0.4 s to 0.7 s)', '',
             'Mean +- sd over the seeds; PI - ADRC: the mean of the per-seed differences +- the '
             'half width of its 95 % confidence interval ("**inside the interval**": zero lies '
             'in it, the difference is not resolved by these seeds).', '',
             '| figure | unit | RF ADRC | RF PI | PI - ADRC |', '|---|---|---|---|---|']
    for key, label, scale, unit in BEAM_FIGURES:
        x = fig['beam'][key]
        cells = [f'{x[a][0] * scale:.4g} +- {x[a][1] * scale:.2g}' for a in RF_ALGORITHMS]
        d = x.get('pi_minus_adrc')
        diff = '-' if d is None else (f'{d.mean * scale:+.4g} +- {d.half_width * scale:.2g}'
                                      + ('' if d.resolved else ' **inside the interval**'))
        lines.append(f'| {label} | {unit} | ' + ' | '.join(cells) + f' | {diff} |')
    q = fig['quench']
    lines += ['', f'The ADRC\'s extended state steps by {meta["f_hat_step"][0]:.3f} '
              f'{meta["f_hat_step"][1]:+.3f}i x the beam forcing R_L w_half I_b (the figure\'s '
              'run, one seed).', '',
              '## Quench (scenario quench)', '',
              f'Onset {q["onset_s"][0]:.4f} +- {q["onset_s"][1]:.2g} s, detected and the drive '
              f'switched off {q["detection_time_s"][0] * 1e6:.0f} +- '
              f'{q["detection_time_s"][1] * 1e6:.2g} us after it ({q["runs"]} seeds).', '',
              '![beam loading](beam_loading.png)', '', '![quench](quench.png)', '']
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', default='docs/rf_effects', help='output directory')
    ap.add_argument('--duration', type=float, default=SD.DURATION_S, help='simulated s per run')
    ap.add_argument('--seeds', default=','.join(map(str, SD.SCORING_SEEDS)))
    ap.add_argument('--workers', type=int, default=2)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seeds = [int(x) for x in a.seeds.split(',')]
    tasks = [(alg, s, a.duration) for alg in RF_ALGORITHMS for s in seeds]
    rows = SD.parallel(beam_seed, tasks, a.workers) + SD.parallel(
        quench_seed, [(s, a.duration) for s in seeds], a.workers)
    fig = seed_figures(rows)
    runs = beam_runs()
    nums = beam_numbers(runs)
    fig_beam(runs, out / 'beam_loading.png')
    q = quench_run()
    fig_quench(q, out / 'quench.png')
    margins = rf_margins()
    fh = nums['adrc']['f_hat_step_per_forcing']
    meta = {'seeds': seeds, 'duration_s': a.duration, 'workers': a.workers,
            'runs': len(rows) + 3, 'wall_s': time.perf_counter() - t0,
            'f_hat_step': [fh.real, fh.imag]}
    (out / 'rf_effects.md').write_text('\n'.join(report_lines(fig, margins, meta)) + '\n')
    doc = {'meta': meta, 'rf_margins': margins,
           'seeds': {'beam': {k: {n: (v.as_dict() if isinstance(v, tu.PairedDifference)
                                      else list(v)) for n, v in x.items()}
                              for k, x in fig['beam'].items()},
                     'quench': fig['quench'], 'statuses': fig['statuses'], 'rows': rows},
           'figure_runs': {
               'beam': {k: {**v, 'f_hat_step_per_forcing': (
                   [v['f_hat_step_per_forcing'].real, v['f_hat_step_per_forcing'].imag]
                   if 'f_hat_step_per_forcing' in v else None)} for k, v in nums.items()},
               'quench': {'status': q['res'].status, 'reason': q['res'].reason,
                          **q['res'].quench}}}
    (out / 'rf_effects.json').write_text(json.dumps(doc, indent=2, default=float) + '\n')
    print(f'wrote {out / "rf_effects.md"} ({meta["runs"]} runs, {meta["wall_s"]:.0f} s)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())


__all__ = ['beam_runs', 'beam_numbers', 'beam_seed', 'quench_seed', 'quench_run', 'fig_beam',
           'fig_quench', 'seed_figures', 'main']

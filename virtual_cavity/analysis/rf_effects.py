"""Figures and figures-of-merit of the RF effects: beam loading (RF PI against RF ADRC) and the
quench with the LLRF's quench detector.

    .venv/bin/python -m virtual_cavity.analysis.rf_effects --out docs/rf_effects

runs ``scenario_beam`` with RF ADRC and with RF PI (the controllers called step by step, so that
the ADRC's extended state is recorded) and ``scenario_quench``, and writes ``beam_loading.png``,
``quench.png`` and ``rf_effects.json`` (docs/model.md "Beam loading", "Q-slope and quench").
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from virtual_cavity.analysis import metrics as mx
from virtual_cavity.model import cavity as cav
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import make_objects, run_inprocess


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
                    'fw': 1.0 / (c.r_over_q_linac_ohm * c.q_ext)}
    return out


def beam_numbers(runs: dict) -> dict:
    """Per controller: amplitude and phase peaks after the beam switches on and off, the time
    back within 1e-4, forward power before / with / after, and the ADRC's f_hat step."""
    res = {}
    for alg, x in runs.items():
        ser, sc = x['res'].series, x['sc']
        amp, ph = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
        t = ser.t_s
        pf = x['fw'] * np.abs(ser.forward) ** 2
        b = sc.plant.beam
        row = {}
        for name, t0 in (('on', b.on_s), ('off', b.off_s)):
            m = (t >= t0) & (t < t0 + 0.05)
            k = np.flatnonzero(m & (np.abs(amp) > 1e-4))
            row[name] = {'amplitude_peak': float(np.max(np.abs(amp[m]))),
                         'phase_peak_deg': float(np.max(np.abs(ph[m]))),
                         'back_within_1e-4_s': float(t[k[-1]] - t0) if len(k) else 0.0}
        k_on, k_off = (int(round(v / sc.plant.ts_s)) for v in (b.on_s, b.off_s))
        row['forward_w'] = {'before': float(pf[k_on - 1000:k_on].mean()),
                            'with beam': float(pf[k_off - 1000:k_off].mean()),
                            'after': float(pf[-1000:].mean())}
        if alg == 'adrc':
            fh = x['f_hat']
            row['f_hat_step_per_forcing'] = complex((fh[k_off - 100] - fh[k_on - 100])
                                                    / x['forcing'])
        res[alg] = row
    return res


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', default='docs/rf_effects', help='output directory')
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = beam_runs()
    nums = beam_numbers(runs)
    fig_beam(runs, out / 'beam_loading.png')
    q = quench_run()
    fig_quench(q, out / 'quench.png')
    doc = {'beam': {k: {**v, 'f_hat_step_per_forcing': (
        [v['f_hat_step_per_forcing'].real, v['f_hat_step_per_forcing'].imag]
        if 'f_hat_step_per_forcing' in v else None)} for k, v in nums.items()},
        'quench': {'status': q['res'].status, 'reason': q['res'].reason, **q['res'].quench}}
    (out / 'rf_effects.json').write_text(json.dumps(doc, indent=2) + '\n')
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())


__all__ = ['beam_runs', 'beam_numbers', 'quench_run', 'fig_beam', 'fig_quench', 'main']

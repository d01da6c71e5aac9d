"""The figures of the reproduction report (PNG, matplotlib's Agg backend)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from virtual_cavity.paper.estimators import FINE_F
from virtual_cavity.paper.specs import config_of, scenario_label, seed_key

TIME_FIG_SPAN_S = 0.2
#: line styles of the spectra (runs that coincide stay visible)
SPEC_STYLES = ('-', '-', (0, (5, 3)), '-', (0, (5, 3)), (0, (1, 2)), '-', (0, (5, 3)))
DPI = 90


def _plt():
    # local: the backend is chosen before pyplot is imported, and only when figures are drawn
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # local: see above
    return plt


#: the traces of the filling figure: (run, colour, line style)
FILL_CURVES = (('fill_s1', 'C0', '-'), ('fill_s2', 'C1', '-'), ('fill_s2_xo', 'C1', '--'),
               ('fill_s3', 'C2', '-'), ('fill_s4', 'C3', '-'), ('fill_ol_pi', 'C0', ':'),
               ('fill_ol_adrc', 'C1', ':'))
START_CURVES = (('start_s1', 'C0', '-'), ('start_s2', 'C1', '-'), ('start_s2_xo', 'C1', '--'),
                ('start_s3', 'C2', '-'), ('start_s4', 'C3', '-'))
#: the zoomed phase panel starts here [s of the run's length]: after the step's first ms
ZOOM_FROM = 0.1


def _fill_column(axs, R, curves, title):
    """|V|, the phase error on a linear axis, and the same after the first tenth of the run
    (where the tuner's effect is), for the runs of ``curves`` that ran."""
    for key, col, ls in curves:
        if key not in R:
            continue
        fl = R[key]['fill']
        t = fl['t_s'] * 1e3
        axs[0].plot(t, fl['v_abs'] / 1e6, color=col, ls=ls, lw=1.1, label=R[key]['label'])
        axs[1].plot(t, fl['ph'], color=col, ls=ls, lw=0.9)
        late = fl['t_s'] >= ZOOM_FROM * fl['t_s'][-1]
        axs[2].plot(t[late], fl['ph'][late], color=col, ls=ls, lw=0.9)
    axs[0].axhline(9.0, color='k', lw=0.5, label='set point 9 MV')
    axs[0].set_ylabel('|V| [MV]')
    axs[0].set_title(title, fontsize=9)
    axs[0].legend(fontsize=6, loc='lower right')
    axs[1].set_ylabel('phase error [deg]')
    axs[1].set_title('phase error, whole run (linear axis)', fontsize=8)
    axs[2].set_ylabel('phase error [deg]')
    axs[2].set_title(f'phase error after the first {100 * ZOOM_FROM:g} % of the run', fontsize=8)
    axs[2].set_xlabel('time [ms]')
    for ax in axs:
        ax.grid(alpha=0.3)
    for ax in axs[1:]:
        ax.axhline(0.0, color='k', lw=0.5)


def fig_filling(R: dict[str, dict], path: Path) -> None:
    """The step filling (ideal amplifier, 10 ms) and the real start-up (3.8 kW, 0.3 s): field,
    phase error and its tail, every RF/tuner combination that ran."""
    plt = _plt()
    fig, axs = plt.subplots(3, 2, figsize=(12, 9))
    _fill_column(axs[:, 0], R, FILL_CURVES, 'Step set point 9 MV at t = 0, ideal amplifier, '
                 'tuner closed from t = 0')
    _fill_column(axs[:, 1], R, START_CURVES, 'Real start-up: 3.8 kW amplifier, drive limit, no '
                 'pre-tune, 0.1 s ramp, piezo loop from t = 0')
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_detuning_time(R: dict[str, dict], W: dict[str, dict], path: Path) -> None:
    """The response (run minus twin) of seed 1 over the first part of the window, and the
    twins (the start-up transient alone)."""
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    groups = [(['ol_pi', 's1', 's2', 's5'], 'response, PI in the tuner loop (scenarios 1, 2, 5)',
               'resp'),
              (['ol_pi', 's3', 's4', 's3_best'], 'response, ADRC in the tuner loop (scenarios 3, '
               '4, the tuned ADRC)', 'resp'),
              (['ol_pi', 's1', 's3'], 'start-up transient alone (the twins: no microphonics, '
               'noise-free receivers)', 'quiet')]
    for ax, (cfgs, title, what) in zip(axs, groups):
        for i, c in enumerate(cfgs):
            k = seed_key(c, 1)
            w = W[k]
            t, d = w['t_dec'], w['resp_dec'] if what == 'resp' else w['quiet_dec']
            sel = t <= t[0] + TIME_FIG_SPAN_S
            t, d = t[sel], d[sel]
            lab = R[k]['label'].rsplit(', seed', 1)[0] + (', twin' if what == 'quiet' else '')
            ax.plot(t, d, lw=0.8 if i == 0 else 0.6, color='0.6' if i == 0 else f'C{i - 1}',
                    label=lab)
        ax.set_ylabel('detuning [Hz]')
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        lo, hi = ax.get_ylim()        # room above the curves for the legend, not over them
        ax.set_ylim(lo, hi + 0.5 * (hi - lo))
        ax.legend(fontsize=6.5, loc='upper right', ncol=2)
    axs[2].set_xlabel('time [s]')
    fig.suptitle(f'Detuning in the time domain, seed 1 (114 us piezo delay; the first '
                 f'{TIME_FIG_SPAN_S:g} s of the metrics window)', fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def mean_asd(W: dict[str, dict], cfg: str) -> tuple[np.ndarray, np.ndarray, int]:
    """The response's amplitude spectral density of configuration ``cfg``, power-averaged over
    its seeds: (f [Hz], ASD [Hz/sqrt(Hz)], the number of seeds)."""
    keys = [k for k in W if config_of(k) == cfg]
    f = W[keys[0]]['resp_spectrum'][0]
    p = np.mean([W[k]['resp_spectrum'][1] ** 2 for k in keys], axis=0)
    return f, np.sqrt(p), len(keys)


def fig_spectra(R: dict[str, dict], W: dict[str, dict], panels: Sequence[Sequence[str]],
                path: Path, title: str) -> None:
    """The response spectra (mean over seeds) of the configurations, one panel a group, each
    beside the open loop, 2 Hz to 2 kHz on log axes."""
    plt = _plt()
    fig, axs = plt.subplots(len(panels), 1, figsize=(10, 3.6 * len(panels)), squeeze=False)
    for ax, cfgs in zip(axs[:, 0], panels):
        for i, c in enumerate(cfgs):
            f, a, n = mean_asd(W, c)
            sel = (f >= 2) & (f <= 2000)
            lab = R[seed_key(c, 1)]['label'].rsplit(', seed', 1)[0] + f' ({n} seeds)'
            ax.loglog(f[sel], a[sel], lw=1.3 if i == 0 else 0.9,
                      ls=SPEC_STYLES[i % len(SPEC_STYLES)],
                      color='0.5' if i == 0 else f'C{i - 1}', label=lab)
        for fmode in (41.7, 93.7, 171.7, 193.5):
            ax.axvline(fmode, color='0.85', lw=0.5)
        ax.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=6.5, loc='lower left')
    axs[-1, 0].set_xlabel('frequency [Hz]')
    fres = W[next(iter(W))]['resp_spectrum'][0][1]
    axs[0, 0].set_title(f'{title}\n(response: run minus its twin; Welch, {fres:.2f} Hz '
                        f'resolution, power mean over the seeds)', fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_sensitivity(S: dict[str, object], path: Path) -> None:
    plt = _plt()
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 10.5), sharex=True)
    sel_f = FINE_F >= 5

    def curve(ax, name, col, measured=True):
        d = S['curves'][name]
        if measured:
            fm, hm = d['measured']
            sel = (fm >= 5) & (fm <= 2000)
            ax.semilogx(fm[sel], 20 * np.log10(np.abs(hm[sel])), color=col, lw=0.8, alpha=0.75,
                        label=f"measured (injection): {d['label']}")
        ax.semilogx(FINE_F[sel_f], 20 * np.log10(np.abs(d['linear'][sel_f])), color=col, lw=1.3,
                    ls='--', label=f"linearised: {d['label']}")
    curve(a1, 'pi', 'C0')
    curve(a1, 'adrc', 'C3')
    fm, hm = S['mic']
    sel = (fm >= 5) & (fm <= 2000)
    a1.semilogx(fm[sel], 20 * np.log10(np.abs(hm[sel])), color='0.55', lw=0.6,
                label='measured (microphonics: scenario 1 vs open loop)')
    a1.semilogx(FINE_F[sel_f], 20 * np.log10(np.abs(S['design'][sel_f])), color='k', lw=1.0,
                ls=':', label='design loop (quasi-static path + delay, no modes)')
    a1.set_title('Tuner-loop sensitivity |S| (closed / open detuning), 114 us delay', fontsize=10)
    curve(a2, 'pi', 'C0', measured=False)
    curve(a2, 'pi_nd', 'C4')
    curve(a2, 'aff', 'C2')
    a2.set_title('PI with and without the delay; PI + AFF (notch at 80 Hz)', fontsize=10)
    for ax in (a1, a2):
        ax.axhline(-3, color='k', lw=0.5)
        ax.axhline(0, color='k', lw=0.5, ls=':')
        ax.set_ylim(-45, 12)
        ax.set_ylabel('|S| [dB]')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=6.5, loc='lower right')
    for fmode in (41.7, 93.7, 171.7, 193.5):
        for ax in (a1, a2, a3):
            ax.axvline(fmode, color='0.8', lw=0.5)
    fo, ao = S['asd_open']
    fc, ac = S['asd_closed']
    sel = (fo >= 5) & (fo <= 2000)
    a3.loglog(fo[sel], ao[sel], color='0.5', lw=1.0, label='tuner open loop (RF PI), measured')
    a3.loglog(fc[sel], ac[sel], color='C0', lw=1.0, label=scenario_label(1) + ', measured')
    a3.loglog(fo[sel], ao[sel] * np.abs(S['linear_on_welch'][sel]), color='C1', lw=1.0, ls='--',
              label='open loop x |S| of the linearised loop')
    a3.set_xlabel('frequency [Hz]')
    a3.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    a3.set_title('Response to the microphonics: the 4 driven modes (grey lines) against |S|',
                 fontsize=10)
    a3.grid(True, which='both', alpha=0.3)
    a3.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def write_figures(R, A, out: Path) -> None:
    """Write the five PNG figures of the report into ``out``."""
    W = A['W']
    fig_filling(R, out / 'filling.png')
    fig_detuning_time(R, W, out / 'detuning_time.png')
    fig_spectra(R, W, [['ol_pi', 's1', 's2', 's5'], ['ol_pi', 's3', 's4', 's3_best']],
                out / 'detuning_spectra_delay.png',
                'Disturbance control in the frequency domain (114 us piezo delay)')
    fig_spectra(R, W, [['ol_pi', 's1', 's1_nd'], ['ol_pi', 's3', 's3_nd', 's3_best_nd']],
                out / 'detuning_spectra_no_delay.png',
                'Disturbance control in the frequency domain without the piezo delay')
    fig_sensitivity(A['sens'], out / 'sensitivity.png')

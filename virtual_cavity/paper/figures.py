"""The figures of the reproduction report (PNG, matplotlib's Agg backend)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from virtual_cavity.paper.estimators import FINE_F
from virtual_cavity.paper.specs import scenario_label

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


def fig_filling(R: dict[str, dict], path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    curves = [('fill_s1', scenario_label(1), 'C0', '-'), ('fill_s2', scenario_label(2), 'C1', '-'),
              ('fill_ol_pi', 'RF PI, tuner open loop', 'C0', ':'),
              ('fill_ol_adrc', 'RF ADRC, tuner open loop', 'C1', ':')]
    for key, lab, col, ls in curves:
        fl = R[key]['fill']
        t = fl['t_s'] * 1e3
        a1.plot(t, fl['v_abs'] / 1e6, color=col, ls=ls, lw=1.2, label=lab)
        a2.plot(t, fl['ph'], color=col, ls=ls, lw=1.0, label=lab)
    a1.axhline(9.0, color='k', lw=0.5, label='set point 9 MV')
    a1.set_ylabel('|V| [MV]')
    a1.set_title('Cavity filling, step set point 9 MV at t = 0 (Lorentz force on)')
    a1.legend(fontsize=8, loc='lower right')
    a1.grid(alpha=0.3)
    a2.axhline(0.0, color='k', lw=0.5)
    a2.set_ylabel('phase error [deg]\n(symmetric log axis)')
    a2.set_xlabel('time [ms]')
    # the whole error: linear within +-1 deg, logarithmic beyond (the first 1 ms reaches tens
    # of degrees, the settled error is below 0.1 deg)
    a2.set_yscale('symlog', linthresh=1.0)
    a2.set_title('phase error against the 0 deg set point', fontsize=9)
    a2.grid(alpha=0.3, which='both')
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_detuning_time(R: dict[str, dict], W: dict[str, dict], path: Path) -> None:
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    groups = [(['ol_pi', 's1', 's2', 's5'], 'response to the microphonics, PI in the tuner loop '
               '(scenarios 1, 2, 5)', 'resp'),
              (['ol_pi', 's3', 's4'], 'response to the microphonics, ADRC in the tuner loop '
               '(scenarios 3, 4)', 'resp'),
              (['ol_pi', 's1', 's3'], 'start-up transient alone (the same runs without '
               'microphonics)', 'quiet')]
    for ax, (keys, title, what) in zip(axs, groups):
        for i, k in enumerate(keys):
            w = W[k]
            t, d = w['t_dec'], w['resp_dec'] if what == 'resp' else w['quiet_dec']
            sel = t <= t[0] + TIME_FIG_SPAN_S
            t, d = t[sel], d[sel]
            lab = R[k]['label'] + (', no microphonics' if what == 'quiet' else '')
            ax.plot(t, d, lw=0.8 if i == 0 else 0.6, color='0.6' if i == 0 else f'C{i - 1}',
                    label=lab)
        ax.set_ylabel('detuning [Hz]')
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        lo, hi = ax.get_ylim()        # room above the curves for the legend, not over them
        ax.set_ylim(lo, hi + 0.5 * (hi - lo))
        ax.legend(fontsize=6.5, loc='upper right', ncol=2)
    axs[2].set_xlabel('time [s]')
    fig.suptitle(f'Microphonics control in the time domain (114 us piezo delay; the first '
                 f'{TIME_FIG_SPAN_S:g} s of the metrics window)', fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def fig_spectra(R: dict[str, dict], W: dict[str, dict], keys: Sequence[str], path: Path,
                title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, k in enumerate(keys):
        f, a = W[k]['resp_spectrum']
        sel = (f > 0) & (f <= 500)
        ax.semilogy(f[sel], a[sel], lw=1.4 if i == 0 else 1.0, ls=SPEC_STYLES[i % len(SPEC_STYLES)],
                    color='0.5' if i == 0 else f'C{i - 1}', label=R[k]['label'])
    ax.set_xlabel('frequency [Hz]')
    ax.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    ax.set_title(title + '\n(response to the microphonics: run minus its microphonics-free twin)',
                 fontsize=9)
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=6.5, loc='upper left', bbox_to_anchor=(1.01, 1.0))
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
    fig_spectra(R, W, ['ol_pi', 's1', 's2', 's3', 's4', 's5'], out / 'detuning_spectra_delay.png',
                'Microphonics control in the frequency domain (114 us piezo delay)')
    fig_spectra(R, W, ['ol_pi', 's1_nd', 's2_nd', 's3_nd', 's4_nd', 's5_nd', 's3_fo500_nd',
                       's3_best_nd'], out / 'detuning_spectra_no_delay.png',
                'Microphonics control in the frequency domain without tuner time delay')
    fig_sensitivity(A['sens'], out / 'sensitivity.png')

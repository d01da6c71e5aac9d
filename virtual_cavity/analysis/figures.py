"""Figures of a run (matplotlib, Agg backend): filling, detuning in time, detuning spectrum."""
from __future__ import annotations

from pathlib import Path
from collections.abc import Sequence

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from virtual_cavity.analysis import metrics as mx  # noqa: E402
from virtual_cavity.sim.series import Series  # noqa: E402


def filling(runs: Sequence[tuple], path, t_max_s: float = 5e-3) -> Path:
    """Amplitude [MV] and phase error [deg] during filling; runs = [(label, series, sp_v, sp_deg)]."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for label, ser, sp, ph in runs:
        n = min(len(ser), int(round(t_max_s / ser.ts_s)) + 1)
        t = ser.t_s[:n] * 1e3
        a1.plot(t, np.abs(ser.probe[:n]) / 1e6, label=label)
        _, pe = mx.field_errors(ser.truncated(n), sp, ph)
        a2.plot(t, pe, label=label)
    a1.set_ylabel('|V| [MV]')
    a1.set_title('Cavity filling')
    a1.grid(True, alpha=0.3)
    a1.legend()
    a2.set_ylabel('phase error [deg]')
    a2.set_xlabel('time [ms]')
    a2.grid(True, alpha=0.3)
    lim = 2.0
    a2.set_ylim(-lim, lim)
    fig.tight_layout()
    return _save(fig, path)


def detuning_time(runs: Sequence[tuple], path, t0_s: float = 0.0) -> Path:
    """Detuning [Hz] in time; runs = [(label, series)]."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, ser in runs:
        w = ser.t_s >= t0_s
        ax.plot(ser.t_s[w], ser.detuning_hz[w], label=label, lw=0.7)
    ax.set_xlabel('time [s]')
    ax.set_ylabel('detuning [Hz]')
    ax.set_title('Detuning in the time domain')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def spectrum_of(ser: Series, t0_s: float, streamed: tuple | None = None):
    """(f_hz, asd) of the detuning from ``t0_s`` on: ``streamed`` (the full-rate spectrum of a
    run whose series is decimated) when given, else the Welch spectrum of the series."""
    if streamed is not None:
        return streamed
    w = ser.t_s >= t0_s
    return mx.spectrum(ser.detuning_hz[w], ser.ts_s)


def detuning_spectrum(runs: Sequence[tuple], path, t0_s: float = 0.0, f_max_hz: float = 1000.0,
                      title: str = 'Detuning spectrum') -> Path:
    """Welch amplitude spectral density of the detuning; runs = [(label, series)] or
    [(label, series, (f_hz, asd))] with a precomputed (streamed) spectrum."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, ser, *streamed in runs:
        f, asd = spectrum_of(ser, t0_s, streamed[0] if streamed else None)
        k = (f > 0) & (f <= f_max_hz)
        ax.semilogy(f[k], asd[k], label=label, lw=0.9)
    ax.set_xlabel('frequency [Hz]')
    ax.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    ax.set_title(title)
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def run_figures(ser: Series, sc, out_dir, open_loop: Series | None = None,
                spectrum: tuple | None = None, open_loop_spectrum: tuple | None = None) -> list[Path]:
    """The three standard figures of one run into out_dir.  ``spectrum`` /
    ``open_loop_spectrum``: the streamed full-rate spectra of runs whose series are decimated."""
    out = Path(out_dir)
    label = f'scenario {sc.name}: {sc.description}' if sc.description else f'scenario {sc.name}'
    paths = [filling([(label, ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)],
                     out / 'filling.png')]
    runs = [(label, ser)]
    spectra = [(label, ser, spectrum)]
    if open_loop is not None:
        runs.insert(0, ('tuner open loop (same seed)', open_loop))
        spectra.insert(0, ('tuner open loop (same seed)', open_loop, open_loop_spectrum))
    paths.append(detuning_time(runs, out / 'detuning_time.png', t0_s=sc.run.settle_s))
    paths.append(detuning_spectrum(spectra, out / 'detuning_spectrum.png', t0_s=sc.run.settle_s))
    return paths


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

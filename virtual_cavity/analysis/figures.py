"""Figures of a run (matplotlib, Agg backend): the CW start-up (filling.png), detuning in time,
detuning spectrum."""
from __future__ import annotations

from pathlib import Path
from collections.abc import Sequence

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from virtual_cavity.analysis import metrics as mx  # noqa: E402
from virtual_cavity.sim.series import Series  # noqa: E402


def start_up_window_s(sc, duration_s: float) -> float:
    """End of the start-up figure [s]: the whole set-point ramp, the closing of the tuner loop
    and the start of the metrics window (10 % beyond the latest), at least 5 ms, at most the run."""
    t = max(5e-3, 1.1 * max(sc.llrf.setpoint_ramp_s, sc.tuner.enable_s, sc.run.settle_s))
    return min(duration_s, t)


def setpoint_errors(ser: Series, sc):
    """(set point |r(t)| [V], relative amplitude error, phase error [deg]) of the probe against
    the set point of the same instant (NaN while |r| < 1 % of the final amplitude)."""
    from llrf_controller.setpoint import Setpoint
    ll = sc.llrf
    r = Setpoint(ll.setpoint_v, ll.setpoint_phase_deg, ll.setpoint_ramp_s, ll.setpoint_ramp_shape)
    ref = np.array([complex(*r(t)) for t in ser.t_s])
    mag = np.abs(ref)
    ok = mag >= 0.01 * ll.setpoint_v
    with np.errstate(divide='ignore', invalid='ignore'):
        amp = np.where(ok, (np.abs(ser.probe) - mag) / ll.setpoint_v, np.nan)
        ph = np.where(ok, np.degrees(np.angle(ser.probe * np.conj(ref))), np.nan)
    return mag, amp, ph


def start_up(ser: Series, sc, path, duration_s: float | None = None) -> Path:
    """The CW start-up of a run: field and set point [MV], amplitude and phase error against the
    set point of the same instant, forward power [kW]; the metrics window is shaded."""
    from virtual_cavity.model.cavity import constants, powers_w
    t_end = start_up_window_s(sc, ser.t_s[-1] if duration_s is None else duration_s)
    k = ser.t_s <= t_end
    part = Series(ser.ts_s, {f: a[k] for f, a in ser.data.items()})
    t = part.t_s
    mag, amp, ph = setpoint_errors(part, sc)
    c = constants(sc.plant.electrical)
    p_for = np.array([powers_w(c, 0j, f, sc.plant.electrical.f_rf_hz)['forward'] for f in part.forward])
    fig, (a1, a2, a3, a4) = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    a1.plot(t, np.abs(part.probe) / 1e6, label='|V|')
    a1.plot(t, mag / 1e6, '--', label='set point')
    a1.set_ylabel('field [MV]')
    a1.set_title(f'CW start-up, scenario {sc.name}' + (f' ({sc.description})' if sc.description else ''))
    a1.legend(fontsize=8)
    a2.plot(t, amp)
    a2.set_ylabel('amplitude error\n(rel. to set point)')
    a3.plot(t, ph)
    a3.set_ylabel('phase error [deg]')
    a4.plot(t, p_for / 1e3)
    a4.set_ylabel('forward power [kW]')
    a4.set_xlabel('time [s]')
    for ax in (a1, a2, a3, a4):
        ax.grid(True, alpha=0.3)
        if sc.run.settle_s < t_end:
            ax.axvspan(sc.run.settle_s, t_end, color='0.9', zorder=0)
    if sc.tuner.enable_s > 0 and sc.tuner.algorithm != 'none':
        for ax in (a1, a2, a3, a4):
            ax.axvline(sc.tuner.enable_s, color='0.5', lw=0.8, ls=':')
    a4.text(0.99, 0.9, 'shaded: metrics window; dotted: tuner loop closes', transform=a4.transAxes,
            ha='right', va='top', fontsize=7)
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
    paths = [start_up(ser, sc, out / 'filling.png')]
    runs = [(label, ser)]
    spectra = [(label, ser, spectrum)]
    if open_loop is not None:
        runs.insert(0, ('tuner open loop (same seed)', open_loop))
        spectra.insert(0, ('tuner open loop (same seed)', open_loop, open_loop_spectrum))
    paths.append(detuning_time(runs, out / 'detuning_time.png', t0_s=sc.run.settle_s))
    paths.append(detuning_spectrum(spectra, out / 'detuning_spectrum.png', t0_s=sc.run.settle_s))
    return paths


def latency_histogram(latency_s, path, tuner_rate_hz: float, title: str = '') -> Path:
    """Histogram of the tuner latencies of a real-time run [s -> us]: from the publication of
    a detuning sample to the application of its answer, with p50 / p99 marked and the tuner
    period (an answer later than that is 'late') as a reference line."""
    a = 1e6 * np.asarray(latency_s, dtype=float)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    if len(a):
        hi = max(float(np.percentile(a, 99.5)), 1e6 / tuner_rate_hz) * 1.2
        ax.hist(np.clip(a, 0, hi), bins=120, range=(0, hi), color='tab:blue')
        for q, style in ((50, '-'), (99, '--')):
            v = float(np.percentile(a, q))
            ax.axvline(v, color='k', ls=style, lw=1, label=f'p{q} {v:.0f} us')
        ax.axvline(1e6 / tuner_rate_hz, color='tab:red', lw=1,
                   label=f'tuner period {1e6 / tuner_rate_hz:.0f} us')
        ax.set_title((title + '\n' if title else '')
                     + f'{len(a)} answers applied; max {a.max():.0f} us (clipped at the right edge)',
                     fontsize=9)
        ax.legend(fontsize=8)
    ax.set_xlabel('tuner latency: sample published -> answer applied [us]')
    ax.set_ylabel('answers')
    ax.set_yscale('log')
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

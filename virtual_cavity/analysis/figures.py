"""Figures of a run (matplotlib, Agg backend): the CW start-up (filling.png), detuning in time,
detuning spectrum."""
from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from llrf_controller.setpoint import Setpoint  # noqa: E402
from virtual_cavity.analysis import metrics as mx  # noqa: E402
from virtual_cavity.model.cavity import constants  # noqa: E402
from virtual_cavity.sim.series import Series  # noqa: E402


def start_up_window_s(sc, duration_s: float) -> float:
    """End of the start-up figure [s]: the whole set-point ramp, the closing of the tuner loop
    and the start of the metrics window (10 % beyond the latest), at least 5 ms, at most the run."""
    t = max(5e-3, 1.1 * max(sc.llrf.setpoint_ramp_s, sc.tuner.enable_s, sc.run.settle_s))
    return min(duration_s, t)


def setpoint_errors(ser: Series, sc):
    """(set point |r(t)| [V], relative amplitude error, phase error [deg]) of the probe against
    the set point of the same instant (NaN while |r| < 1 % of the final amplitude)."""
    ll = sc.llrf
    r = Setpoint(ll.setpoint_v, ll.setpoint_phase_deg, ll.setpoint_ramp_s, ll.setpoint_ramp_shape)
    ref = np.array([complex(*r(t)) for t in ser.t_s])
    mag = np.abs(ref)
    ok = mag >= 0.01 * ll.setpoint_v
    with np.errstate(divide='ignore', invalid='ignore'):
        amp = np.where(ok, (np.abs(ser.probe) - mag) / ll.setpoint_v, np.nan)
        ph = np.where(ok, np.degrees(np.angle(ser.probe * np.conj(ref))), np.nan)
    return mag, amp, ph


def scenario_title(sc) -> str:
    """'scenario N (RF controller / tuner controller)': what every figure of a run names."""
    return f'scenario {sc.name}' + (f' ({sc.description})' if sc.description else '')


def start_up(ser: Series, sc, path, duration_s: float | None = None) -> Path:
    """The CW start-up of a run: field and set point [MV], amplitude error [%] and phase error
    [deg] against the set point of the same instant, forward and reflected power [kW] with the
    forward peak marked; the metrics window is shaded, the closing of the tuner loop dotted."""
    t_end = start_up_window_s(sc, ser.t_s[-1] if duration_s is None else duration_s)
    k = ser.t_s <= t_end
    part = Series(ser.ts_s, {f: a[k] for f, a in ser.data.items()})
    t = part.t_s
    mag, amp, ph = setpoint_errors(part, sc)
    c = constants(sc.plant.electrical)
    w_per_v2 = 1.0 / (c.r_over_q_linac_ohm * c.q_ext)     # cavity.powers_w
    p_for = w_per_v2 * np.abs(part.forward) ** 2
    p_ref = w_per_v2 * np.abs(part.reflected) ** 2
    fig, (a1, a2, a3, a4) = plt.subplots(4, 1, figsize=(8, 9.5), sharex=True)
    a1.plot(t, np.abs(part.probe) / 1e6, label='|V| (probe)')
    a1.plot(t, mag / 1e6, '--', label=f'set point ({sc.llrf.setpoint_v / 1e6:g} MV, '
            f'{sc.llrf.setpoint_ramp_s * 1e3:g} ms {sc.llrf.setpoint_ramp_shape} ramp)'
            if sc.llrf.setpoint_ramp_s > 0 else f'set point ({sc.llrf.setpoint_v / 1e6:g} MV step)')
    a1.set_ylabel('field |V| [MV]')
    a1.set_title(f'CW start-up, {scenario_title(sc)}')
    a2.plot(t, 100 * amp)
    a2.set_ylabel('amplitude error [%]\n(|V| - |r(t)|) / r_final')
    a3.plot(t, ph)
    a3.set_ylabel('phase error [deg]\nagainst r(t)')
    a4.plot(t, p_for / 1e3, label='forward')
    a4.plot(t, p_ref / 1e3, label='reflected', lw=0.9)
    if len(p_for):
        i = int(np.argmax(p_for))
        a4.plot([t[i]], [p_for[i] / 1e3], 'v', color='C0')
        a4.annotate(f'peak {p_for[i] / 1e3:.3g} kW at {t[i] * 1e3:.0f} ms', (t[i], p_for[i] / 1e3),
                    xytext=(8, -4), textcoords='offset points', fontsize=8, va='top')
        a4.text(0.99, 0.95, f'at {t[-1]:.3g} s: forward {p_for[-1] / 1e3:.3g} kW, '
                f'reflected {p_ref[-1] / 1e3:.3g} kW', transform=a4.transAxes, ha='right',
                va='top', fontsize=8)
    a4.set_ylabel('power [kW]')
    a4.set_xlabel('time [s]')
    a4.legend(fontsize=8, loc='center right')
    for ax in (a1, a2, a3, a4):
        ax.grid(True, alpha=0.3)
        if ax in (a2, a3):
            ax.axhline(0.0, color='0.6', lw=0.6)
        if sc.run.settle_s < t_end:
            ax.axvspan(sc.run.settle_s, t_end, color='0.9', zorder=0,
                       label=f'metrics window (t >= {sc.run.settle_s:g} s)' if ax is a1 else None)
    if sc.tuner.enable_s > 0 and sc.tuner.algorithm != 'none':
        for ax in (a1, a2, a3, a4):
            ax.axvline(sc.tuner.enable_s, color='0.5', lw=0.8, ls=':',
                       label=f'tuner loop closes ({sc.tuner.enable_s:g} s)' if ax is a1 else None)
    a1.legend(fontsize=8, loc='lower right')
    a3.text(0.01, 0.95, 'errors shown where |r(t)| >= 1 % of the final set point',
            transform=a3.transAxes, ha='left', va='top', fontsize=7, color='0.3')
    fig.tight_layout()
    return _save(fig, path)


def _rms(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else float('nan')


def detuning_time(runs: Sequence[tuple], path, t0_s: float = 0.0, title: str = '') -> Path:
    """Detuning [Hz] in time from ``t0_s`` on; runs = [(label, series)], the first drawn grey
    when there are several (the reference); every label gets its RMS over the window."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for i, (label, ser) in enumerate(runs):
        w = ser.t_s >= t0_s
        ref = len(runs) > 1 and i == 0
        ax.plot(ser.t_s[w], ser.detuning_hz[w], lw=0.7, color='0.6' if ref else f'C{i}',
                label=f'{label}: RMS {_rms(ser.detuning_hz[w]):.3g} Hz')
    ax.set_xlabel('time [s]')
    ax.set_ylabel('detuning (measured total) [Hz]')
    ax.set_title((title + '\n' if title else '') + f'Detuning in time, metrics window t >= {t0_s:g} s',
                 fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.margins(y=0.25)                 # room for the legend above the curves
    ax.legend(fontsize=8, loc='upper right')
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
                      title: str = 'Detuning spectrum', line_hz: float = 0.0) -> Path:
    """Welch amplitude spectral density of the detuning on log-log axes; runs = [(label,
    series)] or [(label, series, (f_hz, asd))] with a precomputed (streamed) spectrum.  With
    two runs (the first the tuner-open-loop reference) a lower panel shows their ratio
    closed / open [dB], the measured sensitivity of the tuner loop.  ``line_hz``: a
    microphonics line, marked."""
    spectra = []
    for label, ser, *streamed in runs:
        f, asd = spectrum_of(ser, t0_s, streamed[0] if streamed else None)
        k = (f > 0) & (f <= f_max_hz)
        spectra.append((label, f[k], asd[k]))
    ratio = len(spectra) == 2 and np.array_equal(spectra[0][1], spectra[1][1])
    if ratio:
        fig, (ax, ar) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                     gridspec_kw={'height_ratios': [2, 1]})
    else:
        fig, ax = plt.subplots(figsize=(8, 4))
    for i, (label, f, asd) in enumerate(spectra):
        ref = len(spectra) > 1 and i == 0
        ax.loglog(f, asd, label=label, lw=1.1 if ref else 0.9, color='0.5' if ref else f'C{i}')
    df = spectra[0][1][1] - spectra[0][1][0] if spectra and len(spectra[0][1]) > 1 else 0.0
    ax.set_ylabel('detuning ASD [Hz/sqrt(Hz)]')
    ax.set_title(f'{title}\nWelch, t >= {t0_s:g} s, resolution {df:.3g} Hz', fontsize=10)
    ax.grid(True, which='both', alpha=0.3)
    axes = [ax]
    if ratio:
        (_, f, a_open), (_, _, a_closed) = spectra
        with np.errstate(divide='ignore', invalid='ignore'):
            ar.semilogx(f, 20 * np.log10(a_closed / a_open), color='C1', lw=0.9)
        ar.axhline(0.0, color='k', lw=0.6)
        ar.set_ylabel('closed / open [dB]\n(measured |S|)')
        ar.grid(True, which='both', alpha=0.3)
        axes.append(ar)
    for a in axes:
        if line_hz and line_hz <= f_max_hz:
            a.axvline(line_hz, color='0.4', ls=':', lw=0.8,
                      label=f'{line_hz:g} Hz microphonics line' if a is ax else None)
    axes[-1].set_xlabel('frequency [Hz]')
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
    mic = sc.plant.microphonics
    paths.append(detuning_time(runs, out / 'detuning_time.png', t0_s=sc.run.settle_s,
                               title=scenario_title(sc)))
    paths.append(detuning_spectrum(spectra, out / 'detuning_spectrum.png', t0_s=sc.run.settle_s,
                                   title=f'Detuning spectrum, {scenario_title(sc)}',
                                   line_hz=mic.line_hz if mic.enabled and mic.line_amplitude_hz
                                   else 0.0))
    return paths


def latency_histogram(latency_s, path, tuner_rate_hz: float, title: str = '') -> Path:
    """Histogram of the tuner latencies of a real-time run [s -> us]: from the publication of
    a detuning sample to the application of its answer, on log-log axes (the latencies span
    decades: every answer is shown, none clipped), with p50 / p99 marked and the tuner period
    (an answer later than that is 'late') as a reference line."""
    a = 1e6 * np.asarray(latency_s, dtype=float)
    a = a[np.isfinite(a)]
    period_us = 1e6 / tuner_rate_hz
    title = textwrap.fill(title, 95)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    if len(a):
        lo = max(float(a.min()), 1.0)
        hi = max(float(a.max()), period_us) * 1.05
        ax.hist(np.clip(a, lo, None), bins=np.geomspace(lo, hi, 100), color='tab:blue')
        for q, style in ((50, '-'), (99, '--')):
            v = float(np.percentile(a, q))
            ax.axvline(v, color='k', ls=style, lw=1, label=f'p{q} {v:.0f} us')
        ax.axvline(period_us, color='tab:red', lw=1,
                   label=f'tuner period {period_us:.0f} us')
        late = int(np.count_nonzero(a > period_us))
        ax.set_title((title + '\n' if title else '')
                     + f'{len(a)} answers applied, {late} later than the period; '
                     f'max {a.max():.0f} us', fontsize=9)
        ax.set_xscale('log')
        ax.legend(fontsize=8)
    else:
        ax.set_title((title + '\n' if title else '') + 'no tuner answer was applied', fontsize=9)
        ax.text(0.5, 0.5, 'no answer of the tuner node reached the plant during the run\n'
                '(metrics.json: real_time.missing)', transform=ax.transAxes, ha='center',
                va='center', fontsize=9)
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


def lateness_histogram(lateness: dict, path, block_s: float, title: str = '') -> Path:
    """Histogram of how late the blocks of a real-time run started against their due times
    (``lateness``: metrics.json ``real_time.lateness``, its log-binned histogram [us]), on
    log-log axes, with p50 / p99 / max and the 1 ms line (a block later than that is counted
    in ``blocks_late_over_1ms``) and the block length as references."""
    edges = np.asarray(lateness['hist_edges_us'], dtype=float)
    counts = np.asarray(lateness['hist_counts'], dtype=float)
    title = textwrap.fill(title, 95)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    left = np.maximum(edges[:-1], 0.5)             # the [0, 1 us) bin drawn from 0.5 us
    ax.bar(left, counts, width=edges[1:] - left, align='edge', color='tab:blue')
    for key, style, name in (('p50_s', '-', 'p50'), ('p99_s', '--', 'p99'),
                             ('max_s', ':', 'max')):
        v = lateness.get(key)
        if v is not None and np.isfinite(v):
            ax.axvline(max(1e6 * v, 0.5), color='k', ls=style, lw=1, label=f'{name} {1e6 * v:.0f} us')
    ax.axvline(1e3, color='tab:red', lw=1, label='1 ms')
    ax.axvline(1e6 * block_s, color='tab:green', lw=1, label=f'block {1e6 * block_s:.0f} us')
    ax.set_title((title + '\n' if title else '') + f"{lateness['blocks']} blocks, "
                 f"{lateness['over_1ms']} more than 1 ms late", fontsize=9)
    ax.set_xscale('log')
    ax.set_yscale('log')
    ax.set_xlabel('block lateness: due time -> start of the block [us]')
    ax.set_ylabel('blocks')
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)

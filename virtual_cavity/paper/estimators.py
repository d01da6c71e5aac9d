"""Estimators on the simulated series: sensitivity (H1), band medians, the broadband -3 dB
frequency, settling times, the lock-in amplitude of a line and the window statistics of a run
against its microphonics-free twin.
"""
from __future__ import annotations

import functools
import math

import numpy as np
from scipy import signal

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.analysis import metrics as mx
from virtual_cavity.paper.specs import TWO_PI, twin_key

#: Welch segment length [samples] of the spectra and the sensitivity estimates
NPERSEG = 2 ** 16


def h1_sensitivity(x_open: np.ndarray, y_closed: np.ndarray, ts_s: float,
                   nperseg: int = NPERSEG):
    """Sensitivity estimate from the open- and closed-loop detuning of identical inputs.

    Returns ``(f, H1, ratio)`` with ``H1 = P_xy / P_xx`` (cross-spectral, complex) and
    ``ratio = sqrt(P_yy / P_xx)`` (plain spectra ratio), Welch, Hann, 50 % overlap.
    """
    n = min(len(x_open), len(y_closed))
    x, y = x_open[:n], y_closed[:n]
    nper = min(nperseg, n)
    f, pxx = signal.welch(x, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    _, pyy = signal.welch(y, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    _, pxy = signal.csd(x, y, fs=1 / ts_s, window='hann', nperseg=nper, detrend=False)
    with np.errstate(divide='ignore', invalid='ignore'):
        return f, pxy / pxx, np.sqrt(pyy / pxx)


def band_median(f: np.ndarray, mag: np.ndarray, centres: np.ndarray,
                frac_octave: float = 1 / 3) -> np.ndarray:
    """Median of ``mag`` in fractional-octave bands around ``centres`` (nearest bin if empty)."""
    out = np.empty(len(centres))
    half = 2 ** (frac_octave / 2)
    for i, fc in enumerate(centres):
        sel = (f >= fc / half) & (f <= fc * half)
        out[i] = np.median(mag[sel]) if np.any(sel) else mag[np.argmin(np.abs(f - fc))]
    return out


BAND_CENTRES = np.logspace(math.log10(2.0), math.log10(2000.0), 240)
#: frequencies between the modes of the model, where measured and linear |S| are compared
CHECK_F_HZ = (20.0, 60.0, 130.0, 220.0, 452.0, 710.0)
FINE_F = np.arange(0.25, 3000.0, 0.25)


def broadband_minus3db_hz(f: np.ndarray, mag: np.ndarray) -> float:
    """The broadband -3 dB frequency: first band centre (>= 2 Hz) where the 1/3-octave median
    of |S| reaches 1/sqrt(2)."""
    b = band_median(f, mag, BAND_CENTRES)
    return la.first_rise_above_hz(BAND_CENTRES, b, 1 / math.sqrt(2))


def fill_settling(t: np.ndarray, x: np.ndarray, tol: float) -> float:
    """First time after which |x| stays below tol to the end (NaN: not within the run)."""
    bad = np.flatnonzero(np.abs(x) > tol)
    if not len(bad):
        return float(t[0])
    return float(t[bad[-1] + 1]) if bad[-1] + 1 < len(t) else math.nan



@functools.lru_cache(maxsize=8)
def _lockin_basis(n: int, ts_s: float, f_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of 2 pi f t over n samples (shared by the runs of one window length)."""
    t = np.arange(n) * ts_s
    return np.cos(TWO_PI * f_hz * t), np.sin(TWO_PI * f_hz * t)


def lockin(x: np.ndarray, ts_s: float, f_hz: float) -> float:
    """Amplitude of the f_hz component of x by projection over the whole periods it holds."""
    per = 1.0 / (f_hz * ts_s)
    n = int(round(math.floor(len(x) / per) * per))
    if n < per:
        return math.nan
    cos, sin = _lockin_basis(n, float(ts_s), float(f_hz))
    xs = x[:n]
    c = 2.0 / n * np.dot(xs, cos)
    sn = 2.0 / n * np.dot(xs, sin)
    return float(math.hypot(c, sn))


def _twin_figures(q: dict, i0: int, n: int) -> dict[str, object]:
    """The twin's part of :func:`window_stats` (its window, spectrum peak, decimated trace),
    kept in the twin's result ``q`` under ``'_window'`` (one twin serves every seed)."""
    key = (i0, n)
    memo = q.setdefault('_window', {})
    if key not in memo:
        ts = q['ts_s']
        qd = q['det_full'][:n]
        fq, aq = mx.spectrum(qd[i0:], ts, NPERSEG)
        memo[key] = {'qd': qd, 'transient_rms': float(np.sqrt(np.mean(qd[i0:] ** 2))),
                     'transient_sd': float(np.std(qd[i0:])),
                     'transient_peak_hz': float(fq[1:][np.argmax(aq[1:])]) if len(fq) > 1
                     else math.nan}
    return memo[key]


def window_stats(R: dict[str, dict], key: str, line_hz: float) -> dict[str, object]:
    """Raw and disturbance-response figures of a run over its window (t >= settle).

    The response is the run minus its twin (same scenario and overrides, no microphonics,
    noise-free receivers: :data:`~virtual_cavity.paper.specs.QUIET`): the twin holds the
    start-up transient and the deterministic offsets (the calibration bias), the difference the
    closed loop's response to the microphonics and the front end's noise; the two runs clip the
    piezo on the same samples (checked), so the difference is that of a linear loop.
    """
    r = R[key]
    ts = r['ts_s']
    det = r['det_full']
    i0 = int(math.ceil(r['t0_window_s'] / ts - 1e-9))
    q = R[twin_key(key)]
    tw = _twin_figures(q, i0, len(det))
    qd = tw['qd']
    resp = det - qd
    w, wr = det[i0:], resp[i0:]
    f, a = mx.spectrum(wr, ts, NPERSEG)
    k = f <= 3000
    t = np.arange(len(det)) * ts
    dec = 5
    return {'raw_rms': float(np.sqrt(np.mean(w ** 2))), 'raw_mean': float(np.mean(w)),
            'raw_sd': float(np.std(w)),
            'resp_rms': float(np.sqrt(np.mean(wr ** 2))),
            'transient_rms': tw['transient_rms'], 'transient_sd': tw['transient_sd'],
            'raw_line': lockin(w, ts, line_hz), 'resp_line': lockin(wr, ts, line_hz),
            'resp_spectrum': (f[k], a[k]),
            't_dec': t[i0::dec], 'resp_dec': resp[i0::dec], 'quiet_dec': qd[i0::dec],
            'same_saturation': r['saturated_samples'] == q['saturated_samples'],
            'transient_peak_hz': tw['transient_peak_hz'],
            'saturated_samples': r['saturated_samples'], 'window': (i0 * ts, len(det) * ts)}

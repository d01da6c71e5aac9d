"""Metrics of a run, computed from its series alone (so a recording gives the same numbers).

Definitions (all written to ``metrics.json`` with these names):
- ``amplitude_error_rel``: (|V| - A_set) / A_set; ``phase_error_deg``: arg(V) - phase_set,
  wrapped to (-180, 180].  ``*_rms`` / ``*_peak`` over the window t >= settle_s (for a run
  shorter than settle_s: its second half; ``settle_s`` in the output says which).
- ``settling_time_s``: the first time after which |amplitude error| stays below
  ``AMP_TOL`` (1e-3) and |phase error| below ``PHASE_TOL_DEG`` (0.1 deg) to the end of the run.
- ``detuning_rms_hz`` (about zero, not about the mean) / ``detuning_peak_hz`` /
  ``detuning_mean_hz`` over t >= settle_s.
- ``line_amplitude_hz``: amplitude of the detuning at the microphonics line frequency,
  by projection on sin/cos over a whole number of periods of the window (lock-in).
- ``spectrum``: Welch amplitude spectral density of the detuning [Hz/sqrt(Hz)],
  scipy.signal.welch, Hann window, nperseg = min(2^14, window length).
- ``suppression_factor``: detuning_rms of the open-loop run (same seed) / detuning_rms.
"""
from __future__ import annotations

import math
from typing import Dict, Optional

import numpy as np
from scipy import signal

from .series import Series

AMP_TOL = 1e-3
PHASE_TOL_DEG = 0.1


def field_errors(ser: Series, setpoint_v: float, setpoint_phase_deg: float):
    v = ser.probe
    amp = (np.abs(v) - setpoint_v) / setpoint_v
    ph = np.degrees(np.angle(v * np.exp(-1j * math.radians(setpoint_phase_deg))))
    return amp, ph


def settling_time(t: np.ndarray, amp_err: np.ndarray, ph_err: np.ndarray,
                  amp_tol: float = AMP_TOL, phase_tol_deg: float = PHASE_TOL_DEG) -> float:
    """First time after which both errors stay within tolerance; NaN if never."""
    bad = (np.abs(amp_err) > amp_tol) | (np.abs(ph_err) > phase_tol_deg)
    idx = np.flatnonzero(bad)
    if len(idx) == 0:
        return float(t[0]) if len(t) else math.nan
    last = idx[-1]
    return float(t[last + 1]) if last + 1 < len(t) else math.nan


def line_amplitude(x: np.ndarray, ts_s: float, f_hz: float) -> float:
    """Amplitude of the f_hz component of x by projection over whole periods."""
    if f_hz <= 0 or len(x) < 2:
        return math.nan
    per = 1.0 / (f_hz * ts_s)
    n = int(math.floor(len(x) / per) * per)
    if n < per:
        return math.nan
    n = int(round(n))
    t = np.arange(n) * ts_s
    xs = x[-n:]
    c = 2.0 / n * np.sum(xs * np.cos(2 * math.pi * f_hz * t))
    s = 2.0 / n * np.sum(xs * np.sin(2 * math.pi * f_hz * t))
    return float(math.hypot(c, s))


def spectrum(x: np.ndarray, ts_s: float, nperseg_max: int = 2 ** 14):
    """Welch amplitude spectral density [unit/sqrt(Hz)]: (f_hz, asd)."""
    nper = min(nperseg_max, len(x))
    f, pxx = signal.welch(x, fs=1.0 / ts_s, window='hann', nperseg=nper, detrend=False)
    return f, np.sqrt(pxx)


def compute(ser: Series, setpoint_v: float, setpoint_phase_deg: float, settle_s: float,
            line_hz: float = 0.0, open_loop: Optional[Series] = None) -> Dict[str, float]:
    """All scalar metrics of a run (see the module docstring)."""
    t = ser.t_s
    out: Dict[str, float] = {'n_samples': int(len(ser)), 'duration_s': float(len(ser) * ser.ts_s)}
    if len(ser) == 0:
        return out
    amp, ph = field_errors(ser, setpoint_v, setpoint_phase_deg)
    if t[-1] <= settle_s:   # a run shorter than the settling window: use its second half
        settle_s = float(t[len(t) // 2])
    w = t >= settle_s
    out['settle_s'] = float(settle_s)
    out['amplitude_error_rel_rms'] = float(np.sqrt(np.mean(amp[w] ** 2)))
    out['amplitude_error_rel_peak'] = float(np.max(np.abs(amp[w])))
    out['phase_error_deg_rms'] = float(np.sqrt(np.mean(ph[w] ** 2)))
    out['phase_error_deg_peak'] = float(np.max(np.abs(ph[w])))
    out['settling_time_s'] = settling_time(t, amp, ph)
    det = ser.detuning_hz[w]
    out['detuning_rms_hz'] = float(np.sqrt(np.mean(det ** 2)))
    out['detuning_peak_hz'] = float(np.max(np.abs(det)))
    out['detuning_mean_hz'] = float(np.mean(det))
    out['detuning_std_hz'] = float(np.std(det))
    out['piezo_v_rms'] = float(np.sqrt(np.mean(ser.piezo_v[w] ** 2)))
    out['piezo_v_peak'] = float(np.max(np.abs(ser.piezo_v[w])))
    out['drive_peak'] = float(np.max(np.abs(ser.drive)))
    if line_hz > 0:
        out['line_hz'] = float(line_hz)
        out['line_amplitude_hz'] = line_amplitude(det, ser.ts_s, line_hz)
    if open_loop is not None and len(open_loop) and open_loop.t_s[-1] >= settle_s:
        wo = open_loop.t_s >= settle_s
        ol = float(np.sqrt(np.mean(open_loop.detuning_hz[wo] ** 2)))
        out['open_loop_detuning_rms_hz'] = ol
        out['suppression_factor'] = ol / out['detuning_rms_hz'] if out['detuning_rms_hz'] else math.inf
        if line_hz > 0:
            out['open_loop_line_amplitude_hz'] = line_amplitude(open_loop.detuning_hz[wo],
                                                                open_loop.ts_s, line_hz)
    return out

"""The reference of the LLRF's front end, for the tests only (no engine runs it).

The same chain as :mod:`virtual_cavity.model.measurement` (receivers, couplers, ADC, estimator,
low pass), written independently: complex numpy arithmetic, and the exact step of the cavity
equation solved for (w_half, w_det) with :func:`scipy.optimize.root` (MINPACK's hybrid method)
instead of the kernel's complex Newton iteration.  The compiled chain must agree with it to
1e-12 relative (test_stepcore.py, test_measurement.py).
"""
from __future__ import annotations

import cmath
import math

import numpy as np
from scipy.optimize import root

from virtual_cavity.model.cavity import CavityConstants
from virtual_cavity.model.noise import NormalStream
from virtual_cavity.model.params import ElectricalParams, MeasurementParams


def exact_step_rate(p0: complex, p1: complex, f: complex, ts_s: float) -> complex:
    """The a = -w_half + i w_det [rad/s] with p1 = exp(a Ts) p0 + (exp(a Ts) - 1) / a f.

    Parameters
    ----------
    p0, p1 : complex
        The field at the start and the end of the step [V].
    f : complex
        The forcing over the step [V/s] (2 w_ext x forward).
    ts_s : float
        The step [s].

    Returns
    -------
    complex
        a [rad/s].
    """
    a0 = ((p1 - p0) / ts_s - f) / ((p0 + p1) / 2)
    scale = abs(p1) + abs(p0)

    def residual(x):
        a = complex(x[0], x[1])
        e = cmath.exp(a * ts_s)
        r = (p0 + f / a) * e - (p1 + f / a)
        return [r.real / scale, r.imag / scale]

    sol = root(residual, [a0.real, a0.imag], method='hybr', options={'xtol': 1e-15})
    return complex(sol.x[0], sol.x[1])


class ReferenceMeasurement:
    """The front end, step by step (``measure(probe, forward, reflected, detuning_hz)``).

    Parameters
    ----------
    p : MeasurementParams
        The front end.
    e : ElectricalParams
        The cavity.
    c : CavityConstants
        Its derived constants.
    ts_s : float
        Sample period [s].
    seed : int
        The run's seed (the noise stream ``(seed, 1)``).
    """

    def __init__(self, p: MeasurementParams, e: ElectricalParams, c: CavityConstants,
                 ts_s: float, seed: int):
        self.p, self.ts_s = p, ts_s
        w_ext = math.pi * e.f_rf_hz / c.q_ext
        self.f_gain = 2.0 * w_ext
        v0 = p.reference_field_v
        fwd = v0 * c.w_half_rad_s / (2.0 * w_ext)
        self.levels = np.array([v0, fwd, abs(v0 - fwd)])
        self.sigma = np.array([p.probe_noise_rel_rms, p.forward_noise_rel_rms,
                               p.reflected_noise_rel_rms]) * self.levels / math.sqrt(2.0)
        self.fs = p.adc_headroom * self.levels
        self.q = 2.0 * self.fs / 2.0 ** p.adc_bits if p.adc_bits > 0 else np.zeros(3)
        self.cal = np.array([cmath.rect(m, math.radians(d)) for m, d in (
            (p.cal_a_mag, p.cal_a_deg), (p.cal_b_mag, p.cal_b_deg),
            (p.cal_c_mag, p.cal_c_deg), (p.cal_d_mag, p.cal_d_deg))])
        fc = p.detuning_filter_hz
        self.alpha = -math.expm1(-2.0 * math.pi * fc * ts_s) if fc > 0 else 1.0
        self.w_half0 = c.w_half_rad_s
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        """Back to t = 0."""
        self.prev = None
        self.raw = complex(-self.w_half0, 0.0)       # the last a
        self.filt = complex(-self.w_half0, 0.0)
        self.stream = NormalStream((int(self.seed), 1), 6)

    def _adc(self, z: complex, i: int) -> complex:
        q, fs = self.q[i], self.fs[i]
        if q == 0:
            return z
        parts = np.clip([z.real, z.imag], -fs, fs)
        r = q * np.floor(parts / q + 0.5)
        return complex(r[0], r[1])

    def measure(self, probe: complex, forward: complex, reflected: complex, detuning_hz: float):
        """One step's measurement: ``(probe_m, forward_m, reflected_m, detuning_estimate_hz,
        half_bandwidth_estimate_hz)`` [V, Hz]."""
        if self.p.ideal:
            return probe, forward, reflected, detuning_hz, 0.0
        block, row = self.stream.normal_row()
        nz = block[row]
        noise = (nz[0::2] + 1j * nz[1::2]) * self.sigma
        a, b, c, d = self.cal
        pm = self._adc(probe + noise[0], 0)
        fm = self._adc(a * forward + b * reflected + noise[1], 1)
        rm = self._adc(c * forward + d * reflected + noise[2], 2)
        lo = self.p.min_field_v
        if self.prev is not None and abs(pm) >= lo and abs(self.prev) >= lo:
            self.raw = exact_step_rate(self.prev, pm, self.f_gain * fm, self.ts_s)
        self.filt = self.filt + self.alpha * (self.raw - self.filt)
        self.prev = pm
        return (pm, fm, rm, self.filt.imag / (2.0 * math.pi), -self.filt.real / (2.0 * math.pi))

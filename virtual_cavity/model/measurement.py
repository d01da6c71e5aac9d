"""The LLRF's front end: what the controllers measure of the cavity (docs/model.md,
"Measurement chain").

A real LLRF system never sees the cavity voltage or its detuning: it samples the probe, forward
and reflected signals through receivers (noise, ADC) and directional couplers (calibration
errors), and computes the detuning from probe and forward with the cavity equation.  This
module is that chain, as a compiled kernel (:func:`measure_into`) that every engine calls once
per sample, after the plant's truth (:func:`virtual_cavity.model.stepcore.sample_into`):

1. receivers: probe_m = V + n_p; the couplers mix the waves and the receivers add their noise,
   forward_m = a F + b R + n_f, reflected_m = c F + d R + n_r (a, b, c, d complex: the
   calibration errors); n_* complex white Gaussian noise, per quadrature
   ``rel_rms / sqrt(2)`` times the channel's level at the operating point (the field
   ``reference_field_v`` on resonance: probe V0, forward V0 w_half / (2 w_ext), reflected the
   difference), from a seeded stream of its own;
2. the optional ADC: every quadrature rounded to ``2 headroom level / 2**bits`` and clipped to
   +- ``headroom level``;
3. the estimator: the cavity equation dV/dt = a V + 2 w_ext F (a = -w_half + i 2 pi
   detuning; B0 u = 2 w_ext F, docs/model.md) solved exactly for the step from the
   previous measured probe to this one with the measured forward of the step (the plant's
   zero-order hold: ``(a P0 + f) exp(a Ts) = a P1 + f``, f = 2 w_ext F_m, solved by Newton's
   method from the midpoint estimate), so that a noise-free, error-free chain recovers the
   detuning of the step before, to rounding; below ``min_field_v`` (either probe sample) the
   estimate holds its last value (0 and the nominal half bandwidth before);
4. the first-order low pass ``y += alpha (x - y)``, alpha = 1 - exp(-2 pi f_c Ts), of the
   detuning and half-bandwidth estimates (f_c = ``detuning_filter_hz``; 0: none).  The tuner
   then sees the detuning of one sample before, low-passed: a delay of Ts / alpha at low
   frequency (one sample and the low pass's (1 - alpha) / alpha; 21.5 us with the defaults),
   which the tuner-loop analysis includes (:func:`estimator_response`).

``ideal`` (``measurement.ideal: true``): the outputs are the plant's truth (the true detuning
at t_k, no noise stream drawn), bit for bit today's controllers' inputs.

The beam current is not known to the estimator: with a beam, its loading shows in the
estimates (as on a machine without a beam-current input).
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from virtual_cavity.jit import kernel
from virtual_cavity.model.cavity import CavityConstants
from virtual_cavity.model.noise import NormalStream
from virtual_cavity.model.params import ElectricalParams, MeasurementParams

__all__ = ['Measurement', 'measure_into', 'estimator_response', 'calibration_bias_hz',
           'filter_alpha', 'OUT_SIZE']

# ---- constants (mm) -----------------------------------------------------------------------
IDEAL = 0         # 1: the truth
TS = 1            # sample period [s]
F_GAIN = 2        # 2 w_ext: the cavity equation's forward term [1/s]
SIG_P = 3         # noise per quadrature [V]: probe, forward, reflected
SIG_F = 4
SIG_R = 5
Q_P = 6           # ADC step [V] (0: no ADC)
Q_F = 7
Q_R = 8
FS_P = 9          # ADC full scale [V]
FS_F = 10
FS_R = 11
A_RE = 12         # couplers: forward_m = a F + b R, reflected_m = c F + d R
A_IM = 13
B_RE = 14
B_IM = 15
C_RE = 16
C_IM = 17
D_RE = 18
D_IM = 19
ALPHA = 20        # low pass 1 - exp(-2 pi f_c Ts) (1: none)
MIN_FIELD = 21    # the estimates hold below this measured field [V]
W_HALF0 = 22      # the half-bandwidth estimate before the first one [rad/s]
MM_SIZE = 23

# ---- state (ms) ---------------------------------------------------------------------------
MEAS_K = 0        # the step measured last (-1: none)
PREV_RE = 1       # the measured probe of that step [V]
PREV_IM = 2
RAW_DW = 3        # the last unfiltered estimates: detuning [rad/s], half bandwidth [rad/s]
RAW_WH = 4
FILT_DW = 5       # the low-passed estimates [rad/s]
FILT_WH = 6
CACHE = 7         # the outputs of step MEAS_K (OUT_SIZE values)

#: outputs: probe, forward, reflected as measured (re, im) [V], the detuning estimate [Hz] and
#: the half-bandwidth estimate [Hz] (0 with ``ideal``)
OUT_SIZE = 8
MS_SIZE = CACHE + OUT_SIZE
#: noise columns per step: probe, forward, reflected (re, im)
NOISE_COLUMNS = 6
#: Newton iterations at most (each doubles the digits: the midpoint start is good to 1e-4)
NEWTON_MAX = 4


@kernel
def _adc(x, q, fs):
    """One quadrature through the ADC: rounded to the step q, clipped to +-fs (q = 0: none)."""
    if q == 0.0:
        return x
    if x > fs:
        x = fs
    elif x < -fs:
        x = -fs
    return q * math.floor(x / q + 0.5)


@kernel
def _solve(p0, p1, f, ts):
    """The a = -w_half + i w_det [rad/s] of the exact step p1 = exp(a ts) p0 + (exp(a ts) - 1)
    f / a (complex p0, p1 [V], f [V/s]): Newton's method on (a p0 + f) exp(a ts) - (a p1 + f)
    from the midpoint estimate."""
    a = ((p1 - p0) / ts - f) / (0.5 * (p0 + p1))
    for _ in range(NEWTON_MAX):
        e = cmath.exp(a * ts)
        g = (a * p0 + f) * e - (a * p1 + f)
        dg = p0 * e + ts * (a * p0 + f) * e - p1
        if dg == 0:
            break
        da = g / dg
        a -= da
        if abs(da) <= 1e-14 * (abs(a) + 1.0):
            break
    return a


@kernel
def _estimate(mm, ms, p_re, p_im, f_re, f_im):
    """Update the detuning and half-bandwidth estimates with this step's measured probe and
    forward (the previous probe in ``ms``); the filtered values stay in ``ms``."""
    if ms[MEAS_K] >= 0:
        lo = mm[MIN_FIELD]
        if math.hypot(p_re, p_im) >= lo and math.hypot(ms[PREV_RE], ms[PREV_IM]) >= lo:
            a = _solve(complex(ms[PREV_RE], ms[PREV_IM]), complex(p_re, p_im),
                       mm[F_GAIN] * complex(f_re, f_im), mm[TS])
            ms[RAW_DW] = a.imag
            ms[RAW_WH] = -a.real
    al = mm[ALPHA]
    ms[FILT_DW] += al * (ms[RAW_DW] - ms[FILT_DW])
    ms[FILT_WH] += al * (ms[RAW_WH] - ms[FILT_WH])
    ms[PREV_RE] = p_re
    ms[PREV_IM] = p_im


@kernel
def measure_into(mm, ms, k, s, noise, row, out):
    """The measurement of step ``k`` into ``out`` (OUT_SIZE floats), from the plant's sample
    ``s`` (:func:`virtual_cavity.model.stepcore.sample_into`) and the noise ``noise[row]``.

    Once per step: asked again for the same k, it gives the same outputs without drawing or
    estimating again (the cavity node reads the probe first, the rest after)."""
    if ms[MEAS_K] == k:
        for i in range(OUT_SIZE):
            out[i] = ms[CACHE + i]
        return
    if mm[IDEAL] != 0.0:
        for i in range(6):
            out[i] = s[i]
        out[6] = s[6]
        out[7] = 0.0
    else:
        f_re, f_im, r_re, r_im = s[2], s[3], s[4], s[5]
        out[0] = _adc(s[0] + mm[SIG_P] * noise[row, 0], mm[Q_P], mm[FS_P])
        out[1] = _adc(s[1] + mm[SIG_P] * noise[row, 1], mm[Q_P], mm[FS_P])
        fm_re = (mm[A_RE] * f_re - mm[A_IM] * f_im) + (mm[B_RE] * r_re - mm[B_IM] * r_im)
        fm_im = (mm[A_RE] * f_im + mm[A_IM] * f_re) + (mm[B_RE] * r_im + mm[B_IM] * r_re)
        rm_re = (mm[C_RE] * f_re - mm[C_IM] * f_im) + (mm[D_RE] * r_re - mm[D_IM] * r_im)
        rm_im = (mm[C_RE] * f_im + mm[C_IM] * f_re) + (mm[D_RE] * r_im + mm[D_IM] * r_re)
        out[2] = _adc(fm_re + mm[SIG_F] * noise[row, 2], mm[Q_F], mm[FS_F])
        out[3] = _adc(fm_im + mm[SIG_F] * noise[row, 3], mm[Q_F], mm[FS_F])
        out[4] = _adc(rm_re + mm[SIG_R] * noise[row, 4], mm[Q_R], mm[FS_R])
        out[5] = _adc(rm_im + mm[SIG_R] * noise[row, 5], mm[Q_R], mm[FS_R])
        _estimate(mm, ms, out[0], out[1], out[2], out[3])
        out[6] = ms[FILT_DW] / (2.0 * math.pi)
        out[7] = ms[FILT_WH] / (2.0 * math.pi)
    for i in range(OUT_SIZE):
        ms[CACHE + i] = out[i]
    ms[MEAS_K] = k


def _polar(mag: float, deg: float) -> complex:
    return complex(mag * math.cos(math.radians(deg)), mag * math.sin(math.radians(deg)))


def _w_ext_rad_s(e: ElectricalParams, c: CavityConstants) -> float:
    """The external coupling rate w_RF / (2 Q_ext) [rad/s] (the forward wave's gain is twice it)."""
    return 2.0 * math.pi * e.f_rf_hz / (2.0 * c.q_ext)


def levels_v(p: MeasurementParams, c: CavityConstants, w_ext_rad_s: float) -> tuple:
    """The probe, forward and reflected levels at the operating point [V]: the field
    ``reference_field_v`` on resonance, its forward wave V0 w_half / (2 w_ext) and the
    reflected V0 - forward (sign dropped)."""
    v0 = p.reference_field_v
    fwd = v0 * c.w_half_rad_s / (2.0 * w_ext_rad_s)
    return v0, fwd, abs(v0 - fwd)


def build_constants(p: MeasurementParams, e: ElectricalParams, c: CavityConstants,
                    ts_s: float) -> np.ndarray:
    """The kernel's constants ``mm`` of a front end (layout above).

    Parameters
    ----------
    p : MeasurementParams
        The front end.
    e : ElectricalParams
        The cavity (f_RF [Hz]).
    c : CavityConstants
        Its derived constants (Q_ext, w_half).
    ts_s : float
        Sample period [s].

    Returns
    -------
    ndarray of float
        ``mm``.
    """
    w_ext = _w_ext_rad_s(e, c)
    mm = np.zeros(MM_SIZE)
    mm[IDEAL] = 1.0 if p.ideal else 0.0
    mm[TS] = ts_s
    mm[F_GAIN] = 2.0 * w_ext
    levels = levels_v(p, c, w_ext)
    rel = (p.probe_noise_rel_rms, p.forward_noise_rel_rms, p.reflected_noise_rel_rms)
    for i, (lvl, r) in enumerate(zip(levels, rel)):
        mm[SIG_P + i] = r * lvl / math.sqrt(2.0)
        fs = p.adc_headroom * lvl
        mm[FS_P + i] = fs
        mm[Q_P + i] = 2.0 * fs / 2.0 ** p.adc_bits if p.adc_bits > 0 else 0.0
    for j, (mag, deg) in enumerate(((p.cal_a_mag, p.cal_a_deg), (p.cal_b_mag, p.cal_b_deg),
                                    (p.cal_c_mag, p.cal_c_deg), (p.cal_d_mag, p.cal_d_deg))):
        z = _polar(mag, deg)
        mm[A_RE + 2 * j] = z.real
        mm[A_IM + 2 * j] = z.imag
    mm[ALPHA] = filter_alpha(p, ts_s)
    mm[MIN_FIELD] = p.min_field_v
    mm[W_HALF0] = c.w_half_rad_s
    return mm


def estimator_response(p: MeasurementParams, ts_s: float, f_hz) -> np.ndarray:
    """The frequency response of the detuning estimate to the true detuning (the one-sample
    delay of the estimator and its low pass; 1 with ``ideal``), at the sample rate 1 / ts_s.

    Parameters
    ----------
    p : MeasurementParams
        The front end.
    ts_s : float
        Sample period [s].
    f_hz : array_like
        Frequencies [Hz].

    Returns
    -------
    ndarray of complex
        estimate / truth.
    """
    f = np.asarray(f_hz, dtype=float)
    if p.ideal:
        return np.ones_like(f, dtype=complex)
    z1 = np.exp(-2j * np.pi * f * ts_s)           # z^-1
    al = filter_alpha(p, ts_s)
    return z1 * al / (1.0 - (1.0 - al) * z1)


def filter_alpha(p: MeasurementParams, ts_s: float) -> float:
    """The estimate's low pass ``alpha = 1 - exp(-2 pi f_c Ts)`` (1: no filter, f_c = 0)."""
    fc = p.detuning_filter_hz
    return 1.0 - math.exp(-2.0 * math.pi * fc * ts_s) if fc > 0 else 1.0


def calibration_bias_hz(p: MeasurementParams, e: ElectricalParams, c: CavityConstants) -> float:
    """The constant error [Hz] of the detuning estimate that the forward calibration errors
    give on resonance at the operating point of :func:`levels_v` (no beam): the estimator
    takes ``a F + b R`` for the forward ``F``, so its rate is off by ``-2 w_ext ((a - 1) F +
    b R) / V`` and the detuning by the imaginary part of that over 2 pi; about ``-f_half
    (Im a + Im b)`` (-1.7 Hz with the defaults; 0 for an ideal front end).  A tuner that
    drives the estimate to zero leaves the true detuning at minus this.

    Parameters
    ----------
    p : MeasurementParams
        The front end.
    e : ElectricalParams
        The cavity (f_RF [Hz]).
    c : CavityConstants
        Its derived constants (Q_ext, w_half).

    Returns
    -------
    float
        Estimate - truth [Hz].
    """
    if p.ideal:
        return 0.0
    w_ext = _w_ext_rad_s(e, c)
    v0, fwd, _ = levels_v(p, c, w_ext)
    a, b = _polar(p.cal_a_mag, p.cal_a_deg), _polar(p.cal_b_mag, p.cal_b_deg)
    rate = -2.0 * w_ext * ((a - 1.0) * fwd + b * (v0 - fwd)) / v0
    return rate.imag / (2.0 * math.pi)


class Measurement:
    """The front end of one run: constants, state and the receivers' noise stream.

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
        The run's seed: the noise is the stream ``(seed, 1)``, independent of the
        microphonics' ``seed`` stream.
    """

    def __init__(self, p: MeasurementParams, e: ElectricalParams, c: CavityConstants,
                 ts_s: float, seed: int):
        self.p = p
        self.mm = build_constants(p, e, c, ts_s)
        self.seed = seed
        self._none = np.zeros((1, NOISE_COLUMNS))
        self.reset()

    @property
    def ideal(self) -> bool:
        """The controllers get the truth."""
        return bool(self.p.ideal)

    def reset(self) -> None:
        """Back to t = 0: no sample measured, estimates 0 and the nominal half bandwidth."""
        self.ms = np.zeros(MS_SIZE)
        self.ms[MEAS_K] = -1.0
        self.ms[RAW_WH] = self.ms[FILT_WH] = self.mm[W_HALF0]
        self.stream = NormalStream((int(self.seed), 1), NOISE_COLUMNS)

    def normals(self, n: int) -> np.ndarray:
        """The noise of the next ``n`` steps (a (1, 6) zero block with ``ideal``)."""
        return self._none if self.ideal else self.stream.normals(n)

    def normal_row(self):
        """``(block, row)`` of the next step's noise (:meth:`NormalStream.normal_row`)."""
        return (self._none, 0) if self.ideal else self.stream.normal_row()

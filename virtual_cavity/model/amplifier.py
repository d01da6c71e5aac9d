"""RF amplifier between the LLRF controller and the cavity: latency, bandwidth, saturation.

latency_samples whole samples of pure delay (a FIFO), then an optional first-order low pass of
bandwidth_hz and an optional soft saturation that keeps the phase: the Rapp curve
|y| = |x| / (1 + (|x|/sat)^(2p))^(1/(2p)) (p = rapp_smoothness > 0; the AM/AM model of solid-state
amplifiers) or |y| = sat tanh(|x| / sat) (p = 0).  ``sat`` is the drive whose forward wave
carries saturation_power_w (virtual_cavity.model.cavity.saturation_drive), the output power's
asymptote.

The low pass's state follows the zero-order-hold recursion ``y_k+1 = a y_k + (1 - a) x_k``,
``a = exp(-2 pi B Ts)`` (exact at the end of the step for a held input), and that end-of-step
value drives the cavity over the whole step: not an exact zero-order hold of the continuous
filter, whose output rises over the step.  It leads the continuous low pass by
``1 / (2 pi B) - a Ts / (1 - a)``, half a sample at kHz bandwidths; at the default 1 MHz
(a = 5e-28) only the filter's 0.16 us delay is dropped (docs/model.md "RF amplifier").

This is the one amplifier: the compiled kernels :func:`saturate` and :func:`amplifier_push`
are what the plant's step (stepcore) and the LLRF quench detector's replica of the amplifier
(llrf_controller/kernels.py) call, each on its own state array; :class:`Amplifier` runs the
same kernel from Python (the reference plant).
"""
from __future__ import annotations

import math

import numpy as np

from virtual_cavity.jit import kernel
from virtual_cavity.model.params import AmplifierParams

__all__ = ['Amplifier', 'amplifier_push', 'lowpass_alpha', 'saturate']


def lowpass_alpha(bandwidth_hz: float, ts_s: float) -> float:
    """The low pass's pole ``exp(-2 pi B Ts)``.

    Parameters
    ----------
    bandwidth_hz : float
        The amplifier's bandwidth B [Hz]; 0: no bandwidth limit.
    ts_s : float
        Sample time [s].

    Returns
    -------
    float
        The pole (the low pass's ``alpha``), 0 for no bandwidth limit.
    """
    return math.exp(-2 * math.pi * bandwidth_hz * ts_s) if bandwidth_hz > 0 else 0.0


@kernel
def saturate(d_re, d_im, sat, p):
    """The amplifier's AM/AM curve at the drive (d_re, d_im), phase kept: Rapp
    ``|y| = |x| / (1 + (|x|/sat)^(2p))^(1/(2p))`` for p > 0, ``sat tanh(|x|/sat)`` for p = 0.

    Parameters
    ----------
    d_re, d_im : float
        The drive [drive units].
    sat : float
        The saturation (the asymptote of the output's magnitude) [drive units]; 0: linear.
    p : float
        The Rapp smoothness [1]; 0: tanh.

    Returns
    -------
    (float, float)
        The output drive (re, im) [drive units], the phase of the input's.
    """
    if sat > 0.0 and (d_re != 0.0 or d_im != 0.0):
        mag = math.hypot(d_re, d_im)
        if p > 0.0:
            g = 1.0 / (1.0 + (mag / sat) ** (2.0 * p)) ** (1.0 / (2.0 * p))
        else:
            g = sat * math.tanh(mag / sat) / mag
        d_re *= g
        d_im *= g
    return d_re, d_im


@kernel
def amplifier_push(s, i_fifo, lat, head, i_y, alpha, sat, rapp, d_re, d_im):
    """Take the controller's drive of this step; return the drive that reaches the cavity.

    Parameters
    ----------
    s : ndarray of float
        The state: the latency FIFO of ``lat`` (re, im) pairs from ``s[i_fifo]``, the low
        pass's output (re, im) at ``s[i_y]`` (updated in place).
    i_fifo, lat, head : int
        The FIFO's offset in ``s``, its length [samples] (0: no latency) and its oldest entry.
    i_y : int
        The low pass's offset in ``s``.
    alpha : float
        The low pass's pole (:func:`lowpass_alpha`; 0: no low pass).
    sat, rapp : float
        The saturation [drive units] (0: none) and the Rapp smoothness (0: tanh), as
        :func:`saturate`.
    d_re, d_im : float
        The controller's drive of this step [drive units].

    Returns
    -------
    (float, float, int)
        The drive (re, im) that reaches the cavity over this step [drive units] and the FIFO's
        next head.
    """
    if lat > 0:
        i = i_fifo + 2 * head
        o_re = s[i]
        o_im = s[i + 1]
        s[i] = d_re
        s[i + 1] = d_im
        head = 0 if head + 1 == lat else head + 1
        d_re = o_re
        d_im = o_im
    if alpha != 0.0:
        s[i_y] = alpha * s[i_y] + (1.0 - alpha) * d_re
        s[i_y + 1] = alpha * s[i_y + 1] + (1.0 - alpha) * d_im
        d_re = s[i_y]
        d_im = s[i_y + 1]
    u_re, u_im = saturate(d_re, d_im, sat, rapp)
    return u_re, u_im, head


class Amplifier:
    """The RF amplifier: latency, first-order bandwidth and soft saturation (phase kept), one
    complex sample at a time (:func:`amplifier_push` on a state array of its own).

    Parameters
    ----------
    p : AmplifierParams
        Latency [samples], bandwidth [Hz], Rapp smoothness, saturation [drive units].
    ts_s : float
        Sample time [s].
    saturation_drive : float, optional
        The saturation [drive units] (default ``p.saturation``; from a power:
        :func:`virtual_cavity.model.cavity.saturation_drive`).
    """

    def __init__(self, p: AmplifierParams, ts_s: float, saturation_drive: float | None = None):
        self.p = p
        #: the saturation in drive units (default: ``p.saturation``)
        self.sat = p.saturation if saturation_drive is None else saturation_drive
        self._alpha = lowpass_alpha(p.bandwidth_hz, ts_s)
        self.reset()

    def reset(self) -> None:
        """Zero drive in the latency line and the low pass."""
        #: the state: the low pass's output (re, im), then the FIFO's (re, im) pairs
        self._s = np.zeros(2 + 2 * self.p.latency_samples)
        self._head = 0

    def push(self, drive: complex) -> complex:
        """Take the controller's drive for this step; return what reaches the cavity.

        Parameters
        ----------
        drive : complex
            The controller's drive [drive units].

        Returns
        -------
        complex
            The drive that reaches the cavity over this step [drive units].
        """
        u_re, u_im, self._head = amplifier_push(
            self._s, 2, self.p.latency_samples, self._head, 0, self._alpha, float(self.sat),
            float(self.p.rapp_smoothness), float(drive.real), float(drive.imag))
        return complex(u_re, u_im)

"""RF amplifier between the LLRF controller and the cavity: latency, bandwidth, saturation.

latency_samples whole samples of pure delay (a FIFO), then an optional first-order low pass of
bandwidth_hz (exact ZOH, the updated output is what drives the cavity over the step) and an
optional soft saturation that keeps the phase: the Rapp curve
|y| = |x| / (1 + (|x|/sat)^(2p))^(1/(2p)) (p = rapp_smoothness > 0; the AM/AM model of solid-state
amplifiers) or |y| = sat tanh(|x| / sat) (p = 0).  ``sat`` is the drive whose forward wave
carries saturation_power_w (virtual_cavity.model.cavity.saturation_drive), the output power's
asymptote.  The dense reference of the compiled amplifier (stepcore._amplifier).
"""
from __future__ import annotations

import math
from collections import deque

from virtual_cavity.model.params import AmplifierParams


class Amplifier:
    """The RF amplifier: latency, first-order bandwidth and soft saturation (phase kept).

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
        self._alpha = math.exp(-2 * math.pi * p.bandwidth_hz * ts_s) if p.bandwidth_hz > 0 else 0.0
        self.reset()

    def reset(self) -> None:
        """Zero drive in the latency line and the low pass."""
        n = self.p.latency_samples
        self._fifo = deque([0j] * n, maxlen=n) if n > 0 else None
        self._y = 0j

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
        if self._fifo is not None:
            out = self._fifo[0]
            self._fifo.append(drive)
            drive = out
        if self._alpha:
            self._y = self._alpha * self._y + (1.0 - self._alpha) * drive
            drive = self._y
        return saturate(drive, self.sat, self.p.rapp_smoothness)


def saturate(x: complex, sat: float, p: float) -> complex:
    """The AM/AM curve (phase kept): Rapp of smoothness p > 0, tanh for p = 0, linear if sat 0.

    Parameters
    ----------
    x : complex
        Input drive [drive units].
    sat : float
        Saturation (the asymptote of abs(output)) [drive units]; 0: none.
    p : float
        Rapp smoothness [1]; 0: tanh.

    Returns
    -------
    complex
        The output drive [drive units], same phase as ``x``.
    """
    if sat > 0 and x != 0:
        mag = abs(x)
        if p > 0:
            return x / (1.0 + (mag / sat) ** (2.0 * p)) ** (1.0 / (2.0 * p))
        return x / mag * sat * math.tanh(mag / sat)
    return x

"""RF amplifier between the LLRF controller and the cavity: latency, bandwidth, saturation.

latency_samples whole samples of pure delay (a FIFO), then an optional first-order low pass of
bandwidth_hz (exact ZOH, the updated output is what drives the cavity over the step) and an
optional soft saturation |y| -> sat * tanh(|y| / sat) that keeps the phase.
"""
from __future__ import annotations

import math
from collections import deque

from virtual_cavity.model.params import AmplifierParams


class Amplifier:
    def __init__(self, p: AmplifierParams, ts_s: float):
        self.p = p
        self._alpha = math.exp(-2 * math.pi * p.bandwidth_hz * ts_s) if p.bandwidth_hz > 0 else 0.0
        self.reset()

    def reset(self) -> None:
        n = self.p.latency_samples
        self._fifo = deque([0j] * n, maxlen=n) if n > 0 else None
        self._y = 0j

    def push(self, drive: complex) -> complex:
        """Take the controller's drive for this step; return what reaches the cavity."""
        if self._fifo is not None:
            out = self._fifo[0]
            self._fifo.append(drive)
            drive = out
        if self._alpha:
            self._y = self._alpha * self._y + (1.0 - self._alpha) * drive
            drive = self._y
        sat = self.p.saturation
        if sat > 0 and drive != 0:
            mag = abs(drive)
            drive = drive / mag * sat * math.tanh(mag / sat)
        return drive

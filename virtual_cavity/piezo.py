"""Piezo actuator: optional first-order lag, voltage limits and transport delay.

The tuner's command is clipped to [v_min, v_max] (clips are counted), optionally low-passed
(exact ZOH first-order lag with time constant lag_s) and delayed by delay_s.  A delay of
(d + f) samples is returned as the pair (v_early, v_late) acting over the first f Ts and the
remaining (1 - f) Ts of the current step (see :class:`virtual_cavity.mechanics.Mechanics`).
"""
from __future__ import annotations

import math
from collections import deque

from .mechanics import DelaySplit
from .params import PiezoParams


class PiezoActuator:
    def __init__(self, p: PiezoParams, ts_s: float):
        self.p = p
        self.split = DelaySplit.of(p.delay_s, ts_s)
        self._alpha = math.exp(-ts_s / p.lag_s) if p.lag_s > 0 else 0.0
        self.reset()

    def reset(self) -> None:
        n = self.split.whole + 2
        self._fifo = deque([0.0] * n, maxlen=n)
        self._lag = 0.0
        self.clip_count = 0
        #: steps whose command was at or beyond a limit (the saturation check reads it)
        self.at_limit_count = 0
        self.command_v = 0.0

    def push(self, command_v: float) -> tuple:
        """Take the command for this step; return (v_early, v_late) acting over this step."""
        v = command_v
        if v >= self.p.v_max:
            self.at_limit_count += 1
            if v > self.p.v_max:
                v = self.p.v_max
                self.clip_count += 1
        elif v <= self.p.v_min:
            self.at_limit_count += 1
            if v < self.p.v_min:
                v = self.p.v_min
                self.clip_count += 1
        self.command_v = v
        if self._alpha:
            self._lag = self._alpha * self._lag + (1.0 - self._alpha) * v
            v = self._lag
        fifo = self._fifo
        fifo.append(v)          # fifo[-1] = V[k], fifo[-1-d] = V[k-d]
        d = self.split.whole
        return fifo[-2 - d], fifo[-1 - d]

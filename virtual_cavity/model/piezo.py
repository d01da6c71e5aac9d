"""Piezo actuator: optional first-order lag, voltage limits and transport delay.

The tuner's command is clipped to [v_min, v_max] (clips are counted), optionally low-passed
(exact ZOH first-order lag with time constant lag_s) and delayed by delay_s.  A delay of
(d + f) samples is returned as the pair (v_early, v_late) acting over the first f Ts and the
remaining (1 - f) Ts of the current step (see :class:`virtual_cavity.model.mechanics.Mechanics`).
"""
from __future__ import annotations

import math
from collections import deque

from virtual_cavity.model.mechanics import DelaySplit
from virtual_cavity.model.params import PiezoParams


class PiezoActuator:
    """The piezo actuator: clipping to [v_min, v_max] (counted), first-order lag, delay.

    Parameters
    ----------
    p : PiezoParams
        Limits [V], lag time constant [s], delay [s].
    ts_s : float
        Sample time [s].
    """

    def __init__(self, p: PiezoParams, ts_s: float):
        self.p = p
        self.split = DelaySplit.of(p.delay_s, ts_s)
        self._alpha = math.exp(-ts_s / p.lag_s) if p.lag_s > 0 else 0.0
        self.reset()

    def reset(self) -> None:
        """No command given yet: zero voltage in the delay line and the lag, counts zero."""
        d = self.split.whole
        #: _hist[i] = V[_base + i], the commands still needed (V[m] = 0 for m < 0)
        self._hist = deque([0.0] * (d + 1))
        self._base = -d - 1
        self._lag = 0.0
        self.clip_count = 0
        #: steps whose command was at or beyond a limit (the saturation check reads it)
        self.at_limit_count = 0
        #: the latest command given (after clipping, before the lag and the delay) [V]
        self.command_v = 0.0
        #: number of commands given so far (= the step the next command is for)
        self.n_commands = 0

    @property
    def lead_steps(self) -> int:
        """How many steps the actuator may be advanced ahead of its commands: the whole samples
        d of the delay (the command of step j first acts in step j + d)."""
        return self.split.whole

    def command(self, command_v: float) -> None:
        """Give the command of the next step (step ``n_commands``): clipped and counted.

        Parameters
        ----------
        command_v : float
            The tuner's command [V].
        """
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
        self._hist.append(v)
        self.n_commands += 1

    def delayed(self) -> tuple:
        """(v_early, v_late) acting over the next step k = V[k-d-1], V[k-d]; then advance.

        Returns
        -------
        v_early, v_late : float
            The delayed voltage over the first ``frac`` Ts / the rest of the step [V].

        Raises
        ------
        RuntimeError
            When the command of step k - d has not been given yet.
        """
        h = self._hist
        if len(h) < 2:
            raise RuntimeError(f'piezo command of step {self._base + 1} not given yet '
                               f'(the actuator may run only {self.split.whole} steps ahead)')
        early = h.popleft()
        self._base += 1
        return early, h[0]

    def push(self, command_v: float) -> tuple:
        """Take the command for this step; return what acts over this step.

        Parameters
        ----------
        command_v : float
            The tuner's command [V].

        Returns
        -------
        v_early, v_late : float
            The delayed voltage over the first ``frac`` Ts / the rest of the step [V].
        """
        self.command(command_v)
        return self.delayed()

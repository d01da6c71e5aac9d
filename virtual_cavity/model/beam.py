"""Beam current as a disturbance: a DC current switched on at on_s and off at off_s.

The RF component that loads the cavity is 2 x the DC current (short bunches), at phase_deg
relative to the field's reference (180 deg: on crest, decelerating the field).
"""
from __future__ import annotations

import cmath
import math

from virtual_cavity.model.params import BeamParams


class Beam:
    def __init__(self, p: BeamParams):
        self.p = p
        self._phasor = 2.0 * p.current_a * cmath.exp(1j * math.radians(p.phase_deg))

    def current(self, t_s: float) -> complex:
        """RF beam current phasor [A] at t_s."""
        p = self.p
        if p.current_a == 0 or t_s < p.on_s or (p.off_s and t_s >= p.off_s):
            return 0j
        return self._phasor

"""Beam current as a disturbance: a DC current switched on at on_s and off at off_s.

The RF component that loads the cavity is 2 x the DC current (short bunches), at phase_deg
relative to the field's reference (180 deg: on crest, the current opposing the field: the beam
is accelerated and takes the power ``-Re(V conj(I_b)) / 2`` from the field).
"""
from __future__ import annotations

import cmath
import math

from virtual_cavity.model.params import BeamParams


class Beam:
    """The beam current: a DC current between ``on_s`` and ``off_s``, loading the cavity with an
    RF component of twice its value at ``phase_deg``.

    Parameters
    ----------
    p : BeamParams
        DC current [A], phase [deg], on and off times [s].
    """

    def __init__(self, p: BeamParams):
        self.p = p
        self._phasor = 2.0 * p.current_a * cmath.exp(1j * math.radians(p.phase_deg))

    def current(self, t_s: float) -> complex:
        """RF beam current phasor at a time.

        Parameters
        ----------
        t_s : float
            Time [s].

        Returns
        -------
        complex
            The RF beam current [A] (0 outside [on_s, off_s)).
        """
        p = self.p
        if p.current_a == 0 or t_s < p.on_s or (p.off_s and t_s >= p.off_s):
            return 0j
        return self._phasor

"""What the RF field controllers share: the compiled step on their parameter and state arrays.

The I/Q PI (:mod:`.pi`) and the MIMO ADRC (:mod:`.adrc`) each fill a parameter array ``prm``
(set point, drive limit, their own gains) and keep their state in ``st``; one compiled
function, :func:`llrf_controller.kernels.llrf_step`, steps either, chosen by the class's
``kind`` (the in-process engine's block loop calls the same function with the same arrays).
"""
from __future__ import annotations

import numpy as np

from . import kernels as kn
from .setpoint import Setpoint

__all__ = ['RfControllerBase']


class RfControllerBase:
    """The compiled RF controller: ``prm``, ``st`` and the ``kind`` of :mod:`.kernels`.

    A subclass sets ``kind`` and calls :meth:`_arrays` in its constructor, then writes its
    own parameters into ``prm``.
    """

    #: the compiled kind (llrf_controller.kernels.PI or ADRC); set by the subclass
    kind: int

    def _arrays(self, setpoint: Setpoint, drive_limit: float) -> None:
        """New ``prm`` (set point and drive limit written) and ``st`` (zero)."""
        #: parameters and state of the compiled step (llrf_controller.kernels)
        self.prm = np.zeros(kn.PRM_SIZE)
        self.st = np.zeros(kn.ST_SIZE)
        setpoint.pack_into(self.prm)
        self.prm[kn.LIMIT] = drive_limit

    def reset(self) -> None:
        """Zero the state: the PI's integrators, the ADRC's observer and remembered drive
        (an empty cavity, no drive), the quench detector's estimate."""
        self.st[:] = 0.0

    def step(self, t_s: float, probe_i_v: float, probe_q_v: float) -> tuple[float, float]:
        """One sample: probe ``(I, Q)`` at ``t_s`` -> drive ``(I, Q)``.

        Parameters
        ----------
        t_s : float
            Time of the probe sample [s].
        probe_i_v, probe_q_v : float
            I and Q of the probe [V].

        Returns
        -------
        drive_i, drive_q : float
            I and Q of the drive over [t_s, t_s + Ts) [drive units].
        """
        return kn.llrf_step(self.kind, self.prm, self.st, float(t_s), float(probe_i_v),
                            float(probe_q_v))

"""Microphonics: seeded Gaussian white noise into the mechanical modes plus a sinusoidal line.

The random part is a sequence of unit normals, one per mode and step, from numpy's PCG64
generator seeded with the run's seed; it is drawn in blocks (the block size does not change the
sequence: numpy fills row-major from one stream).  The scale that makes the open-loop detuning
RMS equal to ``rms_hz`` is computed by :class:`virtual_cavity.model.mechanics.Mechanics` from the
discrete Lyapunov equation.  The line (default 80 Hz) is added to the detuning directly:
``line_amplitude_hz * sin(2 pi line_hz t + phase)``.

With ``source: bag`` the microphonics part of a recorded run (random part and line, as recorded
on /cavity/detuning_parts) is added to the detuning instead, sample by sample.  The model is
linear, so this is exactly the perturbation the recorded run saw, whatever the controllers do.
"""
from __future__ import annotations

import math

import numpy as np

from virtual_cavity.model.noise import BLOCK_STEPS, NormalStream
from virtual_cavity.model.params import MicrophonicsParams


class DisturbanceExhausted(RuntimeError):
    """A replayed disturbance recording is shorter than the run."""


class Microphonics:
    """The microphonics of a run: seeded unit normals into the modes and the line, or a
    replayed recording.

    Parameters
    ----------
    p : MicrophonicsParams
        RMS [Hz], line frequency [Hz], amplitude [Hz] and phase [deg], source.
    n_modes : int
        Columns of the unit normals (modes driven by the microphonics).
    ts_s : float
        Sample time [s].
    seed : int
        Seed of the PCG64 stream.
    noise_map : callable, optional
        Maps a (steps x n_modes) block of unit normals to plant inputs.
    recorded : array_like, optional
        The replayed microphonics [Hz] per sample when ``p.source`` is 'bag' (read by
        :func:`virtual_cavity.sim.recording.recorded_microphonics`).

    Raises
    ------
    ValueError
        ``p.source`` is 'bag' and ``recorded`` is not given.
    """

    def __init__(self, p: MicrophonicsParams, n_modes: int, ts_s: float, seed: int,
                 noise_map=None, recorded=None):
        self.p = p
        self.n_modes = n_modes
        self.ts_s = ts_s
        self.seed = seed
        self._map = noise_map
        self._w = 2 * math.pi * p.line_hz
        self._phase = math.radians(p.line_phase_deg)
        #: replayed microphonics [Hz] per sample (source 'bag'), else None
        replay = p.enabled and p.source == 'bag'
        if replay and recorded is None:
            raise ValueError("microphonics.source is 'bag': the recorded microphonics must be "
                             "given (virtual_cavity.sim.recording.recorded_microphonics)")
        self.recorded = np.asarray(recorded, dtype=float) if replay else None
        self.reset()

    def reset(self) -> None:
        """Back to the start of the seeded stream (and of the recording)."""
        self._stream = NormalStream(self.seed, self.n_modes)
        self._block = None
        self._i = BLOCK_STEPS

    @property
    def random_enabled(self) -> bool:
        """The random part is on (enabled, rms_hz > 0, not replayed)."""
        return self.p.enabled and self.p.rms_hz > 0 and self.recorded is None

    def normals(self, n: int) -> np.ndarray:
        """The next ``n`` rows of unit normals (one column per microphonics mode) of the run's
        stream: the same numbers however the rows are taken (a row at a time or in blocks;
        :class:`virtual_cavity.model.noise.NormalStream`).

        Parameters
        ----------
        n : int
            Rows (steps).

        Returns
        -------
        ndarray, shape (n, n_modes)
            Unit normals.
        """
        return self._stream.normals(n)

    def normal_row(self):
        """Where the next row of unit normals is (for a step at a time).

        Returns
        -------
        block : ndarray, shape (BLOCK_STEPS, n_modes)
            The block of unit normals holding it.
        row : int
            Its row in ``block``.
        """
        return self._stream.normal_row()

    def next_input(self):
        """The random input of the next step.

        Returns
        -------
        ndarray or None
            A row of the mapped block (``noise_map`` of the unit normals), None when the random
            part is off.
        """
        if not self.random_enabled:
            return None
        if self._i >= BLOCK_STEPS:
            normals = self._stream.normals(BLOCK_STEPS)
            self._block = self._map(normals) if self._map is not None else normals
            self._i = 0
        row = self._block[self._i]
        self._i += 1
        return row

    def line_hz(self, t_s: float, k: int = 0) -> float:
        """The part added to the detuning directly: the line, or the replayed recording.

        Parameters
        ----------
        t_s : float
            Time [s] (the line).
        k : int
            Step (the recording).

        Returns
        -------
        float
            Detuning [Hz]; NaN beyond the end of a recording.
        """
        if self.recorded is not None:
            # beyond the recording: NaN (the engines refuse runs longer than the recording
            # before they start; the state after the last step is never published)
            return float(self.recorded[k]) if k < len(self.recorded) else math.nan
        if not self.p.enabled or self.p.line_amplitude_hz == 0:
            return 0.0
        return self.p.line_amplitude_hz * math.sin(self._w * t_s + self._phase)

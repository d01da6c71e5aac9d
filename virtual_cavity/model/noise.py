"""Seeded streams of unit normals, taken a row at a time or in blocks with the same numbers.

The microphonics (:mod:`virtual_cavity.model.microphonics`) and the receivers' noise
(:mod:`virtual_cavity.model.measurement`) each draw one such stream; numpy's PCG64 fills
row-major from one stream, so the block size does not change the sequence: the in-process
engine (blocks) and the cavity node (a step at a time) get the same numbers.
"""
from __future__ import annotations

import numpy as np

#: rows drawn at a time for the step-at-a-time path
BLOCK_STEPS = 4096


class NormalStream:
    """Unit normals, ``columns`` per row, from numpy's PCG64 seeded with ``seed``.

    Parameters
    ----------
    seed : int or sequence of int
        The seed (a sequence gives an independent stream of the same run seed, for example
        ``(seed, 1)``).
    columns : int
        Normals per row (step).
    """

    def __init__(self, seed, columns: int):
        self.seed = seed
        self.columns = columns
        self.reset()

    def reset(self) -> None:
        """Back to the start of the stream."""
        seq = np.random.SeedSequence(self.seed) if not isinstance(self.seed, int) else self.seed
        self._rng = np.random.Generator(np.random.PCG64(seq))
        self._buf = np.zeros((0, self.columns))
        self._pos = 0

    def normals(self, n: int) -> np.ndarray:
        """The next ``n`` rows of the stream (however the earlier rows were taken).

        Parameters
        ----------
        n : int
            Rows (steps).

        Returns
        -------
        ndarray, shape (n, columns)
            Unit normals.
        """
        rest = self._buf[self._pos:self._pos + n]
        self._pos += len(rest)
        if len(rest) == n:
            return rest
        fresh = self._rng.standard_normal((n - len(rest), self.columns))
        return np.concatenate([rest, fresh]) if len(rest) else fresh

    def normal_row(self):
        """Where the next row is (for a step at a time).

        Returns
        -------
        block : ndarray, shape (BLOCK_STEPS, columns)
            The block of unit normals holding it.
        row : int
            Its row in ``block``.
        """
        if self._pos >= len(self._buf):
            self._buf = self._rng.standard_normal((BLOCK_STEPS, self.columns))
            self._pos = 0
        self._pos += 1
        return self._buf, self._pos - 1

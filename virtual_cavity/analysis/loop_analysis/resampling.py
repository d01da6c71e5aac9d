"""A plant seen at a tuner's own rate: the command held over the tuner period
(:func:`held_rate`) and delayed by whole periods (:func:`delayed_command`)."""
from __future__ import annotations

import control as ct
import numpy as np


def held_rate(plant: ct.StateSpace, n: int) -> ct.StateSpace:
    """The discrete system ``plant`` (``dt = Ts``) seen by a controller sampled every ``n``
    steps whose command is held for ``n`` steps (``dt = n Ts``).

    Input 0 (the command) is held: ``B_n = sum_{i<n} A^i B_0``, ``A_n = A^n``; the output is
    read every ``n``-th step (``C``, ``D`` unchanged).  The other inputs (unit white noise per
    step) enter as ``n`` independent draws: they are replaced by inputs of the same covariance
    over the held period, ``sum_{i<n} A^i B_w B_w^T A^iT`` (eigen-factored, rank kept), so that
    the closed loop's stationary RMS at the coarse instants is exact.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f'held_rate: n = {n}: must be >= 1')
    if n == 1:
        return plant
    a = np.asarray(plant.A, float)
    b = np.asarray(plant.B, float)
    c, d = np.asarray(plant.C, float), np.asarray(plant.D, float)
    an = np.eye(a.shape[0])
    bu = np.zeros((a.shape[0], 1))
    bw = b[:, 1:]
    q = np.zeros((a.shape[0], a.shape[0]))
    for _ in range(n):
        bu += an @ b[:, :1]
        if bw.size:
            g = an @ bw
            q += g @ g.T
        an = a @ an
    inputs = [plant.input_labels[0]]
    cols = [bu]
    if bw.size:
        lam, v = np.linalg.eigh(0.5 * (q + q.T))
        keep = lam > 1e-12 * max(float(lam.max()), 1e-300)
        cols.append(v[:, keep] * np.sqrt(lam[keep]))
        inputs += [f'noise_{i}' for i in range(int(keep.sum()))]
    bn = np.hstack(cols)
    dn = np.zeros((d.shape[0], bn.shape[1]))
    dn[:, 0] = d[:, 0]
    return ct.ss(an, bn, c, dn, plant.dt * n, inputs=inputs, outputs=list(plant.output_labels))


def delayed_command(plant: ct.StateSpace, q: int) -> ct.StateSpace:
    """``plant`` with its input 0 (the command) delayed by ``q`` whole samples (a delay line of
    ``q`` states ahead of it); the other inputs are unchanged."""
    q = int(q)
    if q <= 0:
        return plant
    a, b = np.asarray(plant.A, float), np.asarray(plant.B, float)
    c, d = np.asarray(plant.C, float), np.asarray(plant.D, float)
    nx, ni = a.shape[0], b.shape[1]
    A = np.zeros((nx + q, nx + q))
    A[:nx, :nx] = a
    A[:nx, nx + q - 1] = b[:, 0]           # the plant sees z_q = u[k - q]
    for j in range(1, q):
        A[nx + j, nx + j - 1] = 1.0
    B = np.zeros((nx + q, ni))
    B[:nx, 1:] = b[:, 1:]
    B[nx, 0] = 1.0                          # z_1 = u[k - 1]
    C = np.hstack([c, np.zeros((c.shape[0], q))])
    C[:, nx + q - 1] = d[:, 0]              # the feedthrough of u[k - q]
    D = d.copy()
    D[:, 0] = 0.0
    return ct.ss(A, B, C, D, plant.dt, inputs=list(plant.input_labels),
                 outputs=list(plant.output_labels))

"""Exact zero-order-hold discretisation of small systems, the same bits on every CPU.

``scipy.signal.cont2discrete`` and ``scipy.linalg.expm`` multiply matrices through BLAS, whose
kernels (chosen per CPU: ``OPENBLAS_CORETYPE``) round differently: the same scenario then gets
constants that differ in the last bit on another machine, and so does every series.  The plant
and the controllers take their constants from here instead: the matrix exponential and its
first phi-function by scaling and squaring of a Taylor series, in compiled loops that use no
BLAS (:mod:`virtual_cavity.jit`: no fastmath), so the constants, like the step, are the same on
every CPU.  They agree with scipy to about 1e-15 relative (test_discretise.py).

Contract of :func:`zoh`, as scipy's ``cont2discrete(method='zoh')``: for dx/dt = A x + B w with
w held over [0, t): x(t) = Phi x(0) + Gamma w, Phi = e^{A t}, Gamma = int_0^t e^{A s} ds B.
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.jit import kernel

#: Taylor order after scaling to ||X|| <= 1/4: truncation below 1e-30 relative
_TAYLOR_ORDER = 20


@kernel
def matmul(a, b):
    """a @ b in plain loops, summed in index order (no BLAS)."""
    n, m = a.shape
    p = b.shape[1]
    out = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc
    return out


@kernel
def expm_phi1(x):
    """``(e^X, phi1(X))`` with ``phi1(X) = sum_k X^k / (k + 1)!`` (= X^-1 (e^X - I)).

    Scaling and squaring: X / 2^s with ||X / 2^s||_1 <= 1/4, a Taylor series of both to order
    20, then s times e^{2Y} = (e^Y)^2 and phi1(2Y) = phi1(Y) (e^Y + I) / 2.
    """
    n = x.shape[0]
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(x[i, j])
        norm = max(norm, col)
    s = 0
    scale = 1.0
    while norm * scale > 0.25:
        s += 1
        scale *= 0.5
    y = x * scale
    e = np.eye(n)
    p = np.eye(n)
    term = np.eye(n)
    fact = 1.0
    for k in range(1, _TAYLOR_ORDER + 1):
        term = matmul(term, y)
        fact *= k
        e += term / fact
        p += term / (fact * (k + 1))
    eye = np.eye(n)
    for _ in range(s):
        p = matmul(p, e + eye) * 0.5
        e = matmul(e, e)
    return e, p


@kernel
def _solve(a, b):
    """x = a^-1 b by Gaussian elimination with partial pivoting (small systems)."""
    n = a.shape[0]
    m = a.copy()
    x = b.copy()
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(m[r, c]) > abs(m[piv, c]):
                piv = r
        if piv != c:
            for j in range(n):
                m[c, j], m[piv, j] = m[piv, j], m[c, j]
            for j in range(x.shape[1]):
                x[c, j], x[piv, j] = x[piv, j], x[c, j]
        for r in range(c + 1, n):
            f = m[r, c] / m[c, c]
            for j in range(c, n):
                m[r, j] -= f * m[c, j]
            for j in range(x.shape[1]):
                x[r, j] -= f * x[c, j]
    for c in range(n - 1, -1, -1):
        for j in range(x.shape[1]):
            acc = x[c, j]
            for k in range(c + 1, n):
                acc -= m[c, k] * x[k, j]
            x[c, j] = acc / m[c, c]
    return x


def zoh(a, b, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH ``(Phi, Gamma)`` of ``dx/dt = A x + B w`` over ``t_s`` [s] (module notes)."""
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or b.ndim != 2 or b.shape[0] != a.shape[0]:
        raise ValueError(f'zoh: A must be square and B have as many rows, got {a.shape}, {b.shape}')
    e, p = expm_phi1(a * t_s)
    return e, matmul(p, b * t_s)


def solve_discrete_lyapunov(phi, q) -> np.ndarray:
    """P with ``P = Phi P Phi^T + Q`` (stationary covariance), via ``(I - Phi (x) Phi) vec P =
    vec Q``; as ``scipy.linalg.solve_discrete_lyapunov`` for small ``Phi``, without BLAS."""
    phi = np.ascontiguousarray(phi, dtype=float)
    n = phi.shape[0]
    lhs = np.eye(n * n) - np.kron(phi, phi)
    vec = _solve(lhs, np.ascontiguousarray(q, dtype=float).reshape(n * n, 1))
    return vec.reshape(n, n)

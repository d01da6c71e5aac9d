"""Compiled step functions of the RF field controllers (numba, no fastmath, cached).

The controller classes (:class:`~llrf_controller.pi.IqPiController`,
:class:`~llrf_controller.adrc.RfAdrc`) hold their parameters and state in two float arrays
laid out as below and call :func:`llrf_step`; the in-process engine's compiled block loop
(:mod:`virtual_cavity.sim.blockloop`) calls the same function, so both give the same bits.  The
arithmetic is the one documented in :mod:`llrf_controller.pi` and :mod:`llrf_controller.adrc`.
"""
from __future__ import annotations

import math


from .drive_limit import limit_magnitude

from virtual_cavity.jit import kernel

#: controller kinds
PI = 0
ADRC = 1

# ---- parameters (prm) --------------------------------------------------------------------
SP_RI = 0         # final set point, I and Q [V]
SP_RQ = 1
SP_RAMP = 2       # ramp duration [s] (0 = step)
SP_COS = 3        # 1: raised-cosine ramp, 0: linear
LIMIT = 4         # drive magnitude limit [drive units] (0 = none)
PI_KP = 5         # PI: kp [drive unit / V], ki Ts [drive unit / V]
PI_KITS = 6
AD = 5            # ADRC: A_d (16, row-major), B_d (16), Kp / B0 (4), 1 / B0
BD = 21
KB = 37
INV_B0 = 41
PRM_SIZE = 42

# ---- state (st) --------------------------------------------------------------------------
PI_XI = 0         # PI: integrators of I and Q [drive units]
PI_XQ = 1
X_HAT = 0         # ADRC: observer state (4), the drive of the last step (2)
U_PREV = 4
ST_SIZE = 6

@kernel
def setpoint_at(prm, t_s):
    """The set point (r_i, r_q) [V] at ``t_s`` (as :class:`~llrf_controller.setpoint.Setpoint`)."""
    ramp = prm[SP_RAMP]
    if t_s >= ramp:
        if t_s < 0.0:
            return 0.0, 0.0
        return prm[SP_RI], prm[SP_RQ]
    if t_s <= 0.0:
        return 0.0, 0.0
    frac = t_s / ramp
    if prm[SP_COS] != 0.0:
        frac = 0.5 * (1.0 - math.cos(math.pi * frac))
    return prm[SP_RI] * frac, prm[SP_RQ] * frac


@kernel
def pi_step(prm, st, t_s, y_i, y_q):
    """I/Q PI with magnitude limit and radial anti-windup (llrf_controller.pi)."""
    r_i, r_q = setpoint_at(prm, t_s)
    e_i = r_i - y_i
    e_q = r_q - y_q
    kp = prm[PI_KP]
    kits = prm[PI_KITS]
    u_i = kp * e_i + st[PI_XI]
    u_q = kp * e_q + st[PI_XQ]
    limit = prm[LIMIT]
    if limit > 0.0:
        u_i, u_q, clipped = limit_magnitude(u_i, u_q, limit)
        if clipped:
            d_i = kits * e_i
            d_q = kits * e_q
            radial = (d_i * u_i + d_q * u_q) / (limit * limit)
            if radial > 0.0:
                d_i -= radial * u_i
                d_q -= radial * u_q
            st[PI_XI] += d_i
            st[PI_XQ] += d_q
            return u_i, u_q
    st[PI_XI] += kits * e_i
    st[PI_XQ] += kits * e_q
    return u_i, u_q


@kernel
def _eso_row(prm, r, x0, x1, x2, x3, y_i, y_q, u0, u1):
    """Row r of x_hat_k = A_d x_hat_{k-1} + B_d [y_k; u_{k-1}], summed left to right."""
    a = AD + 4 * r
    b = BD + 4 * r
    return (prm[a] * x0 + prm[a + 1] * x1 + prm[a + 2] * x2 + prm[a + 3] * x3
            + prm[b] * y_i + prm[b + 1] * y_q + prm[b + 2] * u0 + prm[b + 3] * u1)


@kernel
def adrc_step(prm, st, t_s, y_i, y_q):
    """MIMO ESO (current-measurement form) and control law (llrf_controller.adrc)."""
    x0 = st[0]
    x1 = st[1]
    x2 = st[2]
    x3 = st[3]
    u0 = st[U_PREV]
    u1 = st[U_PREV + 1]
    n0 = _eso_row(prm, 0, x0, x1, x2, x3, y_i, y_q, u0, u1)
    n1 = _eso_row(prm, 1, x0, x1, x2, x3, y_i, y_q, u0, u1)
    n2 = _eso_row(prm, 2, x0, x1, x2, x3, y_i, y_q, u0, u1)
    n3 = _eso_row(prm, 3, x0, x1, x2, x3, y_i, y_q, u0, u1)
    st[0] = n0
    st[1] = n1
    st[2] = n2
    st[3] = n3
    r_i, r_q = setpoint_at(prm, t_s)
    e0 = r_i - n0
    e1 = r_q - n1
    inv_b0 = prm[INV_B0]
    u_i = prm[KB] * e0 + prm[KB + 1] * e1 - n2 * inv_b0
    u_q = prm[KB + 2] * e0 + prm[KB + 3] * e1 - n3 * inv_b0
    limit = prm[LIMIT]
    if limit > 0.0:
        u_i, u_q, _ = limit_magnitude(u_i, u_q, limit)
    st[U_PREV] = u_i
    st[U_PREV + 1] = u_q
    return u_i, u_q


@kernel
def llrf_step(kind, prm, st, t_s, y_i, y_q):
    """One sample of the controller ``kind``: probe (I, Q) [V] at t_s -> drive (I, Q)."""
    if kind == ADRC:
        return adrc_step(prm, st, t_s, y_i, y_q)
    return pi_step(prm, st, t_s, y_i, y_q)

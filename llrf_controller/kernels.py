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

from virtual_cavity.model.amplifier import amplifier_push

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
# quench detector (llrf_controller.quench), both kinds
QD_ON = 42        # 1: detector on
QD_FWD = 43       # forward wave per drive unit [V] (B0 Q_ext / w_RF)
QD_2WEXT = 44     # w_RF / Q_ext [rad/s]: B0 u = (w_RF / Q_ext) V_for
QD_W_NOM = 45     # nominal w_half [rad/s] (the estimate's start value)
QD_TRIP = 46      # trip level of the estimated w_half: w_half_nominal / quench_ql_ratio
QD_ALPHA = 47     # low pass of the estimate exp(-Ts / tau) (0 = none)
QD_VMIN2 = 48     # |V|^2 below which no estimate is made [V^2]
QD_INV_TS = 49    # 1 / Ts [1/s]
QD_AMP_ALPHA = 50  # the amplifier's low pass, saturation [drive units], Rapp p, latency
QD_AMP_SAT = 51
QD_AMP_RAPP = 52
QD_AMP_LAT = 53
QD_BEAM_RE = 54   # the beam's forcing R_L w_half I_b [V/s] (I_b the RF beam current phasor)
QD_BEAM_IM = 55
QD_BEAM_ON = 56   # beam on at [s], off at [s] (0 = never); QD_BEAM_RE/IM 0 = no beam
QD_BEAM_OFF = 57
PRM_SIZE = 58

# ---- state (st) --------------------------------------------------------------------------
PI_XI = 0         # PI: integrators of I and Q [drive units]
PI_XQ = 1
X_HAT = 0         # ADRC: observer state (4), the drive of the last step (2)
U_PREV = 4
QD_PREV_RE = 6    # quench detector: the probe of the last step [V]
QD_PREV_IM = 7
QD_APP_RE = 8     # the drive the amplifier applied over the last step [drive units]
QD_APP_IM = 9
QD_Y_RE = 10      # the amplifier replica's low-pass state
QD_Y_IM = 11
QD_EST = 12       # filtered estimate of w_half [rad/s]
QD_RAW = 13       # the last unfiltered estimate [rad/s]
QD_STARTED = 14   # 1 once a probe sample was seen
QD_TRIPPED = 15   # 1 once tripped (latched: the drive stays off)
QD_TRIP_T = 16    # trip time [s]
QD_HEAD = 17      # FIFO head of the amplifier replica
QD_PREV_T = 18    # the time of the last step [s]
QD_FIFO = 19      # the replica's latency FIFO (re, im pairs), QD_AMP_LAT of them
ST_SIZE = 19      # without the FIFO (llrf_controller.quench.state_size)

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
def quench_check(prm, st, t_s, y_i, y_q):
    """The quench detector at t_s (llrf_controller.quench): the decay rate w_half over the
    last step estimated from the probe and the forward wave,

        w_est = (Re(2 w_ext V_for conj(V_m)) - Re((V_k - V_k-1) / Ts conj(V_m))) / |V_m|^2,

    V_m = (V_k + V_k-1) / 2, plus the beam's forcing (known to the LLRF, as the beam current
    of the timing system is) in the first term; low-passed; trips (latched) when above
    QD_TRIP.  True if tripped."""
    if st[QD_TRIPPED] != 0.0:
        return True
    p_re = st[QD_PREV_RE]
    p_im = st[QD_PREV_IM]
    st[QD_PREV_RE] = y_i
    st[QD_PREV_IM] = y_q
    t_prev = st[QD_PREV_T]
    st[QD_PREV_T] = t_s
    if st[QD_STARTED] == 0.0:
        st[QD_STARTED] = 1.0
        st[QD_EST] = prm[QD_W_NOM]
        return False
    m_re = 0.5 * (y_i + p_re)
    m_im = 0.5 * (y_q + p_im)
    m2 = m_re * m_re + m_im * m_im
    if m2 <= prm[QD_VMIN2]:
        return False
    f_re = prm[QD_FWD] * st[QD_APP_RE]
    f_im = prm[QD_FWD] * st[QD_APP_IM]
    drive = prm[QD_2WEXT] * (f_re * m_re + f_im * m_im)
    if (prm[QD_BEAM_RE] != 0.0 or prm[QD_BEAM_IM] != 0.0) and t_prev >= prm[QD_BEAM_ON] \
            and not (prm[QD_BEAM_OFF] != 0.0 and t_prev >= prm[QD_BEAM_OFF]):
        drive += prm[QD_BEAM_RE] * m_re + prm[QD_BEAM_IM] * m_im
    slope = ((y_i - p_re) * m_re + (y_q - p_im) * m_im) * prm[QD_INV_TS]
    w = (drive - slope) / m2
    st[QD_RAW] = w
    a = prm[QD_ALPHA]
    est = a * st[QD_EST] + (1.0 - a) * w
    st[QD_EST] = est
    if est > prm[QD_TRIP]:
        st[QD_TRIPPED] = 1.0
        st[QD_TRIP_T] = t_s
        return True
    return False


@kernel
def amplifier_replica(prm, st, d_re, d_im):
    """What the amplifier applies of the drive (d_re, d_im) over this step, as the plant's
    amplifier computes it (the same kernel, :func:`virtual_cavity.model.amplifier.amplifier_push`,
    on this replica's state): kept for the next step's forward wave."""
    u_re, u_im, head = amplifier_push(st, QD_FIFO, int(prm[QD_AMP_LAT]), int(st[QD_HEAD]),
                                      QD_Y_RE, prm[QD_AMP_ALPHA], prm[QD_AMP_SAT],
                                      prm[QD_AMP_RAPP], d_re, d_im)
    st[QD_HEAD] = head
    st[QD_APP_RE] = u_re
    st[QD_APP_IM] = u_im


@kernel
def llrf_step(kind, prm, st, t_s, y_i, y_q):
    """One sample of the controller ``kind``: probe (I, Q) [V] at t_s -> drive (I, Q); with
    the quench detector on, (0, 0) from its trip on."""
    detect = prm[QD_ON] != 0.0
    if detect and quench_check(prm, st, t_s, y_i, y_q):
        amplifier_replica(prm, st, 0.0, 0.0)
        return 0.0, 0.0
    if kind == ADRC:
        u_i, u_q = adrc_step(prm, st, t_s, y_i, y_q)
    else:
        u_i, u_q = pi_step(prm, st, t_s, y_i, y_q)
    if detect:
        amplifier_replica(prm, st, u_i, u_q)
    return u_i, u_q

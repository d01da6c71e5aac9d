"""Compiled step functions of the tuner loop (numba, no fastmath, cached).

A :class:`~tuner_controller.loop.TunerController` and its parts (the feedback law
:class:`~tuner_controller.pi.TunerPi` / :class:`~tuner_controller.adrc.TunerAdrc` /
:class:`~tuner_controller.loop.OpenLoop`, the delay-aware laws
:class:`~tuner_controller.dadrc.TunerDelayedAdrc` / :class:`~tuner_controller.smith.TunerSmithPi`,
the feedforward :class:`~tuner_controller.aff.AdaptiveFeedforward` or
:class:`~tuner_controller.kalman.KalmanCanceller`) share one parameter array and one state
array laid out as below; :func:`tuner_step` is the controller's step, and the in-process
engine's compiled block loop (:mod:`virtual_cavity.sim.blockloop`) calls the same function.  The
arithmetic is the one documented in the modules of the parts.
"""
from __future__ import annotations

import math

from virtual_cavity.jit import kernel


#: feedback kinds
NONE = 0
PI = 1
ADRC = 2
DADRC = 3         # ADRC whose ESO is fed the delayed applied voltage (tuner_controller.dadrc)
SMITH_PI = 4      # PI with a Smith predictor (tuner_controller.smith)

#: feedforward kinds (prm[FF])
FF_NONE = 0
FF_AFF = 1        # filtered-x LMS (tuner_controller.aff)
FF_KALMAN = 2     # Kalman narrowband canceller (tuner_controller.kalman)

#: length of the history of applied voltages (ring buffer): delays up to NBUF - 3 tuner periods
NBUF = 128

# ---- parameters (prm) --------------------------------------------------------------------
FB = 0            # feedback kind
FF = 1            # 1: adaptive feedforward on
V_MIN = 2         # output limits [V]
V_MAX = 3
ENABLE_S = 4      # the loop closes at [s]
PI_KP = 5         # PI: kp [V/Hz], ki Ts [V/Hz]
PI_KITS = 6
AD = 7            # ADRC: A_d (4, row-major), B_d (4; columns V, detuning), kc / b0, 1 / b0
BD = 11
K_DET = 15
K_F = 16
W0 = 17           # AFF: line [rad/s], mu', cos and sin of the path phase, amplitude limit [V]
MU = 18
CP = 19
SP = 20
LIM = 21
DLY = 22          # delay model: whole tuner periods d of the assumed delay (d + f) Ts
EA = 23           # delayed ESO: input column of V[k-2-d] (2; the V column of BD is V[k-1-d])
MA = 25           # plant model (Smith, Kalman): k wc / (s + wc), exact ZOH: pole a, undelayed
MB = 26           # input gain b, delayed input gains g_a (V[k-d-1]) and g_b (V[k-d])
MGA = 27
MGB = 28
KR = 29           # Kalman: line oscillator R (4, row-major), gain K (2), output row O (2)
KK = 33
KO = 35
HIST = 37         # 1: keep the history of applied voltages (the delay-aware parts)
PRM_SIZE = 38

# ---- state (st) --------------------------------------------------------------------------
PI_X = 0          # PI integrator [V], error of the last update [Hz]
PI_E = 1
X_HAT = 2         # ADRC: (det_hat [Hz], f_hat [Hz/s]), the voltage applied last [V]
V_PREV = 4
A1 = 5            # AFF weights [V]
A2 = 6
POS = 7           # ring buffer: index of the last applied voltage V[k-1]
M_U = 8           # plant model outputs: undelayed, delayed [Hz]
M_D = 9
KX = 10           # Kalman: line oscillator state (2) [Hz]
BUF = 12          # ring buffer of the applied voltages [V] (NBUF)
ST_SIZE = BUF + NBUF


@kernel
def hist(st, j):
    """The applied voltage ``V[k-1-j]`` [V] at the update of sample k (0 <= j < NBUF)."""
    i = int(st[POS]) - j
    if i < 0:
        i += NBUF
    return st[BUF + i]

@kernel
def pi_update(prm, st, detuning_hz):
    """Requested voltage kp e + x for e = -detuning (the state keeps e for the commit)."""
    e = -detuning_hz
    st[PI_E] = e
    return prm[PI_KP] * e + st[PI_X]


@kernel
def pi_commit(prm, st, v_applied, v_requested):
    """Conditional integration: skip the increment that drives further into a limit."""
    d = prm[PI_KITS] * st[PI_E]
    if v_applied != v_requested and d * (v_requested - v_applied) > 0.0:
        return
    st[PI_X] += d


@kernel
def adrc_update(prm, st, detuning_hz):
    """ESO update with the detuning sample; the requested voltage -(kc det_hat + f_hat) / b0."""
    x0 = st[X_HAT]
    x1 = st[X_HAT + 1]
    v = st[V_PREV]
    n0 = prm[AD] * x0 + prm[AD + 1] * x1 + prm[BD] * v + prm[BD + 1] * detuning_hz
    n1 = prm[AD + 2] * x0 + prm[AD + 3] * x1 + prm[BD + 2] * v + prm[BD + 3] * detuning_hz
    st[X_HAT] = n0
    st[X_HAT + 1] = n1
    return -prm[K_DET] * n0 - prm[K_F] * n1


@kernel
def adrc_commit(prm, st, v_applied):
    """The ESO's input of the next update is the voltage actually applied."""
    st[V_PREV] = v_applied


@kernel
def dadrc_update(prm, st, detuning_hz):
    """Delayed-input ESO update (tuner_controller.dadrc); the law of the ADRC."""
    x0 = st[X_HAT]
    x1 = st[X_HAT + 1]
    d = int(prm[DLY])
    v_l = hist(st, d)
    v_e = hist(st, d + 1)
    n0 = (prm[AD] * x0 + prm[AD + 1] * x1 + prm[EA] * v_e + prm[BD] * v_l
          + prm[BD + 1] * detuning_hz)
    n1 = (prm[AD + 2] * x0 + prm[AD + 3] * x1 + prm[EA + 1] * v_e + prm[BD + 2] * v_l
          + prm[BD + 3] * detuning_hz)
    st[X_HAT] = n0
    st[X_HAT + 1] = n1
    return -prm[K_DET] * n0 - prm[K_F] * n1


@kernel
def smith_update(prm, st, detuning_hz):
    """Smith predictor PI: the PI on e = -(detuning + m_undelayed - m_delayed)."""
    e = -(detuning_hz + (st[M_U] - st[M_D]))
    st[PI_E] = e
    return prm[PI_KP] * e + st[PI_X]


@kernel
def model_commit(prm, st):
    """Advance the plant model by one tuner period; V[k] is the newest entry of the history."""
    d = int(prm[DLY])
    st[M_U] = prm[MA] * st[M_U] + prm[MB] * hist(st, 0)
    st[M_D] = prm[MA] * st[M_D] + prm[MGA] * hist(st, d + 1) + prm[MGB] * hist(st, d)


@kernel
def kalman_step(prm, st, detuning_hz):
    """Kalman narrowband canceller (tuner_controller.kalman): the feedforward [V]."""
    r = st[KX]
    q = st[KX + 1]
    p0 = prm[KR] * r + prm[KR + 1] * q
    p1 = prm[KR + 2] * r + prm[KR + 3] * q
    innov = (detuning_hz - st[M_D]) - p0
    x0 = p0 + prm[KK] * innov
    x1 = p1 + prm[KK + 1] * innov
    st[KX] = x0
    st[KX + 1] = x1
    return prm[KO] * x0 + prm[KO + 1] * x1


@kernel
def aff_step(prm, st, t_s, detuning_hz):
    """Filtered-x LMS update at the line with the detuning at t_s; the feedforward [V]."""
    th = prm[W0] * t_s
    s = math.sin(th)
    c = math.cos(th)
    cp = prm[CP]
    sp = prm[SP]
    g = prm[MU] * detuning_hz
    a1 = st[A1] - g * (s * cp + c * sp)
    a2 = st[A2] - g * (c * cp - s * sp)
    m2 = a1 * a1 + a2 * a2
    lim = prm[LIM]
    if m2 > lim * lim:
        scale = lim / math.sqrt(m2)
        a1 *= scale
        a2 *= scale
    st[A1] = a1
    st[A2] = a2
    return a1 * s + a2 * c


@kernel
def tuner_step(prm, st, t_s, detuning_hz):
    """One tuner sample: detuning [Hz] at t_s [s] -> piezo voltage [V] (tuner_controller.loop)."""
    if t_s < prm[ENABLE_S]:
        return 0.0
    fb = prm[FB]
    if fb == PI:
        v_req = pi_update(prm, st, detuning_hz)
    elif fb == ADRC:
        v_req = adrc_update(prm, st, detuning_hz)
    elif fb == DADRC:
        v_req = dadrc_update(prm, st, detuning_hz)
    elif fb == SMITH_PI:
        v_req = smith_update(prm, st, detuning_hz)
    else:
        v_req = 0.0
    ff = prm[FF]
    if ff == FF_AFF:
        v_req += aff_step(prm, st, t_s, detuning_hz)
    elif ff == FF_KALMAN:
        v_req += kalman_step(prm, st, detuning_hz)
    if v_req > prm[V_MAX]:
        v = prm[V_MAX]
    elif v_req < prm[V_MIN]:
        v = prm[V_MIN]
    else:
        v = v_req
    if fb == PI or fb == SMITH_PI:
        pi_commit(prm, st, v, v_req)
    elif fb == ADRC:
        adrc_commit(prm, st, v)
    # the history of applied voltages and the plant model (delay-aware parts only)
    if prm[HIST] != 0.0:
        pos = int(st[POS]) + 1
        if pos == NBUF:
            pos = 0
        st[POS] = pos
        st[BUF + pos] = v
        if fb == SMITH_PI or ff == FF_KALMAN:
            model_commit(prm, st)
    return v

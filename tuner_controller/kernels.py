"""Compiled step functions of the tuner loop (numba, no fastmath, cached).

A :class:`~tuner_controller.loop.TunerController` and its parts (the feedback law
:class:`~tuner_controller.pi.TunerPi` / :class:`~tuner_controller.adrc.TunerAdrc` /
:class:`~tuner_controller.loop.OpenLoop`, the feedforward
:class:`~tuner_controller.aff.AdaptiveFeedforward`) share one parameter array and one state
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
PRM_SIZE = 22

# ---- state (st) --------------------------------------------------------------------------
PI_X = 0          # PI integrator [V], error of the last update [Hz]
PI_E = 1
X_HAT = 2         # ADRC: (det_hat [Hz], f_hat [Hz/s]), the voltage applied last [V]
V_PREV = 4
A1 = 5            # AFF weights [V]
A2 = 6
ST_SIZE = 7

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
    else:
        v_req = 0.0
    if prm[FF] != 0.0:
        v_req += aff_step(prm, st, t_s, detuning_hz)
    if v_req > prm[V_MAX]:
        v = prm[V_MAX]
    elif v_req < prm[V_MIN]:
        v = prm[V_MIN]
    else:
        v = v_req
    if fb == PI:
        pi_commit(prm, st, v, v_req)
    elif fb == ADRC:
        adrc_commit(prm, st, v)
    return v

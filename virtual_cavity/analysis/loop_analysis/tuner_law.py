"""The tuner's feedback law as a discrete LTI system: detuning [Hz] -> piezo voltage [V],
built from the controller objects themselves."""
from __future__ import annotations

import math

import control as ct
import numpy as np

import tuner_controller
from tuner_controller.adrc import TunerAdrc
from tuner_controller.pi import TunerPi
from virtual_cavity.model.params import PlantParams
from tuner_controller.params import TunerParams
from tuner_controller import tuner_plant_info

# --------------------------------------------------------------------------------------------
# the tuner's feedback law: detuning -> piezo voltage


def aff_equivalent(mu: float, phase_rad: float, w0_rad_s: float, ts_s: float) -> ct.StateSpace:
    """The filtered-x LMS of :class:`tuner_controller.aff.AdaptiveFeedforward` as an LTI filter.

    With ``W = A2 - j A1`` the update is ``W_n = W_{n-1} - mu e_n exp(-j(theta_n + phi))`` and
    the output ``v_n = Re{W_n exp(j theta_n)}``, ``theta_n = w0 n Ts``.  Hence exactly
    (no amplitude clamp)::

        F(z) = -mu (cos(phi) - cos(phi + w0 Ts) z^-1) / (1 - 2 cos(w0 Ts) z^-1 + z^-2)

    from the detuning ``e`` to the voltage ``v`` (a resonator at the line: infinite loop gain
    there, i.e. a notch of the sensitivity).
    """
    wt = w0_rad_s * ts_s
    num = [-mu * math.cos(phase_rad), mu * math.cos(phase_rad + wt), 0.0]
    den = [1.0, -2.0 * math.cos(wt), 1.0]
    return ct.ss(ct.tf(num, den, ts_s))


def _controller_objects(tuner: TunerParams, p: PlantParams):
    div = tuner.rate_divider
    return tuner_controller.make_controller(tuner, p.ts_s * div, tuner_plant_info(p, div))


def feedback_law(tuner: TunerParams, p: PlantParams) -> ct.StateSpace:
    """Discrete state space of the whole tuner controller, detuning [Hz] -> piezo voltage [V].

    Built from the objects ``tuner_controller.make_controller`` returns (same gains, same ESO
    matrices, same AFF path estimate), without the output limits.
    """

    ctrl = _controller_objects(tuner, p)
    ts = ctrl.ts_s
    fb = ctrl.feedback
    # feedback part with inputs [y_k, u_k (applied voltage)]: s_{k+1} = A s + By y + Bu u,
    # V_fb = Cf s + Dy y
    if isinstance(fb, TunerPi):
        Af = np.array([[1.0]])
        By = np.array([[-fb.kits]])
        Bu = np.zeros((1, 1))
        Cf = np.array([[1.0]])
        Dy = -fb.kp
    elif isinstance(fb, TunerAdrc):
        k = np.array([[fb.kc_rad_s / fb.b0_hz_per_s_v, 1.0 / fb.b0_hz_per_s_v]])
        ad, bd = fb.a_d, fb.b_d          # b_d columns: [V, detuning]
        Af = np.zeros((3, 3))
        Af[:2, :2] = ad
        Af[:2, 2] = bd[:, 0]
        By = np.zeros((3, 1))
        By[:2, 0] = bd[:, 1]
        Bu = np.zeros((3, 1))
        Bu[2, 0] = 1.0
        Cf = -k @ Af[:2, :]
        Dy = float(-(k @ bd[:, 1:2])[0, 0])
    elif hasattr(fb, 'lti'):         # the delay-aware laws (delayed ADRC, Smith predictor)
        Af, By, Bu, Cf, Dy = fb.lti()
    else:  # open loop
        Af = np.zeros((0, 0))
        By = np.zeros((0, 1))
        Bu = np.zeros((0, 1))
        Cf = np.zeros((1, 0))
        Dy = 0.0
    ff = ctrl.feedforward
    if ff is not None and hasattr(ff, 'lti'):
        # a feedforward that also sees the applied voltage (the Kalman canceller): one more
        # part of the law, V = Cf s + Ck q + (Dy + Dk) y
        Ak, Byk, Buk, Ck, Dk = ff.lti()
        ns, nk = Af.shape[0], Ak.shape[0]
        A2 = np.zeros((ns + nk, ns + nk))
        A2[:ns, :ns], A2[ns:, ns:] = Af, Ak
        Af, By, Bu = A2, np.vstack([By, Byk]), np.vstack([Bu, Buk])
        Cf, Dy = np.hstack([Cf, Ck]), Dy + Dk
        ff = None
    if ff is not None:
        mu = ff.gain * 2 * math.pi * ff.line_hz * ff.ts_s / ff.path_gain_hz_per_v
        f_ss = aff_equivalent(mu, ff.path_phase_rad, 2 * math.pi * ff.line_hz, ff.ts_s)
        Aw, Bw, Cw, Dw = (np.asarray(f_ss.A), np.asarray(f_ss.B), np.asarray(f_ss.C),
                          float(np.asarray(f_ss.D)[0, 0]))
    else:
        Aw, Bw, Cw, Dw = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 0.0
    ns, nw = Af.shape[0], Aw.shape[0]
    # u = Cf s + Cw w + (Dy + Dw) y
    A = np.zeros((ns + nw, ns + nw))
    A[:ns, :ns] = Af + Bu @ Cf
    A[:ns, ns:] = Bu @ Cw
    A[ns:, ns:] = Aw
    B = np.vstack([By + Bu * (Dy + Dw), Bw])
    C = np.hstack([Cf, Cw])
    D = np.array([[Dy + Dw]])
    return ct.ss(A, B, C, D, ts, inputs=['detuning_hz'], outputs=['piezo_v'])

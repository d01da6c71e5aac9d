"""Tests of the RF field controllers (llrf_controller), each against an independent reference.

The cavity model used here is written in this file: the exact discretisation of the baseband
equation dV/dt = (-w_half + j dw) V + B0 (u + d) with a piecewise-constant drive.
"""
import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import freqz, lfilter

import llrf_controller
from llrf_controller.adrc import RfAdrc, rf_eso_matrices
from llrf_controller.pi import IqPiController
from virtual_cavity.control.eq1 import eq1_frequency_response
from llrf_controller.setpoint import Setpoint
from llrf_controller.params import LlrfParams

TS_S = 1e-5
W_HALF = math.pi * 1.3e9 / 2e7          # 204.2 rad/s, QL = 2e7
B0 = 5e9                                 # V/s per drive unit
SETPOINT_V = 9e6


def simulate(ctrl, n, dist=0.0, dist_on=0, dw_rad_s=0.0, b0_plant=B0):
    """Closed loop with the exact-ZOH first-order cavity; returns field and drive arrays."""
    p = complex(-W_HALF, dw_rad_s)
    a = complex(np.exp(p * TS_S))
    b = complex(b0_plant * (a - 1.0) / p)
    ctrl.reset()
    v = 0j
    fields = np.empty(n, dtype=complex)
    drives = np.empty(n, dtype=complex)
    for k in range(n):
        u_i, u_q = ctrl.step(k * TS_S, v.real, v.imag)
        u = complex(u_i, u_q)
        fields[k] = v
        drives[k] = u
        v = a * v + b * (u + (dist if k >= dist_on else 0.0))
    return fields, drives


# --------------------------------------------------------------------------- the RF PI (Eq. 1)
def test_iq_pi_equals_eq1_lfilter():
    """The production RF PI (the compiled kernel) is Eq. 1 on each channel's error r - y."""
    kp, ki, ts = 2e-6, 5e-3, TS_S
    rng = np.random.default_rng(0)
    y = rng.normal(scale=1e6, size=(3000, 2))
    ctrl = IqPiController(kp, ki, ts, Setpoint(SETPOINT_V, 30.0))
    ctrl.reset()
    u = np.array([ctrl.step(k * ts, float(yi), float(yq)) for k, (yi, yq) in enumerate(y)])
    r = SETPOINT_V * np.exp(1j * math.radians(30.0))
    # g(z) = Kp + Ki Ts/(z - 1) = (Kp z + Ki Ts - Kp)/(z - 1), in powers of z^-1
    for ch, (rc, yc) in enumerate(((r.real, y[:, 0]), (r.imag, y[:, 1]))):
        ref = lfilter([kp, ki * ts - kp], [1.0, -1.0], rc - yc)
        np.testing.assert_allclose(u[:, ch], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_iq_pi_integrator_uses_past_errors_only():
    ctrl = IqPiController(kp=2.0, ki=10.0, ts_s=0.1, setpoint=Setpoint(1.0, 0.0))
    ctrl.reset()
    assert ctrl.step(0.0, 0.0, 0.0)[0] == 2.0     # x_0 = 0: no integral action yet at k = 0
    assert ctrl.step(0.1, 1.0, 0.0)[0] == 1.0     # x_1 = Ki Ts e_0, e_1 = 0
    assert ctrl.step(0.2, 1.0, 0.0)[0] == 1.0


def test_eq1_frequency_response_matches_freqz():
    f = np.array([1.0, 80.0, 350.0, 2000.0])
    _, h = freqz([0.55, 20.0 * 1e-4 - 0.55], [1.0, -1.0], worN=f, fs=1e4)
    np.testing.assert_allclose(eq1_frequency_response(0.55, 20.0, 1e-4, f), h, rtol=1e-12)
    assert eq1_frequency_response(0.55, 20.0, 1e-4, 80.0) == pytest.approx(h[1], rel=1e-12)
    with pytest.raises(ValueError, match='ts_s'):
        eq1_frequency_response(0.55, 20.0, 0.0, 80.0)


def test_iq_pi_clamped_does_not_wind_up():
    """Saturated in amplitude from the first sample: the integrators never grow outward."""
    ctrl = IqPiController(kp=1.0, ki=100.0, ts_s=0.01, setpoint=Setpoint(5.0, 0.0),
                          drive_limit=2.0)
    ctrl.reset()
    for k in range(100):
        assert ctrl.step(0.01 * k, 0.0, 0.0) == pytest.approx((2.0, 0.0), abs=1e-12)
    assert ctrl.integrators == (0.0, 0.0)
    assert ctrl.step(1.0, 6.0, 0.0)[0] == pytest.approx(-1.0)


# --------------------------------------------------------------------------- set point
def test_setpoint_ramp_and_phase():
    r = Setpoint(9e6, 30.0, 1e-3)
    assert r(-1e-6) == (0.0, 0.0)
    assert r(0.0) == (0.0, 0.0)
    i, q = r(0.25e-3)
    assert complex(i, q) == pytest.approx(0.25 * 9e6 * np.exp(1j * np.pi / 6), rel=1e-12)
    i, q = r(2e-3)
    assert complex(i, q) == pytest.approx(9e6 * np.exp(1j * np.pi / 6), rel=1e-12)
    assert Setpoint(9e6, 0.0, 0.0)(0.0) == (9e6, 0.0)


# --------------------------------------------------------------------------- RF ESO
def test_rf_eso_gains_are_the_papers():
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm='adrc'), TS_S, B0)
    assert ctrl.l1 == pytest.approx(12000.0 * math.pi, rel=1e-12)          # l11 = l22
    assert ctrl.l2 == pytest.approx(36e6 * math.pi ** 2, rel=1e-12)        # l31 = l42
    a_o = ctrl.a_o
    assert a_o[0, 0] == a_o[1, 1] == -ctrl.l1
    assert a_o[2, 0] == a_o[3, 1] == -ctrl.l2
    assert a_o[0, 1] == a_o[1, 0] == a_o[2, 1] == a_o[3, 0] == 0.0         # l12 = l21 = l32 = l41 = 0


def test_rf_eso_continuous_and_discrete_poles():
    w_o = 2 * math.pi * 3000.0
    a_o, b_o = rf_eso_matrices(3000.0, B0)
    # characteristic polynomial (s + w_o)^4 (robust for the repeated pole)
    np.testing.assert_allclose(np.poly(a_o), np.poly([-w_o] * 4), rtol=1e-9)
    np.testing.assert_allclose(np.linalg.eigvals(a_o), -w_o, rtol=1e-5)
    ctrl = RfAdrc([6283.2, 0.0, 0.0, 6283.2], 3000.0, B0, TS_S, Setpoint(9e6))
    z_o = math.exp(-w_o * TS_S)
    np.testing.assert_allclose(np.poly(ctrl.a_d), np.poly([z_o] * 4), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.linalg.eigvals(ctrl.a_d)), z_o, rtol=1e-5)
    # exact ZOH, computed here independently with the augmented matrix exponential
    m = np.zeros((8, 8))
    m[:4, :4] = a_o * TS_S
    m[:4, 4:] = b_o * TS_S
    e = expm(m)
    np.testing.assert_allclose(ctrl.a_d, e[:4, :4], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(ctrl.b_d, e[:4, 4:], rtol=1e-10, atol=1e-12 * np.abs(e[:4, 4:]).max())


# --------------------------------------------------------------------------- closed loops
@pytest.mark.parametrize('algorithm', ['pi', 'adrc'])
def test_closed_loop_tracks_9mv(algorithm):
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm=algorithm), TS_S, B0)
    fields, drives = simulate(ctrl, 1000)
    k5ms = 500
    err = np.abs(fields[k5ms:] - SETPOINT_V) / SETPOINT_V
    assert err.max() < 1e-4
    assert isinstance(drives[0].real, float)
    u_i, u_q = ctrl.step(0.0, 0.0, 0.0)
    assert type(u_i) is float and type(u_q) is float


@pytest.mark.parametrize('algorithm', ['pi', 'adrc'])
def test_closed_loop_rejects_constant_disturbance(algorithm):
    # a constant beam-like drive offset of 0.1 drive units (27 % of the 0.37 needed at 9 MV)
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm=algorithm), TS_S, B0)
    fields, _ = simulate(ctrl, 1500, dist=0.1 * np.exp(0.7j), dist_on=500)
    err = np.abs(fields - SETPOINT_V) / SETPOINT_V
    assert err[500:].max() > 1e-3                 # the disturbance is felt ...
    assert err[1000:].max() < 1e-4                # ... and rejected 5 ms later


@pytest.mark.parametrize('algorithm', ['pi', 'adrc'])
def test_closed_loop_detuned_cavity_with_phase(algorithm):
    params = LlrfParams(algorithm=algorithm, setpoint_phase_deg=40.0)
    ctrl = llrf_controller.make_controller(params, TS_S, B0)
    fields, _ = simulate(ctrl, 1000, dw_rad_s=2 * math.pi * 50.0)   # 50 Hz detuning
    target = SETPOINT_V * np.exp(1j * math.radians(40.0))
    assert np.abs(fields[500:] - target).max() / SETPOINT_V < 1e-4


@pytest.mark.parametrize('algorithm', ['pi', 'adrc'])
def test_drive_limit_and_anti_windup(algorithm):
    params = LlrfParams(algorithm=algorithm, drive_limit=0.5)
    ctrl = llrf_controller.make_controller(params, TS_S, B0)
    fields, drives = simulate(ctrl, 2000)
    assert np.abs(drives).max() <= 0.5 * (1 + 1e-12)
    assert np.abs(drives[:100]).min() == pytest.approx(0.5)    # filling is drive-limited
    # no windup: a plain clipped PI overshoots by 32 % here; with anti-windup < 0.1 %
    assert np.abs(fields).max() < SETPOINT_V * 1.001
    assert np.abs(fields[1500:] - SETPOINT_V).max() / SETPOINT_V < 1e-4


def test_adrc_b0_override_and_mismatch():
    # the controller's B0 from params overrides the plant value passed in
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm='adrc', b0_per_s=2.5e9), TS_S, B0)
    assert ctrl.b0_per_s == 2.5e9
    fields, _ = simulate(ctrl, 1000)          # plant B0 is 2x the model's
    assert np.abs(fields[500:] - SETPOINT_V).max() / SETPOINT_V < 1e-4


@pytest.mark.parametrize('plant_over_model', [0.5, 10.0, 30.0])
def test_adrc_current_form_robust_to_plant_gain(plant_over_model):
    # current-measurement ESO: stable up to a plant B0 ~66x the model's (the predictive,
    # one-sample-delayed form loses stability near 7x, llrf_controller/adrc.py)
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm='adrc'), TS_S, B0)
    fields, _ = simulate(ctrl, 1000, b0_plant=B0 * plant_over_model)
    assert np.abs(fields[500:] - SETPOINT_V).max() / SETPOINT_V < 1e-4


def _closed_loop_radius(ctrl, plant_over_model, form):
    """Spectral radius of cavity + ESO + law, built here from the controller's A_d, B_d."""
    a = math.exp(-W_HALF * TS_S)
    b = plant_over_model * B0 * (1 - a) / W_HALF
    kp = np.array(ctrl.kp_rad_s).reshape(2, 2)
    k = np.hstack([kp, np.eye(2)]) / ctrl.b0_per_s           # u = -k x_hat (r = 0)
    ad, by, bu = ctrl.a_d, ctrl.b_d[:, :2], ctrl.b_d[:, 2:]
    eye, z = np.eye(2), np.zeros
    if form == 'current':       # z = [V_k, x_hat_{k-1}, u_{k-1}]
        x = np.hstack([by, ad, bu])
        u = -k @ x
        m = np.vstack([np.hstack([a * eye, z((2, 6))]) + b * u, x, u])
    else:                       # predictive: z = [V_k, x_hat_k]
        m = np.block([[a * eye, -b * k], [by, ad - bu @ k]])
    return np.abs(np.linalg.eigvals(m)).max()


def test_adrc_observer_form_decision():
    ctrl = llrf_controller.make_controller(LlrfParams(algorithm='adrc'), TS_S, B0)
    # the implemented form is the 'current' one: its linear model reproduces the simulation
    assert _closed_loop_radius(ctrl, 1.0, 'current') < 0.95
    assert _closed_loop_radius(ctrl, 1.0, 'predictive') < 0.95
    assert _closed_loop_radius(ctrl, 30.0, 'current') < 1.0
    assert _closed_loop_radius(ctrl, 10.0, 'predictive') > 1.0     # unstable at 10x
    assert _closed_loop_radius(ctrl, 70.0, 'current') > 1.0
    fields, _ = simulate(ctrl, 400, b0_plant=70.0 * B0)
    assert np.abs(fields[-1]) > 100 * SETPOINT_V                   # ... and so is the simulation


def test_setpoint_ramp_in_the_loop():
    params = LlrfParams(algorithm='adrc', setpoint_ramp_s=2e-3,
                        setpoint_ramp_shape='linear')
    ctrl = llrf_controller.make_controller(params, TS_S, B0)
    fields, _ = simulate(ctrl, 600)
    # on the ramp at 1 ms, lagging by the closed-loop time constant 1/Kp (type-1 loop)
    slope_v_s = SETPOINT_V / 2e-3
    assert abs(fields[100]) == pytest.approx(slope_v_s * (1e-3 - 1.0 / 6283.2), rel=0.02)
    assert np.abs(fields[500:] - SETPOINT_V).max() / SETPOINT_V < 1e-4


def test_unknown_algorithm():
    with pytest.raises(ValueError):
        llrf_controller.make_controller(LlrfParams(algorithm='pid'), TS_S, B0)


def test_setpoint_cosine_ramp_is_smooth():
    r = Setpoint(9e6, 0.0, 1e-3, 'cosine')
    assert r(0.5e-3)[0] == pytest.approx(4.5e6)
    assert r(0.25e-3)[0] == pytest.approx(9e6 * (1 - math.cos(math.pi / 4)) / 2)
    # zero slope at both ends (finite differences)
    h = 1e-7
    assert abs(r(h)[0] - r(0.0)[0]) / h < 1e-3 * 9e6 / 1e-3
    assert abs(r(1e-3)[0] - r(1e-3 - h)[0]) / h < 1e-3 * 9e6 / 1e-3
    with pytest.raises(ValueError):
        Setpoint(9e6, 0.0, 1e-3, 'square')

"""The delay-aware tuner controllers (delayed-input ADRC, Smith predictor PI, Kalman canceller),
each against an independent construction with python-control (and scipy's expm), to 1e-10.

Every controller here is linear and time invariant inside its limits: the compiled step
(``TunerController.step``, the kernel of the in-process engine and of the tuner node) is
driven by a random detuning and compared with ``control.forced_response`` of the transfer
function assembled from the defining equations in this file, and the objects' own frequency
responses with python-control's.  The plant is a first-order path ``k w_c / (s + w_c)`` with a
fractional delay of 11.4 samples (the paper's 114 us), discretised here with scipy.
"""
import math

import control as ct
import numpy as np
import pytest
from scipy.linalg import expm

import tuner_controller
from tuner_controller import TunerPlantInfo
from tuner_controller.kalman import steady_state_gain
from tuner_controller.params import TunerParams
from virtual_cavity.sim.config import ConfigError, load_scenario

TS = 1e-5
K_HZ_PER_V = 4.0
CORNER_HZ = 177.3
WC = 2 * math.pi * CORNER_HZ
DELAY_S = 114e-6
D_WHOLE, D_FRAC = 11, 0.4
LINE_HZ = 80.0
RTOL = 1e-10


def response(f_hz, delay_s=DELAY_S):
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    return K_HZ_PER_V * WC / (s + WC) * np.exp(-s * delay_s)


def info(delay_s=DELAY_S):
    return TunerPlantInfo(b_hf_hz_per_s_v=K_HZ_PER_V * WC, path_response=lambda f: response(f, delay_s),
                          ts_plant_s=TS, delay_s=delay_s, static_hz_per_v=K_HZ_PER_V,
                          corner_hz=CORNER_HZ)


def make(delay_s=DELAY_S, **kw):
    params = TunerParams(**{"v_min": -1e9, "v_max": 1e9, **kw})
    return tuner_controller.make_controller(params, TS, info(delay_s))


def run(ctrl, y):
    ctrl.reset()
    return np.array([ctrl.step(k * TS, float(v)) for k, v in enumerate(y)])


def gamma(a, b, t):
    """(e^{A t}, int_0^t e^{A s} ds B) by scipy's expm of the augmented matrix."""
    n, m = a.shape[0], b.shape[1]
    blk = np.zeros((n + m, n + m))
    blk[:n, :n], blk[:n, n:] = a * t, b * t
    e = expm(blk)
    return e[:n, :n], e[:n, n:]


def delay(n):
    return ct.ss(ct.tf([1.0], [1.0] + [0.0] * n, TS)) if n else ct.ss([], [], [], [[1.0]], TS)


def model_delayed():
    """The first-order model with the 11.4-sample delay (modified z-transform), python-control."""
    a1, b1 = np.array([[-WC]]), np.array([[K_HZ_PER_V * WC]])
    phi_l, g_l = gamma(a1, b1, (1 - D_FRAC) * TS)
    _, g_e = gamma(a1, b1, D_FRAC * TS)
    g_a, g_b = float(phi_l[0, 0] * g_e[0, 0]), float(g_l[0, 0])
    a = math.exp(-WC * TS)
    # x_{k+1} = a x_k + g_a V[k-d-1] + g_b V[k-d]: (g_b z^-1 + g_a z^-2) z^-d / (1 - a z^-1)
    core = ct.ss(ct.tf([g_b, g_a], [1.0, -a], TS))
    return core * delay(D_WHOLE + 1)


def model_undelayed():
    return ct.ss(ct.c2d(ct.tf([K_HZ_PER_V * WC], [1.0, WC]), TS, 'zoh'))


def pi_neg(kp, ki):
    """-g(z) of the paper's Eq. 1 (V = -g e... on e = -detuning): kp + ki Ts / (z - 1)."""
    return ct.ss(ct.tf([-kp, -(ki * TS - kp)], [1.0, -1.0], TS))


def compare(ctrl, sys, n=3000, seed=1):
    rng = np.random.default_rng(seed)
    y = rng.normal(scale=3.0, size=n)
    got = run(ctrl, y)
    ref = ct.forced_response(sys, T=np.arange(n) * TS, U=y).outputs
    np.testing.assert_allclose(got, ref, rtol=0, atol=RTOL * np.max(np.abs(ref)))
    assert np.max(np.abs(ref)) > 0.01                 # not a trivially small answer
    return got


FREQS = np.array([1.0, 20.0, 80.0, 171.7, 350.0, 930.0, 4000.0])


def compare_frequency(ctrl, sys):
    """The object's (c_y, c_u): V = c_y y + c_u V, so V / y = c_y / (1 - c_u)."""
    ours = []
    for f in FREQS:
        c_y, c_u = ctrl.feedback.frequency_response(f)
        ours.append(c_y / (1.0 - c_u))
    ref = np.array([complex(sys(np.exp(2j * np.pi * f * TS))) for f in FREQS])
    np.testing.assert_allclose(np.array(ours), ref, rtol=RTOL)


# --------------------------------------------------------------------------- delayed ADRC
def delayed_adrc_reference(kc, fo, b0, frac=D_FRAC, whole=D_WHOLE):
    w = 2 * math.pi * fo
    l1, l2 = 2 * w, w * w
    a_o = np.array([[-l1, 1.0], [-l2, 0.0]])
    b_v = np.array([[b0], [0.0]])
    b_y = np.array([[l1], [l2]])
    phi, g_y = gamma(a_o, b_y, TS)
    phi_l, g_l = gamma(a_o, b_v, (1 - frac) * TS)
    _, g_e = gamma(a_o, b_v, frac * TS)
    b_e = phi_l @ g_e
    # w_k = x_hat_{k-1}; x_hat_k = phi w + g_y y + b_e V[k-2-d] + g_l V[k-1-d]
    bb = np.hstack([g_y, b_e, g_l])
    obs = ct.ss(phi, bb, phi, bb, TS)
    kvec = np.array([[kc / b0, 1.0 / b0]])
    g = ct.ss([], [], [], -kvec, TS) * obs             # V = -K x_hat: inputs [y, V_e, V_l]
    g_y_sys, g_e_sys, g_l_sys = g[0, 0], g[0, 1], g[0, 2]
    h = g_e_sys * delay(whole + 2) + g_l_sys * delay(whole + 1)
    return ct.feedback(ct.ss([], [], [], [[1.0]], TS), h, sign=1) * g_y_sys


@pytest.mark.parametrize('kc_hz,fo', [(50.0, 50.0), (2000.0, 200.0)])
def test_delayed_adrc_transfer_function(kc_hz, fo):
    ctrl = make(algorithm='dadrc', adrc_kc_rad_s=2 * math.pi * kc_hz, observer_pole_hz=fo)
    assert ctrl.feedback.split.whole == D_WHOLE
    assert ctrl.feedback.split.frac == pytest.approx(D_FRAC, abs=1e-9)
    ref = delayed_adrc_reference(2 * math.pi * kc_hz, fo, K_HZ_PER_V * WC)
    compare(ctrl, ref)
    compare_frequency(ctrl, ref)


def test_delayed_adrc_without_delay_is_the_adrc_bit_for_bit():
    y = np.random.default_rng(2).normal(scale=3.0, size=2000)
    a = run(make(0.0, algorithm='adrc'), y)
    b = run(make(0.0, algorithm='dadrc'), y)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(make(DELAY_S, algorithm='dadrc'), y))


# --------------------------------------------------------------------------- Smith predictor
@pytest.mark.parametrize('kp,ki', [(0.55, 20.0), (2.0, 400.0)])
def test_smith_pi_transfer_function(kp, ki):
    ctrl = make(algorithm='smith_pi', kp=kp, ki=ki)
    ref = ct.feedback(pi_neg(kp, ki), model_undelayed() - model_delayed(), sign=1)
    compare(ctrl, ref)
    compare_frequency(ctrl, ref)


def test_smith_pi_without_delay_is_the_pi_bit_for_bit():
    y = np.random.default_rng(3).normal(scale=3.0, size=2000)
    assert np.array_equal(run(make(0.0, algorithm='pi'), y), run(make(0.0, algorithm='smith_pi'), y))


def _closed_loop_peak(ctrl, n=20000):
    """Peak |detuning| of the last quarter after a 10 Hz step, on the exact first-order
    delayed plant (the controller's own model)."""
    a = math.exp(-WC * TS)
    ga = K_HZ_PER_V * (1 - math.exp(-WC * D_FRAC * TS)) * math.exp(-WC * (1 - D_FRAC) * TS)
    gb = K_HZ_PER_V * (1 - math.exp(-WC * (1 - D_FRAC) * TS))
    hist = [0.0] * (D_WHOLE + 2)
    ctrl.reset()
    p = 0.0
    out = []
    for k in range(n):
        y = p + 10.0
        v = ctrl.step(k * TS, y)
        hist.append(v)
        p = a * p + ga * hist[-D_WHOLE - 2] + gb * hist[-D_WHOLE - 1]
        out.append(y)
    return np.max(np.abs(out[3 * n // 4:]))


def test_smith_pi_keeps_a_gain_stable_that_the_delay_destabilises():
    # kp = 5 V/Hz: loop gain 20 on the 177 Hz path, crossover ~3.5 kHz where 114 us cost
    # 144 deg: the PI is unstable; the Smith predictor's characteristic equation has no delay
    assert _closed_loop_peak(make(algorithm='pi', kp=5.0, ki=400.0)) > 1e3
    assert _closed_loop_peak(make(algorithm="smith_pi", kp=5.0, ki=400.0)) < 1e-3


# --------------------------------------------------------------------------- Kalman canceller
def test_kalman_gain_is_the_steady_state_of_python_control():
    wt = 2 * math.pi * LINE_HZ * TS
    r = np.array([[math.cos(wt), -math.sin(wt)], [math.sin(wt), math.cos(wt)]])
    for q in (1e-8, 1e-6, 1e-3):
        _, p, _ = ct.dlqe(r, np.eye(2), np.array([[1.0, 0.0]]), q * np.eye(2), np.eye(1))
        k_ref = p[:, 0] / (p[0, 0] + 1.0)
        np.testing.assert_allclose(steady_state_gain(LINE_HZ, TS, q), k_ref, rtol=1e-9)


def kalman_reference(q, feedback=None):
    wt = 2 * math.pi * LINE_HZ * TS
    r = np.array([[math.cos(wt), -math.sin(wt)], [math.sin(wt), math.cos(wt)]])
    c = np.array([[1.0, 0.0]])
    _, p, _ = ct.dlqe(r, np.eye(2), c, q * np.eye(2), np.eye(1))
    kcol = p[:, :1] / (p[0, 0] + 1.0)
    f = (np.eye(2) - kcol @ c) @ r
    path = complex(response([LINE_HZ])[0]) * (1 - np.exp(-2j * np.pi * LINE_HZ * TS)) / (
        2j * np.pi * LINE_HZ * TS)
    o = -np.array([[path.real, path.imag]]) / abs(path) ** 2
    est = ct.ss(f, kcol, o @ f, o @ kcol, TS)        # v = E (y - m_d)
    if feedback is None:
        return ct.feedback(est, model_delayed(), sign=-1)
    # V = V_fb + v, V_fb = -g (y + (P_u - P_d) V) [Smith], v = E (y - P_d V)
    pu, pd = model_undelayed(), model_delayed()
    fwd = ct.parallel(feedback, est)                  # both see y
    inner = ct.parallel(feedback * (pu - pd), est * pd * -1.0)   # their answers to V
    return ct.feedback(ct.ss([], [], [], [[1.0]], TS), inner, sign=1) * fwd


@pytest.mark.parametrize('q', [1e-6, 1e-4])
def test_kalman_canceller_transfer_function(q):
    ctrl = make(algorithm='none', feedforward='kalman', kalman_q_ratio=q)
    compare(ctrl, kalman_reference(q))


def test_kalman_with_smith_pi_transfer_function():
    ctrl = make(algorithm='smith_pi', feedforward='kalman', kalman_q_ratio=1e-5)
    compare(ctrl, kalman_reference(1e-5, feedback=pi_neg(0.55, 20.0)))


def test_kalman_cancels_the_line_on_its_own_model():
    ctrl = make(algorithm='pi', feedforward='kalman', kalman_q_ratio=1e-6, v_min=-200, v_max=200)
    a = math.exp(-WC * TS)
    ga = K_HZ_PER_V * (1 - math.exp(-WC * D_FRAC * TS)) * math.exp(-WC * (1 - D_FRAC) * TS)
    gb = K_HZ_PER_V * (1 - math.exp(-WC * (1 - D_FRAC) * TS))
    n = 100000
    hist = [0.0] * (D_WHOLE + 2)
    p = 0.0
    det = np.empty(n)
    ctrl.reset()
    for k in range(n):
        t = k * TS
        y = p + 2.0 * math.sin(2 * math.pi * LINE_HZ * t + 0.3)
        det[k] = y
        hist.append(ctrl.step(t, y))
        p = a * p + ga * hist[-D_WHOLE - 2] + gb * hist[-D_WHOLE - 1]
    t = np.arange(n // 2, n) * TS
    line = 2 * abs(np.mean(det[n // 2:] * np.exp(-2j * np.pi * LINE_HZ * t)))
    assert 20 * math.log10(line / 2.0) < -60.0        # the PI alone leaves about -10 dB


# --------------------------------------------------------------------------- configuration
@pytest.mark.slow
def test_config_refuses_a_delay_beyond_the_history():
    with pytest.raises(ConfigError) as e:
        load_scenario(1, {'tuner_node.algorithm': 'dadrc', 'tuner_node.delay_source': 'value',
                          'tuner_node.delay_value_s': 0.01})
    assert e.value.key == 'tuner_node.delay_value_s'
    with pytest.raises(ConfigError) as e:
        load_scenario(1, {'tuner_node.delay_source': 'both'})
    assert e.value.key == 'tuner_node.delay_source' and 'plant, value' in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_scenario(1, {'tuner_node.kalman_q_ratio': 0.0})
    assert e.value.key == 'tuner_node.kalman_q_ratio'


# --------------------------------------------------------------------------- loop analysis
@pytest.mark.parametrize('tuner', [dict(algorithm='dadrc'), dict(algorithm='smith_pi'),
                                   dict(algorithm='smith_pi', feedforward='kalman')])
def test_loop_analysis_state_space_is_the_controller(tuner):
    """loop_analysis.feedback_law (the lti() forms) against the compiled step."""
    from virtual_cavity.analysis.loop_analysis import feedback_law
    from virtual_cavity.sim.engine import make_objects

    sc = load_scenario(1, {f'tuner_node.{k}': v for k, v in tuner.items()}
                       | {'tuner_node.enable_s': 0.0, 'tuner_node.v_min': -1e9,
                          'tuner_node.v_max': 1e9})
    sys = feedback_law(sc.tuner, sc.plant)
    ctrl = make_objects(sc)[2]
    compare(ctrl, sys)


# --------------------------------------------------------------------------- the tuner node
@pytest.mark.parametrize('tuner', [dict(algorithm='dadrc'), dict(algorithm='smith_pi',
                                                                   feedforward='kalman')])
def test_the_tuner_node_answers_as_the_in_process_engine(tuner):
    """tuner_node's compute (the node adapter, no ROS needed to build it) fed the detuning estimate of an
    in-process run answers that run's piezo commands bit for bit."""
    from tuner_controller import node
    from virtual_cavity.sim.engine import run_inprocess

    sc = load_scenario(1, {f'tuner_node.{k}': v for k, v in tuner.items()}
                       | {'tuner_node.enable_s': 0.0})
    ser = run_inprocess(sc, duration_s=0.02).series
    compute = node.build(sc)
    got = np.array([compute(k, float(x), 0.0, 0.0)[0]
                    for k, x in enumerate(ser.data['detuning_estimate_hz'])])
    assert np.array_equal(got, ser.data['piezo_v'])
    assert np.max(np.abs(got)) > 0.0

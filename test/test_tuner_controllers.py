"""Tests of the tuner controllers (tuner_controller), each against an independent reference.

The piezo plants used here are written in this file: a first-order quasi-static path
``K wc / (s + wc)`` with a whole-sample delay, discretised exactly, and a pure delayed gain.
"""
import cmath
import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import lfilter

import tuner_controller
from tuner_controller import TunerPlantInfo, feedforward_path
from tuner_controller.adrc import PAPER_B_HZ_PER_S_V, TunerAdrc
from tuner_controller.params import TunerParams

TS_S = 1e-5
K_HZ_PER_V = 4.0
CORNER_HZ = 177.3
WC = 2 * math.pi * CORNER_HZ
DELAY_SAMPLES = 11                       # 110 us, close to the paper's 114 us
LINE_HZ = 80.0


def first_order_response(f_hz, k=K_HZ_PER_V, delay_s=DELAY_SAMPLES * TS_S):
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    return k * WC / (s + WC) * np.exp(-s * delay_s)


def plant_info(ts_plant_s=TS_S, response=first_order_response, b_hf=K_HZ_PER_V * WC):
    return TunerPlantInfo(b_hf_hz_per_s_v=b_hf, path_response=response, ts_plant_s=ts_plant_s)


def simulate_first_order(ctrl, n, dist, rate_divider=1, delay_samples=DELAY_SAMPLES, ts=TS_S):
    """det_k = dist(t_k) + p_k, p' = -wc p + wc K V(t - delay), V held over each tuner period."""
    a = math.exp(-WC * ts)
    bk = K_HZ_PER_V * (1.0 - a)
    queue = [0.0] * delay_samples          # V of the last `delay_samples` plant samples
    ctrl.reset()
    p = 0.0
    v = 0.0
    det = np.empty(n)
    volts = np.empty(n)
    for k in range(n):
        t = k * ts
        d = p + dist(t)
        if k % rate_divider == 0:
            v = ctrl.step(t, d)
        det[k] = d
        volts[k] = v
        queue.append(v)
        p = a * p + bk * queue.pop(0)
    return det, volts


def line_amplitude(x, ts, f_hz=LINE_HZ, t0=0.0):
    t = t0 + np.arange(len(x)) * ts
    return 2.0 * abs(np.mean(x * np.exp(-2j * np.pi * f_hz * t)))


# --------------------------------------------------------------------------- PI
def test_tuner_pi_is_eq1_on_minus_detuning():
    params = TunerParams(algorithm='pi', v_min=-1e9, v_max=1e9)
    ctrl = tuner_controller.make_controller(params, TS_S, plant_info())
    rng = np.random.default_rng(1)
    det = rng.normal(scale=5.0, size=2000)
    v = np.array([ctrl.step(k * TS_S, float(x)) for k, x in enumerate(det)])
    ref = lfilter([0.55, 20.0 * TS_S - 0.55], [1.0, -1.0], -det)     # g(z) on e = 0 - detuning
    np.testing.assert_allclose(v, ref, rtol=1e-10, atol=1e-12)


def test_tuner_pi_sign_opposes_detuning():
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='pi'), TS_S, plant_info())
    v = ctrl.step(0.0, 10.0)
    assert type(v) is float and v == pytest.approx(-5.5)


def test_tuner_pi_rejects_step_disturbance():
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='pi'), TS_S, plant_info())
    n = 50000                                                     # 0.5 s
    det, volts = simulate_first_order(ctrl, n, lambda t: 10.0 if t >= 0.01 else 0.0)
    assert det[1000:1100].max() > 5.0                              # the step is felt
    assert abs(det[-1000:]).max() < 1e-3                            # zero steady-state error
    assert volts[-1] == pytest.approx(-10.0 / K_HZ_PER_V, rel=1e-3)


class _ClippedPiWithoutAntiWindup:
    """Reference for the windup test: Eq. 1 on -detuning, output clipped, always integrating."""

    def __init__(self, ts):
        self.kp, self.kits, self.x = 0.55, 20.0 * ts, 0.0

    def reset(self):
        self.x = 0.0

    def step(self, t, det):
        u = self.kp * -det + self.x           # Eq. 1: u_k = kp e_k + x_k, x_k+1 = x_k + ki ts e_k
        self.x += self.kits * -det
        return min(200.0, max(-200.0, u))


def test_tuner_pi_clips_at_v_max_without_windup():
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='pi'), TS_S, plant_info())
    n = 40000
    # -1000 Hz needs +250 V: beyond v_max = 200 V for 0.2 s, then the disturbance goes away
    dist = lambda t: -1000.0 if t < 0.2 else 0.0        # noqa: E731
    det, volts = simulate_first_order(ctrl, n, dist)
    assert volts.max() == 200.0
    assert np.all(volts[5000:20000] == 200.0)                      # held at the limit
    assert det[19000] == pytest.approx(-1000.0 + 200.0 * K_HZ_PER_V, abs=1e-6)
    # clamping leaves the integrator where the output just reaches the limit (here 90 V)
    assert 0.0 < ctrl.feedback.integrator_v <= 200.0
    det_wu, volts_wu = simulate_first_order(_ClippedPiWithoutAntiWindup(TS_S), n, dist)
    # without anti-windup the piezo stays at +200 V long after the release ...
    assert np.all(volts_wu[20000:21000] == 200.0)
    assert volts[20100] < 100.0
    # ... and the detuning recovers much later
    after = slice(21000, n)
    assert abs(det[after]).max() < 0.3 * abs(det_wu[after]).max()
    assert abs(det[-1]) < 1.0


# --------------------------------------------------------------------------- ADRC
def test_tuner_eso_gains_and_poles():
    w_o = 2 * math.pi * 50.0
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='adrc'), TS_S, plant_info())
    adrc = ctrl.feedback
    assert round(adrc.l1) == 628 and round(adrc.l2) == 98696          # the paper's numbers
    np.testing.assert_allclose(adrc.a_o, [[-adrc.l1, 1.0], [-adrc.l2, 0.0]])
    np.testing.assert_allclose(adrc.b_o, [[K_HZ_PER_V * WC, adrc.l1], [0.0, adrc.l2]])
    np.testing.assert_allclose(np.poly(adrc.a_o), np.poly([-w_o, -w_o]), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvals(adrc.a_o), -w_o, rtol=1e-6)
    z_o = math.exp(-w_o * TS_S)
    np.testing.assert_allclose(np.poly(adrc.a_d), np.poly([z_o, z_o]), rtol=1e-12)
    m = np.zeros((4, 4))
    m[:2, :2] = adrc.a_o * TS_S
    m[:2, 2:] = adrc.b_o * TS_S
    e = expm(m)
    np.testing.assert_allclose(adrc.a_d, e[:2, :2], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(adrc.b_d, e[:2, 2:], rtol=1e-10, atol=1e-15)


def test_tuner_adrc_b0_sources():
    info = plant_info(b_hf=1234.0)
    make = tuner_controller.make_controller
    assert make(TunerParams(algorithm='adrc', b0_source='plant'), TS_S, info) \
        .feedback.b0_hz_per_s_v == 1234.0
    b_paper = make(TunerParams(algorithm='adrc', b0_source='paper'), TS_S, info).feedback
    assert b_paper.b0_hz_per_s_v == pytest.approx(28000.0 / (2 * math.pi), rel=1e-4)
    assert PAPER_B_HZ_PER_S_V == pytest.approx(1.0 / 3.5714e-5 / (2 * math.pi), rel=1e-12)
    b_value = make(TunerParams(algorithm='adrc', b0_source='value', b0_value_hz_per_s_v=99.0),
                   TS_S, info).feedback
    assert b_value.b0_hz_per_s_v == 99.0


def test_tuner_adrc_rejects_step_on_integrator_plant():
    # the ADRC's own model: d(det)/dt = b0 V + d_rate, plus a 10 Hz step offset on the output
    b0 = 4456.0
    adrc = TunerAdrc(kc_rad_s=314.16, observer_pole_hz=50.0, b0_hz_per_s_v=b0, ts_s=TS_S)
    x = 0.0
    v = 0.0
    det = []
    for k in range(30000):
        y = x + (10.0 if k >= 100 else 0.0)
        v = adrc.update(y)
        adrc.commit(v, v)
        det.append(y)
        x += b0 * v * TS_S + 50.0 * TS_S          # exact for a constant V; 50 Hz/s drift
    det = np.array(det)
    assert det[100:200].max() > 5.0
    assert abs(det[-1000:]).max() < 1e-3


def test_tuner_adrc_closed_loop_first_order_plant():
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='adrc'), TS_S, plant_info())
    # ESO at 50 Hz on a quasi-static (not integrating) path: the slowest mode is ~45 ms
    det, _ = simulate_first_order(ctrl, 60000, lambda t: 10.0 if t >= 0.01 else 0.0)
    assert det[1000:1100].max() > 5.0
    assert abs(det[-1000:]).max() < 1e-3


def test_tuner_none_is_open_loop():
    ctrl = tuner_controller.make_controller(TunerParams(algorithm='none'), TS_S, plant_info())
    assert all(ctrl.step(k * TS_S, 100.0) == 0.0 for k in range(10))


# --------------------------------------------------------------------------- AFF
def _aff_alone(path_gain, delay_samples, ts, n, **aff_kw):
    """AFF only, against det_k = d_k + g v_{k-D}, an 80 Hz, 2 Hz disturbance."""
    def response(f_hz):
        return path_gain * np.exp(-2j * np.pi * np.asarray(f_hz) * delay_samples * ts)
    params = TunerParams(algorithm='none', feedforward='aff', **aff_kw)
    ctrl = tuner_controller.make_controller(params, ts, plant_info(ts, response))
    queue = [0.0] * delay_samples
    det = np.empty(n)
    for k in range(n):
        t = k * ts
        d = 2.0 * math.sin(2 * math.pi * LINE_HZ * t + 0.3) + path_gain * queue.pop(0)
        det[k] = d
        queue.append(ctrl.step(t, d))
    return det, ctrl


AFF_TS = 1e-4
AFF_DELAY = 40                                # 4 ms: -115 deg at 80 Hz


@pytest.mark.parametrize('aff_kw', [
    dict(aff_path_auto=True),
    dict(aff_path_auto=False, aff_path_gain_hz_per_v=3.0,
         aff_path_phase_deg=-360.0 * LINE_HZ * AFF_DELAY * AFF_TS),
], ids=['auto', 'manual'])
def test_aff_alone_cancels_80hz_line(aff_kw):
    n = 10000                                                        # 1 s at 10 kHz
    det, ctrl = _aff_alone(3.0, AFF_DELAY, AFF_TS, n, aff_gain=0.1, **aff_kw)
    first_period = line_amplitude(det[:125], AFF_TS)
    after = line_amplitude(det[-2500:], AFF_TS, t0=(n - 2500) * AFF_TS)   # last 20 periods
    assert first_period > 1.5
    assert 20 * math.log10(after / 2.0) < -20.0                      # > 20 dB below the line
    assert 20 * math.log10(after / 2.0) < -60.0                      # in fact it is exact


def test_aff_time_constant_is_2_over_gain_w0():
    g = 0.1
    tau = 2.0 / (g * 2 * math.pi * LINE_HZ)                           # 40 ms
    det, _ = _aff_alone(3.0, 1, AFF_TS, 2000, aff_gain=g)
    k = int(round(tau / AFF_TS))
    one_tau = line_amplitude(det[k - 62:k + 63], AFF_TS, t0=(k - 62) * AFF_TS)   # one period
    assert one_tau / 2.0 == pytest.approx(math.exp(-1.0), abs=0.02)


@pytest.mark.parametrize('phase_deg', [0.0, -360.0 * LINE_HZ * AFF_DELAY * AFF_TS + 180.0],
                         ids=['unfiltered', 'wrong_sign'])
def test_aff_with_wrong_path_phase_diverges(phase_deg):
    det, ctrl = _aff_alone(3.0, AFF_DELAY, AFF_TS, 10000, aff_gain=0.1, aff_path_auto=False,
                           aff_path_gain_hz_per_v=3.0, aff_path_phase_deg=phase_deg)
    after = line_amplitude(det[-2500:], AFF_TS, t0=7500 * AFF_TS)
    assert after > 10 * 2.0                                          # grown, not cancelled
    assert math.hypot(ctrl.feedforward.a1, ctrl.feedforward.a2) <= 200.0 + 1e-9  # clamped


@pytest.mark.slow
@pytest.mark.parametrize('algorithm', ['pi', 'adrc'])
def test_aff_with_feedback_cancels_line_with_rate_divider(algorithm):
    # plant at 10 us, tuner every 10 samples (100 us): the path seen by the AFF is closed-loop
    ts = 10 * TS_S
    params_fb = TunerParams(algorithm=algorithm)
    params_ff = TunerParams(algorithm=algorithm, feedforward='aff', aff_gain=0.1)
    dist = lambda t: 2.0 * math.sin(2 * math.pi * LINE_HZ * t) + 0.5   # noqa: E731
    n = 100000
    det_fb, _ = simulate_first_order(
        tuner_controller.make_controller(params_fb, ts, plant_info()), n, dist, rate_divider=10)
    det_ff, _ = simulate_first_order(
        tuner_controller.make_controller(params_ff, ts, plant_info()), n, dist, rate_divider=10)
    tail = slice(n - 25000, n)
    fb = line_amplitude(det_fb[tail], TS_S, t0=(n - 25000) * TS_S)
    ff = line_amplitude(det_ff[tail], TS_S, t0=(n - 25000) * TS_S)
    assert fb > 0.1
    assert 20 * math.log10(ff / fb) < -20.0


@pytest.mark.parametrize('algorithm', ['pi', 'adrc', 'none'])
def test_feedforward_path_matches_simulated_closed_loop(algorithm):
    # inject a fixed 80 Hz voltage through the AFF (gain 0, preset weight) and measure the path
    params = TunerParams(algorithm=algorithm, feedforward='aff', aff_gain=0.0)
    ctrl = tuner_controller.make_controller(params, TS_S, plant_info())
    predicted = ctrl.aff_path_hz_per_v
    ctrl.reset()
    ff = ctrl.feedforward
    ff.reset = lambda: None                    # keep the preset weight through simulate's reset
    ff.a1 = 1.0                                # v_ff = 1 V * sin(w0 t)
    n = 50000
    det, _ = simulate_first_order(ctrl, n, lambda t: 0.0)
    tail = slice(n - 25000, n)                 # 20 periods, transients gone
    t = np.arange(n)[tail] * TS_S
    measured = np.mean(det[tail] * np.exp(-2j * np.pi * LINE_HZ * t)) / \
        np.mean(np.sin(2 * np.pi * LINE_HZ * t) * np.exp(-2j * np.pi * LINE_HZ * t))
    assert abs(measured) == pytest.approx(abs(predicted), rel=1e-3)
    assert abs(math.degrees(cmath.phase(measured / predicted))) < 0.05


def test_feedforward_path_open_loop_is_held_plant():
    g = feedforward_path(80.0, 1e-3, first_order_response)
    zoh = (1 - cmath.exp(-2j * math.pi * 80.0 * 1e-3)) / (2j * math.pi * 80.0 * 1e-3)
    assert g == pytest.approx(complex(first_order_response([80.0])[0]) * zoh, rel=1e-12)


# --------------------------------------------------------------------------- factory checks
def test_factory_rejects_bad_input():
    make = tuner_controller.make_controller
    with pytest.raises(ValueError):
        make(TunerParams(algorithm='pid'), TS_S, plant_info())
    with pytest.raises(ValueError):
        make(TunerParams(feedforward='lms'), TS_S, plant_info())
    with pytest.raises(ValueError):
        make(TunerParams(), 1.5 * TS_S, plant_info())          # not a multiple of the plant Ts
    with pytest.raises(ValueError):
        make(TunerParams(algorithm='adrc'), TS_S, plant_info(b_hf=0.0))

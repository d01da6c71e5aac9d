"""The RF effects of a cavity expert's plant: the amplifier (AM/AM curve, latency), beam loading,
the Q-slope and the quench with the LLRF's quench detector.

- the amplifier's output is its Rapp (and tanh) curve of the drive, the saturated power is the
  configured 3.8 kW, the latency delays the drive by whole samples;
- beam loading: the beam-induced voltage of the open-loop cavity against R_L I_b (steady state)
  and R_L I_b w_half / (w_half - i dw) (1 - e^{a t}) (transient, exact for the ZOH step); the
  PI loop's field deviation after the beam step against the continuous second-order response;
  the ADRC's extended state sees the beam's forcing R_L w_half I_b;
- Q-slope and quench: the wall loss of the field-dependent Q0, the energy balance through a
  quench with the Q0 in force, the quench detected within the stated time of its onset, and
  no false trip in the scenarios, the beam run and the paper's step filling.
"""
import cmath
import dataclasses
import math

import numpy as np
import pytest

import llrf_controller
from llrf_controller import quench as qd
from virtual_cavity.model import cavity as cav
from virtual_cavity.model import stepcore as core
from virtual_cavity.model.amplifier import Amplifier
from virtual_cavity.model.params import AmplifierParams, PlantParams
from virtual_cavity.model.plant import Plant
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import make_objects, run_inprocess

from test_plant import quiet_plant

#: the stated bound of the detection time: within 1 ms of the quench onset (the Q0 collapse
#: time of the scenario); measured 560 us
DETECTION_BOUND_S = 1.0e-3


# ---- amplifier ------------------------------------------------------------------------------

@pytest.mark.parametrize('p_smooth', [2.0, 1.0, 0.0])
def test_amplifier_output_is_its_am_am_curve(p_smooth):
    """Forward power of a steady drive = P_sat x^2 / (1 + x^(2p))^(1/p) (Rapp) or
    P_sat tanh(x)^2 (p = 0), x = |u| / u_sat, u_sat the drive whose forward wave carries P_sat."""
    base = quiet_plant()
    amp = AmplifierParams(bandwidth_hz=0.0, saturation_power_w=3800.0, rapp_smoothness=p_smooth,
                          latency_samples=0)
    p = dataclasses.replace(base, amplifier=amp)
    c = cav.constants(p.electrical)
    u_sat = math.sqrt(3800.0 * c.r_over_q_linac_ohm * c.q_ext) / c.forward_v_per_drive
    assert u_sat == pytest.approx(cav.saturation_drive(amp, c), rel=1e-15)
    fw = 1.0 / (c.r_over_q_linac_ohm * c.q_ext)
    for x in (0.05, 0.3, 0.55, 1.0, 1.7, 4.0, 50.0):
        plant = Plant(p)
        u = x * u_sat * cmath.exp(0.7j)
        plant.step(u, 0.0)
        s = plant.sample()
        got = fw * abs(s.forward) ** 2
        want = (3800.0 * x * x / (1.0 + x ** (2 * p_smooth)) ** (1.0 / p_smooth) if p_smooth
                else 3800.0 * math.tanh(x) ** 2)
        assert got == pytest.approx(want, rel=1e-12), x
        assert cmath.phase(s.forward) == pytest.approx(0.7, abs=1e-12)   # the phase is kept
    # input-referred at the drive u = 0.368 of the CW operating point (1.13 kW), p = 2: 4.1 %
    # power compression (0.18 dB); output-referred (0.368 out): 4.5 %, test_doc_numbers.py
    if p_smooth == 2.0:
        x = 0.3679 / u_sat
        assert 1.0 / (1.0 + x ** 4) ** 0.5 == pytest.approx(0.959, abs=0.002)


def test_amplifier_latency_delays_the_drive_by_whole_samples():
    p = dataclasses.replace(quiet_plant(), amplifier=AmplifierParams(
        bandwidth_hz=0.0, saturation_power_w=0.0, latency_samples=3))
    plant = Plant(p)
    seen = []
    for k in range(8):
        plant.step(0.1 * (k + 1), 0.0)
        seen.append(plant.sample().drive)
    assert seen == [0, 0, 0, 0.1, 0.2, 0.30000000000000004, 0.4, 0.5]


@pytest.mark.slow
def test_amplifier_is_delay_then_low_pass_then_rapp():
    """The one amplifier kernel, run by Amplifier: a random drive through 2 samples of latency,
    a 50 kHz first-order low pass (y_k = a y_k-1 + (1 - a) x_k-2, a = exp(-2 pi B Ts)) and the
    Rapp curve (p = 2), against that recursion written here in complex arithmetic (1e-13)."""
    ts, lat, bw, sat, p_smooth = 1e-5, 2, 5e4, 0.4, 2.0
    amp = Amplifier(AmplifierParams(bandwidth_hz=bw, saturation=sat, rapp_smoothness=p_smooth,
                                    latency_samples=lat), ts)
    rng = np.random.default_rng(3)
    x = rng.normal(scale=0.5, size=400) + 1j * rng.normal(scale=0.5, size=400)
    got = np.array([amp.push(complex(v)) for v in x])
    a = math.exp(-2 * math.pi * bw * ts)
    y, want = 0j, []
    for k in range(len(x)):
        y = a * y + (1 - a) * (x[k - lat] if k >= lat else 0j)
        want.append(y / (1 + (abs(y) / sat) ** (2 * p_smooth)) ** (1 / (2 * p_smooth)))
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    assert got[:lat].tolist() == [0j] * lat
    amp.reset()
    assert amp.push(1.0 + 0j) == 0j                              # reset empties the FIFO


@pytest.mark.slow
def test_default_plant_has_the_documented_amplifier():
    a = PlantParams().amplifier
    assert (a.saturation_power_w, a.rapp_smoothness, a.latency_samples, a.bandwidth_hz) == \
        (3800.0, 2.0, 1, 1.0e6)
    # the paper's scenarios keep the ideal amplifier (the paper's reading)
    for n in (1, 2, 3, 4, 5):
        b = load_scenario(n).plant.amplifier
        assert (b.saturation_power_w, b.saturation, b.latency_samples, b.bandwidth_hz) == (0, 0, 0, 0)


# ---- beam loading ---------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize('detuning_hz', [0.0, 20.0])
def test_beam_loading_against_r_l_i_b(detuning_hz):
    """Empty cavity, no drive, a 0.1 mA beam on crest switched on at t0: V(t) = V_b (1 - e^{a t})
    with V_b = R_L I_b w_half / (w_half - i 2 pi df), = R_L I_b on resonance; to 1e-9."""
    p = quiet_plant(detuning_hz)
    i_dc = 1e-4
    t_on = 1e-3
    p = dataclasses.replace(p, beam=dataclasses.replace(p.beam, current_a=i_dc, on_s=t_on,
                                                        phase_deg=180.0))
    plant = Plant(p)
    c = plant.consts
    i_b = 2 * i_dc * cmath.exp(1j * math.pi)
    a = complex(-c.w_half_rad_s, 2 * math.pi * detuning_hz)
    v_b = c.r_l_ohm * i_b * c.w_half_rad_s / -a
    if detuning_hz == 0.0:
        assert v_b == pytest.approx(c.r_l_ohm * i_b, rel=1e-12)
        assert abs(v_b) == pytest.approx(1.8e6, rel=1e-12)           # 9e9 Ohm x 0.2 mA
    worst = 0.0
    n = 60000                                                         # 0.6 s: 120 decay times
    k_on = round(t_on / p.ts_s)
    for k in range(n):
        plant.step(0.0, 0.0)
        t = (plant.k - k_on) * p.ts_s
        want = v_b * (1 - cmath.exp(a * t)) if plant.k > k_on else 0j
        worst = max(worst, abs(plant.probe - want))
    assert worst <= 1e-9 * abs(v_b)
    assert abs(plant.probe - v_b) <= 1e-9 * abs(v_b)


def _beam_loop(algorithm: str, n: int = 6000):
    """Quiet plant, ideal amplifier, at 9 MV in steady state with its controller; beam (0.1 mA,
    on crest) on at step 1000.  Returns (field deviation V - r [V] per step from the beam step,
    the ADRC's f_hat [V/s] per step or None, beam forcing D [V/s], plant constants)."""
    p = quiet_plant()
    p = dataclasses.replace(p, beam=dataclasses.replace(p.beam, current_a=1e-4, on_s=0.02,
                                                        phase_deg=180.0))
    sc = load_scenario(2 if algorithm == 'adrc' else 1)
    sc = dataclasses.replace(sc, plant=p, llrf=dataclasses.replace(sc.llrf, setpoint_ramp_s=0.0))
    plant = Plant(p)
    ctrl = llrf_controller.make_controller(sc.llrf, p.ts_s, plant.b0_per_s, plant=p)
    c = plant.consts
    dev = np.zeros(n, complex)
    f_hat = np.zeros(n, complex)
    k_beam = 2000
    for k in range(k_beam + n):
        s = plant.sample()
        d = ctrl.step(s.t_s, s.probe.real, s.probe.imag)
        if k >= k_beam:
            dev[k - k_beam] = s.probe - 9e6
            if algorithm == 'adrc':
                f_hat[k - k_beam] = complex(*ctrl.x_hat[2:4])
        plant.step(complex(*d), 0.0)
    D = c.beam_gain_per_s * 2e-4 * cmath.exp(1j * math.pi)
    return dev, (f_hat if algorithm == 'adrc' else None), D, c, sc


@pytest.mark.slow
def test_pi_rejects_the_beam_step_as_the_loop_analysis_predicts():
    """PI, on resonance, ideal amplifier: the field deviation x_k = V_k - r after the beam step
    D = R_L w_half I_b (from step 0 of ``dev``) against (a) the exact discrete closed loop in
    closed form, s_k = (I - M^k) (I - M)^-1 b with s = (x, integrator offset), M = [[e - g B0 Kp,
    g B0], [-Ki Ts, 1]], b = (g D, 0), e = exp(-w_half Ts), g = (1 - e) / w_half: to 1e-9 of the
    peak; (b) the continuous loop, x(t) = D (e^{p1 t} - e^{p2 t}) / (p1 - p2), p1,2 the roots
    of s^2 + (w_half + Kp B0) s + Ki B0: within 5 % of the peak (the sampling, w_n Ts = 0.05;
    measured 3.2 %).  Peak 27 kV (0.3 % of 9 MV) at 0.19 ms."""
    dev, _, D, c, sc = _beam_loop('pi')
    kp, ki, ts = sc.llrf.kp, sc.llrf.ki, 1e-5
    b0, wh = c.b0_per_s, c.w_half_rad_s
    e = math.exp(-wh * ts)
    g = (1 - e) / wh
    M = np.array([[e - g * b0 * kp, g * b0], [-ki * ts, 1.0]])
    b = np.array([g * D.real, 0.0])
    lam, vec = np.linalg.eig(M)
    s_inf = np.linalg.solve(np.eye(2) - M, b)
    k = np.arange(len(dev))
    mk = np.einsum('ij,kj,jl->kil', vec, lam[None, :] ** k[:, None], np.linalg.inv(vec))
    exact = (s_inf[None, :] - np.einsum('kij,j->ki', mk, s_inf))[:, 0].real
    peak = np.max(np.abs(exact))
    assert 2e4 < peak < 3e4
    assert np.max(np.abs(dev.real - exact)) <= 1e-9 * peak
    assert np.max(np.abs(dev.imag)) <= 1e-9 * peak              # on crest, on resonance
    p1, p2 = np.roots([1.0, wh + kp * b0, ki * b0])
    t = k * ts
    cont = (D * (np.exp(p1 * t) - np.exp(p2 * t)) / (p1 - p2)).real
    assert np.max(np.abs(dev.real - cont)) <= 0.05 * peak
    assert abs(dev[-1]) < 1e-3 * peak                           # the integrator removes it


@pytest.mark.slow
def test_adrc_extended_state_sees_the_beam_and_rejects_it_faster():
    """The ADRC's f_hat steps by the beam forcing R_L w_half I_b (to 1 %): its extended state
    sees the beam as a disturbance; its field deviation has half the PI's integral (measured
    7.5 against 14.7 V s) and is back within 1e-4 of the set point sooner (0.75 against
    1.26 ms)."""
    dev, f_hat, D, _, _ = _beam_loop('adrc')
    assert abs((f_hat[-1] - f_hat[0]) - D) <= 0.01 * abs(D)
    dev_pi, _, _, _, _ = _beam_loop('pi')
    iae = np.sum(np.abs(dev)) * 1e-5
    iae_pi = np.sum(np.abs(dev_pi)) * 1e-5
    assert iae < 0.6 * iae_pi

    def recovered(x):
        k = np.flatnonzero(np.abs(x) > 1e-4 * 9e6)
        return (k[-1] + 1) * 1e-5
    assert recovered(dev) < 0.7 * recovered(dev_pi)


def test_beam_scenario_forward_power_step():
    """scenario_beam: 1.13 kW before the beam, (1 + R_L I_b / V)^2 = 1.44 x that with it
    (on crest, on resonance), back after; the field held within 1e-3 outside the switching."""
    sc = load_scenario('scenario_beam')
    r = run_inprocess(sc)
    assert r.status == 'completed'
    c = cav.constants(sc.plant.electrical)
    fw = 1.0 / (c.r_over_q_linac_ohm * c.q_ext)
    d = r.series.data
    pf = fw * np.abs(d['forward']) ** 2
    k = {t: int(round(t / sc.plant.ts_s)) for t in (0.39, 0.6, 0.95)}
    p0 = pf[k[0.39] - 500:k[0.39]].mean()
    p_beam = pf[k[0.6] - 500:k[0.6]].mean()
    ratio = (1 + c.r_l_ohm * 2e-4 / 9e6) ** 2
    assert ratio == pytest.approx(1.44, rel=1e-9)
    assert p_beam / p0 == pytest.approx(ratio, rel=0.01)
    assert pf[k[0.95] - 500:k[0.95]].mean() == pytest.approx(p0, rel=0.01)
    for t in (0.39, 0.6, 0.95):
        assert abs(abs(d['probe'][k[t]]) / 9e6 - 1) < 1e-3


# ---- Q-slope, quench, detector -------------------------------------------------------------

def test_q_slope_wall_loss():
    """1/Q0(E) = (1/q0)(1 + (E/E_q)^2): at 9 MV (8.67 MV/m) and E_q = 20 MV/m the wall loss is
    1.8 W x (1 + 0.1880) and the plant's wall rate says so."""
    p = quiet_plant()
    p = dataclasses.replace(p, electrical=dataclasses.replace(p.electrical,
                                                              q0_slope_field_mv_m=20.0))
    plant = Plant(p)
    c = plant.consts
    u = 9e6 * c.w_half_rad_s / c.b0_per_s
    for _ in range(30000):
        plant.step(u, 0.0)
    e = abs(plant.probe) / 1.038 / 1e6
    w0 = plant.wall_rate_rad_s
    q0 = 2 * math.pi * 1.3e9 / (2 * w0)
    assert q0 == pytest.approx(5e10 / (1 + (e / 20.0) ** 2), rel=1e-6)
    wall = cav.powers_w(c, plant.probe, 0j, 1.3e9, q0=q0)['wall']
    assert wall == pytest.approx(abs(plant.probe) ** 2 / (900 * 5e10) * (1 + (e / 20) ** 2),
                                 rel=1e-9)


@pytest.mark.slow
def test_energy_balance_through_a_quench():
    """P_for - P_refl = P_wall + dW/dt at every sample through a quench (Q0 5e10 -> 1e7 in 1 ms,
    the stored energy going into the walls), with the Q0 in force over the step, to 1e-9 of the
    forward power; and the energy dumped into the walls after the drive is off equals the stored
    energy lost minus what leaves through the coupler."""
    p = quiet_plant()
    p = dataclasses.replace(p, quench=dataclasses.replace(p.quench, field_mv_m=8.0, dwell_s=5e-3,
                                                          time_s=1e-3, q0_quenched=1e7))
    plant = Plant(p)
    c = plant.consts
    w = 2 * math.pi * 1.3e9
    rq = c.r_over_q_linac_ohm
    u = 9e6 * c.w_half_rad_s / c.b0_per_s
    worst = p_max = 0.0
    e_wall = e_refl = 0.0
    w_off = None
    for k in range(60000):
        drive = u if k < 40000 else 0.0
        v_prev = plant.probe
        plant.step(drive, 0.0)
        s = plant.sample()
        w0 = plant.wall_rate_rad_s
        q0 = w / (2 * w0)
        pw = cav.powers_w(c, s.probe, s.forward, 1.3e9, q0=q0)
        w_half = w / (2 * c.q_ext) + w0
        dv = -w_half * s.probe + c.b0_per_s * s.drive
        dw_dt = 2 * (s.probe.conjugate() * dv).real / (w * rq)
        worst = max(worst, abs(pw['forward'] - pw['reflected'] - pw['wall'] - dw_dt))
        p_max = max(p_max, pw['forward'])
        if k >= 40000:
            if w_off is None:
                w_off = cav.powers_w(c, v_prev, 0j, 1.3e9)['stored_j']
            # exact energies over the step: |V|^2 decays as e^{-2 w_half t}
            v2 = abs(v_prev) ** 2
            integral = v2 * (1 - math.exp(-2 * w_half * p.ts_s)) / (2 * w_half)
            e_wall += integral / (rq * q0)
            e_refl += integral / (rq * c.q_ext)
    assert plant.quench_onset_s is not None and 0.005 < plant.quench_onset_s < 0.4
    assert worst <= 1e-9 * p_max
    w_end = abs(plant.probe) ** 2 / (w * rq)
    assert e_wall + e_refl == pytest.approx(w_off - w_end, rel=1e-9)
    # Q0 = 1e7 against Q_ext = 2e7: two thirds of the stored energy go into the walls
    assert e_wall / (w_off - w_end) == pytest.approx(2 / 3, rel=1e-3)


@pytest.mark.slow
def test_quench_is_detected_within_the_stated_time_and_reported():
    sc = load_scenario('scenario_quench')
    r = run_inprocess(sc)
    assert r.status == 'quench', r.reason
    q = r.quench
    assert q is not None and q['drive_off_s'] is not None
    assert 0.0 < q['detection_time_s'] <= DETECTION_BOUND_S
    assert 'quench at t = ' in r.reason and 'switched the drive off' in r.reason
    # the run stopped at the first divergence check after the drive went off (every 1 ms)
    assert q['drive_off_s'] <= r.stopped_at_s <= q['drive_off_s'] + 1e-3 + 1e-12
    d = r.series.data
    k_off = int(round(q['drive_off_s'] / sc.plant.ts_s))
    assert np.all(d['drive'][k_off:] == 0)          # switched off, and stays off
    assert np.all(d['drive'][k_off - 100:k_off] != 0)
    # the controller's trip time is the plant's drive-off time (both engines see the latter)
    plant, llrf, tuner = make_objects(sc)
    from test_stepcore import Wrapped
    r2 = run_inprocess(sc, llrf=Wrapped(llrf), tuner=Wrapped(tuner))
    assert qd.trip_time_s(llrf) == pytest.approx(q['drive_off_s'], abs=1e-12)
    assert r2.series.equal(r.series)
    from virtual_cavity.analysis.metrics import with_quench
    m = with_quench({}, q)
    assert m['quench_detection_time_s'] == q['detection_time_s']


def test_detector_forward_is_the_plants_forward_bit_for_bit():
    """The detector's forward wave (the controller's drive through its amplifier replica) is the
    plant's forward of the same sample, with the default amplifier (Rapp, 1 MHz, 1 sample)."""
    sc = load_scenario('scenario_beam')
    plant, llrf, tuner = make_objects(sc)
    for _ in range(3000):
        s = plant.sample()
        assert qd.forward_v(llrf) == s.forward
        d = llrf.step(s.t_s, s.probe.real, s.probe.imag)
        plant.step(complex(*d), tuner.step(s.t_s, s.detuning_hz))


@pytest.mark.slow
@pytest.mark.parametrize('name', ['1', '2', '3', '4', '5', 'scenario_beam'])
def test_no_false_trip(name):
    """No quench, no trip: the scenarios, the beam run and the paper's step filling (which asks
    2.7 MW of an ideal amplifier); the estimate stays at the nominal w_half within 1 % at the
    end (the beam's forcing accounted for)."""
    sc = load_scenario(name)
    for variant in ('run', 'fill'):
        if variant == 'fill':
            sc = dataclasses.replace(sc, llrf=dataclasses.replace(sc.llrf, setpoint_ramp_s=0.0),
                                     tuner=dataclasses.replace(sc.tuner, enable_s=0.0))
        plant, llrf, tuner = make_objects(sc)
        from test_stepcore import Wrapped
        r = run_inprocess(sc, 0.05 if variant == 'fill' else 0.5, llrf=Wrapped(llrf),
                          tuner=Wrapped(tuner))
        assert r.status == 'completed' and r.quench is None
        assert qd.trip_time_s(llrf) is None
        est, _ = qd.estimate_rad_s(llrf)
        assert est == pytest.approx(plant.consts.w_half_rad_s, rel=0.01), (name, variant)
    assert core.QUENCH == 5


def test_vcav_run_reports_the_quench(tmp_path):
    """`vcav run scenario_quench`: exit 0, metrics.json with status 'quench' (not 'unstable'),
    the reason, and the onset, drive-off and detection time in the metrics."""
    import json

    from virtual_cavity.cli import main
    out = tmp_path / 'q'
    code = main(['run', 'scenario_quench', '--engine', 'inprocess', '--out', str(out), '--quiet',
                 '--no-bag', '--no-figures', '--no-open-loop'])
    assert code == 0
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'quench' and 'quench detector switched the drive off' in doc['reason']
    m = doc['metrics']
    assert 0 < m['quench_detection_time_s'] <= DETECTION_BOUND_S
    assert m['quench_drive_off_s'] == pytest.approx(m['quench_onset_s'] + m['quench_detection_time_s'])
    assert m['forward_power_peak_w'] <= 3800.0 * (1 + 1e-9)


# ---- the study's figures of merit over the seeds (analysis.rf_effects) ------------------------

@pytest.mark.slow
def test_the_streamed_beam_numbers_are_those_of_the_whole_series():
    """rf_effects.beam_seed keeps only the start of its 10 s runs: its numbers against the same
    run's whole series (0.8 s: the beam on at 0.4 s and off at 0.7 s)."""
    from virtual_cavity.analysis import metrics as mx
    from virtual_cavity.analysis import rf_effects as R
    row = R.beam_seed('pi', 3, 0.8)
    sc = load_scenario('scenario_beam', {'llrf_node.algorithm': 'pi', '/**.run.seed': 3})
    ser = run_inprocess(sc, 0.8).series
    fw = R.forward_w_per_v2(sc)
    want = R.window_numbers(ser, sc, fw)
    for k in ('on', 'off'):
        for q, v in want[k].items():
            assert row[f'{k}.{q}'] == pytest.approx(v, rel=1e-12), (k, q)
    assert row['forward_w.with beam'] == pytest.approx(want['forward_w']['with beam'], rel=1e-12)
    assert row['forward_w.after'] == pytest.approx(
        np.mean(fw * np.abs(ser.forward[-R.AVERAGE_SAMPLES:]) ** 2), rel=1e-12)
    amp, ph = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
    w = ser.t_s >= 0.3 - 1e-12
    assert row['rms.amplitude'] == pytest.approx(np.sqrt(np.mean(amp[w] ** 2)), rel=1e-9)
    assert row['rms.phase_deg'] == pytest.approx(np.sqrt(np.mean(ph[w] ** 2)), rel=1e-9)
    assert row['status'] == 'completed' and 0 < row['on.amplitude_peak'] < 1e-2


def test_the_beam_figures_over_seeds_pair_pi_and_adrc_by_seed():
    from virtual_cavity.analysis import rf_effects as R
    from virtual_cavity.analysis import tuning as tu
    rng = np.random.default_rng(2)
    rows = []
    for alg, shift in (('adrc', 0.0), ('pi', 0.5e-3)):
        for s in range(1, 11):
            rows.append({'alg': alg, 'seed': 11 - s if alg == 'pi' else s, 'status': 'completed',
                         **{k: 3e-3 + shift + 1e-5 * rng.standard_normal()
                            for k, *_ in R.BEAM_FIGURES}})
    rows += [{'alg': 'quench', 'seed': s, 'status': 'quench', 'onset_s': 0.44,
              'detection_time_s': 560e-6} for s in range(1, 11)]
    fig = R.seed_figures(rows)
    key = 'on.amplitude_peak'
    by = {a: [r[key] for r in sorted((r for r in rows if r['alg'] == a), key=lambda r: r['seed'])]
          for a in ('adrc', 'pi')}
    assert fig['beam'][key]['pi_minus_adrc'] == tu.paired_difference(by['pi'], by['adrc'])
    assert fig['beam'][key]['pi'] == pytest.approx(tu.mean_sd(by['pi']))
    assert fig['quench']['detection_time_s'][0] == pytest.approx(560e-6)
    text = '\n'.join(R.report_lines(fig, {'pi': {'gain_margin_db': 26.1, 'phase_margin_deg': 74.3,
                                                 'admissible': True, 'reason': ''}},
                                    {'runs': 33, 'seeds': list(range(1, 11)), 'duration_s': 10.0,
                                     'wall_s': 240.0, 'workers': 2, 'f_hat_step': [1.19, -0.02]}))
    assert 'wall time 4.0 min' in text and 'RF PI 26.10 dB / 74.3 deg (passes)' in text

"""Plant physics against analytic results and independent computations."""
import cmath
import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from virtual_cavity.sim.config import load_scenario
from virtual_cavity.model.mechanics import Mechanics, piezo_frequency_response
from virtual_cavity.model.params import (AmplifierParams, MechanicsParams, MicrophonicsParams,
                                         PiezoParams, PlantParams)
from virtual_cavity.model.cavity import Cavity, powers_w
from virtual_cavity.model.plant import Plant


def quiet_plant(detuning_hz=0.0, ts_s=1e-5) -> PlantParams:
    """No Lorentz force, no microphonics, no piezo, no pre-tune, an ideal amplifier: a fixed
    detuning."""
    p = PlantParams(ts_s=ts_s)
    n = len(p.mechanics.omega_n_rad_s)
    mech = dataclasses.replace(p.mechanics, lorentz_hz_per_mv_m2=[0.0] * n)
    el = dataclasses.replace(p.electrical, pretune_field_v=0.0, detuning_offset_hz=detuning_hz)
    mic = dataclasses.replace(p.microphonics, enabled=False)
    amp = AmplifierParams(bandwidth_hz=0.0, saturation_power_w=0.0, latency_samples=0)
    return dataclasses.replace(p, mechanics=mech, electrical=el, microphonics=mic, amplifier=amp)


@pytest.mark.slow
@pytest.mark.parametrize('detuning_hz', [0.0, 25.0, -80.0])
def test_open_loop_filling_matches_analytic(detuning_hz):
    p = quiet_plant(detuning_hz)
    plant = Plant(p)
    c = plant.consts
    u = 0.3 + 0.1j
    a = complex(-c.w_half_rad_s, 2 * math.pi * detuning_hz)
    v_ss = -c.b0_per_s * u / a
    for k in range(1, 3001):
        plant.step(u, 0.0)
        if k in (10, 100, 1000, 3000):
            t = k * p.ts_s
            expected = v_ss * (1 - cmath.exp(a * t))
            got = plant.sample().probe
            assert abs(got - expected) <= 1e-9 * abs(v_ss)
            assert abs(cmath.phase(got) - cmath.phase(expected)) < 1e-9
    # detuned steady state |V| = |V0| / sqrt(1 + (dw / w_half)^2)
    v0 = c.b0_per_s * abs(u) / c.w_half_rad_s
    dw = 2 * math.pi * detuning_hz
    assert abs(Cavity(p.electrical, p.ts_s).steady_state(detuning_hz, u)) == pytest.approx(
        v0 / math.sqrt(1 + (dw / c.w_half_rad_s) ** 2), rel=1e-12)
    for _ in range(60000):  # 0.6 s = 120 time constants
        plant.step(u, 0.0)
    assert abs(plant.sample().probe) == pytest.approx(v0 / math.sqrt(1 + (dw / c.w_half_rad_s) ** 2),
                                                      rel=1e-9)


@pytest.mark.slow
def test_forward_and_reflected_on_resonance():
    p = quiet_plant(0.0)
    plant = Plant(p)
    u = 0.37
    for _ in range(100000):
        plant.step(u, 0.0)
    s = plant.sample()
    beta = p.electrical.q0 / (1.0 / (1.0 / p.electrical.ql - 1.0 / p.electrical.q0))
    # steady state on resonance: V = 2 beta / (1 + beta) V_for, V_refl = (beta - 1)/(beta + 1) V_for
    assert abs(s.probe) == pytest.approx(2 * beta / (1 + beta) * abs(s.forward), rel=1e-9)
    assert abs(s.reflected) == pytest.approx((beta - 1) / (beta + 1) * abs(s.forward), rel=1e-9)
    assert s.reflected == pytest.approx(s.probe - s.forward)


@pytest.mark.slow
@pytest.mark.parametrize('detuning_hz,beam_a', [(0.0, 0.0), (40.0, 0.0), (0.0, 1e-4),
                                                (-25.0, 2e-4)])
def test_energy_balance_with_finite_q0(detuning_hz, beam_a):
    """P_for - P_refl = P_wall + P_beam + dW/dt at every sample, to 1e-9 of the forward power:
    the forward wave carries the wall loss of a finite Q0 (1.8 W at 9 MV) and the beam power."""
    p = quiet_plant(detuning_hz)
    p = dataclasses.replace(p, beam=dataclasses.replace(p.beam, current_a=beam_a, on_s=2e-3,
                                                        phase_deg=160.0))
    plant = Plant(p)
    c = plant.consts
    f_rf = p.electrical.f_rf_hz
    w = 2 * math.pi * f_rf
    worst, p_max = 0.0, 0.0
    for k in range(8000):
        u = 0.37 * (1.0 if k < 5000 else 0.5) * cmath.exp(0.3j * (k > 6000))
        plant.step(u, 0.0)
        s = plant.sample()
        t_prev = (plant.k - 1) * p.ts_s          # drive, detuning, beam held over [t_k-1, t_k)
        ib = (2 * beam_a * cmath.exp(1j * math.radians(160.0))
              if beam_a and t_prev >= p.beam.on_s else 0j)
        pw = powers_w(c, s.probe, s.forward, f_rf, ib)
        # dW/dt from the envelope equation at t_k- (the rotation does not change |V|^2)
        dv = -c.w_half_rad_s * s.probe + c.b0_per_s * s.drive + c.beam_gain_per_s * ib
        dw_dt = 2 * (s.probe.conjugate() * dv).real / (w * c.r_over_q_linac_ohm)
        worst = max(worst, abs(pw['forward'] - pw['reflected'] - pw['wall'] - pw['beam'] - dw_dt))
        p_max = max(p_max, pw['forward'])
    assert worst <= 1e-9 * p_max, (worst, p_max)
    # and the wall loss is the one of Q0 (1.8 W at 9 MV with R/Q = 900 Ohm, Q0 = 5e10)
    assert powers_w(c, 9e6 + 0j, 0j, f_rf)['wall'] == pytest.approx(1.8, rel=1e-12)


def test_static_lfd_at_9mv_is_minus_sum_of_couplings_times_e2():
    p = load_scenario(1).plant
    e = 9e6 / p.electrical.length_m / 1e6
    expected = -sum(p.mechanics.lorentz_hz_per_mv_m2) * e ** 2
    assert expected == pytest.approx(-600.0, abs=1.0)  # the calibration target
    mech = Mechanics(p.mechanics, p.piezo, p.ts_s, 0.0)
    # discrete fixed point of S = A S + G u for a constant E^2, through the model's own matrices
    u = np.array([e ** 2, 0.0, 0.0])
    s_star = np.linalg.solve(np.eye(mech.size) - mech.A, mech.G @ u)
    assert (mech.C @ s_star)[0] == pytest.approx(expected, rel=1e-9)
    assert Plant(p).pretune_hz == pytest.approx(-expected, rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize('mode', [0, 1, 2, 3])
def test_mode_rings_at_its_frequency_with_its_damping(mode):
    base = MechanicsParams()
    w, z = base.omega_n_rad_s[mode], base.damping_ratio[mode]
    mp = MechanicsParams(omega_n_rad_s=[w], damping_ratio=[z], lorentz_hz_per_mv_m2=[0.0],
                         piezo_hz_per_v=[1.0], microphonics_weight=[0.0])
    pz = PiezoParams(delay_s=0.0, static_hz_per_v=0.0)
    ts = 1e-5
    mech = Mechanics(mp, pz, ts, 0.0)
    n = int(3.0 / (z * w) / ts)  # three decay times
    x = np.empty(n)
    for k in range(n):
        mech.step(0.0, 1.0, 1.0)
        x[k] = mech.parts()[2]
    r = x - 1.0  # around the static response 1 Hz/V * 1 V
    # damped frequency from the upward zero crossings
    up = np.flatnonzero((r[:-1] < 0) & (r[1:] >= 0))
    t_up = (up + (-r[up] / (r[up + 1] - r[up]))) * ts
    wd = 2 * math.pi / np.mean(np.diff(t_up))
    assert wd == pytest.approx(w * math.sqrt(1 - z * z), rel=1e-3)
    # damping from the envelope decay between maxima one second apart (log decrement)
    peaks = signal.find_peaks(r)[0]
    a0, a1 = r[peaks[2]], r[peaks[-3]]
    dt = (peaks[-3] - peaks[2]) * ts
    assert math.log(a0 / a1) / dt == pytest.approx(z * w, rel=2e-2)


def test_fractional_delay_is_exact():
    """A 11.4-sample delay equals the continuous response shifted by 114 us."""
    mp = MechanicsParams(omega_n_rad_s=[1000.0], damping_ratio=[0.05], lorentz_hz_per_mv_m2=[0.0],
                         piezo_hz_per_v=[1.0], microphonics_weight=[0.0])
    ts = 1e-5
    pz = PiezoParams(delay_s=114e-6, static_hz_per_v=0.0)
    from virtual_cavity.model.piezo import PiezoActuator
    mech, act = Mechanics(mp, pz, ts, 0.0), PiezoActuator(pz, ts)
    out = []
    for k in range(200):
        ve, vl = act.push(1.0)  # unit step at t = 0
        mech.step(0.0, ve, vl)
        out.append(mech.parts()[2])
    # continuous step response of the mode, delayed by 114 us, sampled at (k+1) Ts
    w, z = 1000.0, 0.05
    wd = w * math.sqrt(1 - z * z)
    t = (np.arange(200) + 1) * ts - 114e-6
    tc = np.clip(t, 0, None)
    y = 1 - np.exp(-z * w * tc) * (np.cos(wd * tc) + z / math.sqrt(1 - z * z) * np.sin(wd * tc))
    y[t <= 0] = 0.0
    assert np.max(np.abs(np.array(out) - y)) < 1e-9


@pytest.mark.slow
def test_microphonics_rms_open_loop():
    """Open-loop random detuning has the configured RMS (long run, 4 modes at Ts = 1e-4 s)."""
    base = MechanicsParams()
    mp = MechanicsParams(omega_n_rad_s=base.omega_n_rad_s[:4], damping_ratio=base.damping_ratio[:4],
                         lorentz_hz_per_mv_m2=[0.0] * 4, piezo_hz_per_v=[0.0] * 4,
                         microphonics_weight=[1.0] * 4)
    ts = 1e-4
    mech = Mechanics(mp, PiezoParams(static_hz_per_v=0.0), ts, 1.7)
    from virtual_cavity.model.microphonics import Microphonics
    mic = Microphonics(MicrophonicsParams(line_amplitude_hz=0.0), mech.n_noise, ts, seed=3,
                       noise_map=mech.noise_input)
    n = 300000  # 30 s, about 20 decay times of the slowest mode
    x = np.empty(n)
    for k in range(n):
        mech.step(0.0, 0.0, 0.0, mic.next_input())
        x[k] = mech.parts()[1]
    x = x[20000:]
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(1.7, rel=0.12)
    assert abs(np.mean(x)) < 0.3
    # Gaussian: about 99.7 % within 3 sigma = 5.1 Hz, "within -5 .. 5 Hz"
    assert np.mean(np.abs(x) < 5.1) > 0.99


@pytest.mark.slow
def test_same_seed_same_series_different_seed_different():
    p = load_scenario(1).plant

    def run(seed):
        plant = Plant(p, seed=seed)
        out = []
        for _ in range(3000):
            plant.step(0.3, 1.0)
            out.append(plant.sample().microphonics_hz)
        return np.array(out)

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_piezo_frequency_response_static_gain():
    """At 0 Hz the path is the quasi-static gain plus the sum of the modal piezo couplings."""
    p = PlantParams()
    h0 = piezo_frequency_response(p.mechanics, p.piezo, [0.0])[0]
    assert h0.real == pytest.approx(p.piezo.static_hz_per_v + sum(p.mechanics.piezo_hz_per_v))
    assert abs(h0.imag) < 1e-12

"""``vcav calibrate``: the documented, re-runnable calibration of the paper's open parameters.

The paper (Jugo et al.) leaves several model parameters open.  The calibration rule of the
project (``../shared/reference/paper_notes.md``) is: fit the open parameters to the paper's
*open-loop* facts; a parameter that no open-loop fact fixes may be calibrated to exactly ONE
named closed-loop figure, and that claim's verdict is then "used for calibration".

Each step below states its target, its unknown and its method; :func:`calibrate` computes them
all from the packaged ``config/plant.yaml`` (or a given scenario) and compares with the values
in use.  Nothing is written to the configuration: a value that differs beyond its tolerance is
reported (exit status 1 with ``--check``).

1. **Lorentz couplings of the 16 unlisted modes** (open-loop fact: "about 600 Hz at 9 MV").
   The 4 listed modes give ``2.0 Hz/(MV/m)^2``; the static LFD ``-sum(KL) (V / L)^2`` must be
   -600 Hz at 9 MV over 1.038 m, so ``sum(KL) = 600 / (9 / 1.038)^2 = 7.982`` and each unlisted
   mode gets ``(7.982 - 2.0) / 16``.
2. **Microphonics force scale** (open-loop fact: RMS 1.7 Hz).  The per-mode force that makes the
   stationary open-loop random detuning 1.7 Hz RMS, from the discrete Lyapunov equation of each
   mode (:class:`virtual_cavity.model.mechanics.Mechanics`); checked here independently on the
   assembled discrete piezo/microphonics model (:func:`virtual_cavity.analysis.loop_analysis.open_loop_rms_hz`).
3. **Piezo high-frequency gain b** (stated parameter: the tuner ADRC's ``B0 = 3.5714e-5`` with a
   relative-order-one plant): ``b = 1 / B0`` rad/s^2 per V = ``1 / (2 pi B0)`` = 4456 Hz/s per V.
4. **Piezo quasi-static gain k (and corner f_c = b / (2 pi k))** - no open-loop fact fixes it.
   Calibrated to ONE closed-loop figure, the paper's "approximated bandwidth of 350 Hz" of the
   PI tuner loop, read as the crossover ``|L| = 1`` of the relative-order-one design loop
   ``L = g(z) b / (s + w_c) e^{-sD}`` with the paper's PI (Kp 0.55, Ki 20) and the 114 us delay.
   Consequence: the 350 Hz part of claim P3 is "used for calibration", not "reproduced".
5. **RF coupler ratio m (B0 = R_L w_half / m)** - a design assumption, not a paper figure: the
   paper's RF PI (Kp 2e-6, Ki 5e-3, Ts 1e-5) "designed using the first-order model of the cavity
   filling" is read as critically damped.  m is solved for damping 1 of the two dominant poles of
   the exact discrete closed loop (and of the continuous approximation
   ``s^2 + (w_half + Kp B0) s + Ki B0``); the margins of the resulting loop are reported.
6. **QL** is not calibrated: B0 does not depend on it (``R_L w_half = (R/Q)_c pi f_RF``), the
   damping only weakly; it stays an assumption (2e7, the CW TESLA literature), and the m of
   step 5 is shown for 1e7, 2e7 and 4e7.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import brentq

from virtual_cavity.analysis import loop_analysis as la
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.mechanics import Mechanics, piezo_hf_gain_hz_per_s_v
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.sim.config import load_scenario

#: the paper's figures used by the calibration
PAPER_LFD_HZ = 600.0           # "about 600 Hz" at the set point
PAPER_SETPOINT_V = 9.0e6
PAPER_MIC_RMS_HZ = 1.7
PAPER_TUNER_B0 = 3.5714e-5     # tuner ADRC B0 [s^2 V / rad], read as 1 / b
PAPER_BANDWIDTH_HZ = 350.0     # "approximated bandwidth of 350 Hz" (the ONE closed-loop figure)
N_LISTED_MODES = 4

#: tolerances within which a configured value counts as "equal to its calibration"
TOL = {'lorentz_rel': 1e-3, 'mic_rms_rel': 1e-6, 'b_rel': 1e-3, 'bandwidth_rel': 0.01,
       'rf_damping_abs': 0.05}


def lorentz_step(sc: Scenario) -> dict[str, object]:
    m = sc.plant.mechanics
    e_mv_m = PAPER_SETPOINT_V * 1e-6 / sc.plant.electrical.length_m
    total = PAPER_LFD_HZ / e_mv_m ** 2
    listed = float(sum(m.lorentz_hz_per_mv_m2[:N_LISTED_MODES]))
    n_extra = len(m.lorentz_hz_per_mv_m2) - N_LISTED_MODES
    each = (total - listed) / n_extra
    cfg = m.lorentz_hz_per_mv_m2[N_LISTED_MODES:]
    lfd_cfg = -float(sum(m.lorentz_hz_per_mv_m2)) * e_mv_m ** 2
    ok = all(abs(c - each) <= TOL['lorentz_rel'] * each for c in cfg)
    return {'target': f'static LFD -{PAPER_LFD_HZ:g} Hz at {PAPER_SETPOINT_V / 1e6:g} MV '
                      f'(E = {e_mv_m:.4f} MV/m)',
            'sum_hz_per_mv_m2': total, 'listed_sum_hz_per_mv_m2': listed,
            'calibrated_each_hz_per_mv_m2': each, 'config_each_hz_per_mv_m2': list(cfg),
            'config_static_lfd_hz': lfd_cfg, 'ok': ok}


def microphonics_step(sc: Scenario) -> dict[str, object]:
    p = sc.plant
    mech = Mechanics(p.mechanics, p.piezo, p.ts_s, p.microphonics.rms_hz)
    w = np.asarray(p.mechanics.microphonics_weight, float)
    share = mech.noise_scale ** 2 * mech.var_unit
    share = share / share.sum() if share.sum() > 0 else share
    rms_check = la.open_loop_rms_hz(p)
    f_modes = np.asarray(p.mechanics.omega_n_rad_s) / (2 * math.pi)
    return {'target': f'stationary open-loop random detuning RMS {PAPER_MIC_RMS_HZ} Hz',
            'config_rms_hz': p.microphonics.rms_hz,
            'force_scale_per_mode': [float(x) for x in mech.noise_scale[w > 0]],
            'modes': [int(i + 1) for i in np.flatnonzero(w > 0)],
            'mode_hz': [float(f_modes[i]) for i in np.flatnonzero(w > 0)],
            'variance_share': [float(share[i]) for i in np.flatnonzero(w > 0)],
            'stationary_rms_check_hz': rms_check,
            'ok': abs(p.microphonics.rms_hz - PAPER_MIC_RMS_HZ) <= TOL['mic_rms_rel'] * PAPER_MIC_RMS_HZ
            and abs(rms_check - p.microphonics.rms_hz) <= 1e-6 * p.microphonics.rms_hz}


def piezo_b_step(sc: Scenario) -> dict[str, object]:
    b = 1.0 / PAPER_TUNER_B0 / (2 * math.pi)
    cfg = piezo_hf_gain_hz_per_s_v(sc.plant.piezo)
    return {'target': f'tuner ADRC B0 = {PAPER_TUNER_B0:g} = 1 / b (b in rad/s^2 per V)',
            'calibrated_b_hz_per_s_v': b, 'calibrated_b_rad_s2_per_v': 1.0 / PAPER_TUNER_B0,
            'config_b_hz_per_s_v': cfg, 'ok': abs(cfg - b) <= TOL['b_rel'] * b}


def design_crossover_of(sc: Scenario, k_hz_per_v: float | None = None,
                        b_hz_per_s_v: float | None = None) -> float:
    """Crossover of the relative-order-one design loop for a static gain k at fixed b."""
    pz = sc.plant.piezo
    b = piezo_hf_gain_hz_per_s_v(pz) if b_hz_per_s_v is None else b_hz_per_s_v
    k = pz.static_hz_per_v if k_hz_per_v is None else k_hz_per_v
    fc = b / (2 * math.pi * k)
    f = la.design_crossover_hz(sc.tuner.kp, sc.tuner.ki, sc.plant.ts_s, b, fc,
                               sc.plant.piezo.delay_s)
    return 0.0 if math.isnan(f) else f   # |L| < 1 everywhere: no crossover


def piezo_k_step(sc: Scenario, bandwidth_hz: float = PAPER_BANDWIDTH_HZ) -> dict[str, object]:
    b = 1.0 / PAPER_TUNER_B0 / (2 * math.pi)
    # crossover rises monotonically with k (the corner falls) towards Kp b / (2 pi)
    f_inf = sc.tuner.kp * b / (2 * math.pi)
    g = lambda k: design_crossover_of(sc, k, b) - bandwidth_hz  # noqa: E731
    if not g(0.05) < 0 < g(1e4):
        raise ValueError(f'no static gain gives a {bandwidth_hz} Hz crossover with b = {b:.1f} '
                         f'Hz/s/V and Kp = {sc.tuner.kp} (range up to {f_inf:.1f} Hz)')
    k = brentq(g, 0.05, 1e4, xtol=1e-6)
    pz = sc.plant.piezo
    cfg_cross = design_crossover_of(sc)
    return {'target': f'PI tuner loop crossover {bandwidth_hz:g} Hz (relative-order-one design '
                      f'loop: Kp {sc.tuner.kp}, Ki {sc.tuner.ki}, delay {pz.delay_s * 1e6:g} us)',
            'claim': 'P3 (bandwidth part): verdict "used for calibration"',
            'calibrated_k_hz_per_v': k, 'calibrated_corner_hz': b / (2 * math.pi * k),
            'config_k_hz_per_v': pz.static_hz_per_v, 'config_corner_hz': pz.corner_hz,
            'config_design_crossover_hz': cfg_cross,
            'crossover_limit_k_to_inf_hz': f_inf,
            'ok': abs(cfg_cross - bandwidth_hz) <= TOL['bandwidth_rel'] * bandwidth_hz}


def rf_pair_damping(sc: Scenario, coupler_ratio: float | None = None,
                    ql: float | None = None) -> dict[str, float]:
    """Damping and natural frequency of the two dominant poles of the discrete RF PI loop."""
    el = sc.plant.electrical
    el = dataclasses.replace(el, coupler_ratio=coupler_ratio or el.coupler_ratio, ql=ql or el.ql)
    s2 = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, electrical=el),
                             llrf=dataclasses.replace(sc.llrf, algorithm='pi'))
    r = la.rf_loop(s2, 'pi')
    z = r.closed_poles()
    z = z[np.abs(z) > 1e-9]
    s = np.log(z.astype(complex)) / sc.plant.ts_s
    s = s[np.argsort(-s.real)][:2]
    wn = math.sqrt(abs(s[0] * s[1]))
    return {'damping': float(-(s[0] + s[1]).real / (2 * wn)), 'wn_rad_s': wn,
            'b0_per_s': r.b0_per_s}


def rf_m_step(sc: Scenario) -> dict[str, object]:
    el = sc.plant.electrical
    ll = sc.llrf

    def m_for(ql):
        return brentq(lambda m: rf_pair_damping(sc, m, ql)['damping'] - 1.0, 50.0, 5000.0,
                      xtol=1e-6)
    m_disc = m_for(el.ql)
    # continuous: (w_half + Kp B0) = 2 sqrt(Ki B0), larger root (the fast, well-damped one)
    wh = constants(el).w_half_rad_s
    x = (math.sqrt(ll.ki) + math.sqrt(ll.ki - ll.kp * wh)) / ll.kp
    b0_cont = x * x
    rlwh = constants(el).beam_gain_per_s
    cfg = rf_pair_damping(sc)
    sc_pi = dataclasses.replace(sc, llrf=dataclasses.replace(sc.llrf, algorithm='pi'))
    marg_pi = la.rf_loop(sc_pi, 'pi').summary()
    marg_adrc = la.rf_loop(sc_pi, 'adrc').summary()
    return {'target': 'RF PI (Kp 2e-6, Ki 5e-3, Ts 1e-5) critically damped (design assumption)',
            'calibrated_m_discrete': m_disc, 'calibrated_b0_discrete': rlwh / m_disc,
            'calibrated_m_continuous': rlwh / b0_cont, 'calibrated_b0_continuous': b0_cont,
            'm_for_ql': {f'{q:g}': m_for(q) for q in (1e7, 2e7, 4e7)},
            'config_m': el.coupler_ratio, 'config_b0': cfg['b0_per_s'],
            'config_damping': cfg['damping'], 'config_wn_rad_s': cfg['wn_rad_s'],
            'margins_pi': marg_pi, 'margins_adrc': marg_adrc,
            'ok': abs(cfg['damping'] - 1.0) <= TOL['rf_damping_abs']}


def calibrate(sc: Scenario | None = None) -> dict[str, dict[str, object]]:
    """All calibration steps for ``sc`` (default: the packaged plant with scenario 1's PI)."""
    sc = load_scenario(1) if sc is None else sc
    return {'lorentz': lorentz_step(sc), 'microphonics': microphonics_step(sc),
            'piezo_b': piezo_b_step(sc), 'piezo_k': piezo_k_step(sc), 'rf_m': rf_m_step(sc),
            'ql': {'target': 'none (assumption: CW TESLA literature 1e7 .. 4e7)',
                   'config_ql': sc.plant.electrical.ql, 'ok': True}}


def format_report(res: dict[str, dict[str, object]]) -> str:
    L, M, B, K, R = (res[k] for k in ('lorentz', 'microphonics', 'piezo_b', 'piezo_k', 'rf_m'))

    def ok(d):
        return 'ok' if d['ok'] else 'DIFFERS'
    cfg_each = L['config_each_hz_per_mv_m2']
    lines = [
        'calibration of the open parameters (config/plant.yaml against the paper\'s figures)',
        '',
        f"1. Lorentz couplings, modes 5-20 [{ok(L)}]: target {L['target']}",
        f"   sum = {L['sum_hz_per_mv_m2']:.4f} Hz/(MV/m)^2, listed modes {L['listed_sum_hz_per_mv_m2']:.2f}"
        f" -> {L['calibrated_each_hz_per_mv_m2']:.5f} each; config {min(cfg_each):.5f}..{max(cfg_each):.5f}"
        f" (static LFD {L['config_static_lfd_hz']:.2f} Hz)",
        f"2. microphonics scale [{ok(M)}]: target {M['target']}",
        f"   force scale {M['force_scale_per_mode'][0]:.5f} on modes {M['modes']} "
        f"({', '.join(f'{f:.1f}' for f in M['mode_hz'])} Hz); variance shares "
        f"{', '.join(f'{100 * s:.1f} %' for s in M['variance_share'])}; "
        f"stationary RMS check {M['stationary_rms_check_hz']:.6f} Hz",
        f"3. piezo high-frequency gain b [{ok(B)}]: target {B['target']}",
        f"   b = {B['calibrated_b_hz_per_s_v']:.2f} Hz/s/V ({B['calibrated_b_rad_s2_per_v']:.0f} "
        f"rad/s^2/V); config {B['config_b_hz_per_s_v']:.2f} Hz/s/V",
        f"4. piezo static gain k [{ok(K)}] (the ONE closed-loop figure; {K['claim']}):",
        f"   target {K['target']}",
        f"   k = {K['calibrated_k_hz_per_v']:.4f} Hz/V, corner {K['calibrated_corner_hz']:.2f} Hz; "
        f"config k = {K['config_k_hz_per_v']:g} Hz/V, corner {K['config_corner_hz']:g} Hz -> "
        f"crossover {K['config_design_crossover_hz']:.1f} Hz "
        f"(tolerance {100 * TOL['bandwidth_rel']:g} %; k -> inf: {K['crossover_limit_k_to_inf_hz']:.1f} Hz)",
        f"5. RF coupler ratio m [{ok(R)}]: target {R['target']}",
        f"   damping 1 at m = {R['calibrated_m_discrete']:.1f} (B0 = {R['calibrated_b0_discrete']:.4g} V/s, "
        f"exact discrete) / m = {R['calibrated_m_continuous']:.1f} (continuous approximation); "
        f"config m = {R['config_m']:g} (B0 = {R['config_b0']:.4g}): damping {R['config_damping']:.3f}, "
        f"w_n {R['config_wn_rad_s']:.0f} rad/s",
        "   m for damping 1 at QL = " + ', '.join(f'{q}: {v:.1f}' for q, v in R['m_for_ql'].items()),
        f"   RF PI margins: gain {R['margins_pi']['gain_margin_db_scan']:.1f} dB, phase "
        f"{R['margins_pi']['phase_margin_deg']:.1f} deg at {R['margins_pi']['gain_crossover_hz']:.0f} Hz, "
        f"delay margin {1e6 * R['margins_pi']['delay_margin_s']:.0f} us",
        f"   RF ADRC margins: gain {R['margins_adrc']['gain_margin_db_scan']:.1f} dB, phase "
        f"{R['margins_adrc']['phase_margin_deg']:.1f} deg at {R['margins_adrc']['gain_crossover_hz']:.0f} Hz, "
        f"delay margin {1e6 * R['margins_adrc']['delay_margin_s']:.0f} us",
        f"6. QL: not calibrated ({res['ql']['target']}); config {res['ql']['config_ql']:g}",
    ]
    return '\n'.join(lines)

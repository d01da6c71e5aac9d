"""The linearised RF loop on resonance: PI and ADRC loop gains, margins and closed-loop poles."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import control as ct
import numpy as np

import llrf_controller
from virtual_cavity.analysis.loop_analysis.frequency import default_grid, margins_from_response, ss_response
from virtual_cavity.analysis.loop_analysis.closing import close_loop, critical_gain_factor
from virtual_cavity.model.cavity import constants
from virtual_cavity.model.mechanics import zoh
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.model.plant import b0_per_s as plant_b0

# --------------------------------------------------------------------------------------------
# the RF loop


@dataclass
class RfLoop:
    """One I/Q channel of the RF loop on resonance: ``P(z)`` and the controller ``C_eq(z)``."""
    algorithm: str
    plant: ct.StateSpace
    controller: ct.StateSpace
    b0_per_s: float
    w_half_rad_s: float
    ts_s: float
    extra: dict[str, float] = field(default_factory=dict)

    def loop_gain(self, f_hz) -> np.ndarray:
        return -ss_response(self.controller, f_hz) * ss_response(self.plant, f_hz)

    def closed_poles(self) -> np.ndarray:
        cl = close_loop(self.plant, self.controller)
        return np.linalg.eigvals(np.asarray(cl.A))

    def summary(self) -> dict[str, float]:
        """Margins (python-control on the exact discrete response), dominant closed-loop pole."""
        f = default_grid(0.1, 0.5 / self.ts_s * 0.999, 8000)
        m = margins_from_response(f, self.loop_gain(f))
        # python-control directly on the (small) discrete LTI as a cross-check
        loop = ct.series(self.plant, -self.controller)
        gm, pm, sm, wpc, wgc, wms = ct.stability_margins(loop)
        m['pc_gain_margin_db'] = float(20 * math.log10(gm)) if gm and math.isfinite(gm) else math.inf
        m['pc_phase_margin_deg'] = float(pm)
        m['pc_gain_crossover_hz'] = float(wgc) / (2 * math.pi)
        z = self.closed_poles()
        z = z[np.abs(z) > 1e-12]
        s = np.log(z.astype(complex)) / self.ts_s
        i = int(np.argmax(np.abs(z)))
        m['spectral_radius'] = float(np.max(np.abs(z)))
        kc = critical_gain_factor(self.plant, self.controller)
        m['critical_gain_factor'] = kc
        m['gain_margin_db_scan'] = float(20 * math.log10(kc)) if 0 < kc < math.inf else kc
        m['dominant_pole_damping'] = float(-s[i].real / abs(s[i]))
        m['dominant_pole_wn_rad_s'] = float(abs(s[i]))
        # the pair that defines the transient: the least damped pole with |s| > 0
        zetas = -s.real / np.abs(s)
        j = int(np.argmin(zetas))
        m['least_damping'] = float(zetas[j])
        m['least_damped_wn_rad_s'] = float(abs(s[j]))
        if m['gain_crossover_hz'] > 0 and math.isfinite(m['phase_margin_deg']):
            m['delay_margin_s'] = float(math.radians(m['phase_margin_deg'])
                                        / (2 * math.pi * m['gain_crossover_hz']))
        m.update(self.extra)
        return m


def rf_loop(sc: Scenario, algorithm: str | None = None) -> RfLoop:
    """The RF loop of a scenario, one channel on resonance (``algorithm`` overrides the
    scenario's)."""

    p = sc.plant
    ts = p.ts_s
    cst = constants(p.electrical)
    b0, wh = cst.b0_per_s, cst.w_half_rad_s
    a_c = np.array([[-wh]])
    b_c = np.array([[b0]])
    phi, gam = zoh(a_c, b_c, ts)
    plant = ct.ss(phi, gam, [[1.0]], [[0.0]], ts)
    llrf = dataclasses.replace(sc.llrf, algorithm=algorithm or sc.llrf.algorithm)
    ctrl_obj = llrf_controller.make_controller(llrf, ts, plant_b0(p))
    extra = {}
    if llrf.algorithm == 'pi':
        kp, kits = ctrl_obj.kp, ctrl_obj.ki * ctrl_obj.ts_s
        ctrl = ct.ss([[1.0]], [[-kits]], [[1.0]], [[-kp]], ts)
        # continuous approximation: s^2 + (w_half + Kp B0) s + Ki B0
        wn = math.sqrt(llrf.ki * b0)
        extra['continuous_wn_rad_s'] = wn
        extra['continuous_damping'] = (wh + llrf.kp * b0) / (2 * wn)
    else:
        # channel I of the MIMO ESO: states (y_hat_I, f_hat_I), inputs (y_I, u_I)
        ad, bd = ctrl_obj.a_d, ctrl_obj.b_d
        idx = [0, 2]
        ad2 = ad[np.ix_(idx, idx)]
        by = bd[idx, 0]
        bu = bd[idx, 2]
        kb = ctrl_obj.b0_per_s
        k = np.array([[ctrl_obj.kp_rad_s[0] / kb, 1.0 / kb]])
        # state s_k = [x_hat_{k-1}; u_{k-1}], u_k = -K (A x + bu u_prev + by y_k)
        Af = np.zeros((3, 3))
        Af[:2, :2] = ad2
        Af[:2, 2] = bu
        Cf = -k @ Af[:2, :]
        Dy = float(-(k @ by[:, None])[0, 0])
        A = Af.copy()
        A[2, :] = Cf[0]
        B = np.zeros((3, 1))
        B[:2, 0] = by
        B[2, 0] = Dy
        ctrl = ct.ss(A, B, Cf, [[Dy]], ts)
        extra['observer_pole_hz'] = llrf.observer_pole_hz
        extra['adrc_kp_rad_s'] = ctrl_obj.kp_rad_s[0]
    return RfLoop(llrf.algorithm, plant, ctrl, b0, wh, ts, extra)

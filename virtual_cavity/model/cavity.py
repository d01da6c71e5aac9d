"""Electrical model of the cavity: the baseband (I/Q) envelope equation of one mode.

    dV/dt = (-w_half + i * 2 pi * detuning_hz) * V + B0 * u + R_L * w_half * I_beam

V is the complex envelope of the accelerating voltage [V] (I = Re V, Q = Im V), detuning_hz is
f_cavity - f_RF [Hz] (positive: the cavity resonates above the RF), u is the drive: the
line-side generator current [A, "drive units"] that the coupler transforms to u / m on the
cavity side, and I_beam the RF component of the beam current [A] (2 x the DC current for
short bunches).  w_half = pi f_RF / QL [rad/s], R_L = (R/Q)_circuit * QL [Ohm] and
B0 = R_L * w_half / m [V/s per drive unit] (the paper's B0).

The step is exact for the linear part with the detuning and the currents held over the step
(zero-order hold): V[k+1] = e^{a Ts} V[k] + (e^{a Ts} - 1) / a * (B0 u + R_L w_half I_beam),
a = -w_half + i 2 pi detuning_hz.  The paper's A matrix has -dw in both off-diagonal places;
a rotation needs opposite signs, which is what the complex form above gives (docs/model.md).
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

from virtual_cavity.model.params import ElectricalParams


@dataclass(frozen=True)
class CavityConstants:
    """Derived electrical constants (SI)."""
    w_half_rad_s: float
    r_l_ohm: float
    b0_per_s: float
    #: R_L * w_half [V/s per A], the beam-current gain
    beam_gain_per_s: float
    #: field -> gradient: E [MV/m] = |V| [V] * gradient_per_v
    gradient_mv_m_per_v: float

    @property
    def f_half_hz(self) -> float:
        return self.w_half_rad_s / (2 * math.pi)


def constants(p: ElectricalParams) -> CavityConstants:
    """Half bandwidth, loaded shunt impedance and B0 from the electrical parameters."""
    w_half = math.pi * p.f_rf_hz / p.ql
    r_over_q_circuit = p.r_over_q_ohm / 2.0 if p.r_over_q_convention == 'linac' else p.r_over_q_ohm
    r_l = r_over_q_circuit * p.ql
    return CavityConstants(w_half_rad_s=w_half, r_l_ohm=r_l, b0_per_s=r_l * w_half / p.coupler_ratio,
                           beam_gain_per_s=r_l * w_half,
                           gradient_mv_m_per_v=1e-6 / p.length_m)


class Cavity:
    """Complex envelope V of the cavity field, advanced exactly over one sample."""

    def __init__(self, p: ElectricalParams, ts_s: float):
        self.c = constants(p)
        self.ts_s = ts_s
        self._w_half = self.c.w_half_rad_s
        self._b0 = self.c.b0_per_s
        self._bg = self.c.beam_gain_per_s
        self.v = 0j

    def reset(self, v0: complex = 0j) -> None:
        self.v = complex(v0)

    def step(self, detuning_hz: float, drive: complex, beam_a: complex = 0j) -> complex:
        """Advance V over [t, t + Ts) with detuning, drive and beam held; return the new V."""
        a = complex(-self._w_half, 2.0 * math.pi * detuning_hz)
        e = cmath.exp(a * self.ts_s)
        forcing = self._b0 * drive
        if beam_a:
            forcing += self._bg * beam_a
        self.v = e * self.v + (e - 1.0) / a * forcing
        return self.v

    def forward(self, drive: complex) -> complex:
        """Forward (incident) wave referred to the cavity probe [V]: V_for = R_L u / (2 m).

        On resonance and in steady state without beam, V = 2 V_for and the reflected wave
        V_refl = V - V_for equals V_for (full reflection of a strongly over-coupled cavity).
        """
        return 0.5 * self._b0 / self._w_half * drive

    def steady_state(self, detuning_hz: float, drive: complex) -> complex:
        """Analytic steady state V = B0 u / (w_half - i 2 pi detuning)."""
        return self._b0 * drive / complex(self._w_half, -2.0 * math.pi * detuning_hz)

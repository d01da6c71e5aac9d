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
    """Derived electrical constants (SI).

    Attributes
    ----------
    w_half_rad_s : float
        Half bandwidth w_half = pi f_RF / QL [rad/s].
    r_l_ohm : float
        Loaded shunt impedance R_L = (R/Q)_circuit QL [Ohm].
    b0_per_s : float
        Drive gain B0 = R_L w_half / m [V/s per drive unit].
    beam_gain_per_s : float
        Beam-current gain R_L w_half [V/s per A].
    gradient_mv_m_per_v : float
        Field to gradient: E [MV/m] = abs(V) [V] * gradient_mv_m_per_v.
    q_ext : float
        External Q of the input coupler, 1/Q_ext = 1/QL - 1/Q0 [1].
    beta : float
        Coupling beta = Q0 / Q_ext [1].
    forward_v_per_drive : float
        Forward wave per drive unit [V]: V_for = B0 u Q_ext / w_RF.
    r_over_q_linac_ohm : float
        (R/Q) in the linac convention [Ohm].
    """
    w_half_rad_s: float
    r_l_ohm: float
    b0_per_s: float
    #: R_L * w_half [V/s per A], the beam-current gain
    beam_gain_per_s: float
    #: field -> gradient: E [MV/m] = |V| [V] * gradient_per_v
    gradient_mv_m_per_v: float
    #: external Q of the input coupler, 1/Q_ext = 1/QL - 1/Q0, and the coupling beta = Q0/Q_ext
    q_ext: float
    beta: float
    #: forward wave per drive unit [V]: V_for = B0 u Q_ext / w_RF (= R_L u (1 + beta) / (2 m beta))
    forward_v_per_drive: float
    #: (R/Q) in the linac convention [Ohm]: P = |V|^2 / ((R/Q) Q) for the power through a Q
    r_over_q_linac_ohm: float

    @property
    def f_half_hz(self) -> float:
        """Half bandwidth [Hz]."""
        return self.w_half_rad_s / (2 * math.pi)


def constants(p: ElectricalParams) -> CavityConstants:
    """Half bandwidth, loaded shunt impedance and B0 from the electrical parameters.

    Parameters
    ----------
    p : ElectricalParams
        The cavity's electrical parameters (f_RF [Hz], Q0, QL, R/Q [Ohm], length [m], m).

    Returns
    -------
    CavityConstants
        The derived constants (SI).
    """
    w_half = math.pi * p.f_rf_hz / p.ql
    r_over_q_circuit = p.r_over_q_ohm / 2.0 if p.r_over_q_convention == 'linac' else p.r_over_q_ohm
    r_l = r_over_q_circuit * p.ql
    b0 = r_l * w_half / p.coupler_ratio
    q_ext = 1.0 / (1.0 / p.ql - 1.0 / p.q0)
    return CavityConstants(w_half_rad_s=w_half, r_l_ohm=r_l, b0_per_s=b0,
                           beam_gain_per_s=r_l * w_half,
                           gradient_mv_m_per_v=1e-6 / p.length_m,
                           q_ext=q_ext, beta=p.q0 / q_ext,
                           forward_v_per_drive=b0 * q_ext / (2.0 * math.pi * p.f_rf_hz),
                           r_over_q_linac_ohm=2.0 * r_over_q_circuit)


def saturation_drive(a, c: CavityConstants) -> float:
    """The amplifier's saturation in drive units (0 = none): from ``saturation_power_w``, the
    drive whose forward wave carries that power, ``sqrt(P (R/Q) Q_ext) / forward_v_per_drive``
    (the asymptote of the AM/AM curve), else ``saturation``.

    Parameters
    ----------
    a : AmplifierParams
        The amplifier: ``saturation_power_w`` [W] or ``saturation`` [drive units].
    c : CavityConstants
        The cavity's constants (forward wave per drive unit [V], (R/Q) [Ohm], Q_ext).

    Returns
    -------
    float
        The saturation drive [drive units]; 0 for none.
    """
    if a.saturation_power_w > 0:
        return math.sqrt(a.saturation_power_w * c.r_over_q_linac_ohm * c.q_ext) / c.forward_v_per_drive
    return a.saturation


def powers_w(c: CavityConstants, v: complex, v_for: complex, f_rf_hz: float,
             beam_a: complex = 0j, q0: float | None = None) -> dict:
    """Power balance of the cavity at one instant [W, J]: forward and reflected power through
    the coupler (``|V_for|^2`` and ``|V - V_for|^2`` over ``(R/Q) Q_ext``), wall loss
    ``|V|^2 / ((R/Q) Q0)``, beam power ``-Re(V conj(I_b)) / 2`` (taken by the beam), stored
    energy ``|V|^2 / (w_RF (R/Q))``.  (R/Q) in the linac convention.  ``q0``: the Q0 in force
    (Q-slope, quench; default the low-field one).

    Parameters
    ----------
    c : CavityConstants
        The cavity's constants.
    v : complex
        Cavity voltage envelope [V].
    v_for : complex
        Forward wave referred to the probe [V] (:meth:`Cavity.forward`).
    f_rf_hz : float
        RF frequency [Hz].
    beam_a : complex
        RF beam current [A].
    q0 : float, optional
        Unloaded Q in force [1].

    Returns
    -------
    dict
        ``forward``, ``reflected``, ``wall``, ``beam`` [W] and ``stored_j`` [J].
    """
    rq = c.r_over_q_linac_ohm
    q0 = c.q_ext * c.beta if q0 is None else q0
    return {'forward': abs(v_for) ** 2 / (rq * c.q_ext),
            'reflected': abs(v - v_for) ** 2 / (rq * c.q_ext),
            'wall': abs(v) ** 2 / (rq * q0),
            'beam': -(v * beam_a.conjugate()).real / 2.0,
            'stored_j': abs(v) ** 2 / (2.0 * math.pi * f_rf_hz * rq)}


class Cavity:
    """Complex envelope V of the cavity field, advanced exactly over one sample.

    Parameters
    ----------
    p : ElectricalParams
        The cavity's electrical parameters.
    ts_s : float
        Sample time [s].
    """

    def __init__(self, p: ElectricalParams, ts_s: float):
        self.c = constants(p)
        self.ts_s = ts_s
        self._w_half = self.c.w_half_rad_s
        self._b0 = self.c.b0_per_s
        self._bg = self.c.beam_gain_per_s
        w_rf = 2.0 * math.pi * p.f_rf_hz
        #: coupler and low-field wall decay rates [rad/s]: w_half = w_ext + w0
        self.w_ext = w_rf / (2.0 * self.c.q_ext)
        self.w0_low = w_rf / (2.0 * p.q0)
        self.v = 0j

    def reset(self, v0: complex = 0j) -> None:
        """Set the field envelope.

        Parameters
        ----------
        v0 : complex
            Cavity voltage envelope [V].
        """
        self.v = complex(v0)

    def step(self, detuning_hz: float, drive: complex, beam_a: complex = 0j,
             w0_rad_s: float | None = None) -> complex:
        """Advance V over [t, t + Ts) with detuning, drive and beam held; return the new V.
        ``w0_rad_s``: the wall decay rate w_RF / (2 Q0) over the step when Q0 varies (Q-slope,
        quench): w_half = w_ext + w0; default the constant w_half of QL.

        Parameters
        ----------
        detuning_hz : float
            f_cavity - f_RF over the step [Hz].
        drive : complex
            Generator drive [drive units].
        beam_a : complex
            RF beam current [A].
        w0_rad_s : float, optional
            Wall decay rate over the step [rad/s].

        Returns
        -------
        complex
            The voltage envelope at t + Ts [V].
        """
        w_half = self._w_half if w0_rad_s is None else self.w_ext + w0_rad_s
        a = complex(-w_half, 2.0 * math.pi * detuning_hz)
        e = cmath.exp(a * self.ts_s)
        forcing = self._b0 * drive
        if beam_a:
            forcing += self._bg * beam_a
        self.v = e * self.v + (e - 1.0) / a * forcing
        return self.v

    def forward(self, drive: complex) -> complex:
        """Forward (incident) wave referred to the cavity probe [V]:
        V_for = B0 u Q_ext / w_RF = R_L u (1 + beta) / (2 m beta).

        On resonance and in steady state without beam, V = 2 beta / (1 + beta) V_for and the
        reflected wave V_refl = V - V_for = (beta - 1) / (beta + 1) V_for: the energy balance
        P_for - P_refl = P_wall + P_beam + dW/dt holds with the wall loss of a finite Q0
        (:func:`powers_w`).

        Parameters
        ----------
        drive : complex
            Generator drive [drive units].

        Returns
        -------
        complex
            The forward wave [V].
        """
        return self.c.forward_v_per_drive * drive

    def steady_state(self, detuning_hz: float, drive: complex) -> complex:
        """Analytic steady state V = B0 u / (w_half - i 2 pi detuning).

        Parameters
        ----------
        detuning_hz : float
            f_cavity - f_RF [Hz].
        drive : complex
            Generator drive [drive units].

        Returns
        -------
        complex
            The steady-state voltage envelope [V].
        """
        return self._b0 * drive / complex(self._w_half, -2.0 * math.pi * detuning_hz)

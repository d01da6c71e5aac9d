"""Quench detector of the LLRF controller: the loaded Q estimated from probe and forward.

A quench makes Q0 collapse (a normal-conducting zone); the cavity's decay rate
``w_half = w_RF / (2 QL) = w_ext + w_RF / (2 Q0)`` rises.  As CW LLRF systems do, the controller
estimates it every sample from the cavity equation ``dV/dt = (-w_half + i dw) V + (w_RF / Q_ext)
V_for`` (the forward wave referred to the probe, ``docs/model.md``): the component along V of
the equation does not contain the detuning, so

.. math::  \\hat w_{half} = \\frac{\\mathrm{Re}\\big((w_{RF}/Q_{ext}) V_{for}\\,\\bar V_m\\big)
           - \\mathrm{Re}\\big(\\frac{V_k - V_{k-1}}{T_s}\\,\\bar V_m\\big)}{|V_m|^2},
           \\qquad V_m = (V_k + V_{k-1}) / 2

over the last step, with the forward wave that drove it.  The estimate is low-passed (time
constant ``quench_filter_s``), made only while ``|V|`` is above ``quench_min_field_rel`` x the
set point, and the detector trips when it exceeds ``w_half_nominal / quench_ql_ratio`` (the
estimated QL below that fraction of the nominal one).  From its trip on, the controller answers
a drive of exactly 0 (latched: the RF is switched off; the run reports the quench).

The forward wave: the controller's own drive through the amplifier as the plant computes it
(latency, bandwidth, AM/AM curve of the shared plant parameters, the same operations:
``kernels.amplifier_replica``), i.e. the plant's forward wave of the same sample, bit for bit
(tested).  The ROS 2 contract does not carry the forward wave to the LLRF node; this makes the
distributed and the in-process engine detect at the same sample.  The beam: its forcing
``R_L w_half I_b`` is added to the drive term, with the current, phase and timing of the shared
plant parameters (an LLRF system gets the beam current from the timing system or a toroid);
ignored, the beam's power would look like a loss, ``Re(R_L w_half I_b conj V) / |V|^2``: 0.2
w_half for 0.1 mA on crest at 9 MV, but twice w_half at 0.9 MV on the start-up ramp.
"""
from __future__ import annotations

import math

import numpy as np

from virtual_cavity.model import cavity as cav
from virtual_cavity.model.amplifier import lowpass_alpha
from llrf_controller.params import LlrfParams
from virtual_cavity.model.params import PlantParams

from . import kernels as kn

__all__ = ['configure', 'state_size', 'trip_time_s', 'estimate_rad_s']


def state_size(plant: PlantParams | None) -> int:
    """Length of a controller's state array: the fixed part and the replica's latency FIFO.

    Parameters
    ----------
    plant : PlantParams or None
        The plant (its amplifier's latency [samples]); None: no replica.

    Returns
    -------
    int
        Elements of the state array.
    """
    lat = plant.amplifier.latency_samples if plant is not None else 0
    return kn.ST_SIZE + 2 * lat


def configure(ctrl, params: LlrfParams, plant: PlantParams | None) -> None:
    """Set the quench detector of a built-in controller (its ``prm``, a new ``st``) from the
    LLRF and plant parameters; off without plant parameters or with ``quench_detector`` off.

    Parameters
    ----------
    ctrl : IqPiController or RfAdrc
        The controller (its ``prm`` is set, its ``st`` replaced).
    params : LlrfParams
        The detector's settings (QL ratio, filter time constant [s], minimum field).
    plant : PlantParams or None
        The plant (cavity, amplifier, beam) the detector models.
    """
    ctrl.st = np.zeros(state_size(plant))
    prm = ctrl.prm
    if plant is None or not params.quench_detector:
        prm[kn.QD_ON] = 0.0
        return
    c = cav.constants(plant.electrical)
    ts = plant.ts_s
    a = plant.amplifier
    prm[kn.QD_ON] = 1.0
    prm[kn.QD_FWD] = c.forward_v_per_drive
    prm[kn.QD_2WEXT] = 2.0 * math.pi * plant.electrical.f_rf_hz / c.q_ext
    prm[kn.QD_W_NOM] = c.w_half_rad_s
    prm[kn.QD_TRIP] = c.w_half_rad_s / params.quench_ql_ratio
    prm[kn.QD_ALPHA] = math.exp(-ts / params.quench_filter_s) if params.quench_filter_s > 0 else 0.0
    prm[kn.QD_VMIN2] = (params.quench_min_field_rel * params.setpoint_v) ** 2
    prm[kn.QD_INV_TS] = 1.0 / ts
    prm[kn.QD_AMP_ALPHA] = lowpass_alpha(a.bandwidth_hz, ts)
    prm[kn.QD_AMP_SAT] = cav.saturation_drive(a, c)
    prm[kn.QD_AMP_RAPP] = a.rapp_smoothness
    prm[kn.QD_AMP_LAT] = float(a.latency_samples)
    b = plant.beam
    if b.current_a > 0:
        ib = 2.0 * b.current_a
        prm[kn.QD_BEAM_RE] = c.beam_gain_per_s * ib * math.cos(math.radians(b.phase_deg))
        prm[kn.QD_BEAM_IM] = c.beam_gain_per_s * ib * math.sin(math.radians(b.phase_deg))
        prm[kn.QD_BEAM_ON] = b.on_s
        prm[kn.QD_BEAM_OFF] = b.off_s


def trip_time_s(ctrl) -> float | None:
    """When the controller's quench detector tripped.

    Parameters
    ----------
    ctrl : IqPiController or RfAdrc
        The controller.

    Returns
    -------
    float or None
        The trip time [s], None if it has not tripped.
    """
    st = getattr(ctrl, 'st', None)
    if st is None or len(st) < kn.ST_SIZE or st[kn.QD_TRIPPED] == 0.0:
        return None
    return float(st[kn.QD_TRIP_T])


def estimate_rad_s(ctrl) -> tuple[float, float]:
    """The detector's estimates of the decay rate w_half.

    Parameters
    ----------
    ctrl : IqPiController or RfAdrc
        The controller.

    Returns
    -------
    filtered, raw : float
        The low-passed and the last raw estimate [rad/s].
    """
    return float(ctrl.st[kn.QD_EST]), float(ctrl.st[kn.QD_RAW])


def forward_v(ctrl) -> complex:
    """The forward wave of the drive applied over the last step (the replica's).

    Parameters
    ----------
    ctrl : IqPiController or RfAdrc
        The controller.

    Returns
    -------
    complex
        The forward wave referred to the probe [V].
    """
    return complex(ctrl.prm[kn.QD_FWD] * ctrl.st[kn.QD_APP_RE],
                   ctrl.prm[kn.QD_FWD] * ctrl.st[kn.QD_APP_IM])

"""Typed parameters of the RF field controller (SI units, unit in every name): the ``llrf_node``
section of the files in ``config/``, validated once by :mod:`virtual_cavity.sim.config`."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LlrfParams:
    """RF field loop.  Drive in drive units (line-side current, A); field in V.

    Attributes
    ----------
    algorithm : str
        'pi' or 'adrc'.
    setpoint_v : float
        Field set point [V].
    setpoint_phase_deg : float
        Phase set point [deg].
    setpoint_ramp_s : float
        Set-point ramp from 0 to setpoint_v [s] (0 = step).
    setpoint_ramp_shape : str
        'cosine' (raised cosine, smooth at both ends) or 'linear'.
    kp : float
        Proportional gain of the I/Q PI (the paper's Eq. 1, one per I and Q) [drive unit / V].
    ki : float
        Integral gain of the I/Q PI [drive unit / (V s)].
    observer_pole_hz : float
        ADRC: observer poles (all four) at -2 pi observer_pole_hz [Hz].
    adrc_kp_rad_s : list of float
        ADRC proportional gain matrix Kp [rad/s], row-major [k11, k12, k21, k22].
    b0_per_s : float
        ADRC B0 [V/s per drive unit]; 0 = derive from the plant (R_L w_half / m).
    drive_limit : float
        Drive magnitude limit of the controller output [drive units] (0 = none).
    quench_detector : bool
        Quench detector: the loaded Q estimated from probe and forward every sample; below
        quench_ql_ratio x the nominal QL the drive is switched off (llrf_controller.quench).
    quench_ql_ratio : float
        Quench threshold: loaded Q below this fraction of the nominal QL [1].
    quench_filter_s : float
        Time constant of the low pass on the decay-rate estimate [s].
    quench_min_field_rel : float
        The estimate is made only while abs(V) is above this fraction of the set point [1].
    """
    algorithm: str = 'pi'
    setpoint_v: float = 9.0e6
    setpoint_phase_deg: float = 0.0
    setpoint_ramp_s: float = 0.0
    setpoint_ramp_shape: str = 'cosine'
    kp: float = 2e-6
    ki: float = 5e-3
    observer_pole_hz: float = 3000.0
    adrc_kp_rad_s: list[float] = field(default_factory=lambda: [6283.2, 0.0, 0.0, 6283.2])
    b0_per_s: float = 0.0
    drive_limit: float = 0.0
    quench_detector: bool = True
    quench_ql_ratio: float = 0.5
    quench_filter_s: float = 5.0e-5
    quench_min_field_rel: float = 0.1

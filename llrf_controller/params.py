"""Typed parameters of the RF field controller (SI units, unit in every name): the ``llrf_node``
section of the files in ``config/``, validated once by :mod:`virtual_cavity.sim.config`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from virtual_cavity.paramspec import param, when

#: where the gains of each algorithm are used
PI = when(algorithm='pi')
ADRC = when(algorithm='adrc')
QUENCH = when(quench_detector=True)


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
    algorithm: Literal['pi', 'adrc'] = param('pi', '-', text="RF controller: 'pi' or 'adrc'")
    setpoint_v: float = param(9.0e6, 'V', 1e5, 1e8, 'field set point (amplitude)', live=True)
    setpoint_phase_deg: float = param(0.0, 'deg', -360.0, 360.0, 'set point phase', live=True)
    setpoint_ramp_s: float = param(0.0, 's', 0.0, 100.0, 'set point ramp from 0 (0 = step)')
    setpoint_ramp_shape: Literal['cosine', 'linear'] = param('cosine', '-',
                                                             text="'cosine' or 'linear' ramp")
    kp: float = param(2e-6, 'drive units/V', 0.0, 1e-2, 'PI proportional gain (Eq. 1)',
                      live=True, used=PI)
    ki: float = param(5e-3, 'drive units/(V s)', 0.0, 10.0, 'PI integral gain (Eq. 1)',
                      live=True, used=PI)
    observer_pole_hz: float = param(3000.0, 'Hz', 1.0, 1e6, 'ADRC observer bandwidth (all four '
                                    'poles)', live=True, used=ADRC)
    adrc_kp_rad_s: list[float] = param(lambda: [6283.2, 0.0, 0.0, 6283.2], 'rad/s', -1e6, 1e6,
                                       'ADRC gain matrix Kp, row-major [k11, k12, k21, k22]',
                                       live=True, used=ADRC)
    b0_per_s: float = param(0.0, 'V/s per drive unit', 1e3, 1e14, 'ADRC B0 (0 = from the plant)',
                            off=0.0, live=True, used=ADRC)
    drive_limit: float = param(0.0, 'drive units', 1e-3, 1e3, 'drive magnitude limit (0 = none)',
                               off=0.0)
    quench_detector: bool = param(True, '-', text='quench detector on (switches the drive off)')
    quench_ql_ratio: float = param(0.5, '1', 0.01, 0.99, 'quench detector trips below this x '
                                   'the nominal QL', used=QUENCH)
    quench_filter_s: float = param(5.0e-5, 's', 0.0, 1.0, 'time constant of the quench estimate',
                                   used=QUENCH)
    quench_min_field_rel: float = param(0.1, '1', 0.0, 1.0, 'quench estimate only above this '
                                        'fraction of the set point', used=QUENCH)

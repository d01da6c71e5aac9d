"""RF field (LLRF) controllers: the paper's I/Q PI and MIMO ADRC, plain numpy/scipy.

Use :func:`make_controller`; the returned object has ``reset()`` and
``step(t_s, probe_i_v, probe_q_v) -> (drive_i, drive_q)`` (python floats, drive units), called
at ``t_k`` with the probe sample of ``t_k``; its drive acts over ``[t_k, t_k + Ts)``
(docs/interfaces.md).

Modules: :mod:`.pi` (I/Q PI), :mod:`.adrc` (MIMO ADRC), :mod:`.base` (the compiled step both
share), :mod:`.setpoint` (set point and ramp); Eq. 1's frequency response and the
ESO helpers are :mod:`virtual_cavity.control`, shared with the tuner loop.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from llrf_controller.params import LlrfParams

from virtual_cavity.model.params import PlantParams

if TYPE_CHECKING:   # at run time loaded on first use (__getattr__)
    from .adrc import RfAdrc
    from .pi import IqPiController
    from . import quench
    from .setpoint import Setpoint

    RfController = IqPiController | RfAdrc

__all__ = ['make_controller', 'IqPiController', 'RfAdrc', 'Setpoint', 'quench']

#: the names of the package loaded on first use, from their submodule: importing the package
#: (as ``python -m llrf_controller.node`` does) loads no numba kernel and no scipy, so the
#: node is in the ROS graph before they load (docs/nodes.md)
_LAZY = {'IqPiController': 'pi', 'RfAdrc': 'adrc', 'Setpoint': 'setpoint', 'quench': None}


def __getattr__(name: str):
    """A name of :data:`_LAZY` (or ``RfController``), imported from its submodule now."""
    if name == 'RfController':
        return __getattr__('IqPiController') | __getattr__('RfAdrc')
    if name not in _LAZY:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    sub = _LAZY[name]
    module = importlib.import_module(f'{__name__}.{sub or name}')
    value = module if sub is None else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def make_controller(params: LlrfParams, ts_s: float, b0_per_s: float,
                    plant: PlantParams | None = None) -> RfController:
    """Build the field controller selected by ``params.algorithm``.

    Parameters
    ----------
    params : LlrfParams
        ``algorithm`` ('pi' or 'adrc'), gains, set point, observer pole, drive limit.
    ts_s : float
        Sampling period of the RF loop [s].
    b0_per_s : float
        The plant's input gain ``B0 = R_L w_half / m`` [V/s per drive unit].  The ADRC uses it
        unless ``params.b0_per_s > 0``, which then overrides it (model-mismatch studies).  The PI
        does not use it.
    plant : PlantParams, optional
        The shared plant parameters: with them (and ``params.quench_detector``) the controller
        runs the quench detector (:mod:`.quench`: loaded Q from probe and forward; the drive
        is switched off when it trips).  Without them, no detector.

    Returns
    -------
    IqPiController or RfAdrc
        Object with ``reset()`` and ``step(t_s, probe_i_v, probe_q_v) -> (drive_i, drive_q)``.

    Raises
    ------
    ValueError
        Unknown algorithm, non-positive ``ts_s`` or (ADRC) no positive ``B0``.
    """
    # local: the controllers' numba kernels load when a controller is built (see _LAZY)
    from . import quench
    from .adrc import RfAdrc
    from .pi import IqPiController
    from .setpoint import Setpoint

    if not ts_s > 0.0:
        raise ValueError(f'ts_s must be > 0, got {ts_s}')
    setpoint = Setpoint(params.setpoint_v, params.setpoint_phase_deg, params.setpoint_ramp_s,
                        params.setpoint_ramp_shape)
    if params.algorithm == 'pi':
        ctrl = IqPiController(params.kp, params.ki, ts_s, setpoint, params.drive_limit)
    elif params.algorithm == 'adrc':
        b0 = params.b0_per_s if params.b0_per_s > 0.0 else b0_per_s
        ctrl = RfAdrc(params.adrc_kp_rad_s, params.observer_pole_hz, b0, ts_s, setpoint,
                      params.drive_limit)
    else:
        raise ValueError(f"unknown LLRF algorithm {params.algorithm!r} (expected 'pi' or 'adrc')")
    quench.configure(ctrl, params, plant)
    return ctrl

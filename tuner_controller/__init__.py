"""Resonance (piezo tuner) controllers: PI, ADRC, open loop, plus adaptive feedforward.

Use :func:`make_controller`; the returned object has ``reset()`` and
``step(t_s, detuning_hz) -> piezo_v`` [Hz in, V out], called every ``rate_divider`` RF samples
with the detuning of ``t_s``; its output acts over ``[t_s, t_s + ts_s)`` (docs/interfaces.md).

Sign convention: detuning = f_cavity - f_RF; the plant's quasi-static piezo path has a positive
gain [Hz/V]; every feedback law acts on ``e = 0 - detuning`` so that it opposes the detuning.

Modules: :mod:`.pi` (the paper's Eq. 1 on Hz), :mod:`.adrc` (first-order ESO + law),
:mod:`.aff` (filtered-x LMS at one line), :mod:`.loop` (sum, limits, anti-windup); beyond the
paper, for the actuator delay: :mod:`.dadrc` (ESO fed the delayed voltage, 'dadrc'),
:mod:`.smith` (Smith predictor PI, 'smith_pi'), :mod:`.kalman` (Kalman narrowband canceller,
feedforward 'kalman'), with the assumed delay and plant model of :mod:`.delaymodel`.  The PI core
(:mod:`virtual_cavity.control.eq1`: its frequency response) and the ESO design helpers
(:mod:`virtual_cavity.control.eso`) are shared with the RF loop.
"""
from __future__ import annotations

import cmath
import importlib
import math
from dataclasses import dataclass
from collections.abc import Callable
from typing import TYPE_CHECKING

from tuner_controller.params import TunerParams
from virtual_cavity.model.params import PlantParams

if TYPE_CHECKING:   # at run time loaded on first use (__getattr__)
    import numpy as np

    from .aff import AdaptiveFeedforward, feedforward_path
    from .adrc import TunerAdrc
    from .dadrc import TunerDelayedAdrc
    from .kalman import KalmanCanceller
    from .loop import OpenLoop, TunerController
    from .pi import TunerPi
    from .smith import TunerSmithPi

__all__ = ['TunerPlantInfo', 'tuner_plant_info', 'make_controller', 'TunerController', 'TunerPi', 'TunerAdrc',
           'TunerDelayedAdrc', 'TunerSmithPi', 'KalmanCanceller', 'OpenLoop',
           'AdaptiveFeedforward', 'feedforward_path', 'assumed_delay_s']

#: the names of the package loaded on first use, from their submodule: importing the package
#: (as ``python -m tuner_controller.node`` does) loads no numba kernel and no scipy, so the
#: node is in the ROS graph before they load (docs/nodes.md)
_LAZY = {'TunerController': 'loop', 'OpenLoop': 'loop', 'TunerPi': 'pi', 'TunerAdrc': 'adrc',
         'TunerDelayedAdrc': 'dadrc', 'TunerSmithPi': 'smith', 'KalmanCanceller': 'kalman',
         'AdaptiveFeedforward': 'aff', 'feedforward_path': 'aff'}


def __getattr__(name: str):
    """A name of :data:`_LAZY`, imported from its submodule now."""
    if name not in _LAZY:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(f'{__name__}.{_LAZY[name]}'), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


@dataclass
class TunerPlantInfo:
    """What a model-based tuner controller may know of the plant."""

    #: high-frequency gain of the piezo-to-detuning path, d(detuning_hz)/dt per volt [Hz/s/V]
    b_hf_hz_per_s_v: float
    #: continuous frequency response piezo voltage -> detuning [Hz/V], actuator delay included;
    #: called with an ndarray of frequencies [Hz], returns a complex ndarray of the same length
    path_response: Callable[[np.ndarray], np.ndarray]
    #: sampling period of the plant [s] (the tuner period is an integer multiple of it)
    ts_plant_s: float
    #: the actuator's transport delay [s] (delay_source 'plant' of the delay-aware controllers)
    delay_s: float = 0.0
    #: quasi-static path k w_c / (s + w_c): static gain [Hz/V] and corner [Hz] (the model of
    #: smith_pi and of the Kalman canceller; 0: not known)
    static_hz_per_v: float = 0.0
    corner_hz: float = 0.0


def tuner_plant_info(p: PlantParams, rate_divider: int = 1) -> TunerPlantInfo:
    """What a model-based tuner controller knows of the plant ``p`` (its piezo path, from
    :mod:`virtual_cavity.model.mechanics`); ``rate_divider`` (the tuner runs every N plant
    samples) does not change it."""
    # local: scipy (the mechanics) loads when a controller is built (see _LAZY)
    from virtual_cavity.model.mechanics import piezo_frequency_response, piezo_hf_gain_hz_per_s_v

    return TunerPlantInfo(
        b_hf_hz_per_s_v=piezo_hf_gain_hz_per_s_v(p.piezo),
        path_response=lambda f: piezo_frequency_response(p.mechanics, p.piezo, f),
        ts_plant_s=p.ts_s, delay_s=p.piezo.delay_s, static_hz_per_v=p.piezo.static_hz_per_v,
        corner_hz=p.piezo.corner_hz)


def assumed_delay_s(params: TunerParams, plant_info: TunerPlantInfo) -> float:
    """The delay [s] the delay-aware controllers assume (``delay_source``)."""
    if params.delay_source == 'plant':
        return float(plant_info.delay_s)
    if params.delay_source == 'value':
        return float(params.delay_value_s)
    raise ValueError(f"unknown delay_source {params.delay_source!r} (expected 'plant' or 'value')")


def make_controller(params: TunerParams, ts_s: float, plant_info: TunerPlantInfo
                    ) -> TunerController:
    """Build the tuner controller selected by ``params``.

    Parameters
    ----------
    params : TunerParams
        ``algorithm`` ('pi', 'adrc', 'none', 'dadrc', 'smith_pi'), ``feedforward`` ('aff',
        'kalman', 'none'), gains, limits, the assumed delay (``delay_source``).
    ts_s : float
        The tuner's own period, ``rate_divider * plant Ts`` [s].
    plant_info : TunerPlantInfo
        Plant knowledge: ``b_hf_hz_per_s_v`` (ADRC with ``b0_source='plant'``),
        ``path_response`` (AFF with ``aff_path_auto``, the Kalman canceller), ``delay_s``,
        ``static_hz_per_v`` and ``corner_hz`` (the delay-aware controllers).

    Returns
    -------
    TunerController
        ``reset()``, ``step(t_s, detuning_hz) -> piezo_v``.  Its ``aff_path_hz_per_v`` holds the
        complex path estimate the AFF uses (None without AFF).

    Notes
    -----
    With ``aff_path_auto`` the AFF's path is :func:`feedforward_path` at ``aff_line_hz``: the
    plant's path, held at ``ts_s``, in closed loop with the chosen feedback law.  Otherwise it is
    ``aff_path_gain_hz_per_v * exp(j aff_path_phase_deg)``, to be given as the path *seen by the
    feedforward* (closed loop when a feedback law is active).

    Raises
    ------
    ValueError
        Unknown algorithm or feedforward, ``ts_s`` not a positive multiple of
        ``plant_info.ts_plant_s``, non-positive ADRC ``b0`` or AFF path gain.
    """
    # local: the controllers' numba kernels load when a controller is built (see _LAZY)
    from .adrc import TunerAdrc, resolve_b0
    from .aff import AdaptiveFeedforward, feedforward_path
    from .dadrc import TunerDelayedAdrc
    from .delaymodel import FirstOrderModel
    from .kalman import KalmanCanceller
    from .loop import OpenLoop, TunerController
    from .pi import TunerPi
    from .smith import TunerSmithPi

    if not ts_s > 0.0:
        raise ValueError(f'ts_s must be > 0, got {ts_s}')
    ts_plant = plant_info.ts_plant_s
    if ts_plant > 0.0:
        ratio = ts_s / ts_plant
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ValueError(f'tuner period {ts_s} s is not a multiple of the plant period '
                             f'{ts_plant} s')
    model = None

    def plant_model():
        nonlocal model
        if model is None:
            model = FirstOrderModel(plant_info.static_hz_per_v, plant_info.corner_hz,
                                    assumed_delay_s(params, plant_info), ts_s)
        return model

    if params.algorithm == 'pi':
        feedback = TunerPi(params.kp, params.ki, ts_s)
    elif params.algorithm in ('adrc', 'dadrc'):
        b0 = resolve_b0(params.b0_source, plant_info.b_hf_hz_per_s_v, params.b0_value_hz_per_s_v)
        if params.algorithm == 'adrc':
            feedback = TunerAdrc(params.adrc_kc_rad_s, params.observer_pole_hz, b0, ts_s)
        else:
            feedback = TunerDelayedAdrc(params.adrc_kc_rad_s, params.observer_pole_hz, b0, ts_s,
                                        assumed_delay_s(params, plant_info))
    elif params.algorithm == 'smith_pi':
        feedback = TunerSmithPi(params.kp, params.ki, ts_s, plant_model())
    elif params.algorithm == 'none':
        feedback = OpenLoop()
    else:
        raise ValueError(f"unknown tuner algorithm {params.algorithm!r} "
                         "(expected 'pi', 'adrc', 'none', 'dadrc' or 'smith_pi')")

    feedforward = None
    path = None
    if params.feedforward == 'aff':
        if params.aff_path_auto:
            path = feedforward_path(params.aff_line_hz, ts_s, plant_info.path_response,
                                    feedback.frequency_response)
        else:
            path = params.aff_path_gain_hz_per_v * cmath.exp(
                1j * math.radians(params.aff_path_phase_deg))
        feedforward = AdaptiveFeedforward(
            params.aff_line_hz, params.aff_gain, ts_s, abs(path), cmath.phase(path),
            amplitude_limit_v=max(abs(params.v_min), abs(params.v_max)))
    elif params.feedforward == 'kalman':
        path = feedforward_path(params.aff_line_hz, ts_s, plant_info.path_response)
        feedforward = KalmanCanceller(params.aff_line_hz, params.kalman_q_ratio, ts_s, path,
                                      plant_model())
    elif params.feedforward != 'none':
        raise ValueError(f"unknown feedforward {params.feedforward!r} "
                         "(expected 'aff', 'kalman' or 'none')")

    ctrl = TunerController(feedback, feedforward, params.v_min, params.v_max, ts_s,
                           params.enable_s)
    ctrl.aff_path_hz_per_v = path
    return ctrl

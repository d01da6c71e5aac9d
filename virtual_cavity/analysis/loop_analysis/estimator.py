"""The LLRF's detuning estimate in the tuner loop's plant: the true detuning seen through the
estimator of :mod:`virtual_cavity.model.measurement` (one sample of delay, then the first-order
low pass ``measurement.detuning_filter_hz``), so that the tuner loop closes on what the tuner
gets, as it does in the simulator.

The estimate of step ``k`` is formed from the probes of steps ``k - 1`` and ``k`` (the detuning
over that step) and filtered: ``e_(k+1) = (1 - alpha) e_k + alpha y_k`` with the true detuning
``y_k`` and ``alpha = 1 - exp(-2 pi f_c Ts)``, i.e. ``E(z) = alpha z^-1 / (1 - (1 - alpha)
z^-1)``, whose delay at low frequencies is ``Ts / alpha`` (21.5 us with the defaults, 10 us
for the sample and 11.5 us for the filter).  The calibration bias of the estimate (a constant,
:func:`virtual_cavity.model.measurement.calibration_bias_hz`) and its noise are not in this
linear model.
"""
from __future__ import annotations

import control as ct
import numpy as np

from virtual_cavity.model.measurement import filter_alpha
from virtual_cavity.model.params import MeasurementParams


def with_estimate(plant: ct.StateSpace, p: MeasurementParams) -> ct.StateSpace:
    """``plant`` (output 0 the true detuning [Hz], no feedthrough, ``dt = Ts``) with a second
    output, ``detuning_estimate_hz``, the estimate the LLRF forms of it; unchanged for an ideal
    front end (the tuner then gets the truth).

    Parameters
    ----------
    plant : control.StateSpace
        The piezo path at the sample rate (:func:`piezo_path`).
    p : MeasurementParams
        The front end.

    Returns
    -------
    control.StateSpace
        Outputs ``[detuning_hz, detuning_estimate_hz]`` (one more state, the estimate).
    """
    if p.ideal:
        return plant
    a, b = np.asarray(plant.A, float), np.asarray(plant.B, float)
    c = np.asarray(plant.C, float)
    if np.any(np.asarray(plant.D, float)[0] != 0.0):
        raise ValueError('with_estimate: the plant has a feedthrough; the estimator reads the '
                         'detuning of the previous step')
    al = filter_alpha(p, plant.dt)
    nx = a.shape[0]
    A = np.zeros((nx + 1, nx + 1))
    A[:nx, :nx] = a
    A[nx, :nx] = al * c[0]
    A[nx, nx] = 1.0 - al
    B = np.vstack([b, np.zeros((1, b.shape[1]))])
    C = np.zeros((2, nx + 1))
    C[0, :nx] = c[0]
    C[1, nx] = 1.0
    D = np.zeros((2, b.shape[1]))
    return ct.ss(A, B, C, D, plant.dt, inputs=list(plant.input_labels),
                 outputs=[plant.output_labels[0], 'detuning_estimate_hz'])

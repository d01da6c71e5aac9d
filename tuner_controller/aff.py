r"""Adaptive feedforward (AFF): filtered-x LMS cancellation of one microphonics line.

The paper's LMS (its Eqs. for theta, A1, A2 and upsilon) with the reference filtered by the
estimated path at the line:

.. math::

    \theta_n &= \omega_0 t_n \\
    A_1(n) &= A_1(n-1) - \mu' \, \Delta f(n) \sin(\theta_n + \hat\varphi) \\
    A_2(n) &= A_2(n-1) - \mu' \, \Delta f(n) \cos(\theta_n + \hat\varphi) \\
    v(n)   &= A_1(n) \sin\theta_n + A_2(n) \cos\theta_n , \qquad
    \mu' = g \, \omega_0 T_s / |\hat P|

``P_hat = |P_hat| exp(j phi_hat)`` is the estimate of the path *seen by the feedforward* at the
line, from the voltage ``v`` to the measured detuning ``Delta f`` [Hz/V]; ``g`` is ``aff_gain``,
``T_s`` the tuner period, ``t_n`` the time passed to :meth:`AdaptiveFeedforward.step`.  The
paper's ``+ gamma Det sin`` is this update with ``gamma = -mu'`` and an unfiltered reference
(``phi_hat = 0``): right only for a path of zero phase and positive gain.  The minus sign (a
positive path gain must make the update subtract) and the reference filter are what make it
converge.

Normalisation and meaning of ``aff_gain``
-----------------------------------------
Write the residual line as ``Re{E_n exp(j theta_n)}`` and the true path ``P``.  Averaged over a
period, the update gives ``E_{n+1} = (1 - (g w0 Ts / 2) P / P_hat) E_n``.  With ``P_hat = P``
the line decays with the **time constant tau = 2 / (aff_gain * w0)**, i.e. ``1 / (pi aff_gain)``
line periods, whatever the sampling period and the path gain (``mu = g w0 Ts / |P_hat|^2`` in
LMS terms, ``g`` dimensionless).  Default 0.02 at 80 Hz: tau = 0.2 s (16 periods); 0.1: 40 ms.
It converges for a phase error ``|arg(P / P_hat)| < 90 deg`` and diverges with a wrong sign.

Why per radian of the line and not per sample: the LMS is a linear filter (Glover 1977),
resonant at ``w0``, with a response elsewhere of about ``g w0 / (2 |w - w0| |P_hat|)`` (at DC
``g |sin(phi_hat)| / |P_hat|``), which closes a loop through the path at every frequency.  A
per-sample normalisation (``mu' = g / |P_hat|``) multiplies that by ``1 / (w0 Ts)`` (200 at
80 Hz and 10 us): with ``g = 0.02`` and the open-loop piezo path (phase -27 deg at 80 Hz,
4 Hz/V at DC) the DC loop gain is about 2 and the loop locks up at a static offset.  Per
radian of the line the DC loop gain is about ``g |sin(phi_hat)| |P(0) / P_hat|`` (0.01 there).

The path (:func:`feedforward_path`): the feedforward is added to the output of the feedback law
``C``, so it sees the closed loop ``G / (1 - c_u - G c_y)`` (``G / (1 + C G)`` for a PI), with
``G`` the discrete piezo path ``G(j w) * ZOH(j w)`` and ``(c_y, c_u)`` the feedback law's own
discrete response (``V_fb = c_y Delta f + c_u V``).

Anti-windup: the amplitude ``sqrt(A1^2 + A2^2)`` is clamped to ``amplitude_limit_v`` (the piezo
range), so a line the actuator cannot cancel does not make the weights grow without bound.
"""
from __future__ import annotations

import cmath
import math
from collections.abc import Callable

import numpy as np

from . import kernels as kn

__all__ = ['AdaptiveFeedforward', 'feedforward_path', 'zoh_response']


def zoh_response(f_hz: float, ts_s: float) -> complex:
    """Fundamental-band response of a zero-order hold of period ``ts_s`` [s] at ``f_hz`` [Hz].

    ``(1 - exp(-j w T)) / (j w T)`` (= ``sinc(f T) exp(-j pi f T)``); 1 at ``f = 0``.

    Parameters
    ----------
    f_hz : float
        Frequency [Hz].
    ts_s : float
        Hold period [s].

    Returns
    -------
    complex
        The response [1].
    """
    x = 2.0 * math.pi * float(f_hz) * float(ts_s)
    if x == 0.0:
        return 1.0 + 0j
    return (1.0 - cmath.exp(-1j * x)) / (1j * x)


def feedforward_path(f_hz: float, ts_s: float,
                     path_response: Callable[[np.ndarray], np.ndarray],
                     feedback_response: Callable[[float], tuple] | None = None) -> complex:
    """Discrete path from the feedforward voltage to the measured detuning at ``f_hz`` [Hz/V].

    Parameters
    ----------
    f_hz : float
        Line frequency [Hz], below the Nyquist frequency of ``ts_s``.
    ts_s : float
        Period of the tuner loop (the feedforward's hold time) [s].
    path_response : callable
        Continuous frequency response piezo voltage -> detuning [Hz/V] (delay included),
        called with a 1-element array of frequencies [Hz].
    feedback_response : callable, optional
        ``f_hz -> (c_y, c_u)`` of the feedback law (``V_fb = c_y * detuning + c_u * V``);
        None for open loop.

    Returns
    -------
    complex
        ``G / (1 - c_u - G c_y)`` with ``G = path_response(f) * zoh_response(f, ts_s)`` (the
        sampled, held path in its fundamental band; aliasing neglected).
    """
    g = complex(np.asarray(path_response(np.array([float(f_hz)]))).ravel()[0])
    g *= zoh_response(f_hz, ts_s)
    if feedback_response is None:
        return g
    c_y, c_u = feedback_response(f_hz)
    return g / (1.0 - c_u - g * c_y)


class AdaptiveFeedforward:
    """Filtered-x LMS feedforward at one line frequency.

    Parameters
    ----------
    line_hz : float
        Line frequency ``f_0`` [Hz] (paper: 80).
    gain : float
        ``aff_gain`` ``g`` (dimensionless): the line decays with the time constant
        ``2 / (g w0)`` [s], i.e. ``1 / (pi g)`` line periods (module notes).
    ts_s : float
        Sampling period of the AFF (the tuner period) [s].
    path_gain_hz_per_v : float
        ``|P_hat|``, magnitude of the path estimate at the line [Hz/V], > 0.
    path_phase_rad : float
        ``arg P_hat`` [rad].
    amplitude_limit_v : float, optional
        Clamp of the output amplitude [V] (default: none).

    Attributes
    ----------
    a1, a2 : float
        LMS weights [V] of ``sin(theta)`` and ``cos(theta)``.
    """

    def __init__(self, line_hz: float, gain: float, ts_s: float, path_gain_hz_per_v: float,
                 path_phase_rad: float, amplitude_limit_v: float = math.inf) -> None:
        if not path_gain_hz_per_v > 0.0:
            raise ValueError(f'path_gain_hz_per_v must be > 0, got {path_gain_hz_per_v}')
        if gain < 0.0:
            raise ValueError(f'gain must be >= 0, got {gain}')
        if not ts_s > 0.0:
            raise ValueError(f'ts_s must be > 0, got {ts_s}')
        self.line_hz = float(line_hz)
        self.gain = float(gain)
        self.ts_s = float(ts_s)
        self.path_gain_hz_per_v = float(path_gain_hz_per_v)
        self.path_phase_rad = float(path_phase_rad)
        self.amplitude_limit_v = float(amplitude_limit_v)
        self._w0 = 2.0 * math.pi * self.line_hz
        # mu' = g w0 Ts / |P_hat|: time constant 2 / (g w0), independent of Ts and of |P|
        self._mu = self.gain * self._w0 * self.ts_s / self.path_gain_hz_per_v
        self.st = None
        self.bind(np.zeros(kn.PRM_SIZE), np.zeros(kn.ST_SIZE))

    def bind(self, prm, st) -> None:
        """Write the LMS constants into ``prm`` and keep the weights in ``st`` (they move)."""
        prm[kn.FF] = kn.FF_AFF
        prm[kn.W0] = self._w0
        prm[kn.MU] = self._mu
        prm[kn.CP] = math.cos(self.path_phase_rad)
        prm[kn.SP] = math.sin(self.path_phase_rad)
        prm[kn.LIM] = self.amplitude_limit_v
        if self.st is not None:
            st[kn.A1:kn.A2 + 1] = self.st[kn.A1:kn.A2 + 1]
        self.prm, self.st = prm, st

    @property
    def a1(self) -> float:
        """LMS weight of sin(theta) [V]."""
        return float(self.st[kn.A1])

    @a1.setter
    def a1(self, value: float) -> None:
        self.st[kn.A1] = value

    @property
    def a2(self) -> float:
        """LMS weight of cos(theta) [V]."""
        return float(self.st[kn.A2])

    @a2.setter
    def a2(self, value: float) -> None:
        self.st[kn.A2] = value

    def reset(self) -> None:
        """Zero the weights."""
        self.st[kn.A1:kn.A2 + 1] = 0.0

    def step(self, t_s: float, detuning_hz: float) -> float:
        """Update the weights with the detuning at ``t_s``; return the feedforward voltage.

        Parameters
        ----------
        t_s : float
            Time of the sample [s].
        detuning_hz : float
            Measured detuning [Hz].

        Returns
        -------
        float
            The feedforward piezo voltage [V].
        """
        return kn.aff_step(self.prm, self.st, float(t_s), float(detuning_hz))

"""The closed tuner loop (:class:`TunerLoop`, :func:`tuner_loop`): margins, bandwidths,
stationary and finite-window RMS, and the design crossover of the relative-order-one model."""
from __future__ import annotations

import math
from dataclasses import dataclass

import control as ct
import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from virtual_cavity.analysis.loop_analysis.closing import close_loop, critical_gain_factor
from virtual_cavity.analysis.loop_analysis.frequency import (
    crossings_hz,
    default_grid,
    first_rise_above_hz,
    margins_from_response,
    ss_response,
)
from virtual_cavity.analysis.loop_analysis.piezo_system import piezo_path, system_response
from virtual_cavity.analysis.loop_analysis.resampling import delayed_command, held_rate
from virtual_cavity.analysis.loop_analysis.tuner_law import feedback_law
from virtual_cavity.sim.scenario import Scenario

# --------------------------------------------------------------------------------------------
# the closed tuner loop


@dataclass
class TunerLoop:
    """Plant ``P`` (piezo + noise -> detuning), controller ``C_eq`` and the closed loop.

    ``closed`` has inputs ``[d, noise...]`` (``d`` an additive detuning disturbance [Hz]) and
    outputs ``[detuning_hz, piezo_v]``.
    """
    plant: ct.StateSpace
    controller: ct.StateSpace
    closed: ct.StateSpace
    delay_s: float
    label: str = ''

    # ---- frequency domain ----------------------------------------------------------------
    def loop_gain(self, f_hz) -> np.ndarray:
        """``L = -C_eq P`` at ``f_hz`` [Hz] (loop broken at the detuning measurement: ``P`` to
        the plant's last output, the estimate the tuner gets)."""
        fb = self.plant.noutputs - 1
        return -ss_response(self.controller, f_hz) * system_response(self.plant, f_hz, out=fb)

    def sensitivity(self, f_hz) -> np.ndarray:
        """``S = 1 / (1 + L)``: additive detuning disturbance -> closed-loop detuning."""
        return 1.0 / (1.0 + self.loop_gain(f_hz))

    # ---- stability -----------------------------------------------------------------------
    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of the closed loop (< 1: stable)."""
        a = np.asarray(self.closed.A)
        return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def margins(self, f_hz: np.ndarray | None = None) -> dict[str, float]:
        """Gain/phase/stability margins from the exact frequency response (python-control);
        the default grid ends below the Nyquist frequency of the loop's sampling."""
        f = self.grid() if f_hz is None else np.asarray(f_hz, float)
        m = margins_from_response(f, self.loop_gain(f))
        kc = critical_gain_factor(self.plant, self.controller)
        m['critical_gain_factor'] = kc
        m['gain_margin_db_scan'] = float(20 * math.log10(kc)) if 0 < kc < math.inf else kc
        return m

    def grid(self) -> np.ndarray:
        """The default frequency grid [Hz]: 1 Hz to 5 kHz, or to 0.999 x the Nyquist frequency
        of a tuner sampled slower than 10 kHz."""
        return default_grid(f_max=min(5000.0, 0.999 * 0.5 / self.closed.dt))

    def bandwidths(self, f_hz: np.ndarray | None = None) -> dict[str, object]:
        """Crossovers of |L| = 1, the -3 dB and 0 dB rise of |S|, the peak of |S|."""
        f = self.grid() if f_hz is None else np.asarray(f_hz, float)
        lg = np.abs(self.loop_gain(f))
        s = np.abs(1.0 / (1.0 + self.loop_gain(f)))
        i = int(np.argmax(s))
        return {'crossovers_hz': crossings_hz(f, lg, 1.0, 'down'),
                's_minus3db_hz': first_rise_above_hz(f, s, 1 / math.sqrt(2)),
                's_0db_hz': first_rise_above_hz(f, s, 1.0),
                's_peak_db': float(20 * math.log10(s[i])), 's_peak_hz': float(f[i])}

    # ---- stationary and finite-window statistics -----------------------------------------
    def _noise_cov(self):
        b = np.asarray(self.closed.B)[:, 1:]
        return b @ b.T

    def _stationary_cov(self):
        """(A, P_inf, c) of the stable closed loop: P_inf = A P_inf A^T + B_n B_n^T; None if
        there is no noise input."""
        a = np.asarray(self.closed.A)
        q = self._noise_cov()
        if q.size == 0:
            return None
        return a, solve_discrete_lyapunov(a, q), np.asarray(self.closed.C)[0]

    def stationary_rms_hz(self) -> float:
        """RMS of the closed-loop random (microphonics) detuning in the stationary state."""
        if not self.stable:
            return math.inf
        cov = self._stationary_cov()
        if cov is None:
            return 0.0
        _, pinf, c = cov
        return float(math.sqrt(max(c @ pinf @ c, 0.0)))

    def window_rms_hz(self, t0_s: float, t1_s: float, points: int = 61) -> float:
        """Expected RMS of the random detuning over ``[t0, t1]`` for a start from rest at t = 0.

        The state covariance from rest is ``P_k = P_inf - A^k P_inf A^kT``; its output variance
        is averaged over ``points`` instants of the window (the ensemble mean of the window's
        mean square).
        """
        if not self.stable:
            return math.inf
        cov = self._stationary_cov()
        if cov is None:
            return 0.0
        a, pinf, c = cov
        ts = self.closed.dt
        ks = np.linspace(t0_s / ts, t1_s / ts, points).round().astype(int)
        ak = np.linalg.matrix_power(a, int(ks[0]))
        step = int(ks[1] - ks[0]) if len(ks) > 1 else 0
        a_step = np.linalg.matrix_power(a, step) if step else np.eye(a.shape[0])
        vals = []
        for _ in ks:
            ca = c @ ak
            vals.append(c @ pinf @ c - ca @ pinf @ ca)
            ak = a_step @ ak
        return float(math.sqrt(max(np.mean(vals), 0.0)))

    def line_amplitude_hz(self, line_hz: float, amplitude_hz: float) -> float:
        """Steady-state amplitude of an additive detuning line after the loop: ``|S| A``."""
        return float(abs(self.sensitivity(np.array([line_hz]))[0]) * amplitude_hz)


#: the piezo paths built so far, by (plant parameters, rate divider, delay, modes): the paths
#: take most of a loop's construction and many loops share one (other controllers, open loop)
_PATHS: dict[tuple, ct.StateSpace] = {}
_PATHS_MAX = 64


def tuner_plant(p, div: int, total_s: float, modes: bool = True) -> ct.StateSpace:
    """The piezo path a tuner sampled every ``div`` steps sees through a whole transport delay
    of ``total_s`` [s]: whole tuner periods of the delay as a delay line at the tuner's rate
    (exact, and far smaller than the same delay at Ts), the rest inside the sampled path; the
    estimator of ``p.measurement`` included.  Built once per (``repr(p)``, div, delay, modes)."""
    key = (repr(p), int(div), float(total_s), bool(modes))
    if key not in _PATHS:
        if len(_PATHS) >= _PATHS_MAX:
            _PATHS.pop(next(iter(_PATHS)))
        q = int(math.floor(total_s / (div * p.ts_s) + 1e-9)) if div > 1 else 0
        _PATHS[key] = delayed_command(held_rate(piezo_path(
            p, total_s - q * div * p.ts_s, modes=modes, noise=modes, measured=True), div), q)
    return _PATHS[key]


def tuner_loop(sc: Scenario, delay_s: float | None = None, modes: bool = True,
               plant: ct.StateSpace | None = None) -> TunerLoop:
    """The linearised tuner loop of a scenario (its plant and its tuner controller).

    ``delay_s``: the loop's whole transport delay from the detuning sample to the piezo [s]
    (default the piezo's ``delay_s``; add a measured communication latency to it).  A tuner
    sampled every ``rate_divider`` steps sees the piezo path through :func:`held_rate` (its
    command held over its period), so the loop is exact at the tuner's own rate.  ``plant``
    (from :func:`piezo_path` of the same plant parameters and delay, at the tuner's rate) may
    be passed to avoid rebuilding it when only the controller changes.  The loop closes on the
    LLRF's detuning estimate of ``p.measurement`` (its sample and low-pass delay included,
    :mod:`~virtual_cavity.analysis.loop_analysis.estimator`), as in the simulator; the
    statistics are of the true detuning.
    """
    p = sc.plant
    if plant is None:
        total = p.piezo.delay_s if delay_s is None else float(delay_s)
        plant = tuner_plant(p, sc.tuner.rate_divider, total, modes)
    ctrl = feedback_law(sc.tuner, p)
    if not math.isclose(plant.dt, ctrl.dt, rel_tol=1e-12):
        raise ValueError(f'tuner_loop: the plant is sampled every {plant.dt:g} s, the tuner '
                         f'every {ctrl.dt:g} s (rate_divider {sc.tuner.rate_divider}: pass a '
                         f'plant from held_rate)')
    d = p.piezo.delay_s if delay_s is None else float(delay_s)
    return TunerLoop(plant, ctrl, close_loop(plant, ctrl), d,
                     label=f'scenario {sc.name}' + (f' ({sc.description})' if sc.description else ''))


def design_crossover_hz(kp: float, ki: float, ts_s: float, b_hz_per_s_v: float,
                        corner_hz: float, delay_s: float) -> float:
    """Crossover of the relative-order-one design loop: PI (Eq. 1) times ``b / (s + w_c)``.

    The delay does not change ``|L|``; it is there for the phase (kept for symmetry with the
    margins).  ``corner_hz`` = 0 is the pure integrator ``b / s``.
    """
    f = np.logspace(0, 4, 20001)
    w = 2 * math.pi * f
    z = np.exp(1j * w * ts_s)
    c = kp + ki * ts_s / (z - 1.0)
    g = b_hz_per_s_v / (1j * w + 2 * math.pi * corner_hz) * np.exp(-1j * w * delay_s)
    cr = crossings_hz(f, np.abs(c * g), 1.0, 'down')
    return cr[-1] if cr else math.nan

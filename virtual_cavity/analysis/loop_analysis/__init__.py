"""Linearised control loops of the virtual cavity (python-control), exact in discrete time.

Tuner loop
----------
The plant of the tuner loop is the piezo path of :mod:`virtual_cavity.model.mechanics` (20 modes plus
the quasi-static path ``k / (1 + s / w_c)``) with the actuator's transport delay ``D``, sampled
exactly as the simulator does: zero-order hold over ``Ts`` and the fractional delay
``D = (d + f) Ts`` split into two input matrices (modified z-transform; :func:`piezo_path`).
So ``P(z)`` here *is* the simulator's piezo path (no Pade approximation), and the microphonics
noise enters through the same input matrices and scales (``Mechanics.noise_scale``).  The
feedback law ``C(z)`` (:func:`feedback_law`) is built from the controller objects themselves:
the PI of the paper's Eq. 1, the tuner ADRC's exact-ZOH ESO in its current-measurement form
with the applied voltage as ESO input, and the adaptive feedforward as its exact LTI equivalent
(:func:`aff_equivalent`, the filtered-x LMS with a fixed reference is a resonator at the line).

With ``V = C_eq(z) y`` (the sign of the negative feedback is inside ``C_eq``) the loop gain is
``L = -C_eq P``, the sensitivity ``S = 1 / (1 + L)`` maps an additive detuning disturbance
(microphonics, the 80 Hz line, an injected test signal) to the closed-loop detuning.

Definitions used in the reproduction report (``vcav paper``):

- *crossover* ``f_c``: where ``|L|`` crosses 1 from above (every crossing is returned; the
  modal resonances and anti-resonances of the piezo path give several);
- *-3 dB frequency* ``f_S``: the first frequency where ``|S|`` rises to ``1/sqrt(2)``;
- *design (relative-order-one) bandwidth*: the crossover of the loop with the quasi-static
  piezo path and the delay only (the 20 modes removed): the paper's tuner design model
  ("relative order one").  This is the figure calibrated to the paper's 350 Hz
  (:mod:`virtual_cavity.analysis.calibrate`).

Neglected in the linear model: the Lorentz-force feedback (the RF loop holds |V| within 1e-4,
so ``E^2`` varies by < 2e-4 of 600 Hz), the piezo voltage limits, the AFF amplitude clamp.

RF loop
-------
On resonance the baseband cavity decouples into two equal channels ``P(s) = B0 / (s + w_half)``
(ZOH-sampled exactly); :func:`rf_loop` gives the PI and ADRC loop gains, margins and
closed-loop poles (with their equivalent continuous damping).

Modules
-------
=================  ==========================================================================
``frequency``      responses of discrete state-space systems, crossings, margins on a grid
``piezo_system``   the tuner loop's plant: the piezo path as the simulator samples it
``resampling``     a plant at the tuner's rate: the command held, whole periods of delay
``tuner_law``      the tuner's feedback law ``C_eq(z)`` from the controller objects
``closing``        the closed loop of a plant and a law, the critical gain factor
``tuner``          the closed tuner loop (:class:`TunerLoop`), its statistics, design crossover
``latency``        the critical loop delay and the margins with measured latencies
``rf``             the RF loop on resonance (:class:`RfLoop`)
=================  ==========================================================================

The names below are the package's API (``from virtual_cavity.analysis import loop_analysis as
la; la.tuner_loop(...)``); each is defined in one of the modules above.
"""
from __future__ import annotations

from virtual_cavity.analysis.loop_analysis.frequency import (
                                                             crossings_hz,
                                                             default_grid,
                                                             first_rise_above_hz,
                                                             margins_from_response,
                                                             ss_response,
)
from virtual_cavity.analysis.loop_analysis.latency import MAX_LATENCY_S, critical_delay_s, latency_margins
from virtual_cavity.analysis.loop_analysis.piezo_system import open_loop_rms_hz, piezo_path, system_response
from virtual_cavity.analysis.loop_analysis.resampling import delayed_command, held_rate
from virtual_cavity.analysis.loop_analysis.rf import RfLoop, rf_loop
from virtual_cavity.analysis.loop_analysis.tuner import TunerLoop, critical_gain_factor, design_crossover_hz, tuner_loop
from virtual_cavity.analysis.loop_analysis.tuner_law import aff_equivalent, feedback_law

__all__ = ['piezo_path', 'held_rate', 'delayed_command', 'feedback_law', 'aff_equivalent', 'TunerLoop',
           'tuner_loop', 'critical_delay_s', 'latency_margins', 'MAX_LATENCY_S',
           'RfLoop', 'rf_loop', 'crossings_hz', 'first_rise_above_hz', 'design_crossover_hz',
           'ss_response', 'system_response', 'default_grid', 'margins_from_response',
           'critical_gain_factor', 'close_loop', 'open_loop_rms_hz']

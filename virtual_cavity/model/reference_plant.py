"""The dense numpy reference of the plant, for the tests only (no engine runs it).

It is the plant as it was before the compiled step core (:mod:`virtual_cavity.model.stepcore`): the
mechanics as one dense (4n+k)x(4n+k) matrix-vector product per step (BLAS), the piezo delay line
a deque, the amplifier FIFO a deque.  The compiled plant (:class:`virtual_cavity.model.plant.Plant`)
must agree with it to 1e-12 relative in every series field (test_stepcore.py); the order of the
floating-point operations differs, so the last bits do.

The complete plant: amplifier -> cavity <-> mechanics <- piezo actuator, with microphonics.

One call of :meth:`Plant.step` advances the simulated time from t_k to t_k+1 = (k+1) Ts with
the drive and piezo command held over the step; :meth:`Plant.sample` gives the signals at t_k.
The detuning that the cavity sees over a step is the one at t_k (held), the Lorentz force over
a step is the one of |V(t_k)|^2 (held): both are exact zero-order holds at Ts = 1e-5 s, where
the mechanics (<= 1 kHz) move by less than 1 % of a period per step.
"""
from __future__ import annotations

import math

from virtual_cavity.model import cavity as cav
from virtual_cavity.model.amplifier import Amplifier
from virtual_cavity.model.beam import Beam
from virtual_cavity.model.mechanics import Mechanics
from virtual_cavity.model.microphonics import Microphonics
from virtual_cavity.model.params import PlantParams
from virtual_cavity.model.piezo import PiezoActuator
from virtual_cavity.model.plant import PlantSample
from virtual_cavity.model.reference_measurement import ReferenceMeasurement


class ReferencePlant:
    """Virtual cavity (dense reference).  ``ReferencePlant(params, seed)``; ``sample()``; ``step(drive, piezo_v)``."""

    def __init__(self, p: PlantParams, seed: int = 1):
        self.p = p
        self.ts_s = p.ts_s
        self.seed = seed
        self.cavity = cav.Cavity(p.electrical, p.ts_s)
        self.consts = self.cavity.c
        mic_rms = p.microphonics.rms_hz if p.microphonics.enabled else 0.0
        self.mech = Mechanics(p.mechanics, p.piezo, p.ts_s, mic_rms)
        self.piezo = PiezoActuator(p.piezo, p.ts_s)
        self.amp = Amplifier(p.amplifier, p.ts_s, cav.saturation_drive(p.amplifier, self.consts))
        self.beam = Beam(p.beam)
        self.micro = Microphonics(p.microphonics, self.mech.n_noise, p.ts_s, seed,
                                  noise_map=self.mech.noise_input)
        g = self.consts.gradient_mv_m_per_v
        self._g2 = g * g
        e_pre = p.electrical.pretune_field_v * g
        #: static detuning set by the motor tuner [Hz]: cancels the static LFD at pretune_field_v
        self.pretune_hz = -self.mech.static_lorentz_hz(e_pre)
        self.offset_hz = self.pretune_hz + p.electrical.detuning_offset_hz
        self.meas = ReferenceMeasurement(p.measurement, p.electrical, self.consts, p.ts_s, seed)
        self.reset()

    # ------------------------------------------------------------------------------------

    def reset(self) -> None:
        self.k = 0
        self.cavity.reset()
        self.mech.reset()
        self.piezo.reset()
        self.amp.reset()
        self.micro.reset()
        self.meas.reset()
        self._measured = None
        self._drive = 0j
        self._mech_k = -1
        self._above_t = None
        self.quench_onset_s = None
        self.w0 = self.cavity.w0_low
        self._update_detuning()

    def _update_detuning(self) -> None:
        lor, mic, pz = self.mech.parts()
        mic += self.micro.line_hz(self.k * self.ts_s, self.k)
        self._parts = (lor, mic, pz)
        self._det = self.offset_hz + lor + mic + pz

    @property
    def t_s(self) -> float:
        return self.k * self.ts_s

    @property
    def detuning_hz(self) -> float:
        return self._det

    @property
    def probe(self) -> complex:
        """The cavity voltage at t_k [V] (= ``sample().probe``, without building the sample)."""
        return self.cavity.v

    def sample(self) -> PlantSample:
        """The truth at t_k and its measurement (once per step)."""
        v = self.cavity.v
        fwd = self.cavity.forward(self._drive)
        lor, mic, pz = self._parts
        if self._measured is None or self._measured[0] != self.k:
            self._measured = (self.k, self.meas.measure(v, fwd, v - fwd, self._det))
        pm, fm, rm, de, hb = self._measured[1]
        return PlantSample(k=self.k, t_s=self.k * self.ts_s, probe=v, forward=fwd,
                           reflected=v - fwd, detuning_hz=self._det, lorentz_hz=lor,
                           microphonics_hz=mic, piezo_hz=pz, piezo_v=self.piezo.command_v,
                           drive=self._drive, probe_measured=pm, forward_measured=fm,
                           reflected_measured=rm, detuning_estimate_hz=de,
                           half_bandwidth_estimate_hz=hb)

    def step(self, drive: complex, piezo_v: float) -> None:
        """Apply ``drive`` (drive units) and the piezo command ``piezo_v`` [V] over one step."""
        self.piezo.command(float(piezo_v))
        self.step_mechanics()
        self.step_rf(drive)

    # The two halves of :meth:`step`, for a time master that computes the mechanics while it
    # waits for the drive, and that takes the piezo commands up to ``piezo_lead_steps`` late
    # (virtual_cavity.ros.cavity_node).  Same arithmetic in the same order: bit-identical.

    @property
    def piezo_lead_steps(self) -> int:
        """How many steps the plant may be advanced ahead of its piezo commands: the command of
        step j first acts in step j + d (d = whole samples of the piezo delay)."""
        return self.piezo.lead_steps

    def command_piezo(self, piezo_v: float) -> None:
        """The piezo command [V] of the next step not yet commanded (``piezo.n_commands``)."""
        self.piezo.command(float(piezo_v))

    def step_mechanics(self) -> None:
        """First half of step k: the mechanics over [t_k, t_k+1) (Lorentz force of |V(t_k)|^2,
        the delayed piezo voltage, microphonics).  Needs the piezo commands up to step
        k - piezo_lead_steps; the detuning the cavity sees over the step stays the one at t_k."""
        v_early, v_late = self.piezo.delayed()
        v = self.cavity.v
        e2 = (v.real * v.real + v.imag * v.imag) * self._g2
        self.mech.step(e2, v_early, v_late, self.micro.next_input())
        self._mech_k = self.k

    def step_rf(self, drive: complex) -> None:
        """Second half of step k: the drive over [t_k, t_k+1); the plant is then at t_k+1."""
        if self._mech_k != self.k:
            raise RuntimeError(f'step_rf at step {self.k} before step_mechanics')
        t = self.k * self.ts_s
        u = self.amp.push(complex(drive))
        self.cavity.step(self._det, u, self.beam.current(t), self._wall_rate(t))
        self._drive = u
        self.k += 1
        self._update_detuning()

    def _wall_rate(self, t: float):
        """w_RF / (2 Q0) over the step from t (None: the constant Q0 of QL): Q-slope, quench."""
        e = self.p.electrical
        q = self.p.quench
        if not (e.q0_slope_field_mv_m > 0 or q.field_mv_m > 0):
            return None
        g = self.consts.gradient_mv_m_per_v
        e2 = abs(self.cavity.v) ** 2 * g * g
        w0 = self.cavity.w0_low * (1.0 + (e2 / e.q0_slope_field_mv_m ** 2
                                          if e.q0_slope_field_mv_m > 0 else 0.0))
        if q.field_mv_m > 0:
            if self.quench_onset_s is None:
                if e2 >= q.field_mv_m ** 2:
                    self._above_t = t if self._above_t is None else self._above_t
                    if t - self._above_t >= q.dwell_s:
                        self.quench_onset_s = t
                else:
                    self._above_t = None
            if self.quench_onset_s is not None:
                frac = 1.0 if q.time_s <= 0 else min(1.0, (t - self.quench_onset_s) / q.time_s)
                w0q = 2.0 * math.pi * e.f_rf_hz / (2.0 * q.q0_quenched)
                w0 = w0 + frac * (w0q - w0)
        self.w0 = w0
        return w0

    # ---- model knowledge handed to model-based controllers -------------------------------

    @property
    def b0_per_s(self) -> float:
        return self.consts.b0_per_s


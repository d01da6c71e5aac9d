"""The complete plant: amplifier -> cavity <-> mechanics <- piezo actuator, with microphonics.

:class:`Plant` holds the model's constants and its state in the flat arrays of the compiled step
core (:mod:`virtual_cavity.model.stepcore`, where the order of operations of a step is written) and
calls its functions; every engine uses it, so every engine does the same arithmetic.  One call
of :meth:`Plant.step` advances the simulated time from t_k to t_k+1 = (k+1) Ts with the drive and
piezo command held over the step; :meth:`Plant.sample` gives the signals at t_k.  The detuning
that the cavity sees over a step is the one at t_k (held), the Lorentz force over a step is the
one of |V(t_k)|^2 (held): both are exact zero-order holds at Ts = 1e-5 s, where the mechanics
(<= 1 kHz) move by less than 1 % of a period per step.

The dense numpy model it replaced stays as the tests' reference
(:mod:`virtual_cavity.model.reference_plant`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from virtual_cavity.model import cavity as cav
from virtual_cavity.model import measurement as meas
from virtual_cavity.model.amplifier import lowpass_alpha
from virtual_cavity.model import stepcore as core
from virtual_cavity.model.mechanics import DelaySplit, mode_tables
from virtual_cavity.model.microphonics import Microphonics
from virtual_cavity.model.params import PlantParams


@dataclass(slots=True)
class PlantSample:
    """Signals at t_s = k * Ts: the plant's truth and what the LLRF measures of it
    (:mod:`virtual_cavity.model.measurement`).  Voltages are complex envelopes [V], detunings
    in Hz.

    Attributes
    ----------
    k : int
        Step.
    t_s : float
        Time k Ts [s].
    probe, forward, reflected : complex
        Cavity voltage, forward and reflected wave, referred to the probe [V].
    detuning_hz : float
        f_cavity - f_RF [Hz].
    lorentz_hz, microphonics_hz, piezo_hz : float
        Its Lorentz, microphonics and piezo parts [Hz].
    piezo_v : float
        Piezo command in effect (after clipping, before the delay) [V].
    drive : complex
        Drive that reached the cavity over the last step [drive units].
    probe_measured, forward_measured, reflected_measured : complex
        The probe, forward and reflected wave as the LLRF's receivers deliver them [V].
    detuning_estimate_hz : float
        The detuning the LLRF computes from the measured probe and forward [Hz] (what the
        tuner gets).
    half_bandwidth_estimate_hz : float
        The half bandwidth it computes with it [Hz] (0 with ``measurement.ideal``).
    """
    k: int
    t_s: float
    probe: complex
    forward: complex
    reflected: complex
    detuning_hz: float
    lorentz_hz: float
    microphonics_hz: float
    piezo_hz: float
    #: piezo command in effect (after clipping, before the delay) [V]
    piezo_v: float
    #: drive that reached the cavity over the last step (after the amplifier), drive units
    drive: complex
    probe_measured: complex = 0j
    forward_measured: complex = 0j
    reflected_measured: complex = 0j
    detuning_estimate_hz: float = 0.0
    half_bandwidth_estimate_hz: float = 0.0


def build_model(p: PlantParams, seed: int = 1, recorded_microphonics=None):
    """The compiled core's constants ``(mf, mi, rec, micro, pretune_hz)`` of a plant.

    ``micro`` is the :class:`Microphonics` source (seeded normals, replayed recording).

    Parameters
    ----------
    p : PlantParams
        The plant.
    seed : int
        Seed of the microphonics.
    recorded_microphonics : array_like, optional
        The replayed microphonics [Hz per sample] (``microphonics.source`` 'bag').

    Returns
    -------
    mf : ndarray of float
        The core's float constants (:mod:`virtual_cavity.model.stepcore` layout).
    mi : ndarray of int64
        Its integer constants.
    rec : ndarray of float
        The replayed microphonics [Hz] (empty without).
    micro : Microphonics
        The microphonics source.
    pretune_hz : float
        The motor pre-tune [Hz]: the static Lorentz detuning it cancels.
    """
    c = cav.constants(p.electrical)
    mic_on = p.microphonics.enabled
    tab = mode_tables(p.mechanics, p.piezo, p.ts_s, p.microphonics.rms_hz if mic_on else 0.0)
    n = len(p.mechanics.omega_n_rad_s)
    mic_modes = [k for k in range(n) if tab.noise_scale[k] > 0]
    nm = len(mic_modes)
    micro = Microphonics(p.microphonics, nm, p.ts_s, seed, recorded=recorded_microphonics)
    split = DelaySplit.of(p.piezo.delay_s, p.ts_s)

    mf = np.zeros(core.MF_SCALARS + core.MODE_COLS * n + 2 * nm)
    mf[core.TS] = p.ts_s
    mf[core.W_HALF] = c.w_half_rad_s
    mf[core.DECAY] = math.exp(-c.w_half_rad_s * p.ts_s)
    mf[core.B0] = c.b0_per_s
    mf[core.BEAM_GAIN] = c.beam_gain_per_s
    mf[core.FWD_GAIN] = c.forward_v_per_drive
    mf[core.G2] = c.gradient_mv_m_per_v ** 2
    mp = p.microphonics
    mf[core.LINE_AMP] = mp.line_amplitude_hz
    mf[core.LINE_W] = 2 * math.pi * mp.line_hz
    mf[core.LINE_PHASE] = math.radians(mp.line_phase_deg)
    b = p.beam
    mf[core.BEAM_RE] = 2.0 * b.current_a * math.cos(math.radians(b.phase_deg))
    mf[core.BEAM_IM] = 2.0 * b.current_a * math.sin(math.radians(b.phase_deg))
    mf[core.BEAM_ON] = b.on_s
    mf[core.BEAM_OFF] = b.off_s
    mf[core.BEAM_A] = b.current_a
    a = p.amplifier
    mf[core.AMP_ALPHA] = lowpass_alpha(a.bandwidth_hz, p.ts_s)
    mf[core.AMP_SAT] = cav.saturation_drive(p.amplifier, c)
    mf[core.AMP_RAPP] = a.rapp_smoothness
    e = p.electrical
    w_rf = 2.0 * math.pi * e.f_rf_hz
    mf[core.W_EXT] = w_rf / (2.0 * c.q_ext)
    mf[core.W0] = w_rf / (2.0 * e.q0)
    mf[core.QSLOPE] = 1.0 / e.q0_slope_field_mv_m ** 2 if e.q0_slope_field_mv_m > 0 else 0.0
    qp = p.quench
    mf[core.QUENCH_E2] = qp.field_mv_m ** 2
    mf[core.QUENCH_DWELL] = qp.dwell_s
    mf[core.QUENCH_TIME] = qp.time_s
    mf[core.W0_QUENCHED] = w_rf / (2.0 * qp.q0_quenched)
    pz = p.piezo
    mf[core.PZ_VMIN] = pz.v_min
    mf[core.PZ_VMAX] = pz.v_max
    mf[core.PZ_LAG] = math.exp(-p.ts_s / pz.lag_s) if pz.lag_s > 0 else 0.0
    mf[core.Q_PHI] = tab.q_phi
    mf[core.Q_EARLY] = tab.q_gam_early
    mf[core.Q_LATE] = tab.q_gam_late
    kl = np.asarray(p.mechanics.lorentz_hz_per_mv_m2, float)
    kp = np.asarray(p.mechanics.piezo_hz_per_v, float)
    modes = mf[core.MF_SCALARS:core.MF_SCALARS + core.MODE_COLS * n].reshape(n, core.MODE_COLS)
    modes[:, 0:4] = tab.phi.reshape(n, 4)
    modes[:, 4:6] = tab.gam * -kl[:, None]
    modes[:, 6:8] = tab.gam_early * kp[:, None]
    modes[:, 8:10] = tab.gam_late * kp[:, None]
    off_mic = core.MF_SCALARS + core.MODE_COLS * n
    for i, k in enumerate(mic_modes):
        mf[off_mic + 2 * i:off_mic + 2 * i + 2] = tab.gam[k] * tab.noise_scale[k]

    mi = np.zeros(core.MI_SCALARS + nm, dtype=np.int64)
    mi[core.N_MODES] = n
    mi[core.N_MIC] = nm
    mi[core.DELAY_WHOLE] = split.whole
    mi[core.HIST_LEN] = split.whole + 2
    mi[core.AMP_LATENCY] = a.latency_samples
    mi[core.HAS_QS] = int(tab.has_qs)
    mi[core.RANDOM_ON] = int(micro.random_enabled and nm > 0)
    mi[core.HAS_REC] = int(micro.recorded is not None)
    mi[core.LINE_ON] = int(mic_on and mp.line_amplitude_hz != 0)
    mi[core.OFF_HIST] = core.SF_SCALARS + core.STATE_COLS * n
    mi[core.OFF_FIFO] = mi[core.OFF_HIST] + mi[core.HIST_LEN]
    mi[core.OFF_MIC] = off_mic
    mi[core.DYN_Q0] = int(mf[core.QSLOPE] > 0 or mf[core.QUENCH_E2] > 0)
    mi[core.MI_SCALARS:] = mic_modes
    rec = micro.recorded if micro.recorded is not None else np.zeros(0)
    return mf, mi, np.ascontiguousarray(rec, dtype=float), micro, pretune_hz(p)


class Plant:
    """Virtual cavity.  ``Plant(params, seed)``; ``sample()``; ``step(drive, piezo_v)``.

    ``recorded_microphonics`` [Hz per sample]: the disturbance replayed when
    ``microphonics.source`` is 'bag' (:func:`virtual_cavity.sim.engine.make_plant` reads it).

    Parameters
    ----------
    p : PlantParams
        The plant (sample time [s], cavity, mechanics, piezo, amplifier, beam, microphonics).
    seed : int
        Seed of the microphonics.
    recorded_microphonics : array_like, optional
        The replayed microphonics [Hz per sample].
    """

    def __init__(self, p: PlantParams, seed: int = 1, recorded_microphonics=None):
        self.p = p
        self.ts_s = p.ts_s
        self.seed = seed
        self.consts = cav.constants(p.electrical)
        self.mf, self.mi, self.rec, self.micro, self.pretune_hz = build_model(p, seed,
                                                                     recorded_microphonics)
        #: static detuning [Hz]: the motor pre-tune plus the configured offset
        self.offset0_hz = static_detuning_hz(p, self.pretune_hz)
        self._out = np.zeros(10)
        self._no_normals = np.zeros((1, max(1, int(self.mi[core.N_MIC]))))
        #: the LLRF's front end (its constants ``mm``, state ``ms`` and noise stream)
        self.meas = meas.Measurement(p.measurement, p.electrical, self.consts, p.ts_s, seed)
        self._mout = np.zeros(meas.OUT_SIZE)
        self.reset()

    def reset(self) -> None:
        """Back to t = 0: field and mechanics at rest, microphonics at the start of the stream."""
        self.sf, self.si = core.new_state(self.mi, self.offset0_hz)
        self.sf[core.W0_NOW] = self.mf[core.W0]
        self.micro.reset()
        self.meas.reset()
        core.update_detuning(self.mf, self.mi, self.sf, self.si, self.rec)

    # ---- state ---------------------------------------------------------------------------

    @property
    def k(self) -> int:
        """The step the plant is at (t = k Ts)."""
        return int(self.si[core.K])

    @property
    def t_s(self) -> float:
        """Simulated time k Ts [s]."""
        return self.k * self.ts_s

    @property
    def detuning_hz(self) -> float:
        """The detuning at t_k [Hz]."""
        return float(self.sf[core.DET])

    @property
    def offset_hz(self) -> float:
        """The static detuning in force [Hz] (the engine's detuning injection changes it)."""
        return float(self.sf[core.OFFSET])

    @offset_hz.setter
    def offset_hz(self, value: float) -> None:
        """Set the static detuning [Hz]."""
        self.sf[core.OFFSET] = value

    @property
    def probe(self) -> complex:
        """The cavity voltage at t_k [V] (= ``sample().probe``, without building the sample)."""
        return complex(self.sf[core.V_RE], self.sf[core.V_IM])

    @property
    def clip_count(self) -> int:
        """Piezo commands clipped to the voltage limits so far."""
        return int(self.si[core.CLIPS])

    @property
    def at_limit_count(self) -> int:
        """Piezo commands at or beyond a voltage limit so far (the saturation check reads it)."""
        return int(self.si[core.AT_LIMIT])

    @property
    def wall_rate_rad_s(self) -> float:
        """The wall decay rate w_RF / (2 Q0) [rad/s] in force over the last step (the Q-slope
        and the quench make it change; P_wall = 2 w0 |V|^2 / (w_RF (R/Q)))."""
        return float(self.sf[core.W0_NOW])

    @property
    def quench_onset_s(self) -> float | None:
        """When the cavity quenched [s], None if it has not."""
        t = float(self.sf[core.QUENCH_T])
        return t if t >= 0 else None

    @property
    def drive_off_s(self) -> float | None:
        """The first step start after the quench onset with the drive exactly 0 [s] (the LLRF's
        quench detector switched it off), None if none."""
        t = float(self.sf[core.DRIVE_OFF_T])
        return t if t >= 0 else None

    @property
    def piezo_command_v(self) -> float:
        """The latest piezo command given, after clipping [V]."""
        return float(self.sf[core.CMD_V])

    def measured(self) -> np.ndarray:
        """What the LLRF measures at t_k (:func:`virtual_cavity.model.measurement.measure_into`:
        probe, forward, reflected re/im [V], detuning and half-bandwidth estimates [Hz]),
        computed once per step however often it is asked (a view, valid until the next call).

        Returns
        -------
        ndarray, shape (OUT_SIZE,)
            The measurement of step k.
        """
        k = self.k
        m = self.meas
        core.sample_into(self.mf, self.sf, self._out)
        if int(m.ms[meas.MEAS_K]) == k:
            block, row = self._no_normals, 0
        else:
            block, row = m.normal_row()
        meas.measure_into(m.mm, m.ms, k, self._out, block, row, self._mout)
        return self._mout

    def sample(self) -> PlantSample:
        """The signals at t_k: the truth and the measurement.

        Returns
        -------
        PlantSample
            Probe, forward and reflected wave [V], detuning and its parts [Hz], piezo [V]; the
            measured probe, forward, reflected [V] and the estimates [Hz].
        """
        mo = self.measured()
        o = self._out
        k = self.k
        return PlantSample(k=k, t_s=k * self.ts_s, probe=complex(o[0], o[1]),
                           forward=complex(o[2], o[3]), reflected=complex(o[4], o[5]),
                           detuning_hz=float(o[6]), lorentz_hz=float(o[7]),
                           microphonics_hz=float(o[8]), piezo_hz=float(o[9]),
                           piezo_v=self.piezo_command_v,
                           drive=complex(self.sf[core.U_RE], self.sf[core.U_IM]),
                           probe_measured=complex(mo[0], mo[1]),
                           forward_measured=complex(mo[2], mo[3]),
                           reflected_measured=complex(mo[4], mo[5]),
                           detuning_estimate_hz=float(mo[6]),
                           half_bandwidth_estimate_hz=float(mo[7]))

    # ---- stepping ------------------------------------------------------------------------

    def step(self, drive: complex, piezo_v: float) -> None:
        """Apply ``drive`` and the piezo command ``piezo_v`` over one step.

        Parameters
        ----------
        drive : complex
            The LLRF drive [drive units].
        piezo_v : float
            The tuner's piezo command [V].
        """
        self.command_piezo(piezo_v)
        self.step_mechanics()
        self.step_rf(drive)

    # The parts of :meth:`step`, for a time master that computes the mechanics while it waits
    # for the drive, and that takes the piezo commands up to ``piezo_lead_steps`` late
    # (virtual_cavity.ros.cavity_node).  The same compiled functions as step: the same bits.

    @property
    def piezo_lead_steps(self) -> int:
        """How many steps the plant may be advanced ahead of its piezo commands: the command of
        step j first acts in step j + d (d = whole samples of the piezo delay)."""
        return int(self.mi[core.DELAY_WHOLE])

    @property
    def n_commands(self) -> int:
        """Piezo commands given so far (= the step the next command is for)."""
        return int(self.si[core.N_CMD])

    def command_piezo(self, piezo_v: float) -> None:
        """The piezo command of the next step not yet commanded (:attr:`n_commands`).

        Parameters
        ----------
        piezo_v : float
            The command [V].

        Raises
        ------
        RuntimeError
            The delay line holds no more commands ahead of the mechanics.
        """
        if core.command_piezo(self.mf, self.mi, self.sf, self.si, float(piezo_v)) != core.OK:
            raise RuntimeError(f'piezo command of step {self.n_commands} given before the '
                               f'mechanics of step {self.n_commands - 1}: the delay line holds '
                               f'no more')

    def step_mechanics(self) -> None:
        """First half of step k: the mechanics over [t_k, t_k+1) (Lorentz force of |V(t_k)|^2,
        the delayed piezo voltage, microphonics).  Needs the piezo commands up to step
        k - piezo_lead_steps; the detuning the cavity sees over the step stays the one at t_k."""
        if self.mi[core.RANDOM_ON]:
            block, row = self.micro.normal_row()
        else:
            block, row = self._no_normals, 0
        if core.step_mechanics(self.mf, self.mi, self.sf, self.si, block, row) != core.OK:
            raise RuntimeError(f'piezo command of step {self.k - self.piezo_lead_steps} not '
                               f'given yet (the actuator may run only {self.piezo_lead_steps} '
                               f'steps ahead)')

    def step_rf(self, drive: complex) -> None:
        """Second half of step k: the drive over [t_k, t_k+1); the plant is then at t_k+1.

        Parameters
        ----------
        drive : complex
            The LLRF drive [drive units].

        Raises
        ------
        RuntimeError
            Called before :meth:`step_mechanics` of the step.
        """
        drive = complex(drive)
        if core.step_rf(self.mf, self.mi, self.sf, self.si, self.rec, drive.real,
                        drive.imag) != core.OK:
            raise RuntimeError(f'step_rf at step {self.k} before step_mechanics')

    def normals(self, n: int) -> np.ndarray:
        """The microphonics normals of the next ``n`` steps (for a block of steps).

        Parameters
        ----------
        n : int
            Steps.

        Returns
        -------
        ndarray
            (n, modes driven) unit normals; a (1, 1) zero block when the random part is off.
        """
        if self.mi[core.RANDOM_ON]:
            return self.micro.normals(n)
        return self._no_normals

    def measurement_normals(self, n: int) -> np.ndarray:
        """The receivers' noise of the next ``n`` steps (for a block of steps).

        Parameters
        ----------
        n : int
            Steps.

        Returns
        -------
        ndarray
            (n, 6) unit normals; a (1, 6) zero block with ``measurement.ideal``.
        """
        return self.meas.normals(n)

    # ---- model knowledge handed to model-based controllers -------------------------------

    @property
    def b0_per_s(self) -> float:
        """The RF plant's B0 [V/s per drive unit]."""
        return self.consts.b0_per_s


def pretune_hz(p: PlantParams) -> float:
    """The motor pre-tune [Hz]: the static Lorentz detuning -sum(KL) E^2 that it cancels at
    ``electrical.pretune_field_v`` (E the gradient there).

    Parameters
    ----------
    p : PlantParams
        The plant.

    Returns
    -------
    float
        sum(KL) E^2 [Hz].
    """
    c = cav.constants(p.electrical)
    e_pre = p.electrical.pretune_field_v * c.gradient_mv_m_per_v
    return math.fsum(np.asarray(p.mechanics.lorentz_hz_per_mv_m2, float)) * e_pre ** 2


def static_detuning_hz(p: PlantParams, pretune: float | None = None) -> float:
    """The static detuning of the plant [Hz]: the motor pre-tune plus
    ``electrical.detuning_offset_hz`` (the offset of the detuning's sum of parts:
    ((offset + Lorentz) + microphonics) + piezo).

    Parameters
    ----------
    p : PlantParams
        The plant.
    pretune : float, optional
        The pre-tune [Hz] when known (:func:`pretune_hz`).

    Returns
    -------
    float
        The offset [Hz].
    """
    return (pretune_hz(p) if pretune is None else pretune) + p.electrical.detuning_offset_hz


def b0_per_s(p: PlantParams) -> float:
    """The RF plant's B0 = R_L w_half / m.

    Parameters
    ----------
    p : PlantParams
        The plant.

    Returns
    -------
    float
        B0 [V/s per drive unit].
    """
    return cav.constants(p.electrical).b0_per_s

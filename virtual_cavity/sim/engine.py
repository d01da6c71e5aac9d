"""In-process engine: the plant and both controllers in one loop, without ROS.

At step k (t_k = k Ts): the plant gives its sample; the LLRF controller answers the probe; every
``rate_divider`` steps the tuner answers the detuning (the last answer is held in between); the
plant applies both over [t_k, t_k+1).  With the built-in controllers a whole block of steps is
one call of the compiled loop (:mod:`virtual_cavity.sim.blockloop`).  The ROS 2 nodes do exactly
this, one message at a time, through the same compiled functions, so both engines give
bit-identical series for the same scenario, whatever the BLAS kernel.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

import llrf_controller
import tuner_controller
from tuner_controller import tuner_plant_info
from virtual_cavity.model import measurement as meas
from virtual_cavity.model import stepcore as core
from virtual_cavity.model.microphonics import DisturbanceExhausted
from virtual_cavity.sim.scenario import Scenario
from virtual_cavity.model.plant import Plant, b0_per_s
from virtual_cavity.sim.blockloop import run_block
from virtual_cavity.sim.progress import Progress
from virtual_cavity.sim.recording import recorded_microphonics
from virtual_cavity.sim.result import RunResult
from virtual_cavity.sim.series import BLOCK_STEPS, Series


def make_plant(sc: Scenario) -> Plant:
    """The plant of a scenario, with its replayed disturbance when ``microphonics.source`` is
    'bag' (read from ``microphonics.bag_path``)."""
    p = sc.plant
    recorded = None
    if p.microphonics.enabled and p.microphonics.source == 'bag':
        recorded = read_recorded(p.microphonics.bag_path, p.ts_s)
    return Plant(p, seed=sc.run.seed, recorded_microphonics=recorded)


#: the replayed disturbances read: (bag path, Ts, the bag's metadata mtime) -> samples, the
#: least recently used dropped beyond RECORDED_CACHE_SAMPLES (the newest always kept)
_RECORDED: OrderedDict[tuple, np.ndarray] = OrderedDict()
#: the samples the cache holds at most (2**24: 134 MB; a cryomodule of 8 cavities replaying a
#: recording each and a shared one for 10 s holds 9e6)
RECORDED_CACHE_SAMPLES = 2 ** 24
_RECORDED_LOCK = threading.Lock()


def read_recorded(bag_path: str, ts_s: float) -> np.ndarray:
    """recorded_microphonics, read once per bag (a sweep replays one bag in every point; a
    cryomodule checks its recordings before the run, then the run and its open-loop twin read
    them in two threads; the bag's metadata.yaml changing re-reads it); a copy for every
    plant.  Under a lock: the twin's thread waits for the run's read instead of reading too."""
    meta = Path(bag_path) / 'metadata.yaml'
    key = (str(bag_path), float(ts_s), meta.stat().st_mtime_ns if meta.is_file() else None)
    with _RECORDED_LOCK:
        rec = _RECORDED.get(key)
        if rec is None:
            rec = recorded_microphonics(bag_path, ts_s)
            _RECORDED[key] = rec
            while (len(_RECORDED) > 1
                   and sum(len(a) for a in _RECORDED.values()) > RECORDED_CACHE_SAMPLES):
                _RECORDED.popitem(last=False)
        _RECORDED.move_to_end(key)
    return rec.copy()


def make_objects(sc: Scenario):
    """The plant and the two controllers of a scenario, as every engine builds them."""
    p = sc.plant
    plant = make_plant(sc)
    llrf = llrf_controller.make_controller(sc.llrf, p.ts_s, b0_per_s(p), plant=p)
    div = sc.tuner.rate_divider
    tuner = tuner_controller.make_controller(sc.tuner, p.ts_s * div, tuner_plant_info(p, div))
    return plant, llrf, tuner


#: the saturation check's window, in units of run.saturation_limit_s
SATURATION_WINDOW_FACTOR = 3


class DivergenceCheck:
    """Stop a run whose field or detuning leaves the physical range, or becomes non-finite, or
    whose piezo is held at its voltage limits (a limit cycle that the clipping keeps bounded).

    Called every ``check_every`` samples by both engines with the same values, so both stop at
    the same sample; the decision is the compiled :func:`virtual_cavity.model.stepcore.divergence_code`
    in both.  Saturation: the plant counts the steps with the piezo command at or beyond a
    limit; when more than ``run.saturation_limit_s`` worth of steps (2000) are at a limit within
    the last ``3 x run.saturation_limit_s`` (60 ms, a sliding window of check periods), the run is
    reported unstable: a piezo held at its limit is caught after 20 ms as before, a limit cycle
    at its limit half of the time after about 40 ms (before: never, when it left the limit once
    in a 1 ms period), a start-up transient at the limit for less than 20 ms never.  ``plant``
    None: no saturation check.

    The check goes on after a run that it let finish: :func:`virtual_cavity.sim.verdict.judge`
    counts the same samples (the piezo command at or beyond a limit, the piezo model's
    ``at_limit_count``) over the whole metrics window and calls the run ``saturated`` when they
    are more than ``run.saturation_fraction`` (5 %) of it: a limit cycle on the rails for less
    than a third of every 60 ms (issue 22's tuner PI at kp 0.25, ki 3000: 28 % of the window)
    passes the sliding window and is caught there.
    """

    def __init__(self, sc: Scenario, check_every: int = 100, plant=None):
        self.v_max = sc.run.divergence_field_factor * max(sc.llrf.setpoint_v, 1.0)
        self.det_max = sc.run.divergence_detuning_hz
        self.check_every = check_every
        self.ts_s = sc.plant.ts_s
        self.plant = plant
        period_s = check_every * sc.plant.ts_s
        limit_calls = (max(1, int(math.ceil(sc.run.saturation_limit_s / period_s - 1e-9)))
                       if sc.run.saturation_limit_s > 0 and plant is not None else 0)
        sat_calls = SATURATION_WINDOW_FACTOR * limit_calls
        sat_steps = round(sc.run.saturation_limit_s / sc.plant.ts_s) if limit_calls else 0
        self.cp = np.array([self.v_max, self.det_max, float(check_every), float(sat_calls),
                            float(sat_steps)])
        self.cs = np.zeros(core.CS_RING + max(1, sat_calls))

    def __call__(self, probe: complex, detuning_hz: float, drive: complex) -> str:
        count = self.plant.at_limit_count if self.plant is not None else 0
        off = float(self.plant.sf[core.DRIVE_OFF_T]) if self.plant is not None else -1.0
        code = core.divergence_code(self.cp, self.cs, probe.real, probe.imag, float(detuning_hz),
                                    drive.real, drive.imag, count, off)
        return self.reason(code)

    @staticmethod
    def status(code: int) -> str:
        """The run status of a stopping code: 'quench' (a quench, and the LLRF switched the
        drive off), else 'unstable'."""
        return "quench" if code == core.QUENCH else "unstable"

    def reason(self, code: int) -> str:
        """The message of a divergence code ('' when healthy)."""
        value = self.cs[core.CS_VALUE]
        if code == core.HEALTHY:
            return ''
        if code == core.QUENCH:
            return quench_reason(self.plant)
        if code == core.NON_FINITE:
            return 'non-finite state (NaN or infinity)'
        if code == core.FIELD:
            return f'|V| = {value:.4g} V exceeds {self.v_max:.4g} V (divergence_field_factor)'
        if code == core.DETUNING:
            return f'|detuning| = {value:.4g} Hz exceeds {self.det_max:.4g} Hz'
        window_s = self.cp[core.CP_SAT_CALLS] * self.check_every * self.ts_s
        return (f'piezo voltage at its limits on {int(value)} of the steps of the last '
                f'{window_s * 1e3:g} ms (more than run.saturation_limit_s worth, '
                f'{int(self.cp[core.CP_SAT_STEPS])}): a limit cycle, or a disturbance beyond the '
                f'actuator range')


def quench_info(plant) -> dict | None:
    """The quench of a run (None: none): its onset [s], the quench gradient [MV/m], and when
    the drive was switched off [s] (None: not switched off) with the detection time [s]."""
    if plant is None or plant.quench_onset_s is None:
        return None
    onset, off = plant.quench_onset_s, plant.drive_off_s
    return {'onset_s': onset, 'drive_off_s': off,
            'detection_time_s': None if off is None else off - onset,
            'threshold_mv_m': plant.p.quench.field_mv_m}


def quench_reason(plant) -> str:
    """The status reason of a run that ended with a quench."""
    q = quench_info(plant)
    if q is None:
        return 'quench'
    det = ('' if q['drive_off_s'] is None else
           f"; the LLRF's quench detector switched the drive off at t = {q['drive_off_s']:.6f} s, "
           f"{q['detection_time_s'] * 1e6:.0f} us after the onset")
    return (f"quench at t = {q['onset_s']:.6f} s (gradient at or above {q['threshold_mv_m']:g} "
            f"MV/m{det})")


def compiled_controllers(llrf, tuner) -> bool:
    """True when both controllers are built-in ones, which the compiled block loop runs."""
    return (type(llrf) in (llrf_controller.IqPiController, llrf_controller.RfAdrc)
            and type(tuner) is tuner_controller.TunerController)


def run_inprocess(sc: Scenario, duration_s: float | None = None, progress: bool = False,
                  check_every: int = 100, sinks: Sequence = (), keep_series: bool = True,
                  block_steps: int = BLOCK_STEPS,
                  detuning_injection_hz: np.ndarray | None = None,
                  stop: Callable[[], bool] | None = None,
                  llrf=None, tuner=None) -> RunResult:
    """Run ``sc`` for ``duration_s`` (default: the scenario's) and return the series.

    The series is produced in blocks of ``block_steps`` samples; each block is handed to every
    sink (``sink.write_block(block, k0)``, e.g. a :class:`virtual_cavity.sim.recording.BagSink`) as
    soon as it is complete, so a long run can be streamed to disk with ``keep_series=False`` and
    bounded memory.  The divergence check runs every ``check_every`` samples.  On an exception
    (KeyboardInterrupt included) the samples computed so far still reach the sinks.

    With the built-in controllers a block is one call of the compiled loop
    (:func:`virtual_cavity.sim.blockloop.run_block`).  ``llrf`` / ``tuner`` (optional): controller
    objects of your own, with the interface of the built-in ones (``step(t_s, probe_i_v,
    probe_q_v) -> (drive_i, drive_q)``, ``step(t_s, detuning_hz) -> piezo_v``), used instead of
    the scenario's; the loop then calls them each step around the compiled plant, in the same
    order (docs/model.md, "Step order").

    ``detuning_injection_hz`` (optional, one value per sample): an additive detuning [Hz] that
    both the cavity and the tuner see from sample 1 on (through the plant's static offset), for
    measuring the tuner loop's sensitivity; sample 0 is the plant's initial state.

    ``stop`` (optional): asked after every block; True ends the run there with status
    'interrupted' (e.g. set by a SIGTERM handler: the run ends cleanly, every sink gets every
    sample computed).
    """
    duration = sc.run.duration_s if duration_s is None else duration_s
    ts = sc.plant.ts_s
    n = int(round(duration / ts))
    # (the construction uses no BLAS: virtual_cavity.model.discretise)
    plant, llrf_b, tuner_b = make_objects(sc)
    llrf = llrf_b if llrf is None else llrf
    tuner = tuner_b if tuner is None else tuner
    rec = plant.micro.recorded
    if rec is not None and len(rec) < n:
        raise DisturbanceExhausted(
            f'microphonics.bag_path {sc.plant.microphonics.bag_path}: the recording has '
            f'{len(rec)} samples ({len(rec) * ts:g} s), the run needs {n} ({duration:g} s)')
    inj = detuning_injection_hz
    if inj is not None and len(inj) < n:
        raise ValueError(f'detuning_injection_hz has {len(inj)} samples, the run needs {n}')
    inj = np.zeros(0) if inj is None else np.ascontiguousarray(inj, dtype=float)
    check = DivergenceCheck(sc, check_every, plant)
    B = max(1, min(block_steps, n))
    # the blocks are views into the whole series when it is kept (no copy), else one buffer
    whole = Series.empty(n, ts) if keep_series else None
    buf = None if keep_series else Series.empty(B, ts)
    bar = Progress(n, f'scenario {sc.name}', enabled=progress)
    status, reason, stopped = 'completed', '', None
    step_block = (_compiled_block(plant, llrf, tuner, sc, check, inj, n)
                  if compiled_controllers(llrf, tuner)
                  else _python_block(plant, llrf, tuner, sc, check, inj, n))
    k0 = 0
    try:
        while k0 < n:
            m = min(B, n - k0)
            blk = (Series(ts, {f: a[k0:k0 + m] for f, a in whole.data.items()})
                   if keep_series else buf)
            try:
                done, code = step_block(blk, m)
            except BaseException:
                # the samples computed so far still reach the sinks
                done = getattr(step_block, 'partial', 0)
                if done:
                    part = blk.truncated(done)
                    for sink in sinks:
                        sink.write_block(part, k0)
                raise
            part = blk if done == len(blk) else blk.truncated(done)
            for sink in sinks:
                sink.write_block(part, k0)
            k0 += done
            bar.update(m)
            if code != core.HEALTHY:
                if code < 0:
                    raise RuntimeError(f'the plant refused step {k0 - 1} (code {-code})')
                status, reason, stopped = check.status(code), check.reason(code), (k0 - 1) * ts
                break
            if stop is not None and k0 < n and stop():
                status, reason, stopped = 'interrupted', 'stopped by the caller', (k0 - 1) * ts
                break
    finally:
        bar.close()
    ser = whole.truncated(k0) if keep_series else Series.empty(0, ts)
    return RunResult(sc, ser, status, reason, stopped, piezo_clip_count=plant.at_limit_count,
                     quench=quench_info(plant))


def _block_arrays(blk: Series):
    d = blk.data
    return (d['t_s'], d['probe'], d['forward'], d['reflected'], d['drive'], d['detuning_hz'],
            d['lorentz_hz'], d['microphonics_hz'], d['piezo_hz'], d['piezo_v'],
            d['probe_measured'], d['forward_measured'], d['reflected_measured'],
            d['detuning_estimate_hz'], d['half_bandwidth_estimate_hz'])


def _compiled_block(plant, llrf, tuner, sc, check, inj, n):
    """``step_block(blk, m) -> (done, code)``: m steps of the compiled loop into ``blk``."""
    hold = np.zeros(1)
    offset0 = plant.offset_hz
    div = sc.tuner.rate_divider

    def step_block(blk, m):
        me = plant.meas
        return run_block(plant.mf, plant.mi, plant.sf, plant.si, plant.rec, plant.normals(m),
                         me.mm, me.ms, plant.measurement_normals(m), inj, n, offset0,
                         llrf.kind, llrf.prm, llrf.st, tuner.prm, tuner.st, div, 0, hold,
                         check.cp, check.cs, *_block_arrays(blk), m)
    return step_block


def _python_block(plant, llrf, tuner, sc, check, inj, n):
    """The same loop as :func:`virtual_cavity.sim.blockloop.run_block`, with controllers called
    from Python each step (a controller of the user's own) around the compiled plant."""
    mf, mi, sf, si, rec = plant.mf, plant.mi, plant.sf, plant.si, plant.rec
    mm, ms = plant.meas.mm, plant.meas.ms
    ts = plant.ts_s
    sample_into, advance, measure_into = core.sample_into, core.advance, meas.measure_into
    llrf_step, tuner_step = llrf.step, tuner.step
    offset0 = plant.offset_hz
    div = sc.tuner.rate_divider
    check_every = check.check_every
    cp, cs = check.cp, check.cs
    has_inj = len(inj) > 0
    out = np.empty(10)
    mo = np.empty(meas.OUT_SIZE)
    held_v = 0.0          # the tuner's last answer, held from block to block [V]

    def step_block(blk, m):
        nonlocal held_v
        (t_a, pr, fw, rf, dr, det_a, lor_a, mic_a, pz_a, pv_a,
         pm, fm, rm, de, hb) = _block_arrays(blk)
        normals = plant.normals(m)
        mnoise = plant.measurement_normals(m)
        m_row = 0 if mnoise.shape[0] == 1 else 1
        piezo_v = held_v
        i = 0
        try:
            for i in range(m):
                k = int(si[core.K])
                t = k * ts
                sample_into(mf, sf, out)
                measure_into(mm, ms, k, out, mnoise, i * m_row, mo)
                p_i, p_q, det = float(out[0]), float(out[1]), float(out[6])
                d_i, d_q = llrf_step(t, float(mo[0]), float(mo[1]))
                d_i, d_q = float(d_i), float(d_q)
                if k % div == 0:
                    piezo_v = float(tuner_step(t, float(mo[6])))
                t_a[i] = t
                pr[i] = complex(p_i, p_q)
                fw[i] = complex(out[2], out[3])
                rf[i] = complex(out[4], out[5])
                dr[i] = complex(d_i, d_q)
                det_a[i] = det
                lor_a[i] = out[7]
                mic_a[i] = out[8]
                pz_a[i] = out[9]
                pv_a[i] = piezo_v
                pm[i] = complex(mo[0], mo[1])
                fm[i] = complex(mo[2], mo[3])
                rm[i] = complex(mo[4], mo[5])
                de[i] = mo[6]
                hb[i] = mo[7]
                if k % check_every == 0:
                    code = core.divergence_code(cp, cs, p_i, p_q, det, d_i, d_q, si[core.AT_LIMIT],
                                                sf[core.DRIVE_OFF_T])
                    if code != core.HEALTHY:
                        return i + 1, code
                if has_inj and k + 1 < n:
                    sf[core.OFFSET] = offset0 + inj[k + 1]
                code = advance(mf, mi, sf, si, rec, normals, i, d_i, d_q, piezo_v)
                if code != core.OK:
                    return i + 1, -code
        except BaseException:
            # the whole steps done (sample i was written, the plant not advanced past it)
            step_block.partial = i
            raise
        held_v = piezo_v
        return m, core.HEALTHY
    return step_block


def clip_note(clip_count: int) -> str:
    """What a run's status reason adds about piezo commands on a rail ('' when none were):
    ``clip_count`` commands at or beyond the voltage limits (those beyond clipped to them)."""
    return (f'piezo command at or beyond its voltage limits on {clip_count} steps'
            if clip_count else '')


def with_note(reason: str, *notes: str) -> str:
    """``reason`` and the non-empty ``notes``, joined by '; '."""
    return '; '.join(x for x in (reason,) + notes if x)


def open_loop_variant(sc: Scenario) -> Scenario:
    """The same scenario and seed with the tuner loop open (no piezo action)."""
    t = dataclasses.replace(sc.tuner, algorithm='none', feedforward='none')
    return dataclasses.replace(sc, tuner=t, name=f'{sc.name} (tuner open loop)')


def compile_kernels() -> float:
    """Compile (or load from the disk cache) every kernel with the argument types the engines
    use; returns the seconds it took.  The first run after an install or a change of the
    kernel sources compiles; later runs load the cache (virtual_cavity.jit)."""

    return compile_block_loop() + compile_step_functions()


def compile_block_loop() -> float:
    """The in-process block loop (run_block) of :func:`compile_kernels`; returns the seconds it
    took."""

    t0 = time.perf_counter()
    run_inprocess(_warm_up_scenario())
    return time.perf_counter() - t0


def compile_step_functions() -> float:
    """The per-step functions (the nodes') of :func:`compile_kernels`; returns the seconds it
    took."""

    t0 = time.perf_counter()
    sc = _warm_up_scenario()
    plant, llrf, tuner = make_objects(sc)
    s = plant.sample()
    d = llrf.step(s.t_s, s.probe.real, s.probe.imag)
    plant.step(complex(*d), tuner.step(s.t_s, s.detuning_hz))
    DivergenceCheck(sc, 100, plant)(s.probe, s.detuning_hz, complex(*d))
    return time.perf_counter() - t0


def _warm_up_scenario() -> Scenario:
    """The default scenario, 20 steps long (the compiles of compile_kernels)."""
    sc = Scenario()
    return dataclasses.replace(sc, run=dataclasses.replace(sc.run, duration_s=2e-4))

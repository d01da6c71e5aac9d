"""In-process engine: the plant and both controllers in one loop, without ROS.

At step k (t_k = k Ts): the plant gives its sample; the LLRF controller answers the probe; every
``rate_divider`` steps the tuner answers the detuning (the last answer is held in between); the
plant applies both over [t_k, t_k+1).  The ROS 2 nodes do exactly this, one message at a time,
with the same objects, so both engines give bit-identical series for the same scenario.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

import llrf_controller
import tuner_controller
from threadpoolctl import threadpool_limits

from .metrics import BLOCK_STEPS
from .params import Scenario
from .plant import Plant, b0_per_s, tuner_plant_info
from .series import Series


@dataclass
class RunResult:
    scenario: Scenario
    series: Series
    #: 'completed', 'unstable' or 'interrupted' (or 'failed' from the distributed engine)
    status: str = 'completed'
    reason: str = ''
    #: time at which the run stopped early [s] (unstable), else None
    stopped_at_s: Optional[float] = None
    engine: str = 'inprocess'
    piezo_clip_count: int = 0
    #: True when ``series`` keeps only the filling at full rate and every 10th sample after
    decimated: bool = False


def make_objects(sc: Scenario):
    """The plant and the two controllers of a scenario, as every engine builds them."""
    p = sc.plant
    plant = Plant(p, seed=sc.run.seed)
    llrf = llrf_controller.make_controller(sc.llrf, p.ts_s, b0_per_s(p))
    div = sc.tuner.rate_divider
    tuner = tuner_controller.make_controller(sc.tuner, p.ts_s * div, tuner_plant_info(p, div))
    return plant, llrf, tuner


class DivergenceCheck:
    """Stop a run whose field or detuning leaves the physical range, or becomes non-finite, or
    whose piezo is held at its voltage limits (a limit cycle that the clipping keeps bounded).

    Called every ``check_every`` samples by both engines with the same values, so both stop at
    the same sample.  Saturation: the plant's piezo actuator counts the steps with the command at
    or beyond a limit; when more than half of the steps of every check period are at a limit for
    ``run.saturation_limit_s`` in a row, the run is reported unstable.  ``plant`` None: no
    saturation check.
    """

    def __init__(self, sc: Scenario, check_every: int = 100, plant=None):
        self.v_max = sc.run.divergence_field_factor * max(sc.llrf.setpoint_v, 1.0)
        self.det_max = sc.run.divergence_detuning_hz
        self.check_every = check_every
        self.piezo = plant.piezo if plant is not None else None
        period_s = check_every * sc.plant.ts_s
        self.sat_calls = (max(1, int(math.ceil(sc.run.saturation_limit_s / period_s - 1e-9)))
                          if sc.run.saturation_limit_s > 0 else 0)
        self._sat = 0
        self._last_count = 0

    def __call__(self, probe: complex, detuning_hz: float, drive: complex) -> str:
        a = abs(probe)
        if not (math.isfinite(a) and math.isfinite(detuning_hz) and math.isfinite(abs(drive))):
            return 'non-finite state (NaN or infinity)'
        if a > self.v_max:
            return f'|V| = {a:.4g} V exceeds {self.v_max:.4g} V (divergence_field_factor)'
        if abs(detuning_hz) > self.det_max:
            return f'|detuning| = {abs(detuning_hz):.4g} Hz exceeds {self.det_max:.4g} Hz'
        if self.sat_calls and self.piezo is not None:
            count = self.piezo.at_limit_count
            if 2 * (count - self._last_count) > self.check_every:
                self._sat += 1
                if self._sat >= self.sat_calls:
                    return (f'piezo voltage at its limits on most steps for '
                            f'{self._sat * self.check_every} steps in a row '
                            f'(run.saturation_limit_s): a limit cycle, or a disturbance beyond '
                            f'the actuator range')
            else:
                self._sat = 0
            self._last_count = count
        return ''


def run_inprocess(sc: Scenario, duration_s: Optional[float] = None, progress: bool = False,
                  check_every: int = 100, sinks: Sequence = (), keep_series: bool = True,
                  block_steps: int = BLOCK_STEPS,
                  detuning_injection_hz: Optional[np.ndarray] = None,
                  stop: Optional[Callable[[], bool]] = None) -> RunResult:
    """Run ``sc`` for ``duration_s`` (default: the scenario's) and return the series.

    The series is produced in blocks of ``block_steps`` samples; each block is handed to every
    sink (``sink.write_block(block, k0)``, e.g. a :class:`virtual_cavity.recording.BagSink`) as
    soon as it is complete, so a long run can be streamed to disk with ``keep_series=False`` and
    bounded memory.  The divergence check runs every ``check_every`` samples.  On an exception
    (KeyboardInterrupt included) the samples computed so far still reach the sinks.

    ``detuning_injection_hz`` (optional, one value per sample): an additive detuning [Hz] that
    both the cavity and the tuner see from sample 1 on (through the plant's static offset), for
    measuring the tuner loop's sensitivity; sample 0 is the plant's initial state.

    ``stop`` (optional): asked at every divergence check; True ends the run there with status
    'interrupted' (e.g. set by a SIGTERM handler: the run ends cleanly, every sink gets every
    sample computed).
    """
    duration = sc.run.duration_s if duration_s is None else duration_s
    ts = sc.plant.ts_s
    n = int(round(duration / ts))
    plant, llrf, tuner = make_objects(sc)
    rec = plant.micro.recorded
    if rec is not None and len(rec) < n:
        from .microphonics import DisturbanceExhausted
        raise DisturbanceExhausted(
            f'microphonics.bag_path {sc.plant.microphonics.bag_path}: the recording has '
            f'{len(rec)} samples ({len(rec) * ts:g} s), the run needs {n} ({duration:g} s)')
    inj = detuning_injection_hz
    if inj is not None and len(inj) < n:
        raise ValueError(f'detuning_injection_hz has {len(inj)} samples, the run needs {n}')
    offset0 = plant.offset_hz
    div = sc.tuner.rate_divider
    check = DivergenceCheck(sc, check_every, plant)
    B = max(1, min(block_steps, n))
    blk = Series.empty(B, ts)
    d = blk.data
    t_a, pr, fw, rf, dr = d['t_s'], d['probe'], d['forward'], d['reflected'], d['drive']
    det_a, lor_a, mic_a, pz_a, pv_a = (d['detuning_hz'], d['lorentz_hz'], d['microphonics_hz'],
                                       d['piezo_hz'], d['piezo_v'])
    kept = []
    bar = _progress(n, progress, sc.name)
    piezo_v = 0.0
    status, reason, stopped = 'completed', '', None
    llrf_step, tuner_step, plant_step, sample = llrf.step, tuner.step, plant.step, plant.sample
    k0 = 0   # first sample of the current block
    i = 0    # index in the block
    k = 0

    def flush(count):
        part = blk if count == B else blk.truncated(count)
        for sink in sinks:
            sink.write_block(part, k0)
        if keep_series:
            kept.append(Series(ts, {f: a.copy() for f, a in part.data.items()}))

    # The per-step linear algebra is small (a ~90x90 matrix-vector product): a multi-threaded
    # BLAS only adds thread hand-offs (measured 2x slower on this 2-core machine).
    blas = threadpool_limits(limits=1, user_api='blas')
    try:
        for k in range(n):
            s = sample()
            t = s.t_s
            v = s.probe
            di, dq = llrf_step(t, v.real, v.imag)
            if k % div == 0:
                piezo_v = tuner_step(t, s.detuning_hz)
            drive = complex(di, dq)
            t_a[i] = t
            pr[i] = v
            fw[i] = s.forward
            rf[i] = s.reflected
            dr[i] = drive
            det_a[i] = s.detuning_hz
            lor_a[i] = s.lorentz_hz
            mic_a[i] = s.microphonics_hz
            pz_a[i] = s.piezo_hz
            pv_a[i] = piezo_v
            i += 1
            if k % check_every == 0:
                why = check(v, s.detuning_hz, drive)
                if why:
                    status, reason, stopped = 'unstable', why, t
                    break
                if stop is not None and stop():
                    status, reason, stopped = 'interrupted', 'stopped by the caller', t
                    break
                if bar is not None and k:
                    bar.update(check_every)
            if i == B:
                flush(B)
                k0 += B
                i = 0
            if inj is not None and k + 1 < n:
                plant.offset_hz = offset0 + float(inj[k + 1])
            plant_step(drive, piezo_v)
    finally:
        blas.restore_original_limits()
        if i:
            flush(i)
        if bar is not None:
            bar.close()
    ser = Series.concatenate(kept, ts) if keep_series else Series.empty(0, ts)
    return RunResult(sc, ser, status, reason, stopped, piezo_clip_count=plant.piezo.clip_count)


def clip_note(clip_count: int) -> str:
    """What a run's status reason adds about clipped piezo commands ('' when none were)."""
    return (f'piezo command clipped to its voltage limits on {clip_count} steps'
            if clip_count else '')


def with_note(reason: str, *notes: str) -> str:
    """``reason`` and the non-empty ``notes``, joined by '; '."""
    return '; '.join(x for x in (reason,) + notes if x)


def open_loop_variant(sc: Scenario) -> Scenario:
    """The same scenario and seed with the tuner loop open (no piezo action)."""
    t = dataclasses.replace(sc.tuner, algorithm='none', feedforward='none')
    return dataclasses.replace(sc, tuner=t, name=f'{sc.name} (tuner open loop)')


def _progress(n: int, enabled: bool, name: str):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    # disable=None: no bar when stderr is not a terminal (logs, CI)
    return tqdm(total=n, unit='step', unit_scale=True, desc=f'scenario {name}', leave=False,
                disable=None, mininterval=0.5)

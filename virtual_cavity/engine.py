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
from typing import Optional

import llrf_controller
import tuner_controller

from .params import Scenario
from .plant import Plant, b0_per_s, tuner_plant_info
from .series import Series


@dataclass
class RunResult:
    scenario: Scenario
    series: Series
    #: 'completed' or 'unstable' (or 'failed' from the distributed engine)
    status: str = 'completed'
    reason: str = ''
    #: time at which the run stopped early [s] (unstable), else None
    stopped_at_s: Optional[float] = None
    engine: str = 'inprocess'
    piezo_clip_count: int = 0


def make_objects(sc: Scenario):
    """The plant and the two controllers of a scenario, as every engine builds them."""
    p = sc.plant
    plant = Plant(p, seed=sc.run.seed)
    llrf = llrf_controller.make_controller(sc.llrf, p.ts_s, b0_per_s(p))
    div = sc.tuner.rate_divider
    tuner = tuner_controller.make_controller(sc.tuner, p.ts_s * div, tuner_plant_info(p, div))
    return plant, llrf, tuner


class DivergenceCheck:
    """Stop a run whose field or detuning leaves the physical range, or becomes non-finite."""

    def __init__(self, sc: Scenario):
        self.v_max = sc.run.divergence_field_factor * max(sc.llrf.setpoint_v, 1.0)
        self.det_max = sc.run.divergence_detuning_hz

    def __call__(self, probe: complex, detuning_hz: float, drive: complex) -> str:
        a = abs(probe)
        if not (math.isfinite(a) and math.isfinite(detuning_hz) and math.isfinite(abs(drive))):
            return 'non-finite state (NaN or infinity)'
        if a > self.v_max:
            return f'|V| = {a:.4g} V exceeds {self.v_max:.4g} V (divergence_field_factor)'
        if abs(detuning_hz) > self.det_max:
            return f'|detuning| = {abs(detuning_hz):.4g} Hz exceeds {self.det_max:.4g} Hz'
        return ''


def run_inprocess(sc: Scenario, duration_s: Optional[float] = None, progress: bool = False,
                  check_every: int = 100) -> RunResult:
    """Run ``sc`` for ``duration_s`` (default: the scenario's) and return the series."""
    duration = sc.run.duration_s if duration_s is None else duration_s
    ts = sc.plant.ts_s
    n = int(round(duration / ts))
    plant, llrf, tuner = make_objects(sc)
    div = sc.tuner.rate_divider
    check = DivergenceCheck(sc)
    ser = Series.empty(n, ts)
    d = ser.data
    t_a, pr, fw, rf, dr = d['t_s'], d['probe'], d['forward'], d['reflected'], d['drive']
    det_a, lor_a, mic_a, pz_a, pv_a = (d['detuning_hz'], d['lorentz_hz'], d['microphonics_hz'],
                                       d['piezo_hz'], d['piezo_v'])
    bar = _progress(n, progress, sc.name)
    piezo_v = 0.0
    status, reason, stopped = 'completed', '', None
    llrf_step, tuner_step, plant_step, sample = llrf.step, tuner.step, plant.step, plant.sample
    for k in range(n):
        s = sample()
        t = s.t_s
        v = s.probe
        di, dq = llrf_step(t, v.real, v.imag)
        if k % div == 0:
            piezo_v = tuner_step(t, s.detuning_hz)
        drive = complex(di, dq)
        t_a[k] = t
        pr[k] = v
        fw[k] = s.forward
        rf[k] = s.reflected
        dr[k] = drive
        det_a[k] = s.detuning_hz
        lor_a[k] = s.lorentz_hz
        mic_a[k] = s.microphonics_hz
        pz_a[k] = s.piezo_hz
        pv_a[k] = piezo_v
        if k % check_every == 0:
            why = check(v, s.detuning_hz, drive)
            if why:
                status, reason, stopped = 'unstable', why, t
                ser = ser.truncated(k + 1)
                break
            if bar is not None and k:
                bar.update(check_every)
        plant_step(drive, piezo_v)
    if bar is not None:
        bar.close()
    return RunResult(sc, ser, status, reason, stopped, piezo_clip_count=plant.piezo.clip_count)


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
    return tqdm(total=n, unit='step', unit_scale=True, desc=f'scenario {name}', leave=False)

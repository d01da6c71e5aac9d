"""The plant and the RF loop advanced in short blocks with the piezo command held from outside.

The real-time mode (``cavity_node`` with ``real_time: true``, ``vcav run --real-time``) runs the
compiled plant and the RF controller in one process at wall-clock pace, and applies the answers
of a tuner node that lives elsewhere (over ROS 2) at the first step after they arrive, held
until the next one.  This module is that loop without ROS and without a clock: a
:class:`HeldPiezoLoop` advances m steps with a given piezo command, and
:func:`replay_schedule` re-runs a recorded schedule of applied commands, which gives the
recorded series bit for bit (the only nondeterminism of a real-time run is when the answers
arrived; the bag records it).

The arithmetic of a step is the in-process engine's (:func:`virtual_cavity.sim.blockloop.run_block`
with ``tuner_external``), so the step order is the one of docs/model.md; only the tuner's answer
is taken from the schedule instead of being computed in the loop.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from virtual_cavity.lockstep import topics as T
from virtual_cavity.model.stepcore import HEALTHY
from virtual_cavity.sim.blockloop import HOLD_PIEZO_V, run_block, run_schedule
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import DivergenceCheck, _block_arrays, compiled_controllers, make_objects
from virtual_cavity.sim.recording import series_from_bag, ts_ns
from virtual_cavity.sim.series import Series
from virtual_cavity.sim.progress import Progress
from virtual_cavity.storage.bag import BagError, bag_info
from virtual_cavity.storage.columns import read_vector3_columns


#: steps of one compiled call of :func:`replay_schedule` (its progress is shown between them)
SCHEDULE_BLOCK_STEPS = 20_000


class HeldPiezoLoop:
    """Plant + RF controller of scenario ``sc``, advanced block by block; the piezo command in
    force [V] is given to each :meth:`advance`.

    The RF controller is the scenario's (compiled: a 100 kHz loop in Python would take about
    half a core).  ``n_total``: the run's number of steps.  The samples of each
    block are written into the given :class:`Series` view (``advance(out, m, piezo_v)``).
    """

    def __init__(self, sc, n_total: int, check_every: int = 100):
        plant, llrf_b, tuner_b = make_objects(sc)
        if not compiled_controllers(llrf_b, tuner_b):
            raise ValueError(f'scenario {sc.name}: the real-time loop needs the built-in '
                             'RF controller')
        self.sc = sc
        self.plant = plant
        self.llrf = llrf_b
        self.tuner = tuner_b
        self.check = DivergenceCheck(sc, check_every, plant)
        self.n_total = int(n_total)
        self._hold = np.zeros(1)
        self._inj = np.zeros(0)
        self._offset0 = plant.offset_hz

    @property
    def k(self) -> int:
        """The next step of the plant."""
        return self.plant.k

    def advance_schedule(self, out: Series, m: int, edges: np.ndarray, values: np.ndarray,
                         e: int) -> tuple[int, int, int]:
        """m steps into ``out`` with the piezo command ``values[i]`` [V] in force from step
        ``edges[i]`` on (int64, increasing; the command before: the last one in force), the
        edges from ``e`` on not applied yet; returns ``(done, code, next e)``
        (:func:`virtual_cavity.sim.blockloop.run_schedule`, one compiled call)."""
        p, lc, tc, me = self.plant, self.llrf, self.tuner, self.plant.meas
        return run_schedule(p.mf, p.mi, p.sf, p.si, p.rec, p.normals(m), me.mm, me.ms,
                            p.measurement_normals(m), self._inj,
                            self.n_total, self._offset0, lc.kind, lc.prm, lc.st, tc.prm, tc.st,
                            self.sc.tuner.rate_divider, self._hold, self.check.cp,
                            self.check.cs, *_block_arrays(out), m, edges, values, e)

    def advance(self, out: Series, m: int, piezo_v: float) -> tuple[int, int]:
        """m steps with the piezo command ``piezo_v`` [V] into ``out`` (m samples or more);
        returns ``(done, code)`` as :func:`run_block` (code != stepcore.HEALTHY: stop)."""
        p, lc, tc = self.plant, self.llrf, self.tuner
        self._hold[HOLD_PIEZO_V] = piezo_v
        me = p.meas
        return run_block(p.mf, p.mi, p.sf, p.si, p.rec, p.normals(m), me.mm, me.ms,
                         p.measurement_normals(m), self._inj, self.n_total,
                         self._offset0, lc.kind, lc.prm, lc.st, tc.prm, tc.st,
                         self.sc.tuner.rate_divider, 1, self._hold, self.check.cp,
                         self.check.cs, *_block_arrays(out), m)


def replay_schedule(sc, n: int, applied_steps, applied_v, progress=None) -> tuple[Series, int]:
    """Re-run ``n`` steps of scenario ``sc`` with the piezo command ``applied_v[i]`` [V] in force
    from step ``applied_steps[i]`` on (0 V before the first); returns ``(series, code)``.

    The steps must increase.  With the same scenario, seed and RF controller this is the
    series of the real-time run that recorded the schedule, bit for bit (the block lengths do
    not change a step's arithmetic).  ``progress``: called with the steps done so far (every
    ``SCHEDULE_BLOCK_STEPS``).  A divergence or a refused step ends the series after its
    sample, as it ends the real-time run.
    """
    steps = np.ascontiguousarray(applied_steps, dtype=np.int64)
    vals = np.ascontiguousarray(applied_v, dtype=float)
    if len(steps) != len(vals) or np.any(np.diff(steps) <= 0) or (len(steps) and steps[0] < 0):
        raise ValueError('applied_steps must increase from 0 on, one value per step')
    loop = HeldPiezoLoop(sc, n)
    ser = Series.empty(n, sc.plant.ts_s)
    k, e, code = 0, 0, 0
    while k < n:
        m = min(SCHEDULE_BLOCK_STEPS, n - k)
        view = Series(ser.ts_s, {f: a[k:k + m] for f, a in ser.data.items()})
        done, code, e = loop.advance_schedule(view, m, steps, vals, e)
        k += done
        if code != HEALTHY:
            return ser.truncated(k), code
        if progress is not None:
            progress(k)
    return ser, code


def run_with_latency(sc, duration_s: float, latency_s: float) -> tuple[Series, int]:
    """The real-time loop with a fixed tuner latency, in-process and deterministic: the tuner's
    answer to the sample of step k (every ``rate_divider`` steps) is in force from step
    ``k + L``, ``L = round(latency_s / Ts) >= 1``, held until the next one; returns
    ``(series, code)`` as :func:`replay_schedule`.

    What a real-time run does with a constant latency: the time-domain check of the loop
    analysis with the latency added to the piezo delay
    (:func:`virtual_cavity.analysis.loop_analysis.tuner_loop` with ``delay_s`` = piezo delay +
    latency).  The tuner is the scenario's built-in controller object.
    """
    ts = sc.plant.ts_s
    n = int(round(duration_s / ts))
    lat = max(1, int(round(latency_s / ts)))
    div = sc.tuner.rate_divider
    loop = HeldPiezoLoop(sc, n)
    tuner = make_objects(sc)[2]
    ser = Series.empty(n, ts)
    pending: list[tuple[int, float]] = []      # (step it acts from, V), in step order
    k, v, sample, code = 0, 0.0, 0, 0
    while k < n:
        edge = min(sample + 1, pending[0][0] if pending else n, n)
        m = edge - k
        view = Series(ts, {f: a[k:k + m] for f, a in ser.data.items()})
        done, code = loop.advance(view, m, v)
        k += done
        if done < m:
            return ser.truncated(k), code
        if k == sample + 1:
            det = float(ser.detuning_estimate_hz[sample])      # what the tuner node gets
            pending.append((sample + lat, float(tuner.step(sample * ts, det))))
            sample += div
        while pending and pending[0][0] <= k:
            v = pending.pop(0)[1]
    return ser, code


def replay_realtime(bag_path, progress: bool = False):
    """Re-run a real-time recording in-process with its recorded schedule of applied piezo
    commands: ``(replayed series, recorded series, [fields that differ])``.  The plant and the
    RF controller are those of the recorded resolved parameters; the only nondeterminism of a
    real-time run (when the tuner's answers arrived) is in the schedule, so the list is empty.
    BagError for a bag that is not a real-time recording.  ``progress``: show the messages
    read and the steps re-run (``sim.progress``)."""


    info = bag_info(bag_path)
    if T.PIEZO_APPLIED not in info['topics']:
        raise BagError(f'{bag_path}: no {T.PIEZO_APPLIED} topic: not a real-time recording')
    prov = info['metadata'].get('run_provenance', {})
    if not prov.get('resolved_parameters'):
        raise BagError(f'{bag_path}: no resolved parameters in run_provenance')
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / 'params.yaml'
        p.write_text(prov['resolved_parameters'])
        try:
            sc = load_scenario(p)
        except ConfigError as e:
            raise BagError(f'{bag_path}: recorded parameters: {e}') from None
    dt = ts_ns(sc.plant.ts_s)
    applied = read_vector3_columns(bag_path, [T.PIEZO_APPLIED])[T.PIEZO_APPLIED]
    steps, vals = applied.log_ns // dt, applied.x
    rec = series_from_bag(bag_path, progress=progress)
    with Progress(len(rec), f're-running {bag_path}', 'step', enabled=progress) as bar:
        ser, _code = replay_schedule(sc, len(rec), steps, vals, progress=bar.update_to)
        bar.update_to(len(rec))
    differ = [f for f in rec.data if f != 't_s' and not np.array_equal(
        ser.data[f][:len(rec)], rec.data[f], equal_nan=True)]
    if len(ser) != len(rec):
        differ.append(f'length ({len(ser)} replayed, {len(rec)} recorded)')
    return ser, rec, differ

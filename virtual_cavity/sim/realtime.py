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

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

import llrf_controller
from virtual_cavity.lockstep import topics as T
from virtual_cavity.model import stepcore as core
from virtual_cavity.sim.blockloop import HOLD_PIEZO_V, run_block, run_schedule
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import DivergenceCheck, _block_arrays, compiled_controllers, make_objects
from virtual_cavity.model.plant import b0_per_s
from virtual_cavity.sim.recording import (CRYOMODULE_CAVITY_KEY, CRYOMODULE_KEY, parameter_changes,
                                         recorded_microphonics, series_from_bag, ts_ns)
from virtual_cavity.sim.series import Series
from virtual_cavity.sim.progress import Progress
from virtual_cavity.storage.bag import BagError, bag_info
from virtual_cavity.storage.columns import read_vector3_columns


#: steps of one compiled call of :func:`replay_schedule` (its progress is shown between them)
SCHEDULE_BLOCK_STEPS = 20_000


#: steps of microphonics normals a HeldPiezoLoop draws at a time
NORMALS_CHUNK = 1000


class _Ahead:
    """The rows of a stream of unit normals (``draw(n)``: the next n rows), drawn
    :data:`NORMALS_CHUNK` steps at a time when ``on`` (a draw of 10 rows costs about as much
    as one of 1000: 6-17 us here; the stream is the same however the rows are taken,
    :class:`virtual_cavity.model.noise.NormalStream`); off: ``draw`` itself (its fixed block)."""

    def __init__(self, draw, on: bool):
        self.draw, self.on = draw, on
        self.buf = draw(0 if on else 1)
        self.pos = 0
        self._base = self.buf.ctypes.data     # (an attribute that costs 3 us: taken once)

    def __call__(self, m: int):
        if not self.on:
            return self.draw(m)
        self._refill(m)
        out = self.buf[self.pos:self.pos + m]
        self.pos += m
        return out

    def _refill(self, m: int) -> None:
        if self.pos + m > len(self.buf):
            rest = self.buf[self.pos:]
            self.buf = np.ascontiguousarray(np.concatenate([rest, self.draw(max(m, NORMALS_CHUNK))]))
            self.pos = 0
            self._base = self.buf.ctypes.data

    def reserve(self, m: int) -> tuple[int, int, int, int, int]:
        """Room for ``m`` rows from :attr:`pos` (drawn now if the buffer lacks them), for a
        cursor that compiled code advances (:class:`virtual_cavity.sim.rtmodule.ModuleCall`):
        the buffer's address, rows, columns, :attr:`pos` and row stride [bytes] (off: the
        fixed block of the draw, stride 0: not advancing)."""
        if not self.on:
            return self._base, self.buf.shape[0], self.buf.shape[1], 0, 0
        self._refill(m)
        return self._base, self.buf.shape[0], self.buf.shape[1], self.pos, self.buf.strides[0]

    def take(self, m: int) -> tuple[int, int, int]:
        """As a call, for :class:`~virtual_cavity.sim.rtblock.BlockCall`: the rows' address,
        rows and columns (off: the fixed block of the draw)."""
        if not self.on:
            return self._base, self.buf.shape[0], self.buf.shape[1]
        self._refill(m)
        addr = self._base + self.pos * self.buf.strides[0]
        self.pos += m
        return addr, m, self.buf.shape[1]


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
        # the microphonics normals and the receivers' noise, drawn ahead (see _Ahead)
        self._normals = _Ahead(plant.normals, bool(plant.mi[core.RANDOM_ON]))
        self._meas_normals = _Ahead(plant.measurement_normals, not plant.meas.ideal)
        self._arrays = None               # the run series' arrays of advance_at

    @property
    def k(self) -> int:
        """The next step of the plant."""
        return self.plant.k

    def inject(self, offsets_hz) -> None:
        """The detuning injection of the run: the plant's static offset before the RF half of
        step k is its own plus ``offsets_hz[k + 1]`` [Hz] (one value per step of the run, as
        :func:`~virtual_cavity.sim.blockloop.run_block` takes it: a cryomodule's shared
        disturbance at the cavity's weight).  Before the first block."""
        a = np.ascontiguousarray(offsets_hz, dtype=np.float64)
        if a.shape != (self.n_total,):
            raise ValueError(f'inject: {a.shape} values, not one per step ({self.n_total})')
        self._inj = a

    def retune(self, llrf) -> None:
        """The RF controller's parameters (set point, gains) from ``llrf`` (LlrfParams) from
        the next block on: its parameter array rebuilt in place (the compiled block call holds
        its address), its state (integrators, observer) kept; as ``llrf_node`` applies a
        ``ros2 param set`` at a step boundary."""
        p = self.sc.plant
        new = llrf_controller.make_controller(llrf, p.ts_s, b0_per_s(p), plant=p)
        if new.kind != self.llrf.kind:
            raise ValueError(f'retune: the RF algorithm cannot change ({llrf.algorithm})')
        self.llrf.prm[:] = new.prm
        self.sc = dataclasses.replace(self.sc, llrf=llrf)

    def advance_schedule(self, out: Series, m: int, edges: np.ndarray, values: np.ndarray,
                         e: int) -> tuple[int, int, int]:
        """m steps into ``out`` with the piezo command ``values[i]`` [V] in force from step
        ``edges[i]`` on (int64, increasing; the command before: the last one in force), the
        edges from ``e`` on not applied yet; returns ``(done, code, next e)``
        (:func:`virtual_cavity.sim.blockloop.run_schedule`, one compiled call)."""
        p, lc, tc, me = self.plant, self.llrf, self.tuner, self.plant.meas
        return run_schedule(p.mf, p.mi, p.sf, p.si, p.rec, self._normals(m), me.mm, me.ms,
                            self._meas_normals(m), self._inj,
                            self.n_total, self._offset0, lc.kind, lc.prm, lc.st, tc.prm, tc.st,
                            self.sc.tuner.rate_divider, self._hold, self.check.cp,
                            self.check.cs, *_block_arrays(out), m, edges, values, e)

    def advance(self, out: Series, m: int, piezo_v: float) -> tuple[int, int]:
        """m steps with the piezo command ``piezo_v`` [V] into ``out`` (m samples or more);
        returns ``(done, code)`` as :func:`run_block` (code != stepcore.HEALTHY: stop)."""
        return self._run(_block_arrays(out), m, piezo_v)

    def _run(self, arrays, m: int, piezo_v: float) -> tuple[int, int]:
        p, lc, tc = self.plant, self.llrf, self.tuner
        self._hold[HOLD_PIEZO_V] = piezo_v
        me = p.meas
        return run_block(p.mf, p.mi, p.sf, p.si, p.rec, self._normals(m), me.mm, me.ms,
                         self._meas_normals(m), self._inj, self.n_total,
                         self._offset0, lc.kind, lc.prm, lc.st, tc.prm, tc.st,
                         self.sc.tuner.rate_divider, 1, self._hold, self.check.cp,
                         self.check.cs, *arrays, m)

    def advance_at(self, ser: Series, k: int, m: int, piezo_v: float) -> tuple[int, int]:
        """As :meth:`advance` into steps ``k .. k + m - 1`` of the run's series ``ser`` (the
        same one at every call: its arrays are taken once, the block's views cut here)."""
        if self._arrays is None:
            self._arrays = _block_arrays(ser)
        return self._run([a[k:k + m] for a in self._arrays], m, piezo_v)


#: blocks a late loop computes in one call at most (it catches up so; answers are taken between)
CATCH_UP_BLOCKS = 10


class Pacing:
    """The plant against the wall clock: block k0 is computed when the monotonic clock reaches
    t0 + k0 Ts (a sleep), never ahead; how late each block started is measured.

    A loop that is late computes every block due by then, up to :data:`CATCH_UP_BLOCKS`, in
    one call (:meth:`steps_due`): after a stall of the machine it catches up at the speed of
    the arithmetic instead of paying the cost of a call per block.  The lateness is kept per
    block of ``block_steps`` all the same (:meth:`record`), as a periodic loop that wakes at
    once for each missed deadline measures it.

    Parameters
    ----------
    ts_s : float
        Sample time of the plant [s].
    n_blocks : int
        Blocks of the run (the size of :attr:`late_s`).
    block_steps : int
        Steps per block.

    Attributes
    ----------
    t0 : float
        Monotonic time of step 0 [s].
    late_max_s : float
        The largest lateness of a block against its due time [s].
    late_max_step : int
        The first step of that block.
    late_1ms : int
        Blocks that started more than 1 ms late.
    late_s : numpy.ndarray
        The lateness of each block [s] (the first :attr:`blocks` are measured).
    calls : int
        Calls of the loop (fewer than blocks when it caught up).
    """

    def __init__(self, ts_s: float, n_blocks: int = 0, block_steps: int = 1):
        self.ts_s = ts_s
        self.block_steps = max(1, int(block_steps))
        self.t0 = time.monotonic()
        self.late_max_s = 0.0
        self.late_max_step = 0            # the first step of the latest block
        self.late_1ms = 0
        self.late_s = np.zeros(max(1, int(n_blocks)), dtype=np.float32)
        self.blocks = 0
        self.calls = 0

    def start(self) -> float:
        """Step 0 is due 10 ms from now; returns its monotonic time [s]."""
        self.t0 = time.monotonic() + 0.01
        return self.t0

    def wait_for(self, k: int) -> float:
        """Sleep until step ``k`` is due (at once when it is late); returns the monotonic time
        [s] at which it starts."""
        due = self.t0 + k * self.ts_s
        now = time.monotonic()
        if now < due:                # wait for the wall clock (answers queue meanwhile)
            time.sleep(due - now)
            now = time.monotonic()
        return now

    def steps_due(self, k: int, now: float) -> int:
        """The steps to compute from step ``k`` at monotonic time ``now`` [s]: one block, or
        every block due by then (at most :data:`CATCH_UP_BLOCKS`)."""
        B = self.block_steps
        behind = int((now - self.t0) / self.ts_s) - k      # steps due after step k
        return B * min(CATCH_UP_BLOCKS, 1 + max(0, behind) // B)

    def record(self, k: int, m: int, t_start: float, t_end: float) -> None:
        """The blocks of steps ``k .. k + m - 1`` were computed from ``t_start`` to ``t_end``
        (monotonic [s]): block i of them is taken to start at its share of that time."""
        B, ts, t0 = self.block_steps, self.ts_s, self.t0
        nb = -(-m // B)
        span = (t_end - t_start) / nb
        late_s, b = self.late_s, self.blocks
        for i in range(nb):
            lateness = t_start + i * span - (t0 + (k + i * B) * ts)
            if b < len(late_s):
                late_s[b] = lateness
                b += 1
            if lateness > self.late_max_s:
                self.late_max_s = lateness
                self.late_max_step = k + i * B
            if lateness > 1e-3:
                self.late_1ms += 1
        self.blocks = b
        self.calls += 1


#: the bin edges of the block lateness histogram [us]: 0, then 1 us .. 10 s, 10 bins a decade
LATENESS_EDGES_US = np.concatenate([[0.0], np.geomspace(1.0, 1e7, 71)])


def lateness_summary(late_s) -> dict:
    """The lateness of a real-time run's blocks against their due times [s]: p50, p99, p99.99,
    max and mean [s], the blocks more than 1 ms late, and a histogram on
    :data:`LATENESS_EDGES_US` (``hist_edges_us``, ``hist_counts``: the last bin takes all
    beyond) for the figure (:func:`virtual_cavity.analysis.figures.lateness_histogram`)."""
    a = np.asarray(late_s, dtype=float)
    if not len(a):
        nan = float('nan')
        return {'blocks': 0, 'p50_s': nan, 'p99_s': nan, 'p9999_s': nan, 'max_s': nan,
                'mean_s': nan, 'over_1ms': 0, 'hist_edges_us': LATENESS_EDGES_US.tolist(),
                'hist_counts': [0] * (len(LATENESS_EDGES_US) - 1)}
    q = np.percentile(a, [50, 99, 99.99])
    us = np.clip(1e6 * a, 0.0, LATENESS_EDGES_US[-1] * 0.999)
    counts, _ = np.histogram(us, bins=LATENESS_EDGES_US)
    return {'blocks': int(len(a)), 'p50_s': float(q[0]), 'p99_s': float(q[1]),
            'p9999_s': float(q[2]), 'max_s': float(a.max()), 'mean_s': float(a.mean()),
            'over_1ms': int(np.count_nonzero(a > 1e-3)),
            'hist_edges_us': LATENESS_EDGES_US.tolist(), 'hist_counts': counts.tolist()}


#: why a tuner sample published by the real-time loop was never answered (SampleLedger.causes)
MISSING_CAUSES = ('plant_late', 'tuner_busy', 'dds', 'superseded', 'run_end')


class SampleLedger:
    """What became of each tuner sample of a real-time run, and why the unanswered ones were.

    The real-time loop notes each sample it publishes (:meth:`published`: in which block,
    whether an earlier sample was still unanswered) and each answer it takes
    (:meth:`answered`: applied or stale; :meth:`superseded`: an answer overtaken by a newer one
    before it could be applied).  :meth:`causes` sorts the samples never applied nor answered
    stale (the run's ``missing``) by cause, in this order of precedence:

    ``superseded``
        its answer came, but a newer answer came in the same block (only the newest is applied);
    ``run_end``
        no later sample was answered either (in flight when the run ended, or the tuner stopped);
    ``plant_late``
        the next tuner sample went out in the same block: the plant was late and caught up,
        so the tuner (which answers only the newest queued sample) saw both at once;
    ``tuner_busy``
        an earlier sample was still unanswered when it went out: the tuner was computing, and
        took a newer sample when it was free;
    ``dds``
        it went out on time with nothing unanswered before it, yet neither it nor its answer
        came back before a later one: lost or delayed in transport (or the tuner node did
        something else then, e.g. its housekeeping; the cavity node cannot tell these apart).

    Parameters
    ----------
    n_samples : int
        The tuner samples of the run (``ceil(steps / rate_divider)``).
    div : int
        The tuner's rate divider [steps]: sample ``i`` is step ``i * div``.
    """

    def __init__(self, n_samples: int, div: int):
        self.div = int(div)
        n = max(1, int(n_samples))
        self.block = np.full(n, -1, dtype=np.int64)     # the block it went out in (-1: not)
        self.outstanding = np.zeros(n, dtype=bool)      # an earlier one was unanswered then
        self.state = np.zeros(n, dtype=np.int8)         # 0 none, 1 applied/stale, 2 superseded
        self.newest_answered = -1                       # sample index

    def published(self, j: int, block: int, outstanding: bool) -> None:
        """Sample of step ``j`` went out in block ``block``; ``outstanding``: an earlier
        sample had no answer yet."""
        i = j // self.div
        if i < len(self.block):
            self.block[i] = block
            self.outstanding[i] = outstanding

    def answered(self, j: int) -> None:
        """The answer to the sample of step ``j`` was applied or came stale."""
        i = j // self.div
        if i < len(self.state):
            self.state[i] = 1
            self.newest_answered = max(self.newest_answered, i)

    def superseded(self, j: int) -> None:
        """The answer to the sample of step ``j`` came, but a newer one in the same block."""
        i = j // self.div
        if i < len(self.state) and self.state[i] == 0:
            self.state[i] = 2
            self.newest_answered = max(self.newest_answered, i)

    def causes(self) -> dict[str, int]:
        """The unanswered published samples by cause (:data:`MISSING_CAUSES`)."""
        pub = self.block >= 0
        miss = pub & (self.state != 1)
        sup = miss & (self.state == 2)
        rest = miss & ~sup
        idx = np.arange(len(self.block))
        end = rest & (idx > self.newest_answered)
        rest &= ~end
        nxt = np.append(self.block[1:], -2)
        late = rest & (nxt == self.block)
        rest &= ~late
        busy = rest & self.outstanding
        return {'plant_late': int(late.sum()), 'tuner_busy': int(busy.sum()),
                'dds': int((rest & ~busy).sum()), 'superseded': int(sup.sum()),
                'run_end': int(end.sum())}


def replay_schedule(sc, n: int, applied_steps, applied_v, progress=None,
                    rf_sets=(), injection=None) -> tuple[Series, int]:
    """Re-run ``n`` steps of scenario ``sc`` with the piezo command ``applied_v[i]`` [V] in force
    from step ``applied_steps[i]`` on (0 V before the first); returns ``(series, code)``.
    ``rf_sets``: ``[(k, {name: value})]``, the RF controller's parameters set from step k (the
    live sets of the run, :meth:`HeldPiezoLoop.retune`).  ``injection``: the detuning
    injection of each step [Hz] (a cryomodule cavity's shared disturbance,
    :meth:`HeldPiezoLoop.inject`), or None.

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
    if injection is not None:
        loop.inject(injection)
    ser = Series.empty(n, sc.plant.ts_s)
    sets = sorted((int(j), dict(v)) for j, v in rf_sets)
    k, e, code = 0, 0, 0
    while k < n:
        while sets and sets[0][0] <= k:          # the RF sets applied from this step
            loop.retune(dataclasses.replace(loop.sc.llrf, **sets.pop(0)[1]))
        m = min(SCHEDULE_BLOCK_STEPS, n - k, (sets[0][0] - k) if sets else n)
        view = Series(ser.ts_s, {f: a[k:k + m] for f, a in ser.data.items()})
        done, code, e = loop.advance_schedule(view, m, steps, vals, e)
        k += done
        if code != core.HEALTHY:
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


def _cryomodule_injection(bag_path, prov: dict, n: int):
    """The shared disturbance a cryomodule cavity's recording had injected (its provenance
    names the module and the cavity), or None for a single cavity's recording."""
    if CRYOMODULE_KEY not in prov:
        return None
    # local: a cryomodule's recording only (the module's loader)
    from virtual_cavity.sim.cryomodule_shared import cavity_injection
    try:
        return cavity_injection(prov[CRYOMODULE_KEY], int(prov[CRYOMODULE_CAVITY_KEY]), n,
                                read=recorded_microphonics)
    except (KeyError, ValueError, BagError) as e:
        raise BagError(f'{bag_path}: the cryomodule of its run_provenance: {e}') from None


def recorded_schedule(bag_path):
    """A real-time recording's ``(run_provenance, scenario, applied steps, applied values
    [V])``: its resolved parameters and its schedule of applied piezo commands
    (``/cavity/piezo_applied``); BagError for a bag that is not a real-time recording."""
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
    return prov, sc, applied.log_ns // dt, applied.x


def vector_sum_cavity(bag_path, prov: dict) -> bool:
    """Whether the recording of provenance ``prov`` is of a cavity of a vector_sum module
    (BagError naming the bag when its module cannot be read)."""
    if CRYOMODULE_KEY not in prov:
        return False
    # local: a cryomodule's recording only (the module's loader)
    from virtual_cavity.sim.cryomodule_shared import module_of
    try:
        return module_of(prov[CRYOMODULE_KEY]).cm.topology == 'vector_sum'
    except (KeyError, ValueError, ConfigError) as e:
        raise BagError(f'{bag_path}: the cryomodule of its run_provenance: {e}') from None


def replay_realtime(bag_path, progress: bool = False):
    """Re-run a real-time recording in-process with its recorded schedule of applied piezo
    commands and its RF parameter sets (``/llrf/events``, each from its step): ``(replayed
    series, recorded series, [fields that differ])``.  The plant and the
    RF controller are those of the recorded resolved parameters; the only nondeterminism of a
    real-time run (when the tuner's answers arrived) is in the schedule, so the list is empty.
    BagError for a bag that is not a real-time recording.  ``progress``: show the messages
    read and the steps re-run (``sim.progress``).  A cavity of a vector_sum module's run is
    refused (BagError): it is re-run with the whole module
    (:func:`virtual_cavity.sim.rtvsum_replay.replay_cavity`)."""
    prov, sc, steps, vals = recorded_schedule(bag_path)
    if vector_sum_cavity(bag_path, prov):
        raise BagError(f'{bag_path}: a cavity of a vector_sum module, whose RF loop is the '
                       "module's: replay the module (sim.rtvsum_replay.replay_cavity, vcav "
                       'replay)')
    rec = series_from_bag(bag_path, progress=progress)
    rf_sets = parameter_changes(bag_path).get('llrf', [])
    injection = _cryomodule_injection(bag_path, prov, len(rec))
    with Progress(len(rec), f're-running {bag_path}', 'step', enabled=progress) as bar:
        ser, _code = replay_schedule(sc, len(rec), steps, vals, progress=bar.update_to,
                                     rf_sets=rf_sets, injection=injection)
        bar.update_to(len(rec))
    differ = [f for f in rec.data if f != 't_s' and not np.array_equal(
        ser.data[f][:len(rec)], rec.data[f], equal_nan=True)]
    if len(ser) != len(rec):
        differ.append(f'length ({len(ser)} replayed, {len(rec)} recorded)')
    return ser, rec, differ

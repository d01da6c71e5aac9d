"""The in-process engine of a cryomodule: every cavity's plant and controllers in one compiled
block per block of steps (:mod:`virtual_cavity.sim.cmblock`), without ROS.

Each cavity is built as a single-cavity run builds it (:func:`virtual_cavity.sim.engine.make_objects`
of its scenario, :func:`virtual_cavity.sim.cryomodule.cavity_scenarios`); its arrays are then
stacked, one row per cavity, and the cavity's objects keep views of their rows (so their
properties, the piezo counts and the quench, read the stacked state).  The shared disturbance
is exogenous: it is computed per block (:func:`~virtual_cavity.sim.cmblock.shared_block`, its own
seed stream) and w_i x shared enters cavity i as the detuning injection of a single-cavity run
(the plant's static offset, from sample 1 on).  When it is off nothing is injected: in the
per_cavity topology each cavity's series is then its single-cavity run's bit for bit.

A divergence (any cavity's check: :class:`virtual_cavity.sim.engine.DivergenceCheck`, one per
cavity) ends the run for every cavity at the end of that block, the series cut at the sample
where the first cavity stopped: that cavity gets its status (``unstable``, ``quench``), the
others ``interrupted`` naming it; the module's status is the stopping cavity's.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from virtual_cavity.model import stepcore as core
from virtual_cavity.model.microphonics import DisturbanceExhausted
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cmblock import (AF_ALPHA, AF_RAPP, AF_SAT, AI_HEAD, AI_LAT, AS_FIFO,
                                        per_cavity_block, vector_sum_block)
from virtual_cavity.sim.cryomodule_recording import vector_sum_scenario
from virtual_cavity.sim.cryomodule_series import vector_sum
# the shared disturbance's block (a module of its own: a cavity's recording recomputes it)
from virtual_cavity.sim.cryomodule_shared import SharedDisturbance as _Shared
from virtual_cavity.sim.cryomodule_replay import shared_recording
from virtual_cavity.sim.engine import (DivergenceCheck, _block_arrays, make_objects,
                                       open_loop_variant, quench_info)
from virtual_cavity.sim.progress import Progress
from virtual_cavity.sim.result import RunResult
from virtual_cavity.sim.series import BLOCK_STEPS, COMPLEX_FIELDS, FIELDS, Series
from virtual_cavity.storage.bag import BagError


@dataclass
class CryomoduleResult:
    """A cryomodule run.

    Attributes
    ----------
    scenario : CryomoduleScenario
        What ran.
    cavities : list of RunResult
        Each cavity's result (its scenario, series, status, piezo count, quench).
    vector_sum : dict
        ``t_s`` [s], ``probe`` and ``probe_measured`` [V] (VS = sum_i c_i V_i,
        :func:`virtual_cavity.sim.cryomodule.calibration`), ``drive`` (the vector-sum loop's
        LLRF drive; NaN in the per_cavity topology, which has none), ``calibration`` (c_i).
    shared_hz : ndarray
        The shared disturbance at weight 1 of each sample [Hz] (0 at sample 0, as injected).
    weights : ndarray
        The shared disturbance's weight of each cavity [1].
    status, reason : str
        The module's status (the stopping cavity's) and its reason.
    stopped_at_s : float or None
        When the run stopped early [s].
    """
    scenario: CM.CryomoduleScenario
    cavities: list[RunResult]
    vector_sum: dict
    shared_hz: np.ndarray
    weights: np.ndarray
    status: str = 'completed'
    reason: str = ''
    stopped_at_s: float | None = None
    engine: str = 'inprocess'


def open_loop_cryomodule(cms: CM.CryomoduleScenario) -> CM.CryomoduleScenario:
    """The same cryomodule and seeds with every tuner loop open (the open-loop twin)."""
    return dataclasses.replace(cms, base=open_loop_variant(cms.base))


class _Stack:
    """Every cavity's arrays stacked (one row each), the objects pointed at their rows."""

    def __init__(self, cms: CM.CryomoduleScenario, check_every: int, n: int):
        self.scs = CM.cavity_scenarios(cms)
        objs = [_cavity_objects(sc, i, n) for i, sc in enumerate(self.scs)]
        self.plants = [o[0] for o in objs]
        self.llrfs = [o[1] for o in objs]
        self.tuners = [o[2] for o in objs]
        self.checks = [DivergenceCheck(sc, check_every, p) for sc, p in zip(self.scs, self.plants)]
        ps = self.plants
        self.mf, self.mi = np.stack([p.mf for p in ps]), np.stack([p.mi for p in ps])
        self.sf, self.si = np.stack([p.sf for p in ps]), np.stack([p.si for p in ps])
        self.rec = _stacked_recordings(ps, n)
        self.mm = np.stack([p.meas.mm for p in ps])
        self.ms = np.stack([p.meas.ms for p in ps])
        self.lp = np.stack([x.prm for x in self.llrfs])
        self.ls = np.stack([x.st for x in self.llrfs])
        self.tp = np.stack([x.prm for x in self.tuners])
        self.tst = np.stack([x.st for x in self.tuners])
        self.cp = np.stack([c.cp for c in self.checks])
        self.cs = np.stack([c.cs for c in self.checks])
        for c, p in enumerate(ps):
            p.sf, p.si, p.meas.ms = self.sf[c], self.si[c], self.ms[c]
            self.llrfs[c].st, self.tuners[c].st = self.ls[c], self.tst[c]
            self.checks[c].cs = self.cs[c]
        self.offset0 = np.array([p.offset_hz for p in ps])
        self.hold = np.zeros((len(ps), 1))
        self.kind = self.llrfs[0].kind
        self.div = cms.base.tuner.rate_divider

    def noise(self, m: int):
        """The block's microphonics and receiver normals of every cavity (cavities, m, ...)."""
        return (_stack_padded([p.normals(m) for p in self.plants]),
                np.stack([p.measurement_normals(m) for p in self.plants]))


def _stack_padded(blocks: list) -> np.ndarray:
    """The cavities' microphonics normals stacked (cavities, rows, columns): ``np.stack`` when
    they have one shape, else each in the corner of a zero block of the largest (a cavity
    replaying a recording draws none: its (1, 1) block, never read, its RANDOM_ON 0)."""
    shapes = {b.shape for b in blocks}
    if len(shapes) == 1:
        return np.stack(blocks)
    out = np.zeros((len(blocks), max(r for r, _c in shapes), max(c for _r, c in shapes)))
    for i, b in enumerate(blocks):
        out[i, :b.shape[0], :b.shape[1]] = b
    return out


def _cavity_objects(sc, i: int, n: int):
    """Cavity i's plant and controllers (:func:`make_objects`); a replayed recording of its own
    that cannot be read, is of another sample time or is shorter than the run's ``n`` samples
    is refused naming ``/**.cryomodule.microphonics_bag_paths[i]`` and the file (as a single
    cavity's run refuses its ``microphonics.bag_path``)."""
    key = f'/**.{CM.SECTION}.microphonics_bag_paths[{i}]'
    mic = sc.plant.microphonics
    try:
        objs = make_objects(sc)
    except BagError as e:
        raise BagError(f'{key} {mic.bag_path}: {e}') from None
    rec = objs[0].rec
    if mic.enabled and mic.source == 'bag' and len(rec) < n:
        ts = sc.plant.ts_s
        raise DisturbanceExhausted(f'{key} {mic.bag_path}: the recording has {len(rec)} '
                                   f'samples ({len(rec) * ts:g} s), the run needs {n} '
                                   f'({n * ts:g} s)')
    return objs


def _stacked_recordings(plants, n: int) -> np.ndarray:
    """Every cavity's replayed microphonics, one row each, its first ``n`` samples (a row of
    zeros for a cavity that replays none: its ``HAS_REC`` is 0, the row is not read);
    (cavities, 0) when none replays."""
    if not any(p.rec.shape[0] for p in plants):
        return np.zeros((len(plants), 0))
    out = np.zeros((len(plants), n))
    for c, p in enumerate(plants):
        if p.rec.shape[0]:
            out[c] = p.rec[:n]
    return out


def vector_sum_parts(cms: CM.CryomoduleScenario):
    """The vector-sum loop's LLRF controller (of the nominal plant, no quench detector), its amplifier (af, ai,
    as: the base's amplifier, the saturation in drive units of the nominal cavity) and the
    complex split of each cavity."""
    # the quench detector is off: it takes its input for one cavity's field driven by its own
    # forward wave; the vector sum of detuned cavities is not one, and its smaller amplitude
    # reads as a low QL (it tripped on the start-up ramp of 3 cavities of the default spreads)
    nominal, llrf, _tuner = make_objects(vector_sum_scenario(cms))
    mf, mi = nominal.mf, nominal.mi
    af = np.zeros(3)
    af[AF_ALPHA], af[AF_SAT], af[AF_RAPP] = (mf[core.AMP_ALPHA], mf[core.AMP_SAT],
                                             mf[core.AMP_RAPP])
    lat = int(mi[core.AMP_LATENCY])
    ai = np.zeros(2, dtype=np.int64)
    ai[AI_LAT], ai[AI_HEAD] = lat, 0
    a_s = np.zeros(AS_FIFO + 2 * lat)
    split = np.exp(1j * CM.split_phases_rad(cms.cm))
    return llrf, (af, ai, a_s), split


def run_cryomodule(cms: CM.CryomoduleScenario, duration_s: float | None = None,
                   check_every: int = 100, block_steps: int = BLOCK_STEPS,
                   stop: Callable[[], bool] | None = None, progress: bool = False,
                   shared: bool = True, record=None) -> CryomoduleResult:
    """Run the cryomodule for ``duration_s`` (default: the base scenario's) in blocks of
    ``block_steps``; ``shared`` False: without the shared disturbance whatever its parameters
    (the reference of the tests).  ``stop`` is asked after every block (True: 'interrupted').
    ``record``: given every block's samples once computed, ``record.write(whole, vs, k0, m)``
    (the run's arrays, never written again: a
    :class:`~virtual_cavity.sim.cryomodule_recording.CryomoduleBags`); the caller closes it."""
    base = cms.base
    ts = base.plant.ts_s
    n = int(round((base.run.duration_s if duration_s is None else duration_s) / ts))
    st = _Stack(cms, check_every, n)
    n_cav = len(st.plants)
    w = CM.weights(cms.cm)
    sh = _Shared(cms, shared_recording(cms, n)) if shared and CM.shared_on(cms.cm) else None
    # one column more than the run: a block's columns are never the whole rows, so its arrays
    # are of one layout (numba's 'A') whatever the block (one compiled kernel; a run of one
    # cavity has its own, 'C')
    whole = {f: np.zeros((n_cav, n + 1), complex if f in COMPLEX_FIELDS else float) for f in FIELDS}
    vs = {'probe': np.zeros(n, complex), 'probe_measured': np.zeros(n, complex),
          'drive': np.full(n, complex(math.nan, math.nan))}
    shared_hz = np.zeros(n)
    vs_parts = vector_sum_parts(cms) if cms.cm.topology == 'vector_sum' else None
    cal = CM.calibration(cms)
    codes = np.zeros(n_cav, dtype=np.int64)
    done = np.zeros(n_cav, dtype=np.int64)
    bar = Progress(n, f'scenario {cms.name} ({n_cav} cavities)', enabled=progress)
    k0, status, reason, stopped = 0, 'completed', '', None
    try:
        while k0 < n:
            m = min(max(1, block_steps), n - k0)
            inj = np.zeros((n_cav, 0))
            if sh is not None:
                vals = sh.values(k0 + 1, m)
                shared_hz[k0 + 1:k0 + 1 + m] = vals[:n - k0 - 1] if k0 + m >= n else vals
                inj = np.ascontiguousarray(w[:, None] * vals[None, :])
            got = _one_block(st, cms, whole, vs, k0, m, n, inj, vs_parts, cal, codes, done)
            if record is not None:
                record.write(whole, vs, k0, got)
            k0 += got
            bar.update(got)
            if np.any(codes != core.HEALTHY):
                status, reason = _stopped(st, codes, k0, ts)
                stopped = (k0 - 1) * ts
                break
            if stop is not None and k0 < n and stop():
                status, reason, stopped = 'interrupted', 'stopped by the caller', (k0 - 1) * ts
                break
    finally:
        bar.close()
    return _result(cms, st, whole, vs, shared_hz, w, cal, k0, (status, reason, stopped), codes)


def _block_views(whole: dict, k0: int, m: int) -> tuple:
    """The 15 block arrays (cavities, m) in run_block's order: views of the whole run's."""
    blk = Series(0.0, {f: a[:, k0:k0 + m] for f, a in whole.items()})
    return _block_arrays(blk)


def _one_block(st: _Stack, cms, whole, vs, k0, m, n, inj, vs_parts, cal, codes, done) -> int:
    """One block of every cavity; returns the samples every cavity has (the least done)."""
    normals, mnoise = st.noise(m)
    arrays = _block_views(whole, k0, m)
    if vs_parts is None:
        per_cavity_block(st.mf, st.mi, st.sf, st.si, st.rec, normals, st.mm, st.ms, mnoise, inj,
                         k0 + 1, n, st.offset0, st.kind, st.lp, st.ls, st.tp, st.tst, st.div,
                         st.hold, st.cp, st.cs, arrays, done, codes, m)
        bad = codes != core.HEALTHY
        got = int(done[bad].min()) if np.any(bad) else m
        # the cavities stopped later than the first one: their codes are kept, cut there
        return got
    llrf, amp, split = vs_parts
    vs_arrays = (vs['probe'][k0:k0 + m], vs['probe_measured'][k0:k0 + m],
                 vs['drive'][k0:k0 + m])
    return int(vector_sum_block(st.mf, st.mi, st.sf, st.si, st.rec, normals, st.mm, st.ms,
                                mnoise, inj, k0 + 1, n, st.offset0, (llrf.kind, llrf.prm, llrf.st),
                                (cal, split), (st.tp, st.tst), st.div, 0, st.hold, st.cp, st.cs,
                                arrays, vs_arrays, amp, codes, m))


def _stopped(st: _Stack, codes: np.ndarray, k0: int, ts: float) -> tuple[str, str]:
    """The module's status and reason when a cavity's check (or its plant) stopped it."""
    c = int(np.flatnonzero(codes != core.HEALTHY)[0])
    code = int(codes[c])
    if code < 0:
        raise RuntimeError(f'cavity {c}: the plant refused step {k0 - 1} (code {-code})')
    chk = st.checks[c]
    return chk.status(code), f'cavity {c}: {chk.reason(code)}'


def _result(cms, st: _Stack, whole, vs, shared_hz, w, cal, k, end, codes) -> CryomoduleResult:
    """The per-cavity results of a run cut at sample ``k``."""
    status, reason, stopped = end
    ts = cms.base.plant.ts_s
    t = np.arange(k) * ts
    cavities = []
    first = int(np.flatnonzero(codes != core.HEALTHY)[0]) if status not in (
        'completed', 'interrupted') else -1
    for c, (sc, p) in enumerate(zip(st.scs, st.plants)):
        ser = Series(ts, {f: a[c, :k] for f, a in whole.items()})
        if status in ('completed', 'interrupted') or c == first:
            s_c = status
            r_c = reason if c != first else reason.split(': ', 1)[1]
        else:
            s_c, r_c = 'interrupted', f'the run stopped with cavity {first} ({status})'
        cavities.append(RunResult(sc, ser, s_c, r_c, stopped if s_c != 'completed' else None,
                                  piezo_clip_count=p.at_limit_count, quench=quench_info(p)))
    vsum = {'t_s': t, 'probe': vs['probe'][:k], 'probe_measured': vs['probe_measured'][:k],
            'drive': vs['drive'][:k], 'calibration': cal}
    if cms.cm.topology == 'per_cavity':
        vsum['probe'] = vector_sum([r.series.probe for r in cavities], cal)
        vsum['probe_measured'] = vector_sum([r.series.probe_measured for r in cavities], cal)
    return CryomoduleResult(cms, cavities, vsum, shared_hz[:k], w, status, reason, stopped)

"""The replay of a vector_sum module's real-time run from its cavities' bags (docs/cryomodule.md
"The vector sum in real time").

A cavity of the vector_sum topology is not a loop of its own: its drive is the module's one
vector-sum loop's, which sums every cavity.  Its real-time bag (a single cavity's recording:
its samples, the tuner answers as applied, the module file and the cavity in its provenance)
is therefore replayed with the whole module: every cavity's bag (``cav<i>`` beside it) gives
its recorded scenario, its schedule of applied piezo commands and its series; the module file
gives the vector-sum loop and the shared disturbance; the run is re-done through the real-time
block itself (:class:`~virtual_cavity.sim.rtvsum.VectorSumCall`), each cavity's answer held from
the step its bag says it was applied, in blocks that end at every such step.  The only
nondeterminism of the real-time run (when the answers arrived) is in the schedules, so every
cavity's series is the recorded one bit for bit.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from virtual_cavity.sim.cryomodule_shared import cavity_injection, module_of
from virtual_cavity.sim.realtime import (HeldPiezoLoop, recorded_schedule, replay_realtime,
                                         vector_sum_cavity)
from virtual_cavity.sim.recording import (CRYOMODULE_CAVITY_KEY, CRYOMODULE_KEY,
                                          recorded_microphonics, series_from_bag)
from virtual_cavity.sim.rtblock import BlockCall
from virtual_cavity.sim.rtvsum import VectorSumCall, VectorSumStack
from virtual_cavity.sim.series import Series
from virtual_cavity.storage.bag import BagError

#: the longest block of the replay [steps] (its blocks end at every applied answer too)
REPLAY_BLOCK_STEPS = 1000


def replay_cavity(bag_path, progress: bool = False):
    """``(replayed, recorded, differ)`` of a real-time recording: a cavity of a vector_sum
    module's run re-run with the whole module from the bags beside it
    (:func:`replay_vector_sum`), any other by
    :func:`~virtual_cavity.sim.realtime.replay_realtime` (``vcav replay``)."""
    prov, _sc, _st, _v = recorded_schedule(bag_path)
    if not vector_sum_cavity(bag_path, prov):
        return replay_realtime(bag_path, progress)
    cms = module_of(prov[CRYOMODULE_KEY])
    c = int(prov[CRYOMODULE_CAVITY_KEY])
    bags = [Path(bag_path).parent / f'cav{i}' for i in range(cms.n)]
    return replay_vector_sum(bags, progress)[c]


def _recorded(bags: list, progress: bool):
    """Every cavity's recorded scenario, schedule and series, and the module's text (the same
    in every bag: BagError naming the bag otherwise)."""
    out, text = [], None
    for i, b in enumerate(bags):
        if not Path(b).is_dir():
            raise BagError(f'{b}: no bag: the vector_sum topology replays every cavity of the '
                           'module (cav<i> beside each other)')
        prov, sc, steps, vals = recorded_schedule(b)
        if prov.get(CRYOMODULE_KEY) is None or int(prov.get(CRYOMODULE_CAVITY_KEY, -1)) != i:
            raise BagError(f'{b}: not the recording of cavity {i} of a cryomodule run')
        if text is not None and prov[CRYOMODULE_KEY] != text:
            raise BagError(f'{b}: the recording of another module than {bags[0]}')
        text = prov[CRYOMODULE_KEY]
        out.append((sc, np.asarray(steps, np.int64), np.asarray(vals, float),
                    series_from_bag(b, progress=progress)))
    return out, text


def replay_vector_sum(bags, progress: bool = False) -> list[tuple]:
    """Re-run a vector_sum module's real-time run from its cavities' bags ``bags`` (cavity
    order, every cavity of the module): per cavity ``(replayed series, recorded series,
    [fields that differ])`` (module docstring).  BagError for bags that are not one module's
    real-time recordings."""
    rec, text = _recorded(list(bags), progress)
    cms = module_of(text)
    if cms.cm.topology != 'vector_sum' or cms.n != len(rec):
        raise BagError(f'{bags[0]}: not the {len(rec)} cavities of a vector_sum module')
    n = min(len(r[3]) for r in rec)
    loops, sers = [], []
    for i, (sc, _st, _v, _r) in enumerate(rec):
        loop = HeldPiezoLoop(sc, n)
        inj = cavity_injection(text, i, n, read=recorded_microphonics)
        if inj is not None:
            loop.inject(inj)
        loops.append(loop)
        sers.append(Series.empty(n, sc.plant.ts_s))
    call = VectorSumCall([BlockCall(lp, s) for lp, s in zip(loops, sers)],
                         VectorSumStack(loops, cms))
    k = _run(call, [(st, v) for _sc, st, v, _r in rec], n)
    out = []
    for ser, (_sc, _st, _v, r) in zip(sers, rec):
        ser = ser.truncated(k)
        differ = [f for f in r.data if f != 't_s' and not np.array_equal(
            ser.data[f], r.data[f][:k], equal_nan=True)]
        if k != len(r):
            differ.append(f'length ({k} replayed, {len(r)} recorded)')
        out.append((ser, r, differ))
    return out


def _run(call: VectorSumCall, schedules: list, n: int) -> int:
    """The blocks of the replay, each cavity's answers held from their steps; the steps done
    (fewer than ``n`` when a cavity's plant stopped the run)."""
    pos = [0] * len(schedules)
    k = 0
    while k < n:
        nxt = min(n, k + REPLAY_BLOCK_STEPS)
        for i, (steps, vals) in enumerate(schedules):
            while pos[i] < len(steps) and steps[pos[i]] <= k:
                call.hold(i, float(vals[pos[i]]))
                pos[i] += 1
            if pos[i] < len(steps):
                nxt = min(nxt, int(steps[pos[i]]))
        if call(k, nxt - k) >= 0:
            return k + call.done(0)
        k = nxt
    return k

"""The cryomodule node's real-time mode: every cavity's plant and RF loop in one loop at
wall-clock pace, every cavity's tuner over ROS 2 (docs/cryomodule.md, "In real time").

One thread, the single-cavity loop's (:mod:`virtual_cavity.ros.realtime_loop`: the operating
system set once for it, :func:`~virtual_cavity.ros.realtime_loop.guarded`), steps every cavity
block by block, every cavity's block in one compiled call
(:class:`~virtual_cavity.ros.rt_blocks.BlockLoop`, the single cavity's loop over several
runs).  Each cavity keeps the single-cavity real-time contract in its namespace (its tuner
samples published on its namespaced ``detuning`` topic from the call, its answers taken and
the newest applied at its next block) and its own figures (tuner latency, unanswered samples
by cause) and outputs; the lateness is the module's blocks' (every cavity's block is in the
module's call).  Here: one publishing thread for the live views of every cavity
(:func:`shared_queue`), the monitor samples of cavity i ``i`` blocks after cavity 0's
(staggered: the eight views in one block cost the loop about 80 us).  The shared disturbance
enters each plant as the detuning injection of the in-process engine (``w_i x shared``,
:class:`~virtual_cavity.sim.cryomodule_shared.SharedInjection`).

The vector_sum topology: the block is the vector sum's (one RF loop on the calibrated vector
sum of every cavity, the drive split, each cavity's tuner answers held:
:mod:`virtual_cavity.sim.rtvsum`), each cavity's samples into its own series, the vector sum's
series written after the run; the cavities' RF parameters are not set live (refused, naming
why: :data:`NOT_LIVE`).

A cavity whose plant stops (unstable, quench) ends the others after the block ('interrupted',
naming it), as in the lockstep; a failure (a tuner silent for ``reply_timeout_s``) or
SIGINT/SIGTERM ends every cavity.
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.ros.realtime_loop import RealTimeRun, cavity_publishers, guarded
from virtual_cavity.ros.rt_blocks import BlockLoop
from virtual_cavity.ros.rt_publish import PublishQueue
from virtual_cavity.sim.realtime import CATCH_UP_BLOCKS
from virtual_cavity.sim.rtvsum import VectorSumCall, VectorSumStack


def shared_queue(cavities) -> list[tuple]:
    """One publishing queue for the live views of every cavity (one thread woken once a
    block, not one per cavity): ``(queue, first index)`` of each cavity's publishers."""
    pubs, firsts = [], []
    for cav in cavities:
        firsts.append(len(pubs))
        pubs += cavity_publishers(cav)
    q = PublishQueue(pubs, max(0, int(cavities[0].own['rt_priority']) - 2))
    return [(q, f) for f in firsts]


#: why a cavity's RF parameters are not set live in the vector_sum topology
NOT_LIVE = ("the vector_sum topology: the cavity's RF loop is the module's one vector-sum "
            'loop, whose parameters are not set live in real time (docs/cryomodule.md "The '
            'vector sum in real time")')


def run_realtime_together(cavities, injections, vector_sum=None) -> list[int]:
    """The real-time run of the cavity nodes ``cavities`` (each a
    :class:`~virtual_cavity.ros.cavity_master.CavityNode` with ``real_time`` true, of the same
    steps) in one loop; ``injections[i]``: cavity i's detuning injection per step [Hz] or None.
    ``vector_sum``: ``(cms, path)`` of the vector_sum topology: the block is the vector sum's
    (:class:`~virtual_cavity.sim.rtvsum.VectorSumCall`: the module ``cms``'s one RF loop on
    the vector sum, each cavity's tuner answers held), the vector sum's series written to
    ``path`` (npz: ``probe``, ``probe_measured``, ``drive``, the steps done; None: not
    written); ``vector_sum`` None: each
    cavity's own RF loop.  Each cavity's outputs are written as a single cavity's real-time
    run writes them; returns each cavity's exit code (0, 2 failed, 130 interrupted)."""
    queues = shared_queue(cavities)
    runs = []
    for i, (cav, inj) in enumerate(zip(cavities, injections)):
        phase = i * int(cav.own['rt_block_steps'])
        runs.append(RealTimeRun(cav, inj, queue=queues[i], live_phase=phase))
    for run in runs:
        run.prepare()
    if len({run.n for run in runs}) != 1:
        raise ValueError(f'cavities of {sorted({run.n for run in runs})} steps: one loop needs '
                         'the same steps for every cavity')
    call = stack = None
    if vector_sum is not None:
        stack = VectorSumStack([r.plant_loop for r in runs], vector_sum[0])
        # the stacked blocks for the longest block, a late loop's catch-up (not allocated in it)
        call = VectorSumCall([r.block_call for r in runs], stack,
                             rows=CATCH_UP_BLOCKS * runs[0].block_steps)
        for cav in cavities:
            if cav.rf_live is not None:
                cav.rf_live.refused = NOT_LIVE
    outs = guarded(runs, BlockLoop(runs, call=call).loop)
    if stack is not None and vector_sum[1] is not None:
        k = min(r.k for r in runs)
        np.savez(vector_sum[1], **{key: a[:k] for key, a in stack.vector_sum.items()})
    codes = []
    for run, out in zip(runs, outs):
        rt, note = run.measured(out)
        run.finish(out, rt, note)
        codes.append(out.exit_code)
    return codes

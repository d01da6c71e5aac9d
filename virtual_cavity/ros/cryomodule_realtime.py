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

A cavity whose plant stops (unstable, quench) ends the others after the block ('interrupted',
naming it), as in the lockstep; a failure (a tuner silent for ``reply_timeout_s``) or
SIGINT/SIGTERM ends every cavity.
"""
from __future__ import annotations

from virtual_cavity.ros.realtime_loop import RealTimeRun, cavity_publishers, guarded
from virtual_cavity.ros.rt_blocks import BlockLoop
from virtual_cavity.ros.rt_publish import PublishQueue


def shared_queue(cavities) -> list[tuple]:
    """One publishing queue for the live views of every cavity (one thread woken once a
    block, not one per cavity): ``(queue, first index)`` of each cavity's publishers."""
    pubs, firsts = [], []
    for cav in cavities:
        firsts.append(len(pubs))
        pubs += cavity_publishers(cav)
    q = PublishQueue(pubs, max(0, int(cavities[0].own['rt_priority']) - 2))
    return [(q, f) for f in firsts]


def run_realtime_together(cavities, injections) -> list[int]:
    """The real-time run of the cavity nodes ``cavities`` (each a
    :class:`~virtual_cavity.ros.cavity_master.CavityNode` with ``real_time`` true, of the same
    steps) in one loop; ``injections[i]``: cavity i's detuning injection per step [Hz] or None.
    Each cavity's outputs are written as a single cavity's real-time run writes them; returns
    each cavity's exit code (0, 2 failed, 130 interrupted)."""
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
    outs = guarded(runs, BlockLoop(runs).loop)
    codes = []
    for run, out in zip(runs, outs):
        rt, note = run.measured(out)
        run.finish(out, rt, note)
        codes.append(out.exit_code)
    return codes

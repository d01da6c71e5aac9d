"""The cryomodule node's real-time mode: every cavity's plant and RF loop in one loop at
wall-clock pace, every cavity's tuner over ROS 2 (docs/cryomodule.md, "In real time").

One thread, the single-cavity loop's (:mod:`virtual_cavity.ros.realtime_loop`: the operating
system set once for it, :func:`~virtual_cavity.ros.realtime_loop.guarded`), steps every cavity
block by block (:class:`ModuleLoop`): when the wall clock reaches block k0 (one
:class:`~virtual_cavity.sim.realtime.Pacing` for the module), each cavity takes its tuner's
answers and applies the newest (:class:`~virtual_cavity.ros.realtime_loop.TunerLink`, as a
single cavity), then every cavity's block is computed in one compiled call
(:class:`~virtual_cavity.sim.rtmodule.ModuleCall`: each cavity's plant and RF loop by the
single cavity's code, its tuner samples published on its namespaced ``detuning`` topic from
the call).  The Python of a block is then the module's, not the cavities': a cavity's tuner
samples are noted, its live view sent, its parameter services and its tuner's silence checked
only in the blocks where they are due; the live views of all cavities go through one
publishing thread, the monitor samples of cavity i ``i`` blocks after cavity 0's (staggered:
the eight views of a block cost the loop about 80 us).  Every cavity keeps the single-cavity
real-time contract in its namespace and its own figures (tuner latency, unanswered samples by
cause) and outputs; the lateness is the module's blocks' (every cavity's block is in the
module's call).  The shared disturbance enters each plant as the detuning injection of the
in-process engine (``w_i x shared``, :class:`~virtual_cavity.sim.cryomodule_shared.
SharedInjection`).

A cavity whose plant stops (unstable, quench) ends the others after the block ('interrupted',
naming it), as in the lockstep; a failure (a tuner silent for ``reply_timeout_s``) or
SIGINT/SIGTERM ends every cavity.
"""
from __future__ import annotations

import time

from virtual_cavity.ros.realtime_loop import Outcome, RealTimeRun, cavity_publishers, guarded
from virtual_cavity.ros.rt_publish import PublishQueue
from virtual_cavity.ros.rt_take import Inbox, Inboxes, take_symbols
from virtual_cavity.sim.rtmodule import ModuleCall

#: no event due (a step count beyond any run)
NEVER = 1 << 62


class ModuleLoop:
    """The blocks of every run (:class:`~virtual_cavity.ros.realtime_loop.RealTimeRun`, the same
    steps, prepared) at the first run's pace, in one compiled call a block (module docstring).

    Parameters
    ----------
    runs : list of RealTimeRun
        The cavities' runs, in cavity order (they share the first run's pacing).
    compiled_take : bool
        The tuners' answers taken by one compiled call a block (:meth:`inboxes`; False: each
        tuner link takes its own through rclpy).
    """

    def __init__(self, runs: list[RealTimeRun], compiled_take: bool = True):
        self.runs = runs
        self.call = ModuleCall([r.block_call for r in runs])
        self.tuned = [(i, r.tuner) for i, r in enumerate(runs) if r.has_tuner]
        lead = runs[0]
        for r in runs[1:]:
            r.pacing = lead.pacing
        self.div = lead.div
        self.t_services = 0.0
        self.next_sample = 0                 # the first step of the next tuner sample
        self.next_live = 0                   # the least block end with a live view due
        self.feeds = [r for r in runs if r.feed is not None]
        self.cost = [0.0, 0.0, 0.0, 0.0]     # answers, the call, samples noted, live views
        self.boxes, self.take = self.inboxes() if compiled_take else ([], None)

    def inboxes(self):
        """The tuners' answers taken by one compiled call a block (:mod:`~virtual_cavity.ros.
        rt_take`; each tuner link then reads its inbox): ``(inboxes, call)``, or ``([], None)``
        where librcl is not at hand (each link takes through rclpy)."""
        syms = take_symbols()
        if syms is None or not self.tuned:
            return [], None
        boxes = []
        for i, tuner in self.tuned:
            boxes.append(Inbox(self.runs[i].waiter.subs[0], syms))
            tuner.take = boxes[-1].take
            tuner.how += '; answers taken by a compiled call (rcl, without the GIL)'
        return boxes, Inboxes(boxes)

    def services(self, k: int, now: float) -> None:
        """Each run's parameter services when due (its accepted RF sets applied) and its
        tuner's silence checked; the next time any is due."""
        for r in self.runs:
            cav = r.cav
            if now >= cav.services.poller.t_next:
                cav.services.idle(k, now)
                if cav.rf_live.pending is not None:
                    cav.rf_live.apply(k, r.plant_loop)
        for _i, tuner in self.tuned:
            tuner.check_timeout(k, now)
        for box in self.boxes:
            if box.failed:
                raise self.runs[0].cav.NodeError(
                    f'{box.failed} takes of {box.sub.topic_name} failed '
                    '(rcl_take_serialized_message)')
        self.t_services = min(r.cav.services.poller.t_next for r in self.runs)

    def answers(self, k: int, now: float) -> None:
        """Every tuner's answers taken, the newest applied to its cavity's next block."""
        call = self.call
        if self.take is not None and self.take() == 0:
            return
        for i, tuner in self.tuned:
            tuner.take_answers(k)
            if tuner.pending is not None:
                tuner.apply(k, now)
                call.hold(i, tuner.hold)

    def after(self, k: int, block: int) -> None:
        """The block's tuner samples noted (when one was due) and the live views (when due)."""
        runs, call, perf = self.runs, self.call, time.perf_counter
        pc0 = perf()
        k_end = k + call.done(0)
        if k_end > self.next_sample:
            for i, tuner in self.tuned:
                r = runs[i]
                tuner.block = block
                tuner.publish_samples(k, k + call.done(i), r.detuning_hz, r.half_bw_hz)
            self.next_sample = k_end + (-k_end) % self.div
        pc1 = perf()
        if k_end >= self.next_live:
            for i, r in enumerate(runs):
                r.live.publish(k, k + call.done(i), r.ser.data)
            runs[0].sender.flush()
            self.next_live = min(r.live.next_end(k_end) for r in runs)
        self.cost[2] += pc1 - pc0
        self.cost[3] += perf() - pc1

    def block(self, k: int, m: int, now: float, block: int) -> int:
        """Block ``block`` of ``m`` steps from step ``k``, started at monotonic time ``now``
        [s]; returns the first cavity whose plant stopped in it, or -1."""
        perf, cost = time.perf_counter, self.cost
        pc0 = perf()
        if now >= self.t_services:
            self.services(k, now)
        self.answers(k, now)
        pc1 = perf()
        stopped = self.call(k, m)
        pc2 = perf()
        self.runs[0].pacing.record(k, self.call.done(0), now, now + (pc2 - pc0))
        cost[0] += pc1 - pc0
        cost[1] += pc2 - pc1
        self.after(k, block)
        if stopped < 0:
            for r in self.feeds:
                if r.feed.due(k + m):
                    r.feed.feed(k + m)
                    r.tuner.flush_bag()
        return stopped

    def loop(self, outs: list[Outcome]) -> None:
        """Every block of the run; a plant that stops ends the loop after the block (the
        others 'interrupted', naming its cavity)."""
        runs, call = self.runs, self.call
        lead = runs[0]
        pacing, n, signals = lead.pacing, lead.n, lead.signals
        k = block = 0
        ks = [0] * len(runs)
        try:
            while k < n:
                now = pacing.wait_for(k)
                if signals:                  # SIGINT/SIGTERM (stop_signals)
                    raise KeyboardInterrupt
                m = min(pacing.steps_due(k, now), n - k)
                stopped = self.block(k, m, now, block)
                ks = [k + call.done(i) for i in range(len(runs))]
                k += m
                block += 1
                if stopped >= 0:
                    for i, r in enumerate(runs):
                        if call.code(i) != 0:
                            r.plant_stopped(outs[i], call.code(i), ks[i])
                    _interrupted(runs, outs, stopped, ks)
                    break
        finally:
            self.close(ks, block)

    def close(self, ks: list[int], block: int) -> None:
        """Each run's steps and blocks done; the module's cost shared out to its runs (each
        run's ``loop_us_per_block`` is then its share of the module's loop)."""
        for box in self.boxes:
            box.close()
        n = len(self.runs)
        for r, kr in zip(self.runs, ks):
            r.k, r.blocks = kr, block
            r.cost[:] = [c / n for c in self.cost]


def _interrupted(runs: list[RealTimeRun], outs: list[Outcome], c: int, ks: list[int]) -> None:
    """Every run still 'completed' 'interrupted' because cavity ``c``'s plant stopped (``ks``:
    each run's steps done)."""
    why = f'cavity {c} ({runs[c].cav.node.get_namespace()}) stopped: {outs[c].status}'
    for i, out in enumerate(outs):
        if i != c and out.status == 'completed':
            out.status, out.reason = 'interrupted', why
            out.stopped_at_s = (ks[i] - 1) * runs[i].ts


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
    module = ModuleLoop(runs)
    outs = guarded(runs, module.loop)
    codes = []
    for run, out in zip(runs, outs):
        rt, note = run.measured(out)
        run.finish(out, rt, note)
        codes.append(out.exit_code)
    return codes

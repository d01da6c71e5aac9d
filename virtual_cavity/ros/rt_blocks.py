"""The real-time loop's blocks: one compiled call a block over every cavity of a run (one
cavity, or a cryomodule's), and the Python of a block only where something is due.

:class:`BlockLoop` steps the runs (:class:`~virtual_cavity.ros.realtime_loop.RealTimeRun`, one
per cavity, prepared) block by block at one pace: when the wall clock reaches block k0 (one
:class:`~virtual_cavity.sim.realtime.Pacing`), the parameter services and the tuners' silence
when due (every 50 ms at most), every tuner's answers taken (one compiled call over every
subscription, :mod:`virtual_cavity.ros.rt_take`, without the GIL) and the newest applied to its
cavity, then every cavity's block (its plant and RF loop, its tuner samples published) in one
compiled call (:class:`~virtual_cavity.sim.rtmodule.ModuleCall`), then the samples noted and
the live views sent only in the blocks where they are due.  For a cryomodule of eight cavities
the Python of a block is then the module's, not eight cavities' (the loop 78 us of each 100 us
block with a call and its bookkeeping per cavity, 8 cavities at 1 kHz).

A cavity whose plant stops (unstable, quench) ends the others after the block ('interrupted',
naming it); a failure (a tuner silent for ``reply_timeout_s``) or SIGINT/SIGTERM ends every run.
"""
from __future__ import annotations

import time

from virtual_cavity.ros.rt_take import Inbox, Inboxes, take_symbols
from virtual_cavity.sim.rtmodule import ModuleCall

class BlockLoop:
    """The blocks of every run (:class:`~virtual_cavity.ros.realtime_loop.RealTimeRun`, the same
    steps, prepared) at the first run's pace, in one compiled call a block (module docstring).

    Parameters
    ----------
    runs : list of RealTimeRun
        The cavities' runs, in cavity order (they share the first run's pacing; one for a
        single cavity).
    compiled_io : bool
        The tuners' answers taken by one compiled call a block (:meth:`inboxes`) and the live
        views written by the block's call (:meth:`compiled_live`); False: each tuner link takes
        its own through rclpy, each live view is encoded in Python.
    call : ModuleCall, optional
        The block's compiled call over the runs' block calls (default: a
        :class:`~virtual_cavity.sim.rtmodule.ModuleCall`, each cavity's own RF loop; the
        vector_sum topology's: a :class:`~virtual_cavity.sim.rtvsum.VectorSumCall`).
    """

    def __init__(self, runs: list, compiled_io: bool = True, call: ModuleCall | None = None):
        self.runs = runs
        self.call = call if call is not None else ModuleCall([r.block_call for r in runs])
        self.call.prime()
        self.tuned = [(i, r.tuner) for i, r in enumerate(runs) if r.has_tuner]
        lead = runs[0]
        for r in runs[1:]:
            r.pacing = lead.pacing
        self.div = lead.div
        self.t_services = 0.0
        self.svc_next = 0                    # the run whose services are looked at first
        self.next_sample = 0                 # the first step of the next tuner sample
        self.next_live = 0                   # the least block end with a live view due
        self.feeds = [r for r in runs if r.feed is not None]
        self.queues = list({id(r.sender): r.sender for r in runs}.values())
        self.cost = [0.0, 0.0, 0.0, 0.0]     # answers, the call, samples noted, live views
        self.boxes, self.take = self.inboxes() if compiled_io else ([], None)
        #: the runs whose live view the compiled call writes (:meth:`compiled_live`)
        self.live_in_call = self.compiled_live() if compiled_io else set()

    def compiled_live(self) -> set[int]:
        """Every run's live view written by the block's compiled call where its queue has a
        thread (:meth:`~virtual_cavity.ros.realtime_loop.RealTimeRun.live_table`); the
        runs so written."""
        out = set()
        for i, r in enumerate(self.runs):
            table = r.live_table()
            if table is not None:
                self.call.live(i, table)
                out.add(i)
        return out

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
        """One run's parameter services when due (its accepted RF sets applied; the runs in
        turn, one a block: the eight cavities' services in one block, every 50 ms, made it
        about 0.7 ms late), the tuners' silence checked; the next time any is due."""
        runs = self.runs
        for j in range(len(runs)):
            i = (self.svc_next + j) % len(runs)
            r = runs[i]
            cav = r.cav
            if now >= cav.services.poller.t_next:
                cav.services.idle(k, now)
                if cav.rf_live.pending is not None:
                    cav.rf_live.apply(k, r.plant_loop)
                self.svc_next = i + 1
                break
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
            if tuner.take_and_apply(k, now):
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
                if i not in self.live_in_call:
                    r.live.publish(k, k + call.done(i), r.ser.data)
            for q in self.queues:
                q.flush()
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

    def loop(self, outs: list) -> None:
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


def _interrupted(runs: list, outs: list, c: int, ks: list[int]) -> None:
    """Every run still 'completed' 'interrupted' because cavity ``c``'s plant stopped (``ks``:
    each run's steps done)."""
    why = f'cavity {c} ({runs[c].cav.node.get_namespace()}) stopped: {outs[c].status}'
    for i, out in enumerate(outs):
        if i != c and out.status == 'completed':
            out.status, out.reason = 'interrupted', why
            out.stopped_at_s = (ks[i] - 1) * runs[i].ts

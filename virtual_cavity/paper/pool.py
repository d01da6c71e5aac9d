"""The one process pool of ``vcav paper``: tasks handed to the workers by priority.

A :class:`TaskQueue` holds tasks (a picklable function, its argument, a priority and a callback
run in this process with the result).  It keeps exactly ``jobs`` tasks on the workers and,
each time one ends, hands out the queued task of highest priority: a callback may add tasks,
and they are ranked with the rest.  That is how the runs that need a tuning (the tuned ADRC,
the RF ADRC at the PI's crossover) start as soon as their tuning is known, ahead of the short
runs, while the runs that need none start at once beside the tunings: no worker waits for a
phase to end.

The workers are fresh interpreters (``spawn``: no state shared with this process's numpy or
BLAS threads).  With ``jobs <= 1`` the tasks run in this process, in the same order.
"""
from __future__ import annotations

import concurrent.futures as cf
import heapq
import itertools
import multiprocessing
from collections.abc import Callable


class TaskQueue:
    """Tasks run on ``jobs`` worker processes, highest priority first (ties: in the order they
    were added)."""

    def __init__(self, jobs: int):
        self.jobs = int(jobs)
        self._heap: list[tuple] = []
        self._order = itertools.count()

    def add(self, priority: float, fn: Callable, arg, done: Callable) -> None:
        """Queue ``fn(arg)`` (picklable, for the workers); ``done(result)`` runs in this process
        when it has ended and may add tasks."""
        heapq.heappush(self._heap, (-float(priority), next(self._order), fn, arg, done))

    def __len__(self) -> int:
        return len(self._heap)

    def _pop(self):
        return heapq.heappop(self._heap)[2:]

    def run(self) -> None:
        """Run every task, and every task a callback adds, to the end; an exception of a task
        is raised here (the tasks still on the workers end first)."""
        if self.jobs <= 1:
            while self._heap:
                fn, arg, done = self._pop()
                done(fn(arg))
            return
        ctx = multiprocessing.get_context('spawn')
        with cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx) as ex:
            busy: dict[cf.Future, Callable] = {}
            while self._heap or busy:
                while self._heap and len(busy) < self.jobs:
                    fn, arg, done = self._pop()
                    busy[ex.submit(fn, arg)] = done
                ended, _ = cf.wait(busy, return_when=cf.FIRST_COMPLETED)
                for fut in ended:
                    busy.pop(fut)(fut.result())

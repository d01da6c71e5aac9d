"""Progress of a run whose steps are taken in other processes, followed on ``/clock``.

The time master of a distributed run (the cavity node) or of a replay (the player node)
publishes ``/clock`` every ``clock_every`` steps (docs/distributed.md).  :class:`ClockProgress`
starts ``python -m virtual_cavity.ros.clock_watcher`` in the environment of the run's nodes
(its domain id, discovery range, DDS profile, static peers: the very environment they have),
which subscribes to ``/clock`` best effort with a depth of 1 (it never holds the publisher up,
and a slow reader only drops samples) and prints the newest simulated time, in ns, at most
every ``poll_s`` seconds.  The parent turns those into a :class:`~virtual_cavity.sim.progress.
Progress`: a bar on a terminal, a line every few seconds in a log.  The watcher is stopped by
pid (SIGTERM, then SIGKILL) when the run ends; it also ends when its parent is gone.

A recording without ``/clock`` is followed on ``/cavity/probe`` instead (its stamp).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
from collections.abc import Mapping
from pathlib import Path

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim.progress import Progress

#: the watcher process (a ROS 2 node: rclpy is loaded there, not in the process that shows
#: the progress)
MODULE = 'virtual_cavity.ros.clock_watcher'


class ClockProgress:
    """A :class:`Progress` over the steps of a run, fed by a ``/clock`` watcher process.

    ``total_steps`` steps of ``ts_s`` from ``first_step``: a clock of ``t`` means steps
    ``first_step .. t / ts_s`` are done.  ``enabled`` False: nothing is started or shown.
    ``log_path``: the watcher's stderr (default: discarded).
    """

    def __init__(self, total_steps: int, ts_s: float, desc: str, env: Mapping[str, str],
                 *, first_step: int = 0, topic: str = T.CLOCK, enabled: bool = True,
                 python: str = sys.executable, log_path: str | Path | None = None,
                 poll_s: float = 0.5, stream=None):
        self.progress = Progress(total_steps, desc, enabled=enabled, stream=stream)
        self.ts_ns = int(round(ts_s * 1e9))
        self.first_step = int(first_step)
        self.proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        if not self.progress.enabled:
            return
        err = open(log_path, 'wb') if log_path is not None else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(
                [python, '-m', MODULE, '--topic', topic, '--poll-s', str(poll_s)],
                env={**env, 'PYTHONUNBUFFERED': '1'}, stdout=subprocess.PIPE, stderr=err,
                stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            if err is not subprocess.DEVNULL:
                err.close()
        self._thread = threading.Thread(target=self._read, name='clock-progress', daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                t_ns = int(line)
            except ValueError:
                continue
            self.progress.update_to(t_ns // self.ts_ns - self.first_step + 1)

    def close(self, steps_done: int | None = None, grace_s: float = 2.0) -> None:
        """Stop the watcher (by pid) and end the display; ``steps_done``: the steps the run
        reported (shown as the last state)."""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(grace_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5.0)
            self._thread.join(2.0)
            self.proc.stdout.close()
            self.proc = None
        if steps_done is not None:
            self.progress.update_to(steps_done)
        self.progress.close()

    def __enter__(self) -> ClockProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

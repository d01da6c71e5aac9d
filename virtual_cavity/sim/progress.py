"""Progress of long work: a bar on a terminal (tqdm), a line every few seconds in a log.

``Progress(total, desc)`` with ``update(n)`` and ``close()``; on a terminal (stderr is a TTY) a
tqdm bar, else one INFO message ``<desc>: <done>/<total> <unit>s (<percent> %), <elapsed> s``
on this module's logger every ``LOG_INTERVAL_S`` seconds and one at the end, so that a run in a
log or under CI shows it is alive (the command line shows them on stderr:
:func:`virtual_cavity.logconfig.configure`).  ``enabled`` False (``--quiet``): nothing.
"""
from __future__ import annotations

import logging
import sys
import time

from tqdm import tqdm

log = logging.getLogger(__name__)

#: seconds between two progress lines in a log
LOG_INTERVAL_S = 5.0


class Progress:
    """Progress of ``total`` units of work named ``desc``: a tqdm bar on ``stream`` (default
    stderr) when it is a terminal, else a log line every ``LOG_INTERVAL_S`` seconds."""

    def __init__(self, total: int, desc: str, unit: str = 'step', enabled: bool = True,
                 stream=None):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.done = 0
        self.enabled = bool(enabled) and self.total > 0
        self._bar = None
        self._shown = 0         # units done at the last line printed
        self._t0 = self._last = time.monotonic()
        if self.enabled and getattr(self.stream, 'isatty', lambda: False)():
            self._bar = tqdm(total=self.total, unit=unit, unit_scale=True, desc=desc,
                             leave=False, mininterval=0.5, file=self.stream)

    def update(self, n: int) -> None:
        if not self.enabled:
            return
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.monotonic()
        if now - self._last >= LOG_INTERVAL_S:
            self._last = now
            self._line(now)

    def update_to(self, done: int) -> None:
        """Advance to ``done`` units (never backwards)."""
        if done > self.done:
            self.update(min(int(done), self.total) - self.done)

    @property
    def on_terminal(self) -> bool:
        """A bar is shown (print other lines with :meth:`write`)."""
        return self._bar is not None

    def write(self, text: str, file=None) -> None:
        """Print a line of text without breaking the bar (``file``: default stdout)."""
        if self._bar is not None:
            self._bar.write(text, file=file or sys.stdout)
        else:
            print(text, file=file or sys.stdout, flush=True)

    def _line(self, now: float) -> None:
        self._shown = self.done
        pct = 100.0 * self.done / self.total
        log.info('%s: %d/%d %ss (%.0f %%), %.1f s', self.desc, self.done, self.total, self.unit,
                 pct, now - self._t0)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        elif self.done and self.done != self._shown:
            self._line(time.monotonic())
        self.enabled = False

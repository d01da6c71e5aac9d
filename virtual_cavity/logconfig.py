"""Logging of the command lines: the library's modules log to their module loggers
(``logging.getLogger(__name__)``, no handler of their own); a command line calls
:func:`configure` once to show those messages on stderr, as plain lines.

``configure(quiet=True)`` (``--quiet``) shows warnings and errors only.
"""
from __future__ import annotations

import logging
import sys

#: the packages whose loggers the command lines show
PACKAGES = ('virtual_cavity', 'llrf_controller', 'tuner_controller')


class _StderrHandler(logging.StreamHandler):
    """A stream handler writing to the ``sys.stderr`` of the moment (a test's capture replaces
    it; a handler holding the stream of an earlier moment would write to a closed file)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


def configure(quiet: bool = False) -> None:
    """Show the packages' log messages on stderr (INFO and above; WARNING and above with
    ``quiet``), one plain line each.  Called again, it only changes the level.

    Parameters
    ----------
    quiet : bool
        Only warnings and errors (``--quiet``).
    """
    level = logging.WARNING if quiet else logging.INFO
    for name in PACKAGES:
        logger = logging.getLogger(name)
        logger.setLevel(level)
        if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
            h = _StderrHandler()
            h.setFormatter(logging.Formatter('%(message)s'))
            logger.addHandler(h)

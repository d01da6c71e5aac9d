"""Exit status of ``vcav`` and the reason of an interrupted run."""
from __future__ import annotations

#: 0 completed (or ended by a detected quench), 2 bad input (configuration or file), 3 unstable
#: closed loop, 4 failed run, 130 interrupted (Ctrl-C / SIGTERM; the recording is finalised)
EXIT_OK, EXIT_BAD_INPUT, EXIT_UNSTABLE, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130

#: the reason of a run stopped by Ctrl-C or SIGTERM (status 'interrupted')
INTERRUPTED_REASON = 'interrupted (Ctrl-C or SIGTERM)'

"""One BLAS thread for the small matrices of this package.

The linear algebra here works on small matrices (2x2 to about 90x90: the discretisation, the
loop analysis, the per-step algebra of the nodes).  A multi-threaded BLAS only adds thread
hand-offs there and competes with the other processes of a run for the cores: on a loaded
2-core machine the latency analysis took 9x longer with two BLAS threads, the paper's linear
predictions up to 100x.
"""
from __future__ import annotations

from threadpoolctl import threadpool_limits


def single_thread_blas() -> threadpool_limits:
    """Limit BLAS to one thread from now on.

    Returns
    -------
    threadpoolctl.threadpool_limits
        Used as a context manager (``with single_thread_blas(): ...``), it restores the previous
        limits at the end of the block; otherwise the limit stays for the process.
    """
    return threadpool_limits(limits=1, user_api='blas')

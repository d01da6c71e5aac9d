"""The one decorator of the compiled code: ``@kernel`` = numba ``njit``, no fastmath, cached.

No fastmath: the compiler may not re-associate, contract into fused multiply-adds or assume no
NaN, so the arithmetic is the one written, the same on every CPU (bit-identical engines).

The disk cache is kept in a directory named after a hash of the sources of every module that
holds kernels (and of the numba version).  Numba keys a cached function on its own file only: a
kernel that calls a kernel of another module (the block loop calls the plant's and the
controllers' steps) would otherwise keep running the old callee after that module changed.
The directory is ``$NUMBA_CACHE_DIR/virtual_cavity-<hash>`` when NUMBA_CACHE_DIR is set,
else ``$XDG_CACHE_HOME/virtual_cavity/numba-<hash>`` (``~/.cache/...``).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_ROOT = Path(__file__).resolve().parent.parent
#: every module with @kernel functions or the intrinsics they inline (their callers' caches
#: depend on them)
KERNEL_MODULES = ('virtual_cavity/jit.py', 'virtual_cavity/ccall.py',
                  'virtual_cavity/model/stepcore.py', 'virtual_cavity/model/amplifier.py',
                  'virtual_cavity/model/measurement.py',
                  'virtual_cavity/storage/chunkcore.py', 'virtual_cavity/storage/chunkread.py',
                  'virtual_cavity/sim/blockloop.py', 'virtual_cavity/sim/rtblock.py',
                  'virtual_cavity/sim/rtmodule.py', 'virtual_cavity/sim/rtlive.py',
                  'virtual_cavity/sim/cmblock.py', 'virtual_cavity/sim/rtvsum.py',
                  'virtual_cavity/model/discretise.py',
                  'llrf_controller/drive_limit.py',
                  'llrf_controller/kernels.py', 'tuner_controller/kernels.py',
                  'virtual_cavity/ros/rt_publish.py', 'virtual_cavity/ros/rt_take.py')


def _source_hash() -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for rel in KERNEL_MODULES:
        h.update((_ROOT / rel).read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where the compiled kernels of this version of the sources are cached."""
    tag = _source_hash()
    base = os.environ.get('NUMBA_CACHE_DIR')
    if base:
        return Path(base) / f'virtual_cavity-{tag}'
    xdg = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(xdg) / 'virtual_cavity' / f'numba-{tag}'


# numba picks the cache directory when a function is decorated: set it before any @kernel
numba.config.CACHE_DIR = str(cache_dir())


def kernel(fn):
    """Compile ``fn`` with numba: nopython, no fastmath, released GIL, cached on disk.

    Kernels are inlined into the kernels that call them (numba IR inlining): a call between
    compiled functions costs an atomic reference-count update per array argument, about 50 ns
    for a step of the plant, more than the arithmetic of most steps.  Each kernel is still
    callable from Python on its own.  ``error_model='numpy'``: a float division by zero gives
    inf/NaN as IEEE arithmetic does (the divergence check catches it) instead of a check and a
    Python exception at every division; the quotients of non-zero divisors are the same bits.
    """
    return numba.njit(cache=True, fastmath=False, nogil=True, inline='always',
                      error_model='numpy')(fn)

"""CRC-32 of the MCAP records (the IEEE polynomial of zlib's ``crc32``, which the MCAP format
specifies for chunks and the summary).

:func:`crc32` is zlib-ng's (the ``zlib-ng`` wheel: SIMD folding) where it is installed, else
the standard library's; both give the same value for the same bytes and start value
(test_crc).  Measured here (``benchmarks/bag_write_rate.py`` prints it): 24.3 GB/s against
zlib's 2.7 GB/s over 4 MiB at a load of 8, where the chunk CRC had been 0.42 us of the writer's
1.37 us per step.
"""
from __future__ import annotations

try:
    from zlib_ng.zlib_ng import crc32
    SOURCE = 'zlib-ng'
except ImportError:          # the standard library's: same values, slower
    from zlib import crc32
    SOURCE = 'zlib'

__all__ = ['SOURCE', 'crc32']

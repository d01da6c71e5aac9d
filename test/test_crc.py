"""The CRC-32 of the bag writer (virtual_cavity/storage/crc.py) is zlib's: the same value for the
same bytes and start value, whichever implementation is installed."""
import zlib

import numpy as np
import pytest

from virtual_cavity.storage import crc


@pytest.mark.parametrize('n', [0, 1, 7, 64, 4095, 1 << 20])
def test_crc32_equals_zlibs_on_random_bytes_and_chained(n):
    rng = np.random.default_rng(n)
    a = rng.integers(0, 256, n, dtype=np.uint8)
    b = rng.integers(0, 256, 33, dtype=np.uint8).tobytes()
    assert crc.crc32(a) == zlib.crc32(a)
    assert crc.crc32(memoryview(a)) == zlib.crc32(a)
    assert crc.crc32(b, crc.crc32(a)) == zlib.crc32(b, zlib.crc32(a))


def test_the_faster_implementation_is_the_one_in_use_where_installed():
    pytest.importorskip('zlib_ng')
    assert crc.SOURCE == 'zlib-ng'

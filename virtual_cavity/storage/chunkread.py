"""The compiled message path of the bag reader: the inverse of :mod:`~virtual_cavity.storage.chunkcore`.

One kernel, without the GIL: :func:`scan_vector3_chunk` walks the records of one chunk's
(uncompressed) data and, for the Message records (opcode 0x05) of the wanted channels, decodes
the CDR of a ``geometry_msgs/msg/Vector3Stamped`` (header.stamp, header.frame_id, vector) into
columns: log time, stamp [ns], x, y, z.  No Python object is made per message.

It stops at anything it does not read exactly as the general path (mcap's reader and
:func:`virtual_cavity.wire.cdr.decode_vector3_stamped`) would: a record that runs past the
chunk, a message record too short for its fixed fields, CDR bytes that are not a little-endian
Vector3Stamped, a frame_id unlike the first one of its topic (or longer than ``FRAME_MAX``
bytes), more messages of a channel than the summary counted.  The caller then reads the file
through the general path, which raises its own error or returns what it returns: the compiled
path never decides a case differently.

All integers are little-endian, as MCAP and CDR_LE store them.
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.jit import kernel

#: longest frame_id [bytes] the compiled reader keeps (a longer one: the general path)
FRAME_MAX = 256
#: :func:`scan_vector3_chunk` read the chunk
SCAN_OK = 0
#: :func:`scan_vector3_chunk` met something the general path must read (see the module doc)
SCAN_IRREGULAR = 1


@kernel
def _byte(buf, pos, b):
    """``buf[pos + b]`` as uint64, indexed without numba's negative-index wrap-around (which
    keeps LLVM from merging the byte loads of :func:`get_u64` into one load: 3x slower)."""
    return np.uint64(buf[np.uint64(pos) + np.uint64(b)])


@kernel
def get_u64(buf, pos):
    """The uint64 at ``buf[pos:pos + 8]``, little-endian."""
    return (_byte(buf, pos, 0) | (_byte(buf, pos, 1) << np.uint64(8))
            | (_byte(buf, pos, 2) << np.uint64(16)) | (_byte(buf, pos, 3) << np.uint64(24))
            | (_byte(buf, pos, 4) << np.uint64(32)) | (_byte(buf, pos, 5) << np.uint64(40))
            | (_byte(buf, pos, 6) << np.uint64(48)) | (_byte(buf, pos, 7) << np.uint64(56)))


@kernel
def get_u32(buf, pos):
    """The uint32 at ``buf[pos:pos + 4]``, little-endian (as int64)."""
    return np.int64(_byte(buf, pos, 0) | (_byte(buf, pos, 1) << np.uint64(8))
                    | (_byte(buf, pos, 2) << np.uint64(16)) | (_byte(buf, pos, 3) << np.uint64(24)))


@kernel
def scan_vector3_chunk(buf, slot_of_cid, base, cap, fill, frames, frame_len, log_ns, stamp_ns,
                       xyz):
    """Decode the wanted Vector3Stamped messages of one chunk's records ``buf`` (uint8).

    ``slot_of_cid[cid]``: the column slot of channel ``cid`` (-1: not wanted); slot ``s``
    owns rows ``base[s] .. base[s] + cap[s] - 1`` of ``log_ns``, ``stamp_ns`` (int64) and
    ``xyz`` (float64, (3, rows): x, y, z), of which ``fill[s]`` are filled (updated here, in record
    order).  ``frames[s, :frame_len[s]]``: the frame_id of slot ``s`` (``frame_len[s]`` -1:
    none yet; set by its first message).  Returns ``(status, messages decoded)``: status
    SCAN_OK, or SCAN_IRREGULAR (see the module doc; the columns are then partial).
    """
    n = buf.shape[0]
    pos = 0
    got = 0
    cell = np.empty(1, dtype=np.uint64)
    val = cell.view(np.float64)
    while pos < n:
        if n - pos < 9:
            return SCAN_IRREGULAR, got
        length = get_u64(buf, pos + 1)
        if length > np.uint64(n - pos - 9):
            return SCAN_IRREGULAR, got
        size = np.int64(length)
        if buf[pos] == 5:
            if size < 22:
                return SCAN_IRREGULAR, got
            cid = np.int64(buf[pos + 9]) | (np.int64(buf[pos + 10]) << 8)
            s = slot_of_cid[cid] if cid < slot_of_cid.shape[0] else -1
            if s >= 0:
                d = pos + 31            # the CDR bytes of the message
                m = size - 22
                if m < 16 or buf[d] != 0 or buf[d + 1] != 1:
                    return SCAN_IRREGULAR, got
                strlen = get_u32(buf, d + 12)
                end = 16 + strlen
                off = 4 + ((end - 4) + 7) // 8 * 8
                if off + 24 > m:
                    return SCAN_IRREGULAR, got
                flen = max(strlen - 1, 0)       # the frame_id without its NUL
                if frame_len[s] < 0:                 # the first message of the slot
                    if flen > frames.shape[1]:
                        return SCAN_IRREGULAR, got
                    for b in range(flen):
                        frames[s, b] = buf[d + 16 + b]
                    frame_len[s] = flen
                elif frame_len[s] != flen:
                    return SCAN_IRREGULAR, got
                else:
                    for b in range(flen):
                        if frames[s, b] != buf[d + 16 + b]:
                            return SCAN_IRREGULAR, got
                i = fill[s]
                if i >= cap[s]:
                    return SCAN_IRREGULAR, got
                k = base[s] + i
                log_ns[k] = np.int64(get_u64(buf, pos + 15))
                sec = get_u32(buf, d + 4)
                if sec >= 2 ** 31:          # int32 seconds
                    sec -= 2 ** 32
                stamp_ns[k] = sec * 1_000_000_000 + get_u32(buf, d + 8)
                for f in range(3):
                    cell[0] = get_u64(buf, d + off + 8 * f)
                    xyz[f, k] = val[0]
                fill[s] = i + 1
                got += 1
        pos += 9 + size
    return SCAN_OK, got

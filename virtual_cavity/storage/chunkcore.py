"""The compiled message path of the MCAP chunk writer: records and message indexes in numpy buffers.

Two kernels, both without the GIL (a writer thread runs them beside the simulation):

* :func:`lay_rows` writes MCAP Message records (opcode 0x05, record length, channel id,
  sequence 0, log time, publish time, data) for a table of messages into the open chunk's
  buffer, row by row and column by column, and stops after the message that makes the chunk
  data exceed its size limit (where mcap's ``Writer`` ends a chunk);
* :func:`lay_message_indexes` turns the chunk's index entries ``(channel, log time, offset)``
  (in write order) into the MessageIndex records that follow the chunk: one per channel, in
  the order of the channels' first message, each listing ``(log_time, offset)`` in write order.

All integers are little-endian, as MCAP stores them.  The buffers are plain ``uint8`` arrays;
the caller (:mod:`virtual_cavity.storage.mcap_writer`) owns them and their capacity.
"""
from __future__ import annotations

import numpy as np

from virtual_cavity.jit import kernel

#: bytes of a Message record before its data: opcode, length, channel, sequence, 2 times
MSG_HEAD_BYTES = 31
#: one index entry as the kernels keep it: channel id, log time, offset in the chunk data
INDEX_FIELDS = 3


@kernel
def _at(pos, b):
    """The index ``pos + b`` as uint64: numba then does not test it for a negative index
    (the wrap-around test keeps LLVM from merging the byte stores of :func:`put_u64` into one
    store and from vectorising :func:`put_bytes`: the encoding was 5x slower with it)."""
    return np.uint64(pos) + np.uint64(b)


@kernel
def put_u64(buf, pos, value):
    """Store ``value`` (uint64) at ``buf[pos:pos + 8]``, little-endian."""
    v = np.uint64(value)
    m = np.uint64(0xFF)
    buf[_at(pos, 0)] = np.uint8(v & m)
    buf[_at(pos, 1)] = np.uint8((v >> np.uint64(8)) & m)
    buf[_at(pos, 2)] = np.uint8((v >> np.uint64(16)) & m)
    buf[_at(pos, 3)] = np.uint8((v >> np.uint64(24)) & m)
    buf[_at(pos, 4)] = np.uint8((v >> np.uint64(32)) & m)
    buf[_at(pos, 5)] = np.uint8((v >> np.uint64(40)) & m)
    buf[_at(pos, 6)] = np.uint8((v >> np.uint64(48)) & m)
    buf[_at(pos, 7)] = np.uint8((v >> np.uint64(56)) & m)


@kernel
def put_u32(buf, pos, value):
    """Store the low 32 bits of ``value`` (uint64) at ``buf[pos:pos + 4]``, little-endian."""
    v = np.uint64(value)
    m = np.uint64(0xFF)
    buf[_at(pos, 0)] = np.uint8(v & m)
    buf[_at(pos, 1)] = np.uint8((v >> np.uint64(8)) & m)
    buf[_at(pos, 2)] = np.uint8((v >> np.uint64(16)) & m)
    buf[_at(pos, 3)] = np.uint8((v >> np.uint64(24)) & m)


@kernel
def put_bytes(buf, pos, src, start, count):
    """``buf[pos:pos + count] = src[start:start + count]`` (uint8 arrays)."""
    for b in range(np.uint64(count)):
        buf[_at(pos, b)] = src[_at(start, b)]


@kernel
def put_head(buf, pos, cid, size, log_time, publish_time):
    """The head of a Message record (opcode 5, record length, channel ``cid``, sequence 0, log
    and publish time) of ``size`` data bytes at ``buf[pos:pos + MSG_HEAD_BYTES]``."""
    buf[_at(pos, 0)] = 5
    put_u64(buf, pos + 1, MSG_HEAD_BYTES - 9 + size)
    buf[_at(pos, 9)] = np.uint8(cid & 0xFF)
    buf[_at(pos, 10)] = np.uint8((cid >> 8) & 0xFF)
    put_u32(buf, pos + 11, 0)
    put_u64(buf, pos + 15, log_time)
    put_u64(buf, pos + 23, publish_time)


@kernel
def lay_rows(buf, fill, limit, flat, col_base, col_width, col_cid, row_of, log_ns, pub_ns,
             r, j, index, n_index):
    """Write the messages of rows ``r..`` (from column ``j`` of row ``r``) into ``buf``.

    Message (row ``r``, column ``j``) exists where ``row_of[j, r] >= 0``; its data are
    ``flat[col_base[j] + row_of[j, r] * col_width[j]:][:col_width[j]]``, on channel
    ``col_cid[j]``, at ``log_ns[r]`` / ``pub_ns[r]``.  Each message's index entry goes to
    ``index[n_index]``.  Returns ``(r, j, fill, n_index)`` after the last message written: the
    table is done when ``r == len(log_ns)``; otherwise ``fill > limit`` (the chunk is full and
    must be ended before the call is repeated with the returned position).  ``buf`` must have
    room for ``limit + 1 + MSG_HEAD_BYTES + max(col_width)`` bytes.
    """
    n = log_ns.shape[0]
    m = col_cid.shape[0]
    while r < n:
        while j < m:
            p = row_of[j, r]
            if p >= 0:
                w = col_width[j]
                cid = col_cid[j]
                put_head(buf, fill, cid, w, log_ns[r], pub_ns[r])
                put_bytes(buf, fill + MSG_HEAD_BYTES, flat, col_base[j] + p * w, w)
                index[n_index, 0] = cid
                index[n_index, 1] = log_ns[r]
                index[n_index, 2] = fill
                n_index += 1
                fill += MSG_HEAD_BYTES + w
                j += 1
                if fill > limit:
                    if j == m:
                        j = 0
                        r += 1
                    return r, j, fill, n_index
            else:
                j += 1
        j = 0
        r += 1
    return r, j, fill, n_index


@kernel
def lay_message_indexes(index, n_index, out, channels, offsets, counts):
    """The MessageIndex records of a chunk's entries ``index[:n_index]``, written into ``out``.

    ``out`` needs ``15 * channels + 16 * n_index`` bytes.  Fills ``channels[c]`` (channel id of
    the c-th record, in order of first message), ``offsets[c]`` (its start in ``out``) and
    ``counts[c]`` (its entries).  Returns ``(bytes written, number of records, min log time,
    max log time)``.
    """
    top = 0
    for i in range(n_index):
        top = max(top, np.int64(index[i, 0]))
    slot = np.full(top + 1, -1, dtype=np.int64)
    n_ch = 0
    t_min = index[0, 1]
    t_max = index[0, 1]
    for i in range(n_index):
        cid = index[i, 0]
        if slot[cid] < 0:
            slot[cid] = n_ch
            channels[n_ch] = cid
            counts[n_ch] = 0
            n_ch += 1
        counts[slot[cid]] += 1
        t = index[i, 1]
        if t < t_min:
            t_min = t
        if t > t_max:
            t_max = t
    pos = 0
    write_at = np.empty(n_ch, dtype=np.int64)
    for c in range(n_ch):
        offsets[c] = pos
        out[pos] = 7
        put_u64(out, pos + 1, 6 + 16 * counts[c])
        cid = channels[c]
        out[pos + 9] = np.uint8(cid & 0xFF)
        out[pos + 10] = np.uint8((cid >> 8) & 0xFF)
        length = 16 * counts[c]
        for b in range(4):
            out[pos + 11 + b] = np.uint8((length >> (8 * b)) & 0xFF)
        write_at[c] = pos + 15
        pos += 15 + length
    for i in range(n_index):
        c = slot[index[i, 0]]
        put_u64(out, write_at[c], index[i, 1])
        put_u64(out, write_at[c] + 8, index[i, 2])
        write_at[c] += 16
    return pos, n_ch, t_min, t_max


@kernel
def lay_template_rows(buf, fill, limit, tpl, tpl_base, tpl_width, col_cid, stamp_off,
                      field_off, field_src, values, present, log_ns, pub_ns, r, j, index,
                      n_index):
    """:func:`lay_rows` for messages of a fixed layout, encoded here from their values.

    The data of message (row ``r``, column ``j``), present where ``present[j, r]``, are the
    template ``tpl[tpl_base[j]:][:tpl_width[j]]`` with the stamp of the row (``log_ns[r]`` as
    int32 seconds at data offset ``stamp_off[j, 0]`` and uint32 nanoseconds at
    ``stamp_off[j, 1]``; -1: none) and up to three float64 fields (``values[field_src[j, f],
    r]`` at data offset ``field_off[j, f]``; source -1: the template's value is kept).  This is
    the CDR of a stamped message of fixed size (geometry_msgs/msg/Vector3Stamped with its
    frame_id, rosgraph_msgs/msg/Clock): encoding, record and index entry in one pass.
    """
    n = log_ns.shape[0]
    m = col_cid.shape[0]
    cell = np.empty(1, dtype=np.float64)
    bits = cell.view(np.uint64)
    while r < n:
        t = np.uint64(log_ns[r])
        pub = np.uint64(pub_ns[r])
        sec = np.uint64(t // np.uint64(1_000_000_000))
        nsec = np.uint64(t % np.uint64(1_000_000_000))
        while j < m:
            if present[j, r]:
                w = tpl_width[j]
                cid = col_cid[j]
                put_head(buf, fill, cid, w, t, pub)
                dst = fill + MSG_HEAD_BYTES
                put_bytes(buf, dst, tpl, tpl_base[j], w)
                o = stamp_off[j, 0]
                if o >= 0:
                    put_u32(buf, dst + o, sec)
                o = stamp_off[j, 1]
                if o >= 0:
                    put_u32(buf, dst + o, nsec)
                for f in range(3):
                    o = field_off[j, f]
                    k = field_src[j, f]
                    if o >= 0 and k >= 0:
                        cell[0] = values[k, r]
                        put_u64(buf, dst + o, bits[0])
                index[n_index, 0] = cid
                index[n_index, 1] = t
                index[n_index, 2] = fill
                n_index += 1
                fill = dst + w
                j += 1
                if fill > limit:
                    if j == m:
                        j = 0
                        r += 1
                    return r, j, fill, n_index
            else:
                j += 1
        j = 0
        r += 1
    return r, j, fill, n_index

"""Reading the stamped per-step topics of a bag as columns (numpy arrays), compiled.

:func:`read_vector3_columns` turns the ``geometry_msgs/msg/Vector3Stamped`` messages of the
given topics into arrays (log time, stamp, x, y, z), in the order
:func:`~virtual_cavity.storage.reader.read_raw_messages` yields them (log-time order per
file, ties in file order, the files in their order), without a Python object per message:
chunks are located through the MCAP summary (chunk indexes, message counts), their bytes are
mapped (uncompressed) or decompressed (zstd, lz4), and the compiled kernel
:func:`~virtual_cavity.storage.chunkread.scan_vector3_chunk` decodes the records.  A file the
kernel does not read exactly as the general path (no summary or statistics, another message
type or encoding on a wanted topic, a record it does not expect: see ``chunkread``) is read
through the general path (``mcap`` + the CDR decoder), which also keeps its errors.
``compiled=False`` reads every file that way: the oracle of the tests.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import mmap
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import lz4.frame
import numpy as np
import zstandard

from virtual_cavity.storage.chunkread import FRAME_MAX, SCAN_OK, scan_vector3_chunk
from virtual_cavity.storage.layout import _OP_CHUNK, BagError, PathLike
from virtual_cavity.storage.reader import _iter_file_messages, _mcap_errors, _resolve_bag, _validate_mcap
from virtual_cavity.wire.cdr import VECTOR3_STAMPED, decode_vector3_stamped

#: a Chunk record up to its compression string: opcode, length, start, end, size, crc, len
_CHUNK_FIXED = struct.Struct('<BQQQQII')


class Vector3Columns(NamedTuple):
    """The messages of one Vector3Stamped topic: one row per message, in reading order.

    ``log_ns`` [ns] (int64): the MCAP log time; ``stamp_ns`` [ns] (int64): header.stamp;
    ``x``, ``y``, ``z`` (float64): the vector; ``frame_id``: header.frame_id of the first
    message ('' when there is none).
    """
    log_ns: np.ndarray
    stamp_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    frame_id: str


def _empty() -> dict[str, list]:
    return {'log_ns': [], 'stamp_ns': [], 'xyz': [], 'frame_id': None}


class _Irregular(Exception):
    """The compiled path cannot read this file as the general path would."""


def _general_file(path: Path, topics: list[str], out: dict[str, dict], progress) -> None:
    """The columns of one file through mcap and the CDR decoder (the general path)."""
    got = {t: ([], [], []) for t in topics}
    frames: dict[str, str] = {}
    for i, (topic, _typ, t_ns, raw) in enumerate(_iter_file_messages(path, topics, False)):
        try:
            sec, nsec, frame, x, y, z = decode_vector3_stamped(raw)
        except ValueError as e:
            raise BagError(f'{path}: message on {topic} at {t_ns} ns cannot be decoded: '
                           f'{e}') from None
        g = got[topic]
        g[0].append(t_ns)
        g[1].append(sec * 1_000_000_000 + nsec)
        g[2].append((x, y, z))
        frames.setdefault(topic, frame)
        if progress is not None and i % 10_000 == 9_999:
            progress(10_000)
    for topic, (log, stamp, xyz) in got.items():
        o = out[topic]
        o['log_ns'].append(np.array(log, dtype=np.int64))
        o['stamp_ns'].append(np.array(stamp, dtype=np.int64))
        o['xyz'].append(np.array(xyz, dtype=np.float64).reshape(-1, 3).T)
        if o['frame_id'] is None and topic in frames:
            o['frame_id'] = frames[topic]


def _chunk_bytes(mm, ci, size: int) -> np.ndarray:
    """The uncompressed records of the chunk of chunk index ``ci`` (a view into ``mm`` when
    uncompressed); _Irregular where the record does not agree with its index."""
    start = ci.chunk_start_offset
    if start + _CHUNK_FIXED.size > size:
        raise _Irregular
    op, length, _t0, _t1, usize, _crc, clen = _CHUNK_FIXED.unpack_from(mm, start)
    head = start + _CHUNK_FIXED.size
    if op != _OP_CHUNK or head + clen + 8 > size:
        raise _Irregular
    comp = bytes(mm[head:head + clen]).decode('utf-8', errors='replace')
    (rlen,) = struct.unpack_from('<Q', mm, head + clen)
    rec = head + clen + 8
    if rec + rlen > start + 9 + length or rec + rlen > size:
        raise _Irregular
    if comp == '':
        if rlen != usize:
            raise _Irregular
        return np.frombuffer(mm, dtype=np.uint8, count=rlen, offset=rec)
    data = mm[rec:rec + rlen]
    if comp == 'zstd':
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    elif comp == 'lz4':
        raw = lz4.frame.decompress(data)
    else:
        raise _Irregular
    if len(raw) != usize:
        raise _Irregular
    return np.frombuffer(raw, dtype=np.uint8)


def _map(f, whole: bool):
    """The open file ``f`` mapped read-only; ``whole`` (most of it is read): its pages read in
    at once where the system can (MAP_POPULATE: else a fault per 4 KiB page, about as long as
    the decoding)."""
    populate = getattr(mmap, 'MAP_POPULATE', 0)
    if whole and populate and hasattr(mmap, 'MAP_SHARED'):
        try:
            return mmap.mmap(f.fileno(), 0, flags=mmap.MAP_SHARED | populate,
                             prot=mmap.PROT_READ)
        except OSError:
            pass
    return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)


def _plan(summary, topics: list[str]):
    """(slot of each wanted channel id, rows per slot, chunk indexes to read) of a file."""
    if summary is None or summary.statistics is None:
        raise _Irregular
    counts = summary.statistics.channel_message_counts
    slot_of: dict[int, int] = {}
    for cid, ch in summary.channels.items():
        if ch.topic not in topics:
            continue
        schema = summary.schemas.get(ch.schema_id)
        if ch.message_encoding != 'cdr' or schema is None or schema.name != VECTOR3_STAMPED:
            raise _Irregular
        slot_of[cid] = topics.index(ch.topic)
    cap = np.zeros(len(topics), dtype=np.int64)
    for cid, s in slot_of.items():
        cap[s] += counts.get(cid, 0)
    chunks = sorted((ci for ci in summary.chunk_indexes
                     if any(c in slot_of for c in ci.message_index_offsets)),
                    key=lambda ci: ci.chunk_start_offset)
    if cap.sum() and not chunks:
        raise _Irregular
    table = np.full(max(slot_of, default=0) + 1, -1, dtype=np.int64)
    for cid, s in slot_of.items():
        table[cid] = s
    return table, cap, chunks


def _compiled_file(path: Path, topics: list[str], out: dict[str, dict], progress) -> None:
    """The columns of one file through the compiled kernel (_Irregular: use the general path)."""
    _header, summary = _validate_mcap(path)
    table, cap, chunks = _plan(summary, topics)
    base = np.zeros(len(topics), dtype=np.int64)
    base[1:] = np.cumsum(cap)[:-1]
    rows = int(cap.sum())
    log_ns = np.empty(rows, dtype=np.int64)
    stamp_ns = np.empty(rows, dtype=np.int64)
    xyz = np.empty((3, rows), dtype=np.float64)
    fill = np.zeros(len(topics), dtype=np.int64)
    frames = np.zeros((len(topics), FRAME_MAX), dtype=np.uint8)
    frame_len = np.full(len(topics), -1, dtype=np.int64)
    with open(path, 'rb') as f:
        size = path.stat().st_size
        covered = sum(ci.chunk_length for ci in chunks)
        mapped = bool(chunks) and size > 0
        mm = _map(f, 2 * covered >= size) if mapped else b''
        try:
            for ci in chunks:
                buf = _chunk_bytes(mm, ci, size)
                status, got = scan_vector3_chunk(buf, table, base, cap, fill, frames, frame_len,
                                                 log_ns, stamp_ns, xyz)
                del buf
                if status != SCAN_OK:
                    raise _Irregular
                if progress is not None:
                    progress(got)
        finally:
            if mapped:
                mm.close()
    if not np.array_equal(fill, cap):
        raise _Irregular
    names = []
    for s in range(len(topics)):
        try:
            names.append(bytes(frames[s, :frame_len[s]]).decode('utf-8')
                         if frame_len[s] >= 0 else None)
        except UnicodeDecodeError:
            raise _Irregular from None
    for s, topic in enumerate(topics):
        sl = slice(base[s], base[s] + cap[s])
        t = log_ns[sl]
        order = np.argsort(t, kind='stable') if np.any(t[1:] < t[:-1]) else slice(None)
        o = out[topic]
        o['log_ns'].append(t[order])
        o['stamp_ns'].append(stamp_ns[sl][order])
        o['xyz'].append(xyz[:, sl][:, order])
        if o['frame_id'] is None and names[s] is not None:
            o['frame_id'] = names[s]


def _joined(parts: list, empty: np.ndarray) -> np.ndarray:
    """The parts (one per storage file) end to end along their last axis (no copy of one)."""
    if not parts:
        return empty
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def read_vector3_columns(path: PathLike, topics: Sequence[str], compiled: bool = True,
                         progress: Callable[[int], None] | None = None
                         ) -> dict[str, Vector3Columns]:
    """The Vector3Stamped messages of ``topics`` in a bag, as columns (:class:`Vector3Columns`).

    Rows are in the order of :func:`~virtual_cavity.storage.reader.read_raw_messages`; the
    values are those of :func:`~virtual_cavity.wire.cdr.decode_vector3_stamped` (the same
    bits).  Every topic asked for is in the result (empty columns when the bag has none of
    it).  ``compiled`` False: the general path for every file (mcap, one Python object per
    message: about 10 us each); ``progress``: called with the number of messages just read.
    BagError for a bag that cannot be read (as :func:`read_raw_messages`), and for a message
    of a wanted topic that is not a Vector3Stamped.
    """
    bag = _resolve_bag(path)
    wanted = list(dict.fromkeys(topics))
    out = {t: _empty() for t in wanted}
    for p in bag.files:
        if not compiled:
            _general_file(p, wanted, out, progress)
            continue
        part = {t: _empty() for t in wanted}
        try:
            _compiled_file(p, wanted, part, progress)
        except _Irregular:
            part = {t: _empty() for t in wanted}
            _general_file(p, wanted, part, progress)
        except BagError:
            raise
        except _mcap_errors() as e:
            raise BagError(f'{p}: cannot read messages: {type(e).__name__}: {e}') from None
        for t in wanted:
            for k in ('log_ns', 'stamp_ns', 'xyz'):
                out[t][k] += part[t][k]
            if out[t]['frame_id'] is None:
                out[t]['frame_id'] = part[t]['frame_id']
    result = {}
    for t, o in out.items():
        xyz = _joined(o['xyz'], np.empty((3, 0)))
        result[t] = Vector3Columns(
            _joined(o['log_ns'], np.empty(0, dtype=np.int64)),
            _joined(o['stamp_ns'], np.empty(0, dtype=np.int64)),
            np.ascontiguousarray(xyz[0]), np.ascontiguousarray(xyz[1]),
            np.ascontiguousarray(xyz[2]), o['frame_id'] or '')
    return result

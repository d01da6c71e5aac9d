"""The chunked MCAP writer with a message path of its own (byte for byte mcap-python's Writer
1.6.0 output), and the unbuffered file it writes through.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any, Union


from virtual_cavity.storage.layout import (BagError, _CHUNK_HEAD, _MAGIC, _MSG_INDEX_HEAD,
                                           _OP_CHUNK, _OP_FOOTER, _OP_MESSAGE_INDEX, _U64)

PathLike = Union[str, 'os.PathLike[str]']


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
class _UnbufferedFile:
    """Write-only sink for mcap's Writer: every write goes straight to the kernel.

    mcap's Writer writes a chunk (and its message indexes) with a few large ``write`` calls
    when the chunk is full, so no user-space buffer is needed, and a killed process keeps every
    completed chunk.  Not a RawIOBase on purpose (mcap would wrap that in a BufferedWriter).
    """

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, 'O_BINARY', 0),
                           0o644)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self, sync: bool = True) -> None:
        if self._fd >= 0:
            try:
                if sync:
                    os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = -1


def _compression(value: str | None) -> str:
    """The chunk compression name as MCAP records it ('', 'zstd', 'lz4')."""
    table = {None: '', '': '', 'none': '', 'zstd': 'zstd', 'lz4': 'lz4'}
    key = value.lower() if isinstance(value, str) else value
    if key not in table:
        raise BagError(f'unknown chunk compression {value!r} (use None, "zstd" or "lz4")')
    return table[key]


def _compressor(name: str):
    """The function mcap's Writer compresses chunk data with (None for no compression)."""
    if name == 'zstd':
        import zstandard
        return zstandard.compress
    if name == 'lz4':
        import lz4.frame
        return lz4.frame.compress
    return None


def _pack_u64s(flat) -> bytes:
    """``flat`` (ints) as consecutive little-endian uint64 (message index entries)."""
    return struct.pack(f'<{len(flat)}Q', *flat)


class _McapChunkWriter:
    """Chunked MCAP output with a message path of its own.

    The file is, record for record and byte for byte, what ``mcap.writer.Writer`` (mcap 1.6.0)
    writes when configured as this module used it: ``chunk_size``, the given compression,
    ``enable_crcs=True`` (chunk CRC over the uncompressed data, summary CRC in the footer), no
    data-section CRC, every index type, statistics, summary offsets, schemas and channels
    repeated in the summary.  That is:

    * schema and channel records go into the open chunk when registered (one registered after
      the last message is in the summary only, since a chunk without messages is never
      written); metadata records are written at once, outside chunks (so before the chunk
      that was open at that time);
    * message records (sequence 0) are appended to the open chunk; the chunk is ended after the
      message (or schema/channel) that makes its uncompressed data exceed ``chunk_size`` bytes,
      by :meth:`finalize_chunk`;
    * an ended chunk is one Chunk record followed by one MessageIndex record per channel, in
      the order of the channels' first message in the chunk, each listing ``(log_time,
      offset in the uncompressed chunk data)`` in write order -- chunk and indexes in one
      ``write`` call;
    * :meth:`finish` writes DataEnd (CRC 0), the summary (schemas, channels, statistics, chunk
      indexes, attachment indexes (none), metadata indexes), the summary offsets and the
      footer, as mcap's ``Writer.finish``.

    The rare records (header, schema, channel, metadata, summary) are built by ``mcap.records``
    itself.  Messages are not: :meth:`add_message` appends a prebuilt 31-byte record head and
    the payload to a bytearray and two ints to a per-channel list; :meth:`add_block` appends a
    whole buffer of message records (from numpy) at once.  Message counts and time ranges are
    derived from the index entries when a chunk ends, not per message.
    """

    def __init__(self, sink, chunk_size: int, compression: str, profile: str, library: str):
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header
        self._sink = sink
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._compression_raw = compression.encode('utf-8')
        self._compress = _compressor(compression)
        self._schemas: dict[int, Any] = {}
        self._channels: dict[int, Any] = {}
        self._chunk_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._counts: dict[int, int] = {}     # channel id -> messages in written chunks
        self._n_written = 0
        self._t_min: int | None = None     # log time range of the written chunks
        self._t_max: int | None = None
        self._new_chunk()
        rb = RecordBuilder()
        Header(profile, library).write(rb)
        sink.write(_MAGIC)
        sink.write(rb.end())

    def _new_chunk(self) -> None:
        self._buf = bytearray()               # uncompressed chunk data
        self._idx: dict[int, list[int]] = {}  # channel id -> [log_time, offset, ...] (chunk order)
        self._packed: dict[int, list[bytes]] = {}   # channel id -> packed entries before _idx's
        self._c_tmin: int | None = None    # log time range of the _packed entries
        self._c_tmax: int | None = None

    # -- records written rarely ---------------------------------------------------------------
    @staticmethod
    def _record_bytes(record) -> bytes:
        from mcap.data_stream import RecordBuilder
        rb = RecordBuilder()
        record.write(rb)
        return rb.end()

    def _append_to_chunk(self, record) -> None:
        self._buf += self._record_bytes(record)
        if len(self._buf) > self._chunk_size:
            self.finalize_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._append_to_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        from mcap.records import Channel
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=metadata)
        self._channels[channel.id] = channel
        self._append_to_chunk(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex
        rec = self._record_bytes(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._sink.tell(), length=len(rec), name=name))
        self._sink.write(rec)

    # -- messages -----------------------------------------------------------------------------
    def add_message(self, cid: int, head: bytes, data: bytes, log_time: int) -> None:
        """Append one message: ``head`` = ``_MSG_REC.pack(...)`` of ``data`` (validated)."""
        buf = self._buf
        idx = self._idx.get(cid)
        if idx is None:
            idx = self._idx[cid] = []
        idx.append(log_time)
        idx.append(len(buf))
        buf += head
        buf += data
        if len(buf) > self._chunk_size:
            self.finalize_chunk()

    def add_messages(self, cids, heads, datas, log_times) -> None:
        """:meth:`add_message` for each item of the (validated) sequences."""
        limit = self._chunk_size
        buf, index = self._buf, self._idx
        for cid, head, data, t in zip(cids, heads, datas, log_times):
            idx = index.get(cid)
            if idx is None:
                idx = index[cid] = []
            idx.append(t)
            idx.append(len(buf))
            buf += head
            buf += data
            if len(buf) > limit:
                self.finalize_chunk()
                buf, index = self._buf, self._idx

    def add_block(self, data, starts, ends, cids, log_times) -> None:
        """Append complete message records laid out in ``data`` (uint8 numpy array).

        Record r is ``data[starts[r]:ends[r]]`` with ``starts[r + 1] == ends[r]``, on channel
        ``cids[r]`` at ``log_times[r]`` (numpy arrays).  Chunks end exactly where
        :meth:`add_message` would end them.
        """
        import numpy as np
        n = len(starts)
        if n == 0:
            return
        # Records of each channel, in record order: (channel, record numbers, times, starts).
        order = np.argsort(cids, kind='stable')
        sorted_cids = cids[order]
        cut = np.flatnonzero(sorted_cids[1:] != sorted_cids[:-1]) + 1
        per_channel = []
        for lo, hi in zip([0] + cut.tolist(), cut.tolist() + [n]):
            rec = order[lo:hi]
            per_channel.append((int(sorted_cids[lo]), rec, log_times[rec], starts[rec]))
        pos = 0
        while pos < n:
            buf = self._buf
            l0 = len(buf)
            base = int(starts[pos])
            # first record after which the chunk data would exceed chunk_size
            i = max(pos, int(np.searchsorted(ends, self._chunk_size - l0 + base, side='right')))
            last = i + 1 if i < n else n
            buf += memoryview(data[base:int(ends[last - 1])])   # (not ndarray.__radd__)
            pieces = []
            for cid, rec, times, offs in per_channel:
                a, b = np.searchsorted(rec, (pos, last)).tolist()
                if a < b:
                    pieces.append((int(rec[a]), cid, times[a:b], offs[a:b]))
            pieces.sort(key=lambda p: p[0])          # channels in order of first message
            shift = l0 - base
            for _, cid, times, offs in pieces:
                pairs = np.empty((len(times), 2), dtype='<u8')
                pairs[:, 0] = times
                pairs[:, 1] = offs + shift
                self._pack_pending(cid).append(pairs.tobytes())
            piece_times = log_times[pos:last]
            lo_t, hi_t = int(piece_times.min()), int(piece_times.max())
            self._c_tmin = lo_t if self._c_tmin is None else min(lo_t, self._c_tmin)
            self._c_tmax = hi_t if self._c_tmax is None else max(hi_t, self._c_tmax)
            if i < n:
                self.finalize_chunk()
            pos = last

    def _pack_pending(self, cid: int) -> list[bytes]:
        """The packed entry list of channel ``cid``, its pending list entries packed first."""
        flat = self._idx.get(cid)
        if flat is None:
            self._idx[cid] = []
        elif flat:
            times = flat[0::2]
            lo, hi = int(min(times)), int(max(times))
            self._c_tmin = lo if self._c_tmin is None else min(lo, self._c_tmin)
            self._c_tmax = hi if self._c_tmax is None else max(hi, self._c_tmax)
            self._packed.setdefault(cid, []).append(_pack_u64s(flat))
            flat.clear()
        return self._packed.setdefault(cid, [])

    def _chunk_entries(self):
        """[(channel id, packed index entries)] of the open chunk and its log time range."""
        tmin, tmax = self._c_tmin, self._c_tmax
        out = []
        for cid, flat in self._idx.items():
            parts = list(self._packed.get(cid, ()))
            if flat:
                times = flat[0::2]
                lo, hi = int(min(times)), int(max(times))
                tmin = lo if tmin is None else min(lo, tmin)
                tmax = hi if tmax is None else max(hi, tmax)
                parts.append(_pack_u64s(flat))
            out.append((cid, b''.join(parts)))
        return out, tmin, tmax

    def finalize_chunk(self) -> None:
        """Write the open chunk and its message indexes (nothing if it holds no message)."""
        from mcap.records import ChunkIndex
        if not self._idx:
            return
        entries, tmin, tmax = self._chunk_entries()
        data = self._buf
        compressed = self._compress(data) if self._compress is not None else data
        comp = self._compression_raw
        start = self._sink.tell()
        head = (_CHUNK_HEAD.pack(_OP_CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(compressed),
                                 tmin, tmax, len(data), zlib.crc32(data), len(comp))
                + comp + _U64.pack(len(compressed)))
        chunk_length = len(head) + len(compressed)
        pieces = [head, compressed]
        offsets: dict[int, int] = {}
        pos = index_start = start + chunk_length
        for cid, packed in entries:
            offsets[cid] = pos
            pieces.append(_MSG_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(packed), cid,
                                               len(packed)))
            pieces.append(packed)
            pos += _MSG_INDEX_HEAD.size + len(packed)
            n = len(packed) >> 4
            self._counts[cid] = self._counts.get(cid, 0) + n
            self._n_written += n
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=tmin, message_end_time=tmax, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=pos - index_start, compression=self._compression,
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self._t_min = tmin if self._t_min is None else min(tmin, self._t_min)
        self._t_max = tmax if self._t_max is None else max(tmax, self._t_max)
        self._new_chunk()
        self._sink.write(b''.join(pieces))

    # -- state --------------------------------------------------------------------------------
    def message_counts(self) -> dict[int, int]:
        """Messages per channel id (written chunks and the open one), first-message order."""
        counts = dict(self._counts)
        for cid, flat in self._idx.items():
            n = len(flat) // 2 + sum(len(p) for p in self._packed.get(cid, ())) // 16
            counts[cid] = counts.get(cid, 0) + n
        return counts

    def time_range(self) -> tuple[int | None, int | None]:
        """(first, last) log time of all messages so far, or (None, None)."""
        _, tmin, tmax = self._chunk_entries() if self._idx else ((), None, None)
        lo = [t for t in (self._t_min, tmin) if t is not None]
        hi = [t for t in (self._t_max, tmax) if t is not None]
        return (min(lo) if lo else None), (max(hi) if hi else None)

    def finish(self) -> None:
        """End the open chunk; write DataEnd, the summary, its offsets and the footer."""
        from mcap.data_stream import RecordBuilder
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset
        self.finalize_chunk()
        self._sink.write(self._record_bytes(DataEnd(0)))
        summary_start = self._sink.tell()
        sb = RecordBuilder()
        groups = []

        def group(opcode, records) -> None:
            g0 = sb.count
            for r in records:
                r.write(sb)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                        group_length=sb.count - g0))

        stats = Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts=dict(self._counts), chunk_count=len(self._chunk_indexes),
            message_count=self._n_written,
            message_start_time=self._t_min if self._t_min is not None else 0,
            message_end_time=self._t_max if self._t_max is not None else 0,
            metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas))
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for g in groups:
            g.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack('<BQQQ', _OP_FOOTER, 8 + 8 + 4,
                                     summary_start if summary else 0, summary_offset_start), crc)
        self._sink.write(summary)
        self._sink.write(self._record_bytes(Footer(
            summary_start=summary_start if summary else 0,
            summary_offset_start=summary_offset_start, summary_crc=crc)) + _MAGIC)

"""The chunked MCAP writer with a message path of its own (byte for byte mcap-python's Writer
1.6.0 output), and the unbuffered file it writes through.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from virtual_cavity.storage.chunkcore import (
    INDEX_FIELDS,
    MSG_HEAD_BYTES,
    lay_message_indexes,
    lay_rows,
    lay_template_rows,
)
from virtual_cavity.storage.crc import crc32
from virtual_cavity.storage.layout import _CHUNK_HEAD, _MAGIC, _OP_CHUNK, _OP_FOOTER, _U64, BagError



# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
#: a long recording hands its file pages back to the kernel every this many bytes (below)
WRITE_BEHIND_BYTES = 8 << 20


class _UnbufferedFile:
    """Write-only sink for mcap's Writer: every write goes straight to the kernel.

    mcap's Writer writes a chunk (and its message indexes) with a few large ``write`` calls
    when the chunk is full, so no user-space buffer is needed, and a killed process keeps every
    completed chunk.  Not a RawIOBase on purpose (mcap would wrap that in a BufferedWriter).

    Write-behind: each time the file grows by ``WRITE_BEHIND_BYTES``, the two slices before
    are given to ``posix_fadvise(DONTNEED)``: the older one (written back by then) leaves the
    page cache, the newer one starts its write-back.  A long recording then holds at most a
    few slices in the page cache, its pages are reused instead of new ones taken, and
    :meth:`close`'s fsync has little left to do.  Measured on the 2-core VM (700 MB in
    256 KiB writes): 250 MB/s without, 1 360 MB/s with (fsync included).
    """

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, 'O_BINARY', 0),
                           0o644)
        self._pos = 0
        self._behind = WRITE_BEHIND_BYTES if hasattr(os, 'posix_fadvise') else None

    def write(self, data) -> int:
        return self.writev((data,))

    def writev(self, parts) -> int:
        """Write the buffers ``parts`` one after the other (one system call, no joined copy)."""
        views = [memoryview(p).cast('B') for p in parts]
        views = [v for v in views if len(v)]
        total = sum(len(v) for v in views)
        while views:
            n = os.writev(self._fd, views) if len(views) > 1 else os.write(self._fd, views[0])
            while views and n >= len(views[0]):
                n -= len(views[0])
                views.pop(0)
            if views:
                views[0] = views[0][n:]
        self._pos += total
        if self._behind is not None and self._pos >= self._behind:
            step = WRITE_BEHIND_BYTES
            edge = self._pos - self._pos % step
            start = max(0, edge - 2 * step)
            os.posix_fadvise(self._fd, start, edge - start, os.POSIX_FADV_DONTNEED)
            self._behind = edge + step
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
        return zstandard.compress
    if name == 'lz4':
        return lz4.frame.compress
    return None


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
    itself.  Messages are not: the open chunk is a ``uint8`` numpy buffer and its index entries a
    ``uint64`` array (channel, log time, offset); :meth:`add_message` copies a prebuilt 31-byte
    record head and the payload into it, :meth:`add_table` lays out a whole table of messages
    in one compiled call, and the message indexes of an ended chunk are built by another
    (:mod:`virtual_cavity.storage.chunkcore`).  Message counts and time ranges are derived from
    the index entries when a chunk ends, not per message.
    """

    def __init__(self, sink, chunk_size: int, compression: str, profile: str, library: str):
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
        # The open chunk: its data (capacity for the chunk and the record that ends it) and
        # its index entries (channel, log time, offset), at most one per 31 bytes of data.
        self._chunk = np.empty(self._chunk_size + 4096, dtype=np.uint8)
        self._view = memoryview(self._chunk)
        self._index = np.empty((self._chunk_size // MSG_HEAD_BYTES + 2, INDEX_FIELDS),
                               dtype=np.uint64)
        self._new_chunk()
        rb = RecordBuilder()
        Header(profile, library).write(rb)
        sink.write(_MAGIC)
        sink.write(rb.end())

    def _new_chunk(self) -> None:
        self._fill = 0         # bytes of uncompressed chunk data in self._chunk
        self._n_index = 0      # index entries of the open chunk in self._index

    def _reserve(self, extra: int) -> None:
        """Make room in the chunk buffer for ``extra`` more bytes."""
        need = self._fill + extra
        if need > len(self._chunk):
            bigger = np.empty(max(need, 2 * len(self._chunk)), dtype=np.uint8)
            bigger[:self._fill] = self._chunk[:self._fill]
            self._chunk = bigger
            self._view = memoryview(bigger)

    # -- records written rarely ---------------------------------------------------------------
    @staticmethod
    def _record_bytes(record) -> bytes:
        rb = RecordBuilder()
        record.write(rb)
        return rb.end()

    def _append_to_chunk(self, record) -> None:
        data = self._record_bytes(record)
        self._reserve(len(data))
        self._view[self._fill:self._fill + len(data)] = data
        self._fill += len(data)
        if self._fill > self._chunk_size:
            self.finalize_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._append_to_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=metadata)
        self._channels[channel.id] = channel
        self._append_to_chunk(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = self._record_bytes(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._sink.tell(), length=len(rec), name=name))
        self._sink.write(rec)

    # -- messages -----------------------------------------------------------------------------
    def add_message(self, cid: int, head: bytes, data: bytes, log_time: int) -> None:
        """Append one message: ``head`` = ``_MSG_REC.pack(...)`` of ``data`` (validated)."""
        f = self._fill
        end = f + MSG_HEAD_BYTES + len(data)
        if end > len(self._chunk):
            self._reserve(end - f)
        view = self._view
        view[f:f + MSG_HEAD_BYTES] = head
        view[f + MSG_HEAD_BYTES:end] = data
        self._index[self._n_index] = (cid, log_time, f)
        self._n_index += 1
        self._fill = end
        if end > self._chunk_size:
            self.finalize_chunk()

    def add_messages(self, cids, heads, datas, log_times) -> None:
        """:meth:`add_message` for each item of the (validated) sequences."""
        add = self.add_message
        for cid, head, data, t in zip(cids, heads, datas, log_times):
            add(cid, head, data, t)

    def add_table(self, flat, col_base, col_width, col_cid, row_of, log_ns, pub_ns) -> None:
        """Append a table of messages (validated), row by row, in column order within a row.

        The arguments are those of :func:`virtual_cavity.storage.chunkcore.lay_rows` (numpy
        arrays): message (row r, column j) exists where ``row_of[j, r] >= 0``.  Chunks end
        exactly where :meth:`add_message` would end them.
        """
        self._lay(lay_rows, int(col_width.max(initial=0)), len(log_ns),
                  (flat, col_base, col_width, col_cid, row_of, log_ns, pub_ns))

    def add_template_table(self, tpl, tpl_base, tpl_width, col_cid, stamp_off, field_off,
                           field_src, values, present, log_ns, pub_ns) -> None:
        """:meth:`add_table` for fixed-layout messages encoded from their values (validated):
        the arguments of :func:`virtual_cavity.storage.chunkcore.lay_template_rows`."""
        self._lay(lay_template_rows, int(tpl_width.max(initial=0)), len(log_ns),
                  (tpl, tpl_base, tpl_width, col_cid, stamp_off, field_off, field_src, values,
                   present, log_ns, pub_ns))

    def _lay(self, lay, max_width: int, n: int, args) -> None:
        """Run the compiled ``lay`` over a table of n rows, ending each chunk that fills up."""
        room = self._chunk_size + 1 + MSG_HEAD_BYTES + max_width
        if len(self._chunk) < room:
            self._reserve(room - self._fill)
        r = j = 0
        while True:
            r, j, self._fill, self._n_index = lay(
                self._chunk, self._fill, self._chunk_size, *args, r, j, self._index,
                self._n_index)
            if self._fill > self._chunk_size:
                self.finalize_chunk()
            if r >= n:
                break

    def finalize_chunk(self) -> None:
        """Write the open chunk and its message indexes (nothing if it holds no message)."""
        n_index = self._n_index
        if n_index == 0:
            return
        n_channels = len(self._channels)
        out = np.empty(15 * n_channels + 16 * n_index, dtype=np.uint8)
        channels = np.empty(n_channels, dtype=np.int64)
        offsets = np.empty(n_channels, dtype=np.int64)
        counts = np.empty(n_channels, dtype=np.int64)
        size, n_ch, tmin, tmax = lay_message_indexes(self._index, n_index, out, channels,
                                                     offsets, counts)
        tmin, tmax = int(tmin), int(tmax)
        data = self._view[:self._fill]
        compressed = self._compress(data) if self._compress is not None else data
        comp = self._compression_raw
        start = self._sink.tell()
        head = (_CHUNK_HEAD.pack(_OP_CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(compressed),
                                 tmin, tmax, len(data), crc32(data), len(comp))
                + comp + _U64.pack(len(compressed)))
        chunk_length = len(head) + len(compressed)
        index_start = start + chunk_length
        offs: dict[int, int] = {}
        for cid, off, cnt in zip(channels[:n_ch].tolist(), offsets[:n_ch].tolist(),
                                 counts[:n_ch].tolist()):
            offs[cid] = index_start + off
            self._counts[cid] = self._counts.get(cid, 0) + cnt
        self._n_written += n_index
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=tmin, message_end_time=tmax, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=offs,
            message_index_length=size, compression=self._compression,
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self._t_min = tmin if self._t_min is None else min(tmin, self._t_min)
        self._t_max = tmax if self._t_max is None else max(tmax, self._t_max)
        self._sink.writev((head, compressed, out[:size]))
        self._new_chunk()

    # -- state --------------------------------------------------------------------------------
    def _open_entries(self):
        """Index entries of the open chunk (a view: channel, log time, offset per row)."""
        return self._index[:self._n_index]

    def message_counts(self) -> dict[int, int]:
        """Messages per channel id (written chunks and the open one), first-message order."""
        counts = dict(self._counts)
        entries = self._open_entries()
        if len(entries):
            cids, first, n = np.unique(entries[:, 0], return_index=True, return_counts=True)
            for k in np.argsort(first, kind='stable').tolist():
                cid = int(cids[k])
                counts[cid] = counts.get(cid, 0) + int(n[k])
        return counts

    def time_range(self) -> tuple[int | None, int | None]:
        """(first, last) log time of all messages so far, or (None, None)."""
        entries = self._open_entries()
        lo = [t for t in (self._t_min,) if t is not None]
        hi = [t for t in (self._t_max,) if t is not None]
        if len(entries):
            lo.append(int(entries[:, 1].min()))
            hi.append(int(entries[:, 1].max()))
        return (min(lo) if lo else None), (max(hi) if hi else None)

    def finish(self) -> None:
        """End the open chunk; write DataEnd, the summary, its offsets and the footer."""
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
        crc = crc32(summary)
        crc = crc32(struct.pack('<BQQQ', _OP_FOOTER, 8 + 8 + 4,
                                     summary_start if summary else 0, summary_offset_start), crc)
        self._sink.write(summary)
        self._sink.write(self._record_bytes(Footer(
            summary_start=summary_start if summary else 0,
            summary_offset_start=summary_offset_start, summary_crc=crc)) + _MAGIC)

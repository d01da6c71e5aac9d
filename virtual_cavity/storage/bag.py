"""rosbag2-compatible MCAP bags without rosbag2 (and without rclpy).

A bag is a directory ``<dir>/`` holding ``<dirname>_0.mcap`` and, once the writer is closed,
``metadata.yaml`` -- the layout, file naming and metadata format of rosbag2's ``mcap`` storage
plugin in ROS 2 Jazzy.  What was checked against rosbag2 (branch ``jazzy``):

* ``rosbag2_storage/include/rosbag2_storage/yaml.hpp`` and ``.../bag_metadata.hpp``: the
  ``metadata.yaml`` keys and their order, metadata version 9, ``custom_data: ~`` when empty,
  ``starting_time`` = int64 max and ``duration`` 0 for a bag without messages;
  ``rosbag2_storage/src/rosbag2_storage/qos.cpp``: from version 9 ``offered_qos_profiles`` is a
  YAML *sequence* in ``metadata.yaml`` (policy names such as ``keep_last``; durations as
  ``{sec, nsec}``) and a YAML *string* (``YAML::Dump`` of the same sequence) in the MCAP channel
  metadata; ``rosbag2_storage/src/rosbag2_storage/metadata_io.cpp``: the file is
  ``{rosbag2_bagfile_information: <BagMetadata>}``.
* ``rosbag2_storage_mcap/src/mcap_storage.cpp``: MCAP profile ``ros2``, no chunk compression
  and no chunk CRC by default (we keep the CRC: it lets :func:`recover_bag` validate chunks),
  one schema per type (name ``pkg/msg/Type``, encoding ``ros2msg``, the full definition text),
  one channel per topic (message encoding ``cdr``, channel metadata ``offered_qos_profiles`` and
  ``topic_type_hash``), message ``sequence`` 0, and the ``rosbag2`` metadata record whose single
  key ``serialized_metadata`` holds the ``YAML::Dump`` of the BagMetadata node (not wrapped in
  ``rosbag2_bagfile_information``); ``rosbag2_cpp/src/rosbag2_cpp/writers/sequential_writer.cpp``
  writes that record once at open and once at close, then ``metadata.yaml``.
* ``rosbag2_cpp/src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp``: the
  schema text (see :mod:`virtual_cavity.storage.msgdefs`).
* ``rosbag2_py/src/rosbag2_py/format_bag_metadata.cpp``: the layout of :func:`format_bag_info`.

The MCAP file is written chunked (``chunk_size`` bytes, default 256 KiB) through an unbuffered
file: each chunk reaches the kernel as soon as it is complete, so killing the process loses only
the chunk being filled.  :func:`recover_bag` rewrites such a truncated file as a valid bag.

The file is byte for byte what mcap-python's ``Writer`` (1.6.0) writes for the same calls
(chunk CRCs on, summary with statistics, chunk/metadata indexes and summary offsets, message
indexes after every chunk), but messages do not go through its per-message record objects:
:class:`_McapChunkWriter` appends prebuilt message records to a bytearray and keeps the message
index entries as ints (``BagWriter.write``, ``write_many``), or takes whole blocks of records
built with numpy (``BagWriter.write_table``); schema, channel, metadata and summary records
are still built by ``mcap.records``.
"""
from __future__ import annotations

import io
import operator
import os
import struct
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Union
from collections.abc import Iterator, Mapping, Sequence

import yaml

from virtual_cavity.storage import msgdefs
from virtual_cavity.wire.cdr import (CLOCK_TYPE, VECTOR3_STAMPED, decode_clock,  # noqa: F401
                                     decode_vector3_stamped, encode_clock, encode_vector3_stamped,
                                     split_ns)

__all__ = [
    'BagError', 'BagWriter', 'bag_info', 'format_bag_info', 'read_messages',
    'read_raw_messages', 'recover_bag', 'qos_profile_yaml', 'DEFAULT_QOS_PROFILES',
    'DEFAULT_CHUNK_SIZE', 'encode_vector3_stamped', 'encode_clock', 'decode_vector3_stamped',
    'decode_clock', 'split_ns', 'VECTOR3_STAMPED', 'CLOCK_TYPE',
]

PathLike = Union[str, 'os.PathLike[str]']

METADATA_VERSION = 9            # rosbag2_storage::BagMetadata::version in Jazzy
STORAGE_IDENTIFIER = 'mcap'
PROFILE = 'ros2'
MESSAGE_ENCODING = 'cdr'
SCHEMA_ENCODING = 'ros2msg'
METADATA_FILENAME = 'metadata.yaml'
ROSBAG2_RECORD = 'rosbag2'      # name of rosbag2's own MCAP metadata record
DEFAULT_CHUNK_SIZE = 256 * 1024
_INT64_MAX = 2 ** 63 - 1        # rosbag2's starting_time of a bag without messages
_U64_MAX = 2 ** 64 - 1
_MAGIC = b'\x89MCAP0\r\n'
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_OP_MESSAGE_INDEX = 0x07
_REC_HEAD = struct.Struct('<BQ')
_MSG_HEAD = struct.Struct('<HIQQ')
_MSG_REC = struct.Struct('<BQHIQQ')       # Message record before its data: opcode .. publish time
_MSG_REC_PACK = _MSG_REC.pack
_CHUNK_HEAD = struct.Struct('<BQQQQII')   # Chunk record up to its compression string
_MSG_INDEX_HEAD = struct.Struct('<BQHI')  # MessageIndex record before its entries
_U64 = struct.Struct('<Q')


class BagError(ValueError):
    """A bag cannot be written or read: the message names the path and the reason."""


# --------------------------------------------------------------------------------------------
# QoS profiles
# --------------------------------------------------------------------------------------------
_INFINITE = (9223372036, 854775807)   # RMW_DURATION_INFINITE as rosbag2 writes it


def qos_profile_yaml(*, history: str = 'keep_last', depth: int = 10,
                     reliability: str = 'reliable', durability: str = 'volatile',
                     deadline: tuple[int, int] = _INFINITE,
                     lifespan: tuple[int, int] = _INFINITE,
                     liveliness: str = 'automatic',
                     liveliness_lease_duration: tuple[int, int] = _INFINITE,
                     avoid_ros_namespace_conventions: bool = False) -> str:
    """One offered QoS profile as the YAML string rosbag2 (Jazzy, v9) stores per channel.

    Policy names are those of ``rmw_qos_*_policy_to_str`` (``keep_last``, ``keep_all``,
    ``reliable``, ``best_effort``, ``volatile``, ``transient_local``, ``automatic``, ...);
    durations are ``(sec, nsec)``.  Concatenate several results for several publishers.
    """
    def dur(name: str, v: tuple[int, int]) -> str:
        return f'  {name}:\n    sec: {int(v[0])}\n    nsec: {int(v[1])}\n'
    return (f'- history: {history}\n  depth: {int(depth)}\n  reliability: {reliability}\n'
            f'  durability: {durability}\n' + dur('deadline', deadline)
            + dur('lifespan', lifespan) + f'  liveliness: {liveliness}\n'
            + dur('liveliness_lease_duration', liveliness_lease_duration)
            + f'  avoid_ros_namespace_conventions: '
              f'{"true" if avoid_ros_namespace_conventions else "false"}')


#: Reliable, keep-last(10), volatile, infinite deadline/lifespan/lease: our publishers' offer.
DEFAULT_QOS_PROFILES = qos_profile_yaml()


def _parse_qos(text: str, where: str) -> list[Any]:
    if text is None or text == '':
        return []
    if not isinstance(text, str):
        raise BagError(f'{where}: offered_qos_profiles must be a YAML string, got {type(text)}')
    try:
        node = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise BagError(f'{where}: offered_qos_profiles is not valid YAML: {e}') from None
    if node is None:
        return []
    if not isinstance(node, list) or not all(isinstance(p, dict) for p in node):
        raise BagError(f'{where}: offered_qos_profiles must be a YAML sequence of mappings')
    return node


# --------------------------------------------------------------------------------------------
# YAML output close to yaml-cpp's (block style, sequences indented under their key)
# --------------------------------------------------------------------------------------------
class _YamlDumper(yaml.SafeDumper):
    def increase_indent(self, flow: bool = False, indentless: bool = False):  # noqa: D401
        return super().increase_indent(flow, False)


_YamlDumper.add_representer(
    type(None), lambda d, _v: d.represent_scalar('tag:yaml.org,2002:null', '~'))
_YamlDumper.add_representer(
    str, lambda d, v: d.represent_scalar('tag:yaml.org,2002:str', v, style='"' if v == '' else None))


def _dump_yaml(node: Any) -> str:
    return yaml.dump(node, Dumper=_YamlDumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=1 << 30)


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


def _time_array(values, what: str):
    """``values`` as a 1-D uint64 numpy array of nanoseconds, or BagError."""
    import numpy as np
    try:
        a = np.asarray(values)
    except (TypeError, ValueError, OverflowError):
        a = np.asarray(values, dtype=object)
    if a.ndim != 1:
        raise BagError(f'{what} must be a 1-D sequence of integers (ns), got shape {a.shape}')
    if a.dtype.kind not in 'iu':
        if a.dtype.kind == 'O' and all(isinstance(v, int) for v in a.tolist()):
            if a.size and (min(a.tolist()) < 0 or max(a.tolist()) > _U64_MAX):
                raise BagError(f'{what}: timestamps must be in [0, 2**64)')
            return a.astype(np.uint64)
        raise BagError(f'{what}: timestamps must be integers (ns), got dtype {a.dtype}')
    if a.dtype.kind == 'i' and a.size and int(a.min()) < 0:
        raise BagError(f'{what}: timestamps must be in [0, 2**64), got {int(a.min())}')
    return a.astype(np.uint64, copy=False)


#: write_table builds its records in row slices of about this many bytes (cache-sized)
_TABLE_SLICE_BYTES = 2 << 20

#: numpy dtype of a Message record up to its data (as _MSG_REC), built on first use
_MSG_REC_DTYPE = None


def _msg_rec_dtype():
    global _MSG_REC_DTYPE
    if _MSG_REC_DTYPE is None:
        import numpy as np
        _MSG_REC_DTYPE = np.dtype([('op', 'u1'), ('len', '<u8'), ('cid', '<u2'), ('seq', '<u4'),
                                   ('log', '<u8'), ('pub', '<u8')])
        assert _MSG_REC_DTYPE.itemsize == _MSG_REC.size
    return _MSG_REC_DTYPE


class BagWriter:
    """Write a rosbag2 (Jazzy) ``mcap`` bag directory.

    ``BagWriter(dir_path, *, metadata=None)`` creates ``dir_path`` (which must not exist or be
    empty) with ``<dirname>_0.mcap``; :meth:`close` finalises the MCAP (summary, statistics,
    chunk and metadata indexes) and writes ``metadata.yaml``.  ``metadata`` is rosbag2's
    ``custom_data`` (str -> str; values are converted with ``str``).  Use as a context manager.

    Messages are already-serialised CDR bytes.  :meth:`write` appends one; :meth:`write_many`
    a sequence (one lock, one validation pass); :meth:`write_table` a table of fixed-size
    messages in numpy arrays (rows in order, a row's topics in order), without a Python loop
    per message.  All three are thread-safe (one lock) and produce the same bytes for the same
    messages: the MCAP records of mcap-python's Writer (see :class:`_McapChunkWriter`).
    """

    def __init__(self, dir_path: PathLike, *, metadata: Mapping[str, Any] | None = None,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: str | None = None):
        from mcap.writer import LIBRARY_IDENTIFIER

        self._dir = Path(dir_path)
        if self._dir.exists():
            if not self._dir.is_dir():
                raise BagError(f'bag path {self._dir} exists and is not a directory')
            if any(self._dir.iterdir()):
                raise BagError(f'bag directory {self._dir} already exists and is not empty; '
                               'refusing to overwrite a bag')
        if int(chunk_size) < 1024:
            raise BagError(f'chunk_size {chunk_size} is too small (>= 1024 bytes)')
        comp = _compression(compression)
        self._custom_data = self._check_str_dict(metadata or {}, 'custom_data (metadata=)')
        try:
            _compressor(comp)
        except ImportError as e:
            raise BagError(f'cannot start the MCAP writer for {self._dir}: chunk compression '
                           f'{comp!r} needs a module that is not installed ({e})') from None
        try:
            self._dir.mkdir(parents=True, exist_ok=True)
            self._file_name = f'{self._dir.name}_0.mcap'
            self._sink = _UnbufferedFile(self._dir / self._file_name)
        except OSError as e:
            raise BagError(f'cannot create bag {self._dir}: {e}') from None
        try:
            self._mcap = _McapChunkWriter(self._sink, int(chunk_size), comp, PROFILE,
                                          f'virtual_cavity.storage.bag; {LIBRARY_IDENTIFIER}')
        except Exception as e:
            self._sink.close(sync=False)
            raise BagError(f'cannot start the MCAP writer for {self._dir}: {e}') from None
        self._lock = threading.Lock()
        self._ros_distro = os.environ.get('ROS_DISTRO') or 'jazzy'
        self._topics: dict[str, dict[str, Any]] = {}   # name -> info (insertion ordered)
        self._channel_ids: dict[str, int] = {}
        self._channel_set: set = set()
        self._schema_ids: dict[str, int] = {}
        self._closed = False
        # As rosbag2's SequentialWriter::open: a first 'rosbag2' record (empty topics).
        self._write_rosbag2_record()

    # -- properties ---------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        """The bag directory."""
        return self._dir

    @property
    def mcap_path(self) -> Path:
        """The MCAP file inside the bag directory."""
        return self._dir / self._file_name

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        with self._lock:
            return sum(self._mcap.message_counts().values())

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f'BagWriter({str(self._dir)!r}, topics={list(self._topics)}, closed={self._closed})'

    # -- API ----------------------------------------------------------------------------------
    def add_topic(self, name: str, msg_type: str,
                  offered_qos_profiles: str = DEFAULT_QOS_PROFILES, *,
                  definition: str | bytes | None = None,
                  definition_encoding: str = SCHEMA_ENCODING,
                  type_description_hash: str | None = None) -> int:
        """Register topic ``name`` of ``msg_type`` (``pkg/msg/Type``); returns the channel id.

        The schema is the rosbag2-style full definition built from the installed ``.msg``
        files unless ``definition`` is given (e.g. copied from another bag).  Adding the same
        topic again with the same type is a no-op (as rosbag2 does); with another type it is an
        error.
        """
        self._check_open()
        if not isinstance(name, str) or not name:
            raise BagError(f'{self._dir}: topic name must be a non-empty string, got {name!r}')
        try:
            full_type = msgdefs.normalize_type(msg_type)
        except msgdefs.MessageDefinitionError as e:
            raise BagError(f'{self._dir}: topic {name!r}: {e}') from None
        where = f'{self._dir}: topic {name!r}'
        if name in self._topics:
            if self._topics[name]['type'] != full_type:
                raise BagError(f'{where} already added with type {self._topics[name]["type"]}, '
                               f'not {full_type}')
            return self._channel_ids[name]
        qos_list = _parse_qos(offered_qos_profiles, where)
        if type_description_hash is None:
            type_description_hash = msgdefs.type_description_hash(full_type)
        with self._lock:
            schema_id = self._schema_ids.get(full_type)
            if schema_id is None:
                if definition is None:
                    try:
                        definition = msgdefs.full_definition(full_type)
                    except msgdefs.MessageDefinitionError as e:
                        raise BagError(f'{where}: {e}') from None
                data = definition.encode('utf-8') if isinstance(definition, str) \
                    else bytes(definition)
                schema_id = self._mcap.register_schema(full_type, definition_encoding, data)
                self._schema_ids[full_type] = schema_id
            channel_id = self._mcap.register_channel(
                name, MESSAGE_ENCODING, schema_id,
                {'offered_qos_profiles': offered_qos_profiles or '',
                 'topic_type_hash': type_description_hash or ''})
            self._topics[name] = {'type': full_type, 'qos': qos_list,
                                  'hash': type_description_hash or '', 'channel_id': channel_id}
            self._channel_ids[name] = channel_id
            self._channel_set.add(channel_id)
        return channel_id

    def write(self, topic: str, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialised message (``log_time_ns``: receive / sim time, ns)."""
        try:
            cid = self._channel_ids[topic]
            if type(cdr_bytes) is not bytes:
                raise TypeError
            head = _MSG_REC_PACK(_OP_MESSAGE, 22 + len(cdr_bytes), cid, 0, log_time_ns,
                                 log_time_ns if publish_time_ns is None else publish_time_ns)
        except (KeyError, TypeError, struct.error):
            cid, cdr_bytes, log_time_ns, publish_time_ns = self._checked_message(
                topic, cdr_bytes, log_time_ns, publish_time_ns)
            head = _MSG_REC_PACK(_OP_MESSAGE, 22 + len(cdr_bytes), cid, 0, log_time_ns,
                                 publish_time_ns)
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            self._mcap.add_message(cid, head, cdr_bytes, log_time_ns)

    def write_many(self, topics: str | int | Sequence[str | int],
                   payloads: Sequence[bytes], log_times_ns: Sequence[int],
                   publish_times_ns: Sequence[int] | None = None) -> None:
        """Append ``len(payloads)`` messages, as many :meth:`write` calls would, in order.

        ``topics``: one topic for all messages, or one per message; a topic is its name or the
        channel id :meth:`add_topic` returned.  ``log_times_ns`` (and ``publish_times_ns``,
        default the log times): one per message.  Everything is validated before the first
        message is written (a BagError names the index of the offending message).
        """
        self._check_open()
        payloads = list(payloads)
        n = len(payloads)
        if isinstance(topics, (str, int)):
            cids = [self._channel_of(topics)] * n
        else:
            cache: dict[Any, int] = {}
            cids = []
            for tp in topics:
                cid = cache.get(tp) if isinstance(tp, (str, int)) and not isinstance(tp, bool) \
                    else None
                if cid is None:
                    cid = cache[tp] = self._channel_of(tp)
                cids.append(cid)
        log_times = list(log_times_ns)
        pub_times = log_times if publish_times_ns is None else list(publish_times_ns)
        if not (len(cids) == len(log_times) == len(pub_times) == n):
            raise BagError(f'{self._dir}: write_many: {len(cids)} topics, {n} payloads, '
                           f'{len(log_times)} log times, {len(pub_times)} publish times')
        pack = _MSG_REC_PACK
        heads = []
        append = heads.append
        i = 0
        try:
            for i in range(n):
                data = payloads[i]
                if type(data) is not bytes:
                    raise TypeError
                append(pack(_OP_MESSAGE, 22 + len(data), cids[i], 0, log_times[i], pub_times[i]))
        except (TypeError, struct.error):
            names = self._topics_by_cid()
            for j in range(i, n):    # diagnose (or normalise) the rest one by one
                topic = names[cids[j]]
                try:
                    _, payloads[j], log_times[j], pt = self._checked_message(
                        topic, payloads[j], log_times[j],
                        None if publish_times_ns is None else pub_times[j])
                except BagError as e:
                    raise BagError(f'{e} (write_many: message {j})') from None
                if publish_times_ns is not None:
                    pub_times[j] = pt
                append(pack(_OP_MESSAGE, 22 + len(payloads[j]), cids[j], 0, log_times[j],
                            pt))
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            self._mcap.add_messages(cids, heads, payloads, log_times)

    def write_table(self, topics: Sequence[str | int], payloads: Sequence[Any],
                    log_times_ns, present: Sequence[Any] | None = None,
                    publish_times_ns=None) -> int:
        """Append a table of fixed-size messages (numpy), without a Python loop per message.

        Row ``i`` holds, for each column ``j``, the message ``payloads[j][i]`` on
        ``topics[j]`` (name or channel id) at ``log_times_ns[i]`` (publish time
        ``publish_times_ns[i]``, default the log time); ``payloads[j]`` is a 2-D ``uint8``
        array ``(n, size_j)`` (e.g. from
        :func:`virtual_cavity.wire.cdr.encode_vector3_stamped_array`).  ``present[j]``
        (``None`` = every row) is a boolean array of length n: column ``j`` has a message
        only in the rows where it is true; its payload array then has either n rows or one
        row per such row.  Messages are written row by row, in column order within a row --
        the bytes of the same :meth:`write` calls in that order.  Everything is validated
        before anything is written.  Returns the number of messages written.
        """
        import numpy as np
        self._check_open()
        topics = list(topics)
        payloads = list(payloads)
        m = len(topics)
        if len(payloads) != m or (present is not None and len(present) != m):
            raise BagError(f'{self._dir}: write_table: {m} topics, {len(payloads)} payload '
                           f'columns' + ('' if present is None else
                                         f', {len(present)} presence columns'))
        t = _time_array(log_times_ns, f'{self._dir}: write_table log_times_ns')
        n = len(t)
        pt = t if publish_times_ns is None else _time_array(
            publish_times_ns, f'{self._dir}: write_table publish_times_ns')
        if len(pt) != n:
            raise BagError(f'{self._dir}: write_table: {n} log times, {len(pt)} publish times')
        cols = []      # (channel id, payload, mask or None, payload has a row per row)
        for j in range(m):
            cid = self._channel_of(topics[j])
            p = payloads[j]
            mask = None if present is None or present[j] is None \
                else np.asarray(present[j], dtype=bool)
            if mask is not None and mask.shape != (n,):
                raise BagError(f'{self._dir}: write_table: presence column {j} must have '
                               f'shape ({n},), got {mask.shape}')
            k = n if mask is None else int(np.count_nonzero(mask))
            if not isinstance(p, np.ndarray) or p.dtype != np.uint8 or p.ndim != 2 \
                    or p.shape[0] not in (n, k):
                raise BagError(f'{self._dir}: write_table: payload column {j} ({topics[j]!r}) '
                               f'must be a uint8 array of shape ({n}, size)'
                               + (f' or ({k}, size)' if k != n else '') + ', got '
                               f'{getattr(p, "dtype", type(p).__name__)} '
                               f'{getattr(p, "shape", "")}')
            if k == 0:
                continue
            cols.append((cid, p, None if k == n else mask, p.shape[0] == n))
        if n == 0 or not cols:
            return 0
        sizes = np.array([_MSG_REC.size + c[1].shape[1] for c in cols], dtype=np.int64)
        # Sparse payload columns: payload row of table row r0 = number of rows before it kept.
        first_payload_row = [None if full else np.concatenate(([0], np.cumsum(mask)))
                             for _, _, mask, full in cols]
        step = max(64, _TABLE_SLICE_BYTES // int(sizes.sum()))   # rows per cache-sized slice
        total = 0
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            for r0 in range(0, n, step):
                r1 = min(n, r0 + step)
                part = []
                for (cid, p, mask, full), fp in zip(cols, first_payload_row):
                    if full:
                        part.append((cid, p[r0:r1], None if mask is None else mask[r0:r1]))
                    else:
                        part.append((cid, p[int(fp[r0]):int(fp[r1])], mask[r0:r1]))
                total += self._add_table_rows(part, sizes, t[r0:r1], pt[r0:r1])
        return total

    def _add_table_rows(self, cols, sizes, t, pt) -> int:
        """Rows of :meth:`write_table` (validated; payloads of kept rows only where masked)."""
        import numpy as np
        n = len(t)
        width = int(sizes.sum())
        rows = np.empty((n, width), dtype=np.uint8)
        head = np.empty(n, dtype=_msg_rec_dtype())
        head['op'] = _OP_MESSAGE
        head['seq'] = 0
        head['log'] = t
        head['pub'] = pt
        head_bytes = head.view(np.uint8).reshape(n, _MSG_REC.size)
        masks = []
        o = 0
        for (cid, p, mask), size in zip(cols, sizes.tolist()):
            if mask is not None and mask.all():
                mask = None
            masks.append(mask)
            head['len'] = size - 9
            head['cid'] = cid
            rows[:, o:o + _MSG_REC.size] = head_bytes
            if len(p) == n:
                rows[:, o + _MSG_REC.size:o + size] = p
            else:      # only the rows that keep this column
                rows[mask, o + _MSG_REC.size:o + size] = p
            o += size
        col_cids = np.array([c[0] for c in cols], dtype=np.int64)
        mc = len(cols)
        if all(mask is None for mask in masks):
            data = rows.reshape(-1)
            rec_col = np.tile(np.arange(mc), n)
            rec_row = np.repeat(np.arange(n), mc)
        else:
            keep = np.ones((n, mc), dtype=bool)
            for j, mask in enumerate(masks):
                if mask is not None:
                    keep[:, j] = mask
            data = rows[np.repeat(keep, sizes, axis=1)]
            flat = np.flatnonzero(keep)
            rec_col, rec_row = flat % mc, flat // mc
        rec_size = sizes[rec_col]
        ends = np.cumsum(rec_size)
        starts = ends - rec_size
        self._mcap.add_block(data, starts, ends, col_cids[rec_col], t[rec_row])
        return len(starts)

    def write_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Write an MCAP metadata record (e.g. ``run_provenance``, ``run_status``).

        Values are converted with ``str``.  Several records may share a name; readers here
        take the last one.  ``rosbag2`` is reserved.
        """
        self._check_open()
        if not isinstance(name, str) or not name:
            raise BagError(f'{self._dir}: metadata record name must be a non-empty string')
        if name == ROSBAG2_RECORD:
            raise BagError(f'{self._dir}: metadata record name {ROSBAG2_RECORD!r} is reserved')
        payload = self._check_str_dict(data, f'metadata record {name!r}')
        with self._lock:
            self._mcap.add_metadata(name, payload)

    def flush(self) -> None:
        """End the current chunk now so that it is on disk (e.g. from a timer at low rates)."""
        self._check_open()
        with self._lock:
            self._mcap.finalize_chunk()

    def close(self) -> None:
        """Finalise the MCAP file and write ``metadata.yaml``.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                node = self._metadata_node()
                self._mcap.add_metadata(
                    ROSBAG2_RECORD, {'serialized_metadata': _dump_yaml(node)})
                self._mcap.finish()
            finally:
                self._sink.close()
            tmp = self._dir / (METADATA_FILENAME + '.tmp')
            try:
                tmp.write_text(_dump_yaml({'rosbag2_bagfile_information': node}),
                               encoding='utf-8')
                os.replace(tmp, self._dir / METADATA_FILENAME)
            except OSError as e:
                raise BagError(f'cannot write {self._dir / METADATA_FILENAME}: {e}') from None

    # -- internals ----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'{self._dir}: bag writer is closed')

    def _channel_of(self, topic: str | int) -> int:
        """Channel id of a topic name or of a channel id; BagError if not added."""
        if isinstance(topic, str):
            cid = self._channel_ids.get(topic)
            if cid is not None:
                return cid
        elif not isinstance(topic, bool):
            try:
                cid = operator.index(topic)       # int, numpy integer
            except TypeError:
                cid = None
            if cid in self._channel_set:
                return cid
        self._check_open()
        raise BagError(f'{self._dir}: topic {topic!r} was not added (call add_topic first)')

    def _topics_by_cid(self) -> dict[int, str]:
        return {cid: name for name, cid in self._channel_ids.items()}

    def _checked_message(self, topic, cdr_bytes, log_time_ns, publish_time_ns):
        """(channel id, bytes, log time, publish time) of a valid message, else BagError."""
        try:
            cid = self._channel_ids[topic]
        except (KeyError, TypeError):
            self._check_open()
            raise BagError(f'{self._dir}: topic {topic!r} was not added (call add_topic first)'
                           ) from None
        try:
            log_time_ns = operator.index(log_time_ns)
            publish_time_ns = log_time_ns if publish_time_ns is None \
                else operator.index(publish_time_ns)
        except TypeError:
            raise BagError(f'{self._dir}: topic {topic!r}: timestamps must be integers (ns), '
                           f'got {log_time_ns!r}, {publish_time_ns!r}') from None
        if not (0 <= log_time_ns <= _U64_MAX and 0 <= publish_time_ns <= _U64_MAX):
            raise BagError(f'{self._dir}: topic {topic!r}: timestamps must be in [0, 2**64), '
                           f'got {log_time_ns}, {publish_time_ns}')
        if type(cdr_bytes) is not bytes:
            if not isinstance(cdr_bytes, (bytearray, memoryview)):
                raise BagError(f'{self._dir}: topic {topic!r}: message data must be bytes, '
                               f'got {type(cdr_bytes).__name__}')
            cdr_bytes = bytes(cdr_bytes)
        return cid, cdr_bytes, log_time_ns, publish_time_ns

    @staticmethod
    def _check_str_dict(data: Mapping[str, Any], what: str) -> dict[str, str]:
        if not isinstance(data, Mapping):
            raise BagError(f'{what} must be a mapping of str to str, got {type(data).__name__}')
        out = {}
        for k, v in data.items():
            if not isinstance(k, str):
                raise BagError(f'{what}: keys must be str, got {k!r}')
            out[k] = v if isinstance(v, str) else str(v)
        return out

    def _metadata_node(self) -> dict[str, Any]:
        """rosbag2_storage::BagMetadata as YAML::convert<BagMetadata>::encode lays it out."""
        counts = self._mcap.message_counts()
        total = sum(counts.values())
        t_min, t_max = self._mcap.time_range()
        start = t_min if total else _INT64_MAX
        duration = (t_max - t_min) if total else 0
        topics = []
        for name, t in self._topics.items():
            topics.append({
                'topic_metadata': {
                    'name': name,
                    'type': t['type'],
                    'serialization_format': MESSAGE_ENCODING,
                    'offered_qos_profiles': t['qos'],
                    'type_description_hash': t['hash'],
                },
                'message_count': counts.get(t['channel_id'], 0),
            })
        return {
            'version': METADATA_VERSION,
            'storage_identifier': STORAGE_IDENTIFIER,
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [self._file_name],
            'files': [{
                'path': self._file_name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': total,
            }],
            'custom_data': dict(self._custom_data) if self._custom_data else None,
            'ros_distro': self._ros_distro,
        }

    def _write_rosbag2_record(self) -> None:
        self._mcap.add_metadata(
            ROSBAG2_RECORD, {'serialized_metadata': _dump_yaml(self._metadata_node())})


# --------------------------------------------------------------------------------------------
# Locating and validating bags
# --------------------------------------------------------------------------------------------
class _Bag:
    __slots__ = ('path', 'dir', 'files', 'metadata_yaml')

    def __init__(self, path: Path, bag_dir: Path | None, files: list[Path],
                 metadata_yaml: dict[str, Any] | None):
        self.path, self.dir, self.files, self.metadata_yaml = path, bag_dir, files, metadata_yaml


def _load_metadata_yaml(f: Path) -> dict[str, Any]:
    try:
        doc = yaml.safe_load(f.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise BagError(f'cannot read {f}: {e}') from None
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{f} is not a rosbag2 metadata file '
                       '(no "rosbag2_bagfile_information" mapping)')
    return info


def _resolve_bag(path: PathLike) -> _Bag:
    p = Path(path)
    if not p.exists():
        raise BagError(f'bag path does not exist: {p}')
    if p.is_file():
        return _Bag(p, None, [p], None)
    if not p.is_dir():
        raise BagError(f'bag path is neither a file nor a directory: {p}')
    meta_file = p / METADATA_FILENAME
    meta = None
    if meta_file.is_file():
        meta = _load_metadata_yaml(meta_file)
        storage = meta.get('storage_identifier')
        if storage != STORAGE_IDENTIFIER:
            raise BagError(f'{meta_file}: storage_identifier is {storage!r}; only '
                           f'{STORAGE_IDENTIFIER!r} bags are supported')
        rel = meta.get('relative_file_paths') or []
        if not isinstance(rel, list) or not rel:
            raise BagError(f'{meta_file}: relative_file_paths is empty or not a list')
        files = []
        for r in rel:
            f = p / str(r)
            if not f.is_file():        # older bags list "<bag>/<file>"
                f = p / Path(str(r)).name
            if not f.is_file():
                raise BagError(f'{meta_file} lists {r!r}, which is not in {p}')
            files.append(f)
        return _Bag(p, p, files, meta)
    files = sorted(p.glob('*.mcap'))
    if not files:
        raise BagError(f'{p} is not a bag: it has neither {METADATA_FILENAME} nor an .mcap file')
    return _Bag(p, p, files, None)


_STRICT_CLASS = None


def _strict_stream(data: bytes):
    """mcap ReadDataStream over ``data`` that raises on a short read (the original does not)."""
    global _STRICT_CLASS
    if _STRICT_CLASS is None:
        from mcap.data_stream import ReadDataStream

        class _Strict(ReadDataStream):
            def read(self, length: int) -> bytes:
                if length < 0:
                    raise ValueError('negative length')
                out = super().read(length) if length else b''
                if len(out) != length:
                    raise EOFError('record ends early')
                return out
        _STRICT_CLASS = _Strict
    return _STRICT_CLASS(io.BytesIO(data))


def _read_header(f, path: Path):
    """Check magic and Header record of an open MCAP file; returns the mcap Header."""
    from mcap.records import Header
    magic = f.read(8)
    if magic != _MAGIC:
        raise BagError(f'{path} is not an MCAP file (bad magic {magic[:8]!r})')
    head = f.read(9)
    if len(head) < 9:
        raise BagError(f'{path} is truncated (no complete MCAP header record)')
    opcode, length = _REC_HEAD.unpack(head)
    body = f.read(length) if opcode == _OP_HEADER and length < (1 << 20) else b''
    if opcode != _OP_HEADER or len(body) != length:
        raise BagError(f'{path} is not a valid MCAP file (no header record)')
    try:
        header = Header.read(_strict_stream(body))
    except (EOFError, ValueError, UnicodeDecodeError, struct.error) as e:
        raise BagError(f'{path}: invalid MCAP header record: {e}') from None
    if header.profile != PROFILE:
        raise BagError(f'{path} is an MCAP file with profile {header.profile!r}, not a ROS 2 '
                       f'bag (profile {PROFILE!r})')
    return header


def _mcap_errors():
    from mcap.exceptions import McapError
    return (McapError, struct.error, EOFError, ValueError, KeyError, IndexError,
            UnicodeDecodeError, OSError, MemoryError, zlib.error, AssertionError)


def _validate_mcap(path: Path):
    """Header and summary of a complete ROS 2 MCAP file, or BagError."""
    from mcap.reader import SeekingReader
    try:
        size = path.stat().st_size
        with open(path, 'rb') as f:
            header = _read_header(f, path)
            if size < 8 + _FOOTER_RECORD_SIZE + 8:
                raise BagError(f'{path} is truncated (no footer); recover it with '
                               '`vcav bag recover BAG --out DIR` (recover_bag())')
            f.seek(size - 8 - _FOOTER_RECORD_SIZE)
            tail = f.read(_FOOTER_RECORD_SIZE + 8)
            if tail[-8:] != _MAGIC or tail[0] != _OP_FOOTER:
                raise BagError(f'{path} is truncated (no footer/summary: the recording was '
                               'interrupted); recover it with `vcav bag recover BAG --out DIR` '
                               '(virtual_cavity.storage.bag.recover_bag())')
            f.seek(0)
            summary = SeekingReader(f, record_size_limit=size).get_summary()
    except BagError:
        raise
    except _mcap_errors() as e:
        raise BagError(f'{path}: corrupt MCAP summary: {type(e).__name__}: {e}') from None
    return header, summary


def _scan_statistics(path: Path):
    """(channels, schemas, counts, start, end) by reading every message (no summary)."""
    from mcap.reader import make_reader
    counts: dict[int, int] = {}
    channels: dict[int, Any] = {}
    schemas: dict[int, Any] = {}
    t0, t1 = None, None
    with open(path, 'rb') as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            channels[channel.id] = channel
            if schema is not None:
                schemas[schema.id] = schema
            counts[channel.id] = counts.get(channel.id, 0) + 1
            t0 = msg.log_time if t0 is None else min(t0, msg.log_time)
            t1 = msg.log_time if t1 is None else max(t1, msg.log_time)
    return channels, schemas, counts, t0, t1


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
def bag_info(path: PathLike) -> dict[str, Any]:
    """Summary of a bag directory (or a single .mcap file), from the MCAP summary sections.

    Keys: ``path``, ``storage_identifier``, ``ros_distro``, ``relative_file_paths``,
    ``files`` (path, message_count, start_ns, duration_ns, size), ``bag_size`` (bytes of the
    directory, as rosbag2), ``message_count``, ``start_ns``/``end_ns`` (None if no messages),
    ``duration_ns``, ``topics`` ({name: {type, count, serialization_format,
    offered_qos_profiles, type_description_hash}}), ``metadata`` ({record name: {key: value}}
    for the MCAP metadata records except ``rosbag2``; the last record of a name wins),
    ``custom_data``, ``has_metadata_yaml``.
    """
    from mcap.reader import SeekingReader
    bag = _resolve_bag(path)
    topics: dict[str, dict[str, Any]] = {}
    files_info = []
    records: dict[str, dict[str, str]] = {}
    ros_distro, custom_data = '', {}
    total, g0, g1 = 0, None, None
    for p in bag.files:
        _, summary = _validate_mcap(p)
        try:
            if summary is None or summary.statistics is None:
                channels, schemas, counts, t0, t1 = _scan_statistics(p)
                n = sum(counts.values())
            else:
                st = summary.statistics
                channels, schemas = summary.channels, summary.schemas
                counts, n = dict(st.channel_message_counts), st.message_count
                t0, t1 = (st.message_start_time, st.message_end_time) if n else (None, None)
            with open(p, 'rb') as f:
                metas = list(SeekingReader(f).iter_metadata())
        except _mcap_errors() as e:
            raise BagError(f'{p}: cannot read MCAP: {type(e).__name__}: {e}') from None
        for cid in sorted(channels):
            ch = channels[cid]
            schema = schemas.get(ch.schema_id)
            entry = topics.setdefault(ch.topic, {
                'type': schema.name if schema is not None else '',
                'count': 0,
                'serialization_format': ch.message_encoding,
                'offered_qos_profiles': ch.metadata.get('offered_qos_profiles', ''),
                'type_description_hash': ch.metadata.get('topic_type_hash', ''),
            })
            entry['count'] += counts.get(cid, 0)
        for m in metas:
            if m.name == ROSBAG2_RECORD:
                try:
                    node = yaml.safe_load(m.metadata.get('serialized_metadata', '')) or {}
                except yaml.YAMLError:
                    node = {}
                if isinstance(node, dict):
                    ros_distro = str(node.get('ros_distro') or ros_distro or '')
                    if isinstance(node.get('custom_data'), dict):
                        custom_data = {str(k): str(v) for k, v in node['custom_data'].items()}
            else:
                records[m.name] = dict(m.metadata)
        total += n
        if t0 is not None:
            g0 = t0 if g0 is None else min(g0, t0)
            g1 = t1 if g1 is None else max(g1, t1)
        files_info.append({'path': p.name, 'message_count': n, 'start_ns': t0,
                           'duration_ns': (t1 - t0) if t0 is not None else 0,
                           'size': p.stat().st_size})
    meta = bag.metadata_yaml or {}
    if meta:
        ros_distro = str(meta.get('ros_distro') or ros_distro or '')
        if isinstance(meta.get('custom_data'), dict):
            custom_data = {str(k): str(v) for k, v in meta['custom_data'].items()}
    if bag.dir is not None:
        bag_size = sum(f.stat().st_size for f in bag.dir.rglob('*') if f.is_file())
    else:
        bag_size = bag.files[0].stat().st_size
    return {
        'path': str(bag.path),
        'storage_identifier': STORAGE_IDENTIFIER,
        'ros_distro': ros_distro,
        'relative_file_paths': [p.name for p in bag.files],
        'files': files_info,
        'bag_size': bag_size,
        'message_count': total,
        'start_ns': g0,
        'end_ns': g1,
        'duration_ns': (g1 - g0) if g0 is not None else 0,
        'topics': topics,
        'metadata': records,
        'custom_data': custom_data,
        'has_metadata_yaml': bag.metadata_yaml is not None,
    }


def _fmt_size(n: int) -> str:
    size, units, i = float(n), ['B', 'KiB', 'MiB', 'GiB', 'TiB'], 0
    while size >= 1024 and i < 4:
        size /= 1024
        i += 1
    return f'{size:.0f} {units[i]}' if i == 0 else f'{size:.1f} {units[i]}'


def _fmt_seconds(ns: int) -> str:
    sec, frac = divmod(int(ns), 1_000_000_000)
    return f'{sec}.{frac:09d}'


def _fmt_time_point(ns: int) -> str:
    sec, frac = divmod(int(ns), 1_000_000_000)
    try:
        tm = time.localtime(sec)
        date = f'{time.strftime("%b", tm)} {tm.tm_mday:2d} {tm.tm_year}'
        clock = time.strftime('%H:%M:%S', tm)
    except (OverflowError, OSError, ValueError):
        date, clock = '?', '?'
    return f'{date} {clock}.{frac:09d} ({sec}.{frac:09d})'


def format_bag_info(info: dict[str, Any] | PathLike) -> str:
    """``ros2 bag info``-style text (rosbag2_py format_bag_metadata.cpp), plus the metadata
    records.  Accepts a :func:`bag_info` dict or a bag path."""
    if not isinstance(info, dict):
        info = bag_info(info)
    pad = ' ' * 19
    start = info['start_ns'] if info['start_ns'] is not None else 0
    lines = ['']
    files = info['relative_file_paths'] or ['']
    lines.append('Files:             ' + files[0])
    lines += [pad + f for f in files[1:]]
    lines.append('Bag size:          ' + _fmt_size(info['bag_size']))
    lines.append('Storage id:        ' + info['storage_identifier'])
    lines.append('ROS Distro:        ' + (info['ros_distro'] or 'unknown'))
    lines.append('Duration:          ' + _fmt_seconds(info['duration_ns']) + 's')
    lines.append('Start:             ' + _fmt_time_point(start))
    lines.append('End:               ' + _fmt_time_point(start + info['duration_ns']))
    lines.append('Messages:          ' + str(info['message_count']))
    topic_lines = [f'Topic: {name} | Type: {t["type"]} | Count: {t["count"]} | '
                   f'Serialization Format: {t["serialization_format"]}'
                   for name, t in info['topics'].items()]
    lines.append('Topic information: ' + (topic_lines[0] if topic_lines else ''))
    lines += [pad + t for t in topic_lines[1:]]
    lines.append('Service:           0')
    lines.append('Service information: ')
    if info['metadata']:
        lines.append('Metadata records:  ' + ', '.join(info['metadata']))
        for name, rec in info['metadata'].items():
            lines.append(f'  {name}:')
            for k, v in rec.items():
                v = v if len(v) <= 200 else v[:197] + '...'
                lines.append(f'    {k}: {v}')
    return '\n'.join(lines) + '\n'


def _iter_file_messages(path: Path, topics, decode: bool):
    from mcap.reader import make_reader
    factories = ()
    if decode:
        from mcap_ros2.decoder import DecoderFactory
        factories = (DecoderFactory(),)
    try:
        with open(path, 'rb') as f:
            reader = make_reader(f, decoder_factories=factories)
            if decode:
                for schema, channel, msg, decoded in reader.iter_decoded_messages(
                        topics=topics, log_time_order=True):
                    yield (channel.topic, schema.name if schema else '', msg.log_time, decoded)
            else:
                for schema, channel, msg in reader.iter_messages(topics=topics,
                                                                 log_time_order=True):
                    yield (channel.topic, schema.name if schema else '', msg.log_time, msg.data)
    except BagError:
        raise
    except Exception as e:  # noqa: BLE001 - mcap, struct, zstd and mcap_ros2 parser errors
        raise BagError(f'{path}: cannot read messages: {type(e).__name__}: {e}') from None


def _topic_filter(topics: None | str | Sequence[str]):
    if topics is None:
        return None
    if isinstance(topics, str):
        return [topics]
    return list(topics)


def _iter_bag(bag: _Bag, sel, decode: bool):
    for p in bag.files:
        yield from _iter_file_messages(p, sel, decode)


def read_messages(path: PathLike, topics: None | str | Sequence[str] = None
                  ) -> Iterator[tuple[str, str, int, Any]]:
    """Iterate ``(topic, msg_type, log_time_ns, decoded_msg)`` in log-time order per file.

    Decoding uses mcap_ros2's DecoderFactory (attribute access: ``m.header.stamp.sec``).
    The bag is validated when this is called (BagError before the first message).
    """
    bag = _resolve_bag(path)
    for p in bag.files:
        _validate_mcap(p)
    return _iter_bag(bag, _topic_filter(topics), decode=True)


def read_raw_messages(path: PathLike, topics: None | str | Sequence[str] = None
                      ) -> Iterator[tuple[str, str, int, bytes]]:
    """Iterate ``(topic, msg_type, log_time_ns, cdr_bytes)`` in log-time order per file."""
    bag = _resolve_bag(path)
    for p in bag.files:
        _validate_mcap(p)
    return _iter_bag(bag, _topic_filter(topics), decode=False)


# --------------------------------------------------------------------------------------------
# Recovery of truncated files
# --------------------------------------------------------------------------------------------
def _iter_records_lenient(f, size: int, path: Path, state: dict[str, Any]):
    """Yield (opcode, record) for the valid prefix of an MCAP data section.

    Top-level records are accepted only when entirely inside the file; a chunk only when its
    length fields agree, it decompresses, its CRC (if any) matches and its inner records parse.
    Stops at the first invalid record, at DataEnd, or at the end of the file; ``state`` gets
    ``valid_bytes`` (end of the last accepted record), ``reason`` and ``chunks``.
    """
    from mcap.records import Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import get_chunk_data_stream

    pos = f.tell()
    state['valid_bytes'] = pos
    state['chunks'] = 0
    while True:
        head = f.read(9)
        if len(head) == 0:
            state['reason'] = 'end of file (no DataEnd/summary/footer)'
            return
        if len(head) < 9:
            state['reason'] = f'truncated record header at byte {pos}'
            return
        opcode, length = _REC_HEAD.unpack(head)
        if length > size - pos - 9:
            state['reason'] = (f'truncated record (opcode 0x{opcode:02x}, {length} bytes) '
                               f'at byte {pos}')
            return
        body = f.read(length)
        if len(body) != length:
            state['reason'] = f'short read at byte {pos}'
            return
        try:
            if opcode == _OP_DATA_END:
                state['reason'] = 'complete data section (DataEnd reached)'
                state['valid_bytes'] = pos + 9 + length
                return
            if opcode == _OP_CHUNK:
                chunk = Chunk.read(_strict_stream(body))
                stream, n = get_chunk_data_stream(chunk, validate_crc=True)
                data = stream.read(n) if n else b''
                if len(data) != chunk.uncompressed_size:
                    raise ValueError('chunk size mismatch')
                inner = []
                off = 0
                while off < len(data):
                    if len(data) - off < 9:
                        raise ValueError('truncated record in chunk')
                    op, ln = _REC_HEAD.unpack_from(data, off)
                    rec = data[off + 9: off + 9 + ln]
                    if len(rec) != ln:
                        raise ValueError('truncated record in chunk')
                    if op == _OP_SCHEMA:
                        inner.append((op, Schema.read(_strict_stream(rec))))
                    elif op == _OP_CHANNEL:
                        inner.append((op, Channel.read(_strict_stream(rec))))
                    elif op == _OP_MESSAGE:
                        if ln < 22:
                            raise ValueError('short message record')
                        cid, seq, t_log, t_pub = _MSG_HEAD.unpack_from(rec, 0)
                        inner.append((op, Message(channel_id=cid, sequence=seq, log_time=t_log,
                                                  publish_time=t_pub, data=rec[22:])))
                    off += 9 + ln
                state['chunks'] += 1
                yield from inner
            elif opcode == _OP_SCHEMA:
                yield opcode, Schema.read(_strict_stream(body))
            elif opcode == _OP_CHANNEL:
                yield opcode, Channel.read(_strict_stream(body))
            elif opcode == _OP_MESSAGE:
                if length < 22:
                    raise ValueError('short message record')
                yield opcode, Message.read(_strict_stream(body), length)
            elif opcode == _OP_METADATA:
                yield opcode, Metadata.read(_strict_stream(body))
            elif opcode in (_OP_HEADER, _OP_FOOTER):
                raise ValueError(f'unexpected record opcode 0x{opcode:02x} in data section')
            # other records (message indexes, attachments, ...) are skipped
        except _mcap_errors() as e:
            state['reason'] = (f'invalid record (opcode 0x{opcode:02x}) at byte {pos}: '
                               f'{type(e).__name__}: {e}')
            return
        pos += 9 + length
        state['valid_bytes'] = pos


def recover_bag(src_mcap_or_dir: PathLike, out_dir: PathLike) -> dict[str, Any]:
    """Rewrite the valid part of a (possibly truncated) bag as a new, complete bag.

    Reads ``src`` (an .mcap file, or a bag directory: its .mcap files in order) record by
    record and chunk by chunk as far as they are valid, and writes schemas, channels, messages
    and metadata records (rosbag2's ``custom_data`` included) to ``out_dir`` with
    :class:`BagWriter`, plus a ``recovery`` metadata record.  Returns a report dict:
    ``out_dir, sources, messages, chunks, truncated, valid_bytes, file_bytes, reason``.
    """
    src = Path(src_mcap_or_dir)
    if not src.exists():
        raise BagError(f'bag path does not exist: {src}')
    if src.is_dir():
        meta_file = src / METADATA_FILENAME
        files = []
        if meta_file.is_file():
            try:
                files = [src / Path(str(r)).name for r in
                         (_load_metadata_yaml(meta_file).get('relative_file_paths') or [])]
            except BagError:
                files = []
            files = [f for f in files if f.is_file()]
        if not files:
            files = sorted(src.glob('*.mcap'))
        if not files:
            raise BagError(f'{src} has a {METADATA_FILENAME} but no .mcap file: nothing to '
                           'recover' if meta_file.is_file() else
                           f'{src} is not a bag: it has neither {METADATA_FILENAME} '
                           'nor an .mcap file')
    else:
        files = [src]

    # Read everything valid first (so that a foreign source leaves no output behind).
    parsed = []
    for p in files:
        size = p.stat().st_size
        state: dict[str, Any] = {}
        with open(p, 'rb') as f:
            _read_header(f, p)
            recs = list(_iter_records_lenient(f, size, p, state))
        parsed.append((p, size, state, recs))

    custom: dict[str, str] = {}
    for _p, _s, _st, recs in parsed:
        for op, r in recs:
            if op == _OP_METADATA and r.name == ROSBAG2_RECORD:
                try:
                    node = yaml.safe_load(r.metadata.get('serialized_metadata', '')) or {}
                    if isinstance(node.get('custom_data'), dict):
                        custom = {str(k): str(v) for k, v in node['custom_data'].items()}
                except (yaml.YAMLError, AttributeError):
                    pass

    writer = BagWriter(out_dir, metadata=custom)
    n_msgs, skipped = 0, 0
    try:
        for p, size, state, recs in parsed:
            schemas: dict[int, Any] = {}
            channels: dict[int, str] = {}   # source channel id -> topic in the output
            for op, r in recs:
                if op == _OP_MESSAGE:
                    topic = channels.get(r.channel_id)
                    if topic is None:
                        skipped += 1
                        continue
                    writer.write(topic, r.data, r.log_time, r.publish_time)
                    n_msgs += 1
                elif op == _OP_SCHEMA:
                    schemas[r.id] = r
                elif op == _OP_CHANNEL:
                    schema = schemas.get(r.schema_id)
                    try:
                        if schema is not None:
                            writer.add_topic(
                                r.topic, schema.name,
                                r.metadata.get('offered_qos_profiles', DEFAULT_QOS_PROFILES),
                                definition=schema.data, definition_encoding=schema.encoding,
                                type_description_hash=r.metadata.get('topic_type_hash', ''))
                        else:
                            continue        # no schema: cannot register the topic
                    except BagError:
                        continue
                    channels[r.id] = r.topic
                elif op == _OP_METADATA and r.name != ROSBAG2_RECORD:
                    writer.write_metadata(r.name, r.metadata)
        report = {
            'out_dir': str(writer.path),
            'sources': [str(p) for p, *_ in parsed],
            'messages': n_msgs,
            'skipped_messages': skipped,
            'chunks': sum(st['chunks'] for _, _, st, _ in parsed),
            'truncated': any(not st['reason'].startswith('complete') for _, _, st, _ in parsed),
            'valid_bytes': sum(st['valid_bytes'] for _, _, st, _ in parsed),
            'file_bytes': sum(s for _, s, _, _ in parsed),
            'reason': '; '.join(f'{p.name}: {st["reason"]}' for p, _, st, _ in parsed),
        }
        writer.write_metadata('recovery', {
            k: (', '.join(v) if isinstance(v, list) else str(v)) for k, v in report.items()})
    finally:
        writer.close()
    return report

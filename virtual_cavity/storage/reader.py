"""Reading bags: locating and validating a bag directory or file, bag_info / format_bag_info,
read_messages / read_raw_messages.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import io
import struct
import time
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Header, Metadata
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from virtual_cavity.storage.layout import (
    _FOOTER_RECORD_SIZE,
    _MAGIC,
    _OP_FOOTER,
    _OP_HEADER,
    _REC_HEAD,
    METADATA_FILENAME,
    PROFILE,
    ROSBAG2_RECORD,
    STORAGE_IDENTIFIER,
    _U64,
    BagError, PathLike, load_yaml)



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
        doc = load_yaml(f.read_text(encoding='utf-8'))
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
    return (McapError, struct.error, EOFError, ValueError, KeyError, IndexError,
            UnicodeDecodeError, OSError, MemoryError, zlib.error, AssertionError)


def _validate_mcap(path: Path):
    """Header and summary of a complete ROS 2 MCAP file, or BagError."""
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
            summary = _summary(f, size, _U64.unpack_from(tail, 9)[0])
    except BagError:
        raise
    except _mcap_errors() as e:
        raise BagError(f'{path}: corrupt MCAP summary: {type(e).__name__}: {e}') from None
    return header, summary


#: parsed MCAP summaries by the exact bytes they were parsed from (the summary section to the
#: end of the file): a command that reads one bag in several steps (bag_info, then the
#: messages) parses its summary once, and a file whose summary changed is parsed again
_SUMMARIES: dict[bytes, Any] = {}
#: summaries kept (the oldest goes first)
SUMMARY_CACHE_ENTRIES = 8


def _summary(f, size: int, summary_start: int):
    """The summary of the open MCAP file ``f`` of ``size`` bytes (mcap's SeekingReader, or the
    same object parsed before from the same bytes)."""
    key = None
    if 0 < summary_start < size:
        f.seek(summary_start)
        key = f.read(size - summary_start)
        hit = _SUMMARIES.get(key)
        if hit is not None:
            return hit
    f.seek(0)
    summary = SeekingReader(f, record_size_limit=size).get_summary()
    if key is not None and summary is not None:
        while len(_SUMMARIES) >= SUMMARY_CACHE_ENTRIES:
            del _SUMMARIES[next(iter(_SUMMARIES))]
        _SUMMARIES[key] = summary
    return summary


def _metadata_records(f, summary) -> list:
    """The Metadata records of the open MCAP file ``f`` (as mcap's
    ``SeekingReader.iter_metadata``, with the summary already read)."""
    if summary is None:
        f.seek(0)
        return list(SeekingReader(f).iter_metadata())
    out = []
    for index in summary.metadata_indexes:
        f.seek(index.offset)
        record = next(StreamReader(f, skip_magic=True).records)
        if not isinstance(record, Metadata):
            raise McapError(f'expected a metadata record, got {type(record)}')
        out.append(record)
    return out


def _scan_statistics(path: Path):
    """(channels, schemas, counts, start, end) by reading every message (no summary)."""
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
                metas = _metadata_records(f, summary)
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
                    node = load_yaml(m.metadata.get('serialized_metadata', '')) or {}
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
    factories = ()
    if decode:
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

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
  schema text (see :mod:`virtual_cavity.msgdefs`).
* ``rosbag2_py/src/rosbag2_py/format_bag_metadata.cpp``: the layout of :func:`format_bag_info`.

The MCAP file is written chunked (``chunk_size`` bytes, default 256 KiB) through an unbuffered
file: each chunk reaches the kernel as soon as it is complete, so killing the process loses only
the chunk being filled.  :func:`recover_bag` rewrites such a truncated file as a valid bag.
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
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import yaml

from . import msgdefs
from .msgdefs import (CLOCK, VECTOR3_STAMPED, decode_clock, decode_vector3_stamped,  # noqa: F401
                      encode_clock, encode_vector3_stamped, split_ns)

__all__ = [
    'BagError', 'BagWriter', 'bag_info', 'format_bag_info', 'read_messages',
    'read_raw_messages', 'recover_bag', 'qos_profile_yaml', 'DEFAULT_QOS_PROFILES',
    'DEFAULT_CHUNK_SIZE', 'encode_vector3_stamped', 'encode_clock', 'decode_vector3_stamped',
    'decode_clock', 'split_ns', 'VECTOR3_STAMPED', 'CLOCK',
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
_REC_HEAD = struct.Struct('<BQ')
_MSG_HEAD = struct.Struct('<HIQQ')


class BagError(ValueError):
    """A bag cannot be written or read: the message names the path and the reason."""


# --------------------------------------------------------------------------------------------
# QoS profiles
# --------------------------------------------------------------------------------------------
_INFINITE = (9223372036, 854775807)   # RMW_DURATION_INFINITE as rosbag2 writes it


def qos_profile_yaml(*, history: str = 'keep_last', depth: int = 10,
                     reliability: str = 'reliable', durability: str = 'volatile',
                     deadline: Tuple[int, int] = _INFINITE,
                     lifespan: Tuple[int, int] = _INFINITE,
                     liveliness: str = 'automatic',
                     liveliness_lease_duration: Tuple[int, int] = _INFINITE,
                     avoid_ros_namespace_conventions: bool = False) -> str:
    """One offered QoS profile as the YAML string rosbag2 (Jazzy, v9) stores per channel.

    Policy names are those of ``rmw_qos_*_policy_to_str`` (``keep_last``, ``keep_all``,
    ``reliable``, ``best_effort``, ``volatile``, ``transient_local``, ``automatic``, ...);
    durations are ``(sec, nsec)``.  Concatenate several results for several publishers.
    """
    def dur(name: str, v: Tuple[int, int]) -> str:
        return f'  {name}:\n    sec: {int(v[0])}\n    nsec: {int(v[1])}\n'
    return (f'- history: {history}\n  depth: {int(depth)}\n  reliability: {reliability}\n'
            f'  durability: {durability}\n' + dur('deadline', deadline)
            + dur('lifespan', lifespan) + f'  liveliness: {liveliness}\n'
            + dur('liveliness_lease_duration', liveliness_lease_duration)
            + f'  avoid_ros_namespace_conventions: '
              f'{"true" if avoid_ros_namespace_conventions else "false"}')


#: Reliable, keep-last(10), volatile, infinite deadline/lifespan/lease: our publishers' offer.
DEFAULT_QOS_PROFILES = qos_profile_yaml()


def _parse_qos(text: str, where: str) -> List[Any]:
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


def _compression(value: Optional[str]):
    from mcap.writer import CompressionType
    table = {None: CompressionType.NONE, '': CompressionType.NONE, 'none': CompressionType.NONE,
             'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4}
    key = value.lower() if isinstance(value, str) else value
    if key not in table:
        raise BagError(f'unknown chunk compression {value!r} (use None, "zstd" or "lz4")')
    return table[key]


class BagWriter:
    """Write a rosbag2 (Jazzy) ``mcap`` bag directory.

    ``BagWriter(dir_path, *, metadata=None)`` creates ``dir_path`` (which must not exist or be
    empty) with ``<dirname>_0.mcap``; :meth:`close` finalises the MCAP (summary, statistics,
    chunk and metadata indexes) and writes ``metadata.yaml``.  ``metadata`` is rosbag2's
    ``custom_data`` (str -> str; values are converted with ``str``).  Use as a context manager.

    ``write`` is thread-safe (one lock) and takes already-serialised CDR bytes.
    """

    def __init__(self, dir_path: PathLike, *, metadata: Optional[Mapping[str, Any]] = None,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: Optional[str] = None):
        from mcap.writer import LIBRARY_IDENTIFIER, Writer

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
            self._dir.mkdir(parents=True, exist_ok=True)
            self._file_name = f'{self._dir.name}_0.mcap'
            self._sink = _UnbufferedFile(self._dir / self._file_name)
        except OSError as e:
            raise BagError(f'cannot create bag {self._dir}: {e}') from None
        try:
            self._writer = Writer(self._sink, chunk_size=int(chunk_size), compression=comp,
                                  enable_crcs=True)
            self._writer.start(profile=PROFILE,
                               library=f'virtual_cavity.bag; {LIBRARY_IDENTIFIER}')
        except Exception as e:
            self._sink.close(sync=False)
            raise BagError(f'cannot start the MCAP writer for {self._dir}: {e}') from None
        self._add_message = self._writer.add_message
        self._lock = threading.Lock()
        self._ros_distro = os.environ.get('ROS_DISTRO') or 'jazzy'
        self._topics: Dict[str, Dict[str, Any]] = {}   # name -> info (insertion ordered)
        self._channel_ids: Dict[str, int] = {}
        self._schema_ids: Dict[str, int] = {}
        self._counts: List[int] = [0]                  # indexed by channel id
        self._t_min = _U64_MAX
        self._t_max = -1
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
        return sum(self._counts)

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f'BagWriter({str(self._dir)!r}, topics={list(self._topics)}, closed={self._closed})'

    # -- API ----------------------------------------------------------------------------------
    def add_topic(self, name: str, msg_type: str,
                  offered_qos_profiles: str = DEFAULT_QOS_PROFILES, *,
                  definition: Union[str, bytes, None] = None,
                  definition_encoding: str = SCHEMA_ENCODING,
                  type_description_hash: Optional[str] = None) -> int:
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
                schema_id = self._writer.register_schema(full_type, definition_encoding, data)
                self._schema_ids[full_type] = schema_id
            channel_id = self._writer.register_channel(
                name, MESSAGE_ENCODING, schema_id,
                {'offered_qos_profiles': offered_qos_profiles or '',
                 'topic_type_hash': type_description_hash or ''})
            self._topics[name] = {'type': full_type, 'qos': qos_list,
                                  'hash': type_description_hash or '', 'channel_id': channel_id}
            self._channel_ids[name] = channel_id
            while len(self._counts) <= channel_id:
                self._counts.append(0)
        return channel_id

    def write(self, topic: str, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Append one serialised message (``log_time_ns``: receive / sim time, ns)."""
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
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            self._add_message(cid, log_time_ns, cdr_bytes, publish_time_ns)
            self._counts[cid] += 1
            if log_time_ns < self._t_min:
                self._t_min = log_time_ns
            if log_time_ns > self._t_max:
                self._t_max = log_time_ns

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
            self._writer.add_metadata(name, payload)

    def flush(self) -> None:
        """End the current chunk now so that it is on disk (e.g. from a timer at low rates)."""
        self._check_open()
        finalize = getattr(self._writer, '_Writer__finalize_chunk', None)
        if finalize is not None:      # private in mcap.writer.Writer (1.1 .. 1.6)
            with self._lock:
                finalize()

    def close(self) -> None:
        """Finalise the MCAP file and write ``metadata.yaml``.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                node = self._metadata_node()
                self._writer.add_metadata(
                    ROSBAG2_RECORD, {'serialized_metadata': _dump_yaml(node)})
                self._writer.finish()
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

    @staticmethod
    def _check_str_dict(data: Mapping[str, Any], what: str) -> Dict[str, str]:
        if not isinstance(data, Mapping):
            raise BagError(f'{what} must be a mapping of str to str, got {type(data).__name__}')
        out = {}
        for k, v in data.items():
            if not isinstance(k, str):
                raise BagError(f'{what}: keys must be str, got {k!r}')
            out[k] = v if isinstance(v, str) else str(v)
        return out

    def _metadata_node(self) -> Dict[str, Any]:
        """rosbag2_storage::BagMetadata as YAML::convert<BagMetadata>::encode lays it out."""
        total = sum(self._counts)
        start = self._t_min if total else _INT64_MAX
        duration = (self._t_max - self._t_min) if total else 0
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
                'message_count': self._counts[t['channel_id']],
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
        self._writer.add_metadata(
            ROSBAG2_RECORD, {'serialized_metadata': _dump_yaml(self._metadata_node())})


# --------------------------------------------------------------------------------------------
# Locating and validating bags
# --------------------------------------------------------------------------------------------
class _Bag:
    __slots__ = ('path', 'dir', 'files', 'metadata_yaml')

    def __init__(self, path: Path, bag_dir: Optional[Path], files: List[Path],
                 metadata_yaml: Optional[Dict[str, Any]]):
        self.path, self.dir, self.files, self.metadata_yaml = path, bag_dir, files, metadata_yaml


def _load_metadata_yaml(f: Path) -> Dict[str, Any]:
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
                               'virtual_cavity.bag.recover_bag()')
            f.seek(size - 8 - _FOOTER_RECORD_SIZE)
            tail = f.read(_FOOTER_RECORD_SIZE + 8)
            if tail[-8:] != _MAGIC or tail[0] != _OP_FOOTER:
                raise BagError(f'{path} is truncated (no footer/summary: the recording was '
                               'interrupted); recover it with virtual_cavity.bag.recover_bag()')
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
    counts: Dict[int, int] = {}
    channels: Dict[int, Any] = {}
    schemas: Dict[int, Any] = {}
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
def bag_info(path: PathLike) -> Dict[str, Any]:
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
    topics: Dict[str, Dict[str, Any]] = {}
    files_info = []
    records: Dict[str, Dict[str, str]] = {}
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


def format_bag_info(info: Union[Dict[str, Any], PathLike]) -> str:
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


def _topic_filter(topics: Union[None, str, Sequence[str]]):
    if topics is None:
        return None
    if isinstance(topics, str):
        return [topics]
    return list(topics)


def _iter_bag(bag: _Bag, sel, decode: bool):
    for p in bag.files:
        yield from _iter_file_messages(p, sel, decode)


def read_messages(path: PathLike, topics: Union[None, str, Sequence[str]] = None
                  ) -> Iterator[Tuple[str, str, int, Any]]:
    """Iterate ``(topic, msg_type, log_time_ns, decoded_msg)`` in log-time order per file.

    Decoding uses mcap_ros2's DecoderFactory (attribute access: ``m.header.stamp.sec``).
    The bag is validated when this is called (BagError before the first message).
    """
    bag = _resolve_bag(path)
    for p in bag.files:
        _validate_mcap(p)
    return _iter_bag(bag, _topic_filter(topics), decode=True)


def read_raw_messages(path: PathLike, topics: Union[None, str, Sequence[str]] = None
                      ) -> Iterator[Tuple[str, str, int, bytes]]:
    """Iterate ``(topic, msg_type, log_time_ns, cdr_bytes)`` in log-time order per file."""
    bag = _resolve_bag(path)
    for p in bag.files:
        _validate_mcap(p)
    return _iter_bag(bag, _topic_filter(topics), decode=False)


# --------------------------------------------------------------------------------------------
# Recovery of truncated files
# --------------------------------------------------------------------------------------------
def _iter_records_lenient(f, size: int, path: Path, state: Dict[str, Any]):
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


def recover_bag(src_mcap_or_dir: PathLike, out_dir: PathLike) -> Dict[str, Any]:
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
            raise BagError(f'{src} is not a bag: it has neither {METADATA_FILENAME} '
                           'nor an .mcap file')
    else:
        files = [src]

    # Read everything valid first (so that a foreign source leaves no output behind).
    parsed = []
    for p in files:
        size = p.stat().st_size
        state: Dict[str, Any] = {}
        with open(p, 'rb') as f:
            _read_header(f, p)
            recs = list(_iter_records_lenient(f, size, p, state))
        parsed.append((p, size, state, recs))

    custom: Dict[str, str] = {}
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
            schemas: Dict[int, Any] = {}
            channels: Dict[int, str] = {}   # source channel id -> topic in the output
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

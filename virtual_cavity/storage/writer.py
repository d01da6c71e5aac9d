"""BagWriter: a rosbag2 bag directory (metadata.yaml + one MCAP file) written message by message,
in batches or as numpy tables.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import operator
import os
import struct
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER

from virtual_cavity.storage import msgdefs
from virtual_cavity.storage.layout import (
    _INT64_MAX,
    _MSG_REC_PACK,
    _OP_MESSAGE,
    _U64_MAX,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_QOS_PROFILES,
    MESSAGE_ENCODING,
    METADATA_FILENAME,
    METADATA_VERSION,
    PROFILE,
    ROSBAG2_RECORD,
    SCHEMA_ENCODING,
    STORAGE_IDENTIFIER,
    BagError,
    _dump_yaml,
    _parse_qos, PathLike)
from virtual_cavity.storage.directio import open_direct
from virtual_cavity.storage.mcap_writer import _compression, _compressor, _McapChunkWriter, _UnbufferedFile



def _time_array(values, what: str):
    """``values`` as a 1-D uint64 numpy array of nanoseconds, or BagError."""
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

    ``direct_io``: write the file around the page cache (O_DIRECT from aligned buffers, in a
    thread: :mod:`virtual_cavity.storage.directio`), where the file system allows it; a killed
    process then loses up to 8 MiB of its last chunks (:meth:`flush` writes them out).
    """

    def __init__(self, dir_path: PathLike, *, metadata: Mapping[str, Any] | None = None,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: str | None = None,
                 direct_io: bool = False):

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
            path = self._dir / self._file_name
            self._sink = (open_direct(path) if direct_io else None) or _UnbufferedFile(path)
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
        arange = np.arange(n, dtype=np.int64)
        row_of = np.empty((len(cols), n), dtype=np.int64)
        for j, (_, p, mask, full) in enumerate(cols):
            if mask is None:
                row_of[j] = arange
            elif full:
                row_of[j] = np.where(mask, arange, -1)
            else:      # one payload row per kept row
                row_of[j] = np.where(mask, np.cumsum(mask) - 1, -1)
        width = np.array([c[1].shape[1] for c in cols], dtype=np.int64)
        base = np.zeros(len(cols), dtype=np.int64)
        base[1:] = np.cumsum([c[1].size for c in cols])[:-1]
        flat = np.concatenate([np.ascontiguousarray(c[1]).reshape(-1) for c in cols])
        cids = np.array([c[0] for c in cols], dtype=np.int64)
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            self._mcap.add_table(flat, base, width, cids, row_of, t, pt)
        return int(np.count_nonzero(row_of >= 0))

    def write_stamped_table(self, columns: Sequence[Any], values, log_times_ns,
                            publish_times_ns=None) -> int:
        """Append a table of fixed-size stamped messages encoded from their values (compiled).

        ``columns``: one ``(topic, layout, sources, present)`` per column, ``layout`` a
        :class:`virtual_cavity.wire.cdr.StampedLayout`, ``sources`` one row number of
        ``values`` (or -1: the template's 0.0) per float64 field of the layout, ``present``
        ``None`` (every row) or a boolean array of length n.  ``values``: float64 array
        ``(k, n)``.  Row ``i`` holds, for each column, the message stamped ``log_times_ns[i]``
        (header.stamp = log time) with field f = ``values[sources[f], i]``; messages are
        written as :meth:`write_table` writes them (rows in order, columns in order) and are
        byte for byte the messages ``encode_vector3_stamped`` / ``encode_clock`` give.
        Validated before anything is written; returns the number of messages written.
        """
        self._check_open()
        t = _time_array(log_times_ns, f'{self._dir}: write_stamped_table log_times_ns')
        n = len(t)
        pt = t if publish_times_ns is None else _time_array(
            publish_times_ns, f'{self._dir}: write_stamped_table publish_times_ns')
        if len(pt) != n:
            raise BagError(f'{self._dir}: write_stamped_table: {n} log times, {len(pt)} '
                           f'publish times')
        if n and int(t.max()) >= (2 ** 31) * 1_000_000_000:
            raise BagError(f'{self._dir}: write_stamped_table: log times must be below 2**31 s '
                           f'(header.stamp.sec is int32)')
        vals = np.ascontiguousarray(values, dtype=np.float64)
        if vals.ndim != 2 or vals.shape[1] != n:
            raise BagError(f'{self._dir}: write_stamped_table: values must have shape (k, {n}), '
                           f'got {vals.shape}')
        m = len(columns)
        cids = np.empty(m, dtype=np.int64)
        width = np.empty(m, dtype=np.int64)
        stamp = np.empty((m, 2), dtype=np.int64)
        field_off = np.full((m, 3), -1, dtype=np.int64)
        field_src = np.full((m, 3), -1, dtype=np.int64)
        present = np.ones((m, n), dtype=np.uint8)
        templates = []
        for j, (topic, layout, sources, mask) in enumerate(columns):
            where = f'{self._dir}: write_stamped_table column {j} ({topic!r})'
            cids[j] = self._channel_of(topic)
            tpl = bytes(layout.template)
            w = len(tpl)
            if not (0 <= layout.sec_offset <= w - 4 and 0 <= layout.nanosec_offset <= w - 4) \
                    or len(layout.field_offsets) > 3 \
                    or any(not 0 <= o <= w - 8 for o in layout.field_offsets):
                raise BagError(f'{where}: the layout\'s offsets lie outside its {w}-byte template')
            sources = list(sources)
            if len(sources) != len(layout.field_offsets) or any(
                    not -1 <= int(k) < vals.shape[0] for k in sources):
                raise BagError(f'{where}: {len(layout.field_offsets)} field sources in '
                               f'[-1, {vals.shape[0]}) expected, got {sources}')
            templates.append(tpl)
            width[j] = w
            stamp[j] = (layout.sec_offset, layout.nanosec_offset)
            field_off[j, :len(sources)] = layout.field_offsets
            field_src[j, :len(sources)] = sources
            if mask is not None:
                mask = np.asarray(mask, dtype=bool)
                if mask.shape != (n,):
                    raise BagError(f'{where}: present must have shape ({n},), got {mask.shape}')
                present[j] = mask
        if n == 0 or m == 0:
            return 0
        base = np.zeros(m, dtype=np.int64)
        base[1:] = np.cumsum(width)[:-1]
        tpl = np.frombuffer(b''.join(templates), dtype=np.uint8)
        with self._lock:
            if self._closed:
                raise BagError(f'{self._dir}: bag writer is closed')
            self._mcap.add_template_table(tpl, base, width, cids, stamp, field_off, field_src,
                                          vals, present, t, pt)
        return int(np.count_nonzero(present))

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
            self._sink.flush()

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

"""Recovery of a truncated MCAP file (a writer that was killed) into a valid bag.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream

from virtual_cavity.storage.layout import (
    _MSG_HEAD,
    _OP_CHANNEL,
    _OP_CHUNK,
    _OP_DATA_END,
    _OP_FOOTER,
    _OP_HEADER,
    _OP_MESSAGE,
    _OP_METADATA,
    _OP_SCHEMA,
    _REC_HEAD,
    DEFAULT_QOS_PROFILES,
    METADATA_FILENAME,
    ROSBAG2_RECORD,
    BagError, PathLike)
from virtual_cavity.storage.reader import _load_metadata_yaml, _mcap_errors, _read_header, _strict_stream
from virtual_cavity.storage.writer import BagWriter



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

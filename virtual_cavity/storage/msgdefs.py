"""ROS 2 message definitions for bags, and a CDR codec for the engine's two message types.

No rclpy here (the in-process engine writes bags without ROS).

* :func:`full_definition` builds the schema text that rosbag2 stores in an MCAP ``ros2msg``
  schema: the ``.msg`` text of the type, then every dependency appended as
  ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n" + text``, depth first, each dependency once, the
  dependencies of one definition in sorted order.  This mirrors
  ``rosbag2_cpp/src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp``
  (jazzy): same field-type regular expression, same primitive list, same ``std::set`` order.
  The ``.msg`` files come from the installed ``share/<pkg>/msg/`` directories.
* :func:`type_description_hash` reads the REP-2011 hash (``RIHS01_...``) that
  rosidl_generator_type_description installs next to the ``.msg`` file
  (``share/<pkg>/msg/<Type>.json``); ``""`` when that file is absent, as rosbag2 does.
* :func:`encode_vector3_stamped` / :func:`encode_clock` serialise
  ``geometry_msgs/msg/Vector3Stamped`` and ``rosgraph_msgs/msg/Clock`` to the bytes
  ``rclpy.serialization.serialize_message`` produces (little-endian plain CDR, XCDR1
  alignment: 8-byte alignment of float64 counted from the end of the 4-byte encapsulation
  header; ``test/test_bag.py`` checks byte identity against rclpy).
  :func:`encode_vector3_stamped_array` / :func:`encode_clock_array` produce the same bytes for
  n messages at once, as the rows of a ``uint8`` numpy array (the input of
  :meth:`virtual_cavity.storage.bag.BagWriter.write_table`).
"""
from __future__ import annotations

import functools
import importlib.util
import json
import os
import re
import struct
import sys
from pathlib import Path

__all__ = [
    'MessageDefinitionError', 'normalize_type', 'find_msg_file', 'full_definition',
    'type_description_hash', 'split_ns', 'encode_vector3_stamped', 'encode_clock',
    'decode_vector3_stamped', 'decode_clock', 'encode_vector3_stamped_array',
    'encode_clock_array', 'VECTOR3_STAMPED', 'CLOCK',
]

VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'
CLOCK = 'rosgraph_msgs/msg/Clock'

#: Line that separates the appended definitions (80 '=').
DELIMITER_LINE = '=' * 80

# Same expressions as local_message_definition_source.cpp (jazzy).
_PACKAGE_TYPENAME_RE = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$')
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8',
    'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})
_MAX_DEPTH = 50  # ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH


class MessageDefinitionError(ValueError):
    """A message type name is malformed or its ``.msg`` file is not installed."""


def normalize_type(msg_type: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (the name rosbag2 records)."""
    m = _PACKAGE_TYPENAME_RE.match(msg_type or '')
    if m is None or '/srv/' in msg_type:
        raise MessageDefinitionError(
            f'message type {msg_type!r} is not of the form "pkg/msg/Type"')
    return f'{m.group(1)}/msg/{m.group(2)}'


def _candidate_share_dirs(package: str) -> list[Path]:
    """Directories that may hold ``msg/<Type>.msg`` of ``package``, in search order."""
    out: list[Path] = []
    # 1. The ament index (needs AMENT_PREFIX_PATH; raises OSError when it is unset).
    try:
        from ament_index_python.packages import get_package_share_directory
        out.append(Path(get_package_share_directory(package)))
    except Exception:  # noqa: BLE001 - not installed, not indexed, env unset: try the others
        pass
    # 2. <prefix>/share/<package> for this interpreter's prefixes and AMENT_PREFIX_PATH.
    prefixes = [sys.prefix, sys.base_prefix]
    prefixes += [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for prefix in dict.fromkeys(prefixes):
        out.append(Path(prefix) / 'share' / package)
    # 3. Next to the installed python package, and <prefix>/share above it
    #    (<prefix>/lib/pythonX.Y/site-packages/<package>).
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is not None:
        for loc in (spec.submodule_search_locations or []):
            d = Path(loc)
            out.append(d)
            for parent in list(d.parents)[:5]:
                out.append(parent / 'share' / package)
    return list(dict.fromkeys(out))


@functools.cache
def find_msg_file(msg_type: str) -> Path:
    """Path of the installed ``.msg`` file of ``msg_type`` (``pkg/Type`` or ``pkg/msg/Type``)."""
    m = _PACKAGE_TYPENAME_RE.match(msg_type or '')
    if m is None:
        raise MessageDefinitionError(
            f'message type {msg_type!r} is not of the form "pkg/msg/Type"')
    package, name = m.group(1), m.group(2)
    searched = []
    for share in _candidate_share_dirs(package):
        f = share / 'msg' / f'{name}.msg'
        searched.append(str(f.parent))
        if f.is_file():
            return f
    raise MessageDefinitionError(
        f'no definition found for message type {msg_type!r}: {name}.msg is not in any of '
        f'{searched} (is the ROS 2 interface package {package!r} installed?)')


@functools.cache
def _load_spec(type_name: str) -> tuple[str, tuple[str, ...]]:
    """(text, sorted dependency names) of one definition, as rosbag2's MessageSpec."""
    f = find_msg_file(type_name)
    try:
        text = f.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as e:
        raise MessageDefinitionError(f'cannot read {f} for {type_name!r}: {e}') from e
    package = _PACKAGE_TYPENAME_RE.match(type_name).group(1)
    deps: set[str] = set()
    for m in _MSG_FIELD_TYPE_RE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVE_TYPES:
            continue
        deps.add(t if '/' in t else f'{package}/{t}')
    return text, tuple(sorted(deps))


@functools.cache
def full_definition(msg_type: str) -> str:
    """rosbag2-style full ``ros2msg`` definition text of ``msg_type`` with its dependencies."""
    seen: set[str] = set()

    def append_recursive(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise MessageDefinitionError(
                f'reached max recursion depth resolving definition of {msg_type!r}')
        text, deps = _load_spec(type_name)
        result = text
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                result += '\n' + DELIMITER_LINE + '\nMSG: ' + dep + '\n'
                result += append_recursive(dep, depth - 1)
        return result

    return append_recursive(msg_type, _MAX_DEPTH)


@functools.cache
def type_description_hash(msg_type: str) -> str:
    """REP-2011 type hash ``RIHS01_<sha256>`` from the installed ``.json``; ``""`` if unknown."""
    try:
        full = normalize_type(msg_type)
        f = find_msg_file(msg_type).with_suffix('.json')
        doc = json.loads(f.read_text(encoding='utf-8'))
        for entry in doc.get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (MessageDefinitionError, OSError, ValueError, AttributeError, TypeError):
        pass
    return ''


# --------------------------------------------------------------------------------------------
# CDR (little-endian, XCDR1 as rmw_fastrtps / rclpy.serialization use for these types)
# --------------------------------------------------------------------------------------------
_ENCAPSULATION = b'\x00\x01\x00\x00'   # CDR_LE, options 0
_CLOCK_STRUCT = struct.Struct('<4siI')
_HEAD_STRUCT = struct.Struct('<4xiII')  # sec, nanosec, frame_id length incl. NUL
_XYZ_STRUCT = struct.Struct('<3d')
_V3S_CACHE: dict[str, tuple[struct.Struct, bytes, int]] = {}
_NS = 1_000_000_000


def split_ns(t_ns: int) -> tuple[int, int]:
    """Nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (as rclpy.time.Time.to_msg)."""
    sec, nanosec = divmod(int(t_ns), _NS)
    return sec, nanosec


def _v3s_struct(frame_id: str) -> tuple[struct.Struct, bytes, int]:
    entry = _V3S_CACHE.get(frame_id)
    if entry is None:
        raw = frame_id.encode('utf-8')
        n = len(raw) + 1                      # length field counts the terminating NUL
        pad = (-(12 + n)) % 8                 # align x to 8, counted after the encapsulation
        entry = (struct.Struct(f'<4siII{n}s{pad}x3d'), raw, n)
        if len(_V3S_CACHE) < 1024:
            _V3S_CACHE[frame_id] = entry
    return entry


def encode_vector3_stamped(sec: int, nanosec: int, frame_id: str,
                           x: float, y: float, z: float) -> bytes:
    """CDR bytes of geometry_msgs/msg/Vector3Stamped (header.stamp, header.frame_id, vector)."""
    st, raw, n = _v3s_struct(frame_id)
    return st.pack(_ENCAPSULATION, sec, nanosec, n, raw, x, y, z)


def encode_clock(sec: int, nanosec: int) -> bytes:
    """CDR bytes of rosgraph_msgs/msg/Clock."""
    return _CLOCK_STRUCT.pack(_ENCAPSULATION, sec, nanosec)


def decode_vector3_stamped(data: bytes) -> tuple[int, int, str, float, float, float]:
    """Inverse of :func:`encode_vector3_stamped`: (sec, nanosec, frame_id, x, y, z)."""
    try:
        if data[:2] != b'\x00\x01':
            raise ValueError('not little-endian plain CDR')
        sec, nanosec, n = _HEAD_STRUCT.unpack_from(data, 0)
        end = 16 + n
        frame_id = bytes(data[16:end - 1]).decode('utf-8')
        off = 4 + ((end - 4) + 7) // 8 * 8
        x, y, z = _XYZ_STRUCT.unpack_from(data, off)
    except (struct.error, ValueError) as e:
        raise ValueError(f'not a CDR geometry_msgs/msg/Vector3Stamped: {e}') from e
    return sec, nanosec, frame_id, x, y, z


def decode_clock(data: bytes) -> tuple[int, int]:
    """Inverse of :func:`encode_clock`: (sec, nanosec)."""
    try:
        if data[:2] != b'\x00\x01':
            raise ValueError('not little-endian plain CDR')
        _, sec, nanosec = _CLOCK_STRUCT.unpack_from(data, 0)
    except (struct.error, ValueError) as e:
        raise ValueError(f'not a CDR rosgraph_msgs/msg/Clock: {e}') from e
    return sec, nanosec


# Many messages at once (numpy): the same bytes as the scalar encoders, one message per row.
def _int_column(values, n: int, lo: int, hi: int, what: str):
    import numpy as np
    a = np.asarray(values)
    if a.dtype.kind not in 'iub':
        raise TypeError(f'{what} must be integers, got dtype {a.dtype}')
    if a.size and (int(a.min()) < lo or int(a.max()) > hi):
        raise ValueError(f'{what} out of range [{lo}, {hi}]')
    return np.broadcast_to(a, (n,))


def _float_column(values, n: int, what: str):
    import numpy as np
    a = np.asarray(values)
    if a.dtype.kind not in 'fiub':
        raise TypeError(f'{what} must be real numbers, got dtype {a.dtype}')
    return np.broadcast_to(a, (n,))


def _rows(template: bytes, n: int, fields):
    """(n, len(template)) uint8 array: ``template`` in every row, then the given fields."""
    import numpy as np
    size = len(template)
    out = np.empty((n, size), dtype=np.uint8)
    out[:] = np.frombuffer(template, dtype=np.uint8)
    view = out.view(np.dtype({'names': [f[0] for f in fields],
                              'formats': [f[1] for f in fields],
                              'offsets': [f[2] for f in fields],
                              'itemsize': size})).reshape(n)
    for name, _fmt, _off, values in fields:
        view[name] = values
    return out


def encode_vector3_stamped_array(sec, nanosec, frame_id: str, x, y, z):
    """CDR bytes of n geometry_msgs/msg/Vector3Stamped with one frame_id: a ``(n, size)``
    uint8 array whose row i is ``encode_vector3_stamped(sec[i], nanosec[i], frame_id, x[i],
    y[i], z[i])``.  Arguments are arrays of length n or scalars (broadcast)."""
    import numpy as np
    n = int(np.broadcast(*(np.asarray(v) for v in (sec, nanosec, x, y, z))).size)
    if np.ndim(sec) > 1 or np.ndim(nanosec) > 1 or any(np.ndim(v) > 1 for v in (x, y, z)):
        raise ValueError('encode_vector3_stamped_array takes 1-D arrays or scalars')
    st, _raw, _n = _v3s_struct(frame_id)
    xo = st.size - 24
    return _rows(encode_vector3_stamped(0, 0, frame_id, 0.0, 0.0, 0.0), n, (
        ('sec', '<i4', 4, _int_column(sec, n, -2 ** 31, 2 ** 31 - 1, 'sec')),
        ('nanosec', '<u4', 8, _int_column(nanosec, n, 0, 2 ** 32 - 1, 'nanosec')),
        ('x', '<f8', xo, _float_column(x, n, 'x')),
        ('y', '<f8', xo + 8, _float_column(y, n, 'y')),
        ('z', '<f8', xo + 16, _float_column(z, n, 'z'))))


def encode_clock_array(sec, nanosec):
    """CDR bytes of n rosgraph_msgs/msg/Clock: a ``(n, 12)`` uint8 array whose row i is
    ``encode_clock(sec[i], nanosec[i])``."""
    import numpy as np
    if np.ndim(sec) > 1 or np.ndim(nanosec) > 1:
        raise ValueError('encode_clock_array takes 1-D arrays or scalars')
    n = int(np.broadcast(np.asarray(sec), np.asarray(nanosec)).size)
    return _rows(encode_clock(0, 0), n, (
        ('sec', '<i4', 4, _int_column(sec, n, -2 ** 31, 2 ** 31 - 1, 'sec')),
        ('nanosec', '<u4', 8, _int_column(nanosec, n, 0, 2 ** 32 - 1, 'nanosec'))))

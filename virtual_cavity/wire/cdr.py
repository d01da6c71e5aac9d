"""CDR codec of the topic contract's message types, and their time stamps.

:func:`encode_vector3_stamped` / :func:`encode_clock` serialise ``geometry_msgs/msg/Vector3Stamped``
and ``rosgraph_msgs/msg/Clock`` to the bytes ``rclpy.serialization.serialize_message`` produces
(little-endian plain CDR, XCDR1 alignment: 8-byte alignment of float64 counted from the end of the
4-byte encapsulation header; test_bag.py and test_ros_lockstep.py check byte identity against
rclpy).  :class:`Vector3StampedCodec` is the same encoder with its frame_id prepared once (the
nodes' hot path); :func:`encode_vector3_stamped_array` / :func:`encode_clock_array` produce the
same bytes for n messages at once, as the rows of a ``uint8`` numpy array (the input of
:meth:`virtual_cavity.storage.bag.BagWriter.write_table`).  :func:`decode_vector3_stamped`
returns a named tuple.  Stamps: integer nanoseconds <-> (sec, nanosec); :func:`stamp_ns` and
:data:`STAMP_STRUCT` read the stamp of any message of the contract without decoding it.
"""
from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

#: ROS 2 type names of the messages (topic names are in virtual_cavity.lockstep.topics)
VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
STRING_TYPE = 'std_msgs/msg/String'
NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------------------------
# CDR (little-endian, XCDR1 as rmw_fastrtps / rclpy.serialization use for these types)
# --------------------------------------------------------------------------------------------
_ENCAPSULATION = b'\x00\x01\x00\x00'   # CDR_LE, options 0
_CLOCK_STRUCT = struct.Struct('<4siI')
_HEAD_STRUCT = struct.Struct('<4xiII')  # sec, nanosec, frame_id length incl. NUL
_XYZ_STRUCT = struct.Struct('<3d')
_V3S_CACHE: dict[str, tuple[struct.Struct, bytes, int]] = {}
#: the stamp of every stamped message of the contract (header.stamp of a Vector3Stamped, the
#: clock of a Clock): int32 sec, uint32 nanosec at byte STAMP_OFFSET, right after the 4-byte
#: encapsulation header; ``STAMP_STRUCT.unpack_from(data, STAMP_OFFSET)`` -> (sec, nanosec)
#: reads it without decoding the message (the recorders' hot path; struct.error when too short)
STAMP_STRUCT = struct.Struct('<iI')
STAMP_OFFSET = 4


def split_ns(t_ns: int) -> tuple[int, int]:
    """Nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (as rclpy.time.Time.to_msg)."""
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    return sec, nanosec


def join_ns(sec: int, nanosec: int) -> int:
    return sec * NS_PER_S + nanosec


def stamp_ns(data: bytes) -> int:
    """The stamp [ns] of the CDR bytes of a stamped message or a Clock (struct.error when
    they are too short to hold one)."""
    sec, nanosec = STAMP_STRUCT.unpack_from(data, STAMP_OFFSET)
    return sec * NS_PER_S + nanosec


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


def encode_string(text: str) -> bytes:
    """CDR bytes of std_msgs/msg/String (as rclpy serializes it: the UTF-8 text with its NUL)."""
    raw = text.encode('utf-8') + b'\0'
    return _ENCAPSULATION + struct.pack('<I', len(raw)) + raw


def decode_string(data: bytes) -> str:
    """The text of a std_msgs/msg/String in CDR bytes."""
    (n,) = struct.unpack_from('<I', data, 4)
    return bytes(data[8:8 + n]).rstrip(b'\0').decode('utf-8', errors='replace')


def encode_clock(sec: int, nanosec: int) -> bytes:
    """CDR bytes of rosgraph_msgs/msg/Clock."""
    return _CLOCK_STRUCT.pack(_ENCAPSULATION, sec, nanosec)


def encode_float64_array(values) -> bytes:
    """CDR bytes of std_msgs/msg/Float64MultiArray with an empty layout (no dimensions,
    data_offset 0) and ``values`` as its data (float64)."""
    n = len(values)
    # dim (empty sequence), data_offset, data length, 4 bytes of padding to align the doubles
    return _ENCAPSULATION + struct.pack(f'<III4x{n}d', 0, 0, n, *values)


def decode_float64_array(data: bytes) -> tuple[float, ...]:
    """The data of a std_msgs/msg/Float64MultiArray in CDR bytes whose layout has no
    dimensions (as :func:`encode_float64_array` writes it); ValueError otherwise."""
    n_dim, _offset, n = struct.unpack_from('<III', data, 4)
    if n_dim:
        raise ValueError('Float64MultiArray with a layout: not a monitor message')
    return struct.unpack_from(f'<{n}d', data, 20)


class StampedLayout(NamedTuple):
    """Where a fixed-size stamped message keeps its stamp and its float64 fields.

    ``template``: the CDR bytes with stamp 0 and fields 0.0; ``sec_offset`` (int32) and
    ``nanosec_offset`` (uint32): byte offsets of header.stamp; ``field_offsets``: byte offsets
    of the float64 fields (x, y, z of a Vector3Stamped; none for a Clock).
    """
    template: bytes
    sec_offset: int
    nanosec_offset: int
    field_offsets: tuple[int, ...]


def vector3_stamped_layout(frame_id: str) -> StampedLayout:
    """The :class:`StampedLayout` of geometry_msgs/msg/Vector3Stamped with this frame_id."""
    st, _raw, _n = _v3s_struct(frame_id)
    xo = st.size - 24
    return StampedLayout(encode_vector3_stamped(0, 0, frame_id, 0.0, 0.0, 0.0), 4, 8,
                         (xo, xo + 8, xo + 16))


def clock_layout() -> StampedLayout:
    """The :class:`StampedLayout` of rosgraph_msgs/msg/Clock."""
    return StampedLayout(encode_clock(0, 0), 4, 8, ())


class Vector3StampedMsg(NamedTuple):
    """A decoded geometry_msgs/msg/Vector3Stamped: header stamp, frame_id and the vector."""
    sec: int
    nanosec: int
    frame_id: str
    x: float
    y: float
    z: float


class Vector3StampedCodec:
    """Encoder of Vector3Stamped with a fixed frame_id (the hot path of the nodes):
    ``encode(sec, nanosec, x, y, z)`` = ``encode_vector3_stamped(sec, nanosec, frame_id, ...)``."""

    def __init__(self, frame_id: str):
        self.frame_id = frame_id
        st, self._raw, self._n = _v3s_struct(frame_id)
        self._pack = st.pack

    def encode(self, sec: int, nanosec: int, x: float, y: float, z: float) -> bytes:
        return self._pack(_ENCAPSULATION, sec, nanosec, self._n, self._raw, x, y, z)


def decode_vector3_stamped(data: bytes) -> Vector3StampedMsg:
    """Inverse of :func:`encode_vector3_stamped`: (sec, nanosec, frame_id, x, y, z), named;
    ValueError when the bytes are not a little-endian CDR Vector3Stamped."""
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
    return Vector3StampedMsg(sec, nanosec, frame_id, x, y, z)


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
    a = np.asarray(values)
    if a.dtype.kind not in 'iub':
        raise TypeError(f'{what} must be integers, got dtype {a.dtype}')
    if a.size and (int(a.min()) < lo or int(a.max()) > hi):
        raise ValueError(f'{what} out of range [{lo}, {hi}]')
    return np.broadcast_to(a, (n,))


def _float_column(values, n: int, what: str):
    a = np.asarray(values)
    if a.dtype.kind not in 'fiub':
        raise TypeError(f'{what} must be real numbers, got dtype {a.dtype}')
    return np.broadcast_to(a, (n,))


def _rows(template: bytes, n: int, fields):
    """(n, len(template)) uint8 array: ``template`` in every row, then the given fields."""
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
    if np.ndim(sec) > 1 or np.ndim(nanosec) > 1:
        raise ValueError('encode_clock_array takes 1-D arrays or scalars')
    n = int(np.broadcast(np.asarray(sec), np.asarray(nanosec)).size)
    return _rows(encode_clock(0, 0), n, (
        ('sec', '<i4', 4, _int_column(sec, n, -2 ** 31, 2 ** 31 - 1, 'sec')),
        ('nanosec', '<u4', 8, _int_column(nanosec, n, 0, 2 ** 32 - 1, 'nanosec'))))

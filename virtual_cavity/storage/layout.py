"""The rosbag2 layout of a bag: metadata.yaml and QoS YAML as rosbag2 (Jazzy) writes them, the
MCAP record constants, and :class:`BagError`.

Part of the bag I/O; the public API is :mod:`virtual_cavity.storage.bag`.
"""
from __future__ import annotations

import os
import struct
from typing import Any

import yaml


#: a path argument of the bag API: a str or an os.PathLike (pathlib.Path)
PathLike = str | os.PathLike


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


#: libyaml's safe loader where PyYAML has it (the metadata.yaml of a long bag: 0.25 s in the
#: pure-Python loader, a few ms in libyaml's), else PyYAML's own; the same documents result
_YAML_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def load_yaml(text: str):
    """``yaml.safe_load`` of ``text``, through libyaml where it is there."""
    return yaml.load(text, Loader=_YAML_LOADER)  # noqa: S506 - a safe loader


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

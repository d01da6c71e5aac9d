"""ROS 2 message definitions for bags (the schemas; the CDR codec is virtual_cavity.wire.cdr).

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
"""
from __future__ import annotations

import functools
import importlib.util
import json
import os
import re
import sys
from pathlib import Path

__all__ = [
    'MessageDefinitionError', 'normalize_type', 'find_msg_file', 'full_definition',
    'type_description_hash',
]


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
        # local: the ament index exists only on a ROS 2 install (optional)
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

"""rosbag2-compatible MCAP bags without rosbag2 (and without rclpy): the public API.

The parts: :mod:`~virtual_cavity.storage.layout` (metadata.yaml, QoS YAML, MCAP constants,
BagError), :mod:`~virtual_cavity.storage.mcap_writer` (the chunked MCAP writer),
:mod:`~virtual_cavity.storage.writer` (BagWriter), :mod:`~virtual_cavity.storage.reader`
(bag_info, read_messages), :mod:`~virtual_cavity.storage.recovery` (recover_bag).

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
``BagWriter(direct_io=True)`` (``vcav run``'s recording, 4 MiB chunks) writes around the page
cache instead (:mod:`~virtual_cavity.storage.directio`: O_DIRECT from aligned buffers, by a
thread; a killed process also loses the up to 8 MiB in its buffers).  The compiled reader of
the per-step topics is :mod:`~virtual_cavity.storage.columns`.

The file is byte for byte what mcap-python's ``Writer`` (1.6.0) writes for the same calls
(chunk CRCs on, summary with statistics, chunk/metadata indexes and summary offsets, message
indexes after every chunk), but messages do not go through its per-message record objects:
the chunk writer (:mod:`virtual_cavity.storage.mcap_writer`) appends prebuilt message records
to a bytearray and keeps the message index entries as ints (``BagWriter.write``,
``write_many``), or takes whole blocks of records built with numpy (``BagWriter.write_table``);
schema, channel, metadata and summary records are still built by ``mcap.records``.
"""
from __future__ import annotations

from virtual_cavity.storage.layout import (DEFAULT_CHUNK_SIZE, DEFAULT_QOS_PROFILES, METADATA_FILENAME,  # noqa: F401
                                           BagError, qos_profile_yaml)
from virtual_cavity.storage.reader import bag_info, format_bag_info, read_messages, read_raw_messages  # noqa: F401
from virtual_cavity.storage.recovery import recover_bag  # noqa: F401
from virtual_cavity.storage.writer import BagWriter  # noqa: F401
from virtual_cavity.wire.cdr import (CLOCK_TYPE, VECTOR3_STAMPED, decode_clock,  # noqa: F401
                                     decode_vector3_stamped, encode_clock, encode_vector3_stamped,
                                     split_ns)

__all__ = [
    'BagError', 'BagWriter', 'bag_info', 'format_bag_info', 'read_messages',
    'read_raw_messages', 'recover_bag', 'qos_profile_yaml', 'DEFAULT_QOS_PROFILES',
    'DEFAULT_CHUNK_SIZE', 'encode_vector3_stamped', 'encode_clock', 'decode_vector3_stamped',
    'decode_clock', 'split_ns', 'VECTOR3_STAMPED', 'CLOCK_TYPE',
]

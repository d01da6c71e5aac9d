"""Tests of virtual_cavity.storage.bag (rosbag2-compatible MCAP bags) and virtual_cavity.storage.msgdefs."""
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap

import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory

from virtual_cavity.storage import bag as B
from virtual_cavity.storage import layout
from virtual_cavity.storage import msgdefs
from virtual_cavity.wire import cdr

# (sec, nanosec, frame_id, x, y, z): negative, zero, large values, frame_id lengths 0..13 so
# that every alignment of the float64 block after the string occurs.
V3S_CASES = [
    (0, 0, '', 0.0, 0.0, 0.0),
    (1, 2, 'a', 1.0, -2.0, 3.5),
    (-5, 999_999_999, 'ab', -1.5, 1e300, -1e-300),
    (2 ** 31 - 1, 1, 'abc', 3.0, 4.0, 5.0),
    (-2 ** 31, 500_000_000, 'abcd', -0.0, 2.0 ** 60, -123456.789),
    (7, 8, 'cavity', 1.25e9, -9.0e-12, 6.02e23),
    (12, 0, 'probe_i', 42.0, -42.0, 1.0 / 3.0),
    (3, 4, 'x' * 11, -7.5, 7.5, 0.1),
    (3, 4, 'x' * 12, 1e-308, -1e308, 2.5),
    (3, 4, 'y' * 13, -3.0, 0.0, 9.0),
    (0, 1, 'ü/frame', 1.0, 2.0, 3.0),
]
CLOCK_CASES = [(0, 0), (1, 999_999_999), (-3, 7), (2 ** 31 - 1, 2 ** 32 - 1), (-2 ** 31, 0)]


def _write_demo_bag(path, n=400, chunk_size=B.DEFAULT_CHUNK_SIZE, metadata=None):
    """Bag with /clock and /cavity/probe every 1 ms of sim time, and two metadata records."""
    written = []
    with B.BagWriter(path, metadata=metadata or {'scenario': '5'},
                     chunk_size=chunk_size) as w:
        w.add_topic('/clock', B.CLOCK_TYPE)
        w.add_topic('/cavity/probe', B.VECTOR3_STAMPED)
        w.write_metadata('run_provenance', {'git_commit': 'deadbeef', 'seed': 7})
        for i in range(n):
            t = 1_000_000 + i * 1_000_000
            sec, nsec = B.split_ns(t)
            w.write('/clock', B.encode_clock(sec, nsec), t)
            vec = (0.5 * i, -1.0 * i, 1e6 + i)
            w.write('/cavity/probe', B.encode_vector3_stamped(sec, nsec, 'cavity', *vec), t,
                    publish_time_ns=t + 17)
            written.append((t, sec, nsec, vec))
        w.write_metadata('run_status', {'status': 'finished', 'steps': n})
    return written


def _mcap_file(bag_dir):
    return os.path.join(str(bag_dir), os.path.basename(str(bag_dir)) + '_0.mcap')


# ------------------------------------------------------------------------------------------
# Round trip
# ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_round_trip_with_mcap_reader_and_mcap_ros2_decoder(tmp_path):
    bag = tmp_path / 'run'
    written = _write_demo_bag(bag)
    assert sorted(os.listdir(bag)) == ['metadata.yaml', 'run_0.mcap']
    with open(_mcap_file(bag), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {'rosgraph_msgs/msg/Clock', 'geometry_msgs/msg/Vector3Stamped'}
        assert all(s.encoding == 'ros2msg' for s in schemas.values())
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
            qos = yaml.safe_load(ch.metadata['offered_qos_profiles'])
            assert qos[0]['reliability'] == 'reliable' and qos[0]['history'] == 'keep_last'
        clocks, probes = [], []
        for schema, channel, msg, dec in reader.iter_decoded_messages():
            if channel.topic == '/clock':
                assert schema.name == 'rosgraph_msgs/msg/Clock'
                clocks.append((msg.log_time, dec.clock.sec, dec.clock.nanosec))
            else:
                assert schema.name == 'geometry_msgs/msg/Vector3Stamped'
                assert msg.publish_time == msg.log_time + 17
                assert dec.header.frame_id == 'cavity'
                probes.append((msg.log_time, dec.header.stamp.sec, dec.header.stamp.nanosec,
                               (dec.vector.x, dec.vector.y, dec.vector.z)))
    assert clocks == [(t, s, ns) for t, s, ns, _ in written]
    assert probes == written

    # Same through the library's readers.
    got = list(B.read_messages(bag, topics='/cavity/probe'))
    assert len(got) == len(written)
    for (topic, typ, t, m), (t0, s, ns, vec) in zip(got, written):
        assert (topic, typ, t) == ('/cavity/probe', 'geometry_msgs/msg/Vector3Stamped', t0)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (s, ns)
        assert (m.vector.x, m.vector.y, m.vector.z) == vec
    raw = list(B.read_raw_messages(bag, topics=['/clock']))
    assert [r[3] for r in raw] == [B.encode_clock(s, ns) for _, s, ns, _ in written]
    assert all(B.decode_clock(r[3]) == (s, ns) for r, (_, s, ns, _) in zip(raw, written))
    assert len(list(B.read_raw_messages(bag))) == 2 * len(written)


@pytest.mark.slow
def test_metadata_yaml_equals_mcap_summary_statistics(tmp_path):
    bag = tmp_path / 'stats'
    _write_demo_bag(bag, n=1234, chunk_size=8192)
    with open(bag / 'metadata.yaml') as f:
        doc = yaml.safe_load(f)
    meta = doc['rosbag2_bagfile_information']
    with open(_mcap_file(bag), 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        rosbag2_records = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
    st = summary.statistics
    assert st.chunk_count > 5
    assert len(summary.chunk_indexes) == st.chunk_count
    assert meta['version'] == 9
    assert meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == (os.environ.get('ROS_DISTRO') or 'jazzy')
    assert meta['relative_file_paths'] == ['stats_0.mcap']
    assert meta['compression_format'] == '' and meta['compression_mode'] == ''
    assert meta['custom_data'] == {'scenario': '5'}
    assert meta['message_count'] == st.message_count == 2 * 1234
    assert meta['starting_time']['nanoseconds_since_epoch'] == st.message_start_time
    assert meta['duration']['nanoseconds'] == st.message_end_time - st.message_start_time
    counts = {c.topic: st.channel_message_counts[c.id] for c in summary.channels.values()}
    for t in meta['topics_with_message_count']:
        tm = t['topic_metadata']
        assert t['message_count'] == counts[tm['name']] == 1234
        assert tm['serialization_format'] == 'cdr'
        assert tm['type_description_hash'] == msgdefs.type_description_hash(tm['type'])
        # v9: a sequence of profiles (rosbag2_storage/src/rosbag2_storage/qos.cpp)
        assert tm['offered_qos_profiles'][0]['deadline'] == {'sec': 9223372036,
                                                            'nsec': 854775807}
    f0 = meta['files'][0]
    assert f0['path'] == 'stats_0.mcap' and f0['message_count'] == st.message_count
    assert f0['duration'] == meta['duration'] and f0['starting_time'] == meta['starting_time']
    # rosbag2 record: written at open (no topics) and at close (== metadata.yaml).
    assert len(rosbag2_records) == 2
    first = yaml.safe_load(rosbag2_records[0].metadata['serialized_metadata'])
    last = yaml.safe_load(rosbag2_records[1].metadata['serialized_metadata'])
    assert first['message_count'] == 0 and first['topics_with_message_count'] == []
    assert last == meta

    info = B.bag_info(bag)
    assert info['message_count'] == st.message_count
    assert info['start_ns'] == st.message_start_time and info['end_ns'] == st.message_end_time
    assert info['topics']['/clock'] == {
        'type': 'rosgraph_msgs/msg/Clock', 'count': 1234, 'serialization_format': 'cdr',
        'offered_qos_profiles': B.DEFAULT_QOS_PROFILES,
        'type_description_hash': msgdefs.type_description_hash(B.CLOCK_TYPE)}
    assert info['metadata']['run_status'] == {'status': 'finished', 'steps': '1234'}
    assert info['metadata']['run_provenance']['git_commit'] == 'deadbeef'
    assert 'rosbag2' not in info['metadata']
    assert info['custom_data'] == {'scenario': '5'} and info['ros_distro']
    text = B.format_bag_info(bag)
    assert 'Storage id:        mcap' in text
    assert 'Messages:          2468' in text
    assert ('Topic: /cavity/probe | Type: geometry_msgs/msg/Vector3Stamped | Count: 1234 | '
            'Serialization Format: cdr') in text
    assert 'run_status' in text


def test_empty_bag_metadata_like_rosbag2(tmp_path):
    bag = tmp_path / 'empty'
    with B.BagWriter(bag) as w:
        w.add_topic('/clock', B.CLOCK_TYPE)
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['message_count'] == 0 and meta['duration'] == {'nanoseconds': 0}
    assert meta['starting_time'] == {'nanoseconds_since_epoch': 2 ** 63 - 1}
    assert meta['custom_data'] is None
    assert meta['topics_with_message_count'][0]['message_count'] == 0
    info = B.bag_info(bag)
    assert info['message_count'] == 0 and info['start_ns'] is None
    assert info['topics']['/clock']['count'] == 0
    assert list(B.read_messages(bag)) == []


def test_schema_text_has_dependencies_appended_like_rosbag2(tmp_path):
    text = msgdefs.full_definition(B.VECTOR3_STAMPED)
    sep = '\n' + '=' * 80 + '\n'
    parts = text.split(sep)
    # Root first, then the dependencies depth first, each dependency set sorted.
    assert [p.splitlines()[0] for p in parts[1:]] == [
        'MSG: geometry_msgs/Vector3', 'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert 'std_msgs/Header header' in parts[0] and 'Vector3 vector' in parts[0]
    assert 'float64 x' in parts[1] and 'string frame_id' in parts[2]
    assert 'int32 sec' in parts[3] and 'uint32 nanosec' in parts[3]
    assert parts[0] == msgdefs.find_msg_file(B.VECTOR3_STAMPED).read_text() + ''
    clock = msgdefs.full_definition(B.CLOCK_TYPE).split(sep)
    assert [p.splitlines()[0] for p in clock[1:]] == ['MSG: builtin_interfaces/Time']
    # What the bag holds is exactly that text.
    bag = tmp_path / 'schema'
    _write_demo_bag(bag, n=3)
    with open(_mcap_file(bag), 'rb') as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}
    assert schemas['geometry_msgs/msg/Vector3Stamped'] == text
    for dep in ('MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time',
                'MSG: geometry_msgs/Vector3'):
        assert dep in schemas['geometry_msgs/msg/Vector3Stamped']


def test_unknown_message_type_is_a_clear_error(tmp_path):
    with B.BagWriter(tmp_path / 'b') as w:
        with pytest.raises(B.BagError, match='no_such_msgs/msg/Thing'):
            w.add_topic('/x', 'no_such_msgs/msg/Thing')
        with pytest.raises(B.BagError, match='not of the form'):
            w.add_topic('/x', 'not a type')


# ------------------------------------------------------------------------------------------
# Truncation, kill, recovery
# ------------------------------------------------------------------------------------------
def _chunk_indexes(mcap_path):
    with open(mcap_path, 'rb') as f:
        return sorted(make_reader(f).get_summary().chunk_indexes,
                      key=lambda c: c.chunk_start_offset)


@pytest.mark.slow
@pytest.mark.parametrize('cut', ['mid_chunk', 'chunk_boundary', 'in_summary'])
def test_truncated_file_raises_and_recover_keeps_complete_chunks(tmp_path, cut):
    bag = tmp_path / 'full'
    n = 3000
    with B.BagWriter(bag, metadata={'who': 'test'}, chunk_size=4096) as w:
        w.add_topic('/clock', B.CLOCK_TYPE)
        w.write_metadata('run_status', {'status': 'running'})
        for i in range(n):   # log time i: a chunk's first log time = messages before it
            w.write('/clock', B.encode_clock(0, i), i)
    chunks = _chunk_indexes(_mcap_file(bag))
    assert len(chunks) > 10
    k = len(chunks) // 2
    if cut == 'mid_chunk':
        size = chunks[k].chunk_start_offset + chunks[k].chunk_length // 2
        expected = chunks[k].message_start_time        # messages of chunks 0..k-1
    elif cut == 'chunk_boundary':
        size = chunks[k].chunk_start_offset             # chunk k-1 and its indexes complete
        expected = chunks[k].message_start_time
    else:
        size = os.path.getsize(_mcap_file(bag)) - 40    # footer lost, data section complete
        expected = n
    broken = tmp_path / 'broken'
    broken.mkdir()
    with open(_mcap_file(bag), 'rb') as src, open(broken / 'broken_0.mcap', 'wb') as dst:
        dst.write(src.read(size))
    for call in (B.bag_info, B.read_messages, B.read_raw_messages):
        with pytest.raises(B.BagError, match='broken_0.mcap.*truncated'):
            call(broken)
    report = B.recover_bag(broken, tmp_path / 'recovered')
    assert report['truncated'] is (cut != 'in_summary')
    assert report['messages'] >= expected
    assert report['messages'] == expected     # a partial chunk is dropped, not salvaged
    info = B.bag_info(tmp_path / 'recovered')
    assert info['message_count'] == report['messages'] >= expected
    assert info['custom_data'] == {'who': 'test'}
    assert info['metadata']['run_status'] == {'status': 'running'}
    assert int(info['metadata']['recovery']['messages']) == report['messages']
    got = list(B.read_messages(tmp_path / 'recovered'))
    assert [t for _, _, t, _ in got] == list(range(len(got)))
    assert all(m.clock.nanosec == t for _, _, t, m in got)
    assert all(typ == 'rosgraph_msgs/msg/Clock' for _, typ, _, _ in got)
    with open(_mcap_file(tmp_path / 'recovered'), 'rb') as f:
        schema = next(iter(make_reader(f).get_summary().schemas.values()))
    assert schema.data.decode() == msgdefs.full_definition(B.CLOCK_TYPE)


_KILL_SCRIPT = textwrap.dedent('''
    import os, signal, sys
    from virtual_cavity.storage import bag as B
    assert 'rclpy' not in sys.modules, 'bag must not import rclpy'
    w = B.BagWriter(sys.argv[1], metadata={'engine': 'inprocess'}, chunk_size=4096)
    w.add_topic('/clock', B.CLOCK_TYPE)
    w.add_topic('/cavity/probe', B.VECTOR3_STAMPED)
    w.write_metadata('run_status', {'status': 'running'})
    size, durable = os.path.getsize(w.mcap_path), 0
    for i in range(2500):
        w.write('/clock', B.encode_clock(0, i), i)
        w.write('/cavity/probe', B.encode_vector3_stamped(0, i, 'cavity', i, -i, 0.5), i)
        if os.path.getsize(w.mcap_path) != size:   # a chunk reached the file
            size, durable = os.path.getsize(w.mcap_path), 2 * (i + 1)
    print(durable, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
''')


@pytest.mark.slow
def test_killed_writer_keeps_every_written_chunk(tmp_path):
    bag = tmp_path / 'killed'
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
    r = subprocess.run([sys.executable, '-c', _KILL_SCRIPT, str(bag)], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    durable = int(r.stdout.split()[-1])
    assert 0 < durable < 5000
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(B.BagError, match='truncated'):
        B.read_messages(bag)
    report = B.recover_bag(bag, tmp_path / 'rec')
    assert report['truncated'] and report['messages'] >= durable
    info = B.bag_info(tmp_path / 'rec')
    assert info['message_count'] == report['messages']
    assert info['custom_data'] == {'engine': 'inprocess'}
    assert info['metadata']['run_status'] == {'status': 'running'}
    probes = list(B.read_messages(tmp_path / 'rec', topics='/cavity/probe'))
    assert [m.vector.x for _, _, _, m in probes] == [float(i) for i in range(len(probes))]
    assert len(probes) >= durable // 2


def test_flush_puts_the_open_chunk_on_disk_and_dir_without_metadata_yaml_reads(tmp_path):
    bag = tmp_path / 'flushed'
    w = B.BagWriter(bag)                       # 256 KiB chunks: 3 messages stay in memory
    w.add_topic('/clock', B.CLOCK_TYPE)
    for i in range(3):
        w.write('/clock', B.encode_clock(0, i), i)
    before = os.path.getsize(w.mcap_path)
    w.flush()
    assert os.path.getsize(w.mcap_path) > before
    snapshot = tmp_path / 'snap'
    snapshot.mkdir()
    shutil.copy(w.mcap_path, snapshot / 'snap_0.mcap')   # what a kill now would leave
    w.write('/clock', B.encode_clock(0, 3), 3)
    w.close()
    assert B.recover_bag(snapshot, tmp_path / 'snap_rec')['messages'] == 3
    assert B.bag_info(bag)['message_count'] == 4
    os.remove(bag / 'metadata.yaml')           # the MCAP alone is a readable bag
    info = B.bag_info(bag)
    assert info['message_count'] == 4 and not info['has_metadata_yaml']
    assert [t for _, _, t, _ in B.read_raw_messages(bag)] == [0, 1, 2, 3]


# ------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------
def test_read_errors_are_bag_errors_naming_the_file(tmp_path):
    with pytest.raises(B.BagError, match='does not exist'):
        B.bag_info(tmp_path / 'nope')
    empty = tmp_path / 'emptydir'
    empty.mkdir()
    with pytest.raises(B.BagError, match='neither metadata.yaml nor an .mcap'):
        B.bag_info(empty)
    with pytest.raises(B.BagError, match='neither'):
        B.recover_bag(empty, tmp_path / 'out0')

    foreign = tmp_path / 'foreign'
    foreign.mkdir()
    (foreign / 'foreign_0.mcap').write_bytes(b'SQLite format 3\x00' + os.urandom(4000))
    for call in (B.bag_info, B.read_messages, B.read_raw_messages):
        with pytest.raises(B.BagError, match='foreign_0.mcap is not an MCAP file'):
            call(foreign)
    with pytest.raises(B.BagError, match='not an MCAP file'):
        B.recover_bag(foreign, tmp_path / 'out1')
    assert not (tmp_path / 'out1').exists()
    tiny = tmp_path / 'tiny.mcap'
    tiny.write_bytes(b'\x89MCAP0\r\n\x01')
    with pytest.raises(B.BagError, match='tiny.mcap is truncated'):
        B.bag_info(tiny)
    (tmp_path / 'zero.mcap').write_bytes(b'')
    with pytest.raises(B.BagError, match='zero.mcap is not an MCAP file'):
        B.read_messages(tmp_path / 'zero.mcap')

    # An MCAP without the ros2 profile.
    plain = tmp_path / 'plain.mcap'
    with open(plain, 'wb') as f:
        w = Writer(f)
        w.start(profile='', library='test')
        sid = w.register_schema('x', 'jsonschema', b'{}')
        cid = w.register_channel('/x', 'json', sid)
        w.add_message(cid, 1, b'{}', 1)
        w.finish()
    for call in (B.bag_info, B.read_messages, B.recover_bag):
        args = (plain, tmp_path / 'out2') if call is B.recover_bag else (plain,)
        with pytest.raises(B.BagError, match="plain.mcap is an MCAP file with profile ''"):
            call(*args)

    # metadata.yaml that is not rosbag2's, or lists a missing file.
    bad = tmp_path / 'badmeta'
    bad.mkdir()
    (bad / 'metadata.yaml').write_text('just: [a, list')
    with pytest.raises(B.BagError, match='metadata.yaml'):
        B.bag_info(bad)
    (bad / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n  storage_identifier: mcap\n'
        '  relative_file_paths: [gone_0.mcap]\n')
    with pytest.raises(B.BagError, match='gone_0.mcap'):
        B.bag_info(bad)
    (bad / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n')
    with pytest.raises(B.BagError, match='sqlite3'):
        B.bag_info(bad)

    # Corrupt data inside an otherwise complete file (flip bytes in the middle of a chunk).
    good = tmp_path / 'good'
    _write_demo_bag(good, n=200, chunk_size=2048)
    data = bytearray((good / 'good_0.mcap').read_bytes())
    c = _chunk_indexes(good / 'good_0.mcap')[2]
    data[c.chunk_start_offset + 9:c.chunk_start_offset + 60] = b'\xff' * 51
    (good / 'good_0.mcap').write_bytes(bytes(data))
    with pytest.raises(B.BagError, match='good_0.mcap'):
        list(B.read_messages(good))


def test_writer_errors(tmp_path):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(B.BagError, match='not empty'):
        B.BagWriter(tmp_path / 'full')
    w = B.BagWriter(tmp_path / 'w')
    w.add_topic('/clock', B.CLOCK_TYPE)
    assert w.add_topic('/clock', 'rosgraph_msgs/Clock') == w.add_topic('/clock', B.CLOCK_TYPE)
    with pytest.raises(B.BagError, match='already added'):
        w.add_topic('/clock', B.VECTOR3_STAMPED)
    with pytest.raises(B.BagError, match='was not added'):
        w.write('/nope', b'\x00\x01\x00\x00', 1)
    with pytest.raises(B.BagError, match='integers'):
        w.write('/clock', B.encode_clock(0, 1), 1.5)
    with pytest.raises(B.BagError, match=r'\[0, 2\*\*64\)'):
        w.write('/clock', B.encode_clock(0, 1), -1)
    with pytest.raises(B.BagError, match='bytes'):
        w.write('/clock', 'text', 1)
    with pytest.raises(B.BagError, match='YAML'):
        w.add_topic('/y', B.CLOCK_TYPE, 'history: [')
    with pytest.raises(B.BagError, match='reserved'):
        w.write_metadata('rosbag2', {})
    w.write('/clock', bytearray(B.encode_clock(0, 1)), 5)   # bytes-like is accepted
    w.close()
    w.close()
    with pytest.raises(B.BagError, match='closed'):
        w.write('/clock', B.encode_clock(0, 1), 6)
    assert B.bag_info(tmp_path / 'w')['message_count'] == 1


# ------------------------------------------------------------------------------------------
# CDR against rclpy
# ------------------------------------------------------------------------------------------
def test_cdr_encoder_matches_rclpy_serialize_message():
    """Byte identity with rclpy.serialization.serialize_message.

    Fast-CDR (rmw_fastrtps, behind rclpy) skips the alignment padding between frame_id and
    the float64 vector without writing it, so those 0..7 bytes in rclpy's output are whatever
    was in its buffer (observed: fragments of the type name, e.g. b'ds_::Ve').  CDR gives
    padding no meaning; we write zeros.  So: identical bytes when there is no padding,
    identical outside the padding otherwise, and rclpy reads our bytes back to equal messages.
    """
    serialization = pytest.importorskip('rclpy.serialization')
    from geometry_msgs.msg import Vector3Stamped
    from rosgraph_msgs.msg import Clock

    unpadded = 0
    for sec, nsec, fid, x, y, z in V3S_CASES:
        msg = Vector3Stamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
        msg.header.frame_id = fid
        msg.vector.x, msg.vector.y, msg.vector.z = x, y, z
        ref = bytes(serialization.serialize_message(msg))
        ours = B.encode_vector3_stamped(sec, nsec, fid, x, y, z)
        assert len(ours) == len(ref), fid
        n = len(fid.encode()) + 1
        pad_start, pad = 16 + n, (-(12 + n)) % 8
        assert ours[:pad_start] == ref[:pad_start], fid
        assert ours[pad_start:pad_start + pad] == b'\x00' * pad
        assert ours[pad_start + pad:] == ref[pad_start + pad:], fid
        if pad == 0:
            assert ours == ref, fid
            unpadded += 1
        assert serialization.deserialize_message(ours, Vector3Stamped) == msg
        assert B.decode_vector3_stamped(ours) == (sec, nsec, fid, x, y, z)
        assert not any(math.isnan(v) for v in (x, y, z))
    assert unpadded >= 2
    for sec, nsec in CLOCK_CASES:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = sec, nsec
        assert B.encode_clock(sec, nsec) == bytes(serialization.serialize_message(msg))
        assert B.decode_clock(B.encode_clock(sec, nsec)) == (sec, nsec)


def test_split_ns_matches_rclpy_time():
    rclpy_time = pytest.importorskip('rclpy.time')
    for t in (0, 1, 999_999_999, 1_000_000_000, 12_345_678_901_234, -1, -1_700_000_000):
        m = rclpy_time.Time(nanoseconds=t).to_msg() if t >= 0 else None
        if m is not None:
            assert B.split_ns(t) == (m.sec, m.nanosec)
    assert B.split_ns(-1_700_000_000) == (-2, 300_000_000)   # builtin_interfaces/Time doc


# ------------------------------------------------------------------------------------------
# Write paths: write / write_many / write_table, against mcap's own Writer
# ------------------------------------------------------------------------------------------
def _ops_mixed(rng, chunk_size, n_rows=600):
    """A recording using every write path: (op, args) tuples for _apply/_replay_with_mcap.

    Includes chunks whose data reach exactly ``chunk_size`` bytes (a chunk ends only when it
    exceeds it) through each path, and an early message with the latest log time."""
    np = pytest.importorskip('numpy')
    ops = [('topic', '/clock', B.CLOCK_TYPE), ('topic', '/cavity/probe', B.VECTOR3_STAMPED),
           ('meta', 'run_provenance', {'seed': '7'})]
    t = 0
    for i in range(200):                                   # single writes, varying sizes
        t += int(rng.integers(0, 3))
        ops.append(('write', '/cavity/probe',
                    bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8)),
                    t, t + 5))
        if i == 10:
            ops.append(('write', '/clock', B.encode_clock(9, 9), 10 ** 15, None))
    # exactly chunk_size bytes of records after a flush: 1 message, then 128-byte records
    assert chunk_size % 128 == 0
    ops.append(('flush',))
    ops.append(('write', '/cavity/probe', bytes(chunk_size - 31), t, None))
    ops.append(('many', '/cavity/probe', [bytes([i % 256]) * 97 for i in range(200)],
                list(range(t, t + 200)), None))
    ops.append(('flush',))
    # a schema larger than a chunk: the open chunk exceeds chunk_size before its first message
    ops.append(('topic', '/big', 'std_msgs/msg/String', '#' * (chunk_size + 100)))
    ops.append(('table', ['/cavity/probe'], [rng.integers(0, 256, (200, 97), dtype=np.uint8)],
                np.arange(t, t + 200), None))
    ops.append(('topic', '/cavity/detuning', B.VECTOR3_STAMPED))   # registered mid-chunk
    times = list(range(t, t + 300))
    ops.append(('many', ['/clock', '/cavity/detuning', 2] * 100,
                [B.encode_clock(0, k) if k % 3 == 0 else
                 B.encode_vector3_stamped(0, k, 'detuning', k, 0.0, 1.0) for k in range(300)],
                times, None))
    ops.append(('meta', 'run_status', {'status': 'running'}))
    ops.append(('flush',))
    k = np.arange(n_rows, dtype=np.int64)
    tt = t + 300 + 1000 * k
    sec, nsec = np.divmod(tt, 1_000_000_000)
    x = rng.normal(size=n_rows)
    sparse = k % 3 == 0
    ops.append(('table', ['/cavity/probe', '/cavity/detuning', '/clock'],
                [cdr.encode_vector3_stamped_array(sec, nsec, 'probe', x, -x, 0.0),
                 cdr.encode_vector3_stamped_array(sec, nsec, 'detuning', x * 2, 0.0, 1.0),
                 cdr.encode_clock_array(sec[sparse], nsec[sparse])],
                tt, [None, None, sparse]))
    ops.append(('write', '/clock', B.encode_clock(9, 9), int(tt[-1]) + 1, None))
    return ops


def _apply(w, ops):
    for op, *args in ops:
        if op == 'topic':
            w.add_topic(args[0], args[1], definition=args[2] if len(args) > 2 else None)
        elif op == 'write':
            w.write(*args)
        elif op == 'many':
            w.write_many(*args)
        elif op == 'table':
            w.write_table(*args)
        elif op == 'meta':
            w.write_metadata(*args)
        elif op == 'flush':
            w.flush()


def _expected_messages(ops):
    """[(topic, log_time, publish_time, data)] in write order."""
    out = []
    names = {}
    for op, *args in ops:
        if op == 'topic':
            names.setdefault(len(names) + 1, args[0])
        elif op == 'write':
            topic, data, t, pt = args
            out.append((topic, t, t if pt is None else pt, data))
        elif op == 'many':
            topics, datas, times, pts = args
            if isinstance(topics, (str, int)):
                topics = [topics] * len(datas)
            for tp, d, t, pt in zip(topics, datas, times, pts or times):
                out.append((names.get(tp, tp), t, pt, d))
        elif op == 'table':
            topics, payloads, times, present = args
            present = present or [None] * len(topics)
            rows = [iter(p) for p in payloads]
            for i, t in enumerate(times):
                for j, tp in enumerate(topics):
                    if present[j] is None or present[j][i]:
                        out.append((tp, int(t), int(t), bytes(next(rows[j]))))
                    elif len(payloads[j]) == len(times):
                        next(rows[j])
    return out


def _replay_with_mcap(ops, path, chunk_size, rosbag2_records, library):
    """The same recording written by mcap.writer.Writer itself (the previous write path)."""
    import io
    from mcap.writer import CompressionType
    f = io.BytesIO()
    w = Writer(f, chunk_size=chunk_size, compression=CompressionType.NONE, enable_crcs=True)
    w.start(profile='ros2', library=library)
    w.add_metadata('rosbag2', rosbag2_records[0])
    schemas, channels = {}, {}
    for op, *args in ops:
        if op == 'topic':
            name, typ = args[:2]
            typ = msgdefs.normalize_type(typ)
            if typ not in schemas:
                text = args[2] if len(args) > 2 else msgdefs.full_definition(typ)
                schemas[typ] = w.register_schema(typ, 'ros2msg', text.encode())
            channels[name] = w.register_channel(
                name, 'cdr', schemas[typ],
                {'offered_qos_profiles': B.DEFAULT_QOS_PROFILES,
                 'topic_type_hash': msgdefs.type_description_hash(typ)})
        elif op == 'meta':
            w.add_metadata(args[0], {k: str(v) for k, v in args[1].items()})
        elif op == 'flush':
            w.flush()
        elif op in ('write', 'many', 'table'):
            for topic, t, pt, data in _expected_messages([('topic', c) for c in channels]
                                                         + [(op, *args)]):
                w.add_message(channels[topic], t, data, pt)
    w.add_metadata('rosbag2', rosbag2_records[1])
    w.finish()
    return f.getvalue()


@pytest.mark.slow
def test_every_write_path_writes_exactly_the_bytes_of_mcaps_writer(tmp_path):
    np = pytest.importorskip('numpy')
    ops = _ops_mixed(np.random.default_rng(3), 4096)
    bag = tmp_path / 'mixed'
    with B.BagWriter(bag, metadata={'scenario': '5'}, chunk_size=4096) as w:
        _apply(w, ops)
    ours = (bag / 'mixed_0.mcap').read_bytes()
    with open(bag / 'mixed_0.mcap', 'rb') as f:
        reader = make_reader(f, validate_crcs=True)
        library = reader.get_header().library
        rosbag2 = [dict(m.metadata) for m in reader.iter_metadata() if m.name == 'rosbag2']
        assert reader.get_summary().statistics.chunk_count > 10
    assert library.startswith('virtual_cavity.storage.bag; mcap-python/')
    assert ours == _replay_with_mcap(ops, bag, 4096, rosbag2, library)


def _message_index_check(mcap_path):
    """Every chunk: CRC, and MessageIndex records (at the ChunkIndex offsets) that list
    exactly its message records, with their channel and log time.
    Returns {chunk start offset: number of messages}."""
    import zlib
    from mcap.records import Chunk, MessageIndex
    from mcap.data_stream import ReadDataStream
    data = open(mcap_path, 'rb').read()
    with open(mcap_path, 'rb') as f:
        summary = make_reader(f).get_summary()
    counts = {}
    for ci in summary.chunk_indexes:
        assert data[ci.chunk_start_offset] == 0x06
        chunk = Chunk.read(ReadDataStream(io_bytes(
            data[ci.chunk_start_offset + 9:ci.chunk_start_offset + ci.chunk_length])))
        assert chunk.compression == '' and zlib.crc32(chunk.data) == chunk.uncompressed_crc
        records, off = {}, 0
        while off < len(chunk.data):
            op, ln = layout._REC_HEAD.unpack_from(chunk.data, off)
            if op == 0x05:
                cid, _seq, t, _pt = layout._MSG_HEAD.unpack_from(chunk.data, off + 9)
                records[off] = (cid, t)
            off += 9 + ln
        listed = {}
        pos = ci.chunk_start_offset + ci.chunk_length
        assert min(ci.message_index_offsets.values()) == pos
        for cid, mi_off in ci.message_index_offsets.items():
            assert data[mi_off] == 0x07
            (ln,) = layout._U64.unpack_from(data, mi_off + 1)
            mi = MessageIndex.read(ReadDataStream(io_bytes(data[mi_off + 9:mi_off + 9 + ln])))
            assert mi.channel_id == cid and mi.records
            for t, o in mi.records:
                listed[o] = (cid, t)
            pos += 9 + ln
        assert pos - (ci.chunk_start_offset + ci.chunk_length) == ci.message_index_length
        assert listed == records
        times = [t for _, t in records.values()]
        assert (ci.message_start_time, ci.message_end_time) == (min(times), max(times))
        counts[ci.chunk_start_offset] = len(records)
    return counts


def io_bytes(b):
    import io
    return io.BytesIO(b)


@pytest.mark.slow
def test_fast_path_round_trip_statistics_message_indexes_and_recovery(tmp_path):
    np = pytest.importorskip('numpy')
    from mcap.reader import NonSeekingReader
    ops = _ops_mixed(np.random.default_rng(5), 8192, n_rows=2000)
    expected = _expected_messages(ops)
    bag = tmp_path / 'fast'
    with B.BagWriter(bag, chunk_size=8192) as w:
        _apply(w, ops)
        assert w.message_count == len(expected)
    path = bag / 'fast_0.mcap'
    with open(path, 'rb') as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        got = [(c.topic, m.log_time, m.publish_time, m.data)
               for _, c, m in reader.iter_messages(log_time_order=False)]
        assert got == expected
        st = summary.statistics
        assert st.message_count == len(expected)
        by_topic = {c.topic: st.channel_message_counts.get(c.id, 0)
                    for c in summary.channels.values()}
        assert by_topic == {tp: sum(1 for e in expected if e[0] == tp) for tp in by_topic}
        assert st.message_start_time == min(e[1] for e in expected)
        assert st.message_end_time == max(e[1] for e in expected)
        assert st.chunk_count == len(summary.chunk_indexes) > 10
        # indexed reads: topic filter and time range use the chunk indexes
        t0, t1 = expected[400][1], expected[1500][1]
        sub = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(
            topics=['/cavity/detuning'], starting_at=t0, ending_before=t1)]
        assert sub == [(e[0], e[1], e[3]) for e in expected
                       if e[0] == '/cavity/detuning' and t0 <= e[1] < t1]
        dec = [d for _, c, m, d in reader.iter_decoded_messages(topics='/cavity/detuning')]
        assert dec[-1].header.frame_id == 'detuning' and dec[-1].vector.z == 1.0
    with open(path, 'rb') as f:          # linear read: chunk CRCs checked on the way
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) \
            == len(expected)
    per_chunk = _message_index_check(path)
    assert len(per_chunk) == st.chunk_count and sum(per_chunk.values()) == len(expected)
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['message_count'] == st.message_count
    assert meta['starting_time']['nanoseconds_since_epoch'] == st.message_start_time

    # Truncated in the middle of chunk k: recover keeps the messages of chunks 0..k-1.
    chunks = _chunk_indexes(path)
    k = len(chunks) // 2
    cut = chunks[k].chunk_start_offset + chunks[k].chunk_length // 2
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'broken_0.mcap').write_bytes(path.read_bytes()[:cut])
    n_complete = sum(per_chunk[c.chunk_start_offset] for c in chunks[:k])
    report = B.recover_bag(broken, tmp_path / 'rec')
    assert report['truncated'] and report['chunks'] == k
    assert report['messages'] == n_complete
    rec = [(tp, t, d) for tp, _, t, d in B.read_raw_messages(tmp_path / 'rec')]
    written_first = [(e[0], e[1], e[3]) for e in expected[:n_complete]]
    assert sorted(rec, key=lambda r: r[1]) == sorted(written_first, key=lambda r: r[1])
    assert sum(_message_index_check(tmp_path / 'rec' / 'rec_0.mcap').values()) == n_complete


def test_write_many_and_write_table_equal_single_writes(tmp_path):
    np = pytest.importorskip('numpy')
    rng = np.random.default_rng(11)
    n = 1500
    t = np.cumsum(rng.integers(0, 2000, n)).astype(np.int64)
    sec, nsec = np.divmod(t, 1_000_000_000)
    a = cdr.encode_vector3_stamped_array(sec, nsec, 'probe', rng.normal(size=n), 0.0, 2.0)
    c_mask = rng.random(n) < 0.1
    c = cdr.encode_clock_array(sec[c_mask], nsec[c_mask])
    c_full = cdr.encode_clock_array(sec, nsec)
    bags = {}
    for how in ('write', 'many', 'table', 'table_full_payload'):
        d = tmp_path / how / 'same'
        with B.BagWriter(d, chunk_size=2048) as w:
            w.add_topic('/p', B.VECTOR3_STAMPED)
            w.add_topic('/c', B.CLOCK_TYPE)
            if how == 'write':
                ci = 0
                for i in range(n):
                    w.write('/p', bytes(a[i]), int(t[i]))
                    if c_mask[i]:
                        w.write('/c', bytes(c[ci]), int(t[i]))
                        ci += 1
            elif how == 'many':
                topics, datas, times = [], [], []
                ci = 0
                for i in range(n):
                    topics.append(1)
                    datas.append(bytes(a[i]))
                    times.append(t[i])                     # numpy ints are accepted
                    if c_mask[i]:
                        topics.append('/c')
                        datas.append(bytes(c[ci]))
                        times.append(t[i])
                        ci += 1
                w.write_many(topics, datas, times)
            elif how == 'table':
                assert w.write_table(['/p', '/c'], [a, c], t, [None, c_mask]) == n + len(c)
            else:
                w.write_table(['/p', 2], [a, c_full], t, [np.ones(n, bool), c_mask])
        bags[how] = (d / 'same_0.mcap').read_bytes()
    assert bags['many'] == bags['write']
    assert bags['table'] == bags['write']
    assert bags['table_full_payload'] == bags['write']


def test_batch_write_errors(tmp_path):
    np = pytest.importorskip('numpy')
    w = B.BagWriter(tmp_path / 'e')
    w.add_topic('/c', B.CLOCK_TYPE)
    good = cdr.encode_clock_array([0, 0], [1, 2])
    with pytest.raises(B.BagError, match='was not added'):
        w.write_many('/nope', [b'x'], [1])
    with pytest.raises(B.BagError, match='was not added'):
        w.write_many([1, 7], [b'x', b'y'], [1, 2])
    with pytest.raises(B.BagError, match=r'integers.*message 1'):
        w.write_many('/c', [b'x', b'y'], [1, 2.5])
    with pytest.raises(B.BagError, match=r'\[0, 2\*\*64\).*message 0'):
        w.write_many('/c', [b'x'], [-1])
    with pytest.raises(B.BagError, match=r'bytes.*message 0'):
        w.write_many('/c', ['text'], [1])
    with pytest.raises(B.BagError, match='2 payloads, 1 log times'):
        w.write_many('/c', [b'x', b'y'], [1])
    with pytest.raises(B.BagError, match='was not added'):
        w.write_table(['/nope'], [good], [1, 2])
    with pytest.raises(B.BagError, match='uint8 array of shape'):
        w.write_table(['/c'], [good.astype(np.int16)], [1, 2])
    with pytest.raises(B.BagError, match='uint8 array of shape'):
        w.write_table(['/c'], [good], [1, 2, 3])
    with pytest.raises(B.BagError, match='integers'):
        w.write_table(['/c'], [good], [1.0, 2.0])
    with pytest.raises(B.BagError, match=r'\[0, 2\*\*64\)'):
        w.write_table(['/c'], [good], [1, -2])
    with pytest.raises(B.BagError, match='presence column 0'):
        w.write_table(['/c'], [good], [1, 2], [np.ones(3, bool)])
    assert w.message_count == 0          # nothing of a rejected batch was written
    w.write_many('/c', [bytearray(b'\x00\x01\x00\x00' + bytes(8))], [np.uint64(3)])
    w.write('/c', B.encode_clock(0, 4), np.int64(4))
    assert w.write_table(['/c'], [good], [5, 6], [np.zeros(2, bool)]) == 0
    assert w.write_table(['/c'], [good[:0]], np.zeros(0, np.int64)) == 0
    w.close()
    for call in (lambda: w.write_many('/c', [b'x'], [1]),
                 lambda: w.write_table(['/c'], [good], [1, 2])):
        with pytest.raises(B.BagError, match='closed'):
            call()
    info = B.bag_info(tmp_path / 'e')
    assert info['message_count'] == 2 and (info['start_ns'], info['end_ns']) == (3, 4)


def test_array_encoders_equal_the_scalar_encoders():
    np = pytest.importorskip('numpy')
    for sec, nsec, fid, x, y, z in V3S_CASES:
        rows = cdr.encode_vector3_stamped_array([sec, 0], [nsec, 1], fid, [x, 1.5], y, z)
        assert rows.dtype == np.uint8 and rows.shape[0] == 2
        assert bytes(rows[0]) == B.encode_vector3_stamped(sec, nsec, fid, x, y, z)
        assert bytes(rows[1]) == B.encode_vector3_stamped(0, 1, fid, 1.5, y, z)
    secs, nsecs = zip(*CLOCK_CASES)
    rows = cdr.encode_clock_array(np.array(secs), np.array(nsecs, dtype=np.uint64))
    assert [bytes(r) for r in rows] == [B.encode_clock(s, ns) for s, ns in CLOCK_CASES]
    with pytest.raises(ValueError, match='sec out of range'):
        cdr.encode_clock_array([2 ** 31], [0])
    with pytest.raises(ValueError, match='nanosec out of range'):
        cdr.encode_vector3_stamped_array([0], [-1], 'f', 0.0, 0.0, 0.0)
    with pytest.raises(TypeError, match='integers'):
        cdr.encode_clock_array([0.5], [0])
    with pytest.raises(TypeError, match='real numbers'):
        cdr.encode_vector3_stamped_array([0], [0], 'f', [1j], 0.0, 0.0)


def test_stamp_ns_reads_the_stamp_of_every_stamped_type():
    """One stamp layout for the contract's types: the decoders' stamps, as integer ns."""
    for sec, nsec, fid, x, y, z in V3S_CASES:
        data = B.encode_vector3_stamped(sec, nsec, fid, x, y, z)
        m = cdr.decode_vector3_stamped(data)
        assert cdr.stamp_ns(data) == m.sec * 1_000_000_000 + m.nanosec
    for sec, nsec in CLOCK_CASES:
        s2, n2 = cdr.decode_clock(B.encode_clock(sec, nsec))
        assert cdr.stamp_ns(B.encode_clock(sec, nsec)) == s2 * 1_000_000_000 + n2
    with pytest.raises(struct.error):
        cdr.stamp_ns(b'\x00\x01\x00\x00\x01')


def _write_block_reference(sink, ser, k0):
    """BagSink.write_block as it was: one BagWriter.write per message (the contract topics
    carry the measured signals, the truth topics the plant's)."""
    import virtual_cavity.lockstep.topics as T
    w, enc, d = sink.writer.write, B.encode_vector3_stamped, ser.data
    probe, fwd, refl, drive = (d['probe_measured'].tolist(), d['forward_measured'].tolist(),
                               d['reflected_measured'].tolist(), d['drive'].tolist())
    tprobe, tfwd = d['probe'].tolist(), d['forward'].tolist()
    det, hb, lor, mic, pz, pv = (d['detuning_estimate_hz'].tolist(),
                                 d['half_bandwidth_estimate_hz'].tolist(),
                                 d['lorentz_hz'].tolist(), d['microphonics_hz'].tolist(),
                                 d['piezo_hz'].tolist(), d['piezo_v'].tolist())
    truth = T.TRUTH_PROBE in sink.topics
    for i in range(len(probe)):
        k = k0 + i
        t = k * sink.dt_ns
        sec, nsec = divmod(t, 1_000_000_000)
        w(T.PROBE, enc(sec, nsec, 'probe', probe[i].real, probe[i].imag, 0.0), t)
        w(T.DETUNING, enc(sec, nsec, 'detuning', det[i], hb[i], 0.0), t)
        w(T.FORWARD, enc(sec, nsec, 'forward', fwd[i].real, fwd[i].imag, 0.0), t)
        w(T.REFLECTED, enc(sec, nsec, 'reflected', refl[i].real, refl[i].imag, 0.0), t)
        w(T.DETUNING_PARTS, enc(sec, nsec, 'detuning_parts', lor[i], mic[i], pz[i]), t)
        if truth:
            w(T.TRUTH_PROBE, enc(sec, nsec, 'truth_probe', tprobe[i].real, tprobe[i].imag,
                                 0.0), t)
            w(T.TRUTH_FORWARD, enc(sec, nsec, 'truth_forward', tfwd[i].real, tfwd[i].imag,
                                   0.0), t)
        w(T.DRIVE, enc(sec, nsec, 'drive', drive[i].real, drive[i].imag, 0.0), t)
        if k % sink.div == 0:
            w(T.PIEZO, enc(sec, nsec, 'piezo', pv[i], 0.0, 0.0), t)
            sink.counts[T.PIEZO] += 1
        if sink.clock_every and k % sink.clock_every == 0:
            w(T.CLOCK, B.encode_clock(sec, nsec), t)
            sink.counts[T.CLOCK] += 1
    for topic in (T.PROBE, T.DETUNING, T.FORWARD, T.REFLECTED, T.DETUNING_PARTS, T.DRIVE) + \
            ((T.TRUTH_PROBE, T.TRUTH_FORWARD) if truth else ()):
        sink.counts[topic] += len(probe)


@pytest.mark.slow
@pytest.mark.parametrize('div, clock_every', [(1, 100), (3, 7), (2, 0)])
def test_bag_sink_write_block_writes_the_bytes_of_one_write_per_message(tmp_path, div,
                                                                         clock_every):
    np = pytest.importorskip('numpy')
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.recording import BagSink
    from virtual_cavity.sim.series import Series
    sc = load_scenario(5)
    rng = np.random.default_rng(div)
    n = 2500
    ser = Series.empty(n, sc.plant.ts_s)
    for key, v in ser.data.items():
        v[:] = rng.normal(size=n) * 1e3 if v.dtype.kind == 'f' else \
            rng.normal(size=n) + 1j * rng.normal(size=n)
    ser.data['detuning_estimate_hz'][5] = -0.0
    out = {}
    for how in ('reference', 'write_block'):
        sink = BagSink(tmp_path / how / 'run', sc, clock_every=clock_every)
        sink.div = div
        k0 = 0
        for m in (1, 99, 1000, 0, 1400):                # block boundaries off the periods
            blk = Series(ser.ts_s, {key: v[k0:k0 + m] for key, v in ser.data.items()})
            if how == 'reference':
                _write_block_reference(sink, blk, k0 + 17)
            else:
                sink.write_block(blk, k0 + 17)
            k0 += m
        sink.close('completed')
        out[how] = ((tmp_path / how / 'run' / 'run_0.mcap').read_bytes(),
                    (tmp_path / how / 'run' / 'metadata.yaml').read_text(), dict(sink.counts))
    assert out['write_block'] == out['reference']


@pytest.mark.slow
def test_vcav_run_bag_options_compression_and_control_topics(tmp_path, capsys):
    """--bag-compression zstd --bag-topics control: a zstd-chunked bag of the control topics
    only, whose values are the run's own (bit for bit) and which `vcav report` reads (the
    forward power unknown, not 0)."""
    np = pytest.importorskip('numpy')
    import json
    from virtual_cavity.cli import main as vcav
    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.sim.recording import series_from_bag
    bag_info = B.bag_info
    out = tmp_path / 'run'
    assert vcav(['run', '5', '--engine', 'inprocess', '--duration', '0.05', '--out', str(out),
                 '--quiet', '--no-figures', '--no-open-loop', '--bag-compression', 'zstd',
                 '--bag-topics', 'control']) == 0
    info = bag_info(out / 'bag')
    assert list(info['topics']) == [T.PROBE, T.DETUNING, T.DRIVE, T.PIEZO, T.CLOCK, T.STATUS]
    with open(next((out / 'bag').glob('*.mcap')), 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert chunks and {c.compression for c in chunks} == {'zstd'}
    assert all(c.compressed_size < c.uncompressed_size / 2 for c in chunks)
    ser, ref = series_from_bag(out / 'bag'), np.load(out / 'series.npz')
    for key in ('probe_measured', 'drive', 'detuning_estimate_hz', 'piezo_v'):
        assert np.array_equal(ser.data[key], ref[key]), key
    # no truth topics: the truth is unknown (NaN), not the measurement
    assert np.all(np.isnan(ser.probe)) and np.all(np.isnan(ser.detuning_hz))
    assert np.all(np.isnan(ser.forward_measured)) and np.all(np.isnan(ser.lorentz_hz))
    capsys.readouterr()
    assert vcav(['report', str(out / 'bag'), '--no-figures']) == 0
    doc = json.loads((out / 'report' / 'metrics.json').read_text())
    assert 'forward_power_peak_w' not in doc['metrics']
    assert doc['metrics']['detuning_rms_hz'] > 0


def test_a_second_storage_file_added_to_a_bag_reads_as_one_bag(tmp_path):
    from virtual_cavity.storage.merge import add_storage_file
    from virtual_cavity.storage.bag import BagError, BagWriter, bag_info, read_raw_messages
    from virtual_cavity.wire.cdr import encode_vector3_stamped
    v3 = 'geometry_msgs/msg/Vector3Stamped'
    with BagWriter(tmp_path / 'bag') as w:
        w.add_topic('/a', v3)
        for k in range(5):
            w.write('/a', encode_vector3_stamped(0, k * 10, 'a', k, 0, 0), k * 10)
    with BagWriter(tmp_path / 'x') as w:
        w.add_topic('/extra', v3)
        for k in range(3):
            w.write('/extra', encode_vector3_stamped(0, 7 + k * 20, 'e', k, 0, 0), 7 + k * 20)
    moved = add_storage_file(tmp_path / 'bag', tmp_path / 'x')
    assert moved.name == 'bag_1.mcap' and not (tmp_path / 'x').exists()
    info = bag_info(tmp_path / 'bag')
    assert info['relative_file_paths'] == ['bag_0.mcap', 'bag_1.mcap']
    assert {t: v['count'] for t, v in info['topics'].items()} == {'/a': 5, '/extra': 3}
    assert info['message_count'] == 8 and info['start_ns'] == 0 and info['end_ns'] == 47
    meta = (tmp_path / 'bag' / 'metadata.yaml').read_text()
    assert 'message_count: 8' in meta and 'nanoseconds: 47' in meta
    assert sorted(t for _, _, t, _ in read_raw_messages(tmp_path / 'bag')) == \
        sorted([0, 10, 20, 30, 40, 7, 27, 47])
    # a topic with two types, or an unfinished bag, is refused naming the bag
    with BagWriter(tmp_path / 'y') as w:
        w.add_topic('/a', 'std_msgs/msg/String')
    with pytest.raises(BagError, match='y.*topic /a'):
        add_storage_file(tmp_path / 'bag', tmp_path / 'y')
    (tmp_path / 'z').mkdir()
    with pytest.raises(BagError, match='z.*not finalised'):
        add_storage_file(tmp_path / 'bag', tmp_path / 'z')


def test_status_strings_are_encoded_as_rclpy_does():
    """std_msgs/String (/cavity/status, the events) encoded as rclpy's serialize_message."""
    from virtual_cavity.wire.cdr import decode_string, encode_string

    serialization = pytest.importorskip('rclpy.serialization')
    from std_msgs.msg import String
    for text in ('running', 'finished unstable: |V| above 3 x the set point at t = 0.1 s', ''):
        assert encode_string(text) == bytes(serialization.serialize_message(String(data=text)))
        assert decode_string(encode_string(text)) == text


@pytest.mark.slow
def test_the_bag_records_cavity_status_as_the_time_master_publishes_it(tmp_path):
    """/cavity/status (the topic contract, docs/distributed.md) in the bag: 'running' at t = 0 before the first step's
    messages, 'finished <status>[: <reason>]' (the run_status record's) at the last step, after
    its messages."""
    from virtual_cavity.lockstep import topics as T
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.sim.recording import BagSink
    from virtual_cavity.wire.cdr import decode_string

    for name, over, want in (('ok', {}, 'finished completed'),
                             ('bad', {'llrf_node.kp': 1e-3}, 'finished unstable: ')):
        s2 = load_scenario(1, over)
        sink = BagSink(tmp_path / name, s2, 'inprocess')
        ref = run_inprocess(s2, 0.01, sinks=[sink])
        sink.close(ref.status, ref.reason, ref.stopped_at_s)
        msgs = list(B.read_raw_messages(tmp_path / name))
        status = [(t, decode_string(raw)) for topic, _typ, t, raw in msgs if topic == T.STATUS]
        n = len(ref.series)
        assert status[0] == (0, 'running') and msgs[0][0] == T.STATUS
        assert status[1][0] == (n - 1) * 10_000 and msgs[-1][0] == T.STATUS
        assert status[1][1].startswith(want) and len(status) == 2, status
        st = B.bag_info(tmp_path / name)['metadata']['run_status']
        assert status[1][1] == T.finished_text(st['status'], st['reason'])
        assert B.bag_info(tmp_path / name)['topics'][T.STATUS]['type'] == 'std_msgs/msg/String'

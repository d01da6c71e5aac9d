"""Tests of virtual_cavity.bag (rosbag2-compatible MCAP bags) and virtual_cavity.msgdefs."""
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory

from virtual_cavity import bag as B
from virtual_cavity import msgdefs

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
        w.add_topic('/clock', B.CLOCK)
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
        'type_description_hash': msgdefs.type_description_hash(B.CLOCK)}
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
        w.add_topic('/clock', B.CLOCK)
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
    clock = msgdefs.full_definition(B.CLOCK).split(sep)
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


@pytest.mark.parametrize('cut', ['mid_chunk', 'chunk_boundary', 'in_summary'])
def test_truncated_file_raises_and_recover_keeps_complete_chunks(tmp_path, cut):
    bag = tmp_path / 'full'
    n = 3000
    with B.BagWriter(bag, metadata={'who': 'test'}, chunk_size=4096) as w:
        w.add_topic('/clock', B.CLOCK)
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
    assert schema.data.decode() == msgdefs.full_definition(B.CLOCK)


_KILL_SCRIPT = textwrap.dedent('''
    import os, signal, sys
    from virtual_cavity import bag as B
    assert 'rclpy' not in sys.modules, 'bag must not import rclpy'
    w = B.BagWriter(sys.argv[1], metadata={'engine': 'inprocess'}, chunk_size=4096)
    w.add_topic('/clock', B.CLOCK)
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
    w.add_topic('/clock', B.CLOCK)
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
    w.add_topic('/clock', B.CLOCK)
    assert w.add_topic('/clock', 'rosgraph_msgs/Clock') == w.add_topic('/clock', B.CLOCK)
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
        w.add_topic('/y', B.CLOCK, 'history: [')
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
# Write rate
# ------------------------------------------------------------------------------------------
def test_write_rate_100_byte_payloads(tmp_path):
    payload = b'\x00\x01\x00\x00' + bytes(96)
    topics = [f'/t{i}' for i in range(7)]
    best = 0.0
    for trial in range(3):
        with B.BagWriter(tmp_path / f'rate{trial}') as w:
            for t in topics:
                w.add_topic(t, B.VECTOR3_STAMPED)
            write = w.write
            n = 70_000
            t0 = time.perf_counter()
            for i in range(n // 7):
                for t in topics:
                    write(t, payload, i)
            best = max(best, n / (time.perf_counter() - t0))
        shutil.rmtree(tmp_path / f'rate{trial}')
    print(f'BagWriter.write, 100-byte payloads: {best:,.0f} msg/s')
    assert best > 100_000

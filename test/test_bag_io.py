"""rosbag2 Imu read/write against rosbags' own Reader, Writer and generic (de)serializer.

Values are compared exactly: the bag layer only copies IEEE doubles and int64 stamps.
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.errors import UserError
from virtual_gyro.io.bag import list_imu_topics, read_imu_bag, read_vector3_bag, write_imu_bag

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
IMU = 'sensor_msgs/msg/Imu'
V3S = 'geometry_msgs/msg/Vector3Stamped'
FIELDS = ('stamp_ns', 'recv_ns', 'gyro', 'accel', 'orientation', 'orientation_cov', 'gyro_cov', 'accel_cov')
T0 = 1_700_000_000_000_000_000


def make_series(rng, topic: str, frame: str, n: int, rate: float = 100.0, offset_ns: int = 0) -> ImuSeries:
    stamp = T0 + offset_ns + np.round(np.arange(n) * 1e9 / rate).astype(np.int64)
    ocov = rng.normal(size=(n, 9))
    ocov[:, 0] = -1.0
    return ImuSeries(topic=topic, frame_id=frame, stamp_ns=stamp, gyro=rng.normal(size=(n, 3)),
                     accel=rng.normal(size=(n, 3)), recv_ns=stamp + rng.integers(0, 3_000_000, n),
                     orientation=rng.normal(size=(n, 4)), orientation_cov=ocov,
                     gyro_cov=rng.normal(size=(n, 9)), accel_cov=rng.normal(size=(n, 9)))


def assert_same(got: ImuSeries, want: ImuSeries) -> None:
    assert got.topic == want.topic and got.frame_id == want.frame_id and len(got) == len(want)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f'{want.topic} {f}')


def to_msg(s: ImuSeries, i: int, frame: str | None = None):
    sec, nsec = divmod(int(s.stamp_ns[i]), 1_000_000_000)
    v3, q = T['geometry_msgs/msg/Vector3'], T['geometry_msgs/msg/Quaternion']
    stamp = T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)
    header = T['std_msgs/msg/Header'](stamp=stamp, frame_id=s.frame_id if frame is None else frame)
    return T[IMU](header=header,
                  orientation=q(*s.orientation[i]), orientation_covariance=s.orientation_cov[i],
                  angular_velocity=v3(*s.gyro[i]), angular_velocity_covariance=s.gyro_cov[i],
                  linear_acceleration=v3(*s.accel[i]), linear_acceleration_covariance=s.accel_cov[i])


def rosbags_messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log time, message)] in rosbags' reading order."""
    out: dict[str, list] = {}
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, TS.deserialize_cdr(raw, conn.msgtype)))
    return out


def assert_matches_msgs(s: ImuSeries, pairs: list[tuple[int, object]]) -> None:
    assert len(s) == len(pairs)
    for i, (t, m) in enumerate(pairs):
        st = m.header.stamp
        assert s.recv_ns[i] == t and s.stamp_ns[i] == st.sec * 1_000_000_000 + st.nanosec
        assert (s.frame_ids[i] if s.frame_ids is not None else s.frame_id) == m.header.frame_id
        w, a, o = m.angular_velocity, m.linear_acceleration, m.orientation
        assert s.gyro[i].tolist() == [w.x, w.y, w.z] and s.accel[i].tolist() == [a.x, a.y, a.z]
        assert s.orientation[i].tolist() == [o.x, o.y, o.z, o.w]
        np.testing.assert_array_equal(s.gyro_cov[i], m.angular_velocity_covariance)
        np.testing.assert_array_equal(s.accel_cov[i], m.linear_acceleration_covariance)
        np.testing.assert_array_equal(s.orientation_cov[i], m.orientation_covariance)


@pytest.fixture(scope='module')
def arrays():
    """Three Imu topics (frame lengths 0, 4, 9: three record sizes interleaved), one Vector3 topic."""
    rng = np.random.default_rng(42)
    imu = [make_series(rng, '/imu0/data', 'imu0', 700),
           make_series(rng, '/a/imu', '', 450, rate=64.0, offset_ns=3_000),
           make_series(rng, '/imu2/data', 'imu2_link', 300, rate=50.0, offset_ns=-7_000)]
    vec = Vector3Series(topic='/truth/bias', frame_id='base_link', stamp_ns=T0 + np.arange(100) * 70_000_000,
                        vector=rng.normal(size=(100, 3)))
    return imu, vec


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip_and_rosbags_agree(tmp_path, arrays, storage) -> None:
    imu, vec = arrays
    bag = tmp_path / 'out'
    write_imu_bag(bag, imu, vectors=[vec], storage=storage, chunk_bytes=8192)  # many small chunks
    ext = 'mcap' if storage == 'mcap' else 'db3'
    assert sorted(p.name for p in bag.iterdir()) == ['metadata.yaml', f'out_0.{ext}']
    assert list_imu_topics(bag) == {'/a/imu': 450, '/imu0/data': 700, '/imu2/data': 300}
    got = read_imu_bag(bag)
    assert list(got) == ['/a/imu', '/imu0/data', '/imu2/data']
    for s in imu:
        assert_same(got[s.topic], s)
    v = read_vector3_bag(bag)['/truth/bias']
    np.testing.assert_array_equal(v.vector, vec.vector)
    np.testing.assert_array_equal(v.stamp_ns, vec.stamp_ns)
    assert v.frame_id == 'base_link'
    # rosbags reads every message back, interleaved in log-time order
    with Reader(bag) as r:
        assert {c.topic: (c.msgtype, c.msgcount) for c in r.connections} == {
            **{s.topic: (IMU, len(s)) for s in imu}, '/truth/bias': (V3S, 100)}
        times = [t for _c, t, _raw in r.messages()]
    assert len(times) == 1550 and np.all(np.diff(times) >= 0)
    msgs = rosbags_messages(bag)
    for s in imu:
        assert_matches_msgs(s, msgs[s.topic])
    assert_fields_subset(bag, got)
    if storage == 'mcap':
        check_with_mcap_library(bag / 'out_0.mcap', {s.topic: len(s) for s in imu} | {'/truth/bias': 100})


def check_with_mcap_library(f: Path, counts: dict[str, int]) -> None:
    """The `mcap` package (an independent reader) accepts the file: records, CRCs, summary, indexes."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    kinds: dict[str, int] = {}
    with open(f, 'rb') as fh:
        for rec in StreamReader(fh, skip_magic=False, validate_crcs=True).records:
            kinds[type(rec).__name__] = kinds.get(type(rec).__name__, 0) + 1
    assert kinds['Message'] == sum(counts.values()) and kinds['Footer'] == 1
    assert kinds['ChunkIndex'] > 1 and kinds['MessageIndex'] >= kinds['ChunkIndex']
    with open(f, 'rb') as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        assert summary.statistics.message_count == sum(counts.values())
        stats = summary.statistics.channel_message_counts
        assert {c.topic: stats[c.id] for c in summary.channels.values()} == counts
        assert {s.name for s in summary.schemas.values()} == {IMU, V3S}
        seen: dict[str, int] = {}
        for _schema, channel, message in r.iter_messages(log_time_order=True):
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            assert message.sequence == seen[channel.topic] - 1
        assert seen == counts
        assert [m.name for m in r.iter_metadata()] == ['rosbag2']


@pytest.mark.parametrize('variant', ['mcap-zstd', 'mcap-plain', 'mcap-file-zstd', 'mcap-message-zstd',
                                     'sqlite3', 'sqlite3-message-zstd'])
def test_reads_bags_written_by_rosbags(tmp_path, variant) -> None:
    """rosbags' Writer: big- and little-endian payloads, a topic whose frame_id varies, log times
    written out of order (the reader returns log order)."""
    rng = np.random.default_rng(len(variant))
    storage, _, comp = variant.partition('-')
    bag = tmp_path / 'rb'
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    w = Writer(bag, version=9, storage_plugin=plugin)
    modes = {'zstd': CompressionMode.STORAGE, 'file-zstd': CompressionMode.FILE,
             'message-zstd': CompressionMode.MESSAGE}
    if comp in modes:
        w.set_compression(modes[comp], CompressionFormat.ZSTD)
    series = [make_series(rng, '/imu0/data', 'imu0', 120), make_series(rng, '/imu1/data', 'x', 80),
              make_series(rng, '/imu2/data', 'varies', 60)]
    frames = {'/imu2/data': ['', 'a', 'abcdefg', 'abcdefgh', 'imu2'] * 12}
    expected = {}
    with w:
        for k, s in enumerate(series):
            conn = w.add_connection(s.topic, IMU, typestore=TS)
            order = rng.permutation(len(s)) if k == 0 else np.arange(len(s))
            for i in order.tolist():
                fr = frames[s.topic][i] if s.topic in frames else None
                raw = TS.serialize_cdr(to_msg(s, i, fr), IMU, little_endian=bool((i + k) % 3))
                w.write(conn, int(s.recv_ns[i]), raw)
            expected[s.topic] = s
        other = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=TS)
        w.write(other, T0, TS.serialize_cdr(T['std_msgs/msg/String'](data='hi'), 'std_msgs/msg/String'))
    assert list_imu_topics(bag) == {'/imu0/data': 120, '/imu1/data': 80, '/imu2/data': 60}
    got = read_imu_bag(bag)
    for s in series:
        g = got[s.topic]
        order = np.argsort(s.recv_ns, kind='stable')  # log order
        np.testing.assert_array_equal(g.recv_ns, s.recv_ns[order])
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(g, f), getattr(s, f)[order], err_msg=f'{s.topic} {f}')
    assert got['/imu0/data'].frame_id == 'imu0' and got['/imu0/data'].frame_ids is None
    g2 = got['/imu2/data']
    assert g2.frame_ids == [frames['/imu2/data'][i] for i in np.argsort(series[2].recv_ns, kind='stable')]
    msgs = rosbags_messages(bag)
    for topic in got:
        pairs = sorted(msgs[topic], key=lambda p: p[0])
        assert_matches_msgs(got[topic], pairs)
    assert_fields_subset(bag, got)


def assert_fields_subset(bag: Path, full: dict[str, ImuSeries]) -> None:
    """``fields=('stamp', 'gyro', 'accel')`` reads those exactly; the rest are the REP 145 defaults."""
    lean = read_imu_bag(bag, fields=('stamp', 'gyro', 'accel'))
    assert list(lean) == list(full)
    for topic, g in lean.items():
        f = full[topic]
        for name in ('stamp_ns', 'recv_ns', 'gyro', 'accel'):
            np.testing.assert_array_equal(getattr(g, name), getattr(f, name), err_msg=f'{topic} {name}')
        assert g.frame_id == f.frame_id and g.frame_ids == f.frame_ids
        assert g.orientation.shape == (len(g), 4) and not g.orientation.flags.writeable
        assert (g.orientation == [0, 0, 0, 1]).all() and (g.orientation_cov[:, 0] == -1).all()
        assert (g.orientation_cov[:, 1:] == 0).all() and (g.gyro_cov == 0).all() and (g.accel_cov == 0).all()
    one = read_imu_bag(bag, fields=('gyro_cov',))
    for topic, g in one.items():
        np.testing.assert_array_equal(g.gyro_cov, full[topic].gyro_cov)
        assert (g.accel_cov == 0).all()
    with pytest.raises(ValueError, match='velocity'):
        read_imu_bag(bag, fields=('velocity',))


def _split_bag(tmp_path: Path, imu: list[ImuSeries], storage: str) -> tuple[Path, list[ImuSeries]]:
    """A rosbag2 directory whose messages are spread over two storage files (as after a split)."""
    cut = [len(s) // 2 for s in imu]
    first = [s.slice(slice(0, c)) for s, c in zip(imu, cut, strict=True)]
    second = [s.slice(slice(c, None)) for s, c in zip(imu, cut, strict=True)]
    for part, name in ((first, 'p0'), (second, 'p1')):
        write_imu_bag(tmp_path / name, part, storage=storage)
    ext = 'mcap' if storage == 'mcap' else 'db3'
    bag = tmp_path / 'split'
    bag.mkdir()
    shutil.copy(tmp_path / 'p0' / f'p0_0.{ext}', bag / f'split_0.{ext}')
    shutil.copy(tmp_path / 'p1' / f'p1_0.{ext}', bag / f'split_1.{ext}')
    meta = yaml.safe_load((tmp_path / 'p0' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    info['relative_file_paths'] = [f'split_0.{ext}', f'split_1.{ext}']
    info['files'] = [dict(info['files'][0], path=f'split_{i}.{ext}') for i in range(2)]
    for t in info['topics_with_message_count']:
        t['message_count'] = next(len(s) for s in imu if s.topic == t['topic_metadata']['name'])
    info['message_count'] = sum(len(s) for s in imu)
    (bag / 'metadata.yaml').write_text(yaml.safe_dump(meta))
    return bag, imu


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_of_several_files(tmp_path, arrays, storage) -> None:
    bag, imu = _split_bag(tmp_path, arrays[0], storage)
    assert list_imu_topics(bag) == {s.topic: len(s) for s in sorted(imu, key=lambda s: s.topic)}
    got = read_imu_bag(bag)
    for s in imu:
        assert_same(got[s.topic], s)
    with Reader(bag) as r:
        assert sum(1 for _ in r.messages()) == sum(len(s) for s in imu)


def test_single_storage_files_and_selection(tmp_path, arrays) -> None:
    imu, _ = arrays
    write_imu_bag(tmp_path / 'm', imu)
    write_imu_bag(tmp_path / 's', imu, storage='sqlite3')
    for f in (tmp_path / 'm' / 'm_0.mcap', tmp_path / 's' / 's_0.db3'):
        got = read_imu_bag(f, ['/imu2/data', '/imu0/data'])
        assert list(got) == ['/imu2/data', '/imu0/data']  # the order asked for
        assert_same(got['/imu0/data'], imu[0])
        # header-stamp window [start, end): 100 Hz, so 1.0 s to 2.0 s holds messages 100..199
        win = read_imu_bag(f, ['/imu0/data'], start_ns=T0 + 10**9, end_ns=T0 + 2 * 10**9)['/imu0/data']
        assert_same(win, imu[0].slice(slice(100, 200)))


def test_mcap_without_summary_is_scanned(tmp_path, arrays) -> None:
    """A valid MCAP may omit its summary (footer summary_start = 0): records are then scanned."""
    imu, _ = arrays
    write_imu_bag(tmp_path / 'b', imu, chunk_bytes=4096)
    f = tmp_path / 'b' / 'b_0.mcap'
    data = bytearray(f.read_bytes())
    footer = len(data) - 8 - 20
    data[footer:footer + 16] = struct.pack('<QQ', 0, 0)
    g = tmp_path / 'nosummary.mcap'
    g.write_bytes(bytes(data))
    assert list_imu_topics(g) == {s.topic: len(s) for s in sorted(imu, key=lambda s: s.topic)}
    got = read_imu_bag(g)
    for s in imu:
        assert_same(got[s.topic], s)


def test_write_is_atomic_and_replaces(tmp_path, arrays) -> None:
    imu, _ = arrays
    bag = tmp_path / 'b'
    write_imu_bag(bag, imu[:1])
    write_imu_bag(bag, imu[1:])  # overwrite: the old content is gone
    assert list_imu_topics(bag) == {'/a/imu': 450, '/imu2/data': 300}
    bad = imu[1].slice(slice(0, 10))
    bad.gyro = bad.gyro.copy()  # (slice() views the fixture's arrays)
    bad.gyro[3, 1] = np.nan
    with pytest.raises(UserError, match='nan: topic /a/imu.*NaN'):
        write_imu_bag(tmp_path / 'nan', [bad])
    with pytest.raises(UserError, match='does not exist'):
        write_imu_bag(tmp_path / 'no' / 'such' / 'dir', imu)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['b']  # no temporaries left behind


# ------------------------------------------------------------------------------------------- errors
def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert '\n' not in msg
    return msg


def test_missing_and_not_a_bag(tmp_path) -> None:
    with pytest.raises(UserError) as e:
        read_imu_bag(tmp_path / 'nope')
    assert str(tmp_path / 'nope') in _one_line(e)
    (tmp_path / 'empty').mkdir()
    with pytest.raises(UserError, match='not a rosbag2'):
        read_imu_bag(tmp_path / 'empty')
    for name, content in (('garbage.mcap', b'\x00\x01garbage' * 100), ('garbage.db3', b'garbage' * 100),
                          ('notes.txt', b'hello'), ('zero.mcap', b'')):
        f = tmp_path / name
        f.write_bytes(content)
        with pytest.raises(UserError) as e:
            list_imu_topics(f)
        assert str(f) in _one_line(e)


def test_truncated_and_corrupt_mcap(tmp_path, arrays) -> None:
    imu, _ = arrays
    write_imu_bag(tmp_path / 'b', imu, chunk_bytes=8192)
    good = (tmp_path / 'b' / 'b_0.mcap').read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(good[:len(good) // 2])
    with pytest.raises(UserError, match='truncated') as e:
        read_imu_bag(cut)
    assert str(cut) in _one_line(e)
    # a truncated file inside a bag directory: the message names the storage file
    shutil.copy(cut, tmp_path / 'b' / 'b_0.mcap')
    with pytest.raises(UserError, match='b_0.mcap'):
        read_imu_bag(tmp_path / 'b')
    # flipped bytes in the middle of the compressed chunks
    bad = bytearray(good)
    mid = len(bad) // 3
    bad[mid:mid + 64] = bytes(64)
    f = tmp_path / 'flipped.mcap'
    f.write_bytes(bytes(bad))
    with pytest.raises(UserError) as e:
        read_imu_bag(f)
    assert str(f) in _one_line(e)


def test_corrupt_sqlite_and_missing_file(tmp_path, arrays) -> None:
    imu, _ = arrays
    write_imu_bag(tmp_path / 's', imu, storage='sqlite3')
    db = tmp_path / 's' / 's_0.db3'
    data = db.read_bytes()
    db.write_bytes(data[:100] + bytes(len(data) - 100))
    with pytest.raises(UserError) as e:
        read_imu_bag(tmp_path / 's')
    assert 's_0.db3' in _one_line(e)
    db.unlink()
    with pytest.raises(UserError, match='s_0.db3.*missing'):
        read_imu_bag(tmp_path / 's')


def test_no_imu_topics_and_unknown_topic(tmp_path, arrays) -> None:
    imu, vec = arrays
    write_imu_bag(tmp_path / 'v', [], vectors=[vec])
    with pytest.raises(UserError) as e:
        read_imu_bag(tmp_path / 'v')
    msg = _one_line(e)
    assert str(tmp_path / 'v') in msg and 'no sensor_msgs/msg/Imu topics' in msg and '/truth/bias' in msg
    write_imu_bag(tmp_path / 'b', imu, vectors=[vec])
    with pytest.raises(UserError) as e:
        read_imu_bag(tmp_path / 'b', ['/imu0/data', '/imu9/data'])
    msg = _one_line(e)
    assert '/imu9/data' in msg and '/imu0/data, /imu2/data' in msg and str(tmp_path / 'b') in msg
    with pytest.raises(UserError, match='/truth/bias is geometry_msgs/msg/Vector3Stamped'):
        read_imu_bag(tmp_path / 'b', ['/truth/bias'])


def test_undecodable_payload_names_the_file(tmp_path) -> None:
    bag = tmp_path / 'rb'
    s = make_series(np.random.default_rng(0), '/imu0/data', 'imu0', 5)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(s.topic, IMU, typestore=TS)
        for i in range(5):
            raw = bytearray(TS.serialize_cdr(to_msg(s, i), IMU))
            if i == 3:
                raw[12:16] = (1000).to_bytes(4, 'little')  # frame_id length beyond the message
            w.write(conn, int(s.recv_ns[i]), bytes(raw))
    with pytest.raises(UserError) as e:
        read_imu_bag(bag)
    msg = _one_line(e)
    assert 'rb.mcap' in msg and 'sensor_msgs/msg/Imu' in msg


@pytest.mark.parametrize('compression,chunking', [('LZ4', True), ('NONE', True), ('ZSTD', False)],
                         ids=['lz4', 'plain', 'unchunked'])
def test_reads_mcap_from_the_mcap_library(tmp_path, compression, chunking) -> None:
    """An independent MCAP writer (the `mcap` package): lz4/none chunks, or no chunks at all."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    rng = np.random.default_rng(9)
    series = [make_series(rng, '/imu0/data', 'imu0', 400), make_series(rng, '/imu1/data', 'imu1_frame', 250)]
    f = tmp_path / 'lib.mcap'
    with open(f, 'wb') as fh:
        w = McapWriter(fh, chunk_size=4096, compression=getattr(CompressionType, compression),
                       use_chunking=chunking)
        w.start(profile='ros2', library='test')
        sid = w.register_schema(IMU, 'ros2msg', TS.generate_msgdef(IMU, ros_version=2)[0].encode())
        chans = [w.register_channel(s.topic, 'cdr', sid) for s in series]
        merged = sorted((int(s.recv_ns[i]), k, i) for k, s in enumerate(series) for i in range(len(s)))
        for t, k, i in merged:
            raw = bytes(TS.serialize_cdr(to_msg(series[k], i), IMU))
            w.add_message(chans[k], log_time=t, publish_time=t, data=raw)
        w.finish()
    assert list_imu_topics(f) == {'/imu0/data': 400, '/imu1/data': 250}
    got = read_imu_bag(f)
    for s in series:
        assert_same(got[s.topic], s)


@pytest.mark.parametrize('varies', [False, True])
def test_a_chunk_of_alike_topics_decodes_in_one_pass(tmp_path, monkeypatch, varies) -> None:
    """Topics of one record size in one chunk decode in one pass (storage_mcap_reader._decode_chunk,
    imu_cdr.decode_groups), to the values topic by topic gives; a frame_id that varies within a
    topic (same length) sends the chunk topic by topic."""
    from virtual_gyro.io.bag import stream_imu_bag
    from virtual_gyro.io.rosbag2 import storage_mcap_reader as smr
    rng = np.random.default_rng(5)
    imu = [make_series(rng, f'/imu{i}/data', f'imu{i}', 60) for i in (0, 1, 2, 10)]   # 4 and 5 characters
    bag = tmp_path / 'alike'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(s.topic, IMU, typestore=TS) for s in imu]
        for i in range(60):
            for k, (c, s) in enumerate(zip(conns, imu, strict=True)):
                fr = ('imuA', 'imuB')[i % 2] if varies and k == 1 else None
                w.write(c, int(s.stamp_ns[i]) + k, TS.serialize_cdr(to_msg(s, i, fr), IMU))
    one_pass = []
    chunk = smr._decode_chunk
    monkeypatch.setattr(smr, '_decode_chunk', lambda *a: one_pass.append(chunk(*a)) or one_pass[-1])
    got = read_imu_bag(bag)
    streamed = next(iter(stream_imu_bag(bag)))
    assert one_pass and all(ok != varies for ok in one_pass)
    monkeypatch.setattr(smr, '_decode_chunk', lambda *a: False)
    want = read_imu_bag(bag)
    msgs = rosbags_messages(bag)
    for s in imu:
        for g in (got[s.topic], streamed[s.topic]):
            assert_same(g, want[s.topic])
            assert g.frame_ids == want[s.topic].frame_ids
        assert_matches_msgs(want[s.topic], msgs[s.topic])
    assert (want['/imu1/data'].frame_ids is not None) == varies

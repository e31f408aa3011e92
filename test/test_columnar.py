"""The columnar reader: what it reads equals the decoder, and it reads only what it needs.

Inputs: a ``drill-twin simulate`` file (every contract type), a hand-written file with the
other fixed-layout types and layouts that change mid-stream, a rosbag2 bag written by
``rosbags`` (another library's writer), and synthetic chunks whose data is full of bytes
that look like record headers.
"""
from __future__ import annotations

from pathlib import Path
import struct

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from conftest import load_quietly, simulated_recording
from drill_twin.contract import CONTRACT, TOPICS
from drill_twin.contract.messages import message_dict
from drill_twin.recording import columnar
from drill_twin.recording.reader import Source
from drill_twin.recording.writer import McapRecorder

T0 = 1_700_000_000_000_000_000  # ns


@pytest.fixture(scope='module')
def sim(tmp_path_factory) -> Path:
    return simulated_recording(tmp_path_factory, 'col', 4, 60)


def _assert_same(a, b) -> None:
    assert a.describe() == b.describe()
    for topic, sa in a.streams.items():
        np.testing.assert_array_equal(sa.t_ns, b[topic].t_ns, err_msg=topic)
        for c in sa.columns:
            np.testing.assert_array_equal(sa[c], b[topic][c], err_msg=f'{topic} {c}')


def _walk(data: bytes) -> list[int]:
    pos, out = 0, []
    while pos < len(data):
        out.append(pos)
        pos += 9 + struct.unpack_from('<Q', data, pos + 1)[0]
    return out


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack('<BQ', opcode, len(body)) + body


def test_records_are_located_exactly_among_look_alike_bytes():
    """Data bytes that spell record headers (opcode 3-5, a length that fits) are no records."""
    rng = np.random.default_rng(7)
    parts = [_record(3, b'\x05' * 40), _record(4, b'\x04\x10' + bytes(30))]
    for k in range(300):
        fake = _record(5, bytes(5)) + struct.pack('<BQ', 5, 3) + b'\x03\x00\x00'
        body = struct.pack('<HIQQ', k % 3, k, T0 + k, T0 + k) + fake \
            + rng.integers(0, 6, size=int(rng.integers(0, 60)), dtype=np.uint8).tobytes()
        parts.append(_record(5, body))
        if k % 97 == 0:
            parts.append(_record(9, b'\x05' * 9))          # an unknown record kind
    data = b''.join(parts)
    starts, lengths = columnar.locate_records(np.frombuffer(data, np.uint8))
    assert starts.tolist() == _walk(data)
    assert (starts[1:] == starts[:-1] + 9 + lengths[:-1]).all()
    chunk = columnar.Chunk(data)
    assert chunk.channel.tolist() == [k % 3 for k in range(300)]
    assert chunk.log_time.tolist() == [T0 + k for k in range(300)]


def test_broken_framing_is_an_error():
    data = _record(5, bytes(30)) + struct.pack('<BQ', 5, 1000) + bytes(10)
    with pytest.raises(ValueError, match='runs past'):
        columnar.locate_records(np.frombuffer(data, np.uint8))


def test_every_contract_type_equals_the_decoder(sim):
    _assert_same(load_quietly(sim), load_quietly(sim, fast=False))


def _count_scans(monkeypatch) -> list[int]:
    scanned: list[int] = []
    real = columnar.Chunk

    def spy(data):
        scanned.append(len(data))
        return real(data)
    monkeypatch.setattr(columnar, 'Chunk', spy)
    return scanned


def test_records_come_from_the_message_indexes_when_they_chain(sim, monkeypatch):
    """Our files' message indexes locate every record: no chunk is scanned."""
    scanned = _count_scans(monkeypatch)
    fast = load_quietly(sim)
    assert scanned == [] and len(fast['/rig/accel']) > 1000
    _assert_same(fast, load_quietly(sim, fast=False))


@pytest.mark.parametrize('lie', ['drop', 'repeat', 'shift', 'swap channels'])
def test_a_message_index_that_does_not_chain_is_not_trusted(sim, monkeypatch, lie):
    """Index offsets that miss, repeat or move a record, or name the wrong channel: the
    chunk is scanned (or the record's own channel is used), and the result is the same."""
    real = columnar._index_offsets

    def lying(fd, index):
        out = real(fd, index)
        cids = sorted(out)
        a = out[cids[-1]].copy()
        if lie == 'drop':
            a = a[1:]
        elif lie == 'repeat':
            a = np.r_[a[:1], a]
        elif lie == 'shift':
            a[len(a) // 2] += 1
        else:
            out[cids[-1]], out[cids[-2]] = out[cids[-2]], a
            return out
        out[cids[-1]] = a
        return out
    monkeypatch.setattr(columnar, '_index_offsets', lying)
    scanned = _count_scans(monkeypatch)
    fast = load_quietly(sim)
    assert (scanned == []) == (lie == 'swap channels')
    _assert_same(fast, load_quietly(sim, fast=False))


def _extras_recording(path: Path) -> list[str]:
    """Float64, Vector3Stamped, PointStamped, Imu whose frame id grows mid-stream."""
    topics = ['/extra/value', '/extra/vector', '/extra/point', '/rig/accel', '/rig/truth']
    with McapRecorder(path, chunk_size=4096) as rec:
        for topic, type_name in zip(topics, ('std_msgs/msg/Float64',
                                             'geometry_msgs/msg/Vector3Stamped',
                                             'geometry_msgs/msg/PointStamped',
                                             'sensor_msgs/msg/Imu',
                                             'sensor_msgs/msg/JointState')):
            rec.add_channel(topic, type_name)
        for k in range(300):
            ts = T0 + (k + 1) * 1_000_000
            stamp = {'sec': ts // 10**9, 'nanosec': ts % 10**9}
            rec.write('/extra/value', {'data': 0.5 * k}, ts)
            rec.write('/extra/vector', {'header': {'stamp': stamp, 'frame_id': 'f'},
                                        'vector': {'x': k, 'y': -k, 'z': 2.0}}, ts)
            rec.write('/extra/point', {'header': {'stamp': stamp, 'frame_id': 'p'},
                                       'point': {'x': 1.0, 'y': k, 'z': 3.0}}, ts)
            rec.write('/rig/accel', message_dict('/rig/accel', ts, {'ax': k, 'ay': 1.0},
                                                 'stator' if k < 200 else 'stator_long'), ts)
            truth = message_dict('/rig/truth', ts, dict(zip(CONTRACT['/rig/truth'].column_names,
                                                            [1e-3 * k] * 9)))
            if k >= 150:                           # a joint more: longer records
                truth['name'] = list(truth['name']) + ['extra_joint']
                for f in ('position', 'velocity', 'effort'):
                    truth[f] = list(truth[f]) + [7.0]
            rec.write('/rig/truth', truth, ts)
    return topics


def test_other_types_and_layout_changes_equal_the_decoder(tmp_path):
    path = tmp_path / 'extras.mcap'
    topics = _extras_recording(path)
    fast, slow = load_quietly(path, topics=topics), load_quietly(path, topics=topics, fast=False)
    _assert_same(fast, slow)
    assert fast['/extra/vector']['y'][-1] == -299.0
    assert fast['/rig/truth']['extra_joint.effort'][-1] == 7.0
    assert np.isnan(fast['/rig/truth']['extra_joint.effort'][0])


def test_a_bag_written_by_rosbags_equals_the_decoder(tmp_path):
    store = get_typestore(Stores.ROS2_JAZZY)
    Imu = store.types['sensor_msgs/msg/Imu']
    Header = store.types['std_msgs/msg/Header']
    Time = store.types['builtin_interfaces/msg/Time']
    Vector3 = store.types['geometry_msgs/msg/Vector3']
    Quaternion = store.types['geometry_msgs/msg/Quaternion']
    Float64 = store.types['std_msgs/msg/Float64']
    bag = tmp_path / 'bag'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        accel = writer.add_connection('/rig/accel', Imu.__msgtype__, typestore=store)
        command = writer.add_connection('/drive/command', Float64.__msgtype__, typestore=store)
        for k in range(500):
            ts = T0 + (k + 1) * 1_000_000
            msg = Imu(Header(Time(ts // 10**9, ts % 10**9), 'stator'), Quaternion(0, 0, 0, 1),
                      np.zeros(9), Vector3(0, 0, 0), np.zeros(9),
                      Vector3(np.sin(k / 10), np.cos(k / 10), 9.81), np.zeros(9))
            writer.write(accel, ts, store.serialize_cdr(msg, Imu.__msgtype__))
            if k % 100 == 0:
                writer.write(command, ts, store.serialize_cdr(Float64(k / 100),
                                                              Float64.__msgtype__))
    fast, slow = load_quietly(bag), load_quietly(bag, fast=False)
    _assert_same(fast, slow)
    assert len(fast['/rig/accel']) == 500 and len(fast['/drive/command']) == 5


def _count_chunks(monkeypatch) -> list[int]:
    seen: list[int] = []
    real = columnar._record

    def spy(fd, offset, length):
        seen.append(offset)
        return real(fd, offset, length)
    monkeypatch.setattr(columnar, '_record', spy)
    return seen


def test_a_window_reads_only_the_chunks_it_overlaps(tmp_path, monkeypatch):
    path = tmp_path / 'extras.mcap'
    _extras_recording(path)
    src = Source(path)
    chunks = src.summary.chunk_indexes
    src.close()
    assert len(chunks) > 20
    seen = _count_chunks(monkeypatch)
    fast = load_quietly(path, 0.1, 0.15, topics=['/extra/value'])
    want = [i.chunk_start_offset for i in chunks
            if i.message_end_time >= T0 + 0.1e9 and i.message_start_time < T0 + 0.15e9]
    assert sorted(seen) == sorted(want) and len(seen) < len(chunks) / 4
    _assert_same(fast, load_quietly(path, 0.1, 0.15, topics=['/extra/value'], fast=False))


def test_topic_selection_reads_only_the_chunks_holding_it(sim, tmp_path, monkeypatch):
    path = tmp_path / 'rare.mcap'
    with McapRecorder(path, chunk_size=2048) as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
        rec.add_channel('/extra/value', 'std_msgs/msg/Float64')
        for k in range(2000):
            rec.write('/extra/value', {'data': float(k)}, T0 + k * 1_000_000)
            if k % 500 == 0:
                rec.flush()
                rec.write('/drive/command', {'data': float(k)}, T0 + k * 1_000_000)
                rec.flush()
    seen = _count_chunks(monkeypatch)
    fast = load_quietly(path, topics=['/drive/command'])
    assert len(seen) == 4 and len(fast['/drive/command']) == 4
    _assert_same(fast, load_quietly(path, topics=['/drive/command'], fast=False))
    assert set(TOPICS) >= {'/drive/command'}

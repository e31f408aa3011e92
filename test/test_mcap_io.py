"""MCAP recording layer: format contract, independent readers, crash safety, damage handling.

Independent readers: ``rosbags`` (its own MCAP parser, .msg parser and CDR deserialiser;
``rosbags.highlevel.AnyReader`` opens a bare ``.mcap`` file directly, no bag directory or
metadata.yaml needed) and ``mcap`` + ``mcap_ros2.decoder.DecoderFactory``. Where the ROS 2
Jazzy wheels are installed, rclpy's own typesupport decodes the bytes too.
"""
from __future__ import annotations

import ast
import dataclasses
import json
import os
from pathlib import Path
import re
import signal
import struct
import subprocess
import sys
import time
import warnings

from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
import yaml

from drill_twin.contract import msgdefs
from drill_twin.errors import RecordingError
from drill_twin.contract.qos import qos_profile_yaml
from drill_twin.contract.stamps import stamp_dict, stamp_to_ns
from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.recover import recover
from drill_twin.recording.summary import summary
from drill_twin.recording.writer import McapRecorder

T0 = 1_700_000_000_123_456_789  # ns since the epoch
ROOT = Path(__file__).resolve().parents[1]
SHARE = Path(sys.prefix) / 'share'


# -- helpers ---------------------------------------------------------------------------------
def sample(type_name: str, seed: int) -> dict:
    """A message dict with every field set to a non-default, exactly representable value."""
    out = {}
    for k, field in enumerate(msgdefs.message_fields(type_name)):
        def value(j: int, field=field, k=k):
            if not field.is_primitive:
                return sample(field.type, seed + j + k)
            v = seed * 7 + k * 3 + j + 1
            if field.type in ('float64', 'float32'):
                return v + 0.25 * (-1) ** j  # exact in float32 and float64
            if field.type == 'string':
                return f'{field.name}-{v}'
            if field.type == 'bool':
                return bool(v % 2)
            if field.name == 'nanosec':
                return v * 1000 % 1_000_000_000
            return v % 100  # fits every integer type
        if field.is_array:
            n = field.array_size or 3
            out[field.name] = [value(j) for j in range(n)]
        else:
            out[field.name] = value(0)
    return out


def plain(obj):
    """rosbags dataclass, mcap_ros2 object, rclpy message or numpy -> plain Python."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        # ROS field names are lower case; rosbags also lists the (upper case) constants
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.name != '__msgtype__' and not f.name.isupper()}
    if hasattr(obj, 'get_fields_and_field_types'):  # rclpy message; 'byte' is bytes([v])
        return {k: getattr(obj, k)[0] if t == 'octet' else plain(getattr(obj, k))
                for k, t in obj.get_fields_and_field_types().items()}
    if hasattr(obj, '__slots__') and hasattr(obj, '_type'):  # mcap_ros2 decoded message
        return {k: plain(getattr(obj, k)) for k in obj.__slots__}
    if isinstance(obj, (bytes, bytearray)):
        return list(obj)
    if hasattr(obj, 'tolist'):
        return obj.tolist()
    if isinstance(obj, (list, tuple)) or type(obj).__name__ == 'array':
        return [plain(v) for v in obj]
    return obj


def read_rosbags(path: Path) -> dict:
    """topic -> (msgtype, msgdef text, offered QoS list, [(timestamp, plain msg)])."""
    from rosbags.highlevel import AnyReader
    out = {}
    with AnyReader([path]) as reader:
        for conn in reader.connections:
            out[conn.topic] = (conn.msgtype, conn.msgdef.data, conn.ext.offered_qos_profiles,
                               [])
        for conn, timestamp, raw in reader.messages():
            out[conn.topic][3].append((timestamp, plain(reader.deserialize(raw, conn.msgtype))))
    return out


def read_mcap(path: Path):
    """(header, summary, [(schema, channel, message, decoded)]) via mcap + mcap_ros2."""
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header, info = reader.get_header(), reader.get_summary()
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        rows = list(reader.iter_decoded_messages())
        f.seek(0)
        meta = list(make_reader(f).iter_metadata())
    return header, info, rows, meta


def write_series(path: Path, n: int = 300, **kwargs) -> list[tuple[int, float]]:
    """Float64 + JointState series with small chunks; returns [(log_time, data)]."""
    kwargs.setdefault('chunk_size', 2048)
    written = []
    with McapRecorder(path, **kwargs) as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
        rec.add_channel('/drive/state', 'sensor_msgs/msg/JointState')
        for i in range(n):
            t = T0 + i * 10_000_000
            rec.write('/drive/command', {'data': i * 0.5}, t, t - 1000)
            rec.write('/drive/state', {'header': {'stamp': stamp_dict(t)},
                                       'name': ['top_drive'], 'position': [i * 0.01],
                                       'velocity': [5.236], 'effort': [0.1]}, t)
            written.append((t, i * 0.5))
    return written


# -- embedded definitions --------------------------------------------------------------------
@pytest.mark.parametrize('type_name', msgdefs.type_names())
def test_embedded_definition_is_the_jazzy_file(type_name):
    pkg, _, name = type_name.split('/')
    installed = SHARE / pkg / 'msg' / f'{name}.msg'
    if not installed.exists():
        pytest.skip(f'no installed ROS 2 interfaces at {installed.parent}')
    assert msgdefs.msg_text(type_name).encode() == installed.read_bytes()


@pytest.mark.parametrize('type_name', msgdefs.type_names())
def test_type_hash_matches_ros_and_rosbags(type_name):
    from rosbags.typesys import get_types_from_msg, get_typestore, Stores
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(msgdefs.schema_text(type_name), type_name))
    assert store.hash_rihs01(type_name) == msgdefs.type_hash(type_name)
    pkg, _, name = type_name.split('/')
    installed = SHARE / pkg / 'msg' / f'{name}.json'
    if installed.exists():
        hashes = json.loads(installed.read_text())['type_hashes']
        assert hashes[0]['type_name'] == type_name
        assert hashes[0]['hash_string'] == msgdefs.type_hash(type_name)


def test_schema_text_is_rosbag2_full_text():
    """Root first, then each dependency once, depth first in sorted order, as rosbag2 does."""
    def expected(root, deps):
        return msgdefs.msg_text(root) + ''.join(
            f'\n{"=" * 80}\nMSG: {d}\n' + msgdefs.msg_text(d) for d in deps)

    assert msgdefs.schema_text('sensor_msgs/msg/Imu') == expected(
        'sensor_msgs/msg/Imu', ['geometry_msgs/Quaternion', 'geometry_msgs/Vector3',
                                'std_msgs/Header', 'builtin_interfaces/Time'])
    assert msgdefs.schema_text('diagnostic_msgs/DiagnosticArray') == expected(
        'diagnostic_msgs/msg/DiagnosticArray',
        ['diagnostic_msgs/DiagnosticStatus', 'diagnostic_msgs/KeyValue', 'std_msgs/Header',
         'builtin_interfaces/Time'])
    assert msgdefs.schema_text('std_msgs/msg/Float64') == msgdefs.msg_text('std_msgs/Float64')
    for type_name in msgdefs.type_names():
        text = msgdefs.schema_text(type_name)
        separators = [line for line in text.splitlines() if line.startswith('==')]
        assert all(line == '=' * 80 for line in separators)
        names = re.findall(r'^={80}\nMSG: (\S+)$', text, flags=re.MULTILINE)
        assert len(names) == len(separators) == len(set(names))


def test_unknown_type_is_rejected_with_the_supported_list():
    with pytest.raises(RecordingError, match='sensor_msgs/msg/Imu'):
        msgdefs.schema_text('sensor_msgs/msg/Image')
    with pytest.raises(RecordingError, match='pkg/msg/Type'):
        msgdefs.normalize_type_name('Imu')


def test_core_recording_modules_do_not_import_ros():
    paths = sorted((ROOT / 'drill_twin' / 'recording').glob('*.py'))
    for name in paths + [ROOT / 'drill_twin' / 'contract' / 'msgdefs.py']:
        tree = ast.parse(name.read_text())
        for node in ast.walk(tree):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ''] if isinstance(node, ast.ImportFrom) else [])
            for mod in mods:
                top = mod.split('.')[0]
                assert top != 'rclpy' and not top.endswith('_msgs'), (name, mod)


# -- round trip of every type ------------------------------------------------------------------
@pytest.fixture(scope='module')
def all_types(tmp_path_factory):
    path = tmp_path_factory.mktemp('all') / 'all_types.mcap'
    samples = {}
    with McapRecorder(path) as rec:
        for k, type_name in enumerate(msgdefs.type_names()):
            topic = '/t/' + type_name.replace('/msg/', '_')
            rec.add_channel(topic, type_name, {'reliability': 'best_effort', 'depth': 7})
            samples[topic] = (type_name, [sample(type_name, k), sample(type_name, k + 50)])
            for j, msg in enumerate(samples[topic][1]):
                rec.write(topic, msg, T0 + 1000 * k + j, T0 + j)
        assert rec.message_counts == {t: 2 for t in samples}
    return path, samples


@pytest.mark.parametrize('type_name', msgdefs.type_names())
def test_every_type_round_trips_through_rosbags(all_types, type_name):
    path, samples = all_types
    topic = '/t/' + type_name.replace('/msg/', '_')
    msgtype, msgdef, qos, rows = read_rosbags(path)[topic]
    assert msgtype == type_name
    assert msgdef == msgdefs.schema_text(type_name)
    assert [q.depth for q in qos] == [7]
    assert [q.reliability.name for q in qos] == ['BEST_EFFORT']
    assert [m for _, m in rows] == samples[topic][1]
    k = msgdefs.type_names().index(type_name)
    assert [t for t, _ in rows] == [T0 + 1000 * k, T0 + 1000 * k + 1]


def test_every_type_round_trips_through_mcap_ros2_and_iter_messages(all_types):
    path, samples = all_types
    _, _, rows, _ = read_mcap(path)
    got = {}
    for schema, channel, message, decoded in rows:
        got.setdefault(channel.topic, []).append(plain(decoded))
        assert message.publish_time == T0 + len(got[channel.topic]) - 1
    assert got == {t: msgs for t, (_, msgs) in samples.items()}
    ours = {}
    for topic, type_name, log_ns, pub_ns, msg in iter_messages(path):
        assert type_name == samples[topic][0]
        ours.setdefault(topic, []).append(plain(msg))
    assert ours == got


def test_bytes_decode_with_ros_typesupport(all_types):
    try:
        import importlib
        from rclpy.serialization import deserialize_message
    except ImportError:
        pytest.skip('rclpy is not installed')
    path, samples = all_types
    _, _, rows, _ = read_mcap(path)
    checked = 0
    for schema, channel, message, _ in rows:
        pkg, _, name = schema.name.split('/')
        try:
            cls = getattr(importlib.import_module(f'{pkg}.msg'), name)
        except ImportError:
            continue
        ros_msg = deserialize_message(message.data, cls)
        assert plain(ros_msg) in samples[channel.topic][1], channel.topic
        checked += 1
    assert checked >= 2 * 10


def test_numpy_arrays_and_defaults_are_encoded(tmp_path):
    """numpy arrays are accepted; missing fields take the .msg defaults (Quaternion w = 1)."""
    path = tmp_path / 'np.mcap'
    with McapRecorder(path) as rec:
        rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
        rec.write('/rig/accel', {'orientation_covariance': np.array([-1.0] + [0.0] * 8),
                                 'linear_acceleration': {'x': np.float64(1.5)}}, T0, T0)
    (_, _, _, rows), = read_rosbags(path).values()
    msg = rows[0][1]
    assert msg['orientation'] == {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0}
    assert msg['orientation_covariance'][0] == -1.0
    assert msg['linear_acceleration'] == {'x': 1.5, 'y': 0.0, 'z': 0.0}


def test_misspelled_field_is_an_error_not_silent_zeros(tmp_path):
    with McapRecorder(tmp_path / 'x.mcap') as rec:
        rec.add_channel('/drive/state', 'sensor_msgs/msg/JointState')
        with pytest.raises(RecordingError, match="no field 'positon'"):
            rec.write('/drive/state', {'name': ['top_drive'], 'positon': [1.0]}, T0)
        with pytest.raises(RecordingError, match=r"header\.stamp.*no field 'nsec'"):
            rec.write('/drive/state', {'header': {'stamp': {'sec': 1, 'nsec': 2}}}, T0)
        with pytest.raises(RecordingError, match='add_channel'):
            rec.write('/nope', {'data': 1.0}, T0)
        assert rec.message_counts == {'/drive/state': 0}


# -- file structure ----------------------------------------------------------------------------
@pytest.mark.parametrize('compression', ['zstd', 'lz4'])
def test_file_follows_the_ros2_mcap_contract(tmp_path, compression):
    path = tmp_path / 'rec.mcap'
    write_series(path, compression=compression)
    header, info, rows, meta = read_mcap(path)
    assert header.profile == 'ros2'
    assert {s.encoding for s in info.schemas.values()} == {'ros2msg'}
    for schema in info.schemas.values():
        assert schema.data.decode() == msgdefs.schema_text(schema.name)
    assert {c.message_encoding for c in info.channels.values()} == {'cdr'}
    for channel in info.channels.values():
        assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
        assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['history'] \
            == 'keep_last'
    # chunked, compressed, indexed
    assert len(info.chunk_indexes) > 5
    assert {c.compression for c in info.chunk_indexes} == {compression}
    assert all(c.message_index_offsets for c in info.chunk_indexes)
    assert info.statistics.message_count == len(rows) == 600
    assert info.statistics.channel_message_counts == {1: 300, 2: 300}
    # rosbag2 metadata: version 9 goes with string QoS policies
    bag = [m for m in meta if m.name == 'rosbag2']
    assert bag, 'no rosbag2 metadata record'
    final = yaml.safe_load(bag[-1].metadata['serialized_metadata'])
    assert final['version'] == 9 and final['ros_distro'] == 'jazzy'
    assert final['storage_identifier'] == 'mcap'
    assert final['message_count'] == 600
    assert {t['topic_metadata']['name']: t['message_count']
            for t in final['topics_with_message_count']} == {'/drive/command': 300,
                                                             '/drive/state': 300}
    assert final['starting_time']['nanoseconds_since_epoch'] == T0


def test_qos_profile_yaml_is_what_rosbags_parses():
    from rosbags.rosbag2.metadata import parse_qos
    text = qos_profile_yaml('best_effort', 'transient_local', depth=3)
    (qos,) = parse_qos(text)
    assert (qos.reliability.name, qos.durability.name, qos.history.name, qos.depth) == (
        'BEST_EFFORT', 'TRANSIENT_LOCAL', 'KEEP_LAST', 3)
    assert qos.deadline.sec == 9223372036 and qos.deadline.nsec == 854775807
    assert list(yaml.safe_load(text)[0]) == [
        'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
        'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions']
    with pytest.raises(RecordingError, match='reliability'):
        qos_profile_yaml('sometimes')


def test_summary_reports_counts_span_and_rates(tmp_path):
    path = tmp_path / 'rec.mcap'
    written = write_series(path, n=101)
    info = summary(path)
    assert info['indexed'] and info['profile'] == 'ros2'
    assert info['message_count'] == 202
    assert info['start_ns'] == written[0][0] and info['end_ns'] == written[-1][0]
    assert info['duration_ns'] == 1_000_000_000
    topic = info['topics']['/drive/command']
    assert topic['type'] == 'std_msgs/msg/Float64' and topic['count'] == 101
    assert topic['rate_hz'] == pytest.approx(100.0)
    assert info['compression'] == ['zstd'] and info['chunk_count'] > 1


def test_time_and_topic_filters(tmp_path):
    path = tmp_path / 'rec.mcap'
    written = write_series(path, n=50)
    lo, hi = written[10][0], written[20][0]
    rows = list(iter_messages(path, topics=['/drive/command'], start_ns=lo, end_ns=hi))
    assert [(t, m.data) for _, _, t, _, m in rows] == written[10:20]
    assert {topic for topic, *_ in rows} == {'/drive/command'}
    assert all(pub == t - 1000 for _, _, t, pub, _ in rows)


def test_write_raw_keeps_bytes_times_and_sequence(tmp_path):
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    float64_cls = store.types['std_msgs/msg/Float64']
    payloads = [bytes(store.serialize_cdr(float64_cls(data=float(i)), 'std_msgs/msg/Float64'))
                for i in range(20)]
    payloads.append(b'\x00\x01\x00\x00' + bytes(range(256)))  # arbitrary bytes, untouched
    path = tmp_path / 'raw.mcap'
    with McapRecorder(path) as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64', qos_profile_yaml())
        for i, data in enumerate(payloads):
            rec.write_raw('/drive/command', data, T0 + i, T0 - i, sequence=i + 1)
        with pytest.raises(RecordingError, match='bytes'):
            rec.write_raw('/drive/command', {'data': 1.0}, T0, T0)
    with open(path, 'rb') as f:
        got = [(m.data, m.log_time, m.publish_time, m.sequence)
               for _, _, m in make_reader(f).iter_messages()]
    assert got == [(d, T0 + i, T0 - i, i + 1) for i, d in enumerate(payloads)]


def test_times_must_be_integer_nanoseconds(tmp_path):
    with McapRecorder(tmp_path / 'x.mcap') as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
        with pytest.raises(RecordingError, match='integer'):
            rec.write('/drive/command', {'data': 1.0}, 1.5e18)
        with pytest.raises(RecordingError, match='range'):
            rec.write('/drive/command', {'data': 1.0}, -1)
        rec.write('/drive/command', {'data': 1.0}, np.int64(T0))
        assert rec.message_counts == {'/drive/command': 1}
    assert stamp_to_ns(stamp_dict(T0)) == T0
    assert stamp_dict(-1) == {'sec': -1, 'nanosec': 999_999_999}


def test_add_channel_is_idempotent_per_topic(tmp_path):
    path = tmp_path / 'x.mcap'
    with McapRecorder(path) as rec:
        a = rec.add_channel('/rig/truth', 'sensor_msgs/msg/JointState')
        assert rec.add_channel('/rig/truth', 'sensor_msgs/JointState') == a
        b = rec.add_channel('/twin/state', 'sensor_msgs/msg/JointState')
        assert b != a
        with pytest.raises(RecordingError, match='already recorded'):
            rec.add_channel('/rig/truth', 'sensor_msgs/msg/Imu')
    _, info, _, _ = read_mcap(path)
    assert len(info.schemas) == 1 and len(info.channels) == 2


# -- opening and overwriting -------------------------------------------------------------------
def test_refuses_to_overwrite_unless_asked(tmp_path):
    path = tmp_path / 'keep.mcap'
    path.write_bytes(b'precious')
    with pytest.raises(RecordingError, match='overwrite=True'):
        McapRecorder(path)
    assert path.read_bytes() == b'precious'
    with McapRecorder(path, overwrite=True) as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
        rec.write('/drive/command', {'data': 2.0}, T0)
    assert [m.data for *_, m in iter_messages(path)] == [2.0]


def test_unwritable_path_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match='cannot create recording'):
        McapRecorder(tmp_path / 'no' / 'such' / 'dir' / 'x.mcap')
    with pytest.raises(RecordingError, match='cannot create recording'):
        McapRecorder(tmp_path, overwrite=True)


def test_finish_is_idempotent_and_closes_for_writing(tmp_path):
    rec = McapRecorder(tmp_path / 'x.mcap')
    rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
    rec.finish()
    rec.finish()
    with pytest.raises(RecordingError, match='finished'):
        rec.write('/drive/command', {'data': 1.0}, T0)
    assert summary(tmp_path / 'x.mcap')['message_count'] == 0


# -- crash safety and damaged files ------------------------------------------------------------
def test_chunk_is_flushed_to_disk_after_flush_interval(tmp_path):
    """Deterministic version of crash safety: a fake wall clock drives the flush."""
    now = [0.0]
    path = tmp_path / 'live.mcap'
    rec = McapRecorder(path, flush_interval_s=0.5, clock=lambda: now[0])
    rec.add_channel('/drive/command', 'std_msgs/msg/Float64')

    def on_disk() -> list[float]:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', RecordingWarning)
            return [m.data for *_, m in iter_messages(path)]

    rec.write('/drive/command', {'data': 0.0}, T0)       # chunk opens at t = 0
    now[0] = 0.49
    rec.write('/drive/command', {'data': 1.0}, T0 + 1)
    assert on_disk() == []                               # younger than 0.5 s: in memory
    now[0] = 0.5
    rec.write('/drive/command', {'data': 2.0}, T0 + 2)   # 0.5 s old: flushed with this one
    assert on_disk() == [0.0, 1.0, 2.0]
    now[0] = 10.0
    rec.write('/drive/command', {'data': 3.0}, T0 + 3)   # a new chunk opens now
    assert on_disk() == [0.0, 1.0, 2.0]
    rec.flush()
    assert on_disk() == [0.0, 1.0, 2.0, 3.0]
    rec.finish()
    assert summary(path)['indexed']


_CHILD = """
import sys, time
from drill_twin.recording.writer import McapRecorder
rec = McapRecorder(sys.argv[1], flush_interval_s=0.5)
rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
period, i = 1.0 / 200.0, 0
t_next = time.monotonic()
while True:
    now = time.time_ns()
    rec.write('/drive/command', {'data': float(i)}, now, now, sequence=i)
    if i == 0:
        print('started', flush=True)
    i += 1
    t_next += period
    time.sleep(max(0.0, t_next - time.monotonic()))
"""


def test_recording_survives_sigkill(tmp_path):
    """200 msg/s, flush every 0.5 s, SIGKILL after 2.5 s: everything but the last ~0.5 s."""
    path = tmp_path / 'killed.mcap'
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.Popen([sys.executable, '-c', _CHILD, str(path)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == 'started', proc.stderr.read()
        time.sleep(2.5)
        t_kill = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with pytest.warns(RecordingWarning, match='not finished'):
        rows = list(iter_messages(path))
    assert rows, 'nothing survived the SIGKILL'
    seqs = [m.data for *_, m in rows]
    assert seqs == [float(i) for i in range(len(seqs))], 'gaps or reordering'
    margin_ns = 500_000_000  # scheduling slack on a loaded machine
    assert rows[-1][2] >= t_kill - 500_000_000 - margin_ns
    assert len(rows) >= 200 * (2.5 - 0.5 - margin_ns * 1e-9) * 0.8
    with pytest.warns(RecordingWarning):
        info = summary(path)
    assert not info['indexed'] and info['message_count'] == len(rows)
    fixed = tmp_path / 'fixed.mcap'
    with pytest.warns(RecordingWarning):
        assert recover(path, fixed) == len(rows)
    with warnings.catch_warnings():
        warnings.simplefilter('error', RecordingWarning)
        assert summary(fixed)['indexed']
        assert [m.data for *_, m in iter_messages(fixed)] == seqs


def _data_end_offset(data: bytes) -> int:
    """Offset of the DataEnd record: every message is before it, the summary after."""
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, pos)
        if opcode == Opcode.DATA_END:
            return pos
        pos += 9 + length
    raise AssertionError('no DataEnd record')


@pytest.mark.parametrize('keep,lost', [(0.35, 'data'), (0.7, 'data'), (0.97, 'summary')])
def test_truncated_file_yields_a_prefix_and_warns(tmp_path, keep, lost):
    path = tmp_path / 'full.mcap'
    written = write_series(path, n=400)
    data = path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:int(len(data) * keep)])
    with pytest.warns(RecordingWarning, match='recover'):
        got = [(t, m.data) for topic, _, t, _, m in iter_messages(cut)
               if topic == '/drive/command']
    assert lost == ('data' if int(len(data) * keep) < _data_end_offset(data) else 'summary')
    if lost == 'data':
        assert 0 < len(got) < len(written)      # a strict prefix
    else:
        assert len(got) == len(written)          # only the index is lost: every message
    assert got == written[:len(got)]
    fixed = tmp_path / 'fixed.mcap'
    with pytest.warns(RecordingWarning):
        copied = recover(cut, fixed)
    assert summary(fixed)['message_count'] == copied >= len(got)


@pytest.mark.parametrize('finished', [True, False])
def test_damaged_chunk_is_skipped_by_recover(tmp_path, finished):
    path = tmp_path / 'full.mcap'
    written = write_series(path, n=400, compression='lz4')
    _, info, _, _ = read_mcap(path)
    victim = info.chunk_indexes[3]
    data = bytearray(path.read_bytes())
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    data[middle:middle + 16] = b'\xff' * 16
    if not finished:
        data = data[:len(data) - 100]  # no footer either: the linear reader is used
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    if finished:  # indexed file: damage is an error that points at recover()
        with pytest.raises(RecordingError, match='recover'):
            list(iter_messages(bad))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        if finished:
            fixed = tmp_path / 'fixed.mcap'
            recover(bad, fixed)
        got = [(t, m.data) for topic, _, t, _, m in iter_messages(fixed if finished else bad)
               if topic == '/drive/command']
    texts = [str(w.message) for w in caught if w.category is RecordingWarning]
    assert any(f'damaged record (opcode 6) at byte {victim.chunk_start_offset}' in t
               for t in texts), texts
    assert any('cut off' in t for t in texts) != finished, texts
    lost = [x for x in written if victim.message_start_time <= x[0] <= victim.message_end_time]
    assert lost and got == [x for x in written if x not in lost]


@pytest.mark.parametrize('content, match', [
    (b'', 'not an MCAP file'),
    (b'PK\x03\x04 this is a zip file, not a recording' * 10, 'not an MCAP file'),
    (b'\x89MCAP0\r\n\x07garbage', 'header'),
])
def test_non_mcap_file_is_a_recording_error(tmp_path, content, match):
    path = tmp_path / 'x.mcap'
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=match):
        list(iter_messages(path))
    with pytest.raises(RecordingError, match=match):
        summary(path)


def test_wrong_profile_and_missing_file_are_recording_errors(tmp_path):
    from mcap.writer import Writer
    path = tmp_path / 'ros1.mcap'
    with open(path, 'wb') as f:
        writer = Writer(f)
        writer.start(profile='ros1', library='test')
        writer.finish()
    with pytest.raises(RecordingError, match="profile 'ros1'"):
        list(iter_messages(path))
    with pytest.raises(RecordingError, match='cannot open'):
        summary(tmp_path / 'missing.mcap')
    with pytest.raises(RecordingError, match='own input'):
        recover(path, path)


# -- the direct writer (records packed into the chunk buffer) ---------------------------------
def _engine_file(path: Path, engine: str, compression: str) -> list[tuple]:
    """Two topics (one joining mid-stream), jittered times, a metadata record, small chunks.

    Returns [(topic, log_time, publish_time, sequence, data)] in write order.
    """
    import random
    rng = random.Random(7)
    from drill_twin.recording import cdr
    encode = {'/rig/accel': cdr.encoder('sensor_msgs/msg/Imu'),
              '/twin/state': cdr.encoder('sensor_msgs/msg/JointState')}
    written = []
    with McapRecorder(path, engine=engine, compression=compression, chunk_size=20_000,
                      flush_interval_s=None) as rec:
        rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
        for i in range(1500):
            if i == 400:
                rec.add_channel('/twin/state', 'sensor_msgs/msg/JointState')
            if i == 900:
                rec.add_metadata('drill_twin.loss', {'/rig/accel': '{"lost": 0}'})
            topics = ['/rig/accel'] + (['/twin/state'] if i >= 400 else [])
            for topic in topics:
                t = T0 + i * 1_000_000 + rng.randint(-3_000_000, 3_000_000)  # not sorted
                msg = (sample('sensor_msgs/msg/Imu', i) if topic == '/rig/accel' else
                       sample('sensor_msgs/msg/JointState', i))
                data = encode[topic](msg)
                written.append((topic, t, t - 500, (i * 7) % 2 ** 32, data))
                rec.write_raw(topic, data, t, t - 500, (i * 7) % 2 ** 32)
    return written


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_direct_writer_writes_the_mcap_library_bytes(tmp_path, compression):
    """Same input, same file name: the direct engine's file is byte-identical to mcap's."""
    (tmp_path / 'a').mkdir()
    (tmp_path / 'b').mkdir()
    direct, library = tmp_path / 'a' / 'x.mcap', tmp_path / 'b' / 'x.mcap'
    written = _engine_file(direct, 'direct', compression)
    assert _engine_file(library, 'mcap', compression) == written
    assert direct.read_bytes() == library.read_bytes()
    with open(direct, 'rb') as f:
        reader = make_reader(f)
        got = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
               for _, c, m in reader.iter_messages(log_time_order=False)]
        info = reader.get_summary()
    assert got == written                      # every record decodes to what was written
    assert info.statistics.message_count == len(written)
    assert len(info.chunk_indexes) > 5


def test_direct_writer_message_indexes_point_at_their_records(tmp_path):
    path = tmp_path / 'x.mcap'
    written = _engine_file(path, 'direct', 'zstd')
    data = path.read_bytes()
    with open(path, 'rb') as f:
        info = make_reader(f).get_summary()
    import zstandard
    found = []
    for index in info.chunk_indexes:
        head = index.chunk_start_offset + 9
        start, end, size, crc, clen = struct.unpack_from('<QQQII', data, head)
        body = head + 32 + clen
        (n,) = struct.unpack_from('<Q', data, body)
        records = zstandard.ZstdDecompressor().decompress(data[body + 8:body + 8 + n],
                                                          max_output_size=size)
        assert len(records) == size == index.uncompressed_size
        times = []
        for channel_id, offset in index.message_index_offsets.items():
            opcode, length, chan, rlen = struct.unpack_from('<BQHI', data, offset)
            assert (opcode, chan, length) == (Opcode.MESSAGE_INDEX, channel_id, 6 + rlen)
            pairs = np.frombuffer(data, '<u8', rlen // 8, offset + 15).reshape(-1, 2)
            for log_time, rec_offset in pairs:
                op, _, chan2, seq, t, pub = struct.unpack_from('<BQHIQQ', records,
                                                               int(rec_offset))
                assert (op, chan2, t) == (Opcode.MESSAGE, channel_id, log_time)
                found.append((info.channels[chan2].topic, t, pub, seq))
            times += list(pairs[:, 0])
        assert (min(times), max(times)) == (start, end) == (index.message_start_time,
                                                            index.message_end_time)
    assert sorted(found) == sorted(w[:4] for w in written)
    counts = {info.channels[c].topic: n
              for c, n in info.statistics.channel_message_counts.items()}
    assert counts == {'/rig/accel': 1500, '/twin/state': 1100}


def test_unfinished_direct_file_reads_back_to_its_last_flushed_chunk(tmp_path):
    """Cut anywhere: exactly the messages of the chunk records written whole read back."""
    path = tmp_path / 'x.mcap'
    rec = McapRecorder(path, flush_interval_s=None)
    rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
    ends, count = [], 0
    for chunk in range(6):
        for i in range(50):
            rec.write('/drive/command', {'data': float(count)}, T0 + count)
            count += 1
        rec.flush()
        ends.append((os.path.getsize(path), count))
    data = path.read_bytes()           # never finished: no summary, no footer
    rec.finish()
    cuts = []
    for (end, n), (next_end, next_n) in zip(ends, ends[1:]):
        # at a flush; inside the next chunk record; inside its message index (the chunk
        # record is whole then: its messages read back)
        cuts += [(end, n), (end + 20, n), (next_end - 5, next_n)]
    for cut, n in cuts:
        part = tmp_path / 'part.mcap'
        part.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            got = [t for _, _, t, _, _ in iter_messages(part)]
        assert got == [T0 + k for k in range(n)], cut
        assert any(w.category is RecordingWarning for w in caught), (cut, caught)


def test_raw_writer_checks_like_write_raw(tmp_path):
    with McapRecorder(tmp_path / 'x.mcap') as rec:
        rec.add_channel('/drive/command', 'std_msgs/msg/Float64')
        put = rec.raw_writer('/drive/command')
        with pytest.raises(RecordingError, match=r'sequence=4294967296 is outside'):
            put(b'\x00\x01\x00\x00' + bytes(8), T0, T0, 2 ** 32)
        with pytest.raises(RecordingError, match='publish_time_ns must be an integer'):
            put(b'\x00\x01\x00\x00' + bytes(8), T0, 1.5)
        with pytest.raises(RecordingError, match='serialised CDR bytes'):
            put('text', T0, T0, 1)
        put(b'\x00\x01\x00\x00' + bytes(8), T0, T0, 1)
        assert rec.message_counts == {'/drive/command': 1}
        with pytest.raises(RecordingError, match='no channel'):
            rec.raw_writer('/nope')
    with pytest.raises(RecordingError, match='already finished'):
        put(b'\x00\x01\x00\x00' + bytes(8), T0, T0, 2)
    with open(tmp_path / 'x.mcap', 'rb') as f:
        assert [m.sequence for *_, m in make_reader(f).iter_messages()] == [1]


def test_unknown_engine_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match=r"engine='fast' is not one of \('direct', 'mcap'\)"):
        McapRecorder(tmp_path / 'x.mcap', engine='fast')


def test_summary_takes_counts_and_spans_from_the_message_indexes(tmp_path):
    path = tmp_path / 'x.mcap'
    written = _engine_file(path, 'direct', 'zstd')     # times jittered, not sorted
    info = summary(path)
    for topic in ('/rig/accel', '/twin/state'):
        times = [t for name, t, *_ in written if name == topic]
        got = info['topics'][topic]
        assert (got['count'], got['start_ns'], got['end_ns']) == (len(times), min(times),
                                                                  max(times))
    assert info['message_count'] == len(written) and info['indexed']
    data = bytearray(path.read_bytes())
    with open(path, 'rb') as f:
        offset = next(iter(make_reader(f).get_summary().chunk_indexes[2]
                           .message_index_offsets.values()))
    data[offset] = Opcode.METADATA                       # not a message index any more
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=f'damaged message index .*byte {offset}.*recover'):
        summary(bad)

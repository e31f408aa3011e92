"""RecorderNode: raw live recording to MCAP, read back with rosbags and core iter_messages.

Every test has its own rclpy Context (``rclpy.init(context=ctx)``), nodes and executor on
it, bounded spinning, and shutdown at teardown. The process gets its own DDS domain
(from the pid, as the shared conftest does) limited to this host.
"""
from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

os.environ['ROS_DOMAIN_ID'] = os.environ.get('DRILL_TWIN_TEST_DOMAIN',
                                             str(1 + os.getpid() % 100))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import get_typestore, Stores  # noqa: E402
import yaml  # noqa: E402

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from sensor_msgs.msg import Imu, JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from conftest import spin_for, spin_until  # noqa: E402
from drill_twin.errors import ConfigError, RecordingError  # noqa: E402
from drill_twin.recording.reader import iter_messages  # noqa: E402
from drill_twin.recording.summary import summary  # noqa: E402
from drill_twin.nodes.qos import offered_qos_yaml, subscription_qos  # noqa: E402
from drill_twin.nodes.recorder import installed_definition, RecorderNode  # noqa: E402

BEST_EFFORT = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# topic -> (type, offered QoS, expected reliability string)
STREAMS = {
    '/t/imu': (Imu, BEST_EFFORT, 'best_effort'),
    '/t/joint': (JointState, RELIABLE, 'reliable'),
    '/t/f64': (Float64, LATCHED, 'reliable'),
    '/t/wrench': (WrenchStamped, BEST_EFFORT, 'best_effort'),
}
TYPE_NAMES = {Imu: 'sensor_msgs/msg/Imu', JointState: 'sensor_msgs/msg/JointState',
              Float64: 'std_msgs/msg/Float64', WrenchStamped: 'geometry_msgs/msg/WrenchStamped'}


# -- fixtures and helpers ------------------------------------------------------------------
@pytest.fixture
def ctx(ros_context):
    """The shared private Context of test/conftest.py."""
    return ros_context


@pytest.fixture
def executor(ctx):
    ex = SingleThreadedExecutor(context=ctx)
    yield ex
    ex.shutdown(timeout_sec=1.0)


def make_recorder(ctx, path, **params) -> RecorderNode:
    overrides = [Parameter('output', value=str(path)),
                 Parameter('discovery_period', value=0.1)]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return RecorderNode(f'recorder_{os.getpid()}_{time.monotonic_ns() % 10**9}',
                        context=ctx, parameter_overrides=overrides)


def message(cls, i: int):
    """A message of ``cls`` whose payload identifies ``i``."""
    if cls is Float64:
        return Float64(data=i + 0.5)
    if cls is Imu:
        m = Imu()
        m.header.stamp.sec, m.header.stamp.nanosec = 100 + i, 1000 * i
        m.header.frame_id = 'stator'
        m.linear_acceleration.x, m.linear_acceleration.y = 0.25 * i, -0.5 * i
        m.orientation_covariance[0] = -1.0
        return m
    if cls is JointState:
        m = JointState()
        m.header.stamp.sec = i
        m.name = ['rotor_x', 'rotor_y', 'rotor_twist']
        m.position = [1e-3 * i, -1e-3 * i, 0.125 * i]
        m.velocity = [float(i), 0.0, -float(i)]
        return m
    m = WrenchStamped()
    m.header.stamp.sec = i
    m.wrench.force.x, m.wrench.torque.z = 2.0 * i, -0.125 * i
    return m


def key(topic: str, msg) -> tuple:
    """Comparable payload of a decoded message (rclpy, rosbags or mcap_ros2 object)."""
    cls = STREAMS[topic][0]
    if cls is Float64:
        return (msg.data,)
    if cls is Imu:
        return (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id,
                msg.linear_acceleration.x, msg.linear_acceleration.y,
                float(msg.orientation_covariance[0]))
    if cls is JointState:
        return (msg.header.stamp.sec, tuple(msg.name), tuple(float(v) for v in msg.position),
                tuple(float(v) for v in msg.velocity))
    return (msg.header.stamp.sec, msg.wrench.force.x, msg.wrench.torque.z)


def publishers(node: Node, topics=STREAMS) -> dict:
    return {t: node.create_publisher(STREAMS[t][0], t, STREAMS[t][1]) for t in topics}


def wait_joined(executor, recorder, pubs, timeout=10.0) -> None:
    ok = spin_until(executor, lambda: set(pubs) <= set(recorder.recorded_topics) and all(
        p.get_subscription_count() >= 1 for p in pubs.values()), timeout)
    assert ok, f'recorder joined only {recorder.recorded_topics}'


def publish_all(executor, pubs, n: int) -> dict:
    """Publish n messages per topic in small bursts, spinning in between."""
    sent = {t: [] for t in pubs}
    for i in range(n):
        for topic, pub in pubs.items():
            msg = message(STREAMS[topic][0], i)
            pub.publish(msg)
            sent[topic].append(key(topic, msg))
        if i % 10 == 9:
            spin_for(executor, 0.0)
    return sent


def read_rosbags(path: Path) -> dict:
    out = {}
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([path], default_typestore=store) as reader:
        for conn in reader.connections:
            out[conn.topic] = {'type': conn.msgtype, 'qos': conn.ext.offered_qos_profiles,
                               'msgs': [], 'times': []}
        for conn, timestamp, raw in reader.messages():
            out[conn.topic]['msgs'].append(reader.deserialize(raw, conn.msgtype))
            out[conn.topic]['times'].append(timestamp)
    return out


# -- tests ---------------------------------------------------------------------------------
@pytest.mark.parametrize('engine', ['direct', 'mcap'])
def test_records_exactly_what_was_published(ctx, executor, tmp_path, engine):
    path = tmp_path / 'live.mcap'
    pub_node = Node('rec_test_pub', context=ctx)
    pubs = publishers(pub_node)
    recorder = make_recorder(ctx, path, topics=list(STREAMS), writer_engine=engine)
    executor.add_node(pub_node)
    executor.add_node(recorder)
    wait_joined(executor, recorder, pubs)
    n = 150
    sent = publish_all(executor, pubs, n)
    assert spin_until(executor, lambda: all(
        recorder.message_counts.get(t, 0) >= n for t in STREAMS), 10.0), \
        recorder.message_counts
    recorder.close()
    assert recorder.message_counts == {t: n for t in STREAMS}

    # rosbags: an independent MCAP parser, .msg parser and CDR decoder.
    bag = read_rosbags(path)
    assert set(bag) == set(STREAMS)
    for topic, (cls, _, reliability) in STREAMS.items():
        got = bag[topic]
        assert got['type'] == TYPE_NAMES[cls]
        assert [key(topic, m) for m in got['msgs']] == sent[topic]
        assert all(b >= a for a, b in zip(got['times'], got['times'][1:]))
        assert [q.reliability.name.lower() for q in got['qos']] == [reliability]
    assert bag['/t/f64']['qos'][0].durability.name.lower() == 'transient_local'

    # core reader: log times per topic monotonic, publish time = source stamp <= log time.
    per_topic = {t: [] for t in STREAMS}
    for topic, type_name, log_ns, pub_ns, msg in iter_messages(path):
        per_topic[topic].append((log_ns, pub_ns, key(topic, msg)))
    for topic, rows in per_topic.items():
        assert [r[2] for r in rows] == sent[topic]
        logs = [r[0] for r in rows]
        assert logs == sorted(logs)
        assert all(0 < pub <= log for log, pub, _ in rows)
        assert any(pub != log for log, pub, _ in rows)  # the source timestamp, not a copy
    info = summary(path)
    assert info['indexed'] and info['chunk_count'] >= 1 and info['compression'] == ['zstd']
    for topic, (_, _, reliability) in STREAMS.items():
        profiles = yaml.safe_load(info['topics'][topic]['offered_qos_profiles'])
        assert [p['reliability'] for p in profiles] == [reliability]
        assert recorder.offered_qos[topic] == info['topics'][topic]['offered_qos_profiles']
    recorder.destroy_node()
    pub_node.destroy_node()


def test_subscription_qos_matches_offers(ctx, executor, tmp_path):
    pub_node = Node('rec_test_pub_qos', context=ctx)
    pubs = publishers(pub_node)
    recorder = make_recorder(ctx, tmp_path / 'qos.mcap', topics=list(STREAMS), queue_depth=777)
    executor.add_node(pub_node)
    executor.add_node(recorder)
    wait_joined(executor, recorder, pubs)
    for topic, (_, offered, _) in STREAMS.items():
        qos = recorder._subs[topic].qos_profile
        assert qos.reliability == offered.reliability
        assert qos.durability == offered.durability
        assert qos.depth == 777
    # A topic with a reliable and a best-effort publisher is recorded best effort.
    rel = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    assert subscription_qos([rel, BEST_EFFORT], 5).reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([rel, rel], 5).reliability == ReliabilityPolicy.RELIABLE
    # Profiles as the graph reports them (unset durations come back infinite).
    offered = [pub_node.get_publishers_info_by_topic(t)[0].qos_profile
               for t in ('/t/joint', '/t/f64')]
    parsed = yaml.safe_load(offered_qos_yaml(offered))
    assert [p['durability'] for p in parsed] == ['volatile', 'transient_local']
    assert parsed[0]['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
    assert parsed[0]['history'] == 'unknown'  # DDS does not propagate history/depth
    # A best-effort publisher joining a reliably recorded topic is reported.
    pub_node.create_publisher(JointState, '/t/joint', BEST_EFFORT)
    assert spin_until(executor, lambda: '/t/joint#qos' in recorder._warned, 5.0)
    assert list(parsed[0]) == ['history', 'depth', 'reliability', 'durability', 'deadline',
                               'lifespan', 'liveliness', 'liveliness_lease_duration',
                               'avoid_ros_namespace_conventions']
    recorder.destroy_node()
    pub_node.destroy_node()


def test_selection_exclude_hidden_and_late_topics(ctx, executor, tmp_path):
    pub_node = Node('rec_test_pub_sel', context=ctx)
    pubs = publishers(pub_node, ['/t/imu', '/t/f64'])
    hidden = pub_node.create_publisher(Float64, '/_hidden/f64', 10)
    everything = make_recorder(ctx, tmp_path / 'all.mcap', exclude=['/t/f64'])
    only = make_recorder(ctx, tmp_path / 'only.mcap', topics=['/t/f64', '/t/wrench'])
    for node in (pub_node, everything, only):
        executor.add_node(node)
    assert spin_until(executor, lambda: '/t/imu' in everything.recorded_topics
                      and '/t/f64' in only.recorded_topics, 10.0)
    # A topic that appears later is joined by the discovery timer.
    late = pub_node.create_publisher(WrenchStamped, '/t/wrench', BEST_EFFORT)
    assert spin_until(executor, lambda: '/t/wrench' in only.recorded_topics
                      and '/t/wrench' in everything.recorded_topics
                      and late.get_subscription_count() >= 2, 10.0)
    hidden.publish(Float64(data=1.0))
    pubs['/t/imu'].publish(message(Imu, 1))
    pubs['/t/f64'].publish(message(Float64, 1))
    late.publish(message(WrenchStamped, 1))
    assert spin_until(executor, lambda: only.message_counts.get('/t/wrench', 0) == 1
                      and everything.message_counts.get('/t/wrench', 0) == 1, 5.0)
    assert '/t/f64' not in everything.recorded_topics
    assert '/_hidden/f64' not in everything.recorded_topics
    assert only.recorded_topics == ['/t/f64', '/t/wrench']
    everything.close()
    only.close()
    assert set(summary(tmp_path / 'only.mcap')['topics']) == {'/t/f64', '/t/wrench'}
    recorded = set(summary(tmp_path / 'all.mcap')['topics'])
    assert {'/t/imu', '/t/wrench'} <= recorded and '/t/f64' not in recorded
    # /rosout and /parameter_events use types that are not embedded: their definitions
    # come from the installed .msg files.
    assert '/rosout' in recorded
    for node in (everything, only, pub_node):
        node.destroy_node()


def test_installed_definition_for_non_embedded_type():
    text = installed_definition('rcl_interfaces/msg/ParameterEvent')
    assert text is not None
    assert '\nMSG: rcl_interfaces/Parameter\n' in text
    assert '\nMSG: builtin_interfaces/Time\n' in text
    assert installed_definition('no_such_pkg/msg/Nothing') is None


def test_refuses_to_overwrite(ctx, tmp_path):
    path = tmp_path / 'exists.mcap'
    path.write_bytes(b'precious')
    with pytest.raises(RecordingError, match='refusing to overwrite'):
        make_recorder(ctx, path)
    assert path.read_bytes() == b'precious'
    node = make_recorder(ctx, path, overwrite=True)
    node.destroy_node()
    assert summary(path)['indexed']
    with pytest.raises(ConfigError, match='compression'):
        make_recorder(ctx, tmp_path / 'x.mcap', compression='gzip')
    with pytest.raises(ConfigError, match="writer_engine.*'direct', 'mcap'"):
        make_recorder(ctx, tmp_path / 'x.mcap', writer_engine='fast')


def _recorder_cmd(*params: str) -> list[str]:
    exe = Path(sys.executable).with_name('recorder')
    head = [str(exe)] if exe.exists() else [sys.executable, '-m', 'drill_twin.nodes.recorder']
    args = ['--ros-args']
    for p in params:
        args += ['-p', p]
    return head + args


def test_unwritable_output_exits_nonzero_without_traceback(tmp_path):
    bad = tmp_path / 'no_such_dir' / 'x.mcap'
    proc = subprocess.run(_recorder_cmd(f'output:={bad}'), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert 'Traceback' not in proc.stderr + proc.stdout
    assert 'cannot create recording' in proc.stderr + proc.stdout
    assert not bad.parent.exists()


@pytest.mark.parametrize('sig', [
    pytest.param(signal.SIGTERM, id='SIGTERM'),
    pytest.param(signal.SIGINT, id='SIGINT', marks=pytest.mark.slow)])
def test_signalled_recorder_leaves_complete_indexed_file(ctx, executor, tmp_path, sig):
    path = tmp_path / 'signalled.mcap'
    proc = subprocess.Popen(
        _recorder_cmd(f'output:={path}', 'topics:=[/t/joint,/t/imu]',
                      'discovery_period:=0.1', 'flush_interval:=0.2'),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        pub_node = Node('rec_test_pub_sig', context=ctx)
        pubs = publishers(pub_node, ['/t/joint', '/t/imu'])
        executor.add_node(pub_node)
        assert spin_until(executor, lambda: all(
            p.get_subscription_count() >= 1 for p in pubs.values()), 30.0), 'no recorder'
        # Discovery is asynchronous on both sides: give the writer -> reader match time.
        spin_for(executor, 0.5)
        sent = publish_all(executor, {'/t/joint': pubs['/t/joint']}, 100)
        for i in range(20):
            pubs['/t/imu'].publish(message(Imu, i))
        spin_until(executor, lambda: False, 1.0)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    assert 'Traceback' not in out
    info = summary(path)
    assert info['indexed'], out
    assert info['topics']['/t/joint']['count'] == 100
    got = [key('/t/joint', m) for t, _, _, _, m in iter_messages(path, ['/t/joint'])]
    assert got == sent['/t/joint']
    bag = read_rosbags(path)
    assert len(bag['/t/joint']['msgs']) == 100
    pub_node.destroy_node()

"""The Foxglove bridge seen by a real WebSocket client, and the shipped lab layout.

The client (test/foxglove_client.py) speaks the Foxglove protocol with ``websockets``;
payloads are decoded with rosbags' CDR decoder, independent of rclpy and of the SDK.
"""
from __future__ import annotations

import json
from pathlib import Path
import re

import pytest
from rosbags.typesys import get_typestore, Stores

from drill_twin.contract import CONTRACT, msgdefs
from drill_twin.errors import ConfigError
from drill_twin.nodes.foxglove_bridge import FoxgloveBridgeNode, parse_address
from foxglove_client import FoxgloveClient
from test_foreign_readers import foxglove as foxglove_js  # noqa: F401 - installs test/js

LAYOUT = Path(__file__).resolve().parents[1] / 'config' / 'foxglove' / 'lab_layout.json'
STORE = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture
def bridge(lab):
    return lab.add(FoxgloveBridgeNode, params={'port': 0, 'discovery_period': 0.1})


@pytest.fixture
def clients():
    made: list[FoxgloveClient] = []
    yield made
    for c in made:
        c.close()


def imu(i: int):
    from sensor_msgs.msg import Imu
    msg = Imu()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1, i * 1000
    msg.header.frame_id = 'stator'
    msg.linear_acceleration.x = float(i)
    return msg


def test_parse_address():
    assert parse_address(None) == ('127.0.0.1', 8765)
    assert parse_address('9000') == ('127.0.0.1', 9000)
    assert parse_address('0.0.0.0:8766') == ('0.0.0.0', 8766)
    for bad in ('70000', 'host:', 'x:y', ':80'):
        with pytest.raises(ConfigError, match='HOST:'):
            parse_address(bad)


def test_topics_advertised_with_ros2msg_schemas_and_withdrawn(lab, bridge, clients):
    from std_msgs.msg import Float64
    from sensor_msgs.msg import Imu
    probe = lab.probe()
    accel = probe.create_publisher(Imu, '/rig/accel', 10)
    probe.create_publisher(Float64, '/_hidden', 10)
    client = FoxgloveClient(bridge.port)
    clients.append(client)
    # safe by default: no client publishing, services or parameters
    assert client.server_info['capabilities'] == []
    assert lab.spin_until(lambda: '/rig/accel' in client.channels, 10)
    ch = client.channels['/rig/accel']
    assert (ch['schemaName'], ch['schemaEncoding'], ch['encoding']) == (
        'sensor_msgs/msg/Imu', 'ros2msg', 'cdr')
    assert ch['schema'] == msgdefs.schema_text('sensor_msgs/msg/Imu')
    # a topic that appears later is advertised too; a non-embedded type carries the
    # installed definition (as the recorder stores it)
    probe.create_publisher(Float64, '/drive/command', 10)
    assert lab.spin_until(lambda: '/drive/command' in client.channels, 10)
    assert lab.spin_until(lambda: '/rosout' in client.channels, 10)
    rosout = client.channels['/rosout']
    assert rosout['schemaName'] == 'rcl_interfaces/msg/Log'
    assert 'MSG: builtin_interfaces/Time' in rosout['schema']
    assert '/_hidden' not in client.channels
    # the last publisher leaves: the channel is withdrawn
    probe.destroy_publisher(accel)
    assert lab.spin_until(lambda: ch['id'] in client.unadvertised, 10)
    assert '/rig/accel' not in bridge.served_topics


def foxglove_decode(schema: str, payloads: list[bytes]) -> list[dict]:
    """Decode with Foxglove's own ROS 2 readers (test/js/decode_cdr.mjs)."""
    import base64
    import shutil
    import subprocess
    script = Path(__file__).with_name('js') / 'decode_cdr.mjs'
    text = json.dumps([{'schema': schema,
                        'payloads': [base64.b64encode(p).decode() for p in payloads]}])
    done = subprocess.run([shutil.which('node'), str(script)], input=text,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)[0]


@pytest.mark.usefixtures('foxglove_js')
def test_1khz_stream_delivered_as_published_cdr(lab, bridge, clients):
    from sensor_msgs.msg import Imu
    from drill_twin.nodes.qos import stream_qos
    probe = lab.probe()
    pub = probe.create_publisher(Imu, '/rig/accel', stream_qos(1000.0))
    raw: list[bytes] = []
    probe.create_subscription(Imu, '/rig/accel', raw.append, stream_qos(1000.0), raw=True)
    client = FoxgloveClient(bridge.port)
    clients.append(client)
    assert lab.spin_until(lambda: '/rig/accel' in client.channels, 10)
    client.subscribe('/rig/accel')
    assert lab.spin_until(lambda: pub.get_subscription_count() > 1, 10)
    lab.spin_for(0.3)
    n, sent = 2000, []

    def tick():
        if len(sent) < n:
            pub.publish(imu(len(sent)))
            sent.append(len(sent))
    probe.create_timer(0.001, tick)
    assert lab.spin_until(lambda: len(sent) == n, 30)
    lab.spin_until(lambda: client.count('/rig/accel') >= n, 3)
    got = client.messages.get('/rig/accel', [])
    assert len(got) >= 0.99 * n, f'{len(got)} of {n} delivered'
    payloads = [p for _, _, p in got]
    # the bytes a raw ROS subscriber receives (CDR padding included): no re-encoding
    assert set(payloads) <= set(raw)
    decoded = [STORE.deserialize_cdr(p, 'sensor_msgs/msg/Imu') for p in payloads]
    xs = [m.linear_acceleration.x for m in decoded]
    assert xs == sorted(xs) and decoded[-1].header.frame_id == 'stator'
    assert all(m.header.stamp.nanosec == int(m.linear_acceleration.x) * 1000 for m in decoded)
    # Foxglove's app decodes the channel natively from its advertised schema
    native = foxglove_decode(client.channels['/rig/accel']['schema'], payloads[:200])
    assert [m['linear_acceleration']['x'] for m in native] == xs[:200]
    assert native[0]['header']['frame_id'] == 'stator'


@pytest.mark.slow
def test_slow_client_throttled_recorder_loses_nothing(lab, clients, tmp_path):
    from std_msgs.msg import Float64MultiArray
    from drill_twin.nodes.qos import stream_qos
    from drill_twin.nodes.recorder import RecorderNode
    out = tmp_path / 'rec.mcap'
    recorder = lab.add(RecorderNode, params={'output': str(out), 'topics': ['/big'],
                                             'discovery_period': 0.1})
    bridge = lab.add(FoxgloveBridgeNode, params={'port': 0, 'discovery_period': 0.1,
                                                 'backlog': 8})
    probe = lab.probe()
    pub = probe.create_publisher(Float64MultiArray, '/big', stream_qos(1000.0))
    slow = FoxgloveClient(bridge.port, reading=False, rcvbuf=4096)
    clients.append(slow)
    assert lab.spin_until(lambda: '/big' in slow.channels and '/big' in
                          recorder.recorded_topics, 10)
    slow.subscribe('/big')
    assert lab.spin_until(lambda: pub.get_subscription_count() >= 2, 10)
    lab.spin_for(0.3)
    n = 3000
    msg = Float64MultiArray(data=[0.5] * 4000)   # 32 kB: the client's socket fills at once
    for i in range(n):
        msg.data[0] = float(i)
        pub.publish(msg)
        if i % 20 == 0:
            lab.spin_for(0.005)
    assert lab.spin_until(lambda: recorder.message_counts.get('/big', 0) == n, 30)
    assert lab.spin_until(lambda: bridge.slow_client_events >= 1, 10)
    recorder.close()
    from mcap_ros2.reader import read_ros2_messages
    values = [m.ros_msg.data[0] for m in read_ros2_messages(str(out))]
    assert values == [float(i) for i in range(n)]


def test_port_in_use_is_one_line_error(lab, bridge):
    with pytest.raises(ConfigError, match='cannot serve on 127.0.0.1'):
        lab.add(FoxgloveBridgeNode, params={'port': bridge.port}, node_name='second')


def test_client_publish_only_when_enabled(lab, clients):
    from std_msgs.msg import Float64
    bridge = lab.add(FoxgloveBridgeNode, params={'port': 0, 'client_publish': True})
    client = FoxgloveClient(bridge.port)
    clients.append(client)
    assert client.server_info['capabilities'] == ['clientPublish']
    got = []
    lab.probe().create_subscription(Float64, '/drive/command', got.append, 10)
    client.send({'op': 'advertise', 'channels': [{
        'id': 5, 'topic': '/drive/command', 'encoding': 'cdr',
        'schemaName': 'std_msgs/msg/Float64', 'schemaEncoding': 'ros2msg',
        'schema': msgdefs.schema_text('std_msgs/msg/Float64')}]})
    payload = bytes(STORE.serialize_cdr(
        STORE.types['std_msgs/msg/Float64'](data=2.5), 'std_msgs/msg/Float64'))
    import struct
    lab.spin_for(0.5)
    for _ in range(20):
        client.send(struct.pack('<BI', 1, 5) + payload)   # opcode 1: message data
        if lab.spin_until(lambda: bool(got), 0.5):
            break
    assert got and got[0].data == 2.5


# -- layout -------------------------------------------------------------------------------
def test_layout_names_real_topics_and_fields():
    layout = json.loads(LAYOUT.read_text())
    assert set(layout) >= {'configById', 'layout', 'globalVariables'}
    panels = layout['configById']
    kinds = {pid.split('!')[0] for pid in panels}
    assert {'Plot', 'DiagnosticSummary'} <= kinds

    def leaves(node):
        if isinstance(node, str):
            yield node
        else:
            yield from leaves(node['first'])
            yield from leaves(node['second'])
    assert set(leaves(layout['layout'])) == set(panels)
    types = {name: t.type for name, t in CONTRACT.items()}
    # the analysis node's outputs (nodes/analysis.py)
    types.update({'/analysis/psd': 'std_msgs/msg/Float64MultiArray',
                  '/analysis/accel_filtered': 'geometry_msgs/msg/Vector3Stamped',
                  '/analysis/twin_accel_filtered': 'geometry_msgs/msg/Vector3Stamped',
                  '/analysis/metrics': 'diagnostic_msgs/msg/DiagnosticArray',
                  '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'})
    scripts = {re.search(r'output = "([^"]+)"', s['sourceCode']).group(1)
               for s in layout['userNodes'].values()}
    series = [p for c in panels.values() for p in c.get('paths', [])]
    paths = [p['value'] for p in series] + [p['xValuePath'] for p in series
                                            if p.get('xValuePath')]
    paths += [c['xAxisPath']['value'] for c in panels.values() if c.get('xAxisPath')]
    paths += [c['topicPath'] for c in panels.values() if c.get('topicPath')]
    assert len(paths) > 10
    for path in paths:
        topic, _, fields = path.partition('.')
        if topic in scripts:
            continue
        assert topic in types, path
        check_path(types[topic], fields, path)
    assert panels['DiagnosticSummary!diag']['topicToRender'] == '/diagnostics'
    orbit = [c for c in panels.values() if c.get('xAxisVal') == 'custom']
    assert orbit and all(c.get('axisScalesMode') == 'lockedScales' for c in orbit)
    # the layout's scripts: the PSD rows are rows of /analysis/psd, and the plotted fields
    # are fields the scripts output; the stator circle has the model's clearance
    from drill_twin.analysis.live import PSD_ROWS
    from drill_twin.config import Config
    code = {re.search(r'output = "([^"]+)"', s['sourceCode']).group(1): s['sourceCode']
            for s in layout['userNodes'].values()}
    assert set(re.findall(r'row\("(\w+)"\)', code['/studio_script/psd'])) <= set(PSD_ROWS)
    for path in paths:
        topic, _, field = path.partition('.')
        if topic in code:
            name = re.sub(r'\[.*', '', field)         # an array field: its name
            assert re.search(rf'\b{name}: number', code[topic]), path
    radius = re.search(r'RADIUS = ([0-9.e-]+);', code['/studio_script/stator']).group(1)
    assert float(radius) == Config().clearance


def check_path(type_name: str, path: str, whole: str) -> None:
    """Every step of a Foxglove message path (``a.b[0]``, ``position[:]``) is a real field."""
    for step in path.split('.'):
        name = re.sub(r'\[.*\]$', '', step)
        fields = {f.name: f for f in msgdefs.message_fields(type_name)}
        assert name in fields, f'{whole}: {type_name} has no field {name!r}'
        if not fields[name].is_primitive:
            type_name = fields[name].type

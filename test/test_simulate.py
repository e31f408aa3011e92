"""`drill-twin simulate`: the recording a user gets, read back by independent readers."""
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from drill_twin.cli.main import main

EXPECTED = {
    '/drive/command': 'std_msgs/msg/Float64',
    '/drive/state': 'sensor_msgs/msg/JointState',
    '/rig/accel': 'sensor_msgs/msg/Imu',
    '/rig/torque': 'geometry_msgs/msg/WrenchStamped',
    '/rig/truth': 'sensor_msgs/msg/JointState',
    '/twin/mud_force': 'geometry_msgs/msg/WrenchStamped',
    '/twin/contact_force': 'geometry_msgs/msg/WrenchStamped',
}


def _simulate(tmp_path: Path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    assert main(['simulate', '--out', str(out), '--no-progress', *extra]) == 0
    return out


def _read_all(path: Path) -> dict:
    """Decode every message with rosbags (independent of our writer and of mcap_ros2)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    data: dict = {}
    with AnyReader([path], default_typestore=store) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t_log, raw in reader.messages():
            data.setdefault(conn.topic, []).append((t_log, reader.deserialize(raw, conn.msgtype)))
    return {'types': types, 'messages': data}


@pytest.fixture(scope='module')
def run_100rpm(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('sim')
    path = _simulate(tmp, 'r100.mcap', '--duration', '4', '--speed-rpm', '100',
                     '--seed', '7')
    return path, _read_all(path)


def test_topics_types_counts_and_rates(run_100rpm):
    _, rec = run_100rpm
    assert rec['types'] == EXPECTED
    msgs = rec['messages']
    assert {t: len(v) for t, v in msgs.items()} == {
        '/drive/command': 1, '/drive/state': 400, '/rig/accel': 4000, '/rig/torque': 4000,
        '/rig/truth': 4000, '/twin/mud_force': 4000, '/twin/contact_force': 4000}
    for topic, rate in [('/rig/accel', 1000.0), ('/rig/truth', 1000.0), ('/drive/state', 100.0)]:
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                           for _, m in msgs[topic]])
        assert np.all(np.diff(stamps) == round(1e9 / rate))   # exact DAQ clock
        log = np.array([t for t, _ in msgs[topic]])
        assert np.array_equal(log, stamps)                      # offline: log time = stamp


def test_message_contents_follow_the_contract(run_100rpm):
    _, rec = run_100rpm
    msgs = rec['messages']
    truth = msgs['/rig/truth'][-1][1]
    assert list(truth.name) == ['rotor_x', 'rotor_y', 'rotor_twist']
    assert len(truth.position) == len(truth.velocity) == len(truth.effort) == 3
    drive = msgs['/drive/state'][-1][1]
    assert list(drive.name) == ['top_drive']
    assert drive.velocity[0] == pytest.approx(100 * math.pi / 30, rel=1e-3)  # ramped up
    imu = msgs['/rig/accel'][0][1]
    assert imu.header.frame_id == 'stator'
    assert imu.orientation_covariance[0] == -1 and imu.angular_velocity_covariance[0] == -1
    assert imu.linear_acceleration_covariance[0] == pytest.approx(0.02 ** 2)
    cmd = msgs['/drive/command'][0][1]
    assert cmd.data == pytest.approx(100 * math.pi / 30)
    # the rotor stays inside the stator (penetration of the penalty contact < 1 mm)
    r = [math.hypot(m.position[0], m.position[1]) for _, m in msgs['/rig/truth']]
    assert max(r) < 0.016


def test_cdr_decodes_with_rclpy_too(run_100rpm):
    """The bytes are real CDR of the ROS types: rclpy's own deserializer accepts them."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, JointState
    path, rec = run_100rpm
    classes = {'/rig/accel': Imu, '/rig/truth': JointState}
    seen = {}
    with open(path, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(classes)):
            seen.setdefault(channel.topic, deserialize_message(message.data,
                                                               classes[channel.topic]))
    assert seen['/rig/truth'].name == ['rotor_x', 'rotor_y', 'rotor_twist']
    first = rec['messages']['/rig/accel'][0][1]
    assert seen['/rig/accel'].linear_acceleration.x == first.linear_acceleration.x


def test_same_seed_same_file_other_seed_other_noise(tmp_path):
    # same file name in three folders: rosbag2 metadata records the file name
    for d in 'abc':
        (tmp_path / d).mkdir()
    a = _simulate(tmp_path / 'a', 'run.mcap', '--duration', '1', '--seed', '3')
    b = _simulate(tmp_path / 'b', 'run.mcap', '--duration', '1', '--seed', '3')
    c = _simulate(tmp_path / 'c', 'run.mcap', '--duration', '1', '--seed', '4')
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (a, b, c)]
    assert digest[0] == digest[1]
    assert digest[0] != digest[2]
    ra, rc = _read_all(a)['messages'], _read_all(c)['messages']
    # the truth is the same physics; only the sensor noise differs
    assert [m.position[0] for _, m in ra['/rig/truth']] == \
        [m.position[0] for _, m in rc['/rig/truth']]
    assert ra['/rig/accel'][5][1].linear_acceleration.x != \
        rc['/rig/accel'][5][1].linear_acceleration.x


def test_speed_steps_are_commanded_and_followed(tmp_path):
    path = _simulate(tmp_path, 's.mcap', '--duration', '3', '--steps-rpm', '0:50,1.5:100')
    msgs = _read_all(path)['messages']
    assert [round(m.data, 4) for _, m in msgs['/drive/command']] == [5.236, 10.472]
    speeds = np.array([m.velocity[0] for _, m in msgs['/drive/state']])
    assert np.max(np.abs(np.diff(speeds))) <= 10.0 * 0.01 + 1e-9  # max_acceleration * 10 ms
    assert speeds[140] == pytest.approx(5.236, rel=1e-3)
    assert speeds[-1] == pytest.approx(10.472, rel=1e-3)


@pytest.mark.parametrize('args,fragment', [
    (['--set', 'unbalance.radius=0.2'], 'unbalance.radius = 0.2 is out of range'),
    (['--steps-rpm', '0:50,x'], '--steps-rpm'),
    (['--speed-rpm', '500'], 'above drive.max_speed'),
    (['--set', 'mud.enabled=perhaps'], 'mud.enabled'),
])
def test_bad_input_is_one_clear_line_and_status_2(tmp_path, capsys, args, fragment):
    out = tmp_path / 'x.mcap'
    assert main(['simulate', '--duration', '1', '--out', str(out), *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and 'Traceback' not in err
    assert not out.exists()


def test_existing_recording_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / 'keep.mcap'
    out.write_bytes(b'precious')
    assert main(['simulate', '--duration', '1', '--out', str(out)]) == 2
    assert out.read_bytes() == b'precious'
    assert 'overwrite' in capsys.readouterr().err

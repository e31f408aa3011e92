"""The raw CDR field readers the twin and the analysis subscribe with read what rclpy's
own deserialisation reads, for any frame, joint list and array lengths; a truncated
payload gives None or NaN, never an exception or a wrong number."""
from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, JointState

from drill_twin.nodes.raw import imu_accel, JointValues, wrench_torque_z

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
frames = st.text(st.characters(codec='utf-8', exclude_characters='\x00'), max_size=12)
stamps = st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 999_999_999))


def _ns(sec: int, nsec: int) -> int:
    return sec * 1_000_000_000 + nsec


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@settings(max_examples=200, deadline=None)
@given(frame=frames, stamp=stamps, ax=finite, ay=finite, cov=st.lists(finite, min_size=9,
                                                                     max_size=9))
def test_imu_reads_the_acceleration_and_its_variances(frame, stamp, ax, ay, cov):
    m = Imu()
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = ax, ay, 9.81
    m.linear_acceleration_covariance = cov
    m.angular_velocity.x = 7.0          # neighbouring fields must not leak in
    m.orientation_covariance = [3.0] * 9
    data = serialize_message(m)
    expected = (_ns(*stamp), frame.encode(), ax, ay, cov[0], cov[4])
    assert imu_accel(data) == expected
    unread = 4 * 8                      # linear_acceleration_covariance[5:9] is not read
    for cut in range(0, len(data)):
        assert imu_accel(data[:cut]) == (expected if cut >= len(data) - unread else None)


@settings(max_examples=100, deadline=None)
@given(frame=frames, stamp=stamps, tz=finite)
def test_wrench_reads_torque_z(frame, stamp, tz):
    m = WrenchStamped()
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.wrench.torque.z, m.wrench.torque.y, m.wrench.force.z = tz, 1.0, 2.0
    data = serialize_message(m)
    assert wrench_torque_z(data) == (_ns(*stamp), tz)
    assert all(wrench_torque_z(data[:cut]) is None for cut in range(len(data)))


names = st.lists(st.text(st.sampled_from('abxyz_'), min_size=0, max_size=7), max_size=6,
                 unique=True)


@settings(max_examples=300, deadline=None)
@given(frame=frames, stamp=stamps, joints=names, data=st.data())
def test_joint_state_values_by_name_for_any_layout(frame, stamp, joints, data):
    m = JointState(name=joints)
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    for field in ('position', 'velocity', 'effort'):   # empty, short or full arrays
        n = data.draw(st.sampled_from(sorted({0, min(1, len(joints)), len(joints)})))
        setattr(m, field, data.draw(st.lists(finite, min_size=n, max_size=n)))
    payload = serialize_message(m)
    wanted = data.draw(st.lists(st.sampled_from(joints + ['absent']), min_size=1, max_size=3))
    for field in ('position', 'velocity', 'effort'):
        values = getattr(m, field)
        expected = tuple(values[joints.index(j)] if j in joints and joints.index(j) <
                         len(values) else math.nan for j in wanted)
        read = JointValues(wanted, field)
        for _ in range(2):                          # parsed, then from the kept offsets
            t_ns, got = read(payload)
            assert t_ns == _ns(*stamp)
            assert all(map(_same, got, expected)), (field, got, expected)
        for cut in range(0, len(payload), 5):       # truncated: None, or NaN where cut off
            out = read(payload[:cut])
            assert out is None or all(_same(g, e) or math.isnan(g)
                                      for g, e in zip(out[1], expected))


def test_a_changed_joint_list_is_parsed_again():
    read = JointValues(('rotor_x', 'rotor_y'))
    first = JointState(name=['rotor_x', 'rotor_y'], position=[1.0, 2.0])
    swapped = JointState(name=['rotor_y', 'rotor_x'], position=[3.0, 4.0])
    assert read(serialize_message(first))[1] == (1.0, 2.0)
    assert read(serialize_message(swapped))[1] == (4.0, 3.0)

"""The public interface contract (DESIGN.md section 4) as constants, shared by every writer.

Topic names, message types, joint names, frame ids and the covariance convention live
here so the offline simulator, the live nodes and the readers cannot drift apart.
"""
from __future__ import annotations

# topic -> ROS 2 message type
TOPICS: dict[str, str] = {
    '/drive/command': 'std_msgs/msg/Float64',
    '/drive/state': 'sensor_msgs/msg/JointState',
    '/rig/accel': 'sensor_msgs/msg/Imu',
    '/rig/torque': 'geometry_msgs/msg/WrenchStamped',
    '/rig/truth': 'sensor_msgs/msg/JointState',
    '/twin/state': 'sensor_msgs/msg/JointState',
    '/twin/accel': 'sensor_msgs/msg/Imu',
    '/twin/mud_force': 'geometry_msgs/msg/WrenchStamped',
    '/twin/contact_force': 'geometry_msgs/msg/WrenchStamped',
}

ROTOR_JOINTS: tuple[str, str, str] = ('rotor_x', 'rotor_y', 'rotor_twist')
DRIVE_JOINT = 'top_drive'
STATOR_FRAME = 'stator'
CHUCK_FRAME = 'chuck'

# An Imu field that is not measured: covariance[0] = -1 (sensor_msgs/Imu convention).
UNUSED_COVARIANCE = (-1.0,) + (0.0,) * 8
# The accelerometer is two-axis (x-y); z is reported as 0 with this variance, in
# (m/s^2)^2, so that anything fusing /rig/accel treats z as unmeasured.
UNMEASURED_AXIS_VARIANCE = 1.0e9


def accel_covariance(variance: float) -> tuple[float, ...]:
    """Row-major 3x3 linear_acceleration_covariance for a two-axis accelerometer."""
    return (variance, 0.0, 0.0, 0.0, variance, 0.0, 0.0, 0.0, UNMEASURED_AXIS_VARIANCE)


def split_ns(t_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec) of builtin_interfaces/Time."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return sec, nsec

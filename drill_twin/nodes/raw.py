"""Fields of raw CDR payloads of the contract's per-sample types, read at their offsets.

A deserialised ``sensor_msgs/Imu`` costs ~18 us of CPU per message on the development
machine (its fields' type checks, three numpy covariance arrays), a ``JointState`` ~11 us,
against 0.6 and 1.5 us for the fields read here (bench/bench_raw_fields.py): at 1 kHz per
stream that is more than what the twin's and the analysis' callbacks do with the values. The nodes
subscribe with ``raw=True`` and read here only the fields they use, with :mod:`struct` at
the offsets of the XCDR1 layout (both byte orders; doubles aligned to 8 from byte 4, the
start of the CDR body after the encapsulation header). A payload too short for its
fields gives None; the callers count it like a non-finite sample.

>>> from rclpy.serialization import serialize_message
>>> from sensor_msgs.msg import Imu, JointState
>>> m = Imu(); m.header.frame_id = 'rig_imu'; m.header.stamp.sec = 2
>>> m.linear_acceleration.x, m.linear_acceleration.y = 0.25, -1.5
>>> imu_accel(serialize_message(m))[:4]
(2000000000, b'rig_imu', 0.25, -1.5)
>>> j = JointState(name=['a', 'b'], position=[1.0, 2.0], velocity=[3.0, 4.0])
>>> JointValues(('b', 'a'), 'velocity')(serialize_message(j))
(0, (4.0, 3.0))
"""
from __future__ import annotations

import math
import struct
from typing import Optional, Sequence

from drill_twin.contract.units import NS_PER_S

#: CDR offsets after a std_msgs/Header, from the 8-aligned start of the rest: Imu's
#: linear_acceleration (after orientation, 4 doubles, and angular_velocity, 3, with their
#: 9-double covariances), read with its covariance[0] (x) and [4] (y); WrenchStamped's
#: torque.z
IMU_ACCEL, IMU_COV_YY, IMU_TAIL = 200, 256, 264
WRENCH_TORQUE_Z, WRENCH_TAIL = 40, 48
_HEADER = {o: struct.Struct(o + 'iII') for o in '<>'}
_FOUR_DOUBLES = {o: struct.Struct(o + '4d') for o in '<>'}
_ONE_DOUBLE = {o: struct.Struct(o + 'd') for o in '<>'}
_UINT = {o: struct.Struct(o + 'I') for o in '<>'}
#: JointState's double sequences, in message order
JOINT_FIELDS = ('position', 'velocity', 'effort')


def header(data: bytes, tail: int) -> Optional[tuple[str, int, bytes, int]]:
    """(byte order, stamp ns, frame_id bytes, offset of the rest) of a CDR message that
    starts with a std_msgs/Header and holds ``tail`` bytes after it; None if shorter.
    The offset is 8-aligned (from byte 4), where a double that follows the header starts.
    """
    if len(data) < 16:
        return None
    order = '<' if data[1] & 1 else '>'
    sec, nsec, length = _HEADER[order].unpack_from(data, 4)
    end = 16 + length
    body = 4 + ((end - 4 + 7) & ~7)
    if length < 1 or body + tail > len(data):
        return None
    return order, sec * NS_PER_S + nsec, data[16:end - 1], body


def imu_accel(data: bytes) -> Optional[tuple[int, bytes, float, float, float, float]]:
    """(stamp ns, frame_id, a_x, a_y, var a_x, var a_y) of a raw ``sensor_msgs/Imu``."""
    head = header(data, IMU_TAIL)
    if head is None:
        return None
    order, t_ns, frame, body = head
    ax, ay, _, var_x = _FOUR_DOUBLES[order].unpack_from(data, body + IMU_ACCEL)
    var_y = _ONE_DOUBLE[order].unpack_from(data, body + IMU_COV_YY)[0]
    return t_ns, frame, ax, ay, var_x, var_y


def wrench_torque_z(data: bytes) -> Optional[tuple[int, float]]:
    """(stamp ns, torque.z) of a raw ``geometry_msgs/WrenchStamped``."""
    head = header(data, WRENCH_TAIL)
    if head is None:
        return None
    order, t_ns, _, body = head
    return t_ns, _ONE_DOUBLE[order].unpack_from(data, body + WRENCH_TORQUE_Z)[0]


class JointValues:
    """The ``field`` values of the named joints in raw ``sensor_msgs/JointState`` payloads.

    Calling it with a payload gives (stamp ns, values in ``names`` order), NaN for a joint
    the message does not list or whose array is shorter; None for a payload too short to
    parse. The joint list of a stream does not change, so the offsets are kept from the
    last message whose name section is byte-identical (one comparison per message).
    """

    def __init__(self, names: Sequence[str], field: str = 'position') -> None:
        self.names = tuple(names)
        self._skip = JOINT_FIELDS.index(field)     # double sequences before the field
        self._nan = (math.nan,) * len(self.names)
        self._key: Optional[tuple[int, bytes]] = None
        self._plan: tuple[str, int, int, tuple[int, ...]] = ('<', 0, 0, ())

    def __call__(self, data: bytes) -> Optional[tuple[int, tuple[float, ...]]]:
        head = header(data, 0)
        if head is None:
            return None
        order, t_ns, _, _ = head
        start = 4 + ((16 + len(head[2]) + 1 - 4 + 3) & ~3)   # the names' count, 4-aligned
        key = self._key
        if key is None or key[0] != start or not data.startswith(key[1], start):
            if not self._parse(data, order, start):
                return t_ns, self._nan
        order, offset, count, index = self._plan
        if offset + 8 * count > len(data):
            return t_ns, self._nan
        unpack = _ONE_DOUBLE[order].unpack_from
        return t_ns, tuple(unpack(data, offset + 8 * i)[0] if 0 <= i < count else math.nan
                           for i in index)

    def _parse(self, data: bytes, order: str, start: int) -> bool:
        """Walk the name strings and the double sequences before the field; False if the
        payload ends first."""
        uint = _UINT[order].unpack_from
        try:
            (n,) = uint(data, start)
            pos, names = start + 4, []
            for _ in range(n):
                pos = 4 + ((pos - 4 + 3) & ~3)
                (length,) = uint(data, pos)
                names.append(data[pos + 4:pos + 3 + length].decode('utf-8', 'replace'))
                pos += 4 + length
            names_end = pos
            for _ in range(self._skip + 1):
                pos = 4 + ((pos - 4 + 3) & ~3)
                (count,) = uint(data, pos)
                pos += 4
                if count:                   # the doubles start 8-aligned (none: no pad)
                    pos = 4 + ((pos - 4 + 7) & ~7)
                offset = pos
                pos += 8 * count
        except struct.error:
            return False
        if pos > len(data):
            return False
        index = tuple(names.index(j) if j in names else -1 for j in self.names)
        self._key = (start, bytes(data[start:names_end]))
        self._plan = (order, offset, count, index)
        return True

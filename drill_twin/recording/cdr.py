"""CDR payloads: the message encoder, the header-stamp peek and fixed-layout reading.

:func:`layout` takes a topic's byte layout from its first message, so later messages with
the same layout are read by slicing, without decoding.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import functools
import struct
from typing import Any, Callable, Optional

# mcap_ros2 has no public CDR encoder outside its own Writer, whose chunking and channel
# metadata cannot be set as rosbag2 files need; its Writer encodes with this function, so
# this is the one place that uses it.
from mcap_ros2._dynamic import serialize_dynamic

from drill_twin.contract import msgdefs
from drill_twin.contract.stamps import join_ns
from drill_twin.errors import RecordingError

__all__ = ['JOINT_FIELDS', 'LAYOUT_TYPES', 'Layout', 'encoder', 'has_header', 'header_stamp_ns',
           'layout']


def encoder(type_name: str) -> Callable[[Any], bytes]:
    """CDR encoder of an embedded type: ``msg`` (dict or object) -> payload bytes."""
    return serialize_dynamic(type_name, msgdefs.schema_text(type_name))[type_name]


@functools.lru_cache(maxsize=None)
def has_header(type_name: str) -> bool:
    """True if the first field of ``type_name`` is a ``std_msgs/Header`` (embedded types)."""
    try:
        fields = msgdefs.message_fields(type_name)
    except RecordingError:
        return False
    return bool(fields) and fields[0].type == 'std_msgs/msg/Header' and not fields[0].is_array


def header_stamp_ns(data: bytes) -> Optional[int]:
    """``header.stamp`` of a CDR message whose first field is a ``std_msgs/Header``, in ns.

    Reads the two 32-bit words after the 4-byte encapsulation header (little- or
    big-endian CDR); returns None if the buffer is too short.
    """
    if len(data) < 12:
        return None
    endian = '<' if data[1] & 1 else '>'
    sec, nsec = struct.unpack_from(endian + 'iI', data, 4)
    return join_ns(sec, nsec)


@dataclass(slots=True)
class Layout:
    """Byte layout of one CDR message, taken from the first message of a topic.

    A later message has this layout if it has ``length`` bytes and ``ref`` in ``check``
    (frame id, joint names); its ``keep`` ranges, appended, make one row. ``fields`` maps a
    field (``'linear_acceleration.x'``, ``'position[1]'``) to the row offset of its
    little-endian float64; a stamped row starts with the stamp's two 32-bit words.
    ``counts``: (row offset, bytes) of sequence lengths every row must repeat.
    """

    length: int = 0
    check: tuple[int, int] = (0, 0)
    ref: bytes = b''
    keep: list[tuple[int, int]] = field(default_factory=list)
    fields: dict[str, int] = field(default_factory=dict)
    stamped: bool = False
    frame_id: str = ''
    counts: list[tuple[int, bytes]] = field(default_factory=list)
    names: list[str] = field(default_factory=list)   # the joint names of a JointState

    @property
    def width(self) -> int:
        """Bytes per row."""
        return sum(b - a for a, b in self.keep)


def _u32(data: bytes, pos: int) -> int:
    return int.from_bytes(data[pos:pos + 4], 'little')


def _align(rel: int, n: int) -> int:
    return rel + (-rel % n)


_VECTOR = ('x', 'y', 'z')
#: Types :func:`layout` reads.
LAYOUT_TYPES = ('std_msgs/msg/Float64', 'sensor_msgs/msg/Imu',
                'geometry_msgs/msg/WrenchStamped', 'sensor_msgs/msg/JointState')
JOINT_FIELDS = ('position', 'velocity', 'effort')


def layout(type_name: str, data: bytes) -> Optional[Layout]:
    """Layout of a little-endian plain-CDR message of :data:`LAYOUT_TYPES`, or None.

    The parse must consume the message up to at most 3 bytes of end padding, else None
    (the message is then to be decoded).
    """
    if len(data) < 12 or data[0] != 0 or data[1] != 1:       # CDR_LE only
        return None
    lay = Layout()
    lay.length = len(data)
    body = len(data) - 4

    def end_ok(rel: int) -> bool:
        return 0 <= body - rel <= 3

    if type_name == 'std_msgs/msg/Float64':
        if not end_ok(8):
            return None
        lay.keep = [(4, 12)]
        lay.fields = {'data': 0}
        return lay
    if type_name not in LAYOUT_TYPES:
        return None
    n_frame = _u32(data, 12)
    rel = 12 + n_frame                     # after header.frame_id
    if n_frame < 1 or rel > body:
        return None
    lay.stamped = True
    lay.frame_id = data[16:16 + n_frame - 1].decode('utf-8', 'replace')
    if type_name == 'sensor_msgs/msg/Imu':
        p = _align(rel, 8)
        if not end_ok(p + 296):
            return None
        lay.check = (12, 4 + rel)
        lay.keep = [(4, 12), (4 + p + 200, 4 + p + 224)]
        lay.fields = {f'linear_acceleration.{a}': 8 + 8 * i for i, a in enumerate(_VECTOR)}
    elif type_name == 'geometry_msgs/msg/WrenchStamped':
        p = _align(rel, 8)
        if not end_ok(p + 48):
            return None
        lay.check = (12, 4 + rel)
        lay.keep = [(4, 12), (4 + p, 4 + p + 48)]
        lay.fields = {f'wrench.{part}.{a}': 8 + 24 * j + 8 * i
                      for j, part in enumerate(('force', 'torque'))
                      for i, a in enumerate(_VECTOR)}
    elif not _joint_layout(lay, data, rel, body, end_ok):
        return None
    lay.ref = data[lay.check[0]:lay.check[1]]
    return lay


def _joint_layout(lay: Layout, data: bytes, rel: int, body: int, end_ok) -> bool:
    """Fill ``lay`` for a JointState whose frame id ends at ``rel``; False if malformed."""
    rel = _align(rel, 4)
    n_names = _u32(data, 4 + rel)
    rel += 4
    for _ in range(n_names):
        rel = _align(rel, 4)
        if rel + 4 > body:
            return False
        n = _u32(data, 4 + rel)
        lay.names.append(data[4 + rel + 4:4 + rel + 3 + n].decode('utf-8', 'replace'))
        rel += 4 + n
    lay.check = (12, 4 + _align(rel, 4))
    start = _align(rel, 4)
    for fname in JOINT_FIELDS:
        rel = _align(rel, 4)
        if rel + 4 > body:
            return False
        count = _u32(data, 4 + rel)
        lay.counts.append((8 + rel - start, data[4 + rel:4 + rel + 4]))
        rel += 4
        if count:
            rel = _align(rel, 8)
        for i in range(count):
            lay.fields[f'{fname}[{i}]'] = 8 + rel - start + 8 * i
        rel += 8 * count
    if not end_ok(rel):
        return False
    lay.keep = [(4, 12), (4 + start, 4 + rel)]
    return True

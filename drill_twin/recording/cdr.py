"""CDR payloads: the message encoder, the header-stamp peek and fixed-layout reading.

:func:`layout` walks a topic's first message along its definition (:mod:`msgdefs`), so
later messages with the same layout are read by slicing, without decoding.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import functools
import struct
from typing import Any, Callable, Iterable, Optional

# mcap_ros2 has no public CDR encoder outside its own Writer, whose chunking and channel
# metadata cannot be set as rosbag2 files need; its Writer encodes with this function, so
# this is the one place that uses it.
from mcap_ros2._dynamic import serialize_dynamic

from drill_twin.contract import msgdefs
from drill_twin.contract.stamps import join_ns
from drill_twin.errors import RecordingError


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


_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2,
          'int32': 4, 'uint32': 4, 'float32': 4, 'int64': 8, 'uint64': 8, 'float64': 8}


class _Unreadable(Exception):
    """The bytes do not parse as the type."""


class _Walk:
    """Body offsets of one message's fields, from its definition (:mod:`msgdefs`)."""

    def __init__(self, data: bytes, wanted: frozenset) -> None:
        self.data, self.body, self.rel, self.wanted = data, len(data) - 4, 0, wanted
        self.leaves: dict[str, int] = {}            # wanted float64 field -> body offset
        self.strings: dict[str, str] = {}
        self.varying: list[tuple[int, int]] = []    # (start, end) of counts and strings

    def advance(self, n: int, align: int) -> int:
        """Offset of the next ``n`` bytes aligned to ``align``; moves past them."""
        at = self.rel + (-self.rel % align)
        self.rel = at + n
        if self.rel > self.body:
            raise _Unreadable
        return at

    def count(self) -> int:
        at = self.advance(4, 4)
        self.varying.append((at, at + 4))
        return int.from_bytes(self.data[4 + at:8 + at], 'little')

    def struct(self, type_name: str, prefix: str) -> None:
        for f in msgdefs.message_fields(type_name):
            path = prefix + f.name
            if not f.is_array:
                self.one(f.type, path, path)
                continue
            for i in range(self.count() if f.array_size is None else f.array_size):
                self.one(f.type, f'{path}[{i}]', path)

    def one(self, type_name: str, path: str, key: str) -> None:
        if type_name == 'string':
            n = self.count()
            start = self.advance(n, 1)
            if n < 1:
                raise _Unreadable
            self.varying[-1] = (self.varying[-1][0], start + n)
            self.strings[path] = self.data[4 + start:3 + start + n].decode('utf-8', 'replace')
        elif '/' in type_name:
            self.struct(type_name, path + '.')
        elif type_name in _SIZES:
            at = self.advance(_SIZES[type_name], min(_SIZES[type_name], 8))
            if type_name == 'float64' and key in self.wanted:
                self.leaves[path] = at
        else:
            raise _Unreadable                       # wstring


def layout(type_name: str, data: bytes, wanted: Iterable[str]) -> Optional[Layout]:
    """Layout of a little-endian plain-CDR message of an embedded type, or None.

    ``wanted`` are the float64 fields to keep in the rows (``'linear_acceleration.x'``;
    an array by its name, ``'position'``, for all its elements). None if the bytes do not
    parse as the type with at most 3 bytes of end padding (then decode the message).
    """
    if len(data) < 4 or data[0] != 0 or data[1] != 1:        # CDR_LE only
        return None
    walk = _Walk(data, frozenset(wanted))
    try:
        walk.struct(msgdefs.normalize_type_name(type_name), '')
    except (_Unreadable, RecordingError):
        return None
    if not 0 <= walk.body - walk.rel <= 3:
        return None
    lay = Layout(length=len(data), stamped=has_header(type_name),
                 frame_id=walk.strings.get('header.frame_id', ''),
                 names=[v for k, v in walk.strings.items() if k.startswith('name[')])
    first = min(walk.leaves.values(), default=walk.body)
    fixed = [v for v in walk.varying if v[0] < first]   # compared byte for byte
    if fixed:
        lay.check = (4 + fixed[0][0], 4 + fixed[-1][1])
    later = [v for v in walk.varying if v[0] >= first]  # sequence lengths inside the rows
    spans = [(at, at + 8) for at in walk.leaves.values()] + later
    lay.keep = [(4, 12)] if lay.stamped else []
    if spans:
        lo, hi = min(a for a, _ in spans), max(b for _, b in spans)
        lay.keep.append((4 + lo, 4 + hi))
        head = 8 if lay.stamped else 0
        lay.fields = {k: head + at - lo for k, at in walk.leaves.items()}
        lay.counts = [(head + a - lo, data[4 + a:4 + b]) for a, b in later]
    lay.ref = data[lay.check[0]:lay.check[1]]
    return lay

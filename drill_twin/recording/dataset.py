"""Recordings as NumPy arrays: one :class:`Stream` of named columns per topic.

:func:`load_recording` reads any ROS 2 MCAP file that follows the interface contract
(DESIGN.md section 4) -- written by ``drill-twin simulate``, by the live recorder or by
rosbag2 -- through :func:`drill_twin.recording.mcap_io.iter_messages` and returns a
:class:`Recording`.

Columns per topic (SI units):

=====================================  ==========================================
topic (type)                           columns
=====================================  ==========================================
/rig/accel, /twin/accel (Imu)          ``ax``, ``ay``, ``az`` (m/s**2)
/rig/torque (WrenchStamped)            ``fx``, ``fy``, ``fz`` (N), ``tx``, ``ty``,
/twin/mud_force, /twin/contact_force   ``tz`` (N*m)
/rig/truth, /twin/state (JointState)   ``x``, ``y`` (m), ``twist`` (rad), ``xd``,
                                       ``yd`` (m/s), ``twist_rate`` (rad/s) and the
                                       efforts ``contact_fx``, ``contact_fy`` (N),
                                       ``shaft_torque`` (N*m)
/drive/state (JointState)              ``phi`` (rad), ``omega`` (rad/s), ``effort``
                                       (reaction torque, N*m)
/drive/command (Float64)               ``command`` (rad/s)
=====================================  ==========================================

JointState columns are found by joint name, so the order of the joints in the message
does not matter; a joint of another name ``j`` gives ``j.position``, ``j.velocity`` and
``j.effort``; a field a message leaves empty is NaN.

Time is integer nanoseconds. Each stream takes its times from the header stamps when the
type has a header and every stamp is set (non-zero), otherwise from the log (receive)
time. Log times are put on the stamp clock with the median ``stamp - log`` offset of the
stamped topics (0 for ``simulate`` files; a few ms of latency live; large when the nodes
ran on simulated time), so every stream of a recording shares one time base.
:attr:`Recording.t0_ns` is the recording start on that clock.

Windows (``start_s``, ``end_s``) are seconds from the recording start -- the log time of
its first message, as ``ros2 bag play --start-offset`` counts -- and select messages by
log time, exactly.

Sampling: the rate of a stream is ``1 / median(diff(t))``, robust against the odd late or
missing sample. A stream is flagged ``irregular`` when it has gaps (intervals above 1.5
median intervals), jitter (median absolute deviation of the intervals above 1 % of the
median), or out-of-order or duplicate stamps (sorted and dropped, with a warning).
:meth:`Stream.uniform` resamples such a stream onto a uniform grid for the filters.

Missing topics are not an error: they are listed in :attr:`Recording.missing`, and a
missing rig topic (``EXPECTED_TOPICS``) is named in a :class:`DatasetWarning`; analysis
works on what is there.
"""
from __future__ import annotations

from array import array
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
import math
import os
from typing import Any, Callable, Optional, Union
import warnings

import numpy as np
from numpy.typing import NDArray

from drill_twin.contract import DRIVE_JOINT, ROTOR_JOINTS, TOPICS
from drill_twin.errors import AnalysisError
from drill_twin.recording.mcap_io import iter_messages, iter_raw, resolve_recording, summary

__all__ = ['DatasetWarning', 'Recording', 'Stream', 'load_recording', 'JOINT_COLUMNS',
           'GAP_FACTOR', 'JITTER_LIMIT', 'EXPECTED_TOPICS']

PathLike = Union[str, 'os.PathLike[str]']

#: An interval longer than this many median intervals is a gap (a lost sample or more).
GAP_FACTOR = 1.5
#: Jitter (median absolute deviation of the intervals / median interval) above which a
#: stream counts as irregular.
JITTER_LIMIT = 0.01
#: Stamp clocks of two topics further apart than this (ns) draw a warning.
CLOCK_MISMATCH_NS = 1_000_000_000

#: Topics every rig recording should have; a missing one draws a warning (the others --
#: ground truth, twin, model forces, commands -- are optional and only listed).
EXPECTED_TOPICS = ('/drive/state', '/rig/accel', '/rig/torque')
#: Column names of the contract joints: joint -> (position, velocity, effort) column.
JOINT_COLUMNS: dict[str, tuple[str, str, str]] = {
    ROTOR_JOINTS[0]: ('x', 'xd', 'contact_fx'),
    ROTOR_JOINTS[1]: ('y', 'yd', 'contact_fy'),
    ROTOR_JOINTS[2]: ('twist', 'twist_rate', 'shaft_torque'),
    DRIVE_JOINT: ('phi', 'omega', 'effort'),
}
_JOINT_FIELDS = ('position', 'velocity', 'effort')
_STAMPED = ('sensor_msgs/msg/Imu', 'sensor_msgs/msg/JointState',
            'geometry_msgs/msg/WrenchStamped', 'geometry_msgs/msg/Vector3Stamped',
            'geometry_msgs/msg/PointStamped')


class DatasetWarning(UserWarning):
    """A recording was loaded with something missing or odd (topic, gap, clock)."""


FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- streams

@dataclass
class Stream:
    """One topic as arrays.

    Attributes
    ----------
    topic, type_name : str
        Topic and ROS 2 type (``pkg/msg/Type``).
    t_ns : ndarray of int64, shape (n,)
        Sample times in ns on the recording's stamp clock, increasing.
    columns : dict of str to ndarray, shape (n,)
        Named float64 columns (see the module docstring for names and units).
    time_source : {'header', 'log'}
        Where ``t_ns`` came from.
    frame_id : str
        ``header.frame_id`` of the first message ('' without a header).
    rate_hz : float or None
        ``1 / median interval``, Hz; None below two samples.
    n_gaps : int
        Intervals longer than ``GAP_FACTOR`` median intervals.
    max_gap_s : float
        Longest interval, s (0 below two samples).
    jitter : float
        Median absolute deviation of the intervals over the median interval.
    n_dropped : int
        Samples dropped as exact duplicates of an earlier time.
    reordered : bool
        True if the messages were not in time order (they are sorted).
    """

    topic: str
    type_name: str
    t_ns: NDArray[np.int64]
    columns: dict[str, FloatArray]
    time_source: str = 'header'
    frame_id: str = ''
    rate_hz: Optional[float] = None
    n_gaps: int = 0
    max_gap_s: float = 0.0
    jitter: float = 0.0
    n_dropped: int = 0
    reordered: bool = False

    def __len__(self) -> int:
        """Number of samples."""
        return int(self.t_ns.size)

    def __getitem__(self, name: str) -> FloatArray:
        """Column ``name``; KeyError names the columns that exist."""
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f'{self.topic} has no column {name!r}; it has '
                           f'{", ".join(self.columns)}') from None

    def __contains__(self, name: object) -> bool:
        """True if the column exists."""
        return name in self.columns

    @property
    def irregular(self) -> bool:
        """True if the stream has gaps, jitter, duplicates or was out of order."""
        return bool(self.n_gaps or self.jitter > JITTER_LIMIT or self.n_dropped
                    or self.reordered)

    @property
    def fs(self) -> float:
        """Sampling rate in Hz; AnalysisError if it cannot be estimated."""
        if self.rate_hz is None:
            raise AnalysisError(f'{self.topic} has {len(self)} sample(s): no sampling rate')
        return self.rate_hz

    def t_s(self, t0_ns: int) -> FloatArray:
        """Sample times in s from ``t0_ns`` (ns)."""
        return (self.t_ns - int(t0_ns)).astype(np.float64) * 1e-9

    def uniform(self, names: Optional[Iterable[str]] = None
                ) -> tuple[NDArray[np.int64], dict[str, FloatArray]]:
        """Columns on a uniform time grid at :attr:`rate_hz`.

        A regular stream is returned as it is (no copy). An irregular one is linearly
        interpolated onto ``t_ns[0] + k / rate_hz``, spanning the same interval; across a
        gap this draws a straight line, so gaps should be short compared with the
        periods of interest (``n_gaps`` and ``max_gap_s`` say how they are).

        Parameters
        ----------
        names : iterable of str, optional
            Columns to return (default: all).

        Returns
        -------
        t_ns : ndarray of int64
            Grid times, ns.
        columns : dict of str to ndarray
            The columns on the grid.
        """
        keys = list(self.columns) if names is None else list(names)
        cols = {k: self[k] for k in keys}
        if not self.irregular or len(self) < 2:
            return self.t_ns, cols
        step = 1e9 / self.fs
        n = int(math.floor((self.t_ns[-1] - self.t_ns[0]) / step)) + 1
        grid = self.t_ns[0] + np.round(np.arange(n) * step).astype(np.int64)
        rel_src = (self.t_ns - self.t_ns[0]).astype(np.float64)
        rel_grid = (grid - self.t_ns[0]).astype(np.float64)
        return grid, {k: np.interp(rel_grid, rel_src, v) for k, v in cols.items()}

    def describe(self) -> dict[str, Any]:
        """JSON-friendly description: type, count, rate, time source and flags."""
        return {'type': self.type_name, 'count': len(self), 'rate_hz': self.rate_hz,
                'time_source': self.time_source, 'frame_id': self.frame_id,
                'irregular': self.irregular, 'n_gaps': self.n_gaps,
                'max_gap_s': self.max_gap_s, 'jitter': self.jitter,
                'n_dropped': self.n_dropped, 'reordered': self.reordered,
                'columns': list(self.columns)}


@dataclass
class Recording:
    """The loaded (window of a) recording.

    Attributes
    ----------
    path : str
        The MCAP file or bag directory.
    streams : dict of str to Stream
        Loaded topics that had at least one message in the window.
    t0_ns : int
        Recording start on the stamp clock, ns (window times count from here).
    duration_s : float
        Length of the whole recording (first to last log time), s.
    window_start_s, window_end_s : float
        The window that was loaded, s from the recording start (end clipped to the
        recording).
    missing : tuple of str
        Contract topics with no message in the window.
    other_topics : tuple of str
        Topics in the file that were not loaded (e.g. ``/analysis/...``).
    clock_offset_ns : int
        Median ``stamp - log time`` of the stamped topics, ns (0 if none).
    warnings : list of str
        Everything that was warned about while loading.
    """

    path: str
    streams: dict[str, Stream]
    t0_ns: int
    duration_s: float
    window_start_s: float
    window_end_s: float
    missing: tuple[str, ...] = ()
    other_topics: tuple[str, ...] = ()
    clock_offset_ns: int = 0
    warnings: list[str] = field(default_factory=list)

    def __contains__(self, topic: object) -> bool:
        """True if ``topic`` was loaded and has samples."""
        return topic in self.streams

    def __getitem__(self, topic: str) -> Stream:
        """The stream of ``topic``; KeyError names the loaded topics."""
        try:
            return self.streams[topic]
        except KeyError:
            raise KeyError(f'{self.path} has no {topic} in the window; loaded: '
                           f'{", ".join(self.streams) or "nothing"}') from None

    def get(self, topic: str) -> Optional[Stream]:
        """The stream of ``topic`` or None."""
        return self.streams.get(topic)

    @property
    def window_duration_s(self) -> float:
        """Length of the loaded window, s."""
        return self.window_end_s - self.window_start_s

    def describe(self) -> dict[str, Any]:
        """JSON-friendly description of the recording and its streams."""
        return {'path': self.path, 't0_ns': self.t0_ns, 'duration_s': self.duration_s,
                'window_start_s': self.window_start_s, 'window_end_s': self.window_end_s,
                'clock_offset_ns': self.clock_offset_ns, 'missing_topics': list(self.missing),
                'other_topics': list(self.other_topics),
                'topics': {t: s.describe() for t, s in self.streams.items()}}


# --------------------------------------------------------------------------- extraction

class _Collector:
    """Accumulates one topic's rows; the column layout depends on the message type."""

    def __init__(self, topic: str, type_name: str) -> None:
        self.topic = topic
        self.type_name = type_name
        self.stamps: list[int] = []
        self.logs: list[int] = []
        self.rows: list[Any] = []
        self.frame_id: Optional[str] = None
        self.stamped = type_name in _STAMPED
        self.names: list[str] = []
        self._joint_maps: dict[tuple[str, ...], list[tuple[str, int, int]]] = {}
        self.extract = self._pick_extractor(type_name)

    def _pick_extractor(self, type_name: str) -> Optional[Callable[[Any], Any]]:
        if type_name == 'sensor_msgs/msg/Imu':
            self.names = ['ax', 'ay', 'az']
            return _imu_row
        if type_name == 'geometry_msgs/msg/WrenchStamped':
            self.names = ['fx', 'fy', 'fz', 'tx', 'ty', 'tz']
            return _wrench_row
        if type_name in ('geometry_msgs/msg/Vector3Stamped',):
            self.names = ['x', 'y', 'z']
            return lambda m: (m.vector.x, m.vector.y, m.vector.z)
        if type_name in ('geometry_msgs/msg/PointStamped',):
            self.names = ['x', 'y', 'z']
            return lambda m: (m.point.x, m.point.y, m.point.z)
        if type_name == 'std_msgs/msg/Float64':
            self.names = ['command' if self.topic == '/drive/command' else 'value']
            return lambda m: (m.data,)
        if type_name == 'sensor_msgs/msg/JointState':
            return self._joint_row
        return None

    def add(self, msg: Any, log_ns: int) -> None:
        row = self.extract(msg)
        self.rows.append(row)
        self.logs.append(log_ns)
        if self.stamped:
            header = msg.header
            stamp = header.stamp
            self.stamps.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
            if self.frame_id is None:
                self.frame_id = header.frame_id

    def _joint_row(self, msg: Any) -> list[float]:
        key = tuple(msg.name)
        mapping = self._joint_maps.get(key)
        if mapping is None:
            mapping = []
            for k, fname in enumerate(_JOINT_FIELDS):
                for i, joint in enumerate(key):
                    named = JOINT_COLUMNS.get(joint)
                    col = named[k] if named else f'{joint}.{fname}'
                    if col not in self.names:
                        self.names.append(col)
                    mapping.append((fname, i, self.names.index(col)))
            self._joint_maps[key] = mapping
        row = [math.nan] * len(self.names)
        fields = {f: getattr(msg, f) for f in _JOINT_FIELDS}
        for fname, i, col in mapping:
            values = fields[fname]
            if i < len(values):
                row[col] = values[i]
        return row

    def finish(self) -> tuple[NDArray[np.int64], NDArray[np.int64], dict[str, FloatArray]]:
        n_cols = len(self.names)
        try:
            data = np.array(self.rows, dtype=np.float64).reshape(len(self.rows), n_cols)
        except ValueError:  # JointState rows written before a new joint appeared
            data = np.full((len(self.rows), n_cols), np.nan)
            for k, row in enumerate(self.rows):
                data[k, :len(row)] = row
        stamps = np.array(self.stamps if self.stamped else self.logs, dtype=np.int64)
        logs = np.array(self.logs, dtype=np.int64)
        cols = {name: np.ascontiguousarray(data[:, j]) for j, name in enumerate(self.names)}
        return stamps, logs, cols


def _imu_row(m: Any) -> tuple[float, float, float]:
    a = m.linear_acceleration
    return a.x, a.y, a.z


def _wrench_row(m: Any) -> tuple[float, ...]:
    f, t = m.wrench.force, m.wrench.torque
    return f.x, f.y, f.z, t.x, t.y, t.z


# --------------------------------------------------------------------------- fast path

class _Layout:
    """Byte layout of one CDR message, taken from the first message of a topic.

    Every later message is accepted if it has the same length and the same bytes in
    ``check`` (frame id, joint names); its ``keep`` ranges are appended to a buffer that is
    turned into columns at the end with NumPy. ``columns`` maps a column name to a byte
    offset in the kept row (a little-endian float64).
    """

    __slots__ = ('length', 'check', 'ref', 'keep', 'columns', 'stamped', 'frame_id',
                 'counts', 'names')

    def __init__(self) -> None:
        self.length = 0
        self.check = (0, 0)
        self.ref = b''
        self.keep: list[tuple[int, int]] = []
        self.columns: dict[str, int] = {}
        self.stamped = False
        self.frame_id = ''
        self.counts: list[tuple[int, bytes]] = []   # (row offset, bytes) to verify
        self.names: list[str] = []


def _u32(data: bytes, pos: int) -> int:
    return int.from_bytes(data[pos:pos + 4], 'little')


def _align(rel: int, n: int) -> int:
    return rel + (-rel % n)


def _layout(type_name: str, topic: str, data: bytes) -> Optional[_Layout]:
    """Layout of a little-endian plain-CDR message, or None (then the decoder is used).

    CDR offsets count from the end of the 4-byte encapsulation header; primitives are
    aligned to their size; strings and sequences are a uint32 count, then the elements.
    The parse must consume the message up to at most 3 bytes of end padding, else None.
    """
    if len(data) < 12 or data[0] != 0 or data[1] != 1:       # CDR_LE only
        return None
    lay = _Layout()
    lay.length = len(data)
    body = len(data) - 4

    def end_ok(rel: int) -> bool:
        return 0 <= body - rel <= 3

    if type_name == 'std_msgs/msg/Float64':
        if not end_ok(8):
            return None
        lay.keep = [(4, 12)]
        lay.columns = {'command' if topic == '/drive/command' else 'value': 0}
        return lay
    if type_name not in ('sensor_msgs/msg/Imu', 'geometry_msgs/msg/WrenchStamped',
                         'sensor_msgs/msg/JointState'):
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
        lay.columns = {'ax': 8, 'ay': 16, 'az': 24}
    elif type_name == 'geometry_msgs/msg/WrenchStamped':
        p = _align(rel, 8)
        if not end_ok(p + 48):
            return None
        lay.check = (12, 4 + rel)
        lay.keep = [(4, 12), (4 + p, 4 + p + 48)]
        lay.columns = {k: 8 + 8 * i for i, k in enumerate(('fx', 'fy', 'fz', 'tx', 'ty', 'tz'))}
    else:
        rel = _align(rel, 4)
        n_names = _u32(data, 4 + rel)
        rel += 4
        names = []
        for _ in range(n_names):
            rel = _align(rel, 4)
            if rel + 4 > body:
                return None
            n = _u32(data, 4 + rel)
            names.append(data[4 + rel + 4:4 + rel + 3 + n].decode('utf-8', 'replace'))
            rel += 4 + n
        lay.check = (12, 4 + _align(rel, 4))
        start = _align(rel, 4)
        offsets: dict[str, list[int]] = {}
        for fname in _JOINT_FIELDS:
            rel = _align(rel, 4)
            if rel + 4 > body:
                return None
            count = _u32(data, 4 + rel)
            lay.counts.append((8 + rel - start, data[4 + rel:4 + rel + 4]))
            rel += 4
            if count:
                rel = _align(rel, 8)
            offsets[fname] = [8 + rel - start + 8 * i for i in range(count)]
            rel += 8 * count
        if not end_ok(rel):
            return None
        lay.keep = [(4, 12), (4 + start, 4 + rel)]
        for k, fname in enumerate(_JOINT_FIELDS):
            for i, joint in enumerate(names):
                named = JOINT_COLUMNS.get(joint)
                col = named[k] if named else f'{joint}.{fname}'
                if col not in lay.names:
                    lay.names.append(col)
                if i < len(offsets[fname]):
                    lay.columns[col] = offsets[fname][i]
        lay.columns = {c: lay.columns.get(c, -1) for c in lay.names}
    lay.ref = data[lay.check[0]:lay.check[1]]
    return lay


class _RawCollector:
    """One topic read as raw CDR bytes through a :class:`_Layout` (see :func:`_layout`)."""

    def __init__(self, topic: str, type_name: str, first: bytes) -> None:
        self.topic = topic
        self.type_name = type_name
        self.layout = _layout(type_name, topic, first)
        self.ok = self.layout is not None
        self.buf = bytearray()
        self.logs = array('q')       # int64 log times, 8 bytes each (a list takes ~36)
        if self.ok:
            self.stamped = self.layout.stamped
            self.frame_id = self.layout.frame_id

    def add(self, data: bytes, log_ns: int) -> None:
        lay = self.layout
        lo, hi = lay.check
        if len(data) != lay.length or data[lo:hi] != lay.ref:
            self.ok = False          # layout changed: this topic goes through the decoder
            self.buf, self.logs = bytearray(), array('q')
            return
        for a, b in lay.keep:
            self.buf += data[a:b]
        self.logs.append(log_ns)

    def finish(self) -> tuple[NDArray[np.int64], NDArray[np.int64], dict[str, FloatArray]]:
        lay = self.layout
        n = len(self.logs)
        width = sum(b - a for a, b in lay.keep)
        rows = np.frombuffer(bytes(self.buf), dtype=np.uint8).reshape(n, width)
        logs = np.frombuffer(self.logs, dtype=np.int64).copy()
        if lay.stamped:
            words = np.ascontiguousarray(rows[:, :8])
            stamps = (words[:, :4].copy().view('<i4')[:, 0].astype(np.int64) * 1_000_000_000
                      + words[:, 4:].copy().view('<u4')[:, 0].astype(np.int64))
        else:
            stamps = logs
        cols = {}
        for name, off in lay.columns.items():
            if off < 0:
                cols[name] = np.full(n, np.nan)
            else:
                cols[name] = np.ascontiguousarray(rows[:, off:off + 8]).view('<f8')[:, 0].copy()
        return stamps, logs, cols

    def counts_ok(self) -> bool:
        """True if every message has the first one's sequence lengths (JointState)."""
        lay = self.layout
        if not lay.counts or not self.logs:
            return True
        width = sum(b - a for a, b in lay.keep)
        rows = np.frombuffer(bytes(self.buf), dtype=np.uint8).reshape(len(self.logs), width)
        return all(bool((rows[:, off:off + 4] == np.frombuffer(ref, np.uint8)).all())
                   for off, ref in lay.counts)


def _read_fast(files: list[str], wanted: list[str], start_ns: Optional[int],
               end_ns: Optional[int]) -> dict[str, Any]:
    """Read the wanted topics as raw bytes; topics the fast path cannot take are decoded."""
    raws: dict[str, _RawCollector] = {}
    for f in files:
        for topic, type_name, log_ns, _, data, _ in iter_raw(f, wanted, start_ns, end_ns):
            rc = raws.get(topic)
            if rc is None:
                rc = raws[topic] = _RawCollector(topic, type_name, data)
            if rc.ok:
                rc.add(data, log_ns)
    collectors: dict[str, Any] = {t: rc for t, rc in raws.items() if rc.ok and rc.counts_ok()}
    slow = [t for t in raws if t not in collectors]
    if slow:
        for f in files:
            _read(f, slow, start_ns, end_ns, collectors)
    return collectors


# --------------------------------------------------------------------------- loading

def _check_window(start_s: Optional[float], end_s: Optional[float]) -> None:
    for name, value in (('start_s', start_s), ('end_s', end_s)):
        if value is None:
            continue
        try:
            ok = math.isfinite(float(value)) and float(value) >= 0.0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise AnalysisError(f'{name} must be a finite time >= 0 s from the recording '
                                f'start, got {value!r}')
    if start_s is not None and end_s is not None and not end_s > start_s:
        raise AnalysisError(f'empty time window: end ({end_s:g} s) must be after start '
                            f'({start_s:g} s)')


def _sampling(t_ns: NDArray[np.int64]) -> tuple[Optional[float], int, float, float]:
    """Rate (Hz), gap count, longest interval (s) and jitter of increasing times."""
    if t_ns.size < 2:
        return None, 0, 0.0, 0.0
    d = np.diff(t_ns).astype(np.float64)
    med = float(np.median(d))
    if med <= 0:
        return None, 0, float(d.max()) * 1e-9, 0.0
    n_gaps = int(np.count_nonzero(d > GAP_FACTOR * med))
    jitter = float(np.median(np.abs(d - med))) / med
    return 1e9 / med, n_gaps, float(d.max()) * 1e-9, jitter


def _order(t: NDArray[np.int64], cols: dict[str, FloatArray]
           ) -> tuple[NDArray[np.int64], dict[str, FloatArray], bool, int]:
    """Sort by time (stable) and drop samples whose time repeats an earlier one."""
    reordered = bool(t.size > 1 and np.any(np.diff(t) < 0))
    if reordered:
        idx = np.argsort(t, kind='stable')
        t = t[idx]
        cols = {k: v[idx] for k, v in cols.items()}
    dup = np.zeros(t.size, dtype=bool)
    if t.size > 1:
        dup[1:] = np.diff(t) == 0
    n_dup = int(dup.sum())
    if n_dup:
        keep = ~dup
        t = t[keep]
        cols = {k: v[keep] for k, v in cols.items()}
    return t, cols, reordered, n_dup


def _read(path: PathLike, wanted: list[str], start_ns: Optional[int],
          end_ns: Optional[int], collectors: dict[str, _Collector]) -> None:
    """Decode the wanted topics of one MCAP file into ``collectors``."""
    skipped: set[str] = set()
    messages: Iterator[tuple] = iter_messages(path, topics=wanted, start_ns=start_ns,
                                              end_ns=end_ns)
    for topic, type_name, log_ns, _, msg in messages:
        col = collectors.get(topic)
        if col is None:
            if topic in skipped:
                continue
            col = _Collector(topic, type_name)
            if col.extract is None:
                skipped.add(topic)
                _warn_list(None, f'{topic}: type {type_name} is not one the loader reads; '
                           'skipped')
                continue
            collectors[topic] = col
        try:
            col.add(msg, log_ns)
        except AttributeError as exc:
            raise AnalysisError(f'{path}: a {type_name} message on {topic} lacks a field '
                                f'({exc})') from None


def _warn_list(sink: Optional[list[str]], message: str) -> None:
    warnings.warn(DatasetWarning(message), stacklevel=3)
    if sink is not None:
        sink.append(message)


def load_recording(path: PathLike, start_s: Optional[float] = None,
                   end_s: Optional[float] = None, *,
                   topics: Optional[Iterable[str]] = None, fast: bool = True) -> Recording:
    """Load a contract recording (or a window of it) into arrays.

    Parameters
    ----------
    path : str or os.PathLike
        ROS 2 MCAP file (``simulate``, the live recorder, rosbag2), or a rosbag2 bag
        directory (its ``.mcap`` files, per ``metadata.yaml``, are read in order).
    start_s, end_s : float, optional
        Window in s from the recording start (first log time); messages with
        ``start <= log time < end`` are loaded. ``end_s`` past the end is clipped.
    topics : iterable of str, optional
        Topics to load (default: every contract topic, ``contract.TOPICS``).
    fast : bool, optional
        Read Imu, WrenchStamped, JointState and Float64 messages straight from their CDR
        bytes (:func:`~drill_twin.recording.mcap_io.iter_raw`, ~2x faster than decoding; a
        topic whose layout changes, or is not little-endian plain CDR, falls back to the
        decoder). False decodes every message with ``mcap_ros2`` (for cross-checks).

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        The file is missing, unreadable, not MCAP or not a ``ros2`` recording.
    AnalysisError
        Bad or empty window, or none of the wanted topics has a message in it.

    Warns
    -----
    DatasetWarning
        Missing contract topics, irregular or gappy streams, disagreeing clocks.
    RecordingWarning
        (From :mod:`~drill_twin.recording.mcap_io`) the file is unfinished or damaged and was
        read in part.
    """
    _check_window(start_s, end_s)
    path = os.fspath(path)
    wanted = list(TOPICS) if topics is None else list(topics)
    log: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        files = resolve_recording(path)
        infos = [summary(f) for f in files]
        infos = [i for i in infos if i['start_ns'] is not None and i['message_count']]
        if not infos:
            raise AnalysisError(f'{path} holds no messages')
        t_first = min(int(i['start_ns']) for i in infos)
        t_last = max(int(i['end_ns']) for i in infos)
        in_file = list(dict.fromkeys(t for i in infos for t in i['topics']))
        duration_s = (t_last - t_first) * 1e-9
        w0 = 0.0 if start_s is None else float(start_s)
        w1 = duration_s if end_s is None else min(float(end_s), duration_s)
        if w1 <= w0 and not (w0 == 0.0 and duration_s == 0.0):
            raise AnalysisError(f'empty time window: the recording is {duration_s:.3f} s long, '
                                f'the window starts at {w0:g} s')
        start_ns = None if start_s is None else t_first + round(w0 * 1e9)
        # end is exclusive in iter_messages: keep the last message of the recording
        end_ns = None if end_s is None or end_s > duration_s else t_first + round(w1 * 1e9)
        if fast:
            collectors = _read_fast(files, wanted, start_ns, end_ns)
        else:
            collectors = {}
            for f in files:
                _read(f, wanted, start_ns, end_ns, collectors)
    for w in caught:
        text = str(w.message)
        if text not in log:
            log.append(text)
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not collectors:
        raise AnalysisError(
            f'{path}: no message of {", ".join(wanted)} between {w0:g} s and {w1:g} s '
            f'(the recording has {", ".join(in_file) or "no topics"})')

    raw = {t: c.finish() + (c,) for t, c in collectors.items() if c.logs}
    offsets = {}
    for topic, (stamps, logs, _, col) in raw.items():
        if col.stamped and stamps.size and np.all(stamps > 0):
            offsets[topic] = int(np.median(stamps - logs))
    offset = int(np.median(list(offsets.values()))) if offsets else 0
    if offsets and max(offsets.values()) - min(offsets.values()) > CLOCK_MISMATCH_NS:
        _warn_list(log, f'{path}: header stamps of different topics run on clocks more than '
                   f'1 s apart ({", ".join(f"{t}: {v * 1e-9:+.3f} s" for t, v in offsets.items())}'
                   ' from log time); their times are kept as stamped')
    streams: dict[str, Stream] = {}
    for topic, (stamps, logs, cols, col) in raw.items():
        if topic in offsets:
            t, source = stamps, 'header'
        else:
            if col.stamped:
                _warn_list(log, f'{topic}: header stamps are not set (zero); using log time')
            t, source = logs + offset, 'log'
        t, cols, reordered, n_dup = _order(t, cols)
        rate, n_gaps, max_gap, jitter = _sampling(t)
        stream = Stream(topic, col.type_name, t, cols, source, col.frame_id or '', rate,
                        n_gaps, max_gap, jitter, n_dup, reordered)
        if topic != '/drive/command' and stream.irregular:
            what = []
            if n_gaps:
                what.append(f'{n_gaps} gap(s), longest {max_gap:.3g} s')
            if jitter > JITTER_LIMIT:
                what.append(f'jitter {100 * jitter:.1f} % of the interval')
            if n_dup:
                what.append(f'{n_dup} duplicate stamp(s) dropped')
            if reordered:
                what.append('out-of-order stamps sorted')
            _warn_list(log, f'{topic}: irregular sampling at {rate or 0:.4g} Hz '
                       f'({"; ".join(what)}); it is resampled uniformly for filtering')
        streams[topic] = stream
    missing = tuple(t for t in TOPICS if t not in streams)
    lacking = [t for t in EXPECTED_TOPICS if t in missing and t in wanted]
    if lacking:
        _warn_list(log, f'{path}: no {", ".join(lacking)} in the window; analysing what is '
                   'there')
    other = tuple(t for t in in_file if t not in wanted)
    return Recording(path=path, streams=streams, t0_ns=t_first + offset,
                     duration_s=duration_s, window_start_s=w0, window_end_s=w1,
                     missing=missing, other_topics=other, clock_offset_ns=offset,
                     warnings=log)

"""Messages -> columns for the loader: sliced from CDR bytes, or from decoded messages.

Columns are named by the contract's column maps (other topics of a contract type get its
columns); a topic the raw reader cannot slice is decoded. JointState columns are found
by joint name (a joint ``j`` outside the contract gives ``j.position`` ...); an empty
field is NaN.
"""
from __future__ import annotations

from array import array
import math
import operator
from typing import Any, Optional
import warnings

import numpy as np
from numpy.typing import NDArray

from drill_twin.contract import CONTRACT, JOINT_COLUMNS
from drill_twin.contract.stamps import join_ns_array, stamp_to_ns
from drill_twin.errors import AnalysisError
from drill_twin.recording import cdr
from drill_twin.recording.reader import iter_messages, iter_raw

FloatArray = NDArray[np.float64]

_JOINT_STATE = 'sensor_msgs/msg/JointState'
JOINT_FIELDS = ('position', 'velocity', 'effort')
#: type -> {column: field} for topics outside the contract (a contract type: its columns)
_BY_TYPE: dict[str, dict[str, str]] = {
    'std_msgs/msg/Float64': {'value': 'data'},
    'geometry_msgs/msg/Vector3Stamped': {a: f'vector.{a}' for a in 'xyz'},
    'geometry_msgs/msg/PointStamped': {a: f'point.{a}' for a in 'xyz'},
}
for _spec in CONTRACT.values():
    if _spec.type != _JOINT_STATE:
        _BY_TYPE.setdefault(_spec.type, {c.name: c.field for c in _spec.columns})


class DatasetWarning(UserWarning):
    """A recording was loaded with something missing or odd (topic, gap, clock)."""


def column_fields(topic: str, type_name: str) -> Optional[dict[str, str]]:
    """``{column: field}`` of a fixed-column type; None for JointState and unread types."""
    spec = CONTRACT.get(topic)
    if spec is not None and spec.type == type_name != _JOINT_STATE:
        return {c.name: c.field for c in spec.columns}
    return _BY_TYPE.get(type_name)


def _joint_column(joint: str, k: int) -> str:
    named = JOINT_COLUMNS.get(joint, ())
    return named[k] if k < len(named) else f'{joint}.{JOINT_FIELDS[k]}'


class DecodedCollector:
    """Accumulates one topic's rows from decoded messages (``mcap_ros2`` objects)."""

    def __init__(self, topic: str, type_name: str) -> None:
        self.topic = topic
        self.type_name = type_name
        self.stamps: list[int] = []
        self.logs: list[int] = []
        self.rows: list[Any] = []
        self.frame_id: Optional[str] = None
        self.stamped = cdr.has_header(type_name)
        self._joint_maps: dict[tuple[str, ...], list[tuple[str, int, int]]] = {}
        fields = column_fields(topic, type_name)
        self.names: list[str] = list(fields or ())
        self.extract: Any = None
        if type_name == _JOINT_STATE:
            self.extract = self._joint_row
        elif fields:
            get = operator.attrgetter(*fields.values())
            self.extract = get if len(fields) > 1 else (lambda m: (get(m),))

    def add(self, msg: Any, log_ns: int) -> None:
        row = self.extract(msg)
        self.rows.append(row)
        self.logs.append(log_ns)
        if self.stamped:
            header = msg.header
            self.stamps.append(stamp_to_ns(header.stamp))
            if self.frame_id is None:
                self.frame_id = header.frame_id

    def _joint_row(self, msg: Any) -> list[float]:
        key = tuple(msg.name)
        mapping = self._joint_maps.get(key)
        if mapping is None:
            mapping = []
            for k, fname in enumerate(JOINT_FIELDS):
                for i, joint in enumerate(key):
                    col = _joint_column(joint, k)
                    if col not in self.names:
                        self.names.append(col)
                    mapping.append((fname, i, self.names.index(col)))
            self._joint_maps[key] = mapping
        row = [math.nan] * len(self.names)
        fields = {f: getattr(msg, f) for f in JOINT_FIELDS}
        for fname, i, col in mapping:
            values = fields[fname]
            if i < len(values):
                row[col] = values[i]
        return row

    def finish(self) -> tuple[NDArray[np.int64], NDArray[np.int64], dict[str, FloatArray]]:
        """(stamps or log times, log times, columns), ns and SI."""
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


class RawCollector:
    """One topic read as raw CDR bytes through a :class:`~drill_twin.recording.cdr.Layout`."""

    def __init__(self, topic: str, type_name: str, first: bytes) -> None:
        self.topic = topic
        self.type_name = type_name
        fields = column_fields(topic, type_name)
        wanted = JOINT_FIELDS if type_name == _JOINT_STATE else (fields or {}).values()
        self.layout = cdr.layout(type_name, first, wanted) if wanted else None
        self.ok = self.layout is not None
        self.buf = bytearray()
        self.logs = array('q')       # int64 log times, 8 bytes each (a list takes ~36)
        if self.ok:
            self.stamped = self.layout.stamped
            self.frame_id = self.layout.frame_id
            self.columns = self._columns(topic, type_name, self.layout)
            self.ok = self.columns is not None

    @staticmethod
    def _columns(topic: str, type_name: str, lay: cdr.Layout) -> Optional[dict[str, int]]:
        """Column -> row offset (-1: the message leaves the field empty); None: not sliced."""
        fields = column_fields(topic, type_name)
        if fields is not None:
            if not all(f in lay.fields for f in fields.values()):
                return None
            return {col: lay.fields[f] for col, f in fields.items()}
        columns: dict[str, int] = {}
        for k, fname in enumerate(JOINT_FIELDS):
            for i, joint in enumerate(lay.names):
                col, off = _joint_column(joint, k), lay.fields.get(f'{fname}[{i}]')
                if off is None:
                    columns.setdefault(col, -1)
                else:
                    columns[col] = off
        return columns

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

    def _rows(self) -> NDArray[np.uint8]:
        return np.frombuffer(bytes(self.buf), dtype=np.uint8).reshape(len(self.logs),
                                                                      self.layout.width)

    def finish(self) -> tuple[NDArray[np.int64], NDArray[np.int64], dict[str, FloatArray]]:
        """(stamps or log times, log times, columns), ns and SI."""
        n = len(self.logs)
        rows = self._rows()
        logs = np.frombuffer(self.logs, dtype=np.int64).copy()
        if self.layout.stamped:
            words = np.ascontiguousarray(rows[:, :8])
            stamps = join_ns_array(words[:, :4].copy().view('<i4')[:, 0],
                                   words[:, 4:].copy().view('<u4')[:, 0])
        else:
            stamps = logs
        cols = {name: np.full(n, np.nan) if off < 0 else
                np.ascontiguousarray(rows[:, off:off + 8]).view('<f8')[:, 0].copy()
                for name, off in self.columns.items()}
        return stamps, logs, cols

    def counts_ok(self) -> bool:
        """True if every message has the first one's sequence lengths (JointState)."""
        lay = self.layout
        if not lay.counts or not self.logs:
            return True
        rows = self._rows()
        return all(bool((rows[:, off:off + len(ref)] == np.frombuffer(ref, np.uint8)).all())
                   for off, ref in lay.counts)


def read_decoded(files: list[str], wanted: list[str], start_ns: Optional[int],
                 end_ns: Optional[int], collectors: Optional[dict[str, Any]] = None
                 ) -> dict[str, Any]:
    """Decode the wanted topics into ``collectors`` (topic -> collector), which it returns."""
    collectors = {} if collectors is None else collectors
    for path in files:
        skipped: set[str] = set()
        for topic, type_name, log_ns, _, msg in iter_messages(path, wanted, start_ns, end_ns):
            col = collectors.get(topic)
            if col is None:
                if topic in skipped:
                    continue
                col = DecodedCollector(topic, type_name)
                if col.extract is None:
                    skipped.add(topic)
                    warnings.warn(DatasetWarning(f'{topic}: type {type_name} is not one the '
                                                 'loader reads; skipped'), stacklevel=2)
                    continue
                collectors[topic] = col
            try:
                col.add(msg, log_ns)
            except AttributeError as exc:
                raise AnalysisError(f'{path}: a {type_name} message on {topic} lacks a '
                                    f'field ({exc})') from None
    return collectors


def read_raw(files: list[str], wanted: list[str], start_ns: Optional[int],
             end_ns: Optional[int]) -> dict[str, Any]:
    """Read the wanted topics as raw bytes; topics the raw reader cannot take are decoded."""
    raws: dict[str, RawCollector] = {}
    for f in files:
        for topic, type_name, log_ns, _, data, _ in iter_raw(f, wanted, start_ns, end_ns):
            rc = raws.get(topic)
            if rc is None:
                rc = raws[topic] = RawCollector(topic, type_name, data)
            if rc.ok:
                rc.add(data, log_ns)
    collectors: dict[str, Any] = {t: rc for t, rc in raws.items() if rc.ok and rc.counts_ok()}
    slow = [t for t in raws if t not in collectors]
    return read_decoded(files, slow, start_ns, end_ns, collectors) if slow else collectors

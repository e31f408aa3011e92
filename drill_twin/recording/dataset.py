"""Recordings as NumPy arrays: one :class:`Stream` of named SI columns per topic.

:func:`load_recording` reads a contract recording (``drill-twin simulate``, the live
recorder, rosbag2; a file or a bag directory) into a :class:`Recording`. Column names
per type are in :mod:`drill_twin.recording.extract`; times are integer ns on the header
stamp clock; sampling gaps, jitter and reordering are measured and flagged.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
import math
import os
from typing import Any, Callable, Optional
import warnings

import numpy as np
from numpy.typing import NDArray

from drill_twin.contract import TOPICS
from drill_twin.contract.stamps import seconds_to_ns
from drill_twin.contract.units import NS_PER_S
from drill_twin.errors import AnalysisError
from drill_twin.recording.columnar import read_columnar
from drill_twin.recording.extract import DatasetWarning, read_decoded
from drill_twin.recording.format import PathLike
from drill_twin.recording.reader import channel_spans, resolve_recording, Source
from drill_twin.recording.summary import summary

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

FloatArray = NDArray[np.float64]


@dataclass
class Stream:
    """One topic as arrays (``t_ns``: int64 ns on the recording's stamp clock, increasing)."""

    topic: str
    #: ROS 2 type, ``pkg/msg/Type``
    type_name: str
    t_ns: NDArray[np.int64]
    #: named float64 columns, shape (n,), SI units (names: see the module docstring)
    columns: dict[str, FloatArray]
    #: where ``t_ns`` came from: 'header' or 'log'
    time_source: str = 'header'
    #: ``header.frame_id`` of the first message ('' without a header)
    frame_id: str = ''
    #: ``1 / median interval``, Hz; None below two samples
    rate_hz: Optional[float] = None
    #: intervals longer than ``GAP_FACTOR`` median intervals
    n_gaps: int = 0
    #: longest interval, s (0 below two samples)
    max_gap_s: float = 0.0
    #: median absolute deviation of the intervals over the median interval
    jitter: float = 0.0
    #: samples dropped as exact duplicates of an earlier time
    n_dropped: int = 0
    #: True if the messages were not in time order (they are sorted)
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

        A regular stream is returned as it is (no copy); an irregular one is linearly
        interpolated onto ``t_ns[0] + k / rate_hz`` over the same interval (a straight line
        across a gap: ``n_gaps`` and ``max_gap_s`` say how long they are).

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
class StreamSummary(Stream):
    """A stream described without its samples (the segmented analysis): ``count`` samples,
    the sampling measured over the whole window; ``t_ns`` and the columns are empty."""

    count: int = 0

    def __len__(self) -> int:
        """Number of samples in the window."""
        return self.count


@dataclass
class Recording:
    """The loaded (window of a) recording; times in s count from ``t0_ns``."""

    #: the MCAP file or bag directory
    path: str
    #: loaded topics that had at least one message in the window
    streams: dict[str, Stream]
    #: recording start on the stamp clock, ns
    t0_ns: int
    #: length of the whole recording (first to last log time), s
    duration_s: float
    #: the window that was loaded, s from the start (end clipped to the recording)
    window_start_s: float
    window_end_s: float
    #: contract topics with no message in the window
    missing: tuple[str, ...] = ()
    #: topics in the file that were not loaded (e.g. ``/analysis/...``)
    other_topics: tuple[str, ...] = ()
    #: median ``stamp - log time`` of the stamped topics, ns (0 if none)
    clock_offset_ns: int = 0
    #: everything that was warned about while loading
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
    keep = np.concatenate(([True], np.diff(t) != 0))
    n_dup = int(t.size - keep.sum())
    if n_dup:
        t = t[keep]
        cols = {k: v[keep] for k, v in cols.items()}
    return t, cols, reordered, n_dup


def _span(path: str) -> dict[str, Any]:
    """Message count, first and last log time (ns), and per topic the same, of one file.

    From the statistics and message indexes of an indexed file, else :func:`summary`.
    """
    src = Source(path)
    try:
        stats = src.summary.statistics if src.summary is not None else None
        spans = channel_spans(src) if stats is not None and stats.message_count else None
        if spans is not None:
            topics = {}
            for cid, channel in src.summary.channels.items():
                n, lo, hi = spans.get(cid, (0, None, None))
                topics[channel.topic] = {'count': stats.channel_message_counts.get(cid, n),
                                         'start_ns': lo, 'end_ns': hi}
            return {'message_count': stats.message_count, 'start_ns': stats.message_start_time,
                    'end_ns': stats.message_end_time, 'topics': topics}
    finally:
        src.close()
    return summary(path)


def _warn_list(sink: list[str], message: str) -> None:
    warnings.warn(DatasetWarning(message), stacklevel=3)
    sink.append(message)


@dataclass(frozen=True)
class RecordingWindow:
    """Where a recording's messages lie (from its index) and the window asked of it."""

    files: list[str]
    #: first and last log time of the whole recording, ns
    t_first_ns: int
    t_last_ns: int
    #: topics in the files, in order of appearance
    in_file: list[str]
    #: per topic in the files: message count over the whole recording
    counts: dict[str, int]
    duration_s: float
    #: the window, s from the first log time (end clipped to the recording)
    start_s: float
    end_s: float


def recording_window(path: PathLike, start_s: Optional[float] = None,
                     end_s: Optional[float] = None) -> RecordingWindow:
    """The files, time span and topic counts of a recording and the window in it, from the
    index alone (no message is read); errors as :func:`load_recording`."""
    _check_window(start_s, end_s)
    path = os.fspath(path)
    files = resolve_recording(path)
    infos = [_span(f) for f in files]
    infos = [i for i in infos if i['start_ns'] is not None and i['message_count']]
    if not infos:
        raise AnalysisError(f'{path} holds no messages')
    t_first = min(int(i['start_ns']) for i in infos)
    t_last = max(int(i['end_ns']) for i in infos)
    in_file = list(dict.fromkeys(t for i in infos for t in i['topics']))
    counts: dict[str, int] = {}
    for i in infos:
        for topic, info in i['topics'].items():
            counts[topic] = counts.get(topic, 0) + int(info.get('count') or 0)
    duration_s = (t_last - t_first) * 1e-9
    w0 = 0.0 if start_s is None else float(start_s)
    w1 = duration_s if end_s is None else min(float(end_s), duration_s)
    if w1 <= w0 and not (w0 == 0.0 and duration_s == 0.0):
        raise AnalysisError(f'empty time window: the recording is {duration_s:.3f} s long, '
                            f'the window starts at {w0:g} s')
    return RecordingWindow(files, t_first, t_last, in_file, counts, duration_s, w0, w1)


def load_recording(path: PathLike, start_s: Optional[float] = None,
                   end_s: Optional[float] = None, *,
                   topics: Optional[Iterable[str]] = None, fast: bool = True,
                   progress: Optional[Callable[[float], None]] = None) -> Recording:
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
        Slice messages straight from their CDR bytes where the layout allows (else they
        are decoded); False decodes every message with ``mcap_ros2`` (for cross-checks).
    progress : callable, optional
        Called with the fraction of the indexed chunks read so far (fast path).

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
        The file is unfinished or damaged and was read in part.

    Notes
    -----
    A stream's times are its header stamps when the type has a header and every stamp is
    set, else its log times moved onto the stamp clock by the median ``stamp - log`` offset
    of the stamped topics, so all streams share one time base. The rate is ``1 / median
    interval``; gaps (> ``GAP_FACTOR`` intervals), jitter (> ``JITTER_LIMIT``) and
    out-of-order or duplicate stamps (sorted; duplicates dropped) flag a stream irregular.
    """
    _check_window(start_s, end_s)
    path = os.fspath(path)
    wanted = list(TOPICS) if topics is None else list(topics)
    log: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        win = recording_window(path, start_s, end_s)
        files, t_first, t_last, in_file = win.files, win.t_first_ns, win.t_last_ns, win.in_file
        duration_s, w0, w1 = win.duration_s, win.start_s, win.end_s
        start_ns = None if start_s is None else t_first + seconds_to_ns(w0)
        # end is exclusive in iter_messages: keep the last message of the recording
        end_ns = None if end_s is None or end_s > duration_s else t_first + seconds_to_ns(w1)
        collectors = (read_columnar(files, wanted, start_ns, end_ns, progress) if fast else
                      read_decoded(files, wanted, start_ns, end_ns))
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
    first = min((int(r[1].min()) for r in raw.values()), default=t_first)
    last = max((int(r[1].max()) for r in raw.values()), default=t_last)
    if start_s is None and end_s is None and max(first - t_first, t_last - last) > NS_PER_S:
        # e.g. /rosout stamped 0 by a node on sim time before the first /clock
        _warn_list(log, f'{path}: other topics have log times from {t_first * 1e-9:.3f} s to '
                   f'{t_last * 1e-9:.3f} s; the window is that of the analysed topics, '
                   f'{first * 1e-9:.3f} s to {last * 1e-9:.3f} s')
        t_first, t_last = first, last
        duration_s = w1 = (last - first) * 1e-9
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
            what = [text for flag, text in (
                (n_gaps, f'{n_gaps} gap(s), longest {max_gap:.3g} s'),
                (jitter > JITTER_LIMIT, f'jitter {100 * jitter:.1f} % of the interval'),
                (n_dup, f'{n_dup} duplicate stamp(s) dropped'),
                (reordered, 'out-of-order stamps sorted')) if flag]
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

"""Replay of recordings in wall time (ROS-free: the node supplies the publish callbacks).

:class:`Replayer` calls ``publish(topic, type_name, cdr_bytes)`` for each message of a
recording when it is due, ``wall0 + (t - t_first) / rate`` (``t``: log time, or the header
stamp with ``timing='stamp'``), and optionally ``clock(t_ns)`` every ``clock_period`` s.
Late messages go out at once (never dropped); pauses shift the schedule.

Flow control (:meth:`Replayer.flow_control`): a replay into consumers of the same process
(the lab's recorder) holds while ``backlog()`` -- messages published that the consumer has
not taken yet -- exceeds a bound. A hold is a pause (the schedule and ``/clock`` stop and
resume where they were), so the consumers see the recording's timing at a lower rate;
:attr:`ReplayStats.effective_rate` says which. Indexed files are read chunk by chunk with
:class:`~drill_twin.recording.columnar.Chunk` (vectorised framing, mcap's log-time order),
others through :func:`~drill_twin.recording.reader.iter_raw`.
"""
from __future__ import annotations

import heapq
import itertools
import math
import queue
import struct
import threading
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from drill_twin.contract.stamps import seconds_to_ns
from drill_twin.errors import ConfigError, RecordingError
from drill_twin.recording.cdr import has_header, header_stamp_ns
from drill_twin.recording.columnar import Chunk, decompress_chunk, chunk_plan
from drill_twin.recording.reader import Source, iter_raw, resolve_recording
from drill_twin.recording.summary import summary

#: With timing='stamp', messages are reordered by stamp within this much recording time.
REORDER_NS = 500_000_000
#: flow control: the consumer's backlog is looked at every this many messages (and always
#: before a wait); a hold polls it every HOLD_POLL_S and ends at half the bound, or when the
#: backlog has not fallen for HOLD_STALL_S (a consumer that will never take those messages,
#: e.g. a topic it has not joined: they are then left out of the count, ``stalls``)
BACKLOG_EVERY = 8
HOLD_POLL_S = 0.001
HOLD_STALL_S = 1.0


@dataclass(frozen=True)
class ReplayOptions:
    """What and how to replay.

    ``rate``: playback speed factor (> 0); ``loop``: start again at the end;
    ``start_offset`` / ``duration``: window in s from the recording's first message
    (``duration`` None = to the end); ``topics`` (None = all) and ``exclude``: recorded
    topic names; ``remap``: recorded name -> published name; ``timing``: 'log' or 'stamp';
    ``clock_period``: /clock interval in wall s.
    """

    rate: float = 1.0
    loop: bool = False
    start_offset: float = 0.0
    duration: Optional[float] = None
    topics: Optional[Sequence[str]] = None
    exclude: Sequence[str] = ()
    remap: dict = field(default_factory=dict)
    timing: str = 'log'
    clock_period: float = 0.01

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0 < self.rate <= 1000):
            raise ConfigError(f'rate = {self.rate!r} is out of range: allowed (0, 1000]')
        if not (math.isfinite(self.start_offset) and self.start_offset >= 0):
            raise ConfigError(f'start_offset = {self.start_offset!r} is out of range: '
                              f'allowed [0, inf) s')
        if self.duration is not None and not (math.isfinite(self.duration)
                                              and self.duration > 0):
            raise ConfigError(f'duration = {self.duration!r} is out of range: allowed '
                              f'(0, inf) s')
        if self.timing not in ('log', 'stamp'):
            raise ConfigError(f"timing = {self.timing!r} is invalid: 'log' or 'stamp'")
        if not (math.isfinite(self.clock_period) and self.clock_period > 0):
            raise ConfigError(f'clock_period = {self.clock_period!r} must be > 0 s')


def parse_remap(items: Sequence[str]) -> dict:
    """``['/rig/accel:=/old/accel']`` -> ``{'/rig/accel': '/old/accel'}``."""
    out = {}
    for item in items:
        if ':=' not in item:
            raise ConfigError(f'remap {item!r} is invalid: expected FROM:=TO')
        a, b = (s.strip() for s in item.split(':=', 1))
        if not a.startswith('/') or not b.startswith('/'):
            raise ConfigError(f'remap {item!r} is invalid: topic names must start with /')
        out[a] = b
    return out


@dataclass
class ReplayStats:
    """What a replay did: messages per published topic, loops, and schedule lateness."""

    published: dict = field(default_factory=dict)
    loops: int = 0
    lateness_ns: list = field(default_factory=list)
    clock_ticks: int = 0
    wall_s: float = 0.0
    first_publish: float = math.nan   # time.monotonic() of the first / last publication
    last_publish: float = math.nan
    #: recording time (ns) replayed: from the first to the last message published, summed
    #: over loops
    replayed_ns: int = 0
    holds: int = 0            # flow control: holds, their wall time, stalls (module doc)
    held_s: float = 0.0
    stalls: int = 0
    max_backlog: int = 0      # the largest backlog seen by flow control

    @property
    def span_s(self) -> float:
        """Wall time from the first to the last publication, s."""
        return self.last_publish - self.first_publish

    @property
    def effective_rate(self) -> float:
        """Recording time replayed per wall second from the first to the last publication
        (the requested rate, less what holds, pauses and lateness took); NaN before two."""
        span = self.span_s
        return self.replayed_ns * 1e-9 / span if span > 0 else math.nan

    def lateness_summary(self) -> dict:
        """Median, p99 and max of (actual - due) publish time, in ms."""
        if not self.lateness_ns:
            return {'median_ms': math.nan, 'p99_ms': math.nan, 'max_ms': math.nan}
        a = np.asarray(self.lateness_ns) * 1e-6
        return {'median_ms': float(np.median(a)), 'p99_ms': float(np.percentile(a, 99)),
                'max_ms': float(a.max())}


class Replayer:
    """Publish a recording's messages on schedule; run it in a thread of its own.

    Parameters
    ----------
    path : str
        A ``.mcap`` file or a rosbag2 bag directory.
    options : ReplayOptions
    publish : callable
        ``publish(topic, type_name, cdr_bytes)``; ``topic`` is already remapped.
    clock : callable, optional
        ``clock(t_ns)`` with the current recording time (for ``/clock``).
    """

    def __init__(self, path: str, options: ReplayOptions,
                 publish: Callable[[str, str, bytes], None],
                 clock: Optional[Callable[[int], None]] = None):
        self.path = path
        self.options = options
        self._publish = publish
        self._clock = clock
        self.files = resolve_recording(path)
        infos = [summary(f) for f in self.files]
        starts = [i['start_ns'] for i in infos if i['start_ns'] is not None]
        ends = [i['end_ns'] for i in infos if i['end_ns'] is not None]
        if not starts or not ends:  # empty, or so damaged that no message is readable
            raise RecordingError(f'{path}: no readable message to replay')
        self.start_ns, self.end_ns = min(starts), max(ends)
        self.channels: dict[str, tuple[str, str]] = {}
        for info in infos:
            for topic, t in info['topics'].items():
                if self._wanted(topic):
                    self.channels[self.out_name(topic)] = (
                        t['type'], t.get('offered_qos_profiles') or '')
        o = options
        self.window_start = self.start_ns + seconds_to_ns(o.start_offset)
        self.window_end = (self.end_ns + 1 if o.duration is None
                           else self.window_start + seconds_to_ns(o.duration))
        if self.window_start > self.end_ns:
            raise ConfigError(f'start_offset = {o.start_offset:g} s is past the end of the '
                              f'recording ({(self.end_ns - self.start_ns) * 1e-9:.3f} s long)')
        self.stats = ReplayStats()
        self._cv = threading.Condition()
        self._paused = False
        self._stop = False
        self._pause_began: Optional[float] = None
        self._wall0 = 0.0
        self._t0 = self.window_start
        self.position_ns = self.window_start
        self._backlog: Optional[Callable[[], int]] = None
        self._max_backlog = 0
        self._backlog_offset = 0

    def flow_control(self, backlog: Optional[Callable[[], int]], bound: int) -> None:
        """Hold while ``backlog()`` (messages published, not yet taken by the consumer)
        exceeds ``bound`` (module docstring); None: no flow control. Before :meth:`run`."""
        if bound < 1:
            raise ConfigError(f'backlog bound = {bound!r} is out of range: allowed [1, inf) '
                              'messages')
        self._backlog, self._max_backlog = backlog, int(bound)

    def _wanted(self, topic: str) -> bool:
        o = self.options
        return (o.topics is None or topic in o.topics) and topic not in o.exclude

    def out_name(self, topic: str) -> str:
        return self.options.remap.get(topic, topic)

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def stopped(self) -> bool:
        return self._stop

    def pause(self) -> None:
        with self._cv:
            if not self._paused:
                self._paused = True
                self._pause_began = time.monotonic()
            self._cv.notify_all()

    def resume(self) -> None:
        with self._cv:
            if self._paused:
                self._wall0 += time.monotonic() - (self._pause_began or time.monotonic())
                self._paused = False
            self._cv.notify_all()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()

    @property
    def progress(self) -> float:
        """Fraction of the window replayed (in the current loop)."""
        span = max(1, min(self.window_end, self.end_ns + 1) - self.window_start)
        return min(1.0, max(0.0, (self.position_ns - self.window_start) / span))

    def _wall_due(self, t_ns: int) -> float:
        return self._wall0 + (t_ns - self._t0) * 1e-9 / self.options.rate

    def _wait_until(self, t_ns: int) -> bool:
        """Sleep until the wall time due for recording time ``t_ns`` (ticking the clock,
        honouring pause); False = stop. The due time is recomputed after every wake-up: a
        pause shifts the schedule by its length (:meth:`resume`), so a message that was
        waiting when the pause began still waits out the rest of its interval."""
        period = self.options.clock_period
        while True:
            with self._cv:
                while self._paused and not self._stop:
                    self._cv.wait(0.1)
                if self._stop:
                    return False
            due = self._wall_due(t_ns)
            now = time.monotonic()
            if self._clock is not None and now >= self._next_tick:
                # never ahead of the message waited for (a late wake-up would run sim time
                # past data not yet published)
                self._clock(min(t_ns, self._t0 + int((now - self._wall0)
                                                     * self.options.rate * 1e9)))
                self.stats.clock_ticks += 1
                self._next_tick = now + period
            if now >= due:
                return True
            target = min(due, self._next_tick) if self._clock is not None else due
            with self._cv:
                if not (self._paused or self._stop):  # else a pause began since the check
                    self._cv.wait(max(0.0, target - time.monotonic()))

    @property
    def flow_controlled(self) -> bool:
        """True if :meth:`flow_control` set a backlog."""
        return self._backlog is not None

    def _hold(self) -> None:
        """Flow control: wait while the consumer's backlog is above the bound; the wait
        shifts the schedule as a pause does (no /clock tick in it)."""
        backlog = self._backlog() - self._backlog_offset
        st = self.stats
        st.max_backlog = max(st.max_backlog, backlog)
        if backlog <= self._max_backlog:
            return
        began = since = time.monotonic()
        st.holds += 1
        low, least = self._max_backlog // 2, backlog
        while not self._stop:
            with self._cv:
                self._cv.wait(HOLD_POLL_S)
            backlog = self._backlog() - self._backlog_offset
            now = time.monotonic()
            if backlog <= low:
                break
            if backlog < least:
                least, since = backlog, now
            elif now - since >= HOLD_STALL_S:
                self._backlog_offset += backlog
                st.stalls += 1
                break
        held = time.monotonic() - began
        with self._cv:
            self._wall0 += held
        self._next_tick += held
        st.held_s += held

    def _messages(self):
        """The window's messages, read ahead in a thread so decompression never delays one."""
        q: queue.Queue = queue.Queue(maxsize=50_000)
        done = object()
        failure: list[BaseException] = []

        def reader() -> None:
            try:
                for item in self._read():
                    while not self._stop:
                        try:
                            q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if self._stop:
                        return
            except BaseException as exc:  # re-raised in the replay thread
                failure.append(exc)
            finally:
                q.put(done)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            th = threading.Thread(target=reader, name='replay-reader', daemon=True)
            th.start()
            while True:
                item = q.get()
                if item is done:
                    break
                yield item
            th.join()
        for w in caught:  # warnings raised in the reader thread reach the caller here
            warnings.warn(w.message, stacklevel=2)
        if failure:
            raise failure[0]

    def _read(self):
        """Messages in schedule order; by stamp through a heap holding ``REORDER_NS``."""
        inv = {v: k for k, v in self.options.remap.items()}
        topics = [t for t in (inv.get(c, c) for c in self.channels) if self._wanted(t)]
        stamp = self.options.timing == 'stamp'
        heap: list = []
        seq = 0
        for topic, type_name, log_ns, data in _raw_messages(
                self.path, topics, self.window_start, self.window_end):
            if not stamp:
                yield topic, type_name, log_ns, data
                continue
            t = header_stamp_ns(data) if has_header(type_name) else None
            heapq.heappush(heap, (log_ns if t is None else t, seq, topic, type_name, data))
            seq += 1
            while heap and heap[0][0] <= log_ns - REORDER_NS:
                t0, _, tp, ty, d = heapq.heappop(heap)
                yield tp, ty, t0, d
        while heap:
            t0, _, tp, ty, d = heapq.heappop(heap)
            yield tp, ty, t0, d

    def run(self) -> ReplayStats:
        """Replay (blocking) until the end (or forever with ``loop``) or :meth:`stop`.

        The schedule starts when the first message has been read (so the first chunk's
        decompression does not make the opening messages late); each loop restarts it.
        """
        began = time.monotonic()
        self._t0 = self.window_start
        try:
            while not self._stop:
                messages = self._messages()
                first = next(messages, None)
                if first is None:
                    return self.stats
                self._wall0 = time.monotonic() - (first[2] - self._t0) * 1e-9 / self.options.rate
                self._next_tick = time.monotonic()
                if not self._play(itertools.chain([first], messages), first[2]):
                    messages.close()
                    return self.stats
                self.stats.loops += 1
                if not self.options.loop:
                    return self.stats
            return self.stats
        finally:
            self.stats.wall_s = time.monotonic() - began

    def _play(self, messages, t_first: int) -> bool:
        """Publish one pass on schedule; False if stopped."""
        st, published, lateness = self.stats, self.stats.published, self.stats.lateness_ns
        hold = self._hold if self._backlog is not None else None
        count, last = 0, None
        try:
            for topic, type_name, t, data in messages:
                if hold is not None and count % BACKLOG_EVERY == 0:
                    hold()
                count += 1
                if not self._wait_until(t):
                    return False
                due = self._wall_due(t)
                name = self.out_name(topic)
                self._publish(name, type_name, data)
                now = time.monotonic()
                if math.isnan(st.first_publish):
                    st.first_publish = now
                st.last_publish = now
                lateness.append(int((now - due) * 1e9))
                published[name] = published.get(name, 0) + 1
                self.position_ns = last = t
            return True
        finally:
            if last is not None:
                st.replayed_ns += last - t_first


def _raw_messages(path: str, topics: list, start_ns: int, end_ns: int):
    """``(topic, type_name, log_ns, cdr_bytes)`` in log-time order (ties: file position, as
    mcap's indexed reader), file after file of a bag; indexed files chunk by chunk
    (:func:`_indexed_messages`), the others through :func:`iter_raw` (damage handling)."""
    for file in resolve_recording(path):
        src = Source(file)
        try:
            indexed = src.summary is not None and bool(src.summary.chunk_indexes)
            if indexed:
                yield from _indexed_messages(src, set(topics), start_ns, end_ns)
        finally:
            src.close()
        if not indexed:
            for topic, type_name, log_ns, _pub, data, _meta in iter_raw(
                    file, topics, start_ns, end_ns):
                yield topic, type_name, log_ns, data


def _indexed_messages(src: Source, topics: set, start_ns: int, end_ns: int):
    """The wanted CDR messages of an indexed file in mcap's log-time order: chunks by their
    first log time; a message goes out once no chunk still to be read can start before it.
    RecordingError on damage (a chunk's CRC, framing)."""
    summ = src.summary
    ids = {cid: (ch.topic, summ.schemas[ch.schema_id].name)
           for cid, ch in summ.channels.items()
           if ch.topic in topics and ch.message_encoding == 'cdr'
           and summ.schemas.get(ch.schema_id) is not None}
    if not ids:
        return
    plan = sorted(chunk_plan(src, set(ids), start_ns, end_ns),
                  key=lambda i: (i.message_start_time, i.chunk_start_offset))
    wanted = np.zeros(1 << 16, dtype=bool)
    wanted[list(ids)] = True
    fd = src.file.fileno()
    datas: dict[int, bytes] = {}
    empty = np.empty(0, dtype=np.int64)
    pending = [empty] * 6        # log time, chunk offset, position, channel, start, length
    for i, index in enumerate(plan):
        offset = index.chunk_start_offset
        try:
            data = decompress_chunk(fd, offset, index.chunk_length)
            chunk = Chunk(data)
        except (ValueError, struct.error, KeyError, OSError) as exc:
            raise RecordingError(
                f'{src.path}: damaged data in an indexed recording ({type(exc).__name__}: '
                f'{exc}); recover() copies out what is readable') from exc
        log = chunk.log_time
        keep = wanted[chunk.channel] & (log >= start_ns) & (log < end_ns)
        n = int(keep.sum())
        if n:
            datas[offset] = data
            parts = (log[keep], np.full(n, offset, dtype=np.int64),
                     np.flatnonzero(keep).astype(np.int64),
                     chunk.channel[keep].astype(np.int64), chunk.data_start[keep],
                     chunk.data_len[keep])
            pending = [np.concatenate((a, b)) for a, b in zip(pending, parts)]
        upto = plan[i + 1].message_start_time if i + 1 < len(plan) else None
        ready = pending[0] < upto if upto is not None else np.ones(pending[0].size, bool)
        if not ready.any():
            continue
        out = [a[ready] for a in pending]
        pending = [a[~ready] for a in pending]
        order = np.lexsort((out[2], out[1], out[0]))
        for log_ns, off, cid, at, length in zip(
                out[0][order].tolist(), out[1][order].tolist(), out[3][order].tolist(),
                out[4][order].tolist(), out[5][order].tolist()):
            topic, type_name = ids[cid]
            yield topic, type_name, log_ns, datas[off][at:at + length]
        still = set(pending[1].tolist())
        for off in [o for o in datas if o not in still]:
            del datas[off]

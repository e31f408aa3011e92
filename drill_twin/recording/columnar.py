"""Columnar reading of indexed recordings: chunks straight to per-topic column arrays.

The chunks that overlap the time window and hold a wanted channel (chunk index) are read
and decompressed in threads; the records of a chunk are located by vectorised scanning of
its framing, and the messages of a fixed-layout topic are sliced into columns by one
compiled pass over their words (``_gather``), which checks every message against the
layout of the topic's first message. A topic that fails the check is decoded instead
(rules: docs/design.md).

Size: one pool job (``_work``) reads, inflates into a reused buffer, locates the records and
gathers every topic's columns of 4 chunks in one pass; the chunk framing and the column
gathers share that job's private buffers and word views, so they stay one module (the
replayer uses only the public ``Chunk``, ``chunk_plan`` and ``decompress_chunk``).
"""
from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import functools
import os
import struct
import threading
from typing import Any, Callable, Iterator, Optional
import zlib

import lz4.frame
from mcap.opcode import Opcode
import numpy as np
from numpy.typing import NDArray
import zstandard

try:                     # zlib-ng's CRC-32 (the same IEEE polynomial) is ~5x zlib 1.2's
    from zlib_ng.zlib_ng import crc32 as _crc32
except ImportError:      # pragma: no cover - the optional speed-up is not installed
    _crc32 = zlib.crc32

from drill_twin.contract.stamps import join_ns_array
from drill_twin.errors import RecordingError
from drill_twin.recording.extract import FloatArray, RawCollector, read_decoded, read_raw
from drill_twin.recording.reader import Source

Int64Array = NDArray[np.int64]
_MESSAGE_HEAD = 2 + 4 + 8 + 8          # channel id, sequence, log time, publish time
_MESSAGE_INDEX = 0x07
#: Chunks inflated into one buffer and gathered together by a pool job (~4 MB): the
#: per-topic numpy calls, not the bytes, were most of a 1 MB chunk's cost.
CHUNKS_PER_JOB = 4


def _view(buf: NDArray[np.uint8], dtype: str) -> NDArray[Any]:
    """``buf`` as ``dtype`` values starting at every byte: ``view[q]`` is the one at byte q."""
    size = np.dtype(dtype).itemsize
    return np.ndarray(shape=(max(buf.size - size + 1, 0),), dtype=dtype, buffer=buf,
                      strides=(1,))


def _u64(buf: NDArray[np.uint8], at: Int64Array) -> NDArray[np.uint64]:
    return _view(buf, '<u8')[at]


def _walk(buf: NDArray[np.uint8]) -> tuple[Int64Array, Int64Array]:
    """(start, length) of each record by stepping through the framing (the slow path)."""
    data, n = buf.tobytes(), buf.size
    starts, lengths, pos = [], [], 0
    while pos < n:
        if pos + 9 > n:
            raise ValueError(f'record header cut off at byte {pos} of the chunk')
        _, length = struct.unpack_from('<BQ', data, pos)
        if length > n - pos - 9:
            raise ValueError(f'record at byte {pos} of the chunk runs past its end')
        starts.append(pos)
        lengths.append(length)
        pos += 9 + length
    return np.array(starts, dtype=np.int64), np.array(lengths, dtype=np.int64)


def locate_records(buf: NDArray[np.uint8]) -> tuple[Int64Array, Int64Array]:
    """(start, length) of each record of a decompressed chunk, in bytes.

    Candidates are the bytes that could open a schema, channel or message record with a
    length that fits; the sorted candidates that chain from byte 0 (each record ends where
    the next one starts, the last at the end of the chunk) are then exactly the records.
    Chunks this does not resolve (other record kinds, candidates inside the data) are
    stepped through record by record. ValueError if the framing is broken.
    """
    n = buf.size
    if n < 9:
        return _walk(buf)
    head = buf[:n - 8]
    cand = np.flatnonzero((head - np.uint8(Opcode.SCHEMA)) <= Opcode.MESSAGE - Opcode.SCHEMA)
    lengths = _u64(buf, cand + 1).astype(np.int64)  # a length >= 2**63 is negative here
    fits = (lengths >= 0) & (lengths <= n - cand - 9)
    starts, lengths = cand[fits], lengths[fits]
    for _ in range(3):
        if not starts.size or starts[0] != 0:
            break
        ends = starts + 9 + lengths
        if ends[-1] == n and np.array_equal(ends[:-1], starts[1:]):
            return starts, lengths
        hit = np.searchsorted(starts, ends)         # a real record is its forerunner's end
        inside = hit < starts.size
        keep = np.zeros(starts.size, dtype=bool)
        keep[hit[inside][starts[hit[inside]] == ends[inside]]] = True
        keep[0] = True
        starts, lengths = starts[keep], lengths[keep]
    return _walk(buf)


class Chunk:
    """The messages of one decompressed chunk: per-message arrays, file order."""

    def __init__(self, data: bytes) -> None:
        self.buf = np.frombuffer(data, dtype=np.uint8)
        starts, lengths = locate_records(self.buf)
        is_msg = self.buf[starts] == Opcode.MESSAGE
        at, lengths = starts[is_msg] + 9, lengths[is_msg]
        if np.any(lengths < _MESSAGE_HEAD):
            raise ValueError('a message record shorter than its header')
        self.channel = _view(self.buf, '<u2')[at]
        self.log_time = _u64(self.buf, at + 6).astype(np.int64)
        self.data_start = at + _MESSAGE_HEAD
        self.data_len = lengths - _MESSAGE_HEAD


def _record(fd: int, offset: int, length: int) -> tuple[str, memoryview, int, int]:
    """(compression, compressed body, uncompressed size, CRC) of the chunk record at
    ``offset`` (file descriptor ``fd``)."""
    raw = os.pread(fd, length, offset)
    if len(raw) < 9 + 32:
        raise ValueError('chunk record cut off')
    start, end, size, crc, n = struct.unpack_from('<QQQII', raw, 9)
    compression = raw[41:41 + n].decode('utf-8')
    (n_data,) = struct.unpack_from('<Q', raw, 41 + n)
    body = memoryview(raw)[49 + n:49 + n + n_data]
    if len(body) != n_data:
        raise ValueError('chunk data cut off')
    return compression, body, size, crc


def _inflate(compression: str, body: memoryview, size: int) -> bytes:
    """The chunk data inflated; ValueError if it does not inflate (damage)."""
    try:
        if compression == 'zstd':
            return zstandard.decompress(body, size)
        if compression == 'lz4':
            return lz4.frame.decompress(body)
    except (zstandard.ZstdError, RuntimeError) as exc:     # lz4 raises RuntimeError
        raise ValueError(f'{compression} chunk data does not inflate ({exc})') from None
    return bytes(body)


def decompress_chunk(fd: int, offset: int, length: int) -> bytes:
    """Read the chunk record at ``offset`` (file descriptor ``fd``), inflate, CRC-check;
    ValueError (or struct.error) on damage."""
    compression, body, size, crc = _record(fd, offset, length)
    data = _inflate(compression, body, size)
    if crc and _crc32(data) != crc:
        raise ValueError(f'chunk CRC mismatch at byte {offset}')
    return data


_LOCAL = threading.local()          # a zstd context per pool thread


def _zstd_into(body: memoryview, out: NDArray[np.uint8]) -> None:
    """Inflate the zstd frame ``body`` (its header announces ``out.size`` bytes) into
    ``out``: no fresh 1 MB object per chunk, whose first touch of each page cost ~2x the
    inflating itself."""
    dctx = getattr(_LOCAL, 'dctx', None)
    if dctx is None:
        dctx = _LOCAL.dctx = zstandard.ZstdDecompressor()
    view, got = memoryview(out), 0
    try:
        with dctx.stream_reader(body) as reader:
            while got < out.size:
                n = reader.readinto(view[got:])
                if not n:
                    raise ValueError('zstd chunk data shorter than its frame header says')
                got += n
    except zstandard.ZstdError as exc:
        raise ValueError(f'zstd chunk data does not inflate ({exc})') from None


class _Buffers:
    """Inflated-chunk buffers, handed back once their job's results are taken."""

    def __init__(self) -> None:
        self._free: list[NDArray[np.uint8]] = []
        self._lock = threading.Lock()

    def take(self, size: int) -> NDArray[np.uint8]:
        """A buffer of at least ``size`` bytes."""
        with self._lock:
            for k, b in enumerate(self._free):
                if b.size >= size:
                    return self._free.pop(k)
        return np.empty(size + size // 8, dtype=np.uint8)

    def give(self, buf: NDArray[np.uint8]) -> None:
        with self._lock:
            self._free.append(buf)


def _index_offsets(fd: int, index: Any) -> Optional[dict[int, Int64Array]]:
    """Record offsets in the inflated chunk per channel, from its message index records
    (read after the chunk), or None if they are missing or do not parse."""
    where = index.message_index_offsets
    if not where or not index.message_index_length:
        return None
    base = min(where.values())
    size = index.chunk_start_offset + index.chunk_length + index.message_index_length - base
    if size <= 0:
        return None
    raw = os.pread(fd, size, base)
    out = {}
    for cid, off in where.items():
        r = off - base
        if r < 0 or r + 15 > len(raw) or raw[r] != _MESSAGE_INDEX:
            return None
        channel, n = struct.unpack_from('<HI', raw, r + 9)
        if channel != cid or n % 16 or r + 15 + n > len(raw):
            return None
        entries = np.frombuffer(raw, '<i8', count=n // 8, offset=r + 15)
        out[cid] = entries[1::2]
    return out


def _chain(buf: NDArray[np.uint8], offsets: dict[int, Int64Array]
           ) -> Optional[tuple[Int64Array, Int64Array]]:
    """(record starts, lengths) of the chunk's messages in file order, if the message index
    offsets are exactly the chunk's message records (after a few leading schema or channel
    records); None if they are not (then the chunk is scanned)."""
    n = buf.size
    every = np.concatenate(list(offsets.values()))
    if every.size > 1 and np.any(every[1:] < every[:-1]):
        every = np.sort(every)
    if not every.size or every[0] < 0 or every[-1] > n - 9 - 22:
        return None
    if not np.all(buf[every] == Opcode.MESSAGE):
        return None
    lengths = _u64(buf, every + 1).astype(np.int64)
    ends = every + 9 + lengths
    if ends[-1] != n or not np.array_equal(ends[:-1], every[1:]) or lengths.min() < 22:
        return None
    pos = 0
    for _ in range(64):                      # schema and channel records before the first
        if pos >= every[0]:
            break
        if pos + 9 > n or buf[pos] == Opcode.MESSAGE:
            return None
        pos += 9 + int.from_bytes(buf[pos + 1:pos + 9], 'little')
    return (every, lengths) if pos == every[0] else None


@dataclass(frozen=True)
class _Spec:
    """How one topic's messages become a block: the 8-byte words gathered per message
    (``index``, byte offsets in the payload), of which the first ``n_check`` must equal
    ``want`` under ``mask`` (frame id, joint names, sequence counts), then the stamp word
    (stamped types) and one word per column (``-1``: a NaN column)."""

    length: int
    index: Int64Array
    mask: NDArray[np.uint64]
    want: NDArray[np.uint64]
    stamped: bool
    columns: tuple[tuple[str, int], ...]

    @property
    def n_check(self) -> int:
        return self.want.size


def _spec(lay: Any, columns: dict[str, int], first: bytes) -> Optional[_Spec]:
    """The :class:`_Spec` of a topic from its layout and first message (None: unsliceable)."""
    n = lay.length
    if n < 12:
        return None
    head = 8 if lay.stamped else 0
    base = lay.keep[-1][0] - head if len(lay.keep) > int(lay.stamped) else 0
    ranges = [(base + r, base + r + len(ref)) for r, ref in lay.counts]
    if lay.check[1] > lay.check[0]:
        ranges.append(lay.check)
    words, masks = [], []
    for a, b in ranges:
        for p in range(a, b, 8):
            q = min(p, n - 8)
            bits = sum(0xFF << (8 * (j - q)) for j in range(q, q + 8) if p <= j < b)
            words.append(q)
            masks.append(bits)
    index = list(words) + ([4] if lay.stamped else [])
    cols = []
    for name, r in columns.items():
        if r < 0:
            cols.append((name, -1))
        else:
            cols.append((name, len(index)))
            index.append(base + r)
    if any(q < 0 or q + 8 > n for q in index):
        return None
    mask = np.array(masks, dtype=np.uint64)
    want = np.array([int.from_bytes(first[q:q + 8], 'little') for q in words],
                    dtype=np.uint64) & mask
    return _Spec(n, np.array(index, dtype=np.int64), mask, want, lay.stamped, tuple(cols))


def _take(spec: _Spec, buf: NDArray[np.uint8], at: Int64Array, lengths: Int64Array
          ) -> Optional[tuple[Optional[Int64Array], NDArray[np.uint64]]]:
    """(stamps in ns or None, block) of the messages at ``at``, or None if a message breaks
    the spec. One compiled pass reads each message's words (:mod:`._gather`); the block
    holds one row per gathered word after the checked ones (the stamp word first when
    stamped): word ``j`` of ``spec.index`` is row ``j - spec.n_check``."""
    if not np.all(lengths == spec.length):
        return None
    from drill_twin.recording._gather import anonymous, gather_words   # numba: first gather
    k = spec.n_check
    block = anonymous((spec.index.size - k, at.size))
    if not gather_words(_view(buf, '<u8'), np.ascontiguousarray(at, dtype=np.int64),
                        spec.index, spec.mask, spec.want, block):
        return None
    stamps = None
    if spec.stamped:
        w = block[0]
        stamps = join_ns_array((w & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32),
                               w >> np.uint64(32))
    return stamps, block


#: One channel's messages of a chunk: (payload starts, lengths, log times), and the
#: gathered words when the worker had the topic's spec (None: it broke the spec).
_Part = tuple[Int64Array, Int64Array, Int64Array, Any]
_UNSET = object()


def _messages(fd: int, index: Any, buf: NDArray[np.uint8]
              ) -> tuple[Int64Array, Int64Array, NDArray[np.uint16]]:
    """(record data starts, data lengths, channels) of the messages of one inflated chunk
    ``buf``, in file order: its message index offsets when they chain, else scanned."""
    offsets = _index_offsets(fd, index)
    records = None if offsets is None else _chain(buf, offsets)
    if records is not None:                  # the channel is the record's, as when scanned
        starts, lengths = records
        return starts + 9, lengths, _view(buf, '<u2')[starts + 9]
    chunk = Chunk(buf)
    return chunk.data_start - _MESSAGE_HEAD, chunk.data_len + _MESSAGE_HEAD, chunk.channel


def _work(fd: int, indexes: list[Any], want: set[int], known: NDArray[np.bool_],
          specs: dict[int, _Spec], start_ns: Optional[int], end_ns: Optional[int],
          buffers: _Buffers) -> tuple[NDArray[np.uint8], dict[int, _Part], dict[int, int]]:
    """Everything of a few consecutive chunks that needs no shared state (a pool thread).

    The chunks are inflated end to end into one buffer (from ``buffers``: give it back once
    the parts are taken), so each topic is gathered with one set of numpy calls per job.
    Returns the buffer, the parts per channel and, per channel, the first of the chunks
    (0, 1, ...) that holds it: the order in which topics are met, as chunk by chunk.
    """
    records = [_record(fd, i.chunk_start_offset, i.chunk_length) for i in indexes]
    inflated: list[Optional[bytes]] = []
    for compression, body, size, _ in records:
        direct = compression == 'zstd' and zstandard.frame_content_size(body) == size
        inflated.append(None if direct else _inflate(compression, body, size))
    sizes = [r[2] if d is None else len(d) for r, d in zip(records, inflated)]
    buf = buffers.take(sum(sizes))
    pieces, pos = [], 0
    for index, (_, body, _, crc), data, size in zip(indexes, records, inflated, sizes):
        out = buf[pos:pos + size]
        if data is None:
            _zstd_into(body, out)
        else:
            out[:] = np.frombuffer(data, dtype=np.uint8)
        if crc and _crc32(out) != crc:
            raise ValueError(f'chunk CRC mismatch at byte {index.chunk_start_offset}')
        at, lengths, channel = _messages(fd, index, out)
        pieces.append((at + pos, lengths, channel))
        pos += size
    at, lengths, channel = (np.concatenate([p[j] for p in pieces]) for j in range(3))
    if not known[channel].all():
        raise ValueError('a message of an unknown channel')
    chunk_of = np.repeat(np.arange(len(pieces)), [p[0].size for p in pieces])
    parts: dict[int, _Part] = {}
    firsts: dict[int, int] = {}
    for cid in np.flatnonzero(np.bincount(channel)).tolist():
        if cid not in want:
            continue
        sel = channel == cid
        firsts[cid] = int(chunk_of[np.argmax(sel)])
        at_c, len_c = at[sel], lengths[sel]
        logs = _u64(buf, at_c + 6).view(np.int64)
        if start_ns is not None or end_ns is not None:
            keep = np.ones(at_c.size, dtype=bool)
            if start_ns is not None:
                keep &= logs >= start_ns
            if end_ns is not None:
                keep &= logs < end_ns
            if not keep.all():
                at_c, len_c, logs = at_c[keep], len_c[keep], logs[keep]
        if not at_c.size:
            continue
        at_c, len_c = at_c + _MESSAGE_HEAD, len_c - _MESSAGE_HEAD
        spec = specs.get(cid)
        parts[cid] = (at_c, len_c, logs, _UNSET if spec is None else
                      _take(spec, buf, at_c, len_c))
    return buf, parts, firsts


def chunk_plan(src: Source, channel_ids: set[int], start_ns: Optional[int],
               end_ns: Optional[int]) -> list[Any]:
    """Chunk indexes to read, in file order: overlapping the window, holding a wanted channel.

    A chunk without message indexes may hold any channel and is kept.
    """
    plan = []
    for index in src.summary.chunk_indexes:
        if start_ns is not None and index.message_end_time < start_ns:
            continue
        if end_ns is not None and index.message_start_time >= end_ns:
            continue
        held = index.message_index_offsets
        if held and not channel_ids.intersection(held):
            continue
        plan.append(index)
    return sorted(plan, key=lambda i: i.chunk_start_offset)


def _results(src: Source, plan: list[Any], job: Callable[[Any], Any],
             threads: Optional[int] = None) -> Iterator[Any]:
    """``job(item)`` of every item of ``plan`` in order, run ahead in a thread pool (at most
    ``2 * threads`` items in memory). RecordingError on damage."""
    threads = threads or min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=threads) as pool:
        pending: deque = deque()
        todo = iter(plan)
        for index in todo:
            pending.append(pool.submit(job, index))
            if len(pending) >= 2 * threads:
                break
        while pending:
            future = pending.popleft()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(pool.submit(job, nxt))
            try:
                result = future.result()
            except Exception as exc:
                for f in pending:
                    f.cancel()
                raise RecordingError(
                    f'{src.path}: damaged data in an indexed recording ({type(exc).__name__}: '
                    f'{exc}); recover() copies out what is readable') from exc
            yield result


class ColumnCollector(RawCollector):
    """One topic's columns, gathered block by block out of decompressed chunks."""

    def __init__(self, topic: str, type_name: str, first: bytes) -> None:
        super().__init__(topic, type_name, first)
        self.logs: list[Int64Array] = []       # non-empty once a message is taken
        self.stamps: list[Int64Array] = []
        self.spec = _spec(self.layout, self.columns, first) if self.ok else None
        self.ok = self.spec is not None
        self.blocks: list[NDArray[np.uint64]] = []    # gathered words, a block per job

    def add_words(self, logs: Int64Array, taken: Optional[tuple]) -> None:
        """Take one block of :func:`_take` (None: a layout change drops the topic)."""
        if not self.ok:
            return
        if taken is None:
            self.ok = False               # layout changed: this topic goes through the decoder
            self.blocks, self.logs, self.stamps = [], [], []
            return
        stamps, block = taken
        self.logs.append(logs)
        if stamps is not None:
            self.stamps.append(stamps)
        self.blocks.append(block)

    def add_block(self, buf: NDArray[np.uint8], at: Int64Array, lengths: Int64Array,
                  logs: Int64Array) -> None:
        """Take the messages whose data start at ``at``; a layout change drops the topic."""
        if self.ok and at.size:
            self.add_words(logs, _take(self.spec, buf, at, lengths))

    def finish(self) -> tuple[Int64Array, Int64Array, dict[str, FloatArray]]:
        """(stamps or log times, log times, columns) in log-time order, ns and SI.

        The columns are allocated whole and each block is dropped once copied (peak memory:
        the arrays and one block)."""
        logs = _join(self.logs)
        self.logs = [logs]
        stamps = _join(self.stamps) if self.spec.stamped else logs
        self.stamps = []
        k = self.spec.n_check
        cols = {name: np.full(logs.size, np.nan) if j < 0 else np.empty(logs.size)
                for name, j in self.spec.columns}
        rows = [(cols[name], j - k) for name, j in self.spec.columns if j >= 0]
        pos, blocks = 0, self.blocks
        blocks.reverse()
        while blocks:
            block = blocks.pop()
            n = block.shape[1]
            for col, r in rows:
                col[pos:pos + n] = block[r].view('<f8')
            pos += n
        if logs.size > 1 and np.any(np.diff(logs) < 0):   # the index reader's order
            order = np.argsort(logs, kind='stable')
            stamps, logs = stamps[order], logs[order]
            cols = {c: v[order] for c, v in cols.items()}
        return stamps, logs, cols

    def counts_ok(self) -> bool:
        """Sequence lengths are checked per block."""
        return True


def _join(blocks: list) -> NDArray[Any]:
    """The blocks end to end, emptying the list (each block freed once copied)."""
    if len(blocks) == 1:
        return blocks.pop()
    out = np.empty(sum(b.size for b in blocks), dtype=blocks[0].dtype)
    pos = 0
    blocks.reverse()
    while blocks:
        b = blocks.pop()
        out[pos:pos + b.size] = b
        pos += b.size
    return out


def read_columnar(files: list[str], wanted: list[str], start_ns: Optional[int],
                  end_ns: Optional[int], progress: Optional[Callable[[float], None]] = None
                  ) -> dict[str, Any]:
    """Read the wanted topics into collectors (topic -> collector), columnar where it can.

    Indexed files are read chunk by chunk into columns; a topic whose messages do not all
    fit its first message's layout is decoded, and files without a usable chunk index go
    through the linear reader (:func:`~drill_twin.recording.extract.read_raw`).
    ``progress`` is called with the fraction of the chunks read. RecordingError:
    unreadable file, damage inside an indexed file.
    """
    sources = []
    try:
        for path in files:
            src = Source(path)
            sources.append(src)
            if src.summary is None or not src.summary.chunk_indexes:
                return read_raw(files, wanted, start_ns, end_ns)
        found: dict[str, ColumnCollector] = {}
        for k, src in enumerate(sources):
            step = None if progress is None else \
                (lambda f, k=k: progress((k + f) / len(sources)))
            _read_file(src, set(wanted), start_ns, end_ns, found, step)
    finally:
        for src in sources:
            src.close()
    collectors: dict[str, Any] = {t: c for t, c in found.items() if c.ok}
    slow = [t for t in found if t not in collectors]
    return read_decoded(files, slow, start_ns, end_ns, collectors) if slow else collectors


def _read_file(src: Source, topics: set[str], start_ns: Optional[int],
               end_ns: Optional[int], collectors: dict[str, ColumnCollector],
               progress: Optional[Callable[[float], None]]) -> None:
    summ = src.summary
    ids = {cid for cid, ch in summ.channels.items() if ch.topic in topics
           and ch.message_encoding == 'cdr' and summ.schemas.get(ch.schema_id) is not None}
    known = np.zeros(1 << 16, dtype=bool)
    known[list(summ.channels)] = True
    plan = chunk_plan(src, ids, start_ns, end_ns)
    jobs = [plan[k:k + CHUNKS_PER_JOB] for k in range(0, len(plan), CHUNKS_PER_JOB)]
    specs: dict[int, _Spec] = {}         # read by the pool threads: set once per channel
    buffers = _Buffers()
    fd = src.file.fileno()
    job = functools.partial(_work, fd, want=ids, known=known, specs=specs, start_ns=start_ns,
                            end_ns=end_ns, buffers=buffers)
    for done, (buf, parts, firsts) in enumerate(_results(src, jobs, job), 1):
        if progress is not None:
            progress(done / len(jobs))
        # topics are met in the order of their first chunk, then of channel id (as scanned)
        for cid in sorted(parts, key=lambda c: (firsts[c], c)):
            at, lengths, logs, words = parts[cid]
            channel = summ.channels[cid]
            col = collectors.get(channel.topic)
            if col is None:
                first = buf[at[0]:at[0] + lengths[0]].tobytes()
                col = collectors[channel.topic] = ColumnCollector(
                    channel.topic, summ.schemas[channel.schema_id].name, first)
            if col.ok and cid not in specs:
                specs[cid] = col.spec
            if words is _UNSET:
                col.add_block(buf, at, lengths, logs)
            else:
                col.add_words(logs, words)
            if not col.ok:
                specs.pop(cid, None)
        buffers.give(buf)

"""Columnar reading of indexed recordings: chunks straight to per-topic column arrays.

The chunks that overlap the time window and hold a wanted channel (chunk index) are read
and decompressed in threads; the records of a chunk are located by vectorised scanning of
its framing, and the messages of a fixed-layout topic are sliced into columns with one
gather per field, after every message is checked against the layout of the topic's first
message. A topic that fails the check is decoded instead (rules: docs/design.md).
"""
from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
import os
import struct
from typing import Any, Callable, Iterator, Optional
import zlib

import lz4.frame
from mcap.opcode import Opcode
import numpy as np
from numpy.typing import NDArray
import zstandard

from drill_twin.contract.stamps import join_ns_array
from drill_twin.errors import RecordingError
from drill_twin.recording.extract import FloatArray, RawCollector, read_decoded, read_raw
from drill_twin.recording.reader import Source

Int64Array = NDArray[np.int64]
_MESSAGE_HEAD = 2 + 4 + 8 + 8          # channel id, sequence, log time, publish time


def _view(buf: NDArray[np.uint8], dtype: str) -> NDArray[Any]:
    """``buf`` as ``dtype`` values starting at every byte: ``view[q]`` is the one at byte q."""
    size = np.dtype(dtype).itemsize
    return np.ndarray(shape=(max(buf.size - size + 1, 0),), dtype=dtype, buffer=buf,
                      strides=(1,))


def _u64(buf: NDArray[np.uint8], at: Int64Array) -> NDArray[np.uint64]:
    return _view(buf, '<u8')[at]


def word_check(offset: int, ref: bytes) -> tuple[Int64Array, NDArray[np.uint64]]:
    """``(byte offsets, 8-byte words)`` covering ``ref`` at ``offset`` (ref >= 8 bytes), or
    ``(offsets, single bytes)`` for a shorter ``ref``: what :func:`rows_equal` compares."""
    if len(ref) < 8:
        return offset + np.arange(len(ref)), np.frombuffer(ref, np.uint8)
    steps = np.unique(np.r_[np.arange(0, len(ref) - 7, 8), len(ref) - 8])
    words = np.array([int.from_bytes(ref[k:k + 8], 'little') for k in steps], np.uint64)
    return offset + steps, words


def rows_equal(buf: NDArray[np.uint8], at: Int64Array,
               check: tuple[Int64Array, NDArray[Any]]) -> bool:
    """True if every message starting at ``at`` holds the :func:`word_check` bytes."""
    steps, want = check
    values = _view(buf, '<u8') if want.dtype == np.uint64 else buf
    return bool((values[at[:, None] + steps] == want).all())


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


def _decompress(fd: int, offset: int, length: int) -> Chunk:
    """Read the chunk record at ``offset`` (file descriptor ``fd``), inflate and index it."""
    raw = os.pread(fd, length, offset)
    if len(raw) < 9 + 32:
        raise ValueError('chunk record cut off')
    start, end, size, crc, n = struct.unpack_from('<QQQII', raw, 9)
    compression = raw[41:41 + n].decode('utf-8')
    (n_data,) = struct.unpack_from('<Q', raw, 41 + n)
    body = raw[49 + n:49 + n + n_data]
    if len(body) != n_data:
        raise ValueError('chunk data cut off')
    if compression == 'zstd':
        data = zstandard.decompress(body, size)
    elif compression == 'lz4':
        data = lz4.frame.decompress(body)
    else:
        data = body
    if crc and zlib.crc32(data) != crc:
        raise ValueError(f'chunk CRC mismatch at byte {offset}')
    return Chunk(data)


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


def iter_chunks(src: Source, plan: list[Any], threads: Optional[int] = None
                ) -> Iterator[tuple[Any, Chunk]]:
    """Yield ``(chunk index, Chunk)`` in plan order, inflated ahead in a thread pool.

    At most ``2 * threads`` chunks are in memory at once. RecordingError on damage.
    """
    threads = threads or min(4, os.cpu_count() or 1)
    fd = src.file.fileno()
    with ThreadPoolExecutor(max_workers=threads) as pool:
        pending: deque = deque()
        todo = iter(plan)
        for index in todo:
            pending.append((index, pool.submit(_decompress, fd, index.chunk_start_offset,
                                               index.chunk_length)))
            if len(pending) >= 2 * threads:
                break
        while pending:
            index, future = pending.popleft()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(_decompress, fd, nxt.chunk_start_offset,
                                                 nxt.chunk_length)))
            try:
                chunk = future.result()
            except Exception as exc:
                for _, f in pending:
                    f.cancel()
                raise RecordingError(
                    f'{src.path}: damaged data in an indexed recording ({type(exc).__name__}: '
                    f'{exc}); recover() copies out what is readable') from exc
            yield index, chunk


class ColumnCollector(RawCollector):
    """One topic's columns, sliced block by block out of decompressed chunks."""

    def __init__(self, topic: str, type_name: str, first: bytes) -> None:
        super().__init__(topic, type_name, first)
        self.blocks: list[tuple[Int64Array, Int64Array, dict[str, FloatArray]]] = []
        self.logs: list[Int64Array] = []       # non-empty once a message is taken
        if not self.ok:
            return
        lay = self.layout
        head = 8 if lay.stamped else 0
        base = lay.keep[-1][0] - head if len(lay.keep) > int(lay.stamped) else 0
        self.offsets = {c: (-1 if r < 0 else base + r) for c, r in self.columns.items()}
        self.checks = [word_check(base + r, ref) for r, ref in lay.counts]
        if lay.check[1] > lay.check[0]:
            self.checks.append(word_check(lay.check[0], lay.ref))

    def add_block(self, buf: NDArray[np.uint8], at: Int64Array, lengths: Int64Array,
                  logs: Int64Array) -> None:
        """Take the messages whose data start at ``at``; a layout change drops the topic."""
        if not self.ok or not at.size:
            return
        lay = self.layout
        same = bool(np.all(lengths == lay.length))
        if same and not all(rows_equal(buf, at, check) for check in self.checks):
            same = False
        if not same:
            self.ok = False               # layout changed: this topic goes through the decoder
            self.blocks, self.logs = [], []
            return
        if lay.stamped:
            stamps = join_ns_array(_view(buf, '<i4')[at + 4], _view(buf, '<u4')[at + 8])
        else:
            stamps = logs
        cols = {c: (np.full(at.size, np.nan) if off < 0 else
                    _view(buf, '<f8')[at + off])
                for c, off in self.offsets.items()}
        self.blocks.append((stamps, logs, cols))
        self.logs.append(logs)

    def finish(self) -> tuple[Int64Array, Int64Array, dict[str, FloatArray]]:
        """(stamps or log times, log times, columns) in log-time order, ns and SI."""
        stamps = np.concatenate([b[0] for b in self.blocks])
        logs = np.concatenate([b[1] for b in self.blocks])
        cols = {}
        for c in self.offsets:          # one column's blocks at a time beside the result
            cols[c] = np.concatenate([b[2].pop(c) for b in self.blocks])
        self.blocks, self.logs = [], [logs]
        if logs.size > 1 and np.any(np.diff(logs) < 0):   # the index reader's order
            order = np.argsort(logs, kind='stable')
            stamps, logs = stamps[order], logs[order]
            cols = {c: v[order] for c, v in cols.items()}
        return stamps, logs, cols

    def counts_ok(self) -> bool:
        """Sequence lengths are checked per block."""
        return True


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
    for done, (index, chunk) in enumerate(iter_chunks(src, plan), 1):
        if progress is not None:
            progress(done / len(plan))
        if not known[chunk.channel].all():
            raise RecordingError(f'{src.path}: damaged data in an indexed recording (a '
                                 'message of an unknown channel); recover() copies out what '
                                 'is readable')
        keep = np.ones(chunk.channel.size, dtype=bool)
        if start_ns is not None:
            keep &= chunk.log_time >= start_ns
        if end_ns is not None:
            keep &= chunk.log_time < end_ns
        order = np.argsort(chunk.channel, kind='stable')
        order = order[keep[order]]
        cids, first = np.unique(chunk.channel[order], return_index=True)
        for cid, sel in zip(cids.tolist(), np.split(order, first[1:])):
            if cid not in ids:
                continue
            at, lengths = chunk.data_start[sel], chunk.data_len[sel]
            channel = summ.channels[cid]
            col = collectors.get(channel.topic)
            if col is None:
                first = chunk.buf[at[0]:at[0] + lengths[0]].tobytes()
                col = collectors[channel.topic] = ColumnCollector(
                    channel.topic, summ.schemas[channel.schema_id].name, first)
            col.add_block(chunk.buf, at, lengths, chunk.log_time[sel])

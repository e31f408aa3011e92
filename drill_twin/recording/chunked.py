"""The MCAP writer's hot path: message records packed straight into the open chunk buffer.

:class:`ChunkedWriter` writes the same bytes as ``mcap.writer.Writer`` (profile, header,
schema and channel records inside the chunk that follows them, zstd/lz4 chunks each
followed by its message indexes, metadata records with their index, the summary with
statistics, chunk and metadata indexes and summary offsets, the footer); the test suite
checks the two byte for byte. What differs is the cost per message: ``mcap``'s writer
builds a ``Message`` dataclass, updates the statistics and writes six fields through a
``BytesIO`` per message (about 5 us); here a message is one ``struct.pack`` of its 31-byte
header appended with the payload to a ``bytearray``, and its message-index entry two
``array('Q')`` appends (log time, offset) that already are the index record's layout.
Chunk times, statistics and per-channel counts are taken from those arrays once per
chunk, vectorised. The record writes are whole: a chunk record is one ``write``, its
message indexes the next, so a failing stream (a full disk, see
:class:`drill_twin.recording.writer.McapRecorder`) keeps every complete chunk.
:class:`LibraryWriter` puts ``mcap.writer.Writer`` behind the same interface (the
recorder's ``mcap`` engine, the reference for tests and side-by-side benchmarks).
"""
from __future__ import annotations

from array import array
import struct
import sys
import zlib
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.writer import CompressionType, MCAP0_MAGIC, Writer
import numpy as np

#: one Message record's framing: opcode, record length, channel, sequence, log and
#: publish time (``format.MSG_OVERHEAD`` bytes), followed by the payload
MESSAGE_HEADER = struct.Struct('<BQHIQQ')
_MSG_BODY = MESSAGE_HEADER.size - 9          # record length = this + len(data)
_INDEX_HEADER = struct.Struct('<BQHI')       # opcode, length, channel, records length
_LITTLE = sys.byteorder == 'little'
_LIBRARY_COMPRESSION = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                        'none': CompressionType.NONE}


def _compressor(name: str):
    if name == 'zstd':
        import zstandard
        return 'zstd', zstandard.compress
    if name == 'lz4':
        import lz4.frame
        return 'lz4', lz4.frame.compress
    if name == 'none':
        return '', None
    raise ValueError(f'compression={name!r} is not one of zstd, lz4, none')


def _u64_bytes(values: array) -> bytes:
    if _LITTLE:
        return values.tobytes()
    swapped = array('Q', values)
    swapped.byteswap()
    return swapped.tobytes()


class ChunkedWriter:
    """Write an indexed, chunked MCAP file to ``stream`` (an object with ``write``/``tell``).

    Parameters
    ----------
    stream : file-like
        Written with whole records; ``tell()`` gives the file offset.
    compression : {'zstd', 'lz4', 'none'}
        Chunk compression (zstd at the zstandard default level, as ``mcap``'s writer).

    The caller decides when a chunk is closed (:meth:`flush_chunk`, e.g. on
    :attr:`buffered` bytes); :meth:`add_message` never writes to the stream.
    """

    def __init__(self, stream: Any, compression: str = 'zstd') -> None:
        self._stream = stream
        self._compression, self._compress = _compressor(compression)
        self._buf = bytearray()             # the open chunk's uncompressed records
        self._extra = 0                     # bytes of its schema and channel records
        self._index: dict[int, array] = {}  # channel -> [log, offset, log, offset...]
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}   # channel -> messages in flushed chunks
        self.message_count = 0              # messages in flushed chunks
        self.start_time = 0                 # log time range of the flushed messages
        self.end_time = 0
        self._builder = RecordBuilder()

    # -- records outside the hot path (mcap's own record classes) -------------------------
    def _emit(self) -> None:
        data = self._builder.end()
        if data:
            self._stream.write(data)

    def start(self, profile: str, library: str) -> None:
        """Write the magic and the header record."""
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._builder)
        self._emit()

    def _into_chunk(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._extra += builder.count
        self._buf += builder.end()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema (its record goes into the open chunk); return its id (1, 2...)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._into_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        """Add a channel (its record goes into the open chunk); return its id (1, 2...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata))
        self._channels[channel.id] = channel
        self._into_chunk(channel)
        return channel.id

    # -- the hot path --------------------------------------------------------------------
    def add_message(self, channel_id: int, data: Any, log_time: int, publish_time: int,
                    sequence: int) -> int:
        """Append one Message record to the open chunk; return its message records' size.

        The size (bytes of the chunk's Message records, schema and channel records not
        counted) is what a caller compares with its chunk size.

        Raises ``struct.error`` for a field out of its MCAP range (u16 channel, u32
        sequence, u64 times), TypeError for data without the buffer protocol; nothing is
        appended then.
        """
        buf = self._buf
        offset = len(buf)
        buf += MESSAGE_HEADER.pack(5, _MSG_BODY + len(data), channel_id, sequence,
                                   log_time, publish_time)
        try:
            buf += data
        except TypeError:
            del buf[offset:]
            raise
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = array('Q')
        index.append(log_time)
        index.append(offset)
        return len(buf) - self._extra

    @property
    def buffered(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return len(self._buf)

    # -- chunk close ---------------------------------------------------------------------
    def flush_chunk(self) -> None:
        """Compress the open chunk and write it, then its message indexes (no-op if empty).

        A stream error propagates with the writer's state unchanged, so nothing counts as
        written that is not.
        """
        if not self._index:
            return
        records = bytes(self._buf)
        firsts, lasts, counts = [], [], {}
        for channel_id, index in self._index.items():
            times = np.frombuffer(index, dtype=np.uint64)[0::2]
            firsts.append(int(times.min()))
            lasts.append(int(times.max()))
            counts[channel_id] = len(times)
        start, end = min(firsts), max(lasts)
        data = records if self._compress is None else self._compress(records)
        chunk = Chunk(compression=self._compression, data=data, message_start_time=start,
                      message_end_time=end, uncompressed_crc=zlib.crc32(records),
                      uncompressed_size=len(records))
        offset = self._stream.tell()
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_bytes = builder.end()
        index_offset = offset + len(chunk_bytes)
        parts, offsets, pos = [], {}, index_offset
        for channel_id, index in self._index.items():
            body = _u64_bytes(index)
            head = _INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 6 + len(body), channel_id,
                                      len(body))
            offsets[channel_id] = pos
            parts += (head, body)
            pos += len(head) + len(body)
        self._stream.write(chunk_bytes)
        self._stream.write(b''.join(parts))
        # both writes made it: account for the chunk
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=offset,
            chunk_length=len(chunk_bytes), message_index_offsets=offsets,
            message_index_length=pos - index_offset, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(records)))
        added = sum(counts.values())
        if self.message_count == 0:
            self.start_time, self.end_time = start, end
        else:
            self.start_time = min(self.start_time, start)
            self.end_time = max(self.end_time, end)
        self.message_count += added
        for channel_id, count in counts.items():
            self._counts[channel_id] = self._counts.get(channel_id, 0) + count
        self._buf = bytearray()
        self._extra = 0
        self._index = {}

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a Metadata record (outside chunks) and remember its index."""
        offset = self._stream.tell()
        Metadata(name=name, metadata=dict(data)).write(self._builder)
        length = self._builder.count
        self._emit()
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def channel_counts(self) -> dict[int, int]:
        """Messages per channel in the flushed chunks."""
        return dict(self._counts)

    def finish(self) -> None:
        """Flush the open chunk, then write DataEnd, the summary, the footer and the magic."""
        self.flush_chunk()
        DataEnd(0).write(self._builder)
        self._emit()
        summary_start = self._stream.tell()
        out = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Any) -> None:
            begin = out.count
            for record in records:
                record.write(out)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                         group_length=out.count - begin))

        statistics = Statistics(
            message_count=self.message_count, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes), message_start_time=self.start_time,
            message_end_time=self.end_time, channel_message_counts=dict(self._counts))
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, (statistics,))
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, ())
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + out.count
        for offset in offsets:
            offset.write(out)
        summary = out.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20,
                                     summary_start if summary else 0, offset_start), crc)
        self._stream.write(summary)
        Footer(summary_start=summary_start if summary else 0,
               summary_offset_start=offset_start, summary_crc=crc).write(self._builder)
        self._emit()
        self._stream.write(MCAP0_MAGIC)


class LibraryWriter:
    """``mcap.writer.Writer`` behind :class:`ChunkedWriter`'s interface (engine ``mcap``)."""

    def __init__(self, stream: Any, compression: str) -> None:
        # Size-based chunking is the caller's (every closed chunk is also flushed to the
        # OS): the Writer's own threshold is set out of reach.
        self._writer = Writer(stream, chunk_size=2 ** 62,
                              compression=_LIBRARY_COMPRESSION[compression])
        self._bytes = 0  # message record bytes in the open chunk
        self._pending: dict[int, list] = {}  # channel -> [count, first, last], open chunk
        self._counts: dict[int, int] = {}
        self.message_count = self.start_time = self.end_time = 0
        self.start = self._writer.start
        self.register_schema = self._writer.register_schema
        self.register_channel = self._writer.register_channel
        self.add_metadata = self._writer.add_metadata

    def add_message(self, channel_id: int, data: Any, log_time: int, publish_time: int,
                    sequence: int) -> int:
        MESSAGE_HEADER.pack(5, 0, channel_id, sequence, log_time, publish_time)  # ranges
        self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
        entry = self._pending.setdefault(channel_id, [0, log_time, log_time])
        entry[0] += 1
        entry[1], entry[2] = min(entry[1], log_time), max(entry[2], log_time)
        self._bytes += len(data) + MESSAGE_HEADER.size
        return self._bytes

    def flush_chunk(self) -> None:
        if not self._pending:  # mcap keeps schema/channel records for the next chunk
            return
        self._writer.flush()
        for channel_id, (count, first, last) in self._pending.items():
            self._counts[channel_id] = self._counts.get(channel_id, 0) + count
            if self.message_count == 0:
                self.start_time, self.end_time = first, last
            self.start_time, self.end_time = min(self.start_time, first), max(self.end_time,
                                                                             last)
            self.message_count += count
        self._pending, self._bytes = {}, 0

    def channel_counts(self) -> dict[int, int]:
        return dict(self._counts)

    def finish(self) -> None:
        self.flush_chunk()
        self._writer.finish()

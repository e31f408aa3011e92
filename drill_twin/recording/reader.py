"""Reading recordings: through mcap's index when the file is sound, else by a linear scan.

A file without a usable summary (killed, truncated, damaged footer or summary) is scanned
record by record up to its Data End record: damaged records are skipped and a
``RecordingWarning`` says what was read (mcap's ``StreamReader`` stops at the first one).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
import contextlib
import io
import os
import struct
import threading
from typing import Any, BinaryIO, Optional
import zlib

import numpy as np

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap_ros2.decoder import DecoderFactory
import yaml

from drill_twin.errors import RecordingError
from drill_twin.recording.format import FOOTER_LEN, MAGIC, PathLike, warn_partial


#: Sound summaries parsed lately, by the bytes they were parsed from (the summary section to
#: the end of the file) and the file size: a load opens a file three times (spans, data,
#: loss record) and mcap's Python parse of the summary is the costly part of an open. A
#: changed summary is another key; the entries are shared and must not be modified.
_SUMMARIES: dict[tuple[int, bytes], Any] = {}
_SUMMARIES_KEPT = 4
_SUMMARIES_LOCK = threading.Lock()


class Source:
    """An opened, profile-checked MCAP file and its summary (None if unfinished/damaged)."""

    def __init__(self, path: PathLike) -> None:
        self.path = os.fspath(path)
        try:
            self.file: BinaryIO = open(self.path, 'rb')
        except OSError as exc:
            raise RecordingError(
                f'cannot open recording {self.path!r}: {exc.strerror or exc}') from None
        #: why a finished file's summary is not used (None: sound, or no footer at all)
        self.damage: Optional[str] = None
        #: compression of each complete chunk record :func:`scan` passed ('none' if unset)
        self.chunks: list[str] = []
        self.schemas: dict[int, Schema] = {}     # (scan) id -> the schema or channel record
        self.channels: dict[int, Channel] = {}
        try:
            self.size = os.fstat(self.file.fileno()).st_size
            self._check_header()
            self.summary = self._read_summary()
        except BaseException:
            self.file.close()
            raise

    def _check_header(self) -> None:
        head = self.file.read(8 + 9)
        if len(head) < 8 or head[:8] != MAGIC:
            raise RecordingError(f'{self.path!r} is not an MCAP file (it does not start '
                                 'with the MCAP magic bytes)')
        if len(head) < 17 or head[8] != Opcode.HEADER:
            raise RecordingError(f'{self.path!r} is an MCAP file without a readable header '
                                 'record')
        (length,) = struct.unpack('<Q', head[9:17])
        if length > self.size - 17:
            raise RecordingError(f'{self.path!r} is an MCAP file cut off inside its header '
                                 f'record ({self.size} bytes; it was truncated)')
        body = self.file.read(length)
        try:
            stream = ReadDataStream(io.BytesIO(body))
            self.profile = stream.read_prefixed_string()
            self.library = stream.read_prefixed_string()
        except Exception:
            raise RecordingError(f'{self.path!r} is an MCAP file with a damaged header '
                                 'record')
        if self.profile != 'ros2':
            raise RecordingError(f'{self.path!r} is an MCAP file with profile '
                                 f"{self.profile!r}, not 'ros2'")
        self.data_start = 17 + length

    def _read_summary(self):
        """mcap's Summary if footer and summary are sound; else None (and a :attr:`damage`
        reason if the file has its closing magic)."""
        if self.size < self.data_start + FOOTER_LEN + 8:
            return None
        self.file.seek(self.size - FOOTER_LEN - 8)
        tail = self.file.read(FOOTER_LEN + 8)
        if tail[-8:] != MAGIC:
            return None
        end = self.size - FOOTER_LEN - 8
        if tail[:9] != struct.pack('<BQ', Opcode.FOOTER, 20):
            return self._damaged('its footer record is damaged')
        summary_start, _, summary_crc = struct.unpack('<QQI', tail[9:FOOTER_LEN])
        if summary_start == 0:
            return self._damaged('it has no summary section')
        if not self.data_start <= summary_start <= end:
            return self._damaged(f'its footer points at byte {summary_start}, outside the '
                                 'file')
        section = os.pread(self.file.fileno(), self.size - summary_start, summary_start)
        # CRC32 of the summary section and the footer up to the CRC
        if summary_crc and zlib.crc32(memoryview(section)[:-12]) != summary_crc:
            return self._damaged('its summary section fails its CRC')
        key = (self.size, section)            # all that get_summary() reads and parses
        with _SUMMARIES_LOCK:
            result = _SUMMARIES.get(key)
        if result is not None:
            return result
        try:
            self.file.seek(0)
            reader = SeekingReader(self.file, record_size_limit=self.size)
            result = reader.get_summary()
        except Exception as exc:
            return self._damaged(f'its summary section is unreadable ({type(exc).__name__})')
        if result is None or result.statistics is None:
            return self._damaged('its summary section has no statistics')
        for index in result.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length > summary_start:
                return self._damaged('its chunk index points past the data section')
        with _SUMMARIES_LOCK:
            _SUMMARIES[key] = result
            while len(_SUMMARIES) > _SUMMARIES_KEPT:
                del _SUMMARIES[next(iter(_SUMMARIES))]
        return result

    def _damaged(self, reason: str) -> None:
        self.damage = reason

    def close(self) -> None:
        self.file.close()


_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata}


def scan(src: Source) -> Iterator[Message]:
    """Yield Message records in file order, without an index (schemas and channels: ``src``).

    Stops at the footer or at the first record that runs past the end of the file; skips
    (with a warning) records that are framed correctly but fail to parse or fail their CRC.
    """
    f, size = src.file, src.size
    pos = src.data_start
    if src.damage:
        warn_partial(f'{src.path}: the recording is finished but {src.damage}; it is read '
                     'linearly, skipping damaged records (recover() rewrites the index)')
    f.seek(pos)
    while True:
        head = f.read(9)
        if len(head) < 9:
            warn_partial(f'{src.path}: the recording ends at byte {pos} without a summary '
                         'or footer (it was not finished: killed, crashed or truncated); the '
                         'messages up to there were read, use recover() to index them')
            return
        opcode, length = struct.unpack('<BQ', head)
        if length > size - pos - 9:
            warn_partial(f'{src.path}: the record at byte {pos} is cut off ({length} bytes '
                         f'announced, {size - pos - 9} left); the recording was truncated, the '
                         'messages before it were read, use recover() to index them')
            return
        body = f.read(length)
        start, pos = pos, pos + 9 + length
        if opcode == Opcode.CHUNK and length >= 32:  # times, size, crc, compression length
            (n,) = struct.unpack_from('<I', body, 28)
            if n <= length - 32:
                src.chunks.append(body[32:32 + n].decode('utf-8', 'replace') or 'none')
        if opcode in (Opcode.FOOTER, Opcode.DATA_END):  # the summary section is no data
            if src.summary is None and not src.damage:
                warn_partial(f'{src.path}: the summary section after byte {start} is cut off '
                             'or unreadable (the file was truncated); the data section was '
                             'read to its end, use recover() to index it')
            return
        try:
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.CHUNK:
                found = breakup_chunk(Chunk.read(stream), validate_crc=True)
            elif opcode == Opcode.MESSAGE:
                found = [Message.read(stream, length)]
            else:  # Metadata is checked, not used
                kind = _RECORDS.get(opcode)
                found = [kind.read(stream)] if kind else []
        except Exception as exc:
            warn_partial(f'{src.path}: skipped a damaged record (opcode {opcode}) at byte '
                         f'{start}: {type(exc).__name__}: {exc}')
            continue
        for record in found:
            if isinstance(record, Schema):
                src.schemas[record.id] = record
            elif isinstance(record, Channel):
                src.channels[record.id] = record
            elif isinstance(record, Message):
                yield record


def records(src: Source, topics: Optional[Iterable[str]], start_ns: Optional[int],
            end_ns: Optional[int], linear: bool = False) -> Iterator[tuple]:
    """Yield (schema, channel, message) with ``start_ns <= log_time < end_ns``.

    Through the index (log-time order) when the file has one and ``linear`` is False,
    otherwise by a linear scan in file order that skips damaged records.
    """
    wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    if src.summary is not None and not linear:
        src.file.seek(0)
        reader = SeekingReader(src.file, validate_crcs=True, record_size_limit=src.size)
        try:
            yield from reader.iter_messages(wanted, log_time_order=True, starting_at=start_ns,
                                            ending_before=end_ns)
        except Exception as exc:
            raise RecordingError(
                f'{src.path}: damaged data in an indexed recording ({type(exc).__name__}: '
                f'{exc}); recover() copies out what is readable') from exc
        return
    orphans: set[int] = set()
    for record in scan(src):
        channel = src.channels.get(record.channel_id)
        if channel is None:
            if record.channel_id not in orphans:
                orphans.add(record.channel_id)
                warn_partial(f'{src.path}: messages of channel {record.channel_id} skipped '
                             '(its channel record was lost)')
            continue
        if ((wanted is None or channel.topic in wanted)
                and (start_ns is None or record.log_time >= start_ns)
                and (end_ns is None or record.log_time < end_ns)):
            yield src.schemas.get(channel.schema_id), channel, record


def iter_messages(path: PathLike, topics: Optional[Iterable[str]] = None,
                  start_ns: Optional[int] = None,
                  end_ns: Optional[int] = None) -> Iterator[tuple[str, str, int, int, Any]]:
    """Yield ``(topic, type_name, log_time_ns, publish_time_ns, msg)`` from a recording.

    Indexed files are read in log-time order, unfinished or damaged ones linearly in file
    order (with a :class:`RecordingWarning`), yielding every message still readable.
    ``msg`` is decoded with ``mcap_ros2`` (objects with the message fields as attributes).

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` file.
    topics : iterable of str, optional
        Only these topics.
    start_ns, end_ns : int, optional
        Only messages with ``start_ns <= log_time < end_ns``, in ns.

    Raises
    ------
    RecordingError
        Not an MCAP file, profile other than ``ros2``, unreadable file, or damage inside
        an indexed file.
    """
    src = Source(path)
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    try:
        for schema, channel, message in records(src, topics, start_ns, end_ns):
            decoder = decoders.get(channel.id)
            if decoder is None:
                said = io.StringIO()  # the vendored rosidl parser prints its complaints
                try:
                    with contextlib.redirect_stderr(said):
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                except Exception as exc:
                    detail = ' '.join(said.getvalue().split())[:200]
                    raise RecordingError(
                        f'{src.path}: cannot parse the schema of {channel.topic!r}: '
                        f'{type(exc).__name__}: {exc}' + (f' ({detail})' if detail else '')
                    ) from exc
                if decoder is None:
                    warn_partial(f'{src.path}: topic {channel.topic!r} is skipped: it is not CDR '
                                 'with a ros2msg schema')
                    decoder = False
                decoders[channel.id] = decoder
            if decoder is False:
                continue
            try:
                msg = decoder(message.data)
            except Exception as exc:
                raise RecordingError(
                    f'{src.path}: cannot decode a {schema.name} message on {channel.topic!r} '
                    f'at log time {message.log_time} ns: {type(exc).__name__}: {exc}') from exc
            yield channel.topic, schema.name, message.log_time, message.publish_time, msg
    finally:
        src.close()


def resolve_recording(path: PathLike) -> list[str]:
    """The MCAP files of a recording: a bare ``.mcap``, or a rosbag2 bag directory.

    For a directory, the files listed in its ``metadata.yaml``
    (``rosbag2_bagfile_information.relative_file_paths``) in order, or else every
    ``*.mcap`` in it, sorted.
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        return [path]
    meta = os.path.join(path, 'metadata.yaml')
    files: list[str] = []
    if os.path.exists(meta):
        try:
            with open(meta, encoding='utf-8') as f:
                tree = yaml.safe_load(f)
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            detail = ' '.join(str(exc).split())  # YAML errors span lines
            raise RecordingError(f'{meta}: unreadable bag metadata ({detail})') from None
        info = (tree or {}).get('rosbag2_bagfile_information', {}) \
            if isinstance(tree, dict) or tree is None else None
        if not isinstance(info, dict):
            raise RecordingError(f'{meta}: not rosbag2 bag metadata (no '
                                 'rosbag2_bagfile_information mapping)')
        if info.get('storage_identifier', 'mcap') != 'mcap':
            raise RecordingError(f'{path}: bag storage {info.get("storage_identifier")!r} '
                                 "is not supported (only 'mcap')")
        listed = info.get('relative_file_paths') or []
        if not isinstance(listed, list) or not all(isinstance(p, str) for p in listed):
            raise RecordingError(f'{meta}: relative_file_paths must be a list of file names, '
                                 f'got {listed!r:.100}')
        files = [os.path.join(path, p) for p in listed]
    if not files:
        files = sorted(os.path.join(path, p) for p in os.listdir(path) if p.endswith('.mcap'))
    if not files:
        raise RecordingError(f'{path}: a directory without .mcap files or metadata.yaml')
    return files


def channel_spans(src: Source) -> Optional[dict[int, tuple[int, int, int]]]:
    """``{channel id: (count, first, last log time in ns)}`` from an indexed file's message
    indexes, read as arrays; None if there is no summary or a message index is missing or
    does not parse (:func:`~drill_twin.recording.summary.summary` then says why)."""
    if src.summary is None or not all(i.message_index_offsets
                                      for i in src.summary.chunk_indexes):
        return None
    found: dict[int, list] = {}
    for index in src.summary.chunk_indexes:
        start = index.chunk_start_offset + index.chunk_length
        block = os.pread(src.file.fileno(), index.message_index_length, start)
        for channel_id, offset in index.message_index_offsets.items():
            at = offset - start
            head = block[at:at + 15] if at >= 0 else b''
            if len(head) < 15 or head[0] != Opcode.MESSAGE_INDEX:
                return None
            length, cid, n = struct.unpack_from('<QHI', head, 1)
            if cid != channel_id or n % 16 or length != 6 + n or at + 15 + n > len(block):
                return None
            if n:
                times = np.frombuffer(block, dtype='<u8', count=n // 8, offset=at + 15)[::2]
                entry = found.setdefault(channel_id, [0, [], []])
                entry[0] += times.size
                entry[1].append(int(times.min()))
                entry[2].append(int(times.max()))
    return {c: (n, min(lo), max(hi)) for c, (n, lo, hi) in found.items()}


def iter_raw(path: PathLike, topics: Optional[Iterable[str]] = None,
             start_ns: Optional[int] = None, end_ns: Optional[int] = None
             ) -> Iterator[tuple[str, str, int, int, bytes, Mapping[str, str]]]:
    """Yield ``(topic, type_name, log_time_ns, publish_time_ns, cdr_bytes, channel_metadata)``.

    Like :func:`iter_messages` (same order, filters and damage handling) but without
    decoding: what a replay republishes as it was recorded. ``path`` may also be a rosbag2
    bag directory (its files are read one after the other).
    """
    for file in resolve_recording(path):
        src = Source(file)
        try:
            for schema, channel, message in records(src, topics, start_ns, end_ns):
                if channel.message_encoding != 'cdr' or schema is None:
                    continue
                yield (channel.topic, schema.name, message.log_time, message.publish_time,
                       bytes(message.data), channel.metadata)
        finally:
            src.close()

"""What a recording holds, without decoding it: topics, counts, times, rates, chunks."""
from __future__ import annotations

import json
import struct
from typing import Optional

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Metadata, Schema
import numpy as np

from drill_twin.errors import RecordingError
from drill_twin.recording.format import PathLike
from drill_twin.recording.reader import resolve_recording, scan, Source
from drill_twin.recording.writer import LOSS_METADATA


def _rate(count: int, first: Optional[int], last: Optional[int]) -> Optional[float]:
    if count < 2 or first is None or last is None or last <= first:
        return None
    return (count - 1) / ((last - first) * 1e-9)


def _count(stats: dict[int, list], channel_id: int, times, count: Optional[int] = None
           ) -> None:
    """Add log times (or ``count`` messages between the two ``times``) to a channel's
    [count, first, last]."""
    entry = stats.setdefault(channel_id, [0, None, None])
    entry[0] += len(times) if count is None else count
    if len(times):
        lo, hi = min(times), max(times)
        entry[1] = lo if entry[1] is None else min(entry[1], lo)
        entry[2] = hi if entry[2] is None else max(entry[2], hi)


_INDEX_HEAD = struct.Struct('<BQHI')  # opcode, record length, channel id, records length


def _chunk_times(file, index: ChunkIndex, stats: dict[int, list]) -> None:
    """Count one chunk's messages per channel from its message indexes, read in one go.

    The (log time, offset) pairs are viewed as a numpy array: no Python step per message.
    Raises ValueError when an index record is not where and what the chunk index says.
    """
    if not index.message_index_offsets:
        return
    start = min(index.message_index_offsets.values())
    end = max(index.message_index_offsets.values()) + _INDEX_HEAD.size
    file.seek(start)
    block = file.read(max(end, index.chunk_start_offset + index.chunk_length
                          + index.message_index_length) - start)
    for channel_id, offset in index.message_index_offsets.items():
        data, pos = block, offset - start
        if pos + _INDEX_HEAD.size > len(data):   # not in the block (another layout)
            file.seek(offset)
            data, pos = file.read(_INDEX_HEAD.size), 0
        if len(data) < _INDEX_HEAD.size:
            raise ValueError(f'message index of channel {channel_id} at byte {offset} is '
                             'outside the file')
        opcode, length, channel, size = _INDEX_HEAD.unpack_from(data, pos)
        if (opcode != Opcode.MESSAGE_INDEX or channel != channel_id or size % 16
                or length != 6 + size):
            raise ValueError(f'no message index of channel {channel_id} at byte {offset}')
        if pos + _INDEX_HEAD.size + size > len(data):
            file.seek(offset + _INDEX_HEAD.size)
            data, pos = file.read(size), -_INDEX_HEAD.size
            if len(data) < size:
                raise ValueError(f'message index of channel {channel_id} at byte {offset} '
                                 'is cut off')
        times = np.frombuffer(data, '<u8', size // 8, pos + _INDEX_HEAD.size)[0::2]
        if len(times):
            _count(stats, channel_id, (int(times.min()), int(times.max())), len(times))


def _loss(src: Source) -> Optional[dict]:
    """The last ``drill_twin.loss`` metadata record (indexed files), per topic, or None."""
    if src.summary is None:
        return None
    found = [i for i in src.summary.metadata_indexes if i.name == LOSS_METADATA]
    if not found:
        return None
    src.file.seek(found[-1].offset + 9)
    record = Metadata.read(ReadDataStream(src.file))
    try:
        return {topic: json.loads(text) for topic, text in record.metadata.items()}
    except ValueError as exc:
        raise RecordingError(f'{src.path}: damaged {LOSS_METADATA} metadata record '
                             f'({exc})') from None


def recorded_loss(path: PathLike) -> Optional[dict]:
    """Per-topic ``received``/``lost`` counts of a recording (file or bag directory), or None.

    Summed over the files of a bag; None if no file has a loss record (or it is unreadable).
    """
    total: dict = {}
    found = False
    try:
        for file in resolve_recording(path):
            src = Source(file)
            try:
                loss = _loss(src)
            finally:
                src.close()
            for topic, entry in (loss or {}).items():
                found = True
                out = total.setdefault(topic, {'received': 0, 'lost': 0})
                out['received'] += entry.get('received', 0)
                out['lost'] += entry.get('lost', 0)
    except (RecordingError, OSError, ValueError):
        return None
    return total if found else None


def summary(path: PathLike) -> dict:
    """Describe a recording without decoding its messages.

    Returns
    -------
    dict
        ``path``, ``profile``, ``library``, ``indexed`` (False for unfinished/damaged files,
        which are scanned with a :class:`~drill_twin.recording.format.RecordingWarning`),
        ``message_count``, ``start_ns``, ``end_ns``, ``duration_ns``, ``duration_s``,
        ``chunk_count``, ``compression`` (chunk compressions used) and ``topics``: per
        topic ``type``, ``count``, ``start_ns``, ``end_ns``, ``rate_hz`` (mean rate,
        (n - 1) / span, in Hz; None below two messages) and ``offered_qos_profiles`` (YAML);
        ``loss``: the recorder's per-topic ``received``/``lost``/``publishers`` (None when
        the file has no loss record: another writer, or not finished).
    """
    src = Source(path)
    try:
        stats: dict[int, list] = {}  # channel id -> [count, first, last]
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        compression: set[str] = set()
        chunk_count = 0
        if src.summary is not None:
            channels, schemas = dict(src.summary.channels), dict(src.summary.schemas)
            chunk_count = len(src.summary.chunk_indexes)
            try:
                for index in src.summary.chunk_indexes:
                    compression.add(index.compression or 'none')
                    _chunk_times(src.file, index, stats)
            except Exception as exc:
                raise RecordingError(f'{src.path}: damaged message index ({exc}); recover() '
                                     'rewrites the file') from exc
            for channel_id, count in src.summary.statistics.channel_message_counts.items():
                stats.setdefault(channel_id, [count, None, None])[0] = count
        else:
            for record in scan(src):
                if record.channel_id in src.channels:
                    _count(stats, record.channel_id, (record.log_time,))
            channels, schemas = src.channels, src.schemas
            chunk_count, compression = len(src.chunks), set(src.chunks)
        topics = {}
        for channel_id, channel in channels.items():
            count, first, last = stats.get(channel_id, [0, None, None])
            schema = schemas.get(channel.schema_id)
            topics[channel.topic] = {
                'type': schema.name if schema else '', 'count': count,
                'start_ns': first, 'end_ns': last, 'rate_hz': _rate(count, first, last),
                'offered_qos_profiles': channel.metadata.get('offered_qos_profiles', '')}
        firsts = [v['start_ns'] for v in topics.values() if v['start_ns'] is not None]
        lasts = [v['end_ns'] for v in topics.values() if v['end_ns'] is not None]
        start = min(firsts) if firsts else None
        end = max(lasts) if lasts else None
        if src.summary is not None and src.summary.statistics.message_count:
            start = src.summary.statistics.message_start_time
            end = src.summary.statistics.message_end_time
        duration = end - start if start is not None else 0
        return {'path': src.path, 'profile': src.profile, 'library': src.library,
                'indexed': src.summary is not None,
                'message_count': sum(v['count'] for v in topics.values()),
                'start_ns': start, 'end_ns': end, 'duration_ns': duration,
                'duration_s': duration * 1e-9, 'chunk_count': chunk_count,
                'compression': sorted(compression), 'topics': topics,
                'loss': _loss(src)}
    finally:
        src.close()

"""Recovery: copy what is readable of an unfinished or damaged recording to a sound file."""
from __future__ import annotations

import os

from drill_twin.errors import RecordingError
from drill_twin.recording.format import PathLike
from drill_twin.recording.reader import records, Source
from drill_twin.recording.writer import McapRecorder


def recover(path_in: PathLike, path_out: PathLike, *, overwrite: bool = False,
            compression: str = 'zstd') -> int:
    """Copy every readable message of a (damaged or unfinished) recording to a new file.

    The copy is a finished, indexed recording with the same topics, schemas, offered QoS,
    times, sequence numbers and payload bytes. Returns the number of messages copied.

    Raises
    ------
    RecordingError
        ``path_in`` is not a ros2 MCAP file, ``path_out`` is ``path_in`` or exists (and
        ``overwrite`` is False).
    """
    if os.path.abspath(os.fspath(path_in)) == os.path.abspath(os.fspath(path_out)):
        raise RecordingError(
            f'recover() cannot write {os.fspath(path_out)!r} over its own input')
    src = Source(path_in)
    copied = 0
    try:
        with McapRecorder(path_out, overwrite=overwrite, compression=compression,
                          flush_interval_s=None) as out:
            for schema, channel, message in records(src, None, None, None, linear=True):
                if schema is None:
                    continue
                out.add_channel(channel.topic, schema.name,
                                channel.metadata.get('offered_qos_profiles', ''),
                                definition=schema.data.decode('utf-8'),
                                type_hash=channel.metadata.get('topic_type_hash', ''))
                out.write_raw(channel.topic, message.data, message.log_time,
                              message.publish_time, message.sequence)
                copied += 1
    finally:
        src.close()
    return copied

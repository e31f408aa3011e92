"""ROS 2 MCAP recordings: crash-tolerant writer, tolerant reader, summary and recovery.

Files follow what rosbag2 (Jazzy, ``rosbag2_storage_mcap``) writes, so ``ros2 bag``,
Foxglove, PlotJuggler, rosbags and ``mcap_ros2`` open them (DESIGN.md section 4):

- header profile ``ros2``; schemas ``ros2msg`` with the complete dependency text
  (:func:`drill_twin.contract.msgdefs.schema_text`); channels ``cdr`` with metadata
  ``offered_qos_profiles`` (YAML, see :func:`qos_profile_yaml`) and ``topic_type_hash``;
- chunked and compressed (zstd by default), with message indexes, chunk indexes,
  statistics and summary offsets written by :meth:`McapRecorder.finish`;
- a ``rosbag2`` metadata record with key ``serialized_metadata`` (bag metadata version 9,
  the version whose QoS policies are strings). rosbag2 parses ``offered_qos_profiles`` with
  the version it finds there and assumes version 8 (integer policies) when the record is
  missing, so one is written when the file is opened (it survives a crash) and a complete
  one when it is finished.

Crash safety: the open chunk is closed and handed to the OS (``flush``, no ``fsync``) once it
is ``flush_interval_s`` of wall time old (checked on every write) or ``chunk_size`` bytes
large, so a SIGKILL loses at most the last ``flush_interval_s`` of data. Such a file has no
summary; :func:`iter_messages` and :func:`summary` read it linearly with a
:class:`RecordingWarning`, and :func:`recover` rewrites it as an indexed file. So is a
finished file whose footer or summary is damaged (the footer's summary CRC is checked), and
the linear scan stops at the Data End record: the summary section is never taken for data.

All times are integer nanoseconds (``log_time`` = receive time, ``publish_time`` = send time).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
import contextlib
import io
import operator
import os
import struct
import threading
import time
from typing import Any, BinaryIO, NoReturn, Optional, Union
import warnings
import zlib

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, LIBRARY_IDENTIFIER, Writer
import mcap_ros2
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
import yaml

from drill_twin.contract import msgdefs
from drill_twin.errors import RecordingError

__all__ = ['McapRecorder', 'RecordingWarning', 'header_stamp_ns', 'iter_messages', 'iter_raw',
           'ns_to_stamp', 'qos_profile_yaml', 'recover', 'resolve_recording', 'stamp_to_ns',
           'summary']

PathLike = Union[str, 'os.PathLike[str]']
MAGIC = b'\x89MCAP0\r\n'
_FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, crc
_MSG_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # message record framing, bytes
_COMPRESSION = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}
#: rmw's RMW_DURATION_INFINITE {sec, nsec}, as DDS reports unset deadline/lifespan/lease.
_INFINITE = (9223372036, 854775807)
_QOS_CHOICES = {
    'history': ('keep_last', 'keep_all', 'system_default', 'unknown'),
    'reliability': ('reliable', 'best_effort', 'system_default', 'unknown'),
    'durability': ('volatile', 'transient_local', 'system_default', 'unknown'),
}
ROSBAG2_METADATA_VERSION = 9
_U64, _U32 = 2 ** 64, 2 ** 32


class RecordingWarning(UserWarning):
    """A recording was read only in part: unfinished (no summary), truncated or damaged."""


def _fail(message: str) -> NoReturn:
    raise RecordingError(message)


def ns_to_stamp(t_ns: int) -> dict:
    """Convert integer nanoseconds to a ``builtin_interfaces/Time`` dict (floor division)."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return {'sec': sec, 'nanosec': nanosec}


def stamp_to_ns(stamp: Any) -> int:
    """Convert a ``builtin_interfaces/Time`` (dict or object with sec/nanosec) to ns."""
    if isinstance(stamp, Mapping):
        return int(stamp['sec']) * 1_000_000_000 + int(stamp['nanosec'])
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _qos_dict(reliability: str, durability: str, history: str, depth: int) -> dict:
    for key, value in (('reliability', reliability), ('durability', durability),
                       ('history', history)):
        if value not in _QOS_CHOICES[key]:
            _fail(f'QoS {key}={value!r} is not one of {_QOS_CHOICES[key]}')
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        _fail(f'QoS depth={depth!r} must be an integer >= 0')
    infinite = {'sec': _INFINITE[0], 'nsec': _INFINITE[1]}
    # Key order of rosbag2_storage's YAML::convert<Rosbag2QoS>::encode.
    return {'history': history, 'depth': depth, 'reliability': reliability,
            'durability': durability, 'deadline': dict(infinite), 'lifespan': dict(infinite),
            'liveliness': 'automatic', 'liveliness_lease_duration': dict(infinite),
            'avoid_ros_namespace_conventions': False}


def _dump_qos(profiles: list) -> str:
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).rstrip('\n')


def qos_profile_yaml(reliability: str = 'reliable', durability: str = 'volatile',
                     history: str = 'keep_last', depth: int = 10) -> str:
    """Return one offered QoS profile as the YAML string rosbag2 Jazzy stores per channel.

    The format is a YAML sequence of profiles with policies as lower-case strings (bag
    metadata version 9) and unset durations as ``RMW_DURATION_INFINITE``, e.g.::

        - history: keep_last
          depth: 10
          reliability: best_effort
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          ...

    Parameters
    ----------
    reliability : {'reliable', 'best_effort', 'system_default', 'unknown'}
    durability : {'volatile', 'transient_local', 'system_default', 'unknown'}
    history : {'keep_last', 'keep_all', 'system_default', 'unknown'}
    depth : int
        History depth, in messages.
    """
    return _dump_qos([_qos_dict(reliability, durability, history, depth)])


def _qos_text(qos: Any) -> str:
    """Normalise ``add_channel``'s ``qos`` argument to the YAML string stored in the file."""
    if qos is None:
        return qos_profile_yaml()
    if isinstance(qos, str):
        try:
            parsed = yaml.safe_load(qos) if qos.strip() else []
        except yaml.YAMLError as exc:
            raise RecordingError(f'offered_qos_profiles is not valid YAML: {exc}') from None
        if not isinstance(parsed, list):
            _fail(f'offered_qos_profiles must be a YAML sequence of profiles, got {qos!r}')
        return qos
    if isinstance(qos, Mapping):
        qos = [qos]
    return _dump_qos([_qos_dict(**{'reliability': 'reliable', 'durability': 'volatile',
                                   'history': 'keep_last', 'depth': 10, **dict(p)})
                      for p in qos])


def _int_arg(name: str, value: Any, limit: int, unit: str = ' ns') -> int:
    """Check an integer argument in [0, limit); the slow path of McapRecorder._add."""
    try:
        value = operator.index(value)
    except TypeError:
        raise RecordingError(f'{name} must be an integer{unit}, got {value!r}') from None
    if not 0 <= value < limit:
        _fail(f'{name}={value} is outside the MCAP range 0 <= {name} < {limit}')
    return value


def _plain(value: Any) -> Any:
    """Recursively turn numpy arrays/scalars and tuples into what the CDR encoder takes."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, 'tolist') and not isinstance(value, (bytes, bytearray)):
        return value.tolist()  # numpy array or scalar
    return value


def _check_fields(msg: Any, type_name: str, where: str) -> None:
    """Reject dict keys that are not fields (the encoder would silently drop them)."""
    if not isinstance(msg, Mapping):
        return
    fields = {f.name: f for f in msgdefs.message_fields(type_name)}
    for key, value in msg.items():
        field = fields.get(key)
        if field is None:
            _fail(f'{where}: {type_name} has no field {key!r}; its fields are '
                  f'{", ".join(fields)}')
        if field.is_primitive or value is None:
            continue
        if field.is_array:
            for i, item in enumerate(value):
                _check_fields(item, field.type, f'{where}.{key}[{i}]')
        else:
            _check_fields(value, field.type, f'{where}.{key}')


class _Topic:
    __slots__ = ('channel_id', 'type_name', 'encoder', 'count', 'qos', 'type_hash',
                 'checked_keys')

    def __init__(self, channel_id: int, type_name: str, qos: str, type_hash: str) -> None:
        self.channel_id = channel_id
        self.type_name = type_name
        self.encoder = None
        self.count = 0
        self.qos = qos
        self.type_hash = type_hash
        self.checked_keys = None


class McapRecorder:
    """Write a ROS 2 MCAP recording (context manager; :meth:`finish` is idempotent).

    Parameters
    ----------
    path : str or os.PathLike
        Output file (conventionally ``*.mcap``).
    overwrite : bool
        Replace an existing file. Without it an existing file raises RecordingError.
    compression : {'zstd', 'lz4', 'none'}
        Chunk compression.
    chunk_size : int
        Uncompressed chunk size at which a chunk is closed, in bytes.
    flush_interval_s : float or None
        Close the open chunk and flush it to the OS once it is this old, in s of wall time
        (checked on every write); None flushes only on size, :meth:`flush` and
        :meth:`finish`. Bounds what a crash can lose.
    ros_distro : str
        Written to the ``rosbag2`` metadata record.
    clock : callable
        Monotonic wall clock in s used for ``flush_interval_s`` (for tests).

    Raises
    ------
    RecordingError
        The file exists (and ``overwrite`` is False) or cannot be created.
    """

    def __init__(self, path: PathLike, *, overwrite: bool = False, compression: str = 'zstd',
                 chunk_size: int = 1024 * 1024, flush_interval_s: Optional[float] = 1.0,
                 ros_distro: str = 'jazzy', clock=time.monotonic) -> None:
        if compression not in _COMPRESSION:
            _fail(f'compression={compression!r} is not one of {tuple(_COMPRESSION)}')
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            _fail(f'chunk_size={chunk_size!r} must be a positive number of bytes')
        if flush_interval_s is not None and not flush_interval_s > 0:
            _fail(f'flush_interval_s={flush_interval_s!r} must be > 0 s or None')
        self.path = os.fspath(path)
        try:
            self._stream = open(self.path, 'wb' if overwrite else 'xb')
        except FileExistsError:
            raise RecordingError(
                f'refusing to overwrite existing recording {self.path!r} '
                '(pass overwrite=True to replace it)') from None
        except OSError as exc:
            raise RecordingError(
                f'cannot create recording {self.path!r}: {exc.strerror or exc}') from None
        self._compression = compression
        self._chunk_size = chunk_size
        self._flush_interval = flush_interval_s
        self._clock = clock
        self._ros_distro = ros_distro
        self._lock = threading.Lock()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_t0: Optional[float] = None
        self._start_ns: Optional[int] = None
        self._end_ns = 0
        self._finished = False
        # Size-based chunking is done here (so every closed chunk is also flushed to the OS);
        # the Writer's own threshold is set out of reach.
        self._writer = Writer(self._stream, chunk_size=2 ** 62,
                              compression=_COMPRESSION[compression])
        self._writer.start(profile='ros2', library=f'drill_twin; {LIBRARY_IDENTIFIER} '
                           f'mcap-ros2-support/{mcap_ros2.__version__}')
        self._write_bag_metadata()
        self._stream.flush()

    # -- context manager ---------------------------------------------------------------
    def __enter__(self) -> 'McapRecorder':
        """Return self."""
        return self

    def __exit__(self, *exc_info: Any) -> None:
        """Finish the file, also when leaving on an exception."""
        self.finish()

    # -- channels ----------------------------------------------------------------------
    def add_channel(self, topic: str, type_name: str, qos: Any = None, *,
                    definition: Optional[str] = None, type_hash: Optional[str] = None) -> int:
        """Register ``topic`` (idempotent) and return its MCAP channel id.

        Parameters
        ----------
        topic : str
            Topic name, e.g. ``'/rig/accel'``.
        type_name : str
            ``pkg/msg/Type``; must be embedded (:func:`msgdefs.type_names`) unless
            ``definition`` is given.
        qos : None, str, mapping or list of mappings
            Offered QoS: None for rclpy's default publisher profile (reliable, volatile,
            keep_last 10); a ready YAML string (stored verbatim); or keyword dict(s) for
            :func:`qos_profile_yaml`.
        definition : str, optional
            Complete ``ros2msg`` text for a type that is not embedded.
        type_hash : str, optional
            RIHS01 hash for ``topic_type_hash`` (looked up for embedded types).
        """
        with self._lock:
            self._check_open()
            if definition is None:
                type_name = msgdefs.normalize_type_name(type_name)
            known = self._topics.get(topic)
            if known is not None:
                if known.type_name != type_name:
                    _fail(f'topic {topic!r} is already recorded as {known.type_name}, '
                          f'not {type_name}')
                return known.channel_id
            qos_text = _qos_text(qos)
            if type_hash is None:
                type_hash = msgdefs.type_hash(type_name) if definition is None else ''
            schema_id = self._schemas.get(type_name)
            if schema_id is None:
                text = msgdefs.schema_text(type_name) if definition is None else definition
                schema_id = self._writer.register_schema(type_name, 'ros2msg', text.encode())
                self._schemas[type_name] = schema_id
            channel_id = self._writer.register_channel(
                topic, 'cdr', schema_id,
                {'offered_qos_profiles': qos_text, 'topic_type_hash': type_hash})
            self._topics[topic] = _Topic(channel_id, type_name, qos_text, type_hash)
            return channel_id

    # -- writing -----------------------------------------------------------------------
    def write_raw(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int,
                  sequence: int = 0) -> None:
        """Write one pre-serialised CDR message (bytes as received from rmw).

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_channel`.
        data : bytes
            CDR payload including the 4-byte encapsulation header.
        log_time_ns, publish_time_ns : int
            Receive and publish times, in ns.
        sequence : int
            Publisher sequence number, 0 if unknown.
        """
        if not isinstance(data, (bytes, bytearray, memoryview)):
            _fail(f'write_raw() takes serialised CDR bytes, got {type(data).__name__}; '
                  'use write() for message objects')
        with self._lock:
            entry = self._entry(topic)
            self._add(entry, data, log_time_ns, publish_time_ns, sequence)

    def write(self, topic: str, msg: Any, log_time_ns: int,
              publish_time_ns: Optional[int] = None, sequence: int = 0) -> None:
        """CDR-encode ``msg`` (nested dicts or objects with the fields as attributes).

        Missing fields take their defaults; numpy arrays are accepted; an unknown dict key
        raises RecordingError (checked on the first message of a topic and whenever the
        top-level keys change). ``publish_time_ns`` defaults to ``log_time_ns``.
        """
        with self._lock:
            entry = self._entry(topic)
            if isinstance(msg, Mapping) and msg.keys() != entry.checked_keys:
                _check_fields(msg, entry.type_name, topic)
                entry.checked_keys = frozenset(msg)
            if entry.encoder is None:
                schema = msgdefs.schema_text(entry.type_name)
                entry.encoder = serialize_dynamic(entry.type_name, schema)[entry.type_name]
            try:
                data = entry.encoder(msg)
            except Exception:  # numpy arrays, tuples...: normalise once and retry
                try:
                    data = entry.encoder(_plain(msg))
                except Exception as exc:
                    raise RecordingError(
                        f'cannot CDR-encode a message for {topic!r} ({entry.type_name}): '
                        f'{type(exc).__name__}: {exc}') from exc
            self._add(entry, data, log_time_ns,
                      log_time_ns if publish_time_ns is None else publish_time_ns, sequence)

    def _entry(self, topic: str) -> _Topic:
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            _fail(f'topic {topic!r} has no channel; call add_channel(topic, type_name) first')
        return entry

    def _add(self, entry: _Topic, data: bytes, log_time_ns: int, publish_time_ns: int,
             sequence: int) -> None:
        if not (type(log_time_ns) is int and 0 <= log_time_ns < _U64):
            log_time_ns = _int_arg('log_time_ns', log_time_ns, _U64)
        if not (type(publish_time_ns) is int and 0 <= publish_time_ns < _U64):
            publish_time_ns = _int_arg('publish_time_ns', publish_time_ns, _U64)
        if not (type(sequence) is int and 0 <= sequence < _U32):
            sequence = _int_arg('sequence', sequence, _U32, '')
        self._writer.add_message(entry.channel_id, log_time_ns, data, publish_time_ns,
                                 sequence)
        entry.count += 1
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        self._end_ns = max(self._end_ns, log_time_ns)
        self._chunk_bytes += len(data) + _MSG_OVERHEAD
        if self._chunk_bytes >= self._chunk_size:
            self._flush_chunk()
        elif self._flush_interval is not None:
            now = self._clock()
            if self._chunk_t0 is None:
                self._chunk_t0 = now
            elif now - self._chunk_t0 >= self._flush_interval:
                self._flush_chunk()

    def _flush_chunk(self) -> None:
        self._writer.flush()  # closes the chunk, writes its index, flushes the stream
        self._chunk_bytes = 0
        self._chunk_t0 = None

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS (no fsync)."""
        with self._lock:
            self._check_open()
            self._flush_chunk()

    def _check_open(self) -> None:
        if self._finished:
            _fail(f'recording {self.path!r} is already finished')

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {topic: entry.count for topic, entry in self._topics.items()}

    @property
    def finished(self) -> bool:
        """True once :meth:`finish` has run."""
        return self._finished

    # -- closing -----------------------------------------------------------------------
    def _write_bag_metadata(self) -> None:
        count = sum(entry.count for entry in self._topics.values())
        start = self._start_ns or 0
        duration = self._end_ns - start if count else 0
        name = os.path.basename(self.path)
        topics = [{
            'topic_metadata': {
                'name': topic, 'type': entry.type_name, 'serialization_format': 'cdr',
                'offered_qos_profiles': yaml.safe_load(entry.qos) or [],
                'type_description_hash': entry.type_hash},
            'message_count': entry.count} for topic, entry in self._topics.items()]
        meta = {
            'version': ROSBAG2_METADATA_VERSION, 'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count, 'topics_with_message_count': topics,
            'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': {}, 'ros_distro': self._ros_distro}
        self._writer.add_metadata('rosbag2', {
            'serialized_metadata': yaml.safe_dump(meta, sort_keys=False)})

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            try:
                self._writer.flush()
                self._write_bag_metadata()
                self._writer.finish()
            finally:
                self._stream.close()


# ------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------
class _Source:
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
            _fail(f'{self.path!r} is not an MCAP file (it does not start with the MCAP magic '
                  'bytes)')
        if len(head) < 17 or head[8] != Opcode.HEADER:
            _fail(f'{self.path!r} is an MCAP file without a readable header record')
        (length,) = struct.unpack('<Q', head[9:17])
        if length > self.size - 17:
            _fail(f'{self.path!r} is an MCAP file cut off inside its header record '
                  f'({self.size} bytes; it was truncated)')
        body = self.file.read(length)
        try:
            stream = ReadDataStream(io.BytesIO(body))
            self.profile = stream.read_prefixed_string()
            self.library = stream.read_prefixed_string()
        except Exception:
            _fail(f'{self.path!r} is an MCAP file with a damaged header record')
        if self.profile != 'ros2':
            _fail(f"{self.path!r} is an MCAP file with profile {self.profile!r}, not 'ros2'")
        self.data_start = 17 + length

    def _read_summary(self):
        """Return mcap's Summary if the footer and summary are sound, else None.

        A file that has the closing magic but an unusable footer or summary gets a
        :attr:`damage` reason (the linear read then warns); a file without one (unfinished
        or truncated) does not: the linear scan says where it ends.
        """
        if self.size < self.data_start + _FOOTER_LEN + 8:
            return None
        self.file.seek(self.size - _FOOTER_LEN - 8)
        tail = self.file.read(_FOOTER_LEN + 8)
        if tail[-8:] != MAGIC:
            return None
        end = self.size - _FOOTER_LEN - 8
        if tail[:9] != struct.pack('<BQ', Opcode.FOOTER, 20):
            return self._damaged('its footer record is damaged')
        summary_start, _, summary_crc = struct.unpack('<QQI', tail[9:_FOOTER_LEN])
        if summary_start == 0:
            return self._damaged('it has no summary section')
        if not self.data_start <= summary_start <= end:
            return self._damaged(f'its footer points at byte {summary_start}, outside the '
                                 'file')
        if summary_crc:  # CRC32 of the summary section and the footer up to the CRC
            self.file.seek(summary_start)
            if zlib.crc32(self.file.read(self.size - 8 - 4 - summary_start)) != summary_crc:
                return self._damaged('its summary section fails its CRC')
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
        return result

    def _damaged(self, reason: str) -> None:
        self.damage = reason
        return None

    def close(self) -> None:
        self.file.close()


def _warn(message: str) -> None:
    warnings.warn(RecordingWarning(message), stacklevel=3)


def _scan(src: _Source) -> Iterator[Any]:
    """Yield Schema, Channel, Message and Metadata records in file order, without an index.

    Stops at the footer or at the first record that runs past the end of the file; skips
    (with a warning) records that are framed correctly but fail to parse or fail their CRC.
    """
    f, size = src.file, src.size
    pos = src.data_start
    if src.damage:
        _warn(f'{src.path}: the recording is finished but {src.damage}; it is read '
              'linearly, skipping damaged records (recover() rewrites the index)')
    f.seek(pos)
    while True:
        head = f.read(9)
        if len(head) < 9:
            _warn(f'{src.path}: the recording ends at byte {pos} without a summary or '
                  'footer (it was not finished: killed, crashed or truncated); the messages '
                  'up to there were read, use recover() to index them')
            return
        opcode, length = struct.unpack('<BQ', head)
        if length > size - pos - 9:
            _warn(f'{src.path}: the record at byte {pos} is cut off ({length} bytes announced,'
                  f' {size - pos - 9} left); the recording was truncated, the messages before '
                  'it were read, use recover() to index them')
            return
        body = f.read(length)
        start, pos = pos, pos + 9 + length
        if opcode in (Opcode.FOOTER, Opcode.DATA_END):  # the summary section is no data
            if src.summary is None and not src.damage:
                _warn(f'{src.path}: the summary section after byte {start} is cut off or '
                      'unreadable (the file was truncated); the data section was read to its '
                      'end, use recover() to index it')
            return
        try:
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.CHUNK:
                yield from breakup_chunk(Chunk.read(stream), validate_crc=True)
            elif opcode == Opcode.MESSAGE:
                yield Message.read(stream, length)
            elif opcode == Opcode.SCHEMA:
                yield Schema.read(stream)
            elif opcode == Opcode.CHANNEL:
                yield Channel.read(stream)
            elif opcode == Opcode.METADATA:
                yield Metadata.read(stream)
        except Exception as exc:
            _warn(f'{src.path}: skipped a damaged record (opcode {opcode}) at byte {start}: '
                  f'{type(exc).__name__}: {exc}')


def _records(src: _Source, topics: Optional[Iterable[str]], start_ns: Optional[int],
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
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    orphans: set[int] = set()
    for record in _scan(src):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                if record.channel_id not in orphans:
                    orphans.add(record.channel_id)
                    _warn(f'{src.path}: messages of channel {record.channel_id} skipped '
                          '(its channel record was lost)')
                continue
            if wanted is not None and channel.topic not in wanted:
                continue
            if start_ns is not None and record.log_time < start_ns:
                continue
            if end_ns is not None and record.log_time >= end_ns:
                continue
            yield schemas.get(channel.schema_id), channel, record


def iter_messages(path: PathLike, topics: Optional[Iterable[str]] = None,
                  start_ns: Optional[int] = None,
                  end_ns: Optional[int] = None) -> Iterator[tuple[str, str, int, int, Any]]:
    """Yield ``(topic, type_name, log_time_ns, publish_time_ns, msg)`` from a recording.

    Indexed files are read in log-time order through their index. Unfinished or damaged
    files are read linearly in file order (a :class:`RecordingWarning` says so) and yield
    every message that is still readable. ``msg`` is decoded with ``mcap_ros2`` (objects
    with the message fields as attributes).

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
    src = _Source(path)
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    try:
        for schema, channel, message in _records(src, topics, start_ns, end_ns):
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
                    _warn(f'{src.path}: topic {channel.topic!r} is skipped: it is not CDR '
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


def iter_raw(path: PathLike, topics: Optional[Iterable[str]] = None,
             start_ns: Optional[int] = None, end_ns: Optional[int] = None
             ) -> Iterator[tuple[str, str, int, int, bytes, Mapping[str, str]]]:
    """Yield ``(topic, type_name, log_time_ns, publish_time_ns, cdr_bytes, channel_metadata)``.

    Like :func:`iter_messages` (same order, filters and damage handling) but without
    decoding: what a replay republishes as it was recorded. ``path`` may also be a rosbag2
    bag directory (its files are read one after the other).
    """
    for file in resolve_recording(path):
        src = _Source(file)
        try:
            for schema, channel, message in _records(src, topics, start_ns, end_ns):
                if channel.message_encoding != 'cdr' or schema is None:
                    continue
                yield (channel.topic, schema.name, message.log_time, message.publish_time,
                       bytes(message.data), channel.metadata)
        finally:
            src.close()


def header_stamp_ns(data: bytes) -> Optional[int]:
    """``header.stamp`` of a CDR message whose first field is a ``std_msgs/Header``, in ns.

    Reads the two 32-bit words after the 4-byte encapsulation header (little- or
    big-endian CDR); returns None if the buffer is too short.
    """
    if len(data) < 12:
        return None
    endian = '<' if data[1] & 1 else '>'
    sec, nsec = struct.unpack_from(endian + 'iI', data, 4)
    return sec * 1_000_000_000 + nsec


def _rate(count: int, first: Optional[int], last: Optional[int]) -> Optional[float]:
    if count < 2 or first is None or last is None or last <= first:
        return None
    return (count - 1) / ((last - first) * 1e-9)


def summary(path: PathLike) -> dict:
    """Describe a recording without decoding its messages.

    Returns
    -------
    dict
        ``path``, ``profile``, ``library``, ``indexed`` (False for unfinished/damaged files,
        which are scanned with a :class:`RecordingWarning`), ``message_count``,
        ``start_ns``, ``end_ns``, ``duration_ns``, ``duration_s``, ``chunk_count``,
        ``compression`` (chunk compressions used) and ``topics``: per topic ``type``,
        ``count``, ``start_ns``, ``end_ns``, ``rate_hz`` (mean rate, (n - 1) / span, in Hz;
        None below two messages) and ``offered_qos_profiles`` (YAML string).
    """
    src = _Source(path)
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
                    for channel_id, offset in index.message_index_offsets.items():
                        src.file.seek(offset + 9)
                        index_record = MessageIndex.read(ReadDataStream(src.file))
                        times = [t for t, _ in index_record.records]
                        entry = stats.setdefault(channel_id, [0, None, None])
                        entry[0] += len(times)
                        if times:
                            lo, hi = min(times), max(times)
                            entry[1] = lo if entry[1] is None else min(entry[1], lo)
                            entry[2] = hi if entry[2] is None else max(entry[2], hi)
            except Exception as exc:
                raise RecordingError(f'{src.path}: damaged message index ({exc}); recover() '
                                     'rewrites the file') from exc
            for channel_id, count in src.summary.statistics.channel_message_counts.items():
                stats.setdefault(channel_id, [count, None, None])[0] = count
        else:
            for record in _scan(src):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    entry = stats.setdefault(record.channel_id, [0, None, None])
                    entry[0] += 1
                    t = record.log_time
                    entry[1] = t if entry[1] is None else min(entry[1], t)
                    entry[2] = t if entry[2] is None else max(entry[2], t)
            src.file.seek(src.data_start)
            chunk_count, compression = _count_chunks(src)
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
                'compression': sorted(compression), 'topics': topics}
    finally:
        src.close()


def _count_chunks(src: _Source) -> tuple[int, set[str]]:
    """Count the complete chunk records of an unindexed file and their compressions."""
    count, kinds, pos = 0, set(), src.data_start
    while pos + 9 <= src.size:
        src.file.seek(pos)
        head = src.file.read(9)
        if len(head) < 9:  # the file shrank while it was read
            break
        opcode, length = struct.unpack('<BQ', head)
        if length > src.size - pos - 9 or opcode in (Opcode.FOOTER, Opcode.DATA_END):
            break
        if opcode == Opcode.CHUNK and length >= 8 + 8 + 8 + 4 + 4:
            src.file.seek(pos + 9 + 8 + 8 + 8 + 4)
            (n,) = struct.unpack('<I', src.file.read(4))
            if n <= length - (8 + 8 + 8 + 4 + 4):
                kinds.add(src.file.read(n).decode('utf-8', 'replace') or 'none')
                count += 1
        pos += 9 + length
    return count, kinds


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
        _fail(f'recover() cannot write {os.fspath(path_out)!r} over its own input')
    src = _Source(path_in)
    copied = 0
    try:
        with McapRecorder(path_out, overwrite=overwrite, compression=compression,
                          flush_interval_s=None) as out:
            for schema, channel, message in _records(src, None, None, None, linear=True):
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

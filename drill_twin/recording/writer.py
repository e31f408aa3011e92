"""The MCAP writer, :class:`McapRecorder`: files as rosbag2 (Jazzy) writes them, crash-safe.

Profile ``ros2``, complete ``ros2msg`` schemas, ``cdr`` channels with QoS and type-hash
metadata, indexed zstd chunks and a ``rosbag2`` metadata record (written at open and at
finish); a chunk is flushed once ``flush_interval_s`` old (docs/design.md, recording format).
A failed write (a full disk) cuts the file back to its last complete record and stops the
writer: the file then reads back as an unfinished recording up to there.

Two engines write the same bytes: ``direct`` (default), :class:`~drill_twin.recording.
chunked.ChunkedWriter`, packs each message record straight into the open chunk buffer
(~1 us per message); ``mcap`` goes through ``mcap.writer.Writer`` (~5 us), kept as the
reference the tests compare byte for byte and for side-by-side benchmarks.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
import operator
import os
import struct
import threading
import time
from typing import Any, Callable, Optional

from mcap.writer import LIBRARY_IDENTIFIER
import mcap_ros2
import yaml

from drill_twin.contract import msgdefs
from drill_twin.contract.qos import offers_from_yaml, offers_to_yaml, QosOffer
from drill_twin.errors import RecordingError
from drill_twin.recording import cdr
from drill_twin.recording.chunked import ChunkedWriter, LibraryWriter
from drill_twin.recording.format import PathLike, ROSBAG2_METADATA_VERSION

_COMPRESSION = ('zstd', 'lz4', 'none')
_U64, _U32 = 2 ** 64, 2 ** 32
#: MCAP writer implementations (module docstring)
ENGINES = ('direct', 'mcap')
#: name of the metadata record holding the recorder's per-topic loss accounting
LOSS_METADATA = 'drill_twin.loss'


class _File:
    """Unbuffered output that cuts a failed write back to the end of the last whole write."""

    def __init__(self, path: str, overwrite: bool) -> None:
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        self.fd = os.open(path, flags, 0o666)
        self.pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self.fd, view):]
        except OSError:
            os.ftruncate(self.fd, self.pos)
            os.lseek(self.fd, self.pos, os.SEEK_SET)
            raise
        self.pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _qos_text(qos: Any) -> str:
    """``add_channel``'s ``qos`` argument -> the YAML string stored in the file."""
    if isinstance(qos, str):
        offers_from_yaml(qos)  # raises RecordingError unless it is a sequence of profiles
        return qos
    if qos is None:
        qos = [{}]
    elif isinstance(qos, Mapping):
        qos = [qos]
    return offers_to_yaml([QosOffer(**dict(p)) for p in qos])


def _int_arg(name: str, value: Any, limit: int, unit: str = ' ns') -> int:
    """Check an integer argument in [0, limit); the slow path of McapRecorder._add."""
    try:
        value = operator.index(value)
    except TypeError:
        raise RecordingError(f'{name} must be an integer{unit}, got {value!r}') from None
    if not 0 <= value < limit:
        raise RecordingError(f'{name}={value} is outside the MCAP range 0 <= {name} < {limit}')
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
            raise RecordingError(f'{where}: {type_name} has no field {key!r}; its fields '
                                 f'are {", ".join(fields)}')
        if field.is_primitive or value is None:
            continue
        if field.is_array:
            for i, item in enumerate(value):
                _check_fields(item, field.type, f'{where}.{key}[{i}]')
        else:
            _check_fields(value, field.type, f'{where}.{key}')


@dataclass(slots=True)
class _Topic:
    channel_id: int
    type_name: str
    qos: str
    type_hash: str
    encoder: Any = None
    count: int = 0
    checked_keys: Optional[frozenset] = None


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
    engine : {'direct', 'mcap'}
        ``direct`` packs records into the chunk buffer itself
        (:mod:`drill_twin.recording.chunked`); ``mcap`` writes through ``mcap``'s Writer,
        about 5x the CPU per message. Both write the same bytes.

    Raises
    ------
    RecordingError
        The file exists (and ``overwrite`` is False) or cannot be created.
    """

    def __init__(self, path: PathLike, *, overwrite: bool = False, compression: str = 'zstd',
                 chunk_size: int = 1024 * 1024, flush_interval_s: Optional[float] = 1.0,
                 ros_distro: str = 'jazzy', clock=time.monotonic,
                 engine: str = 'direct') -> None:
        if engine not in ENGINES:
            raise RecordingError(f'engine={engine!r} is not one of {ENGINES}')
        if compression not in _COMPRESSION:
            raise RecordingError(
                f'compression={compression!r} is not one of {_COMPRESSION}')
        if not isinstance(chunk_size, int) or chunk_size <= 0:
            raise RecordingError(f'chunk_size={chunk_size!r} must be a positive number of bytes')
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise RecordingError(f'flush_interval_s={flush_interval_s!r} must be > 0 s or None')
        self.path = os.fspath(path)
        try:
            self._stream = _File(self.path, overwrite)
        except FileExistsError:
            raise RecordingError(
                f'refusing to overwrite existing recording {self.path!r} '
                '(pass overwrite=True to replace it)') from None
        except OSError as exc:
            raise RecordingError(
                f'cannot create recording {self.path!r}: {exc.strerror or exc}') from None
        self._chunk_size = chunk_size
        self._flush_interval = flush_interval_s
        self._clock = clock
        self._ros_distro = ros_distro
        self._lock = threading.Lock()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._chunk_t0: Optional[float] = None
        self._finished = False
        #: why writing stopped (a full disk...), None while the file is sound
        self.error: Optional[str] = None
        self._writer = (ChunkedWriter(self._stream, compression) if engine == 'direct'
                        else LibraryWriter(self._stream, compression))
        self.engine = engine
        try:
            self._writer.start(profile='ros2', library=f'drill_twin; {LIBRARY_IDENTIFIER} '
                               f'mcap-ros2-support/{mcap_ros2.__version__}')
            self._write_bag_metadata()
        except OSError as exc:
            self._stream.close()
            raise RecordingError(
                f'cannot write recording {self.path!r}: {exc.strerror or exc}') from None

    def __enter__(self) -> 'McapRecorder':
        """Return self."""
        return self

    def __exit__(self, *exc_info: Any) -> None:
        """Finish the file, also when leaving on an exception."""
        self.finish()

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
            :class:`~drill_twin.contract.qos.QosOffer`.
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
                    raise RecordingError(f'topic {topic!r} is already recorded as '
                                         f'{known.type_name}, not {type_name}')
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
            raise RecordingError(f'write_raw() takes serialised CDR bytes, got '
                                 f'{type(data).__name__}; use write() for message objects')
        with self._lock:
            entry = self._entry(topic)
            self._add(entry, data, log_time_ns, publish_time_ns, sequence)

    def raw_writer(self, topic: str) -> Callable[[bytes, int, int, int], None]:
        """``write_raw`` bound to one registered topic: ``fn(data, log_time_ns,
        publish_time_ns, sequence)``, the live recorder's per-message call.

        Same checks and errors as :meth:`write_raw` (``data`` must be bytes-like), without
        the per-call topic lookup.
        """
        with self._lock:
            entry = self._entry(topic)
        lock, add, channel = self._lock, self._writer.add_message, entry.channel_id
        chunk_size, interval, clock = self._chunk_size, self._flush_interval, self._clock

        def write(data: bytes, log_time_ns: int, publish_time_ns: int,
                  sequence: int = 0) -> None:
            with lock:
                if self._finished or self.error:
                    self._check_open()
                try:
                    size = add(channel, data, log_time_ns, publish_time_ns, sequence)
                except (struct.error, TypeError, OverflowError):
                    self._bad_message(data, log_time_ns, publish_time_ns, sequence)
                entry.count += 1
                if size >= chunk_size:
                    self._flush_chunk()
                elif interval is not None:
                    now = clock()
                    if self._chunk_t0 is None:
                        self._chunk_t0 = now
                    elif now - self._chunk_t0 >= interval:
                        self._flush_chunk()
        return write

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
                entry.encoder = cdr.encoder(entry.type_name)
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
            raise RecordingError(f'topic {topic!r} has no channel; call '
                                 'add_channel(topic, type_name) first')
        return entry

    def _add(self, entry: _Topic, data: bytes, log_time_ns: int, publish_time_ns: int,
             sequence: int) -> None:
        try:  # the record's struct.pack checks the MCAP ranges (u64 times, u32 sequence)
            size = self._writer.add_message(entry.channel_id, data, log_time_ns,
                                            publish_time_ns, sequence)
        except (struct.error, TypeError, OverflowError):
            self._bad_message(data, log_time_ns, publish_time_ns, sequence)
        entry.count += 1
        if size >= self._chunk_size:
            self._flush_chunk()
        elif self._flush_interval is not None:
            now = self._clock()
            if self._chunk_t0 is None:
                self._chunk_t0 = now
            elif now - self._chunk_t0 >= self._flush_interval:
                self._flush_chunk()

    @staticmethod
    def _bad_message(data: Any, log_time_ns: Any, publish_time_ns: Any, sequence: Any) -> None:
        """Raise the RecordingError that says which field the writer refused."""
        _int_arg('log_time_ns', log_time_ns, _U64)
        _int_arg('publish_time_ns', publish_time_ns, _U64)
        _int_arg('sequence', sequence, _U32, '')
        raise RecordingError(f'cannot write {type(data).__name__} as a message payload '
                             '(serialised CDR bytes expected)')

    def _flush_chunk(self) -> None:
        try:
            self._writer.flush_chunk()  # closes the chunk, writes it and its index
        except OSError as exc:
            self._fail(exc)
        self._chunk_t0 = None

    def _fail(self, exc: OSError) -> None:
        """Stop writing after an OS error: the file keeps its last complete record."""
        self._finished = True
        self._stream.close()
        saved = self._writer.message_count  # messages in complete chunks on disk
        self.error = (f'{self.path}: {exc.strerror or exc}; recording stopped with at '
                      f'least {saved} messages ({self._stream.pos / 1e6:.1f} MB) saved '
                      'up to the last complete chunk (they read back; '
                      'drill_twin.recording.recover.recover() indexes them)')
        raise RecordingError(self.error) from None

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS (no fsync)."""
        with self._lock:
            self._check_open()
            self._flush_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Close the open chunk and write a metadata record (``name``, string map) after it."""
        with self._lock:
            self._check_open()
            self._flush_chunk()
            try:
                self._writer.add_metadata(name, dict(data))
            except OSError as exc:
                self._fail(exc)

    def _check_open(self) -> None:
        if self.error:
            raise RecordingError(self.error)
        if self._finished:
            raise RecordingError(f'recording {self.path!r} is already finished')

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {topic: entry.count for topic, entry in self._topics.items()}

    @property
    def finished(self) -> bool:
        """True once :meth:`finish` has run."""
        return self._finished

    def _write_bag_metadata(self) -> None:
        count = sum(entry.count for entry in self._topics.values())
        start = self._writer.start_time if count else 0
        duration = self._writer.end_time - start if count else 0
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
        """Write the last chunk, the summary and the footer, and close the file.

        Raises RecordingError (:attr:`error`) if the disk fills up meanwhile; the file then
        ends at its last complete record.
        """
        with self._lock:
            if self._finished:
                return
            self._flush_chunk()
            self._finished = True
            try:
                self._write_bag_metadata()
                self._writer.finish()
            except OSError as exc:
                self._fail(exc)
            finally:
                self._stream.close()

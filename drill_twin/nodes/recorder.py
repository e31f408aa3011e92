"""Live MCAP recorder: raw (serialised) subscriptions written as they arrive.

RecorderNode records every discovered topic (default) or a selection to a ROS 2 MCAP file
through :class:`drill_twin.recording.writer.McapRecorder` (docs/design.md, "Recording
format"). It subscribes with each topic's own type and ``raw=True`` (payloads are never
deserialised) and publishes nothing.

* log time = receive time: the node clock when the callback runs (``time.time_ns()``
  without ``use_sim_time``, else ``Clock.now()``); publish time = the publisher's source
  timestamp from the message info (the receive time if missing); sequence = the
  publication sequence number mod 2**32. With ``use_sim_time``, messages that arrive
  before the first /clock (node time 0) are not recorded, only counted (``before_clock``).
* Each publisher's offered QoS is stored as rosbag2's ``offered_qos_profiles`` (history
  and depth read ``unknown``/0: DDS does not propagate them). The subscription is RELIABLE
  (TRANSIENT_LOCAL) only if every publisher is, KEEP_LAST ``queue_depth``. A topic is
  joined once it has a publisher; a later publisher it cannot match is warned about once.
* Non-embedded types (``/rosout``, ``/parameter_events``...) take their full definition
  from the installed ``share/<pkg>/msg/*.msg`` files (ament index, then the wheel prefix).
* Loss: per topic, gaps in the publication sequence numbers are counted (per publisher;
  rclpy's message info carries no publisher GID, so interleaved publishers are told apart
  by their sequence runs) and written as the ``drill_twin.loss`` metadata record at every
  flush that saw new loss and at close (docs/design.md, "Loss accounting").
* A write that fails (a full disk) stops the recording with one error line; the file
  keeps everything up to its last complete chunk (:attr:`RecorderNode.error`).
"""
from __future__ import annotations

import importlib
import inspect
import json
import os
from pathlib import Path
import sys
import threading
import time
from typing import Any, Optional

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from drill_twin.config import param_metadata
from drill_twin.contract import msgdefs
from drill_twin.errors import ConfigError, RecordingError
from drill_twin.recording.writer import ENGINES, LOSS_METADATA, McapRecorder
from drill_twin.nodes.messages import message_class
from drill_twin.nodes.parameters import NodeParameters
from drill_twin.nodes.qos import offered_qos_yaml, recorder_queue_depth, subscription_qos
from drill_twin.nodes.runtime import run_nodes, take_pending


def _share_dirs(pkg: str) -> list[Path]:
    """Candidate ``share/<pkg>`` directories: the ament index, then the wheel's prefix."""
    out = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            out.append(Path(prefix) / 'share' / pkg)
    try:
        module_file = importlib.import_module(pkg).__file__
    except ImportError:
        module_file = None
    if module_file:  # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py
        out.append(Path(module_file).resolve().parents[4] / 'share' / pkg)
    out.append(Path(sys.prefix) / 'share' / pkg)
    return out


def _installed_file(type_name: str, suffix: str) -> Optional[Path]:
    """``share/<pkg>/msg/<Type><suffix>`` of an installed interface package, or None."""
    pkg, _, name = type_name.split('/')
    for share in _share_dirs(pkg):
        path = share / 'msg' / f'{name}{suffix}'
        if path.is_file():
            return path
    return None


def installed_definition(type_name: str) -> Optional[str]:
    """Full ``ros2msg`` text of a non-embedded type from the installed ``.msg`` files.

    Built by :func:`drill_twin.contract.msgdefs.full_text` (the layout and dependency
    order of the embedded schemas, rosbag2's ``get_full_text``); None if any definition
    is missing.
    """
    def text(name: str) -> Optional[str]:
        path = _installed_file(name, '.msg')
        return None if path is None else path.read_bytes().decode('utf-8')

    return msgdefs.full_text(type_name, text)


def _installed_type_hash(type_name: str) -> str:
    path = _installed_file(type_name, '.json')
    try:
        return json.loads(path.read_text())['type_hashes'][0]['hash_string'] if path else ''
    except (ValueError, KeyError, IndexError):
        return ''


class _RawCallback:
    """Per-topic raw-message callback writing straight into the recording.

    Its advertised signature takes ``(msg, info)`` so rclpy delivers the message info
    (source timestamp); it also accepts the single ``(msg, info)`` tuple that rclpy 7.1's
    EventsExecutor passes to such callbacks.
    """

    __signature__ = inspect.Signature([
        inspect.Parameter('msg', inspect.Parameter.POSITIONAL_ONLY),
        inspect.Parameter('info', inspect.Parameter.POSITIONAL_ONLY)])

    def __init__(self, node: 'RecorderNode', topic: str) -> None:
        self.topic = topic
        self.node = node
        self.write = node._mcap.raw_writer(topic)
        self.now_ns = node._now_ns
        self.last = -2           # last sequence number of the current publisher run
        self.runs: list[int] = []  # last sequence number of each publisher run
        self.run = -1
        self.lost = 0

    def gap(self, seq: int) -> None:
        """Attach ``seq`` to the publisher run it continues (the highest last below it)."""
        runs = self.runs
        if self.run >= 0:
            runs[self.run] = self.last
        best = -1
        for i, last in enumerate(runs):
            if last < seq and (best < 0 or last > runs[best]):
                best = i
        if best >= 0:
            self.lost += seq - runs[best] - 1
        else:                    # a new publisher (or one restarted)
            if len(runs) >= 64:
                runs.pop(runs.index(min(runs)))
            runs.append(seq)
            best = len(runs) - 1
        runs[best] = self.last = seq
        self.run = best

    def __call__(self, msg: Any, info: Any = None) -> None:
        if info is None:
            msg, info = msg
        t_ns = self.now_ns()
        if not t_ns:               # sim time before the first /clock: no time to log at
            self.node.before_clock += 1
            return
        src = info.get('source_timestamp') or t_ns
        seq = info.get('publication_sequence_number') or 0
        if seq == self.last + 1:
            self.last = seq
        elif seq:
            self.gap(seq)
        try:
            self.write(msg, t_ns, src, seq & 0xFFFFFFFF)
        except RecordingError as exc:
            self.node._write_failed(self.topic, exc)


#: the recorder's parameters (all read-only: they take effect at start-up)
RECORDER_PARAMETERS = {
    'output': ('', param_metadata('-', desc='MCAP file to write (required)', read_only=True)),
    'overwrite': (False, param_metadata('bool', desc='replace an existing output file',
                                        read_only=True)),
    'topics': ([], param_metadata('-', desc='topics to record (empty: every non-hidden topic)',
                                  read_only=True)),
    'exclude': ([], param_metadata('-', desc='topics never recorded', read_only=True)),
    'flush_interval': (1.0, param_metadata(
        's', 0.01, 3600.0, read_only=True,
        desc='longest time a written message waits in memory before reaching the OS')),
    'compression': ('zstd', param_metadata('-', desc='chunk compression', read_only=True,
                                           choices=('zstd', 'lz4', 'none'))),
    'discovery_period': (0.5, param_metadata('s', 0.01, 3600.0, read_only=True,
                                             desc='topic discovery polling period')),
    'queue_depth': (recorder_queue_depth(1000.0), param_metadata(
        'messages', 1, 1_000_000, read_only=True,
        desc='KEEP_LAST depth of each subscription')),
    'writer_engine': ('direct', param_metadata(
        '-', read_only=True, choices=ENGINES,
        desc='MCAP writer: direct (records packed into the chunk buffer) or mcap (the mcap '
             "library's Writer, the reference; same bytes, ~5x the CPU per message)")),
}


class RecorderNode(Node):
    """Record ROS 2 topics to an MCAP file, serialised bytes as received.

    Subscribes (raw) to every selected topic, joining new ones every
    ``discovery_period`` s; publishes nothing. Parameters (read-only): ``output`` (str,
    required), ``overwrite`` (bool, False: an existing file is refused), ``topics`` (str[],
    empty: every non-hidden topic), ``exclude`` (str[]), ``flush_interval`` (s, 1.0: a
    crash loses at most this much), ``compression`` (zstd | lz4 | none),
    ``discovery_period`` (s, 0.5), ``queue_depth`` (KEEP_LAST depth, 2000: the 2 s of
    history the per-sample streams offer at 1 kHz, ``stream_qos``), ``writer_engine``
    (direct | mcap: the writer implementation, same bytes).
    See the module docstring for times and QoS.

    Raises
    ------
    RecordingError
        The output cannot be created (exists without ``overwrite``, unwritable path).
    ConfigError
        A parameter is invalid (empty ``output``, unknown ``compression``...).
    """

    def __init__(self, node_name: str = 'recorder', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.params = NodeParameters(self, sections=(), extras=RECORDER_PARAMETERS)
        p = self.params.values
        if not p['output']:
            raise ConfigError("output = '' is invalid: the recorder needs an output path "
                              '(-p output:=FILE.mcap)')
        self.output = os.path.abspath(os.path.expanduser(p['output']))
        self._only = set(p['topics'])
        self._exclude = set(p['exclude'])
        self._depth = p['queue_depth']
        self._lock = threading.Lock()
        self._subs: dict[str, Any] = {}
        self._offers: dict[str, str] = {}
        self._warned: set[str] = set()
        self._closed = False
        self.before_clock = 0
        self._loss_written: dict[str, int] = {}
        #: why recording stopped early (a full disk), None while it records
        self.error: Optional[str] = None

        use_sim_time = self.get_parameter('use_sim_time').value
        if use_sim_time:
            clock = self.get_clock()
            self._now_ns = lambda: clock.now().nanoseconds
        else:
            self._now_ns = time.time_ns

        try:
            self._mcap = McapRecorder(self.output, overwrite=p['overwrite'],
                                      compression=p['compression'],
                                      flush_interval_s=p['flush_interval'],
                                      engine=p['writer_engine'])
        except RecordingError as exc:
            if not p['overwrite'] and os.path.exists(self.output):
                raise RecordingError(f'refusing to overwrite existing recording '
                                     f'{self.output!r} (-p overwrite:=true replaces it)'
                                     ) from None
            raise exc from None
        self.get_logger().info(f'recording to {self.output} ({p["compression"]})')
        self._flushed_total = 0
        # Discovery and crash-safety flushing run on the steady (wall) clock: with
        # use_sim_time a timer on the node clock would not fire before /clock starts, and
        # the first seconds of a replayed experiment would go unrecorded.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._flush_timer = self.create_timer(p['flush_interval'], self._flush_tick,
                                              clock=steady)
        self._discovery_timer = self.create_timer(p['discovery_period'], self.discover,
                                                  clock=steady)
        self.discover()

    def _selected(self, topic: str) -> bool:
        if topic in self._exclude:
            return False
        if self._only:
            return topic in self._only
        return not topic_or_service_is_hidden(topic)

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def discover(self) -> None:
        """Join every selected topic that has appeared, with a publisher, since the last call."""
        if self._closed:
            return
        try:
            found = self.get_topic_names_and_types()
        except Exception as exc:  # graph query during shutdown
            self._warn_once('graph', f'topic discovery failed: {exc}')
            return
        for topic, types in found:
            if topic in self._subs:
                self._check_offers(topic)
                continue
            if not self._selected(topic):
                continue
            if len(types) != 1:
                self._warn_once(topic, f'not recording {topic}: it has several types '
                                f'({", ".join(types)})')
                continue
            self._join(topic, types[0])

    def _join(self, topic: str, type_name: str) -> None:
        infos = self.get_publishers_info_by_topic(topic)
        if not infos:
            return  # only subscribers so far: wait for a publisher and its QoS
        try:
            msg_type = message_class(type_name)
        except (ImportError, AttributeError, ValueError):
            self._warn_once(topic, f'not recording {topic}: type {type_name} cannot be '
                            'imported in Python')
            return
        profiles = [i.qos_profile for i in infos]
        qos_text = offered_qos_yaml(profiles)
        try:
            if type_name in msgdefs.type_names():
                self._mcap.add_channel(topic, type_name, qos_text)
            else:
                definition = installed_definition(type_name)
                if definition is None:
                    self._warn_once(topic, f'not recording {topic}: no message definition '
                                    f'for {type_name} is installed')
                    return
                type_hash = str(infos[0].topic_type_hash)
                if not type_hash.startswith('RIHS01_'):
                    type_hash = _installed_type_hash(type_name)
                self._mcap.add_channel(topic, type_name, qos_text, definition=definition,
                                       type_hash=type_hash)
        except RecordingError as exc:
            self._warn_once(topic, f'not recording {topic}: {exc}')
            return
        qos = subscription_qos(profiles, self._depth)
        with self._lock:
            self._offers[topic] = qos_text
            self._subs[topic] = self.create_subscription(
                msg_type, topic, _RawCallback(self, topic), qos, raw=True)
        self.get_logger().info(
            f'recording {topic} [{type_name}] ({qos.reliability.short_key}, '
            f'{len(infos)} publisher(s))')

    def _check_offers(self, topic: str) -> None:
        """Warn once if a publisher that joined later cannot reach the subscription."""
        sub = self._subs[topic]
        current = sub.qos_profile
        if (current.reliability != ReliabilityPolicy.RELIABLE
                and current.durability != DurabilityPolicy.TRANSIENT_LOCAL):
            return  # best effort + volatile matches every publisher
        try:
            profiles = [i.qos_profile for i in self.get_publishers_info_by_topic(topic)]
        except Exception:  # graph query during shutdown
            return
        wanted = subscription_qos(profiles, self._depth)
        if (wanted.reliability, wanted.durability) != (current.reliability,
                                                       current.durability):
            self._warn_once(f'{topic}#qos', f'{topic}: a publisher offering '
                            f'{wanted.reliability.short_key}/{wanted.durability.short_key} '
                            'appeared after the subscription was made; its messages are not '
                            'recorded (restart the recorder to include it)')

    def _write_failed(self, topic: str, exc: Exception) -> None:
        if self._mcap.error:
            self._stopped()
        elif not self._closed:
            self._warn_once(f'{topic}#write', f'{topic}: message not written: {exc}')

    def _stopped(self) -> None:
        """The writer gave up (full disk): one error line, no more writing."""
        if self.error is None:
            self.error = self._mcap.error
            for timer in (self._discovery_timer, self._flush_timer):
                timer.cancel()
            self._log(self.error, error=True)

    @property
    def lost_counts(self) -> dict[str, int]:
        """Messages missed so far per recorded topic (gaps in the publishers' sequences)."""
        with self._lock:
            subs = list(self._subs.items())
        return {topic: sub.callback.lost for topic, sub in subs}

    def _loss_record(self) -> dict[str, str]:
        received = self._mcap.message_counts
        with self._lock:
            subs = list(self._subs.items())
        return {topic: json.dumps({'received': received.get(topic, 0),
                                   'lost': sub.callback.lost,
                                   'publishers': len(sub.callback.runs)})
                for topic, sub in sorted(subs)}

    def _flush_tick(self) -> None:
        total = sum(self._mcap.message_counts.values())
        if total != self._flushed_total and not self._mcap.finished:
            lost = self.lost_counts
            try:
                if lost != self._loss_written and any(lost.values()):
                    self._mcap.add_metadata(LOSS_METADATA, self._loss_record())
                    self._loss_written = lost
                else:
                    self._mcap.flush()
            except RecordingError:
                if self._mcap.error:
                    self._stopped()
                return
            self._flushed_total = total

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per recorded topic."""
        return self._mcap.message_counts

    @property
    def recorded_topics(self) -> list[str]:
        """Topics subscribed so far."""
        return sorted(self._subs)

    @property
    def offered_qos(self) -> dict[str, str]:
        """Stored ``offered_qos_profiles`` YAML per recorded topic."""
        return dict(self._offers)

    def close(self) -> None:
        """Stop recording: drop the subscriptions, finish the file (summary, index). Idempotent."""
        if self._closed:
            return
        self._closed = True
        for timer in (self._discovery_timer, self._flush_timer):
            timer.cancel()
        self._drain()
        loss = self._loss_record()
        with self._lock:
            subs, self._subs = list(self._subs.values()), {}
        for sub in subs:
            try:
                self.destroy_subscription(sub)
            except Exception:  # context already shut down
                pass
        if self.error is None:
            try:
                if loss:
                    self._mcap.add_metadata(LOSS_METADATA, loss)
                self._mcap.finish()
            except RecordingError:
                self._stopped()
                return
        else:
            return
        lost = {t: json.loads(v)['lost'] for t, v in loss.items()}
        self._log(f'{sum(lost.values())} messages lost (publication sequence gaps): '
                  + (', '.join(f'{t}: {n}' for t, n in sorted(lost.items()) if n) or 'none'))
        counts = self._mcap.message_counts
        text = ', '.join(f'{t}: {n}' for t, n in sorted(counts.items())) or 'no messages'
        self._log(f'closed {self.output}: {sum(counts.values())} messages ({text})'
                  + (f'; {self.before_clock} received before the first /clock not recorded'
                     if self.before_clock else ''))

    def _drain(self) -> None:
        """Record what the subscriptions received but no executor handed over yet."""
        with self._lock:
            subs = list(self._subs.values())
        for sub in subs:
            for _ in range(self._depth):
                taken = take_pending(sub)
                if taken is None or self.error:
                    break
                sub.callback(taken)

    def _log(self, text: str, error: bool = False) -> None:
        # After SIGINT/SIGTERM the context is already shut down and the node logger's
        # /rosout publisher would complain; a plain logger only prints.
        logger = (self.get_logger() if self.context.ok()
                  else rclpy.logging.get_logger(self.get_name()))
        (logger.error if error else logger.info)(text)

    def destroy_node(self) -> None:
        """Finish the recording, then destroy the node."""
        self.close()
        super().destroy_node()


def main(args: Optional[list] = None) -> int:
    """``recorder`` executable: record until SIGINT/SIGTERM, finish the file, return 0
    (1 if a write failed, e.g. a full disk: the file then ends at its last complete chunk).

    Runs through :func:`~drill_twin.nodes.runtime.run_nodes` (``--executor``, default
    ``events``: the cheapest, ``bench/README.md``); a bad parameter or an output that
    cannot be created prints one line and returns 2.
    """
    made: list[RecorderNode] = []

    def make() -> RecorderNode:
        made.append(RecorderNode())
        return made[0]

    rc = run_nodes([make], args, prog='recorder', until=lambda: bool(made and made[0].error))
    return 1 if made and made[0].error else rc


if __name__ == '__main__':
    sys.exit(main())

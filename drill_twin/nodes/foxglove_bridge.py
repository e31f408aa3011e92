"""Live view in Foxglove: the ROS graph's topics served over a Foxglove WebSocket server.

FoxgloveBridgeNode hosts the ``foxglove-sdk`` WebSocket server (subprotocol
``foxglove.sdk.v1``). Every non-hidden topic with a publisher is advertised as a channel
(schema encoding ``ros2msg`` with the full definition text of the recordings, message
encoding ``cdr``) and unadvertised when its last publisher leaves; the graph is polled
every ``discovery_period`` s. A topic is subscribed (raw, BEST_EFFORT: the bridge never
makes a publisher wait or resend) only while a client subscribes to its channel, and the
serialised bytes go to the clients as received. Each client has a bounded outbox
(``backlog`` messages): when a slow client lets it fill, the SDK drops the oldest
messages; the bridge logs and counts the SDK's reports (``slow_client_events``). Binds
127.0.0.1 unless ``host`` names another interface (then a warning: anyone who can reach
it sees the data); client publishing is off unless ``client_publish`` is true; services
and parameters are never offered.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any, Optional

import foxglove
from foxglove.websocket import Capability
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from drill_twin.config import param_metadata
from drill_twin.contract import msgdefs
from drill_twin.errors import ConfigError
from drill_twin.nodes.messages import message_class
from drill_twin.nodes.parameters import NodeParameters
from drill_twin.nodes.qos import reliable
from drill_twin.nodes.recorder import installed_definition
from drill_twin.nodes.runtime import run_nodes

DEFAULT_HOST = '127.0.0.1'
DEFAULT_PORT = 8765
LOOPBACK = ('127.0.0.1', 'localhost', '::1')

#: the bridge's parameters (all read-only: they take effect at start-up)
BRIDGE_PARAMETERS = {
    'host': (DEFAULT_HOST, param_metadata(
        '-', read_only=True, desc='interface to bind (another than 127.0.0.1 exposes the '
        'data to everyone who can reach it)')),
    'port': (DEFAULT_PORT, param_metadata('-', 0, 65535, read_only=True,
                                          desc='TCP port (0: any free port)')),
    'topics': ([], param_metadata('-', desc='topics to serve (empty: every non-hidden topic)',
                                  read_only=True)),
    'exclude': ([], param_metadata('-', desc='topics never served', read_only=True)),
    'discovery_period': (0.5, param_metadata('s', 0.01, 3600.0, read_only=True,
                                             desc='topic discovery polling period')),
    'queue_depth': (100, param_metadata('messages', 1, 100_000, read_only=True,
                                        desc='KEEP_LAST depth of each subscription')),
    'backlog': (1024, param_metadata('messages', 1, 1_000_000, read_only=True,
                                     desc='per-client outbox; the oldest is dropped when full')),
    'client_publish': (False, param_metadata(
        'bool', read_only=True, desc='let clients publish on ROS topics (CDR); off: a remote '
        'client cannot command the drive')),
}


def parse_address(text: Optional[str]) -> tuple[str, int]:
    """``[[HOST:]PORT]`` -> (host, port); empty or None gives 127.0.0.1:8765.

    Raises
    ------
    ConfigError
        The port is not an integer in [0, 65535] or the host is empty.
    """
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(':')
    if not sep:
        host = DEFAULT_HOST
    host = host.strip('[]')
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 <= number <= 65535 or not host:
        raise ConfigError(f'--foxglove {text!r} is invalid: expected [[HOST:]PORT] with '
                          'PORT in [0, 65535] (e.g. 8765 or 127.0.0.1:8765)')
    return host, number


def schema_definition(type_name: str) -> Optional[str]:
    """The ``ros2msg`` full text of ``type_name``, as the recordings store it (None: unknown)."""
    if type_name in msgdefs.type_names():
        return msgdefs.schema_text(type_name)
    return installed_definition(type_name)


class _SdkLog(logging.Handler):
    """The SDK's log records (``foxglove.*``) into the node's log; counts slow clients."""

    def __init__(self, node: 'FoxgloveBridgeNode') -> None:
        super().__init__(logging.INFO)
        self.node = node

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        log = self.node.get_logger()
        if 'outbox for client' in text or 'backlog' in text:
            self.node.slow_client_events += 1
            log.warning(f'slow Foxglove client: {text} (oldest messages dropped, outbox '
                        f'{self.node.params["backlog"]} messages; reports are throttled)')
        elif record.levelno >= logging.WARNING:
            log.warning(f'foxglove: {text}')
        else:
            log.info(f'foxglove: {text}')


def _forward(channel: foxglove.Channel, now_ns: Any) -> Any:
    """The raw subscription callback: the received CDR bytes to the channel's clients."""
    log = channel.log

    def callback(msg: bytes) -> None:
        log(msg, log_time=now_ns())
    return callback


class _Channel:
    """One served topic: its SDK channel, its clients, its ROS subscription while wanted."""

    __slots__ = ('topic', 'type', 'channel', 'clients', 'sub')

    def __init__(self, topic: str, type_name: str, channel: foxglove.Channel) -> None:
        self.topic, self.type, self.channel = topic, type_name, channel
        self.clients: set[int] = set()
        self.sub: Any = None


class FoxgloveBridgeNode(Node):
    """Serve the ROS graph to Foxglove clients (``ws://host:port``), raw CDR as received.

    Parameters (read-only, :data:`BRIDGE_PARAMETERS`): ``host`` (127.0.0.1), ``port``
    (8765; 0: any free port, see :attr:`port`), ``topics`` / ``exclude`` (str[]),
    ``discovery_period`` (s, 0.5), ``queue_depth`` (100), ``backlog`` (1024 messages per
    client), ``client_publish`` (False). See the module docstring for the policy.

    Raises
    ------
    ConfigError
        The server cannot bind ``host:port`` or a parameter is invalid.
    """

    def __init__(self, node_name: str = 'foxglove_bridge', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.params = NodeParameters(self, sections=(), extras=BRIDGE_PARAMETERS)
        p = self.params.values
        self._only, self._exclude = set(p['topics']), set(p['exclude'])
        self._qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=p['queue_depth'],
                               reliability=ReliabilityPolicy.BEST_EFFORT,
                               durability=DurabilityPolicy.VOLATILE)
        clock = self.get_clock()
        self._now_ns = ((lambda: clock.now().nanoseconds)
                        if self.get_parameter('use_sim_time').value else time.time_ns)
        self._lock = threading.Lock()
        self._channels: dict[str, _Channel] = {}
        self._by_id: dict[int, _Channel] = {}
        self._client_pubs: dict[tuple[int, int], Any] = {}
        self._warned: set[str] = set()
        self._closed = False
        #: reports of a full client outbox (messages dropped) or of a dropped client
        self.slow_client_events = 0
        self._sdk_log = _SdkLog(self)
        sdk_logger = logging.getLogger('foxglove')
        sdk_logger.addHandler(self._sdk_log)
        sdk_logger.setLevel(logging.INFO)
        sdk_logger.propagate = False
        foxglove.set_log_level('INFO')
        self._fox_context = foxglove.Context()
        # client (un)subscriptions arrive on the SDK's threads; the executor thread applies
        # them within 50 ms (the events executor has no guard conditions)
        self._dirty = threading.Event()
        caps = [Capability.ClientPublish] if p['client_publish'] else []
        try:
            self._server = foxglove.start_server(
                name='drill_twin', host=p['host'], port=p['port'], context=self._fox_context,
                capabilities=caps, supported_encodings=['cdr'] if caps else None,
                server_listener=self, message_backlog_size=p['backlog'])
        except Exception as exc:  # the SDK raises RuntimeError for a bind failure
            sdk_logger.removeHandler(self._sdk_log)
            raise ConfigError(f'foxglove bridge: cannot serve on {p["host"]}:{p["port"]}: '
                              f'{exc} (choose another port: -p port:=N or --foxglove N)'
                              ) from None
        self.get_logger().info(f'Foxglove WebSocket server on ws://{p["host"]}:{self.port}')
        if p['host'] not in LOOPBACK:
            self.get_logger().warning(
                f'Foxglove server bound to {p["host"]}: anyone who can reach this address '
                'sees every topic (bind 127.0.0.1 to keep it on this computer)')
        if p['client_publish']:
            self.get_logger().warning('client_publish is on: Foxglove clients can publish '
                                      'on ROS topics, the drive command included')
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(p['discovery_period'], self.discover, clock=steady)
        self._sync_timer = self.create_timer(0.05, self._sync_subscriptions, clock=steady)
        self.discover()

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self._server.port

    @property
    def served_topics(self) -> list[str]:
        """Topics advertised to clients now."""
        with self._lock:
            return sorted(self._channels)

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _selected(self, topic: str) -> bool:
        if topic in self._exclude:
            return False
        return topic in self._only if self._only else not topic_or_service_is_hidden(topic)

    def discover(self) -> None:
        """Advertise the topics that gained a publisher, unadvertise those that lost all."""
        if self._closed:
            return
        try:
            found = {t: types for t, types in self.get_topic_names_and_types()
                     if self._selected(t) and self.count_publishers(t) > 0}
        except Exception as exc:  # graph query during shutdown
            self._warn_once('graph', f'topic discovery failed: {exc}')
            return
        for topic in [t for t, c in self._channels.items() if [c.type] != found.get(t)]:
            self._remove(topic)
        for topic, types in found.items():
            if topic not in self._channels:
                self._advertise(topic, types)

    def _advertise(self, topic: str, types: list) -> None:
        if len(types) != 1:
            self._warn_once(topic, f'not serving {topic}: several types ({", ".join(types)})')
            return
        definition = schema_definition(types[0])
        if definition is None:
            self._warn_once(topic, f'not serving {topic}: no message definition for '
                            f'{types[0]} is installed')
            return
        schema = foxglove.Schema(name=types[0], encoding='ros2msg',
                                 data=definition.encode('utf-8'))
        channel = foxglove.Channel(topic, schema=schema, message_encoding='cdr',
                                   context=self._fox_context)
        entry = _Channel(topic, types[0], channel)
        with self._lock:
            self._channels[topic] = entry
            self._by_id[channel.id()] = entry

    def _remove(self, topic: str) -> None:
        with self._lock:
            entry = self._channels.pop(topic)
            self._by_id.pop(entry.channel.id(), None)
        if entry.sub is not None:
            self.destroy_subscription(entry.sub)
        entry.channel.close()

    def _sync_subscriptions(self) -> None:
        """Subscribe the topics some client wants, drop the others (executor thread)."""
        if not self._dirty.is_set():
            return
        self._dirty.clear()
        with self._lock:
            entries = list(self._channels.values())
        for entry in entries:
            if entry.clients and entry.sub is None and not self._closed:
                entry.sub = self.create_subscription(
                    message_class(entry.type), entry.topic,
                    _forward(entry.channel, self._now_ns), self._qos, raw=True)
            elif not entry.clients and entry.sub is not None:
                self.destroy_subscription(entry.sub)
                entry.sub = None

    # foxglove.websocket.ServerListener (called from the SDK's threads)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        """A client subscribed to a channel: subscribe its topic."""
        with self._lock:
            entry = self._by_id.get(channel.id)
            if entry is not None:
                entry.clients.add(client.id)
        self._dirty.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        """A client unsubscribed (or left): drop the topic's subscription if it was the last."""
        with self._lock:
            entry = self._by_id.get(channel.id)
            if entry is not None:
                entry.clients.discard(client.id)
        self._dirty.set()

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        """With ``client_publish``: a ROS publisher for a client's CDR channel."""
        if channel.encoding != 'cdr':
            self.get_logger().warning(f'client channel {channel.topic}: encoding '
                                      f'{channel.encoding!r} refused (only cdr)')
            return
        try:
            msg_type = message_class(channel.schema_name)
        except (ImportError, AttributeError, ValueError):
            self.get_logger().warning(f'client channel {channel.topic}: unknown type '
                                      f'{channel.schema_name!r}')
            return
        self._client_pubs[(client.id, channel.id)] = self.create_publisher(
            msg_type, channel.topic, reliable(100))
        self.get_logger().info(f'client {client.id} publishes {channel.topic} '
                               f'[{channel.schema_name}]')

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        """A client channel ended: its ROS publisher goes too."""
        pub = self._client_pubs.pop((client.id, client_channel_id), None)
        if pub is not None and not self._closed:
            self.destroy_publisher(pub)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        """A client message: published as raw CDR on its ROS topic."""
        pub = self._client_pubs.get((client.id, client_channel_id))
        if pub is not None and not self._closed:
            pub.publish(bytes(data))

    def close(self) -> None:
        """Stop the server (clients are disconnected) and drop the subscriptions. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._timer.cancel()
        self._sync_timer.cancel()
        self._server.stop()
        logging.getLogger('foxglove').removeHandler(self._sdk_log)
        for topic in list(self._channels):
            try:
                self._remove(topic)
            except Exception:  # context already shut down
                pass

    def destroy_node(self) -> None:
        """Stop the server, then destroy the node."""
        self.close()
        super().destroy_node()


def main(args: Optional[list] = None) -> int:
    """``foxglove_bridge`` executable: serve until SIGINT/SIGTERM, return 0 (2: bad setup)."""
    return run_nodes([FoxgloveBridgeNode], args, prog='foxglove_bridge')


if __name__ == '__main__':
    sys.exit(main())

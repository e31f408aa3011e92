"""A minimal Foxglove WebSocket client (subprotocol ``foxglove.sdk.v1``) for tests and bench.

Speaks the protocol with the ``websockets`` package, independently of the server's SDK:
JSON ``serverInfo`` / ``advertise`` / ``unadvertise`` from the server, ``subscribe`` /
``unsubscribe`` from the client, binary message data (opcode 1, uint32 subscription id,
uint64 timestamp ns, payload). A reader thread collects everything; ``reading=False``
makes a client that never reads (a slow client: the socket fills, the server must cope).
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time
from typing import Any, Callable

from websockets.sync.client import connect

SUBPROTOCOL = 'foxglove.sdk.v1'
_DATA = struct.Struct('<BIQ')


class FoxgloveClient:
    """One connection to ``ws://host:port``; received messages in :attr:`messages`.

    ``channels`` maps topic -> advertised channel dict; ``messages`` maps topic -> list of
    ``(receive time ns, server timestamp ns, payload bytes)``.
    """

    def __init__(self, port: int, host: str = '127.0.0.1', reading: bool = True,
                 rcvbuf: int | None = None) -> None:
        sock = None
        if rcvbuf is not None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.connect((host, port))
        self.ws = connect(f'ws://{host}:{port}', sock=sock, subprotocols=[SUBPROTOCOL],
                          compression=None, max_size=None, proxy=None,
                          max_queue=None if reading else 1, legacy=True)
        self.server_info: dict = json.loads(self.ws.recv(timeout=10))
        self.channels: dict[str, dict] = {}
        self.unadvertised: list[int] = []
        self.messages: dict[str, list] = {}
        self._subs: dict[int, str] = {}
        self._next = 1
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._read if reading else self._read_control,
                                        daemon=True)
        self._thread.start()

    def _handle_text(self, text: str) -> None:
        msg = json.loads(text)
        with self._lock:
            if msg.get('op') == 'advertise':
                for ch in msg['channels']:
                    self.channels[ch['topic']] = ch
            elif msg.get('op') == 'unadvertise':
                for cid in msg['channelIds']:
                    self.unadvertised.append(cid)
                    for topic in [t for t, c in self.channels.items() if c['id'] == cid]:
                        del self.channels[topic]

    def _read(self) -> None:
        while not self._closed:
            try:
                frame = self.ws.recv()
            except Exception:  # closed
                return
            if isinstance(frame, str):
                self._handle_text(frame)
            elif frame[0] == 1:
                _, sub, stamp = _DATA.unpack_from(frame)
                topic = self._subs.get(sub)
                if topic is not None:
                    self.messages.setdefault(topic, []).append(
                        (time.time_ns(), stamp, bytes(frame[_DATA.size:])))

    def _read_control(self) -> None:
        """A slow client: reads only until its first subscription, then never again."""
        while not self._closed and not self._subs:
            try:
                frame = self.ws.recv(timeout=0.05)
            except TimeoutError:
                continue
            except Exception:  # closed
                return
            if isinstance(frame, str):
                self._handle_text(frame)

    def wait(self, predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
        """Wait (without spinning anything) until ``predicate()``; returns it."""
        end = time.monotonic() + timeout
        while not predicate() and time.monotonic() < end:
            time.sleep(0.01)
        return predicate()

    def subscribe(self, topic: str) -> int:
        """Subscribe to an advertised topic; returns the subscription id."""
        with self._lock:
            channel = self.channels[topic]
            sub, self._next = self._next, self._next + 1
            self._subs[sub] = topic
        self.send({'op': 'subscribe', 'subscriptions': [{'id': sub, 'channelId': channel['id']}]})
        return sub

    def send(self, msg: Any) -> None:
        """Send a JSON (dict) or binary (bytes) message."""
        self.ws.send(msg if isinstance(msg, bytes) else json.dumps(msg))

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))

    def close(self) -> None:
        self._closed = True
        try:
            self.ws.close()
        except Exception:  # already closed by the server
            pass
        self._thread.join(timeout=5)

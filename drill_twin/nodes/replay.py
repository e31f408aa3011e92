"""Replay node: republish a recording's topics with their original timing.

``ros2 run drill_twin replay --ros-args -p file:=run.mcap [-p rate:=2.0] ...``

Publishes every recorded topic (or a selection) as the recorded CDR bytes, with the QoS
stored in the file where present (``offered_qos_profiles``), on the schedule of the log
times (or header stamps); optionally ``/clock`` (rosgraph_msgs/Clock) so that nodes with
``use_sim_time`` follow the recording.

Parameters (read-only, :data:`REPLAY_PARAMETERS`): ``file`` (required: a ``.mcap`` file or
a rosbag2 bag directory), ``rate`` (speed factor), ``loop``, ``start_offset`` and
``duration`` (s; 0 = to the end), ``topics`` / ``exclude`` (recorded names; empty = all /
none), ``remap`` ('FROM:=TO'), ``clock`` and ``clock_period`` (s of wall time), ``timing``
('log' or 'stamp'), ``start_paused``, and when to begin: ``match_timeout`` (s, default 5:
wait until every subscription the graph shows on a replayed topic is matched by its
publisher; 0: begin at once), ``wait_subscribers`` (at least this many matched subscriptions
per topic, as ``ros2 topic pub --wait-matching-subscriptions``), ``delay`` (s, rosbag2's
``--delay``, after the waits). Service ``/replay/pause`` (std_srvs/SetBool): data=true
pauses, data=false resumes.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Optional

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool

from drill_twin.config import param_metadata
from drill_twin.errors import DrillTwinError
from drill_twin.recording.replay import ReplayOptions, Replayer, parse_remap
from drill_twin.contract.stamps import set_stamp
from drill_twin.nodes.messages import message_class
from drill_twin.nodes.qos import qos_from_offer, reliable
from drill_twin.nodes.parameters import NodeParameters
from drill_twin.nodes.runtime import run_nodes


#: the replay node's parameters (all read-only: they take effect at start-up)
REPLAY_PARAMETERS = {
    'file': ('', param_metadata('-', desc='.mcap file or rosbag2 bag directory (required)',
                                read_only=True)),
    'rate': (1.0, param_metadata('-', 0.0, 1000.0, lo_open=True, read_only=True,
                                 desc='playback speed factor')),
    'loop': (False, param_metadata('bool', desc='start again at the end', read_only=True)),
    'start_offset': (0.0, param_metadata('s', 0.0, desc='skip the first seconds',
                                         read_only=True)),
    'duration': (0.0, param_metadata('s', 0.0, desc='play this long (0: to the end)',
                                     read_only=True)),
    'topics': ([], param_metadata('-', desc='recorded topics to play (empty: all)',
                                  read_only=True)),
    'exclude': ([], param_metadata('-', desc='recorded topics left out', read_only=True)),
    'remap': ([], param_metadata('-', desc="'FROM:=TO': publish a recorded topic as another",
                                 read_only=True)),
    'clock': (False, param_metadata('bool', desc='publish /clock', read_only=True)),
    'clock_period': (0.01, param_metadata('s', 0.0, lo_open=True, read_only=True,
                                          desc='/clock interval in wall time')),
    'timing': ('log', param_metadata('-', choices=('log', 'stamp'), read_only=True,
                                     desc='schedule by log time or by header stamp')),
    'start_paused': (False, param_metadata('bool', desc='start paused', read_only=True)),
    'match_timeout': (5.0, param_metadata('s', 0.0, 3600.0, read_only=True,
                                          desc='longest wait for the subscriptions the graph '
                                          'shows to match (0: begin at once)')),
    'wait_subscribers': (0, param_metadata('-', 0, 1000, read_only=True,
                                           desc='matched subscriptions per topic to wait for '
                                           '(within match_timeout)')),
    'delay': (0.0, param_metadata('s', 0.0, 3600.0, read_only=True,
                                  desc='sleep after the waits, before the first message')),
}

#: A new node learns of running participants within one announcement period of Fast DDS
#: (3 s; measured 0.01-2.3 s on a loaded host): a replay begins no sooner after the node was
#: created (within match_timeout), and once the graph's subscriptions stayed matched SETTLE_S.
DISCOVERY_S = 3.0
SETTLE_S = 0.3
#: with ``clock``, the recording's start goes out on /clock this long before its first
#: message, so that nodes on sim time (the recorder) have a time when it arrives
CLOCK_LEAD_S = 0.2


class ReplayNode(Node):
    """Publishes a recording on schedule from a thread of its own (see module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(kwargs.pop('node_name', 'replay'), **kwargs)
        self._created = time.monotonic()
        self.params = NodeParameters(self, sections=(), extras=REPLAY_PARAMETERS)
        p = self.params.values
        if not p['file']:
            raise DrillTwinError('replay: parameter file is required (-p file:=run.mcap)')
        options = ReplayOptions(
            rate=p['rate'], loop=p['loop'], start_offset=p['start_offset'],
            duration=p['duration'] or None, topics=p['topics'] or None,
            exclude=tuple(p['exclude']), remap=parse_remap(p['remap']), timing=p['timing'],
            clock_period=p['clock_period'])
        self._clock_pub = self.create_publisher(Clock, '/clock', reliable(10)) \
            if p['clock'] else None
        self.replayer = Replayer(p['file'], options, self._publish,
                                 clock=self._publish_clock if self._clock_pub else None)
        self._pubs = {}
        for topic, (type_name, qos_text) in self.replayer.channels.items():
            try:
                cls = message_class(type_name)
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warning(f'{topic}: type {type_name} is not installed; '
                                          'not replayed')
                continue
            self._pubs[topic] = self.create_publisher(cls, topic, qos_from_offer(qos_text))
        if p['start_paused']:
            self.replayer.pause()
        self.create_service(SetBool, '/replay/pause', self._on_pause)
        self.finished = threading.Event()
        self.error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name='replay', daemon=True)
        self.get_logger().info(
            f'replaying {p["file"]}: {len(self._pubs)} topics, rate {options.rate:g}'
            + (', loop' if options.loop else '') + (', /clock' if self._clock_pub else ''))

    def start(self) -> None:
        """Begin publishing (from a thread of its own) once :meth:`wait_for_matches`."""
        self._thread.start()

    def unmatched(self) -> dict[str, tuple[int, int]]:
        """Topics whose publisher matches fewer subscriptions than wanted: (matched, wanted).

        Wanted: the subscriptions the graph shows on the topic (those of this node's own
        context included), at least ``wait_subscribers``.
        """
        least = self.params.values['wait_subscribers']
        out = {}
        for topic, pub in self._pubs.items():
            matched = pub.get_subscription_count()
            wanted = max(least, self.count_subscribers(topic))
            if matched < wanted:
                out[topic] = (matched, wanted)
        return out

    def wait_for_matches(self) -> bool:
        """Block until :meth:`unmatched` has been empty for ``SETTLE_S`` and the node is
        ``DISCOVERY_S`` old (True), or ``match_timeout`` passed (False, logged with the
        topics still unmatched)."""
        timeout = self.params.values['match_timeout']
        if timeout <= 0:
            return True
        began = time.monotonic()
        known = self._created + min(DISCOVERY_S, timeout)
        held = None
        while not self.replayer.stopped:
            now = time.monotonic()
            missing = self.unmatched()
            held = None if missing else (held or now)
            if held is not None and ((now - held >= SETTLE_S and now >= known)
                                     or now - began >= timeout):
                return True
            if now - began >= timeout and missing:
                listing = ', '.join(f'{t} ({m} of {w})' for t, (m, w) in missing.items())
                self.get_logger().warning(
                    f'replay: subscriptions not matched after {timeout:g} s: '
                    f'{listing or "none seen"}; publishing anyway')
                return False
            time.sleep(0.01)
        return False

    def _run(self) -> None:
        try:
            self.wait_for_matches()
            end = time.monotonic() + self.params.values['delay']
            if self._clock_pub is not None:
                self._publish_clock(self.replayer.window_start)
                end = max(end, time.monotonic() + CLOCK_LEAD_S)
            while time.monotonic() < end and not self.replayer.stopped:
                time.sleep(min(0.05, max(0.0, end - time.monotonic())))
            previous = sys.getswitchinterval()
            sys.setswitchinterval(0.0005)  # the reader thread yields the GIL sooner
            try:
                self.replayer.run()
            finally:
                sys.setswitchinterval(previous)
        except BaseException as exc:  # reported by main / the caller
            self.error = exc
            self.get_logger().error(f'replay stopped: {exc}')
        finally:
            self.finished.set()

    def _publish(self, topic: str, type_name: str, data: bytes) -> None:
        pub = self._pubs.get(topic)
        if pub is not None:
            pub.publish(data)

    def _publish_clock(self, t_ns: int) -> None:
        msg = Clock()
        set_stamp(msg.clock, t_ns)
        self._clock_pub.publish(msg)

    def _on_pause(self, request, response):
        if request.data:
            self.replayer.pause()
        else:
            self.replayer.resume()
        response.success = True
        response.message = 'paused' if self.replayer.paused else 'playing'
        return response

    def close(self) -> None:
        self.replayer.stop()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


def main(args: Optional[list] = None) -> int:
    """``ros2 run drill_twin replay --ros-args -p file:=FILE``; ends when the replay ends.

    Exit status as :func:`~drill_twin.nodes.runtime.run_nodes`, and 1 if the replay failed.
    """
    made: list[ReplayNode] = []

    def replay() -> ReplayNode:
        made.append(ReplayNode())
        made[0].start()
        return made[0]

    rc = run_nodes([replay], args, prog='replay', until=lambda: made[0].finished.is_set())
    return 1 if rc == 0 and made and made[0].error else rc


if __name__ == '__main__':
    sys.exit(main())

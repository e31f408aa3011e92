"""The script's own ROS node: operator (commands, enable service) and witness (message log).

Every topic is counted on a raw subscription (RELIABLE, depth 5000) with the publisher's
source timestamp, so a message is identified in a recording by topic and publish time.
"""
from __future__ import annotations

from array import array
from bisect import bisect_left
import inspect
import math
import sys
import threading
import time
from typing import Optional

from common import wait_until
from drill_twin.contract import SAMPLES_TOPIC, TOPICS as CONTRACT_TOPICS
from drill_twin.contract.units import NS_PER_S as NS

#: topic -> type, every one counted by the probe: the contract, the rig's sample bus, and
#: the nodes' performance, analysis and diagnostics outputs
TOPICS = {**CONTRACT_TOPICS, SAMPLES_TOPIC.name: SAMPLES_TOPIC.type,
          '/rig/performance': 'diagnostic_msgs/msg/DiagnosticArray',
          '/twin/performance': 'diagnostic_msgs/msg/DiagnosticArray',
          '/analysis/accel_filtered': 'geometry_msgs/msg/Vector3Stamped',
          '/analysis/twin_accel_filtered': 'geometry_msgs/msg/Vector3Stamped',
          '/analysis/psd': 'std_msgs/msg/Float64MultiArray',
          '/analysis/metrics': 'diagnostic_msgs/msg/DiagnosticArray',
          '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
NO_HEADER = {'/drive/command', '/rig/samples', '/analysis/psd'}


class TopicLog:
    """Receive time, publisher source time and header stamp of every message, ns."""

    __slots__ = ('recv', 'src', 'stamp')

    def __init__(self) -> None:
        self.recv, self.src, self.stamp = array('q'), array('q'), array('q')

    def index_after(self, t_ns: int) -> int:
        return bisect_left(self.recv, t_ns)

    def count(self, t0: int, t1: int) -> int:
        return bisect_left(self.recv, t1) - bisect_left(self.recv, t0)


def status_values(status) -> dict:
    """A DiagnosticStatus's key/values, numbers as float."""
    out = {}
    for kv in status.values:
        try:
            out[kv.key] = float(kv.value)
        except ValueError:
            out[kv.key] = kv.value
    return out


def status_level(status) -> int:
    """A DiagnosticStatus's level as int (rclpy gives bytes)."""
    lvl = status.level
    return lvl[0] if isinstance(lvl, (bytes, bytearray)) else int(lvl)


_TWO_ARGS = inspect.Signature([
    inspect.Parameter('msg', inspect.Parameter.POSITIONAL_ONLY),
    inspect.Parameter('info', inspect.Parameter.POSITIONAL_ONLY)])


class Probe:
    """The operator and the witness: commands, enable service, per-topic message log."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.serialization import deserialize_message
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64
        from std_srvs.srv import SetBool

        from drill_twin.recording.cdr import header_stamp_ns
        from drill_twin.nodes.qos import COMMAND_QOS
        from drill_twin.nodes.messages import message_class
        from drill_twin.nodes.runtime import make_executor, prepare_middleware

        self._rclpy = rclpy
        # the middleware set up as in every lab process (Fast DDS profile, transports): a
        # participant on rmw's defaults announces itself every 3 s, not 0.5 s
        prepare_middleware()
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, signal_handler_options=SignalHandlerOptions.NO)
        # named as the lab's operator: config/lab.yaml lets only `operator` command the drive
        self.node = rclpy.create_node('operator', context=self.ctx)
        self.types = {t: message_class(name) for t, name in TOPICS.items()}
        self.logs = {t: TopicLog() for t in TOPICS}
        self.drive: list[tuple[int, float, float, int]] = []   # stamp, speed, effort, recv
        self.perf: dict[str, list[tuple[int, dict]]] = {'rig': [], 'twin': []}
        self.diags: list[tuple[int, int, str, dict]] = []       # recv, level, message, values
        self._deser, self._stamp_of = deserialize_message, header_stamp_ns
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        for topic, msg_type in self.types.items():
            self.node.create_subscription(msg_type, topic, self._callback(topic), qos,
                                          raw=True)
        self._Float64 = Float64
        self.cmd_pub = self.node.create_publisher(Float64, '/drive/command', COMMAND_QOS)
        self._SetBool = SetBool
        self.enable_client = self.node.create_client(SetBool, '/drive/enable')
        self.speed: Optional[float] = None      # the 10 Hz command; None = silent
        self.commands_sent = 0
        self.node.create_timer(0.1, self._command_tick)
        self.executor = make_executor('events', context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='probe-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from drill_twin.nodes.runtime import spin_until
        try:
            spin_until(self.executor, self._stop.is_set, slice_s=0.2)
        except Exception as exc:  # noqa: BLE001 - report, the main thread decides
            print(f'probe executor stopped: {type(exc).__name__}: {exc}', file=sys.stderr)

    def _callback(self, topic: str):
        log = self.logs[topic]
        recv_add, src_add, stamp_add = log.recv.append, log.src.append, log.stamp.append
        header = topic not in NO_HEADER
        stamp_of = self._stamp_of
        decode = {'/drive/state': self._on_drive, '/rig/performance': self._on_perf,
                  '/twin/performance': self._on_perf,
                  '/diagnostics': self._on_diag}.get(topic)
        clock = time.time_ns

        def callback(msg, info=None):
            if info is None:  # rclpy 7.1's EventsExecutor passes one (msg, info) tuple
                msg, info = msg
            now = clock()
            recv_add(now)
            src_add(info.get('source_timestamp') or now)
            if header:
                stamp_add(stamp_of(msg) or 0)
            if decode is not None:
                decode(topic, now, msg)
        # advertise two arguments, so that rclpy hands over the message info
        callback.__signature__ = _TWO_ARGS
        return callback

    def _on_drive(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        if m.velocity:
            t = m.header.stamp.sec * NS + m.header.stamp.nanosec
            self.drive.append((t, float(m.velocity[0]),
                               float(m.effort[0]) if m.effort else math.nan, now))

    def _on_perf(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        if m.status:
            values = status_values(m.status[0])
            # when the node made the report (the probe may handle it much later under load)
            values['_stamp_ns'] = m.header.stamp.sec * NS + m.header.stamp.nanosec
            self.perf[topic.split('/')[1]].append((now, values))

    def _on_diag(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        for st in m.status:
            if st.name == 'drill_twin/analysis':
                self.diags.append((now, status_level(st), st.message, status_values(st)))

    def _command_tick(self) -> None:
        if self.speed is not None:
            self.publish(self.speed)

    def publish(self, value: float) -> None:
        self.cmd_pub.publish(self._Float64(data=float(value)))
        self.commands_sent += 1

    def enable(self, on: bool = True, timeout: float = 20.0) -> tuple[bool, str]:
        """Call /drive/enable; (success, message), bounded by ``timeout`` s.

        Retried every second: after a SIGKILL the dead server stays in the graph until
        its DDS lease expires, and a request sent before the new server is matched is
        never answered. A refusal naming ``allowed_commanders`` is retried too (a drive
        that just started may not name the operator in its graph yet).
        """
        deadline = time.monotonic() + timeout
        client = self.enable_client
        if not wait_until(client.service_is_ready, timeout):
            return False, 'service /drive/enable not available'
        refused = ''
        while time.monotonic() < deadline:
            fut = client.call_async(self._SetBool.Request(data=on))
            if wait_until(fut.done, min(1.0, max(0.05, deadline - time.monotonic()))):
                r = fut.result()
                if r is not None and not r.success and 'allowed_commanders' in r.message:
                    # a drive that just started may not have the operator's node name in
                    # its graph yet (an unnamed client counts as not allowed): ask again
                    refused = r.message
                    time.sleep(0.5)
                    continue
                return (bool(r.success), r.message) if r is not None else (False, 'no result')
            fut.cancel()
            client.remove_pending_request(fut)
        if refused:
            return False, f'refused for {timeout:g} s: {refused}'
        return False, f'no reply from /drive/enable within {timeout:g} s'

    # -- queries --------------------------------------------------------------------------
    def drive_speed(self) -> Optional[float]:
        return self.drive[-1][1] if self.drive else None

    def wait_speed(self, target: float, tol: float, timeout: float,
                   after_ns: int = 0) -> Optional[int]:
        """Receive time of the first drive state after ``after_ns`` within ``tol``."""
        found: list[int] = []

        def check() -> bool:
            for t, v, _, recv in reversed(self.drive[-50:]):
                if recv < after_ns:
                    break
                if abs(v - target) <= tol:
                    found.append(recv)
                    return True
            return False
        return found[0] if wait_until(check, timeout) else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        try:
            self.executor.shutdown()
        except Exception:  # noqa: BLE001
            pass
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)

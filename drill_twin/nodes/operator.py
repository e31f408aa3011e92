"""The lab operator: enables the drive and plays a speed profile on ``/drive/command``.

What a researcher's experiment script does: wait for the drive, enable it, command the
profile (re-sent at ``command_rate`` so a drive watchdog stays fed), command 0 at the end
and disable. Used by ``drill-twin lab``; usable on its own in tests.

Publishes ``drive/command`` (std_msgs/Float64, rad/s); calls ``drive/enable``
(std_srvs/SetBool).
"""
from __future__ import annotations

import math
import time
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64
from std_srvs.srv import SetBool

from drill_twin.model.profile import SpeedProfile
from drill_twin.nodes.qos import COMMAND_QOS, reliable

#: an unanswered ``drive/enable`` call is dropped and sent again after this long, s: a
#: drive killed less than a DDS lease ago still looks ready, and a call sent to it (or to
#: a restarted drive not matched yet) is never answered
ENABLE_CALL_TIMEOUT = 1.0


class OperatorNode(Node):
    """Enable the drive, then command ``profile`` for ``duration`` s (then 0, disable)."""

    def __init__(self, profile: SpeedProfile, duration: float, command_rate: float = 10.0,
                 **kwargs: Any):
        super().__init__(kwargs.pop('node_name', 'operator'), **kwargs)
        self.profile = profile
        self.duration = float(duration)
        self._pub = self.create_publisher(Float64, 'drive/command', COMMAND_QOS)
        self._enable = self.create_client(SetBool, 'drive/enable')
        self._t0: Optional[float] = None
        self.enabled = False
        self.done = False
        self.commands_sent = 0
        self._pending = None
        self._pending_since = 0.0
        self._timer = self.create_timer(1.0 / command_rate, self._tick)

    def _tick(self) -> None:
        if self.done:
            return
        if not self.enabled:
            if self._pending is None and self._enable.service_is_ready():
                self._pending = self._enable.call_async(SetBool.Request(data=True))
                self._pending_since = time.monotonic()
            elif self._pending is not None and not self._pending.done() and \
                    time.monotonic() - self._pending_since > ENABLE_CALL_TIMEOUT:
                self._pending.cancel()          # unanswered: send it again
                self._enable.remove_pending_request(self._pending)
                self._pending = None
            elif self._pending is not None and self._pending.done():
                result = self._pending.result()
                self._pending = None
                if result is not None and result.success:
                    self.enabled = True
                    self._t0 = time.monotonic()
                    self.get_logger().info('drive enabled; profile started')
                elif result is not None:  # retried every tick (e.g. the drive's allow-list)
                    self.get_logger().warning(f'drive enable refused: {result.message}',
                                              throttle_duration_sec=5.0)
            return
        t = time.monotonic() - self._t0
        if t >= self.duration:
            self.finish()
            return
        self._send(float(self.profile.at(t)))

    def _send(self, value: float) -> None:
        if math.isfinite(value):
            self._pub.publish(Float64(data=value))
            self.commands_sent += 1

    def finish(self) -> None:
        """Command zero and disable the drive (idempotent)."""
        if self.done:
            return
        self.done = True
        self._send(0.0)
        if self._enable.service_is_ready():
            self._enable.call_async(SetBool.Request(data=False))


class PerformanceMonitor(Node):
    """Aggregates ``<prefix>/performance`` diagnostics of the model nodes over a run.

    For each prefix: the real-time factor of every 1 s window (its median and minimum,
    the first window left out as start-up), the worst output latency, and the summed
    overruns and backlog skips.
    """

    def __init__(self, prefixes=('rig', 'twin'), **kwargs: Any):
        super().__init__(kwargs.pop('node_name', 'performance_monitor'), **kwargs)
        self.windows: dict[str, list[dict]] = {p: [] for p in prefixes}
        for prefix in prefixes:
            self.create_subscription(DiagnosticArray, f'{prefix}/performance',
                                     lambda msg, p=prefix: self._on(p, msg), reliable(10))

    def _on(self, prefix: str, msg) -> None:
        for status in msg.status:
            values = {}
            for kv in status.values:
                try:
                    values[kv.key] = float(kv.value)
                except ValueError:
                    pass
            self.windows[prefix].append(values)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for prefix, wins in self.windows.items():
            steady = wins[1:] or wins
            if not steady:
                continue
            rtf = [w.get('real_time_factor', math.nan) for w in steady]
            out[prefix] = {
                'real_time_factor_median': float(np.nanmedian(rtf)),
                'real_time_factor_min': float(np.nanmin(rtf)),
                'latency_worst_ms': 1e3 * max(w.get('latency_worst_s', 0.0) for w in wins),
                # cumulative counters: the last window holds the run's total
                'overruns': max(w.get('overruns', 0.0) for w in wins),
                'backlog_skips': max(w.get('backlog_skips', 0.0) for w in wins),
                'windows': float(len(wins)),
            }
        return out

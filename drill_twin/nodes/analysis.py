"""Live signal analysis of the rig and the twin: filtered streams, PSD, orbit, residuals.

``ros2 run drill_twin analysis [--ros-args -p window:=20.0 -p residual_warn:=0.3]``

The logic (buffers, sample policy, filters, spectra, metrics, status) is
:mod:`drill_twin.analysis.live`; this node converts messages and publishes.
"""
from __future__ import annotations

from dataclasses import replace
import math
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from drill_twin.contract import DRIVE_JOINT, ROTOR_JOINTS
from drill_twin.errors import ConfigError, DrillTwinError
from drill_twin.analysis.live import (AnalysisResult, AnalysisSettings, ERROR, LiveAnalyzer,
                                      OK, PSD_ROWS, settings_specs, WARN)
from drill_twin.contract.stamps import set_stamp
from drill_twin.nodes.qos import STATE_QOS, stream_qos
from drill_twin.nodes.raw import imu_accel, JointValues
from drill_twin.nodes.runtime import run_nodes
from drill_twin.nodes.parameters import NodeParameters

_LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}
#: Subscriptions: BEST_EFFORT is compatible with reliable and best-effort publishers
#: alike (a real DAQ driver may offer sensor-data QoS); a lost sample is bridged by the
#: interpolation and counted as a gap. ~0.5 s of 1 kHz samples of queue.
SENSOR_SUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=500,
                            reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)
STATUS_NAME = 'drill_twin/analysis'


def format_value(value: Any) -> str:
    """KeyValue text of a metric: integers as such, floats with 9 significant digits."""
    if isinstance(value, (str, int)):  # bool included
        return str(value)
    value = float(value)
    return 'nan' if math.isnan(value) else f'{value:.9g}'


class AnalysisNode(Node):
    """Streaming low-pass, PSD, orbit metrics and rig-vs-twin residuals, with a status.

    Subscribes (BEST_EFFORT, depth 500: compatible with any publisher)
    ------------------------------------------------------------------
    rig/accel, twin/accel : sensor_msgs/Imu
        linear_acceleration.x/.y, m/s^2, on ``header.stamp``.
    rig/truth, twin/state : sensor_msgs/JointState
        position of ``rotor_x``/``rotor_y``, m (joints looked up by name).
    drive/state : sensor_msgs/JointState
        velocity of ``top_drive``, rad/s (the synchronous frequency).

    Publishes
    ---------
    analysis/accel_filtered, analysis/twin_accel_filtered : geometry_msgs/Vector3Stamped
        The causally low-passed accelerations (x, y; z = 0), m/s^2, one per accepted
        input sample, same stamp and frame_id as the input. Causal, hence delayed
        (15.9 ms group delay for the default 3rd order 20 Hz at 1 kHz).
    analysis/psd : std_msgs/Float64MultiArray, every ``period``
        Row 0 the frequency (Hz, up to ``psd_max_frequency``), then the Welch PSDs of the
        last ``window`` s, accelerations in (m/s^2)^2/Hz, positions in m^2/Hz (rows
        ``PSD_ROWS``; layout: docs/design.md, "/analysis/psd and /analysis/metrics").
    analysis/metrics : diagnostic_msgs/DiagnosticArray, every ``period``
        One status ``drill_twin/analysis/metrics``: the KeyValues of
        :meth:`drill_twin.analysis.live.LiveAnalyzer.analyse`, unit in the key (list:
        docs/design.md, "/analysis/psd and /analysis/metrics").
    /diagnostics : diagnostic_msgs/DiagnosticArray, every ``period``
        Status ``drill_twin/analysis``: OK, WARN (no data, stale stream, dropped NaN /
        duplicate / out-of-order samples, gaps, a residual above ``residual_warn``,
        different rig/twin accel frames) or ERROR (an analysis failed, e.g. ``cutoff``
        not below half the sample rate), with the reasons and the data-quality counters.

    Parameters
    ----------
    cutoff, order, period, window, residual_warn, sample_rate, psd_max_frequency
        :class:`drill_twin.analysis.live.AnalysisSettings` (units, defaults and ranges in
        each parameter's descriptor); out-of-range values are refused at start-up (exit
        status 2) and by set_parameters.
    """

    def __init__(self, node_name: str = 'analysis', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        extras = settings_specs()
        self.params = NodeParameters(self, sections=(), extras=extras,
                                     on_change=self._on_params)
        self.add_on_set_parameters_callback(self._check_cutoff)
        self.settings = AnalysisSettings(**{k: self.params[k] for k in extras})
        topics = {'rig_accel': 'rig/accel', 'twin_accel': 'twin/accel', 'truth': 'rig/truth',
                  'twin_state': 'twin/state', 'drive': 'drive/state'}
        self.core = LiveAnalyzer(self.settings, labels={
            k: self.resolve_topic_name(v) for k, v in topics.items()})
        self._frames: dict[str, str] = {}
        #: the last stamp per stream, for a payload too short to carry its own
        self._last_stamp: dict[str, int] = {}

        # the filtered streams come at the accelerometer's rate, in bursts of a block:
        # the history of every per-sample stream (2 s at the shipped 1 kHz), so a recorder
        # stalled for 0.5-0.7 s still gets them resent (with 500, fault case b lost some)
        out_qos = stream_qos(1000.0)
        self._filtered_pubs = {
            'rig_accel': self.create_publisher(Vector3Stamped, 'analysis/accel_filtered',
                                               out_qos),
            'twin_accel': self.create_publisher(Vector3Stamped,
                                                'analysis/twin_accel_filtered', out_qos)}
        self._psd_pub = self.create_publisher(Float64MultiArray, 'analysis/psd', STATE_QOS)
        self._metrics_pub = self.create_publisher(DiagnosticArray, 'analysis/metrics',
                                                  STATE_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', STATE_QOS)
        self._vec = Vector3Stamped()
        for name in ('rig_accel', 'twin_accel'):
            self.create_subscription(Imu, topics[name], self._accel_cb(name), SENSOR_SUB_QOS,
                                     raw=True)
        for name in ('truth', 'twin_state'):
            self.create_subscription(JointState, topics[name], self._position_cb(name),
                                     SENSOR_SUB_QOS, raw=True)
        self._drive_speed = JointValues((DRIVE_JOINT,), 'velocity')
        self.create_subscription(JointState, topics['drive'], self._on_drive, SENSOR_SUB_QOS,
                                 raw=True)
        self._timer = self.create_timer(self.settings.period, self.tick)
        self.last_result: AnalysisResult | None = None
        self.get_logger().info(
            f'low-pass: Butterworth order {self.settings.order} at {self.settings.cutoff:g} '
            f'Hz; PSD and metrics every {self.settings.period:g} s over the last '
            f'{self.settings.window:g} s')

    def _check_cutoff(self, params: list) -> SetParametersResult:
        """Refuse a cut-off at or above half the measured sample rate."""
        fs = self.core.stream_rate()
        for p in params:
            if p.name == 'cutoff' and fs is not None:
                try:
                    replace(self.settings, cutoff=p.value).check_rate(fs, 'the accel streams')
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_params(self, changed: dict[str, Any]) -> None:
        self.settings = replace(self.settings, **changed)
        self.core.reconfigure(self.settings)
        if 'period' in changed:
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(self.settings.period, self.tick)

    # The 1 kHz streams are taken raw and read at their CDR offsets (drill_twin.nodes.raw):
    # a deserialised Imu costs ~18 us per message, its fields read raw 0.6 us.
    def _accel_cb(self, name: str):
        pub = self._filtered_pubs[name]
        add = self.core.add_accel
        vec = self._vec
        frames: dict[bytes, str] = {}

        def callback(data: bytes) -> None:
            fields = imu_accel(data)
            if fields is None:      # too short to hold the fields: a non-finite sample
                t_ns, raw_frame, ax, ay = self._last_stamp.get(name, 0), b'', math.nan, math.nan
            else:
                t_ns, raw_frame, ax, ay = fields[:4]
                self._last_stamp[name] = t_ns
            frame = frames.get(raw_frame)
            if frame is None:
                if len(frames) > 8:     # a stream whose frame keeps changing
                    frames.clear()
                frame = frames[raw_frame] = raw_frame.decode('utf-8', 'replace')
            self._frames[name] = frame
            out = add(name, t_ns, ax, ay)
            if out:
                vec.header.frame_id = frame
                for t_ns, y in out:
                    set_stamp(vec.header.stamp, t_ns)
                    vec.vector.x = float(y[0])
                    vec.vector.y = float(y[1])
                    pub.publish(vec)
        return callback

    def _position_cb(self, name: str):
        add = self.core.add_position
        read = JointValues(ROTOR_JOINTS[:2], 'position')

        def callback(data: bytes) -> None:
            fields = read(data)
            if fields is None:      # malformed: counted as a non-finite sample
                fields = self._last_stamp.get(name, 0), (math.nan, math.nan)
            t_ns, (x, y) = fields
            self._last_stamp[name] = t_ns
            add(name, t_ns, x, y)
        return callback

    def _on_drive(self, data: bytes) -> None:
        fields = self._drive_speed(data)
        if fields is not None:
            self.core.add_drive_speed(fields[0], fields[1][0])

    def tick(self) -> AnalysisResult:
        """Analyse the window and publish PSD, metrics and status; returns the result."""
        try:
            result = self.core.analyse()
        except DrillTwinError as exc:  # never kill the executor
            result = AnalysisResult(np.empty(0), {}, {}, ERROR, [f'analysis failed: {exc}'])
        frames = {self._frames.get('rig_accel'), self._frames.get('twin_accel')}
        if len(frames) == 2 and None not in frames:
            result.messages.append(
                f'rig and twin accelerations are in different frames ({", ".join(frames)}): '
                'the accel residual compares unlike quantities')
            result.level = max(result.level, WARN)
        self.last_result = result
        now = self.get_clock().now().to_msg()
        if result.frequency_hz.size:
            self._psd_pub.publish(psd_message(result))
        metrics = DiagnosticArray()
        metrics.header.stamp = now
        metrics.status.append(_status(f'{STATUS_NAME}/metrics', result, result.metrics))
        self._metrics_pub.publish(metrics)
        counters = {k: v for k, v in result.metrics.items() if isinstance(v, int)
                    or k.endswith(('_residual_relative', '_rate_hz'))}
        diag = DiagnosticArray()
        diag.header.stamp = now
        diag.status.append(_status(STATUS_NAME, result, counters))
        self._diag_pub.publish(diag)
        return result


def _status(name: str, result: AnalysisResult, values: dict) -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = _LEVELS[result.level]
    st.name = name
    st.hardware_id = 'drill_twin'
    st.message = result.summary
    st.values = [KeyValue(key=k, value=format_value(v)) for k, v in values.items()]
    return st


def psd_message(result: AnalysisResult) -> Float64MultiArray:
    """The PSD matrix of ``result`` as a labelled row-major Float64MultiArray."""
    mat = result.psd_matrix()
    rows, bins = mat.shape
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=','.join(PSD_ROWS), size=rows, stride=rows * bins),
        MultiArrayDimension(label='bins', size=bins, stride=bins)]
    msg.data = mat.ravel().tolist()
    return msg


def main(args: list[str] | None = None) -> int:
    """``analysis`` executable."""
    return run_nodes([AnalysisNode], args, prog='analysis')


if __name__ == '__main__':
    raise SystemExit(main())

"""Virtual DAQ: accelerometer and strain-gauge nodes reading the rig's sample bus.

A real DAQ driver would replace these two nodes and publish the same topics.

``ros2 run drill_twin accelerometer`` / ``ros2 run drill_twin strain_gauge``
"""
from __future__ import annotations

from typing import Any

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from drill_twin.contract import accel_covariance
from drill_twin.model.rotor import Outputs
from drill_twin.model.sensors import Accelerometer, StrainGauge
from drill_twin.nodes.messages import TopicWriter, parse_samples
from drill_twin.nodes.parameters import NodeParameters
from drill_twin.nodes.qos import STATE_QOS, stream_qos
from drill_twin.nodes.runtime import run_nodes


class _DaqNode(Node):
    """Subscribe /rig/samples, run a sensor model, publish one message per sample."""

    def __init__(self, name: str, **kwargs: Any):
        super().__init__(name, **kwargs)
        self.params = NodeParameters(self, sections=('sensors',), on_change=self._on_params)
        self.cfg = self.params.config()
        self.sensor = self.make_sensor()
        self.published = 0
        self.bad_blocks = 0
        self._rate_checked = False
        self.create_subscription(Float64MultiArray, 'rig/samples', self._on_samples, STATE_QOS)

    def make_sensor(self):
        raise NotImplementedError

    def _on_params(self, changed: dict[str, Any]) -> None:
        self.cfg = self.params.config()
        if 'sensors.seed' in changed:
            self.sensor = self.make_sensor()  # a new seed restarts the noise stream
        else:
            self.sensor.cfg = self.cfg.sensors  # keeps the noise stream going
            if hasattr(self.sensor, 'frame'):
                self.sensor.frame = self.cfg.sensors.accel_frame
        self.get_logger().info(f'parameters updated: {changed}')

    def _on_samples(self, msg: Float64MultiArray) -> None:
        try:
            out = parse_samples(msg)
        except ValueError as exc:
            self.bad_blocks += 1
            self.get_logger().error(str(exc), throttle_duration_sec=5.0)
            return
        if not len(out):
            return
        if not self._rate_checked and len(out) > 1:
            self._rate_checked = True
            rate = 1e9 / float(np.median(np.diff(out.t_ns)))
            if abs(rate - self.cfg.sensors.rate) > 1e-3 * self.cfg.sensors.rate:
                self.get_logger().warning(
                    f'/rig/samples arrive at {rate:g} Hz but sensors.rate = '
                    f'{self.cfg.sensors.rate:g} Hz: publishing one message per rig sample')
        self.published += self.publish_block(out)

    def publish_block(self, out: Outputs) -> int:
        raise NotImplementedError


class AccelerometerNode(_DaqNode):
    """Two-axis chuck accelerometer (:class:`~drill_twin.model.sensors.Accelerometer`).

    Subscribes
    ----------
    rig/samples : std_msgs/Float64MultiArray (the rig's sample bus)

    Publishes
    ---------
    rig/accel : sensor_msgs/Imu, one per DAQ sample, stamp = sample time
        linear_acceleration x, y in m/s^2 in frame ``sensors.accel_frame`` ('stator' or
        'chuck'); orientation and angular velocity not measured (covariance[0] = -1);
        linear_acceleration_covariance diag = sensor variance (noise^2 + resolution^2/12)
        for x and y; z is not measured: z = 0 with variance 1e9 (m/s^2)^2
        (``contract.accel_covariance``), so a filter fusing it ignores it.

    Parameters
    ----------
    sensors.* : rate (Hz, expected DAQ rate), seed, accel_frame, accel_noise (m/s^2),
        accel_bias (m/s^2), accel_resolution (m/s^2), torque_* (unused here).
    """

    def __init__(self, **kwargs: Any):
        super().__init__('accelerometer', **kwargs)
        self._writer = TopicWriter(self, '/rig/accel', stream_qos(self.cfg.sensors.rate),
                                   ('ax', 'ay'))
        self.get_logger().info(f'accelerometer at {self.cfg.sensors.rate:g} Hz: rig/samples '
                               '-> /rig/accel')

    def make_sensor(self) -> Accelerometer:
        return Accelerometer(self.cfg.sensors)

    def publish_block(self, out: Outputs) -> int:
        self._writer.set_fields(self.cfg.sensors.accel_frame, linear_acceleration_covariance=(
            list(accel_covariance(self.sensor.variance))))
        return self._writer.publish(out.t_ns, self.sensor.sample(out))


class StrainGaugeNode(_DaqNode):
    """Shaft torque strain gauge (:class:`~drill_twin.model.sensors.StrainGauge`).

    Subscribes
    ----------
    rig/samples : std_msgs/Float64MultiArray

    Publishes
    ---------
    rig/torque : geometry_msgs/WrenchStamped, one per DAQ sample, stamp = sample time
        torque.z = K*Theta + C*Theta_dot plus noise, in N*m; frame 'shaft'; other fields 0.

    Parameters
    ----------
    sensors.* : rate, seed, torque_noise (N*m), torque_resolution (N*m); accel_* unused.
    """

    def __init__(self, **kwargs: Any):
        super().__init__('strain_gauge', **kwargs)
        self._writer = TopicWriter(self, '/rig/torque', stream_qos(self.cfg.sensors.rate),
                                   ('tz',))
        self.get_logger().info(f'strain gauge at {self.cfg.sensors.rate:g} Hz: rig/samples '
                               '-> /rig/torque')

    def make_sensor(self) -> StrainGauge:
        return StrainGauge(self.cfg.sensors)

    def publish_block(self, out: Outputs) -> int:
        return self._writer.publish(out.t_ns, self.sensor.sample(out)[:, None])


def main_accelerometer(args: list[str] | None = None) -> int:
    """``accelerometer`` executable."""
    return run_nodes([AccelerometerNode], args, prog='accelerometer')


def main_strain_gauge(args: list[str] | None = None) -> int:
    """``strain_gauge`` executable."""
    return run_nodes([StrainGaugeNode], args, prog='strain_gauge')

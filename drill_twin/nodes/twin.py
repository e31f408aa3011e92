"""The real-time digital twin: the same model as the rig, following the measured drive.

``ros2 run drill_twin twin [--ros-args --params-file twin.yaml -p publish_rate:=100.0]``
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from drill_twin.config import param_metadata
from drill_twin.contract.messages import model_block, model_columns
from drill_twin.model.rotor import Outputs
from drill_twin.model.sensors import true_acceleration
from drill_twin.nodes.model_node import ModelNode
from drill_twin.nodes.messages import TopicWriter
from drill_twin.nodes.qos import stream_qos
from drill_twin.nodes.runtime import run_nodes

#: twin topics written from the model outputs (``Column.source`` in the contract)
MODEL_TOPICS = ('/twin/state', '/twin/mud_force', '/twin/contact_force')
#: the lowest non-zero twin publish rate, Hz
MIN_PUBLISH_RATE = 0.01


def decimation_problem(publish_rate: float, rate: float) -> str | None:
    """None if ``publish_rate`` is 0 or ``rate``/N for a whole N, else the refusal reason.

    A rate the decimation cannot produce is refused rather than rounded, so the parameter
    always says what the node does.
    """
    if publish_rate == 0.0:
        return None
    if publish_rate < MIN_PUBLISH_RATE or publish_rate > rate:
        return (f'publish_rate = {publish_rate!r} is out of range: allowed 0 (the DAQ rate) '
                f'or [{MIN_PUBLISH_RATE:g}, {rate:g}] Hz (at most sensors.rate)')
    ratio = rate / publish_rate
    every = max(1, round(ratio))
    if abs(rate / every - publish_rate) > 1e-6 * publish_rate:
        lo, hi = rate / math.ceil(ratio), rate / max(1, math.floor(ratio))
        return (f'publish_rate = {publish_rate!r} is invalid: the twin decimates the '
                f'{rate:g} Hz samples, so it must be sensors.rate/N (nearest: {lo:g} or '
                f'{hi:g} Hz) or 0')
    return None


class TwinNode(ModelNode):
    """Real-time twin of the rig: predicts rotor motion, accelerometer reading and forces.

    Same model, same parameter set and same drive following as :class:`RigNode` (so the
    prediction equals the rig's truth when the parameters agree); kernels are compiled
    (or loaded from the numba cache) in the constructor, before the first tick.

    Subscribes
    ----------
    drive/state : sensor_msgs/JointState

    Publishes
    ---------
    (at ``publish_rate``; stamps = sample times)

    twin/state : sensor_msgs/JointState
        Same joints and units as ``/rig/truth``.
    twin/accel : sensor_msgs/Imu
        What the accelerometer should read, noise-free, in ``sensors.accel_frame``
        ('stator' or 'chuck'); orientation and angular velocity unused (covariance[0] =
        -1); linear_acceleration_covariance x-y 0 (a noise-free prediction), z = 0 with
        variance 1e9 (not measured), as ``contract.accel_covariance``.
    twin/mud_force : geometry_msgs/WrenchStamped
        Muszynska mud force, force.x/.y in N, frame 'stator'.
    twin/contact_force : geometry_msgs/WrenchStamped
        Stator contact force, force.x/.y in N; torque.z = friction torque on the rotor N*m.
    twin/performance : diagnostic_msgs/DiagnosticArray, 1 Hz
        Level ERROR after a divergence, WARN on a stale drive, dropped drive samples,
        backlog skips or falling behind; the values of :meth:`ModelNode.performance`.
    Services: twin/reset (std_srvs/Trigger) restarts the model at the current drive state.

    Parameters
    ----------
    as for the rig, and ``publish_rate`` (Hz, 0 = the DAQ rate ``sensors.rate``): every
    N-th sample is published; a rate that is not ``sensors.rate``/N is refused, not rounded.
    """

    prefix = 'twin'

    def __init__(self, **kwargs: Any):
        # 0 stands for the DAQ rate: a default cannot depend on another parameter
        super().__init__('twin', extras={'publish_rate': (0.0, param_metadata(
            'Hz', 0.0, 20000.0,
            desc='twin output rate (0: the DAQ rate sensors.rate); decimates the samples'))},
            **kwargs)
        qos = stream_qos(self.rate)
        self._writers = {t: TopicWriter(self, t, qos, model_columns(t)) for t in MODEL_TOPICS}
        self._accel = TopicWriter(self, '/twin/accel', qos, ('ax', 'ay'))
        self._set_decimation()
        self.published = 0
        self.get_logger().info(
            f'twin at {self.rate:g} Hz ({self.model.nsub} RK4 steps/sample), publishing at '
            f'{self.rate / self._every:g} Hz; following /drive/state')

    def _check_params(self, values: Mapping[str, Any]) -> str | None:
        reason = super()._check_params(values)
        if reason:
            return reason
        return decimation_problem(values['publish_rate'], values['sensors.rate'])

    def _set_decimation(self) -> None:
        rate = self.params['publish_rate'] or self.rate
        self._every = max(1, int(round(self.rate / rate)))  # exact: _check_params

    def _on_params(self, changed: dict[str, Any]) -> None:
        super()._on_params(changed)
        if 'publish_rate' in changed:
            self._set_decimation()

    def publish_block(self, times_ns: np.ndarray, out: Outputs) -> None:
        k_first = self._k - len(out) + 1           # epoch sample index of row 0
        first = (-k_first) % self._every            # first row with index % every == 0
        if first >= len(out):
            return
        rows = slice(first, None, self._every)
        t_ns = times_ns[rows]
        for topic, writer in self._writers.items():
            writer.publish(t_ns, model_block(topic, out)[rows])
        self.published += len(t_ns)
        frame = self.cfg.sensors.accel_frame
        self._accel.set_fields(frame)
        self._accel.publish(t_ns, true_acceleration(out, frame)[rows])


def main(args: list[str] | None = None) -> int:
    """``twin`` executable."""
    return run_nodes([TwinNode], args, prog='twin')


if __name__ == '__main__':
    raise SystemExit(main())

"""The virtual apparatus: the Jeffcott-rotor model driven by the measured drive motion.

``ros2 run drill_twin rig [--ros-args --params-file rig.yaml -p mud.enabled:=false]``
"""
from __future__ import annotations

from typing import Any

import numpy as np
from std_msgs.msg import Float64MultiArray

from drill_twin.contract.messages import model_block, model_columns
from drill_twin.model.rotor import Outputs
from drill_twin.nodes.model_node import ModelNode
from drill_twin.nodes.messages import TopicWriter, samples_message
from drill_twin.nodes.qos import STATE_QOS, stream_qos
from drill_twin.nodes.runtime import run_nodes


class RigNode(ModelNode):
    """Virtual drill-string rig: the model forced by the measured drive motion.

    Integrates the modified Jeffcott rotor at ``sensors.rate`` in prescribed-drive mode,
    the drive speed taken from ``/drive/state`` (see :mod:`drill_twin.nodes.model_node`
    for pacing, drive timeout and backlog handling).

    Subscribes
    ----------
    drive/state : sensor_msgs/JointState
        ``top_drive`` angle and speed; the rig follows them.

    Publishes
    ---------
    rig/truth : sensor_msgs/JointState, one per sample, stamp = sample time
        ``rotor_x``, ``rotor_y``, ``rotor_twist``: position m, m, rad (twist = beta - phi);
        velocity m/s, m/s, rad/s; effort = stator contact force x, y (N) and shaft torque
        K*Theta + C*Theta_dot (N*m, what the drive reports as effort).
    rig/samples : std_msgs/Float64MultiArray, one per tick (internal DAQ bus)
        Every sample time and model output of the tick (layout:
        :mod:`drill_twin.contract.samples`). The sensor nodes and the drive (for its
        effort) consume it.
    rig/performance : diagnostic_msgs/DiagnosticArray, 1 Hz
        As ``twin/performance`` (levels, counters; drive-stream, catch-up and divergence
        policies: :mod:`drill_twin.nodes.model_node`).
    Services: rig/reset (std_srvs/Trigger) restarts the model from its initial state.

    Parameters
    ----------
    every key of ``config/defaults.yaml`` (``sensors.rate`` read-only; ``drive.*`` unused),
    ``tick_rate`` (Hz, read-only), ``drive_timeout`` and ``max_backlog`` (s): see
    :mod:`drill_twin.nodes.model_node`; each descriptor gives unit, default and range.
    """

    prefix = 'rig'

    def __init__(self, **kwargs: Any):
        super().__init__('rig', **kwargs)
        self._truth = TopicWriter(self, '/rig/truth', stream_qos(self.rate),
                                  model_columns('/rig/truth'))
        self._samples_pub = self.create_publisher(Float64MultiArray, 'rig/samples', STATE_QOS)
        self._samples_msg = Float64MultiArray()
        self.published = 0
        self.get_logger().info(
            f'rig at {self.rate:g} Hz, {self.model.nsub} RK4 steps/sample, '
            f'tick {self.params["tick_rate"]:g} Hz; following /drive/state')

    def publish_block(self, times_ns: np.ndarray, out: Outputs) -> None:
        self._samples_pub.publish(samples_message(times_ns, out, self._samples_msg))
        self.published += self._truth.publish(times_ns, model_block('/rig/truth', out))


def main(args: list[str] | None = None) -> int:
    """``rig`` executable."""
    return run_nodes([RigNode], args, prog='rig')


if __name__ == '__main__':
    raise SystemExit(main())

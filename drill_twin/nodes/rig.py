"""The virtual apparatus: the Jeffcott-rotor model driven by the measured drive motion.

``ros2 run drill_twin rig [--ros-args --params-file rig.yaml -p mud.enabled:=false]``
"""
from __future__ import annotations

import array
from typing import Any

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from drill_twin.contract import ROTOR_JOINTS, STATOR_FRAME
from drill_twin.model.rotor import Outputs
from drill_twin.model.physics import OUT_NAMES
from drill_twin.nodes._common import STATE_QOS, split_stamps, stream_qos
from drill_twin.nodes.model_node import ModelNode
from drill_twin.nodes.runtime import run_nodes

#: column labels of /rig/samples (dim[1].label, comma-separated)
SAMPLE_COLUMNS = ('t_sec', 't_nsec') + OUT_NAMES
SAMPLE_LABEL = ','.join(SAMPLE_COLUMNS)


def samples_message(times_ns: np.ndarray, out: Outputs, msg: Float64MultiArray | None = None
                    ) -> Float64MultiArray:
    """One /rig/samples message: rows = samples, columns = ``SAMPLE_COLUMNS``."""
    n = len(out)
    t = np.asarray(times_ns, dtype=np.int64)
    block = np.empty((n, len(SAMPLE_COLUMNS)))
    block[:, 0] = t // 1_000_000_000
    block[:, 1] = t % 1_000_000_000
    block[:, 2:] = out.data
    msg = msg or Float64MultiArray()
    cols = len(SAMPLE_COLUMNS)
    msg.layout.dim = [MultiArrayDimension(label='samples', size=n, stride=n * cols),
                      MultiArrayDimension(label=SAMPLE_LABEL, size=cols, stride=cols)]
    msg.layout.data_offset = 0
    msg.data = array.array('d', block.tobytes())
    return msg


def parse_samples(msg: Float64MultiArray) -> Outputs:
    """/rig/samples -> :class:`Outputs` (raises ValueError on an unexpected layout)."""
    dims = msg.layout.dim
    if len(dims) != 2:
        raise ValueError(f'/rig/samples layout has {len(dims)} dimensions, expected 2')
    n, cols = dims[0].size, dims[1].size
    labels = dims[1].label.split(',')
    data = np.frombuffer(msg.data, dtype=np.float64) if isinstance(msg.data, array.array) \
        else np.asarray(msg.data, dtype=np.float64)
    block = data[msg.layout.data_offset:msg.layout.data_offset + n * cols].reshape(n, cols)
    if tuple(labels) == SAMPLE_COLUMNS:
        body = block[:, 2:]
    else:
        try:
            idx = [labels.index(c) for c in SAMPLE_COLUMNS]
        except ValueError:
            raise ValueError(f'/rig/samples columns {labels} lack some of {SAMPLE_COLUMNS}'
                             ) from None
        block = block[:, idx]
        body = block[:, 2:]
    t_ns = block[:, 0].astype(np.int64) * 1_000_000_000 + block[:, 1].astype(np.int64)
    return Outputs(t_ns, np.ascontiguousarray(body))


def publish_rotor_states(pub, msg: JointState, times_ns: np.ndarray, out: Outputs,
                         every: int = 1, first: int = 0) -> int:
    """Publish rotor JointStates (``ROTOR_JOINTS``) for rows ``first::every``; returns count."""
    rows = slice(first, None, every)
    cols = np.column_stack([out.x, out.y, out.twist, out.xdot, out.ydot, out.twist_rate,
                            out.contact_fx, out.contact_fy, out.shaft_torque])[rows].tolist()
    secs, nsecs = split_stamps(np.asarray(times_ns)[rows])
    stamp = msg.header.stamp
    for sec, nsec, r in zip(secs, nsecs, cols):
        stamp.sec = sec
        stamp.nanosec = nsec
        msg.position = r[0:3]
        msg.velocity = r[3:6]
        msg.effort = r[6:9]
        pub.publish(msg)
    return len(cols)


def rotor_state_message() -> JointState:
    msg = JointState()
    msg.header.frame_id = STATOR_FRAME
    msg.name = list(ROTOR_JOINTS)
    return msg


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
        dims [samples, columns]; ``dim[1].label`` lists the columns, comma-separated:
        ``t_sec, t_nsec`` (sample time split into integer seconds and nanoseconds since the
        epoch, exact in float64) then every model output of ``physics.OUT_NAMES`` in SI
        units. The sensor nodes and the drive (for its effort) consume it.
    rig/performance : diagnostic_msgs/DiagnosticArray, 1 Hz
        As ``twin/performance`` (levels, counters; drive-stream, catch-up and divergence
        policies: :mod:`drill_twin.nodes.model_node`).
    Services: rig/reset (std_srvs/Trigger) restarts the model from its initial state.

    Parameters
    ----------
    every key of ``config/defaults.yaml`` (``rotor.*``, ``mud.*``, ``solver.dt``, ...)
        validated like the YAML; ``sensors.rate`` (the DAQ rate) is read-only; ``drive.*``
        is unused (the drive is prescribed). Updates apply from the next tick; a
        ``solver.dt`` beyond the real-time budget and run-time ``use_sim_time`` changes
        are refused.
    tick_rate : float, Hz (default 50; read-only)
        Blocks of ``sensors.rate / tick_rate`` samples (20 at 1 kHz).
    drive_timeout : float, s (default 0.5)
    max_backlog : float, s (default 1.0)
    """

    prefix = 'rig'

    def __init__(self, **kwargs: Any):
        super().__init__('rig', **kwargs)
        self._truth_pub = self.create_publisher(JointState, 'rig/truth', stream_qos(self.rate))
        self._samples_pub = self.create_publisher(Float64MultiArray, 'rig/samples', STATE_QOS)
        self._truth_msg = rotor_state_message()
        self._samples_msg = Float64MultiArray()
        self.published = 0
        self.get_logger().info(
            f'rig at {self.rate:g} Hz, {self.model.nsub} RK4 steps/sample, '
            f'tick {self.params["tick_rate"]:g} Hz; following /drive/state')

    def publish_block(self, times_ns: np.ndarray, out: Outputs) -> None:
        self._samples_pub.publish(samples_message(times_ns, out, self._samples_msg))
        self.published += publish_rotor_states(self._truth_pub, self._truth_msg, times_ns, out)


def main(args: list[str] | None = None) -> int:
    """``rig`` executable."""
    return run_nodes([RigNode], args, prog='rig')


if __name__ == '__main__':
    raise SystemExit(main())

"""The real-time digital twin: the rig's model following the measured drive, assimilating
the accelerometer and the strain gauge (docs/design.md, "Estimation").

``ros2 run drill_twin twin [--ros-args --params-file twin.yaml -p publish_rate:=100.0]``
(``-p estimator.enabled:=false``: open-loop prediction).
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import Imu

from drill_twin.config import param_metadata
from drill_twin.contract.messages import model_block, model_columns
from drill_twin.contract.stamps import set_stamp
from drill_twin.contract.units import NS_PER_S
from drill_twin.model.estimator import FAILED, INNOVATION_NAMES, OK, Estimator
from drill_twin.model.rotor import Outputs
from drill_twin.model.sensors import reading_variance, true_acceleration
from drill_twin.nodes.model_node import ModelNode
from drill_twin.nodes.messages import TopicWriter
from drill_twin.nodes.qos import reliable, stream_qos
from drill_twin.nodes.raw import imu_accel, wrench_torque_z
from drill_twin.nodes.runtime import run_nodes

#: twin topics written from the model outputs (``Column.source`` in the contract)
MODEL_TOPICS = ('/twin/state', '/twin/mud_force', '/twin/contact_force')
#: the lowest non-zero twin publish rate, Hz
MIN_PUBLISH_RATE = 0.01
#: why a /rig/accel or /rig/torque message is refused (counted in /twin/performance)
MEASUREMENT_DROPS = ('nan', 'duplicate', 'late', 'off_grid', 'wrong_frame')
#: a skipped backlog up to this long (s) is predicted through (no output), a longer one
#: resets the rotor state (the parameter estimates are kept)
MAX_PREDICT_GAP = 5.0
#: a change of these keys restarts the filter from its (new) prior
PRIOR_SECTIONS = ('estimator.', 'unbalance.', 'mud.', 'shaft.')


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
    """Real-time twin of the rig: estimates rotor motion, forces and parameters.

    Same model, same parameter set and same drive following as :class:`RigNode`. With
    ``estimator.enabled`` (default) a cubature Kalman filter
    (:class:`~drill_twin.model.estimator.Estimator`) corrects the state and tracks m*e, its
    phase, D and k_l from ``/rig/accel`` and ``/rig/torque``, waiting at most
    ``estimator.measurement_timeout`` for them (then predicting without). Without it the
    twin is the open-loop prediction. Kernels are compiled (or loaded from the numba cache)
    in the constructor, before the first tick.

    Subscribes
    ----------
    drive/state : sensor_msgs/JointState
    rig/accel : sensor_msgs/Imu (x, y and their variances from the covariance diagonal)
    rig/torque : geometry_msgs/WrenchStamped (torque.z; variance from ``sensors.torque_*``)
        Refused (counted): NaN, a duplicate or an already filtered sample, a stamp off the
        sample grid, an accelerometer frame other than ``sensors.accel_frame``.

    Publishes
    ---------
    (at ``publish_rate``; stamps = sample times)

    twin/state : sensor_msgs/JointState
        Same joints and units as ``/rig/truth``: the estimate (the prediction when open loop).
    twin/accel : sensor_msgs/Imu
        What the accelerometer should read, noise-free, in ``sensors.accel_frame``
        ('stator' or 'chuck'); orientation and angular velocity unused (covariance[0] =
        -1); linear_acceleration_covariance x-y 0 (a noise-free prediction), z = 0 with
        variance 1e9 (not measured), as ``contract.accel_covariance``.
    twin/mud_force : geometry_msgs/WrenchStamped
        Muszynska mud force, force.x/.y in N, frame 'stator'.
    twin/contact_force : geometry_msgs/WrenchStamped
        Stator contact force, force.x/.y in N; torque.z = friction torque on the rotor N*m.
    twin/innovation : sensor_msgs/JointState (assimilating only)
        Innovations, their std, NIS, dof and gated flag (contract table).
    twin/parameters : diagnostic_msgs/DiagnosticArray, 1 Hz (assimilating only)
        Per estimated parameter ``P``: keys P, P.std, P.unit, P.prior, P.prior_std,
        P.informed; stamp = sample time of the estimate.
    twin/performance : diagnostic_msgs/DiagnosticArray, 1 Hz
        Level ERROR after a divergence, WARN on a stale drive, dropped drive samples,
        backlog skips, falling behind or a filter reset; the values of :meth:`performance`.
    Services: twin/reset (std_srvs/Trigger) restarts the model (and the filter, from its
    prior) at the current drive state.

    Parameters
    ----------
    as for the rig (``estimator.*`` included), and ``publish_rate`` (Hz, 0 = the DAQ rate
    ``sensors.rate``): every N-th sample is published; a rate that is not
    ``sensors.rate``/N is refused, not rounded.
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
        self._innovation = TopicWriter(self, '/twin/innovation', qos, INNOVATION_NAMES)
        self._params_pub = self.create_publisher(DiagnosticArray, 'twin/parameters',
                                                 reliable(10))
        self.estimator = Estimator(self.cfg, self.rate)
        self._innov = np.empty((0, len(INNOVATION_NAMES)))
        self._meas: dict[int, list[float]] = {}
        self._meas_latest = [None, None]        # (index, arrival ns) per stream
        self._tick_ns = self._created_ns        # node time of the latest tick
        #: the sample period in ns if it is whole (the fast path of _measurement_index)
        self._period_ns = int(self._period) if self._period.denominator == 1 else 0
        self.meas_dropped = dict.fromkeys(MEASUREMENT_DROPS, 0)
        self._filter_s = 0.0
        self._window_resets = 0
        self._nis = [0.0, 0.0]                 # NIS and dof sums of the window
        self._filtered_k = 0                   # epoch index the filter state belongs to
        self._accel_frame = self.cfg.sensors.accel_frame.encode()
        self.create_subscription(Imu, 'rig/accel', self._on_accel, qos, raw=True)
        self.create_subscription(WrenchStamped, 'rig/torque', self._on_torque, qos, raw=True)
        self.create_timer(1.0, self._publish_parameters)
        self._set_decimation()
        self.published = 0
        mode = ('assimilating /rig/accel and /rig/torque' if self.assimilating
                else 'open loop')
        self.get_logger().info(
            f'twin at {self.rate:g} Hz ({self.model.nsub} RK4 steps/sample), publishing at '
            f'{self.rate / self._every:g} Hz; following /drive/state, {mode}')

    @property
    def assimilating(self) -> bool:
        """True when the filter runs (``estimator.enabled``)."""
        return bool(self.cfg.estimator.enabled)

    @property
    def drive_speed(self) -> float:
        return float(self.estimator.drive[1]) if self.assimilating else self.model.drive_speed

    def _check_params(self, values: Mapping[str, Any]) -> str | None:
        reason = super()._check_params(values)
        if reason:
            return reason
        if values['estimator.enabled'] and not values['unbalance.mass'] > 0.0:
            # the filter estimates m*e with m fixed (its states divide by m)
            return (f"unbalance.mass = {values['unbalance.mass']!r} is out of range while "
                    'estimator.enabled is true: allowed range (0, inf) kg (the filter '
                    'estimates m*e with m fixed; set estimator.enabled false first)')
        return decimation_problem(values['publish_rate'], values['sensors.rate'])

    def _set_decimation(self) -> None:
        rate = self.params['publish_rate'] or self.rate
        self._every = max(1, int(round(self.rate / rate)))  # exact: _check_params

    def _on_params(self, changed: dict[str, Any]) -> None:
        was = self.assimilating
        super()._on_params(changed)
        self._accel_frame = self.cfg.sensors.accel_frame.encode()
        self.estimator.configure(self.cfg)
        if self.assimilating != was:
            self._started = False  # restart in the new mode at the drive state
        elif any(k.startswith(PRIOR_SECTIONS) for k in changed):
            self.estimator.reset(*self.estimator.drive)  # the new values are the prior
        if 'publish_rate' in changed:
            self._set_decimation()

    # -- measurements
    def tick(self) -> None:
        # the measurements that arrive until the next tick take this as their arrival time
        # (a lower bound: the timeout may end up to one tick early) -- a clock read per
        # message cost more than the rest of the callback
        self._tick_ns = self.get_clock().now().nanoseconds
        super().tick()

    def _measurement_index(self, t_ns: int, stream: int) -> int | None:
        p = self._period_ns
        if p:            # a whole number of ns (1 kHz): integer arithmetic, as exact
            k = (t_ns + p // 2) // p
            off = 4 * abs(t_ns - k * p) > p
        else:
            k = self.sample_index(t_ns + int(self._period / 2))
            off = abs(t_ns - self.sample_time(k)) > self._period / 4
        if off:
            return self._drop_measurement('off_grid')
        latest = self._meas_latest[stream]
        if latest is None or k > latest[0]:  # before the late check: the horizon waits
            self._meas_latest[stream] = (k, self._tick_ns)
        if self._started and k <= self._k:
            return self._drop_measurement('late')
        return k

    def _drop_measurement(self, reason: str) -> None:
        self.meas_dropped[reason] += 1
        self.get_logger().warning(
            f'measurement dropped ({reason}); {sum(self.meas_dropped.values())} so far',
            throttle_duration_sec=5.0)
        return None

    def _row(self, k: int, column: int) -> list[float] | None:
        """The measurement row of sample ``k``; None (counted) if ``column`` is filled."""
        row = self._meas.get(k)
        if row is None:
            row = self._meas[k] = [math.nan] * 5    # ax, ay, torque, var x, var y
        elif not math.isnan(row[column]):
            return self._drop_measurement('duplicate')
        return row

    # The two 1 kHz measurement streams are taken raw and read at their CDR offsets
    # (drill_twin.nodes.raw: a deserialised Imu costs more than the rest of the callback).
    def _on_accel(self, data: bytes) -> None:
        if not self.assimilating:
            return
        fields = imu_accel(data)
        if fields is None:
            return self._drop_measurement('nan')      # too short to hold the fields
        t_ns, frame, ax, ay, var_x, var_y = fields
        if not (math.isfinite(ax) and math.isfinite(ay)):
            return self._drop_measurement('nan')
        if frame and frame != self._accel_frame:
            return self._drop_measurement('wrong_frame')
        k = self._measurement_index(t_ns, 0)
        if k is not None:
            row = self._row(k, 0)
            if row is not None:
                row[0], row[1] = ax, ay
                row[3] = var_x if var_x > 0 and math.isfinite(var_x) else math.nan
                row[4] = var_y if var_y > 0 and math.isfinite(var_y) else math.nan

    def _on_torque(self, data: bytes) -> None:
        if not self.assimilating:
            return
        fields = wrench_torque_z(data)
        if fields is None:
            return self._drop_measurement('nan')
        t_ns, tz = fields
        if not math.isfinite(tz):
            return self._drop_measurement('nan')
        k = self._measurement_index(t_ns, 1)
        if k is not None:
            row = self._row(k, 2)
            if row is not None:
                row[2] = tz

    def limit_horizon(self, k_horizon: int, now_ns: int) -> int:
        """Wait (up to ``estimator.measurement_timeout``) for the measurement streams."""
        if not self.assimilating:
            return k_horizon
        timeout = self.cfg.estimator.measurement_timeout * NS_PER_S
        for latest in self._meas_latest:
            if latest is not None and now_ns - latest[1] <= timeout:
                k_horizon = min(k_horizon, max(latest[0], self._k))
        return k_horizon

    def backlog_reference(self, now_ns: int, k_horizon: int) -> int:
        """Waiting for the measurements is not a backlog: measured from their horizon."""
        if not self.assimilating:
            return now_ns
        return min(now_ns, self.sample_time(k_horizon))

    # -- model
    def _start(self, k: int) -> None:
        super()._start(k)
        phi, omega = self._track_at(k)
        self.estimator.reset(phi, omega)
        self._filtered_k = k
        for old in [i for i in self._meas if i <= k]:
            del self._meas[old]

    def _measurements(self, k_from: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Readings (NaN: missing) and variances of samples ``k_from`` .. ``k_from + n - 1``;
        older ones are forgotten."""
        s = self.cfg.sensors
        z = np.full((n, 3), np.nan)
        r = np.tile([reading_variance(s.accel_noise, s.accel_resolution)] * 2
                    + [self.estimator.torque_variance], (n, 1))
        for i in range(n):
            row = self._meas.pop(k_from + i, None)
            if row is not None:
                z[i] = row[:3]
                for axis in (0, 1):              # the reading's own variance per axis
                    if not math.isnan(row[3 + axis]):
                        r[i, axis] = row[3 + axis]
        for old in [i for i in self._meas if i < k_from + n]:
            del self._meas[old]
        return z, r

    def _advance(self, n: int, omega: np.ndarray) -> Outputs | None:
        if not self.assimilating:
            return super()._advance(n, omega)
        c0 = time.process_time()
        gap = self._k - self._filtered_k
        if 0 < gap <= MAX_PREDICT_GAP * self.rate:  # a skipped backlog: filter through it
            self.estimator.step(self.track.omega_at(
                self._sample_times(self._filtered_k + 1, self._k)),
                *self._measurements(self._filtered_k + 1, gap))
        elif gap:                                    # too long: the state is stale, not
            self.estimator.reset(*self._track_at(self._k), keep_parameters=True)  # the params
        self._filtered_k = self._k + n
        res = self.estimator.step(omega, *self._measurements(self._k + 1, n))
        failed = int((res.status == FAILED).sum())
        if failed:
            st = self.stats
            st.diverged += failed
            st.window_diverged += failed
            st.last_divergence = 'filter state not finite'
        if res.reset:
            self._window_resets += 1
            self.get_logger().warning(
                f'filter reset to its prior ({self.estimator.counters.last_reset}); '
                f'{self.estimator.counters.resets} so far', throttle_duration_sec=2.0)
        self._innov = res.innovation
        used = res.status == OK
        self._nis[0] += float(res.innovation[used, 6].sum())
        self._nis[1] += float(res.innovation[used, 7].sum())
        self._filter_s += time.process_time() - c0
        return res.outputs

    def publish_block(self, times_ns: np.ndarray, out: Outputs) -> None:
        k_first = self._k - len(out) + 1           # epoch sample index of row 0
        first = (-k_first) % self._every            # first row with index % every == 0
        if first >= len(out):
            return
        rows = np.arange(first, len(out), self._every)
        rows = rows[np.isfinite(out.data[rows]).all(axis=1)]  # a failed filter sample: none
        t_ns = times_ns[rows]
        for topic, writer in self._writers.items():
            writer.publish(t_ns, model_block(topic, out)[rows])
        self.published += len(t_ns)
        frame = self.cfg.sensors.accel_frame
        self._accel.set_fields(frame)
        self._accel.publish(t_ns, true_acceleration(out, frame)[rows])
        if self.assimilating and len(self._innov) == len(out):
            self._innovation.set_fields(frame)
            self._innovation.publish(t_ns, self._innov[rows])

    # -- diagnostics
    def performance(self) -> dict[str, float]:
        perf = super().performance()
        c = self.estimator.counters
        perf.update({
            'assimilating': float(self.assimilating),
            'nis_mean': self._nis[0] / self._nis[1] if self._nis[1] else 0.0,
            'nis_windows': float(c.nis_windows),
            'nis_windows_in_band': float(c.nis_windows_in_band),
            'updates': float(c.updates), 'gated': float(c.gated),
            'predict_only': float(c.predict_only),
            'measurements_dropped': float(sum(self.meas_dropped.values())),
            **{f'measurements_dropped_{k}': float(v) for k, v in self.meas_dropped.items()},
            'filter_resets': float(c.resets), 'filter_compute_s': self._filter_s})
        return perf

    def _status(self, perf: dict[str, float]) -> tuple[bytes, str]:
        level, message = super()._status(perf)
        if self._window_resets and level != DiagnosticStatus.ERROR:
            extra = (f'filter reset {self._window_resets} time(s) '
                     f'({self.estimator.counters.last_reset})')
            message = extra if level == DiagnosticStatus.OK else f'{message}; {extra}'
            level = DiagnosticStatus.WARN
        return level, message

    def _publish_performance(self) -> None:
        super()._publish_performance()
        self._window_resets = 0
        self._filter_s = 0.0
        self._nis = [0.0, 0.0]

    def _publish_parameters(self) -> None:
        if not self.assimilating or not self._started:
            return
        params = self.estimator.parameters()
        status = DiagnosticStatus(name='twin: parameters', hardware_id='twin',
                                  level=DiagnosticStatus.OK)
        informed = [k for k, v in params.items() if v['informed']]
        prior = [k for k, v in params.items() if not v['informed']]
        status.message = (f'informed: {", ".join(informed) or "none"}; '
                          f'at prior: {", ".join(prior) or "none"}')
        values = []
        for key, v in params.items():
            values += [KeyValue(key=key, value=f'{v["value"]:.9g}'),
                       KeyValue(key=f'{key}.std', value=f'{v["std"]:.9g}'),
                       KeyValue(key=f'{key}.unit', value=v['unit']),
                       KeyValue(key=f'{key}.prior', value=f'{v["prior"]:.9g}'),
                       KeyValue(key=f'{key}.prior_std', value=f'{v["prior_std"]:.9g}'),
                       KeyValue(key=f'{key}.informed', value='true' if v['informed']
                                else 'false')]
        status.values = values
        msg = DiagnosticArray(status=[status])
        set_stamp(msg.header.stamp, self.model_time_ns)
        self._params_pub.publish(msg)
        self.last_parameters = params


def main(args: list[str] | None = None) -> int:
    """``twin`` executable."""
    return run_nodes([TwinNode], args, prog='twin')


if __name__ == '__main__':
    raise SystemExit(main())

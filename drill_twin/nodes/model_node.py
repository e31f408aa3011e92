"""Common base of the rig and the twin: a :class:`Model` paced by the node clock.

Both follow the drive's *measured* motion from ``/drive/state`` (prescribed-drive mode),
so with the same parameters they compute the same trajectory. The pacing, drive-stream,
catch-up and divergence policies and the performance values are in docs/design.md,
"Real-time operation"; what the code adds to them:

* sample k of the grid is at round(k * 1e9 / ``sensors.rate``) ns, in exact integer
  arithmetic; without a drive the model runs on to the clock at 0 rad/s after
  ``drive_timeout``;
* an unstamped ``/drive/state`` (stamp 0) takes the receive time; nothing is invented for
  a dropped sample (the speed is interpolated between the accepted ones);
* catching up runs at most ``CATCHUP_BLOCKS`` blocks per tick, so the nodes sharing the
  executor keep their timing; a skipped backlog keeps the state and moves its time to one
  block before the horizon; a tick whose compute exceeds the tick period is an overrun;
* a diverged block is integrated once more after the re-initialisation at rest (if that
  fails too, the next tick retries); a ``solver.dt`` needing more than
  ``MAX_RK4_STEPS_PER_S`` RK4 steps per model second is refused up front.
"""
from __future__ import annotations

import math
import time
from fractions import Fraction
from typing import Any, Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from drill_twin.config import param_metadata, parameter_specs
from drill_twin.contract import DRIVE_JOINT
from drill_twin.model.drive import DriveTrack
from drill_twin.model.rotor import Model, ModelDivergedError, Outputs
from drill_twin.contract.stamps import stamp_to_ns
from drill_twin.contract.units import NS_PER_S
from drill_twin.nodes.qos import STATE_QOS, reliable
from drill_twin.nodes.parameters import NodeParameters

MODEL_EXTRAS = {
    'tick_rate': (50.0, param_metadata(
        'Hz', 1.0, 1000.0, read_only=True,
        desc='model timer rate; each tick integrates the samples due')),
    'drive_timeout': (0.5, param_metadata(
        's', 0.0, 60.0, lo_open=True,
        desc='after this long without /drive/state, hold the last speed')),
    'max_backlog': (1.0, param_metadata(
        's', 0.0, 60.0, lo_open=True,
        desc='a backlog longer than this is skipped, not replayed')),
}
#: a rotor centre beyond this many radial clearances from the axis counts as diverged
RUNAWAY_CLEARANCES = 10.0
#: when catching up, at most this many blocks (tick periods of samples) per tick
CATCHUP_BLOCKS = 5
#: real-time budget of a model node: RK4 steps per second of model time. One step costs
#: ~0.6 us here (numba kernel), so the budget is ~0.12 CPU-s per s, leaving the CPU to the
#: rest of the lab; at 1 kHz it allows solver.dt down to 5e-6 s (200 substeps)
MAX_RK4_STEPS_PER_S = 200_000
#: drive speeds beyond this are implausible: the top of drive.max_speed's allowed range
DRIVE_SPEED_BOUND = next(md['hi'] for k, _, md in parameter_specs() if k == 'drive.max_speed')
DROP_REASONS = ('wrong_joint', 'malformed') + DriveTrack.DROP_REASONS


class _Stats:
    """Performance counters: cumulative ones and those of the current 1 s window."""

    def __init__(self) -> None:
        self.overruns = 0
        self.skips = 0
        self.diverged = 0
        self.stale_events = 0
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.last_divergence = ''
        self.reset_window(0)

    def reset_window(self, now_ns: int) -> None:
        self.window_start_ns = now_ns
        self.samples = 0
        self.compute_s = 0.0
        self.worst_compute_s = 0.0
        self.worst_latency_s = 0.0
        self.latency_sum_s = 0.0
        self.ticks = 0
        self.window_diverged = 0
        self.window_skips = 0
        self.window_dropped = 0
        self.worst_interval_s = 0.0


class ModelNode(Node):
    """Base class: parameters, drive following, pacing, performance. Subclasses publish."""

    #: topic/service prefix ('rig' or 'twin')
    prefix = ''

    def __init__(self, name: str, extras: dict[str, tuple[Any, dict]] | None = None,
                 **kwargs: Any):
        super().__init__(name, **kwargs)
        self.params = NodeParameters(self, extras={**MODEL_EXTRAS, **(extras or {})},
                                     read_only=('sensors.rate',),
                                     on_change=self._on_params, check=self._check_params,
                                     lock_time_source=True)
        self.cfg = self.params.config()
        self.rate = self.cfg.sensors.rate
        # the sample grid, exactly: sample k (counted from the epoch) is at round(k * period)
        # ns. Float arithmetic would not do: at 1.8e18 ns a float64 resolves only 256 ns.
        self._period = Fraction(NS_PER_S) / Fraction(self.rate)
        self.track = DriveTrack()
        self.model = Model(self.cfg, self.rate, prescribed=True)  # warms the kernels
        self._started = False
        self._k = 0                     # epoch index of the newest integrated sample
        self._created_ns = self.get_clock().now().nanoseconds
        self._drive_stale = False
        self.stats = _Stats()
        self.stats.reset_window(self._created_ns)
        self.create_subscription(JointState, 'drive/state', self._on_drive, STATE_QOS)
        self._perf_pub = self.create_publisher(DiagnosticArray, f'{self.prefix}/performance',
                                               reliable(10))
        self.create_service(Trigger, f'{self.prefix}/reset', self._on_reset)
        self.tick_period = 1.0 / self.params['tick_rate']
        #: samples per tick at real time (the catch-up and skip unit)
        self.block = max(1, math.ceil(self.rate * self.tick_period))
        self._tick_timer = self.create_timer(self.tick_period, self.tick)
        self.create_timer(1.0, self._publish_performance)

    def pause(self) -> None:
        """Stop producing samples (the lab's end: consumers then take the last block)."""
        self._tick_timer.cancel()

    def _check_params(self, values: Mapping[str, Any]) -> str | None:
        """Node-level rules (see the module docstring); subclasses add theirs."""
        rate, dt = values['sensors.rate'], values['solver.dt']
        nmax = max(1, int(MAX_RK4_STEPS_PER_S // rate))
        steps = (1.0 / rate) / dt  # may be inf for a subnormal dt: no substeps() here
        if not steps <= nmax + 1e-9:
            return (f'solver.dt = {dt!r} is out of range for real-time operation: '
                    f'{steps:.3g} RK4 steps per sample at sensors.rate = {rate:g} Hz exceed '
                    f'the budget of {MAX_RK4_STEPS_PER_S:g} steps/s; allowed range '
                    f'[{1.0 / (nmax * rate):g}, 0.002] s')
        return None

    def _on_params(self, changed: dict[str, Any]) -> None:
        self.cfg = self.params.config()
        self.model.reconfigure(self.cfg)
        self.get_logger().info(f'parameters updated: {changed}')

    def _on_drive(self, msg: JointState) -> None:
        names = list(msg.name)
        if DRIVE_JOINT not in names:
            self._drop('wrong_joint', f'joints {names} lack {DRIVE_JOINT!r}')
            return
        i = names.index(DRIVE_JOINT)
        if i >= len(msg.position) or i >= len(msg.velocity):
            self._drop('malformed', f'{len(names)} names but {len(msg.position)} positions '
                       f'and {len(msg.velocity)} velocities')
            return
        now = self.get_clock().now().nanoseconds
        t = stamp_to_ns(msg.header.stamp) or now
        previous = self.track.latest_ns
        phi, omega = float(msg.position[i]), float(msg.velocity[i])
        reason = self.track.offer(t, phi, omega, now_ns=now,
                                  max_lead_ns=int(self.params['drive_timeout'] * NS_PER_S),
                                  max_speed=DRIVE_SPEED_BOUND)
        if reason is not None:
            self._drop(reason, f'stamp {t} ns, angle {phi!r} rad, speed {omega!r} rad/s')
            return
        if previous is not None:
            st = self.stats
            st.worst_interval_s = max(st.worst_interval_s, (t - previous) / NS_PER_S)

    def _drop(self, reason: str, detail: str) -> None:
        """Count and log a dropped /drive/state message (policy: module docstring)."""
        st = self.stats
        st.dropped[reason] += 1
        st.window_dropped += 1
        self.get_logger().warning(
            f'/drive/state sample dropped ({reason}: {detail}); '
            f'{sum(st.dropped.values())} dropped so far', throttle_duration_sec=2.0)

    @property
    def drive_speed(self) -> float:
        """Drive speed at the newest integrated sample, in rad/s."""
        return self.model.drive_speed

    @property
    def model_time_ns(self) -> int | None:
        """Stamp of the newest integrated sample (None before the start)."""
        return self.sample_time(self._k) if self._started else None

    def sample_time(self, k: int) -> int:
        """Stamp of epoch sample index ``k``, in ns (exact integer arithmetic)."""
        return round(k * self._period)

    def sample_index(self, t_ns: int) -> int:
        """Index of the newest grid sample at or before ``t_ns``."""
        return math.floor(Fraction(t_ns) / self._period)

    def _sample_times(self, k_from: int, k_to: int) -> np.ndarray:
        """Stamps of samples ``k_from..k_to`` inclusive, int64 ns."""
        if self._period.denominator == 1:
            return np.arange(k_from, k_to + 1, dtype=np.int64) * int(self._period)
        return np.array([self.sample_time(k) for k in range(k_from, k_to + 1)],
                        dtype=np.int64)

    def _track_at(self, k: int) -> tuple[float, float]:
        """Drive angle (rad) and speed (rad/s) of the track at grid sample ``k`` (0 without)."""
        if not len(self.track):
            return 0.0, 0.0
        t_ns = self.sample_time(k)
        return self.track.phi_at(t_ns), float(self.track.omega_at(np.array([t_ns]))[0])

    def _start(self, k: int) -> None:
        """(Re)start the model at grid sample ``k`` from the configured initial state."""
        phi, omega = self._track_at(k)
        self.model.reset(omega0=omega, angle=phi)
        self._started = True
        self._k = k

    def _on_reset(self, request, response):
        self._started = False
        response.success = True
        response.message = f'{self.prefix} model restarts from its initial state'
        return response

    def _runaway(self, out: Outputs) -> str | None:
        """None if the block is sound, else what is wrong with it."""
        if not np.isfinite(out.data).all():
            return 'non-finite output'
        r = float(np.sqrt(out.x ** 2 + out.y ** 2).max())
        bound = RUNAWAY_CLEARANCES * self.cfg.clearance
        if r > bound:
            return (f'runaway: |r| = {r:.4g} m beyond {RUNAWAY_CLEARANCES:g} radial '
                    f'clearances ({bound:.4g} m)')
        return None

    def _drive_before(self) -> tuple[float, float]:
        """Drive angle and speed of the model state, or of the track if not finite."""
        phi, omega = self.model.drive_angle, self.model.drive_speed
        if not (math.isfinite(phi) and math.isfinite(omega)):
            return self._track_at(self._k)
        return phi, omega

    def _advance(self, n: int, omega: np.ndarray) -> Outputs | None:
        """Integrate ``n`` samples; on a divergence re-initialise at rest and retry once."""
        before = self._drive_before()
        for _ in range(2):
            try:
                out = self.model.advance(n, omega)
                problem = self._runaway(out)
            except ModelDivergedError:
                problem = 'non-finite state'
            except ArithmeticError as exc:  # numba's kernels raise on a float division by 0
                problem = f'{type(exc).__name__} in the model: {exc}'
            if problem is None:
                return out
            st = self.stats
            st.diverged += 1
            st.window_diverged += 1
            st.last_divergence = problem
            self.get_logger().error(
                f'model diverged ({problem}) in the block after t = '
                f'{self.sample_time(self._k)} ns: block discarded, model re-initialised at '
                f'rest at the drive angle and speed ({st.diverged} so far)',
                throttle_duration_sec=2.0)
            self.model.reset_at_rest(*before)
            before = self._drive_before()
        return None

    def tick(self) -> None:
        """Integrate the samples that are due (catch-up policy: module docstring), publish."""
        now = self.get_clock().now().nanoseconds
        if now <= 0:  # use_sim_time without /clock yet
            return
        c0 = time.perf_counter()
        timeout_ns = self.params['drive_timeout'] * NS_PER_S
        latest = self.track.latest_ns
        fresh = latest is not None and now - latest <= timeout_ns
        if not self._started:
            if fresh:
                self._start(self.sample_index(min(latest, now)))
            elif now - self._created_ns > timeout_ns:
                self._start(self.sample_index(now))
            else:
                return
        if fresh == self._drive_stale:
            self._drive_stale = not fresh
            if self._drive_stale:
                self.stats.stale_events += 1
                self.get_logger().warning(
                    f'no /drive/state for {self.params["drive_timeout"]:g} s: '
                    f'holding {self.track.latest_omega:g} rad/s')
        horizon = min(now, latest) if fresh else now
        k_horizon = self.limit_horizon(self.sample_index(horizon), now)
        if self.backlog_reference(now, k_horizon) - self.model_time_ns > \
                self.params['max_backlog'] * NS_PER_S:
            k_new = max(self._k, k_horizon - self.block)
            if k_new > self._k:
                st = self.stats
                st.skips += 1
                st.window_skips += 1
                self.get_logger().warning(
                    f'{(k_new - self._k) / self.rate:.3f} s backlog skipped (more than '
                    f'max_backlog = {self.params["max_backlog"]:g} s behind; '
                    f'{st.skips} so far)', throttle_duration_sec=5.0)
                self._k = k_new
        k_end = min(k_horizon, self._k + CATCHUP_BLOCKS * self.block)
        n = k_end - self._k
        if n <= 0:
            return
        times = self._sample_times(self._k + 1, k_end)
        out = self._advance(n, self.track.omega_at(times))
        if out is None:
            return
        self._k = k_end
        self.publish_block(times, out)
        self.track.prune(int(times[-1]))
        done = self.get_clock().now().nanoseconds
        compute = time.perf_counter() - c0
        st = self.stats
        st.samples += n
        st.ticks += 1
        st.compute_s += compute
        st.worst_compute_s = max(st.worst_compute_s, compute)
        latency = (done - int(times[-1])) / NS_PER_S
        st.latency_sum_s += latency
        st.worst_latency_s = max(st.worst_latency_s, latency)
        if compute > self.tick_period:
            st.overruns += 1

    def limit_horizon(self, k_horizon: int, now_ns: int) -> int:
        """The newest sample to integrate this tick (a subclass waits for its inputs)."""
        return k_horizon

    def backlog_reference(self, now_ns: int, k_horizon: int) -> int:
        """The time a backlog is measured from (a subclass waiting for inputs: theirs)."""
        return now_ns

    def publish_block(self, times_ns: np.ndarray, out: Outputs) -> None:
        """Publish one block of samples (``times_ns``: int64 stamps). Subclasses override."""
        raise NotImplementedError

    def performance(self) -> dict[str, float]:
        """Current window's figures (docs/design.md, "Real-time operation")."""
        st = self.stats
        now = self.get_clock().now().nanoseconds
        elapsed = (now - st.window_start_ns) / NS_PER_S if st.window_start_ns else 0.0
        model_s = st.samples / self.rate
        backlog = (now - self.model_time_ns) / NS_PER_S if self._started else 0.0
        perf = {
            'real_time_factor': model_s / elapsed if elapsed > 0 else 0.0,
            'compute_speedup': model_s / st.compute_s if st.compute_s > 0 else 0.0,
            'latency_worst_s': st.worst_latency_s,
            'latency_mean_s': st.latency_sum_s / st.ticks if st.ticks else 0.0,
            'tick_compute_worst_s': st.worst_compute_s,
            'backlog_s': backlog,
            'overruns': float(st.overruns),
            'backlog_skips': float(st.skips),
            'diverged': float(st.diverged),
            'drive_dropped': float(sum(st.dropped.values())),
            **{f'drive_dropped_{k}': float(v) for k, v in st.dropped.items()},
            'drive_stale_events': float(st.stale_events),
            'drive_interval_worst_s': st.worst_interval_s,
            'drive_speed_rad_s': self.drive_speed,
            'drive_stale': float(self._drive_stale),
        }
        return perf

    def _status(self, perf: dict[str, float]) -> tuple[bytes, str]:
        """Diagnostic level and message for the window that ends now."""
        st = self.stats
        if st.window_diverged:
            return DiagnosticStatus.ERROR, (
                f'model diverged {st.window_diverged} time(s) in the last window '
                f'({st.last_divergence}); re-initialised at rest, {st.diverged} in total')
        warnings = []
        if self._drive_stale:
            warnings.append('drive stale: holding last speed')
        if perf['latency_worst_s'] > 2 * self.tick_period + self.params['drive_timeout']:
            warnings.append('falling behind')
        if st.window_skips:
            warnings.append(f'{st.window_skips} backlog skip(s)')
        if st.window_dropped:
            reasons = ', '.join(f'{k} {v}' for k, v in st.dropped.items() if v)
            warnings.append(f'{st.window_dropped} /drive/state sample(s) dropped '
                            f'(total by reason: {reasons})')
        if warnings:
            return DiagnosticStatus.WARN, '; '.join(warnings)
        return DiagnosticStatus.OK, 'keeping up'

    def _publish_performance(self) -> None:
        perf = self.performance()
        now = self.get_clock().now()
        status = DiagnosticStatus(name=f'{self.get_name()}: real time', hardware_id=self.prefix)
        status.level, status.message = self._status(perf)
        self.stats.reset_window(now.nanoseconds)
        status.values = [KeyValue(key=k, value=f'{v:.6g}') for k, v in perf.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = now.to_msg()
        self._perf_pub.publish(msg)
        self.last_performance = perf
        self.last_status = status

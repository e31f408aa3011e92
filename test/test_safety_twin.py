"""Twin robustness (issue "Reliability and safety", items 3 and 4, twin side).

Divergence (non-finite state after an extreme but in-range parameter, a runaway state, an
arithmetic error in the kernel): detected, reported ERROR on ``twin/performance`` with a
counter, nothing of the bad block published, the model re-initialised at rest at the drive
angle and speed, the twin running on. Real-time catch-up: a stall beyond ``max_backlog``
is skipped once and counted, a shorter one caught up in bounded blocks without a gap. Bad
``/drive/state`` streams: each kind of bad sample dropped and counted by reason, gaps
waited for then bridged by holding the last speed. Policies: ``drill_twin.nodes.model_node``.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from drill_twin.contract.stamps import set_stamp, stamp_to_ns  # noqa: E402
from drill_twin.nodes.model_node import CATCHUP_BLOCKS  # noqa: E402
from drill_twin.nodes.rig import RigNode  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402
from drill_twin.nodes.twin import TwinNode  # noqa: E402

MS = 1_000_000
ALONE = {'drive_timeout': 0.2}        # no drive: after 0.2 s the twin holds 0 rad/s
OPEN_LOOP = {'estimator.enabled': False}  # the model itself diverges, not the filter


def collect(node, msg_type, topic, depth=5000):
    got = []
    node.create_subscription(msg_type, topic, got.append, depth)
    return got


def stamps(msgs) -> np.ndarray:
    return np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)


def values(diag: DiagnosticArray) -> dict[str, float]:
    return {kv.key: float(kv.value) for kv in diag.status[0].values}


def radius(msgs) -> np.ndarray:
    return np.array([math.hypot(m.position[0], m.position[1]) for m in msgs])


# -- divergence -------------------------------------------------------------------------
def test_a_parameter_that_blows_up_the_model_is_reported_and_recovered(lab):
    """shaft.lateral_stiffness = 1e15 N/m is in range (0, inf) but RK4-unstable at 5e-4 s."""
    twin = lab.add(TwinNode, params={**ALONE, **OPEN_LOOP})
    probe = lab.probe()
    states = collect(probe, JointState, 'twin/state')
    perf = collect(probe, DiagnosticArray, 'twin/performance', 20)
    assert lab.spin_until(lambda: len(states) > 300, 5.0)
    assert twin.set_parameters([Parameter('shaft.lateral_stiffness', value=1e15)])[0].successful
    assert lab.spin_until(lambda: twin.stats.diverged >= 1, 2.0)
    n = len(states)
    assert lab.spin_until(
        lambda: any(d.status[0].level == DiagnosticStatus.ERROR for d in perf), 2.5)
    error = next(d for d in perf if d.status[0].level == DiagnosticStatus.ERROR)
    assert 'diverged' in error.status[0].message
    assert values(error)['diverged'] >= 1
    assert lab.spin_until(lambda: len(states) > n + 500, 2.0)   # it keeps publishing
    pos = np.array([list(m.position) + list(m.velocity) for m in states])
    assert np.isfinite(pos).all()                         # nothing of the bad block
    assert np.all(np.diff(stamps(states)) == MS)          # re-integrated: no gap either
    assert np.abs(pos[-100:, :2]).max() == 0.0            # at rest, centred (no drive)
    assert twin.set_parameters([Parameter('shaft.lateral_stiffness', value=9.0)])[0].successful
    n = len(states)
    assert lab.spin_until(lambda: len(states) > n + 500, 3.0)


def test_a_runaway_state_is_discarded_and_restarted_at_rest_at_the_drive_speed(lab):
    # a soft stator (in range) keeps the injected far-out state finite: only the radius
    # bound can catch it
    lab.add(ServoDriveNode, params={'enabled_on_start': True})
    twin = lab.add(TwinNode, params={'contact.stiffness': 1e-3, **OPEN_LOOP})
    probe = lab.probe()
    states = collect(probe, JointState, 'twin/state')
    perf = collect(probe, DiagnosticArray, 'twin/performance', 20)
    cmd = probe.create_publisher(Float64, 'drive/command', 10)
    probe.create_timer(0.1, lambda: cmd.publish(Float64(data=5.0)))
    assert lab.spin_until(lambda: abs(twin.drive_speed - 5.0) < 1e-3 and len(states) > 500,
                          5.0)
    clearance = twin.cfg.clearance
    k_inject = twin._k
    twin.model.state[0] = 20 * clearance                  # the test hook: 0.3 m off-centre
    assert lab.spin_until(lambda: twin.stats.diverged >= 1, 2.0)
    assert 'runaway' in twin.stats.last_divergence
    assert lab.spin_until(lambda: len(states) > 0 and stamp_to_ns(states[-1].header.stamp)
                          > twin.sample_time(k_inject) + 500 * MS, 3.0)
    assert radius(states).max() < clearance               # the runaway block never went out
    t = stamps(states)
    assert np.all(np.diff(t) == MS)
    first = states[int(np.searchsorted(t, twin.sample_time(k_inject + 1)))]
    assert stamp_to_ns(first.header.stamp) == twin.sample_time(k_inject + 1)
    assert math.hypot(first.position[0], first.position[1]) < 1e-5   # centred ...
    assert abs(first.position[2]) < 1e-4                  # ... untwisted: at rest
    assert abs(twin.drive_speed - 5.0) < 1e-3             # turning with the drive
    assert lab.spin_until(
        lambda: any(d.status[0].level == DiagnosticStatus.ERROR for d in perf), 2.5)


def test_an_arithmetic_error_in_the_kernel_counts_as_a_divergence(lab, monkeypatch):
    twin = lab.add(TwinNode, params={**ALONE, **OPEN_LOOP})
    states = collect(lab.probe(), JointState, 'twin/state')
    assert lab.spin_until(lambda: len(states) > 100, 5.0)
    real = twin.model.advance
    calls = []

    def fails_once(n, omega):
        calls.append(n)
        if len(calls) == 1:
            raise ZeroDivisionError('division by zero')   # what numba raises for x / 0.0
        return real(n, omega)

    monkeypatch.setattr(twin.model, 'advance', fails_once)
    assert lab.spin_until(lambda: twin.stats.diverged == 1, 2.0)
    assert 'ZeroDivisionError' in twin.stats.last_divergence
    n = len(states)
    assert lab.spin_until(lambda: len(states) > n + 200, 2.0)
    assert np.all(np.diff(stamps(states)) == MS)


# -- real-time catch-up ------------------------------------------------------------------------
def test_a_stalled_executor_is_skipped_once_counted_and_the_twin_resumes_real_time(lab):
    twin = lab.add(TwinNode, params=ALONE)
    probe = lab.probe()
    states = collect(probe, JointState, 'twin/state')
    perf = collect(probe, DiagnosticArray, 'twin/performance', 20)
    assert lab.spin_until(lambda: len(states) > 300, 5.0)
    time.sleep(2.0)                                       # the executor does not spin
    n_perf = len(perf)
    lab.spin_for(2.6)
    assert twin.stats.skips == 1
    gaps = np.diff(stamps(states))
    assert np.count_nonzero(gaps != MS) == 1              # one gap, at the stall
    assert 1.5e9 < gaps.max() < 2.1e9                     # ~2 s less the block kept
    skipped = [d for d in perf[n_perf:] if values(d)['backlog_skips'] == 1]
    assert skipped and any('backlog skip' in d.status[0].message for d in skipped)
    prev, last = values(perf[-2]), values(perf[-1])
    # back at real time after the skip. By the model's accounting the last window's
    # real-time factor is (window + backlog at its start - backlog at its end) / window:
    # exact (to the 6 digits published and the microseconds between two clock reads), so
    # with both backlogs small the factor is bounded both ways; a twin that did not
    # resume keeps a growing backlog, one ahead of the clock a negative one
    elapsed = (stamp_to_ns(perf[-1].header.stamp) - stamp_to_ns(perf[-2].header.stamp)) / 1e9
    assert last['backlog_skips'] == prev['backlog_skips'] == 1
    assert last['real_time_factor'] * elapsed == pytest.approx(
        elapsed + prev['backlog_s'] - last['backlog_s'], abs=2e-3)
    assert 0 <= prev['backlog_s'] < 0.1, prev
    assert 0 <= last['backlog_s'] < 0.1, last
    # no output waited anywhere near another skip (max_backlog = 1 s); a tighter bound is a
    # timing assertion: one fresh-clone CI run saw a 0.24 s hiccup of the shared machine here
    assert last['latency_worst_s'] < 0.5, last
    assert 'backlog skip' not in perf[-1].status[0].message


def test_a_shorter_stall_is_caught_up_in_bounded_blocks_without_a_gap(lab):
    rig = lab.add(RigNode, params=ALONE)
    probe = lab.probe()
    blocks = collect(probe, Float64MultiArray, 'rig/samples', 1000)
    truth = collect(probe, JointState, 'rig/truth')
    assert lab.spin_until(lambda: len(truth) > 300, 5.0)
    n_blocks = len(blocks)
    time.sleep(0.6)                                       # below max_backlog = 1 s

    def lag_ns():
        return rig.get_clock().now().nanoseconds - rig.model_time_ns
    # caught up: back within 0.1 s of the clock (5 s allowed: the catch-up's pace is the
    # machine's, ~0.15 s when quiet; a CI run saw 0.26 s still behind after 1 s)
    assert lab.spin_until(lambda: lag_ns() < 0.1e9, 5.0), lag_ns()
    lab.spin_for(0.2)
    assert rig.stats.skips == 0
    assert np.all(np.diff(stamps(truth)) == MS)           # everything caught up, no gap
    rows = [b.layout.dim[0].size for b in blocks[n_blocks:]]
    assert max(rows) <= CATCHUP_BLOCKS * rig.block        # bounded work per tick
    assert sum(r > rig.block + 1 for r in rows) >= 3      # so catching up took several


# -- bad drive streams -----------------------------------------------------------------------
class DriveFeed:
    """A hand-made /drive/state publisher: good samples at 100 Hz, bad ones on demand."""

    def __init__(self, lab, omega: float = 2.0):
        self.node = lab.probe('fake_drive')
        self.pub = self.node.create_publisher(JointState, 'drive/state', 100)
        self.omega = omega
        self.last_ns = 0
        self.running = True
        self.node.create_timer(0.01, self._good)

    def now(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def send(self, t_ns: int, name=('top_drive',), phi=0.0, omega=None, velocity=None):
        msg = JointState()
        set_stamp(msg.header.stamp, t_ns)
        msg.name = list(name)
        msg.position = [phi]
        msg.velocity = [self.omega if omega is None else omega] if velocity is None \
            else list(velocity)
        msg.effort = [0.0]
        self.pub.publish(msg)

    def _good(self) -> None:
        if self.running:
            self.last_ns = self.now()
            self.send(self.last_ns, phi=self.omega * self.last_ns / 1e9)


def test_bad_drive_samples_are_dropped_counted_and_never_reach_the_model(lab):
    twin = lab.add(TwinNode)
    feed = DriveFeed(lab)
    perf = collect(feed.node, DiagnosticArray, 'twin/performance', 20)
    speeds = []
    assert lab.spin_until(lambda: twin.model_time_ns is not None, 5.0)
    bad = [
        dict(t_ns=None, omega=9.0),                          # duplicate stamp
        dict(t_ns=-5 * MS, omega=9.0),                       # out of order
        dict(t_ns=1, omega=math.nan),                        # non-finite speed
        dict(t_ns=1, phi=math.inf),                          # non-finite angle
        dict(t_ns=1, omega=1e6),                             # implausible speed
        dict(t_ns=10_000 * MS, omega=9.0),                   # 10 s in the future
        dict(t_ns=1, name=('motor',), omega=9.0),            # wrong joint
        dict(t_ns=1, name=(), omega=9.0),                    # no names
        dict(t_ns=1, velocity=()),                           # too short
    ]
    for case in bad:
        lab.spin_for(0.05)
        speeds.append(twin.drive_speed)
        offset = case.pop('t_ns')
        feed.send(feed.last_ns if offset is None else feed.last_ns + offset, **case)
    for _ in range(20):
        lab.spin_for(0.05)
        speeds.append(twin.drive_speed)
    dropped = twin.stats.dropped
    assert dropped == {'wrong_joint': 2, 'malformed': 1, 'nonfinite': 2, 'implausible': 1,
                       'duplicate': 1, 'out_of_order': 1, 'future': 1}, dropped
    assert set(speeds) == {2.0}                              # only good samples were used
    assert lab.spin_until(lambda: any('dropped' in d.status[0].message for d in perf), 2.5)
    report = next(d for d in perf if 'dropped' in d.status[0].message)
    assert report.status[0].level == DiagnosticStatus.WARN
    assert lab.spin_until(lambda: len(perf) and values(perf[-1])['drive_dropped'] == 9, 2.5)
    assert values(perf[-1])['drive_dropped_future'] == 1.0


def test_drive_gaps_are_waited_for_then_bridged_by_holding_the_last_speed(lab):
    twin = lab.add(TwinNode, params={'drive_timeout': 0.5})
    feed = DriveFeed(lab)
    states = collect(feed.node, JointState, 'twin/state')
    perf = collect(feed.node, DiagnosticArray, 'twin/performance', 20)
    assert lab.spin_until(lambda: len(states) > 200, 5.0)
    # a short gap: the model waits at the newest sample, nothing is invented
    feed.running = False
    last = feed.last_ns
    lab.spin_for(0.3)
    assert twin.model_time_ns <= last and twin.stats.stale_events == 0
    feed.running = True
    lab.spin_for(0.3)
    assert twin.model_time_ns > last and twin.stats.stale_events == 0
    # a long gap: after drive_timeout the model runs on to the clock holding the speed
    feed.running = False
    last = feed.last_ns
    lab.spin_for(1.2)
    assert twin.stats.stale_events == 1 and twin.performance()['drive_stale'] == 1.0
    assert twin.model_time_ns > last + 0.5e9
    assert twin.drive_speed == 2.0
    feed.running = True
    assert lab.spin_until(lambda: twin.performance()['drive_stale'] == 0.0, 1.0)
    lab.spin_for(0.3)
    assert np.all(np.diff(stamps(states)) == MS)             # the output never broke off
    assert lab.spin_until(lambda: any(values(d)['drive_interval_worst_s'] > 1.1
                                      for d in perf), 2.5)
    assert any(d.status[0].level == DiagnosticStatus.WARN
               and 'drive stale' in d.status[0].message for d in perf)
    assert values(perf[-1])['drive_stale_events'] == 1.0


# -- bad measurement samples ------------------------------------------------------------------
def test_bad_measurements_are_dropped_by_reason_and_good_ones_kept_with_their_values(lab):
    """/rig/accel and /rig/torque reach the twin raw (read at their CDR offsets): NaN, a
    foreign frame, a stamp off the 1 ms grid, a second sample of the same instant and a
    sample the filter already passed are dropped and counted; the others keep x, y, the
    variances per axis (covariance[0] and [4], each unless not positive) and torque.z, an
    empty frame taken as the twin's."""
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import Imu
    twin = lab.add(TwinNode)
    probe = lab.probe()
    accel = probe.create_publisher(Imu, 'rig/accel', 100)
    torque = probe.create_publisher(WrenchStamped, 'rig/torque', 100)
    lab.spin_until(lambda: accel.get_subscription_count() and torque.get_subscription_count(),
                   5.0)
    base = (time.time_ns() // MS + 60_000) * MS      # on the grid, 60 s ahead: never late
    k0 = base // MS

    def imu(dt_ns, x=1.5, y=-2.5, var=0.01, frame='stator', var_y=0.04):
        m = Imu()
        set_stamp(m.header.stamp, base + dt_ns)
        m.header.frame_id = frame
        m.linear_acceleration.x, m.linear_acceleration.y = x, y
        m.linear_acceleration_covariance[0] = var
        m.linear_acceleration_covariance[4] = var if var_y is None else var_y
        accel.publish(m)

    def wrench(dt_ns, tz=3.25):
        m = WrenchStamped()
        set_stamp(m.header.stamp, base + dt_ns)
        m.header.frame_id = 'chuck'
        m.wrench.torque.z = tz
        torque.publish(m)
    imu(0)
    wrench(0)
    imu(0, x=9.0)                          # duplicate
    wrench(0, tz=9.0)                      # duplicate
    imu(MS, x=math.nan)                    # nan
    wrench(MS, tz=math.inf)                # nan
    imu(2 * MS, frame='chuck')             # wrong_frame
    imu(3 * MS, frame='', var=-1.0, var_y=None)  # kept; no variance
    imu(4 * MS + 300_000)                  # off_grid (more than a quarter period)
    imu(5 * MS - 200_000, x=0.5)           # kept, at sample 5
    assert lab.spin_until(lambda: sum(twin.meas_dropped.values()) >= 6
                          and len(twin._meas) >= 3, 5.0), (twin.meas_dropped, twin._meas)
    assert twin.meas_dropped == {'nan': 2, 'duplicate': 2, 'late': 0, 'off_grid': 1,
                                 'wrong_frame': 1}
    rows = {k - k0: row for k, row in twin._meas.items()}
    assert rows[0] == [1.5, -2.5, 3.25, 0.01, 0.04]
    assert rows[3][:2] == [1.5, -2.5] and all(math.isnan(v) for v in rows[3][2:])
    assert rows[5][0] == 0.5 and set(rows) == {0, 3, 5}
    assert lab.spin_until(lambda: twin.model_time_ns is not None, 5.0)
    past = twin.model_time_ns - 100 * MS - base
    imu(past)
    wrench(past)
    assert lab.spin_until(lambda: twin.meas_dropped['late'] == 2, 5.0), twin.meas_dropped
    # the filter weighs each axis by its own variance; a missing one is the configured noise
    z, r = twin._measurements(k0, 4)
    assert list(r[0, :2]) == [0.01, 0.04] and r[3, 0] == r[3, 1] == r[1, 0] > 0

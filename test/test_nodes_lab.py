"""The composed lab over ROS: drive -> rig -> DAQ nodes, and the twin following the drive."""
from __future__ import annotations

import numpy as np
import pytest

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from sensor_msgs.msg import Imu, JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from drill_twin.contract import UNMEASURED_AXIS_VARIANCE  # noqa: E402
from drill_twin.contract.stamps import stamp_to_ns  # noqa: E402
from drill_twin.nodes.rig import RigNode  # noqa: E402
from drill_twin.nodes.sensors import AccelerometerNode, StrainGaugeNode  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402
from drill_twin.nodes.twin import TwinNode  # noqa: E402

RATE = 1000.0
ENABLED = {'enabled_on_start': True}
AT_REST = {'initial.x': 0.0, 'initial.y': 0.0}   # exact equilibrium while the drive is still


def collect(node, msg_type, topic, depth=2000):
    got = []
    node.create_subscription(msg_type, topic, got.append, depth)
    return got


def command(lab, probe, value):
    pub = probe.create_publisher(Float64, 'drive/command', 10)
    assert lab.spin_until(lambda: pub.get_subscription_count() > 0, 5.0)
    pub.publish(Float64(data=value))
    return pub


def test_accelerometer_publishes_every_daq_sample_with_frame_and_covariance(lab):
    lab.add(ServoDriveNode, params=ENABLED)
    lab.add(RigNode)
    accel = lab.add(AccelerometerNode, params={'sensors.accel_noise': 0.05})
    gauge = lab.add(StrainGaugeNode)
    probe = lab.probe()
    imus = collect(probe, Imu, 'rig/accel')
    clock = probe.get_clock()
    arrivals = []                                    # (receipt time, stamp) of each sample
    probe.create_subscription(Imu, 'rig/accel', lambda m: arrivals.append(
        (clock.now().nanoseconds, stamp_to_ns(m.header.stamp))), 2000)
    torques = collect(probe, WrenchStamped, 'rig/torque')
    drive_states = collect(probe, JointState, 'drive/state')
    truth = collect(probe, JointState, 'rig/truth')
    command(lab, probe, 5.236)
    assert lab.spin_until(lambda: len(imus) > 100, 5.0)
    first = len(arrivals)
    lab.spin_for(2.0)
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in imus])
    # no sample lost or duplicated: stamps on the 1 ms grid, consecutive
    assert np.all(np.diff(stamps) == 1_000_000)
    # the published rate, by the stamps: exactly the DAQ rate (consecutive on the grid)
    assert (stamps[-1] - stamps[0]) / (len(stamps) - 1) == pytest.approx(1e9 / RATE)
    # and the stamps keep pace with the clock they are paced to: the median lag (receipt
    # minus stamp) of the second second equals that of the first. Blocks of 20 samples and
    # a loaded machine's scheduling delay single arrivals, not the median of ~1000; a node
    # delivering 10 % slow adds 0.1 s of lag per second, one 5 % fast is ahead of the clock
    recv, stamp = np.array(arrivals[first:], dtype=np.int64).T
    half = len(recv) // 2
    lag = (recv - stamp) / 1e9
    spacing = (np.median(recv[half:]) - np.median(recv[:half])) / 1e9
    pace = 1 - (np.median(lag[half:]) - np.median(lag[:half])) / spacing
    assert pace == pytest.approx(1.0, abs=0.05), (pace, spacing)
    assert lag.min() > 0                             # never stamped ahead of the clock
    m = imus[-1]
    assert m.header.frame_id == 'stator'
    assert m.orientation_covariance[0] == -1.0 and m.angular_velocity_covariance[0] == -1.0
    cov = np.array(m.linear_acceleration_covariance).reshape(3, 3)
    assert cov[0, 0] == cov[1, 1] == pytest.approx(0.05 ** 2)
    assert cov[2, 2] == UNMEASURED_AXIS_VARIANCE and m.linear_acceleration.z == 0.0
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
    # noise is there: readings scatter around the smooth truth
    ax = np.array([m.linear_acceleration.x for m in imus[-500:]])
    assert np.std(np.diff(ax)) > 0.05
    assert accel.published >= len(imus)
    # the strain gauge publishes the same samples
    assert len(torques) >= len(imus) - 40 and torques[-1].header.frame_id == 'shaft'
    assert gauge.published >= len(torques)
    tz = np.array([t.wrench.torque.z for t in torques])
    assert np.all(np.isfinite(tz))
    # the drive reports the rig's shaft torque as its effort (same number as /rig/truth)
    shaft = {stamp_to_ns(m.header.stamp): m.effort[2] for m in truth}
    efforts = [m.effort[0] for m in drive_states[-50:]]
    assert all(e != 0.0 for e in efforts)
    assert min(shaft.values()) <= min(efforts) and max(efforts) <= max(shaft.values())


def test_accelerometer_frame_is_a_parameter(lab):
    lab.add(ServoDriveNode)
    lab.add(RigNode)
    lab.add(AccelerometerNode, params={'sensors.accel_frame': 'chuck'})
    imus = collect(lab.probe(), Imu, 'rig/accel')
    assert lab.spin_until(lambda: len(imus) > 10, 5.0)
    assert imus[-1].header.frame_id == 'chuck'


def test_twin_follows_a_drive_speed_change(lab):
    lab.add(ServoDriveNode, params=ENABLED)
    twin = lab.add(TwinNode, params={'publish_rate': 100.0})
    probe = lab.probe()
    states = collect(probe, JointState, 'twin/state')
    perf = collect(probe, DiagnosticArray, 'twin/performance', 10)
    pub = command(lab, probe, 5.236)
    assert lab.spin_until(lambda: abs(twin.drive_speed - 5.236) < 1e-3, 3.0)
    n_before = len(states)
    pub.publish(Float64(data=10.472))
    assert lab.spin_until(lambda: abs(twin.drive_speed - 10.472) < 1e-3, 3.0)
    # while the drive accelerates the shaft winds up: twist = beta - phi < 0
    twist = np.array([m.position[2] for m in states[n_before:]])
    assert twist.min() < -0.01
    # output at publish_rate: 100 Hz stamps, 10 ms apart
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in states])
    assert np.all(np.diff(stamps) == 10_000_000)
    assert list(states[-1].name) == ['rotor_x', 'rotor_y', 'rotor_twist']
    assert lab.spin_until(lambda: len(perf) >= 2, 3.0)
    prev, values = ({kv.key: float(kv.value) for kv in d.status[0].values} for d in perf[-2:])
    # the real-time factor of the last window, by the model's accounting: the model never
    # runs ahead of the clock, and over a window it advances by the window's length plus
    # the backlog it started with less the one it ends with (exact up to the 6 digits
    # published and the microseconds between two clock reads); keeping up, both backlogs
    # are small, which bounds the factor both ways
    elapsed = (stamp_to_ns(perf[-1].header.stamp) - stamp_to_ns(perf[-2].header.stamp)) / 1e9
    assert values['backlog_skips'] == prev['backlog_skips'] == 0
    assert 0 <= prev['backlog_s'] < 0.2 and 0 <= values['backlog_s'] < 0.2, (prev, values)
    assert values['real_time_factor'] * elapsed == pytest.approx(
        elapsed + prev['backlog_s'] - values['backlog_s'], abs=2e-3)
    assert values['drive_speed_rad_s'] == pytest.approx(10.472, abs=1e-3)
    assert values['latency_worst_s'] < 0.5


def test_twin_prediction_matches_the_rig_with_the_same_parameters(lab):
    """Open loop: same parameters, same /drive/state messages -> the same trajectory.

    Both models start at rest in exact equilibrium (so it does not matter which tick
    each started on), integrate on the same epoch-aligned sample grid and take the drive
    speed at each sample time by the same deterministic interpolation of the same drive
    samples. The comparison is therefore exact up to floating-point reproducibility of
    one compiled kernel in one process: 1e-12 m is a bound with no physics in it, and any
    mismatch in timing or inputs shows as >= 1e-6 m within a second (the control twin
    with the mud switched off differs by millimetres).
    """
    lab.add(ServoDriveNode, params=ENABLED)
    # a generous drive_timeout keeps a loaded CI machine from switching one of them to
    # the hold-last-speed fallback, the one path where their inputs could differ
    same = {**AT_REST, 'drive_timeout': 5.0, 'estimator.enabled': False}
    rig = lab.add(RigNode, params=same)
    twin = lab.add(TwinNode, params=same)
    dry = lab.add(TwinNode, params={**same, 'mud.enabled': False}, namespace='dry',
                  cli_args=['--ros-args', '-r', 'drive/state:=/drive/state'])
    probe = lab.probe()
    truth = collect(probe, JointState, 'rig/truth', 5000)
    pred = collect(probe, JointState, 'twin/state', 5000)
    pred_dry = collect(probe, JointState, '/dry/twin/state', 5000)
    assert lab.spin_until(lambda: all(n.model_time_ns for n in (rig, twin, dry)), 5.0)
    command(lab, probe, 10.472)
    assert lab.spin_until(lambda: len(truth) > 2500 and len(pred) > 2500, 8.0)
    lab.spin_for(0.1)
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in truth}
    pairs = [(by_stamp[stamp_to_ns(m.header.stamp)], m) for m in pred
             if stamp_to_ns(m.header.stamp) in by_stamp]
    assert len(pairs) > 2000
    a = np.array([list(r.position) + list(r.velocity) + list(r.effort) for r, _ in pairs])
    b = np.array([list(p.position) + list(p.velocity) + list(p.effort) for _, p in pairs])
    assert np.abs(a[:, 0:2]).max() > 1e-4            # the rotor does move (mm orbit)
    assert np.abs(a - b).max() <= 1e-12
    # control: a twin with other parameters (dry annulus) visibly disagrees
    dry_pairs = [(by_stamp[stamp_to_ns(m.header.stamp)], m) for m in pred_dry
                 if stamp_to_ns(m.header.stamp) in by_stamp]
    assert len(dry_pairs) > 2000
    dx = max(abs(r.position[0] - d.position[0]) for r, d in dry_pairs)
    assert dx > 1e-4


def test_rig_without_a_drive_stays_at_rest_and_reports_stale(lab):
    rig = lab.add(RigNode, params={'drive_timeout': 0.2, **AT_REST})
    truth = collect(lab.probe(), JointState, 'rig/truth')
    assert lab.spin_until(lambda: len(truth) > 200, 5.0)
    assert rig.performance()['drive_stale'] == 1.0
    assert max(abs(v) for m in truth[-100:] for v in m.position) == 0.0

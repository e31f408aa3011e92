"""AnalysisNode: synthetic 50 rpm rig streams in, PSD / metrics / diagnostics out.

A private rclpy Context per test, one executor with the publisher node and the analysis
node, bounded spinning. The stamps are synthetic (a 200 Hz DAQ, 11 s of data published
faster than real time): the analysis runs on stamps, not on wall time.
"""
from __future__ import annotations

import math
import os
import re

import numpy as np
import pytest

os.environ['ROS_DOMAIN_ID'] = os.environ.get('DRILL_TWIN_TEST_DOMAIN',
                                             str(1 + os.getpid() % 100))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import Vector3Stamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import Imu, JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from conftest import spin_until  # noqa: E402
from drill_twin.errors import ConfigError  # noqa: E402
from drill_twin.analysis.live import PSD_ROWS  # noqa: E402
from drill_twin.nodes.analysis import AnalysisNode  # noqa: E402

NS = 1_000_000_000
T0 = 1_545_955_200 * NS
FS = 200.0
OMEGA = 5.236
F_DRIVE = OMEGA / (2 * math.pi)
R = 4e-3


@pytest.fixture
def ctx(ros_context):
    """The shared private Context of test/conftest.py."""
    return ros_context


@pytest.fixture
def lab(ctx):
    """(executor, analysis node, feeder node, publishers, received messages)."""
    ex = SingleThreadedExecutor(context=ctx)
    node = AnalysisNode(context=ctx, parameter_overrides=[
        Parameter('period', value=0.2), Parameter('window', value=10.0)])
    feeder = Node('analysis_test_feeder', context=ctx)
    qos = QoSProfile(depth=1000)
    pubs = {'accel': feeder.create_publisher(Imu, 'rig/accel', qos),
            'truth': feeder.create_publisher(JointState, 'rig/truth', qos),
            'drive': feeder.create_publisher(JointState, 'drive/state', qos)}
    got = {'psd': [], 'metrics': [], 'diag': [], 'filtered': []}
    feeder.create_subscription(Float64MultiArray, 'analysis/psd', got['psd'].append, 10)
    feeder.create_subscription(DiagnosticArray, 'analysis/metrics', got['metrics'].append, 10)
    feeder.create_subscription(DiagnosticArray, '/diagnostics', got['diag'].append, 10)
    feeder.create_subscription(Vector3Stamped, 'analysis/accel_filtered',
                               got['filtered'].append, 1000)
    ex.add_node(node)
    ex.add_node(feeder)
    spin_until(ex, lambda: all(p.get_subscription_count() for p in pubs.values()), 10)
    yield ex, node, feeder, pubs, got
    ex.shutdown(timeout_sec=1.0)
    node.destroy_node()
    feeder.destroy_node()


def publish_orbit(ex, node, pubs, seconds: float, nan_at=()) -> int:
    """Publish a 0.83 Hz forward whirl (accel + truth) and a 50 rpm drive state."""
    imu, truth, drive = Imu(), JointState(), JointState()
    imu.header.frame_id = 'chuck'                 # not the default: passed through
    truth.name = ['rotor_x', 'rotor_y', 'rotor_twist']
    drive.name = ['top_drive']
    n = int(seconds * FS)
    rng = np.random.default_rng(3)
    accel = node.core.accel['rig_accel'].raw.counts
    for k in range(n):
        t = T0 + int(k * NS / FS)
        sec, nsec = divmod(t, NS)
        th = OMEGA * k / FS
        x, y = R * math.cos(th), R * math.sin(th)
        for m in (imu, truth, drive):
            m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
        ax = -OMEGA ** 2 * x + 0.01 * rng.standard_normal()
        imu.linear_acceleration.x = math.nan if k in nan_at else ax
        imu.linear_acceleration.y = -OMEGA ** 2 * y + 0.01 * rng.standard_normal()
        truth.position = [x, y, 0.0]
        pubs['accel'].publish(imu)
        pubs['truth'].publish(truth)
        if k % 2 == 0:
            drive.position, drive.velocity, drive.effort = [th], [OMEGA], [0.0]
            pubs['drive'].publish(drive)
        if k % 100 == 99:  # let the analysis node keep up (bounded)
            target = k + 1
            spin_until(ex, lambda: sum(accel[c] for c in ('accepted', 'nan')) >= target, 5.0)
    spin_until(ex, lambda: sum(accel[c] for c in ('accepted', 'nan')) >= n, 5.0)
    return n


def values(status: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in status.values}


def test_psd_peaks_at_drive_frequency_and_metrics_arrive(lab):
    ex, node, _, pubs, got = lab
    n = publish_orbit(ex, node, pubs, 11.0)
    assert len(got['filtered']) > 0
    for key, box in got.items():
        if key != 'filtered':
            box.clear()
    # two passes: the second one sees a stream that has stopped
    assert spin_until(ex, lambda: got['psd'] and got['metrics'] and len(got['diag']) > 1,
                      5.0)
    psd = got['psd'][-1]
    rows_dim, bins_dim = psd.layout.dim
    assert rows_dim.label == ','.join(PSD_ROWS) and bins_dim.label == 'bins'
    mat = np.array(psd.data).reshape(rows_dim.size, bins_dim.size)
    f = mat[0]
    df = f[1] - f[0]
    assert df == pytest.approx(0.1)
    for row in ('rig_accel_x', 'rig_accel_y', 'truth_x'):
        peak = f[np.argmax(mat[PSD_ROWS.index(row)])]
        assert abs(peak - F_DRIVE) <= df, (row, peak)
    assert np.isnan(mat[PSD_ROWS.index('twin_accel_x')]).all()
    m = values(got['metrics'][-1].status[0])
    assert abs(float(m['rig_accel_dominant_frequency_hz']) - F_DRIVE) <= df
    assert float(m['drive_frequency_hz']) == pytest.approx(F_DRIVE, rel=1e-6)
    assert float(m['rig_accel_synchronous_ratio']) > 0.9
    assert float(m['truth_orbit_mean_radius_m']) == pytest.approx(R, rel=1e-6)
    assert m['truth_orbit_whirl_direction'] == 'forward'
    assert int(m['rig_accel_accepted']) == n
    diag = got['diag'][-1].status[0]
    assert diag.name == 'drill_twin/analysis'
    # No twin running and the feed has stopped: a warning, with the reasons.
    assert diag.level == DiagnosticStatus.WARN
    assert 'no new samples' in diag.message
    # The filtered stream: one Vector3Stamped per sample, same stamp and frame.
    assert node.core.accel['rig_accel'].filtered.counts['accepted'] == n
    filtered = got['filtered']
    assert [m.header.stamp.sec * NS + m.header.stamp.nanosec for m in filtered] == \
        [T0 + int(k * NS / FS) for k in range(n)]
    assert {m.header.frame_id for m in filtered} == {'chuck'}


def test_nan_samples_are_counted_not_fatal(lab):
    ex, node, _, pubs, got = lab
    publish_orbit(ex, node, pubs, 2.0, nan_at={10, 11, 200})
    n_diag = len(got['diag'])
    assert spin_until(ex, lambda: len(got['diag']) > n_diag, 5.0)
    v = values(got['diag'][-1].status[0])
    assert v['rig_accel_nan'] == '3'              # running total
    # Each report names the drops of its own period: together, all three.
    warned = [st for msg in got['diag'] for st in msg.status
              if st.level == DiagnosticStatus.WARN and 'non-finite' in st.message]
    reported = [int(re.search(r'dropped (\d+) non-finite', st.message).group(1))
                for st in warned]
    assert sum(reported) == 3
    assert node.core.accel['rig_accel'].raw.counts['accepted'] == 2 * int(FS) - 3


def test_parameters_out_of_range_are_rejected(lab):
    ex, node, *_ = lab
    (res,) = node.set_parameters([Parameter('window', value=1000.0)])
    assert not res.successful
    assert 'window' in res.reason and '1000' in res.reason and '600' in res.reason
    assert node.get_parameter('window').value == 10.0
    (res,) = node.set_parameters([Parameter('order', value=0)])
    assert not res.successful and 'order' in res.reason
    (res,) = node.set_parameters([Parameter('window', value=5.0)])
    assert res.successful and node.core.settings.window == 5.0
    # Cut-off against the measured rate: 200 Hz stream -> below 100 Hz.
    publish_orbit(ex, node, {k: v for k, v in lab[3].items()}, 0.5)
    (res,) = node.set_parameters([Parameter('cutoff', value=150.0)])
    assert not res.successful
    assert 'cutoff = 150.0 is out of range' in res.reason and '(0, 100)' in res.reason
    (res,) = node.set_parameters([Parameter('cutoff', value=10.0)])
    assert res.successful and node.core.accel['rig_accel'].settings.cutoff == 10.0


def test_out_of_range_start_up_value_is_refused(ctx):
    with pytest.raises(ConfigError, match=r'period = 100.0 is out of range: allowed range '
                                          r'\[0.05, 60\] s'):
        AnalysisNode(context=ctx, parameter_overrides=[Parameter('period', value=100.0)])

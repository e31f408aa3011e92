"""Recordings as arrays: columns, time bases, windows, sampling flags, missing topics.

Two kinds of input: a short ``drill-twin simulate`` file (what users analyse) and small
hand-written recordings that carry exactly the oddities a live or rosbag2 recording can
have (gaps, jitter, unset stamps, reordered joints, a different stamp clock, duplicates).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import load_quietly, simulated_recording
from drill_twin.recording.dataset import DatasetWarning, load_recording
from drill_twin.errors import AnalysisError, RecordingError
from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.writer import McapRecorder
from drill_twin.contract import CONTRACT, accel_covariance
from drill_twin.contract.messages import message_dict

T0 = 1_600_000_000_000_000_000  # ns


def imu(ts, frame, ax, ay, variance):
    return message_dict('/rig/accel', ts, {'ax': ax, 'ay': ay}, frame,
                        linear_acceleration_covariance=list(accel_covariance(variance)))


def rotor_joint_state(ts, *values):
    return message_dict('/rig/truth', ts, dict(zip(CONTRACT['/rig/truth'].column_names, values)))


@pytest.fixture(scope='module')
def sim(tmp_path_factory) -> Path:
    return simulated_recording(tmp_path_factory, 'ds', 3, 50)


def test_simulate_file_columns_rates_and_time_base(sim):
    rec = load_quietly(sim)
    assert rec.duration_s == pytest.approx(3.0)
    assert (rec.window_start_s, rec.window_end_s) == (0.0, pytest.approx(3.0))
    accel, truth, drive = rec['/rig/accel'], rec['/rig/truth'], rec['/drive/state']
    assert len(accel) == len(truth) == 3000 and len(drive) == 300
    assert accel.rate_hz == pytest.approx(1000.0) and drive.rate_hz == pytest.approx(100.0)
    assert not any(s.irregular for t, s in rec.streams.items() if t != '/drive/command')
    assert set(accel.columns) == {'ax', 'ay', 'az'}
    assert set(truth.columns) == {'x', 'y', 'twist', 'xd', 'yd', 'twist_rate', 'contact_fx',
                                  'contact_fy', 'shaft_torque'}
    assert set(drive.columns) == {'phi', 'omega', 'effort'}
    assert set(rec['/twin/mud_force'].columns) == {'fx', 'fy', 'fz', 'tx', 'ty', 'tz'}
    assert rec['/drive/command']['command'][0] == pytest.approx(50 * np.pi / 30)
    assert accel.time_source == 'header' and accel.frame_id == 'stator'
    assert rec['/drive/command'].time_source == 'log'
    assert accel.t_ns.dtype == np.int64
    # simulate stamps = log times, so the clock offset is 0 and t0 is the first log time
    assert rec.clock_offset_ns == 0
    assert accel.t_s(rec.t0_ns)[[0, -1]] == pytest.approx([0.001, 3.0])
    assert set(rec.missing) == {'/twin/state', '/twin/accel', '/twin/innovation'}


def test_columns_equal_the_decoded_messages(sim):
    rec = load_quietly(sim)
    xs, efforts, stamps = [], [], []
    for _, _, _, _, msg in iter_messages(sim, topics=['/rig/truth']):
        xs.append(msg.position[0])
        efforts.append(msg.effort[2])
        stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    truth = rec['/rig/truth']
    np.testing.assert_array_equal(truth['x'], xs)
    np.testing.assert_array_equal(truth['shaft_torque'], efforts)
    np.testing.assert_array_equal(truth.t_ns, stamps)


def test_window_selects_by_time_from_the_start(sim):
    rec = load_quietly(sim, start_s=1.0, end_s=2.0)
    accel = rec['/rig/accel']
    t = accel.t_s(rec.t0_ns)
    assert len(accel) == 1000
    assert t[0] >= 1.0 and t[-1] < 2.0
    assert (rec.window_start_s, rec.window_end_s) == (1.0, 2.0)
    assert '/drive/command' in rec.missing          # commanded once, at 0 s
    clipped = load_quietly(sim, start_s=2.5, end_s=99.0)
    assert clipped.window_end_s == pytest.approx(3.0)
    assert len(clipped['/rig/accel']) == 501        # 2.500 s to 3.000 s, both kept


@pytest.mark.parametrize('start, end, match', [
    (2.0, 1.0, 'empty time window'),
    (1.0, 1.0, 'empty time window'),
    (5.0, None, 'empty time window.*3.000 s long'),
    (-1.0, None, 'start_s must be a finite time >= 0'),
    (None, float('nan'), 'end_s must be a finite time'),
])
def test_bad_windows_are_refused(sim, start, end, match):
    with pytest.raises(AnalysisError, match=match):
        load_recording(sim, start, end)


def test_missing_and_non_mcap_files(tmp_path):
    with pytest.raises(RecordingError, match='cannot open recording'):
        load_recording(tmp_path / 'nope.mcap')
    text = tmp_path / 'notes.mcap'
    text.write_text('not a recording\n')
    with pytest.raises(RecordingError, match='not an MCAP file'):
        load_recording(text)


def test_truncated_file_loads_what_is_there(sim, tmp_path):
    cut = tmp_path / 'cut.mcap'
    data = sim.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    with pytest.warns(RecordingWarning):
        rec = load_recording(cut)
    assert 0 < len(rec['/rig/accel']) < 3000
    assert any('summary' in w or 'truncated' in w or 'cut off' in w for w in rec.warnings)


def test_bag_directory(sim, tmp_path):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'bag_0.mcap').write_bytes(sim.read_bytes())
    rec = load_quietly(bag)
    assert len(rec['/rig/accel']) == 3000


# -- hand-written recordings ------------------------------------------------------------------
def _odd_recording(path: Path, clock_shift_ns: int = 0) -> dict:
    """1 kHz accel with a gap and jitter, joints out of order, unset drive stamps, extras."""
    rng = np.random.default_rng(3)
    n = 2000
    t_log = T0 + np.arange(1, n + 1) * 1_000_000
    keep = np.ones(n, dtype=bool)
    keep[1000:1050] = False                                       # a 50 ms gap
    jitter = np.zeros(n, dtype=np.int64)
    jitter[::7] = 30_000                                          # 30 us late, 1 in 7
    with McapRecorder(path) as rec:
        for topic, type_name in (('/rig/accel', 'sensor_msgs/msg/Imu'),
                                 ('/rig/truth', 'sensor_msgs/msg/JointState'),
                                 ('/drive/state', 'sensor_msgs/msg/JointState'),
                                 ('/drive/command', 'std_msgs/msg/Float64'),
                                 ('/analysis/orbit', 'geometry_msgs/msg/PointStamped')):
            rec.add_channel(topic, type_name)
        rec.write('/drive/command', {'data': 5.0}, int(t_log[0]))
        for k in np.flatnonzero(keep):
            ts = int(t_log[k] + jitter[k]) + clock_shift_ns
            ax = float(np.sin(2 * np.pi * 2.0 * k / 1000))
            rec.write('/rig/accel', imu(ts, 'stator', ax, -ax, 1e-4), int(t_log[k]))
            msg = rotor_joint_state(ts, 1e-3 * k, 2e-3 * k, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            msg['name'] = ['rotor_y', 'rotor_twist', 'rotor_x']     # a different order
            msg['position'] = [2e-3 * k, 0.1, 1e-3 * k]
            msg['effort'] = []                                       # not reported
            rec.write('/rig/truth', msg, int(t_log[k]))
            if k % 10 == 0:
                rec.write('/drive/state', {'header': {'stamp': {'sec': 0, 'nanosec': 0}},
                                           'name': ['top_drive'], 'position': [0.001 * k],
                                           'velocity': [5.0 + rng.normal(0, 1e-3)],
                                           'effort': [0.0]}, int(t_log[k]))
        rec.write('/analysis/orbit', {'point': {'x': 1.0}}, int(t_log[-1]))
    return {'t_log': t_log, 'keep': keep}


def test_gaps_jitter_joint_order_and_unset_stamps(tmp_path):
    path = tmp_path / 'odd.mcap'
    _odd_recording(path)
    with pytest.warns(DatasetWarning) as caught:
        rec = load_recording(path)
    text = ' '.join(str(w.message) for w in caught)
    assert 'irregular sampling' in text and 'gap' in text
    assert 'no /rig/torque' in text                     # an expected rig topic is missing
    assert 'header stamps are not set' in text          # /drive/state
    accel = rec['/rig/accel']
    assert accel.rate_hz == pytest.approx(1000.0)       # median interval, not the mean
    assert accel.n_gaps == 1 and accel.max_gap_s == pytest.approx(0.051, abs=1e-4)
    assert accel.irregular
    # joints found by name, whatever their order; absent efforts are NaN
    truth = rec['/rig/truth']
    k = np.arange(5)
    np.testing.assert_allclose(truth['x'][:5], 1e-3 * k)
    np.testing.assert_allclose(truth['y'][:5], 2e-3 * k)
    assert np.isnan(truth['contact_fx']).all()
    drive = rec['/drive/state']
    assert drive.time_source == 'log' and drive.rate_hz == pytest.approx(100.0)
    assert rec.other_topics == ('/analysis/orbit',)
    # uniform(): a grid at the median rate over the same span, interpolated
    t_u, cols = accel.uniform(['ax'])
    assert np.all(np.diff(t_u) > 0)
    assert np.diff(t_u).max() - np.diff(t_u).min() <= 1
    assert t_u[0] == accel.t_ns[0] and abs(int(t_u[-1]) - int(accel.t_ns[-1])) < 1_000_000
    assert cols['ax'].size == t_u.size and abs(t_u.size - 2000) <= 1  # 2 s at 1 kHz
    # across the gap the grid is filled by straight lines between its edges
    inside = (t_u > accel.t_ns[999]) & (t_u < accel.t_ns[1000])
    assert inside.sum() in (50, 51)                    # 50 lost samples, grid offset
    edges = accel['ax'][[999, 1000]]
    assert np.all((cols['ax'][inside] - edges.min()) * (cols['ax'][inside] - edges.max()) <= 0)


def test_log_times_join_the_stamp_clock(tmp_path):
    """Nodes on simulated time: stamps 5 s behind the receive times (log times)."""
    path = tmp_path / 'shifted.mcap'
    info = _odd_recording(path, clock_shift_ns=-5_000_000_000)
    rec = load_quietly(path)
    assert rec.clock_offset_ns == pytest.approx(-5e9, abs=1e5)
    # /drive/state and /drive/command (log-timed) land on the stamp clock of /rig/accel
    t_cmd = rec['/drive/command'].t_ns[0]
    assert abs(int(t_cmd) - (int(info['t_log'][0]) - 5_000_000_000)) < 100_000
    assert abs(int(rec['/drive/state'].t_ns[0]) - int(rec['/rig/accel'].t_ns[0])) < 100_000
    assert rec['/rig/accel'].t_s(rec.t0_ns)[0] == pytest.approx(0.0, abs=1e-4)


def test_out_of_order_and_duplicate_stamps(tmp_path):
    path = tmp_path / 'dup.mcap'
    stamps = [3, 1, 2, 2, 4, 5, 6, 7, 8, 9]
    with McapRecorder(path) as rec:
        rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
        for j, s in enumerate(stamps):
            rec.write('/rig/accel', imu(T0 + s * 1_000_000, 'stator', float(s), 0.0, 1e-4),
                      T0 + (j + 1) * 1_000_000)
    rec = load_quietly(path)
    accel = rec['/rig/accel']
    assert accel.reordered and accel.n_dropped == 1 and accel.irregular
    np.testing.assert_array_equal(accel['ax'], [1, 2, 3, 4, 5, 6, 7, 8, 9])
    assert np.all(np.diff(accel.t_ns) > 0)


def test_a_recording_without_contract_topics_is_an_error(tmp_path):
    path = tmp_path / 'other.mcap'
    with McapRecorder(path) as rec:
        rec.add_channel('/chatter', 'std_msgs/msg/Float64')
        rec.write('/chatter', {'data': 1.0}, T0)
    with pytest.raises(AnalysisError, match='no message of /drive/command'):
        load_recording(path)


def _assert_same(a, b) -> None:
    assert set(a.streams) == set(b.streams)
    for topic, sa in a.streams.items():
        sb = b[topic]
        np.testing.assert_array_equal(sa.t_ns, sb.t_ns, err_msg=topic)
        assert list(sa.columns) == list(sb.columns), topic
        for c in sa.columns:
            np.testing.assert_array_equal(sa[c], sb[c], err_msg=f'{topic} {c}')
        assert (sa.frame_id, sa.time_source) == (sb.frame_id, sb.time_source), topic


def test_raw_cdr_fast_path_equals_the_decoder(sim, tmp_path):
    """The byte-layout reader gives exactly what mcap_ros2's decoder gives."""
    _assert_same(load_quietly(sim), load_quietly(sim, fast=False))
    odd = tmp_path / 'odd.mcap'
    _odd_recording(odd)                       # reordered joints, empty effort sequences
    _assert_same(load_quietly(odd), load_quietly(odd, fast=False))


def test_layout_change_falls_back_to_the_decoder(tmp_path):
    """Joint names and frame ids that change mid-stream (same or other byte length)."""
    path = tmp_path / 'change.mcap'
    with McapRecorder(path) as rec:
        rec.add_channel('/rig/truth', 'sensor_msgs/msg/JointState')
        rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
        for k in range(40):
            ts = T0 + (k + 1) * 1_000_000
            msg = rotor_joint_state(ts, 1e-3 * k, 2e-3 * k, 0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0)
            if k >= 20:                        # same byte length, swapped x and y
                msg['name'] = ['rotor_y', 'rotor_x', 'rotor_twist']
                msg['position'] = [2e-3 * k, 1e-3 * k, 0.0]
            rec.write('/rig/truth', msg, ts)
            rec.write('/rig/accel', imu(ts, 'stator' if k < 30 else 'chuck', 1.0 * k, 0.0,
                                        1e-4), ts)
    fast, slow = load_quietly(path), load_quietly(path, fast=False)
    _assert_same(fast, slow)
    np.testing.assert_allclose(fast['/rig/truth']['x'], 1e-3 * np.arange(40))
    np.testing.assert_allclose(fast['/rig/accel']['ax'], np.arange(40.0))

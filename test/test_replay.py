"""Replay: schedule, filters, loop, /clock, truncated files, bag directories."""
import shutil
import time

import numpy as np
import pytest

from drill_twin.cli.main import main
from drill_twin.errors import ConfigError
from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.summary import summary
from drill_twin.recording.replay import Replayer, ReplayOptions, parse_remap


@pytest.fixture(scope='module')
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp('rec') / 'run.mcap'
    assert main(['simulate', '--duration', '3', '--speed-rpm', '50', '--out', str(path),
                 '--no-progress']) == 0
    return path


def _replay(path, **kw):
    got = []
    r = Replayer(str(path), ReplayOptions(**kw),
                 lambda topic, t, data: got.append((topic, time.monotonic(), data)))
    stats = r.run()
    return r, stats, got


def test_every_message_once_with_original_spacing(recording):
    info = summary(recording)
    r, stats, got = _replay(recording, topics=['/rig/accel', '/drive/state'])
    assert stats.published == {'/rig/accel': info['topics']['/rig/accel']['count'],
                               '/drive/state': info['topics']['/drive/state']['count']}
    # inter-arrival of the 1 kHz stream follows the recording, 1 ms on average; typical
    # lateness is well under a millisecond (bench/bench_replay.py reports the p99; on
    # a loaded machine they reach tens of ms, so they are not asserted here)
    t = np.array([w for topic, w, _ in got if topic == '/rig/accel'])
    assert np.mean(np.diff(t)) == pytest.approx(1e-3, rel=0.02)
    assert stats.lateness_summary()['median_ms'] < 5.0


def test_rate_two_halves_the_wall_time(recording):
    _, one, _ = _replay(recording, duration=2.0, topics=['/drive/state'])
    _, two, _ = _replay(recording, duration=2.0, rate=2.0, topics=['/drive/state'])
    # /drive/state at 100 Hz: first to last message spans 1.99 s of recording time
    # the span follows the schedule; 10 % leaves room for a late last message on a
    # loaded machine, while a wrong rate factor (1 or 4 instead of 2) still fails
    assert one.span_s == pytest.approx(1.99, rel=0.1)
    assert two.span_s == pytest.approx(1.99 / 2, rel=0.1)
    assert one.published == two.published


def test_window_filters_and_remap(recording):
    r, stats, got = _replay(recording, start_offset=1.0, duration=0.5, rate=10.0,
                            exclude=['/rig/torque', '/twin/mud_force'],
                            remap=parse_remap(['/rig/accel:=/old/accel']))
    assert '/rig/torque' not in stats.published and '/twin/mud_force' not in stats.published
    assert '/old/accel' in stats.published and '/rig/accel' not in stats.published
    assert stats.published['/old/accel'] == 500              # 0.5 s at 1 kHz
    assert set(r.channels) >= {'/old/accel', '/drive/state'}


def test_loop_plays_again(recording):
    got = []
    r = Replayer(str(recording), ReplayOptions(loop=True, rate=20.0, topics=['/drive/state']),
                 lambda topic, t, data: got.append(data))
    import threading
    th = threading.Thread(target=r.run)
    th.start()
    deadline = time.monotonic() + 10
    while r.stats.loops < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    r.stop()
    th.join(5)
    n = summary(recording)['topics']['/drive/state']['count']
    assert r.stats.loops >= 2 and len(got) >= 2 * n
    assert got[n] == got[0]                                    # the second pass starts over


def test_a_pause_during_a_wait_delays_the_waiting_message_by_its_length(recording):
    # /drive/state every 10 ms at rate 0.02: one message every 0.5 s of wall time. A pause
    # of 1 s that begins 0.1 s after the first message moves the second to 1.5 s; the old
    # wait kept the due time it computed before the pause and published it at the resume
    got = []
    r = Replayer(str(recording), ReplayOptions(rate=0.02, duration=0.025,
                                               topics=['/drive/state']),
                 lambda topic, t, data: got.append(time.monotonic()))
    import threading
    th = threading.Thread(target=r.run)
    th.start()
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.001)
    time.sleep(0.1)
    r.pause()
    paused_at = time.monotonic()
    time.sleep(1.0)
    r.resume()
    resumed_at = time.monotonic()
    th.join(10)
    assert len(got) >= 2
    pause = resumed_at - paused_at
    # the second message waits out its interval (0.5 s) plus the pause, never less
    assert got[1] - got[0] >= 0.5 + pause - 0.02, (got[1] - got[0], pause)
    assert got[1] - resumed_at >= 0.3


def test_timing_by_header_stamp(tmp_path, recording):
    """A recording whose log times lag the stamps by a jittery delay replays on the stamps."""
    from drill_twin.recording.reader import iter_raw
    from drill_twin.recording.writer import McapRecorder
    out = tmp_path / 'jitter.mcap'
    rng = np.random.default_rng(0)
    with McapRecorder(out) as rec:
        rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
        for topic, type_name, log, pub, data, _ in iter_raw(recording, ['/rig/accel'],
                                                            None, None):
            rec.write_raw(topic, data, log + int(rng.uniform(0, 20e6)), pub)
    _, stats, got = _replay(out, timing='stamp', duration=1.0)
    from drill_twin.recording.cdr import header_stamp_ns
    stamps = [header_stamp_ns(d) for _, _, d in got]
    assert stamps == sorted(stamps)                            # published in stamp order
    t = np.array([w for _, w, _ in got])
    # on schedule: wall time tracks the stamps (not the jittered log times) to ~ms
    resid = (t - t[0]) - (np.array(stamps) - stamps[0]) * 1e-9
    assert np.median(np.abs(resid - np.median(resid))) < 2e-3
    _, _, got_log = _replay(out, timing='log', duration=1.0)
    stamps_log = [header_stamp_ns(d) for _, _, d in got_log]
    assert stamps_log != sorted(stamps_log)                    # log order is jittered


def test_truncated_file_replays_its_readable_part(tmp_path, recording):
    cut = tmp_path / 'cut.mcap'
    data = recording.read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3])
    with pytest.warns(RecordingWarning):
        r, stats, got = _replay(cut, rate=50.0)
    assert 0 < sum(stats.published.values()) < sum(
        t['count'] for t in summary(recording)['topics'].values())


def test_bag_directory_with_metadata(tmp_path, recording):
    bag = tmp_path / 'bag'
    bag.mkdir()
    shutil.copy(recording, bag / 'bag_0.mcap')
    (bag / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n'
        '  relative_file_paths: [bag_0.mcap]\n')
    _, stats, _ = _replay(bag, rate=50.0, topics=['/drive/state'])
    assert stats.published['/drive/state'] == summary(recording)['topics']['/drive/state'][
        'count']


def test_chunk_reader_gives_the_index_readers_messages_in_its_order(tmp_path, recording):
    """The replay reads indexed files chunk by chunk; messages and order are the mcap
    library's log-time order, also when chunks overlap in log time (jittered log times)."""
    from drill_twin.recording.reader import iter_raw
    from drill_twin.recording.replay import _raw_messages
    from drill_twin.recording.writer import McapRecorder
    out = tmp_path / 'overlap.mcap'
    rng = np.random.default_rng(1)
    with McapRecorder(out) as rec:
        for topic in ('/rig/accel', '/drive/state'):
            rec.add_channel(topic, summary(recording)['topics'][topic]['type'])
        for topic, _, log, pub, data, _ in iter_raw(recording, ['/rig/accel', '/drive/state']):
            rec.write_raw(topic, data, log + int(rng.uniform(0, 300e6)), pub)
        # (a late message in every chunk: chunks overlap in log time)
    for path in (recording, out):
        topics = ['/rig/accel', '/drive/state']
        for lo, hi in ((0, 2**62), (summary(path)['start_ns'] + 10**9,
                                    summary(path)['start_ns'] + 2 * 10**9)):
            want = [(t, ty, log, d) for t, ty, log, _, d, _ in iter_raw(path, topics, lo, hi)]
            got = list(_raw_messages(str(path), topics, lo, hi))
            assert len(got) == len(want) > 0 and got == want, path


def _consumer(rate_hz):
    """A consumer taking ``rate_hz`` messages per second in a thread: (backlog, stop)."""
    import threading
    published, taken = [0], [0]
    stop = threading.Event()

    def take():
        t0 = time.monotonic()
        while not stop.wait(0.001):
            taken[0] = min(published[0], int((time.monotonic() - t0) * rate_hz))
    threading.Thread(target=take, daemon=True).start()
    return published, lambda: published[0] - taken[0], stop


def test_flow_control_holds_the_replay_while_the_consumer_lags(recording):
    # /rig/accel at 1 kHz replayed at rate 4 into a consumer that takes 1.5 k messages/s:
    # the replay holds whenever 40 are outstanding, so it runs at ~1.5, and the clock
    # never runs backwards nor ahead of the message it waits for
    published, backlog, stop = _consumer(1500)
    clock, sent = [], []

    def publish(topic, type_name, data):
        published[0] += 1
        sent.append(r.position_ns)
    r = Replayer(str(recording), ReplayOptions(rate=4.0, duration=1.5,
                                               topics=['/rig/accel']), publish,
                 clock=lambda t: clock.append((t, len(sent))))
    r.flow_control(backlog, 40)
    t_msgs = [t for _, _, t, _ in r._read()]
    try:
        stats = r.run()
    finally:
        stop.set()
    assert stats.published == {'/rig/accel': len(t_msgs)} and len(t_msgs) > 1400
    assert stats.holds > 0 and stats.held_s > 0.2 and stats.stalls == 0
    # the most ever outstanding: the bound plus the messages between two looks
    from drill_twin.recording.replay import BACKLOG_EVERY
    assert stats.max_backlog <= 40 + BACKLOG_EVERY
    # what the summary reports: ~1.5 (the consumer's pace), not the requested 4
    assert 1.0 < stats.effective_rate < 2.2, stats.effective_rate
    ticks = [t for t, _ in clock]
    assert ticks == sorted(ticks)
    for t, n in clock:            # a tick after n messages: not past message n + 1
        if n < len(t_msgs):
            assert t <= t_msgs[n]


def test_flow_control_gives_up_on_a_consumer_that_never_takes(recording, monkeypatch):
    from drill_twin.recording import replay
    monkeypatch.setattr(replay, 'HOLD_STALL_S', 0.2)
    r = Replayer(str(recording), ReplayOptions(rate=5.0, duration=0.5,
                                               topics=['/rig/accel']), lambda *a: None)
    r.flow_control(lambda: sum(r.stats.published.values()), 100)
    n = len(list(r._read()))
    stats = r.run()
    assert stats.published == {'/rig/accel': n}             # everything, once
    # stalled at 100, 200...: the messages it never takes are left out of the count
    assert stats.stalls == 4 and stats.held_s == pytest.approx(0.8, abs=0.3)


def test_flow_control_refuses_a_bound_below_one(recording):
    r = Replayer(str(recording), ReplayOptions(), lambda *a: None)
    with pytest.raises(ConfigError, match='backlog bound = 0 is out of range'):
        r.flow_control(lambda: 0, 0)


@pytest.mark.parametrize('kw,frag', [({'rate': 0}, 'rate = 0'),
                                     ({'timing': 'wall'}, "timing = 'wall'"),
                                     ({'start_offset': -1}, 'start_offset = -1')])
def test_bad_options(kw, frag):
    with pytest.raises(ConfigError, match=frag):
        ReplayOptions(**kw)


def test_start_offset_past_the_end(recording):
    with pytest.raises(ConfigError, match='past the end'):
        Replayer(str(recording), ReplayOptions(start_offset=100.0), lambda *a: None)


# -- the ROS node ---------------------------------------------------------------------------
def test_node_publishes_with_stored_qos_and_drives_sim_time(lab, recording):
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from drill_twin.nodes.replay import ReplayNode
    probe = lab.probe()
    received = []
    probe.create_subscription(JointState, '/drive/state', received.append,
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    sim = lab.probe('sim_time_user')
    sim.set_parameters([Parameter('use_sim_time', value=True)])
    node = lab.add(ReplayNode, params={'file': str(recording), 'clock': True,
                                       'rate': 2.0})
    lab.spin_until(lambda: probe.count_publishers('/drive/state') > 0, 5)
    lab.spin_for(0.3)                       # discovery, so nothing is published unseen
    node.start()
    assert lab.spin_until(node.finished.is_set, 10)
    lab.spin_until(lambda: len(received) >= 300, 2)
    assert len(received) == summary(recording)['topics']['/drive/state']['count']
    # the use_sim_time node's clock followed /clock into the recording's time
    now = sim.get_clock().now().nanoseconds
    start = summary(recording)['start_ns']
    assert start + 2.0e9 < now <= start + 3.1e9


def test_record_replay_rerecord_keeps_messages_and_timing(lab, recording, tmp_path):
    """Replay into the live recorder: every message comes back, with its spacing."""
    from rclpy.parameter import Parameter

    from drill_twin.recording.reader import iter_raw
    from drill_twin.nodes.recorder import RecorderNode
    from drill_twin.nodes.replay import ReplayNode
    topics = ['/rig/accel', '/rig/truth', '/drive/state', '/drive/command']
    out = tmp_path / 'again.mcap'
    rec = lab.add(RecorderNode, params={'output': str(out)})
    node = ReplayNode(context=lab.context, parameter_overrides=[
        Parameter('file', value=str(recording)),
        Parameter('topics', Parameter.Type.STRING_ARRAY, topics)])
    lab.nodes.append(node)
    lab.executor.add_node(node)
    assert lab.spin_until(lambda: set(topics) <= set(rec.recorded_topics), 5)
    node.start()
    assert lab.spin_until(node.finished.is_set, 15)
    lab.spin_for(0.5)
    rec.close()
    orig = {t: [] for t in topics}
    for topic, _, log_ns, _, data, _ in iter_raw(recording, topics):
        orig[topic].append((log_ns, data))
    again = {t: [] for t in topics}
    for topic, _, log_ns, _, data, _ in iter_raw(out, topics):
        again[topic].append((log_ns, data))
    for topic in topics:
        assert [d for _, d in again[topic]] == [d for _, d in orig[topic]], topic
    # inter-arrival timing of the 1 kHz stream: the re-recorded log times keep the
    # original spacing; measured here: median error ~0.01 ms, 99 % within a few ms
    a = np.diff([t for t, _ in orig['/rig/accel']]) * 1e-6
    b = np.diff([t for t, _ in again['/rig/accel']]) * 1e-6
    err = np.abs(b - a)
    print(f'inter-arrival error: median {np.median(err):.4f} ms, p99 '
          f'{np.percentile(err, 99):.3f} ms, max {err.max():.2f} ms')
    assert np.median(err) < 0.5                       # ms
    assert np.sum(b) == pytest.approx(np.sum(a), rel=0.01)   # no drift over the run


# -- begin only once the graph's subscriptions are matched ---------------------------------
SUBSCRIBER = """
import time, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Imu
from drill_twin.nodes.qos import reliable
rclpy.init()
node = Node('early_subscriber')
got = []
node.create_subscription(Imu, '/rig/accel', lambda m: got.append(m.header.stamp.sec),
                         reliable(1000))
print('ready', flush=True)
end, last = time.monotonic() + 60, None
while time.monotonic() < end and len(got) < 10000 and not (last and time.monotonic() - last > 3):
    n = len(got)
    rclpy.spin_once(node, timeout_sec=0.05)
    last = time.monotonic() if len(got) > n else last
print(len(got), min(got) if got else 0, flush=True)
"""


@pytest.fixture(scope='module')
def future_accel(tmp_path_factory):
    """A 10 s, 1 kHz /rig/accel recording imported from a DAQ CSV stamped in 2031."""
    d = tmp_path_factory.mktemp('future')
    t = np.arange(10_000) / 1000.0
    np.savetxt(d / 'acc.csv', np.column_stack([t, np.sin(t), np.cos(t)]), delimiter=',',
               header='t,ax,ay', comments='', fmt='%.6g')
    (d / 'm.yaml').write_text('time: {column: t, unit: s}\nstart_time: 2031-05-01T00:00:00Z\n'
                              'topics:\n  /rig/accel: {x: {column: ax, unit: g}, '
                              'y: {column: ay, unit: g}}\n')
    out = d / 'acc.mcap'
    assert main(['import', str(d / 'acc.csv'), '--mapping', str(d / 'm.yaml'),
                 '--out', str(out)]) == 0
    return out


@pytest.mark.slow
def test_subscriber_running_before_the_replay_gets_every_message(future_accel):
    import subprocess
    import sys
    sub = subprocess.Popen([sys.executable, '-c', SUBSCRIBER], stdout=subprocess.PIPE,
                           text=True)
    try:
        assert sub.stdout.readline().strip() == 'ready'
        time.sleep(2.0)                        # it runs (and is discovered) before us
        assert main(['replay', str(future_accel), '--no-progress']) == 0
        count, first_sec = map(int, sub.communicate(timeout=60)[0].split())
    finally:
        sub.kill()
    assert count == 10_000
    assert first_sec == 1935360000             # 2031-05-01T00:00:00Z: the first message


def test_wait_for_subscribers_gives_up_with_a_log_line(lab, future_accel, capfd):
    from drill_twin.nodes.replay import ReplayNode
    node = lab.add(ReplayNode, params={'file': str(future_accel), 'wait_subscribers': 1,
                                       'match_timeout': 0.3, 'delay': 0.2,
                                       'duration': 0.05})
    began = time.monotonic()
    node.start()
    assert lab.spin_until(node.finished.is_set, 10)
    assert node.replayer.stats.published == {'/rig/accel': 50}
    assert node.replayer.stats.first_publish - began >= 0.5        # timeout + delay
    assert ('subscriptions not matched after 0.3 s: /rig/accel (0 of 1); publishing anyway'
            in capfd.readouterr().err)


def test_replay_command_sets_up_the_middleware_as_every_executable(recording, monkeypatch,
                                                                    capfd):
    # drill-twin replay runs nodes.runtime.prepare_middleware before rclpy.init: without a
    # profile of the user's it points Fast DDS at the package's (2 s participant lease)
    from drill_twin.nodes import runtime
    for var in runtime.PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.delenv('DRILL_TWIN_DDS_SETUP', raising=False)
    monkeypatch.delenv('RMW_IMPLEMENTATION', raising=False)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')  # restored afterwards
    assert main(['replay', str(recording), '--duration', '0.05', '--rate', '5',
                 '--topics', '/drive/state', '--match-timeout', '0', '--no-progress']) == 0
    import os
    path = os.environ.get(runtime.PROFILE_VARS[0])
    assert path and open(path).read() == runtime.FASTDDS_PROFILE
    assert 'replayed' in capfd.readouterr().out

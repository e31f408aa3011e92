"""Recordings read by other people's readers: Foxglove's, rosbags, and rosbag2's conventions.

* **Foxglove.** ``test/js/read_mcap.mjs`` reads a file with the npm packages Foxglove's app
  decodes ROS 2 recordings with (``@mcap/core``, ``@mcap/support``, ``@foxglove/rosmsg``,
  ``@foxglove/rosmsg2-serialization``; versions pinned in ``test/js/package-lock.json``),
  through the indexed reader and through the streaming reader. Every message of every
  channel must decode, and the first and last message of each channel must equal, field
  for field, what ``rosbags`` (an independent Python decoder, with its own copy of the
  Jazzy definitions) decodes from the same bytes.
  The packages are installed with ``npm ci`` on first use (Node.js >= 20 and npm needed:
  without them these tests fail, they do not skip).
* **rosbag2.** :func:`check_rosbag2_conventions` applies what ``rosbag2_storage_mcap``
  (Jazzy, ``mcap_storage.cpp``: ``read_metadata``) and ``rosbag2_storage``'s YAML decoders
  require of a file they open, read with the ``mcap`` package's record reader. ``ros2 bag``
  itself is not on PyPI, so this checks the documented contract, not the program.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore

from drill_twin.cli.main import main
from drill_twin.contract import DRIVE_JOINT, ROTOR_JOINTS, TOPICS

JS_DIR = Path(__file__).resolve().parent / 'js'
NODE_MAJOR_MIN = 20
SIM_TOPICS = ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque', '/rig/truth',
              '/twin/mud_force', '/twin/contact_force')
LIVE_TOPICS = set(TOPICS) | {
    '/rig/samples', '/rig/performance', '/twin/performance', '/analysis/accel_filtered',
    '/analysis/twin_accel_filtered', '/analysis/psd', '/analysis/metrics', '/diagnostics'}


# -- Foxglove's readers ------------------------------------------------------------------------
def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f'{name} not found: the Foxglove reader tests need Node.js >= '
                    f'{NODE_MAJOR_MIN} with npm on PATH (Debian: apt-get install nodejs npm)')
    return path


@pytest.fixture(scope='session')
def foxglove():
    """A function ``read(*paths) -> {path: {'indexed': ..., 'stream': ...}}``."""
    node, npm = _tool('node'), _tool('npm')
    version = subprocess.run([node, '--version'], capture_output=True, text=True,
                             check=True).stdout.strip()
    major = int(re.match(r'v(\d+)', version).group(1))
    if major < NODE_MAJOR_MIN:
        pytest.fail(f'node {version} is too old: @foxglove/rosmsg2-serialization needs '
                    f'>= {NODE_MAJOR_MIN}')
    lock = hashlib.sha256((JS_DIR / 'package-lock.json').read_bytes()).hexdigest()
    stamp = JS_DIR / 'node_modules' / '.drill_twin_lock_sha256'
    if not stamp.is_file() or stamp.read_text() != lock:
        done = subprocess.run([npm, 'ci', '--no-audit', '--no-fund', '--ignore-scripts',
                               '--loglevel=error'], cwd=JS_DIR, capture_output=True,
                              text=True, timeout=600)
        if done.returncode != 0:
            pytest.fail(f'npm ci in {JS_DIR} failed:\n{done.stdout}\n{done.stderr}')
        stamp.write_text(lock)

    def read(*paths: Path) -> dict:
        done = subprocess.run([node, str(JS_DIR / 'read_mcap.mjs'), *map(str, paths)],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return {Path(k): v for k, v in json.loads(done.stdout).items()}

    return read


# -- an independent Python decoding to compare with ----------------------------------------------
def _plain(obj):
    """rosbags message -> JSON-like Python, spelled as read_mcap.mjs spells it."""
    if hasattr(obj, '__dataclass_fields__'):
        return {k: _plain(getattr(obj, k)) for k in obj.__dataclass_fields__
                if k != '__msgtype__' and not k.isupper()}
    if hasattr(obj, 'tolist'):
        return _plain(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return 'NaN' if math.isnan(obj) else ('Infinity' if obj > 0 else '-Infinity')
    if isinstance(obj, int) and not isinstance(obj, bool) and abs(obj) > 2 ** 53 - 1:
        return str(obj)
    return obj


def _rosbags_ends(path: Path) -> dict:
    """topic -> (message count, first message, last message), decoded by rosbags.

    rosbags decodes with its own copy of the Jazzy definitions, not the file's schema
    text, so a schema that does not describe the payload shows up as a difference.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    out: dict = {}
    with open(path, 'rb') as f:
        for schema, channel, message in make_reader(f).iter_messages():
            msg = _plain(store.deserialize_cdr(message.data, schema.name))
            n, first, _ = out.get(channel.topic, (0, msg, None))
            out[channel.topic] = (n + 1, first, msg)
    return out


def _mcap_counts(path: Path) -> dict:
    with open(path, 'rb') as f:
        info = make_reader(f).get_summary()
    return {c.topic: info.statistics.channel_message_counts.get(cid, 0)
            for cid, c in info.channels.items()}


def check_foxglove_reads_everything(seen: dict, path: Path) -> dict:
    """Assertions common to every recording; returns {topic: channel entry} (indexed read)."""
    indexed, stream = seen['indexed'], seen['stream']
    for how in (indexed, stream):
        assert how['header']['profile'] == 'ros2'
        assert how['problems'] == []
    assert stream['footer'] and stream['bytes_left'] == 0
    channels = {c['topic']: c for c in indexed['channels']}
    assert {c['topic']: c['count'] for c in stream['channels']} == \
        {t: c['count'] for t, c in channels.items()}
    counts = _mcap_counts(path)
    ends = _rosbags_ends(path)
    assert set(channels) == set(counts)
    for topic, c in channels.items():
        assert (c['error_count'], c['errors']) == (0, []), topic
        assert c['message_encoding'] == 'cdr' and c['schema_encoding'] == 'ros2msg'
        assert {'offered_qos_profiles', 'topic_type_hash'} <= set(c['metadata']), topic
        assert c['count'] == counts[topic], topic
        if c['count']:
            n, first, last = ends[topic]
            assert n == c['count'], topic
            assert c['first'] == first, topic
            assert c['last'] == last, topic
    return channels


def check_contract_fields(channels: dict) -> None:
    """The contract's joint names, frames and covariance convention, as Foxglove decodes them."""
    for topic, type_name in TOPICS.items():
        if topic in channels:
            assert channels[topic]['schema_name'] == type_name, topic
    for topic in ('/rig/truth', '/twin/state'):
        if topic in channels:
            msg = channels[topic]['first']
            assert msg['name'] == list(ROTOR_JOINTS) and msg['header']['frame_id'] == 'stator'
            assert len(msg['position']) == len(msg['velocity']) == len(msg['effort']) == 3
    if '/drive/state' in channels:
        msg = channels['/drive/state']['first']
        assert msg['name'] == [DRIVE_JOINT]
        assert len(msg['position']) == len(msg['velocity']) == len(msg['effort']) == 1
    for topic in ('/rig/accel', '/twin/accel'):
        if topic in channels:
            msg = channels[topic]['first']
            assert msg['header']['frame_id'] in ('stator', 'chuck')
            assert msg['orientation_covariance'][0] == -1
            assert msg['angular_velocity_covariance'][0] == -1
            assert msg['linear_acceleration']['z'] == 0
            assert msg['linear_acceleration_covariance'][8] == 1e9
    if '/rig/torque' in channels:
        msg = channels['/rig/torque']['first']
        assert msg['header']['frame_id'] == 'shaft'
        assert msg['wrench']['force'] == {'x': 0, 'y': 0, 'z': 0}


# -- rosbag2's conventions -------------------------------------------------------------------
#: what rmw's *_from_str accept, per policy (rmw/qos_string_conversions.c)
RMW_POLICIES = {
    'history': {'system_default', 'keep_last', 'keep_all', 'unknown'},
    'reliability': {'system_default', 'reliable', 'best_effort', 'unknown', 'best_available'},
    'durability': {'system_default', 'transient_local', 'volatile', 'unknown',
                   'best_available'},
    'liveliness': {'system_default', 'automatic', 'manual_by_topic', 'unknown',
                   'best_available'},
}
RMW_TIME_KEYS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def _check_qos_text(text: str, where: str) -> list:
    """rosbag2_storage ``to_rclcpp_qos_vector`` + ``convert<rclcpp::QoS>::decode`` (v9)."""
    if text == '':
        return []
    profiles = yaml.safe_load(text)
    assert isinstance(profiles, list), where
    for p in profiles:
        for key, allowed in RMW_POLICIES.items():
            assert isinstance(p[key], str) and p[key] in allowed, (where, key, p[key])
        assert isinstance(p['depth'], int) and p['depth'] >= 0, where
        for key in RMW_TIME_KEYS:
            assert set(p[key]) == {'sec', 'nsec'}, (where, key)
            assert all(isinstance(v, int) and v >= 0 for v in p[key].values()), (where, key)
        assert isinstance(p['avoid_ros_namespace_conventions'], bool), where
    return profiles


def _check_bag_metadata(text: str) -> dict:
    """``YAML::convert<rosbag2_storage::BagMetadata>::decode`` of ``serialized_metadata``."""
    meta = yaml.safe_load(text)
    version = meta['version']
    assert isinstance(version, int) and version >= 9  # string QoS policies
    assert meta['storage_identifier'] == 'mcap'
    assert isinstance(meta['duration']['nanoseconds'], int)
    assert isinstance(meta['starting_time']['nanoseconds_since_epoch'], int)
    assert isinstance(meta['message_count'], int)
    for topic in meta['topics_with_message_count']:
        tm = topic['topic_metadata']
        assert all(isinstance(tm[k], str) for k in ('name', 'type', 'serialization_format',
                                                    'type_description_hash'))
        assert isinstance(tm['offered_qos_profiles'], list)  # a sequence from version 9 on
        _check_qos_text(yaml.safe_dump(tm['offered_qos_profiles']) if tm['offered_qos_profiles']
                        else '', tm['name'])
        assert isinstance(topic['message_count'], int)
    assert all(isinstance(p, str) for p in meta['relative_file_paths'])
    assert isinstance(meta['compression_format'], str)
    assert isinstance(meta['compression_mode'], str)
    for f in meta['files']:
        assert isinstance(f['path'], str) and isinstance(f['message_count'], int)
        assert isinstance(f['starting_time']['nanoseconds_since_epoch'], int)
        assert isinstance(f['duration']['nanoseconds'], int)
    assert isinstance(meta['custom_data'], dict)
    assert isinstance(meta['ros_distro'], str)
    return meta


def check_rosbag2_conventions(path: Path) -> None:
    """What ``rosbag2_storage_mcap`` (Jazzy) needs to open ``path`` and list its topics."""
    with open(path, 'rb') as f:
        reader = make_reader(f)
        header, info = reader.get_header(), reader.get_summary()
        f.seek(0)
        records = {m.name: m for m in make_reader(f).iter_metadata()}
    assert header.profile == 'ros2'  # McapWriterOptions("ros2")
    assert info is not None, 'no summary section'
    assert info.statistics is not None, 'read_metadata() dereferences the Statistics record'
    for cid, channel in info.channels.items():
        schema = info.schemas.get(channel.schema_id)
        assert schema is not None, f'"Could not find schema for topic {channel.topic}"'
        assert re.fullmatch(r'[A-Za-z]\w*/msg/[A-Za-z]\w*', schema.name), schema.name
        assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
        _check_qos_text(channel.metadata['offered_qos_profiles'], channel.topic)
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_'), channel.topic
    # the bag metadata is looked up through the summary's metadata index; the last
    # 'rosbag2' record read wins
    assert [m.name for m in info.metadata_indexes].count('rosbag2') >= 1
    assert 'rosbag2' in records
    meta = _check_bag_metadata(records['rosbag2'].metadata['serialized_metadata'])
    assert meta['message_count'] == info.statistics.message_count
    listed = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert listed == {c.topic: info.statistics.channel_message_counts.get(cid, 0)
                      for cid, c in info.channels.items()}


# -- the recordings ----------------------------------------------------------------------------
@pytest.fixture(scope='module')
def simulated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('foreign') / 'sim.mcap'
    assert main(['simulate', '--duration', '2', '--speed-rpm', '100', '--out', str(out),
                 '--no-progress']) == 0
    return out


def test_simulated_recording_decodes_in_foxglove_readers(foxglove, simulated):
    seen = foxglove(simulated)[simulated]
    channels = check_foxglove_reads_everything(seen, simulated)
    assert set(channels) == set(SIM_TOPICS)
    assert all(channels[t]['count'] > 0 for t in SIM_TOPICS)
    check_contract_fields(channels)
    for topic, c in channels.items():  # offline, log time = stamp
        if topic != '/drive/command':
            assert c['stamp_equals_log_time'] == c['count'], topic
    assert seen['indexed']['compression'] == ['zstd']
    assert seen['indexed']['rosbag2_metadata'], 'Foxglove sees no rosbag2 metadata record'


def test_simulated_recording_follows_rosbag2_conventions(simulated):
    check_rosbag2_conventions(simulated)


@pytest.mark.slow
def test_live_lab_recording_decodes_in_foxglove_readers(foxglove, tmp_path):
    """The recorder's output: every topic of the running lab, ``/rosout`` and the rest."""
    rec = tmp_path / 'live.mcap'
    assert main(['lab', '--duration', '3', '--speed-rpm', '100', '--record', str(rec),
                 '--no-report']) == 0
    channels = check_foxglove_reads_everything(foxglove(rec)[rec], rec)
    assert LIVE_TOPICS <= set(channels)
    assert all(channels[t]['count'] > 0 for t in LIVE_TOPICS), \
        {t: channels[t]['count'] for t in LIVE_TOPICS}
    check_contract_fields(channels)
    samples = channels['/rig/samples']['first']
    assert samples['layout']['dim'][1]['label'].startswith('t_sec,t_nsec,x,y,')
    check_rosbag2_conventions(rec)

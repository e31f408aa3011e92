"""Bad files: ``analyze``, ``replay`` and ``import`` end with one line (exit 2) naming the file
and what is wrong, or give a partial result with a warning -- never a traceback, a hang, or
an exception other than a DrillTwinError escaping the command (issue "Reliability", item 5).

The recordings are real ``drill-twin simulate`` output damaged on purpose (empty,
truncated at every record boundary, bytes flipped in chunk payloads, headers and the
summary/footer), MCAP files of another profile or with schemas that lie, paths that are
no recording at all, bag directories with broken metadata; and DAQ exports (CSV/MAT) with
the usual ways of being wrong. The random damage is in test_fuzz_readers.py.
"""
from __future__ import annotations

import contextlib
import io
import json
import re
import struct
import threading
import warnings
import zlib
from pathlib import Path

from mcap.opcode import Opcode
from mcap.writer import Writer
import numpy as np
import pytest
from scipy.io import savemat

from drill_twin.cli.main import main
from drill_twin.contract import msgdefs
from drill_twin.recording.dataset import DatasetWarning, load_recording
from drill_twin.errors import RecordingError
from drill_twin.contract.qos import qos_profile_yaml
from drill_twin.recording import cdr
from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.reader import iter_messages, iter_raw
from drill_twin.recording.summary import summary
from drill_twin.recording.writer import McapRecorder
from drill_twin.recording.replay import Replayer, ReplayOptions

CALL_LIMIT_S = 60.0
#: rcutils' console lines ("[INFO] [1797...] [replay]: ..."), written to fd 2 by the nodes
ROS_LOG = re.compile(r'^\[(DEBUG|INFO|WARN|ERROR|FATAL)\] \[')


# --------------------------------------------------------------------------- helpers

def bounded(fn, limit: float = CALL_LIMIT_S):
    """``fn()`` in a thread; a call still running after ``limit`` s fails as a hang."""
    box: dict = {}

    def target() -> None:
        try:
            box['result'] = fn()
        except BaseException as exc:  # re-raised below, in the test's thread
            box['error'] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        pytest.fail(f'still running after {limit:g} s (a hang)')
    if 'error' in box:
        raise box['error']
    return box['result']


def run_cli(capture, *argv: str) -> tuple[int, str, str]:
    """Run ``drill-twin ARGV``; check the bad-file contract on stderr.

    Exit 0 or 2 only; every stderr line is ``drill-twin CMD: warning: ...`` or (last, on
    exit 2) ``drill-twin CMD: error: ...`` -- one line per message, no Python traceback or
    raw warning. Anything but a DrillTwinError escaping cli.main fails the test by itself.
    ``capture`` is capsys, or capfd for ``replay`` (rclpy's executor wants a real stderr);
    ROS log lines are left out of the check.
    """
    capture.readouterr()
    rc = bounded(lambda: main(list(argv)))
    out, err = capture.readouterr()
    cmd = argv[0]
    err = '\n'.join(line for line in err.splitlines() if not ROS_LOG.match(line))
    lines = err.splitlines()
    assert rc in (0, 2), (rc, err)
    assert 'Traceback' not in err
    assert all(line.startswith((f'drill-twin {cmd}: warning: ', f'drill-twin {cmd}: error: '))
               for line in lines), lines
    if rc == 2:
        assert lines and lines[-1].startswith(f'drill-twin {cmd}: error: '), lines
        assert sum(line.startswith(f'drill-twin {cmd}: error: ') for line in lines) == 1
    return rc, out, err


def error_line(err: str) -> str:
    return err.splitlines()[-1]


def replay_core(path, **options) -> tuple[int, list[str]]:
    """The core Replayer at 1000x on a short window: (messages published, warnings)."""
    opts = {'rate': 1000.0, 'duration': 0.2, **options}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        r = bounded(lambda: Replayer(str(path), ReplayOptions(**opts), lambda *a: None))
        stats = bounded(r.run)
    return sum(stats.published.values()), [str(w.message) for w in caught]


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every record up to and including the footer."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from('<BQ', data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
        if opcode == Opcode.FOOTER:
            break
    return out


def encode(type_name: str, msg: dict) -> bytes:
    return cdr.encoder(type_name)(msg)


def imu_bytes(n: int) -> list[bytes]:
    return [encode('sensor_msgs/msg/Imu', {
        'header': {'stamp': {'sec': 1, 'nanosec': i * 1_000_000}, 'frame_id': 'stator'},
        'linear_acceleration': {'x': 1.0}}) for i in range(n)]


def write_mcap(path: Path, profile: str = 'ros2', channels=()) -> Path:
    """An MCAP file written with the plain mcap Writer: channels are (topic, schema name,
    schema encoding, schema text, message encoding, payloads), 1 kHz from t = 1 s."""
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile=profile, library='test_bad_files')
        for topic, name, s_enc, text, m_enc, payloads in channels:
            sid = w.register_schema(name, s_enc, text)
            cid = w.register_channel(topic, m_enc, sid,
                                     {'offered_qos_profiles': qos_profile_yaml()})
            for i, p in enumerate(payloads):
                t = 1_000_000_000 + i * 1_000_000
                w.add_message(cid, t, p, t)
        w.finish()
    return path


@pytest.fixture(scope='module')
def run5(tmp_path_factory) -> Path:
    """5 s of the virtual rig: 25 501 messages in 5 zstd chunks."""
    path = tmp_path_factory.mktemp('bad') / 'run5.mcap'
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(['simulate', '--duration', '5', '--out', str(path), '--no-progress']) == 0
    return path


# --------------------------------------------------------------------------- not a recording

NOT_MCAP = {
    'zero bytes': b'',
    'text': b'this is a text file, not a recording\n' * 20,
    'magic only': b'\x89MCAP0\r\n',
    'magic and noise': b'\x89MCAP0\r\n' + bytes(range(256)) * 4,
    'header cut off': b'\x89MCAP0\r\n\x01' + struct.pack('<Q', 65) + b'\x04\x00\x00\x00ro',
}


@pytest.mark.parametrize('name', list(NOT_MCAP))
def test_non_mcap_content_is_one_line_naming_the_file(tmp_path, capsys, name):
    path = tmp_path / 'x.mcap'
    path.write_bytes(NOT_MCAP[name])
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and str(path) in error_line(err) and 'MCAP' in error_line(err)
    for reader in (summary, lambda p: list(iter_raw(p)), load_recording):
        with pytest.raises(RecordingError, match='MCAP'):
            bounded(lambda: reader(path))
    with pytest.raises(RecordingError, match='MCAP'):
        replay_core(path)


def test_truncated_header_says_truncated(tmp_path):
    path = tmp_path / 'x.mcap'
    path.write_bytes(NOT_MCAP['header cut off'])
    with pytest.raises(RecordingError, match='cut off inside its header record'):
        summary(path)


@pytest.mark.parametrize('kind', ['missing', 'empty directory', 'directory of text',
                                  'directory named .mcap'])
def test_paths_that_are_no_recording(tmp_path, capsys, kind):
    path = tmp_path / ('thing.mcap' if kind == 'directory named .mcap' else 'thing')
    if kind != 'missing':
        path.mkdir()
    if kind == 'directory of text':
        (path / 'notes.txt').write_text('x')
        (path / 'fake.mcap').write_text('not mcap')
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and str(path) in error_line(err)
    with pytest.raises(RecordingError, match='cannot open|directory'):
        summary(path)
    with pytest.raises(RecordingError):
        replay_core(path)


@pytest.mark.parametrize('metadata, match', [
    (b'- a\n- b\n', 'not rosbag2 bag metadata'),              # AttributeError before
    (b'rosbag2_bagfile_information: [1]\n', 'not rosbag2 bag metadata'),
    (b'rosbag2_bagfile_information: {relative_file_paths: [1, 2]}\n', 'list of file names'),
    (b'rosbag2_bagfile_information: {relative_file_paths: x.mcap}\n', 'list of file names'),
    (b': : [bad yaml', 'unreadable bag metadata'),             # was a multi-line message
    (bytes(range(128, 256)), 'unreadable bag metadata'),       # UnicodeDecodeError before
    (b'rosbag2_bagfile_information: {relative_file_paths: [gone.mcap]}\n', 'gone.mcap'),
])
def test_bag_directory_with_broken_metadata(tmp_path, capsys, run5, metadata, match):
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'run.mcap').write_bytes(run5.read_bytes())
    (bag / 'metadata.yaml').write_bytes(metadata)
    with pytest.raises(RecordingError, match=match):
        list(iter_raw(bag))
    rc, _, err = run_cli(capsys, 'analyze', str(bag), '--out', str(tmp_path / 'o'))
    assert rc == 2 and match in error_line(err) and str(bag) in error_line(err)


def test_bag_directory_with_foreign_or_empty_metadata_reads_its_mcap_files(tmp_path, run5):
    for text in ('', 'foo: 1\n'):
        bag = tmp_path / f'bag{len(text)}'
        bag.mkdir()
        (bag / 'run.mcap').write_bytes(run5.read_bytes())
        (bag / 'metadata.yaml').write_text(text)
        assert sum(1 for _ in iter_raw(bag)) == 25501


# --------------------------------------------------------------------------- profile, empty

@pytest.mark.parametrize('profile', ['', 'ros1'])
def test_wrong_profile(tmp_path, capsys, profile):
    path = write_mcap(tmp_path / 'p.mcap', profile, [
        ('/drive/command', 'std_msgs/msg/Float64', 'ros2msg',
         msgdefs.schema_text('std_msgs/msg/Float64').encode(), 'cdr',
         [encode('std_msgs/msg/Float64', {'data': 1.0})] * 20)])
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and f"profile {profile!r}, not 'ros2'" in error_line(err)
    with pytest.raises(RecordingError, match='profile'):
        replay_core(path)


@pytest.mark.parametrize('channels', [0, 1])
def test_empty_recording(tmp_path, capfd, channels):
    """A finished recording without messages. The Replayer used to die with ValueError
    (``min()`` of nothing) -- a traceback from ``drill-twin replay``."""
    path = tmp_path / 'empty.mcap'
    with McapRecorder(path) as rec:
        if channels:
            rec.add_channel('/rig/accel', 'sensor_msgs/msg/Imu')
    rc, _, err = run_cli(capfd, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and 'holds no messages' in error_line(err)
    with pytest.raises(RecordingError, match='no readable message to replay'):
        replay_core(path)
    rc, _, err = run_cli(capfd, 'replay', str(path), '--no-progress')
    assert rc == 2 and str(path) in error_line(err)


# --------------------------------------------------------------------------- truncation

@pytest.mark.parametrize('around', [
    (0,), pytest.param((-9, -1, 1, 9), marks=pytest.mark.slow)])
def test_truncated_at_every_record_boundary(tmp_path, run5, around):
    """Cut at every record boundary of the file (slow: and 1 and 9 bytes either side): each
    read is an error or a prefix of the messages with a RecordingWarning -- all of them
    once the cut is past the last chunk."""
    data = run5.read_bytes()
    whole = tmp_path / 'data_section.mcap'       # the messages in file order (no index)
    whole.write_bytes(data[:_summary_start(data)])
    with pytest.warns(RecordingWarning):
        full = [(t, ts, d) for t, _, ts, _, d, _ in iter_raw(whole)]
    assert len(full) == 25501
    cuts = sorted({pos + k for pos, _, _ in records(data) for k in around
                   if 0 < pos + k < len(data) - 8})
    assert len(cuts) >= 60 * len(around)
    last_chunk_end = max(pos + 9 + n for pos, op, n in records(data) if op == Opcode.CHUNK)
    path = tmp_path / 'cut.mcap'
    partial = errors = 0
    for cut in cuts:
        path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            try:
                got = bounded(lambda: [(t, ts, d) for t, _, ts, _, d, _ in iter_raw(path)])
                info = bounded(lambda: summary(path))
            except RecordingError:
                errors += 1
                assert cut < 600, f'cut at {cut}: an error after the first record'
                continue
        assert any(issubclass(w.category, RecordingWarning) for w in caught), cut
        assert got == full[:len(got)] and info['message_count'] == len(got), cut
        assert not info['indexed']
        assert (len(got) < len(full)) == (cut < last_chunk_end), cut
        partial += len(got) < len(full)
    assert partial >= 25 * len(around) and errors <= 3 * len(around)


def test_truncated_recording_analyzes_and_replays_what_is_there(tmp_path, capsys, run5):
    data = run5.read_bytes()
    path = tmp_path / 'cut.mcap'
    path.write_bytes(data[:int(0.62 * len(data))])        # 3 of 5 chunks survive
    rc, out, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 0 and 'warning: ' in err and 'recover()' in err
    doc = json.loads((tmp_path / 'o' / 'summary.json').read_text())
    assert 2.0 < doc['runs'][0]['window']['end_s'] < 4.0
    n, caught = replay_core(path, duration=None)
    assert 15000 < n < 25501 and any('cut off' in w for w in caught)


def test_replay_cli_prints_warnings_on_one_line(tmp_path, capfd, run5):
    """``drill-twin replay`` used to print raw Python warnings (file:line + source line),
    the same one twice."""
    path = tmp_path / 'cut.mcap'
    path.write_bytes(run5.read_bytes()[:400_000])
    rc, out, err = run_cli(capfd, 'replay', str(path), '--rate', '1000', '--no-progress')
    assert rc == 0 and 'replayed' in out
    warned = [line for line in err.splitlines() if 'warning' in line]
    assert len(warned) == 1 and 'cut off' in warned[0], err


# --------------------------------------------------------------------------- corrupted bytes

def _chunk_offsets(data: bytes) -> list[int]:
    return [pos for pos, op, _ in records(data) if op == Opcode.CHUNK]


def _summary_start(data: bytes) -> int:
    return struct.unpack_from('<Q', data, len(data) - 8 - 20)[0]


def test_flipped_byte_in_a_chunk_of_an_indexed_file(tmp_path, capsys, run5):
    """Damage inside an indexed file is an error that names the file and recover()."""
    data = bytearray(run5.read_bytes())
    data[_chunk_offsets(data)[2] + 5000] ^= 0x10
    path = tmp_path / 'bad.mcap'
    path.write_bytes(bytes(data))
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and 'damaged data in an indexed recording' in error_line(err)
    assert str(path) in error_line(err) and 'recover()' in error_line(err)
    with pytest.raises(RecordingError, match='damaged data'):
        replay_core(path, duration=None)


@pytest.mark.parametrize('where', ['payload', 'compression', 'uncompressed size', 'crc',
                                   'record length'])
def test_damaged_chunk_of_an_unfinished_file_is_skipped(tmp_path, capsys, run5, where):
    """Without a summary the linear reader skips the damaged chunk with a warning."""
    data = bytearray(run5.read_bytes())
    chunk = _chunk_offsets(data)[1]
    body = chunk + 9
    if where == 'payload':
        data[body + 40 + 3000:body + 40 + 3016] = b'\xff' * 16
    elif where == 'compression':
        data[body + 32:body + 36] = b'zstX'
    elif where == 'uncompressed size':
        data[body + 16:body + 24] = struct.pack('<Q', 2 ** 62)   # no giant allocation
    elif where == 'crc':
        data[body + 24] ^= 0xff
    else:
        data[chunk + 1:chunk + 9] = struct.pack('<Q', 2 ** 40)     # runs past the end
    data = data[:_summary_start(data) - 20]                      # unfinished: no summary
    path = tmp_path / 'bad.mcap'
    path.write_bytes(bytes(data))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        n = sum(1 for _ in bounded(lambda: list(iter_raw(path))))
    texts = [str(w.message) for w in caught]
    assert 0 < n <= 25501 and texts
    if where == 'record length':
        assert n < 25501 // 3 and any('cut off' in t for t in texts)  # chunk 0 only
    elif where == 'uncompressed size':  # zstd trusts its frame's content size: no damage
        assert n == 25501
    else:
        assert any(f'damaged record (opcode 6) at byte {chunk}' in t for t in texts), texts
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 0 and 'warning' in err


def test_damaged_summary_is_read_linearly_with_a_warning(tmp_path, capsys, run5):
    """A damaged summary section (here: a schema's text) is caught by the footer's CRC and
    the data read without it. Before, the damaged schema text from the summary was used
    and every Imu message failed to decode (RecordingError)."""
    data = bytearray(run5.read_bytes())
    at = data.find(b'sensor_msgs/msg/Imu', _summary_start(data))
    data[at + 40:at + 60] = b'\xff' * 20
    path = tmp_path / 'bad.mcap'
    path.write_bytes(bytes(data))
    with pytest.warns(RecordingWarning, match='summary section fails its CRC'):
        assert sum(1 for _ in iter_messages(path)) == 25501
    with pytest.warns(RecordingWarning, match='fails its CRC'):
        info = summary(path)
    assert not info['indexed'] and info['message_count'] == 25501
    assert info['topics']['/rig/accel']['type'] == 'sensor_msgs/msg/Imu'
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 0 and 'fails its CRC' in err


@pytest.mark.parametrize('field, value', [
    ('summary_start', 2 ** 64 - 1), ('summary_start', 12345), ('summary_start', 0),
    ('crc', 1), ('opcode', 0x7f)])
def test_damaged_footer_is_read_linearly_with_a_warning(tmp_path, run5, field, value):
    """A finished file whose footer is unusable is read linearly -- before, silently (no
    warning although ``indexed`` was False)."""
    data = bytearray(run5.read_bytes())
    foot = len(data) - 8 - 29
    if field == 'summary_start':
        data[foot + 9:foot + 17] = struct.pack('<Q', value)
    elif field == 'crc':
        data[foot + 25:foot + 29] = struct.pack('<I', value)
    else:
        data[foot] = value
    path = tmp_path / 'bad.mcap'
    path.write_bytes(bytes(data))
    with pytest.warns(RecordingWarning, match='the recording is finished but'):
        info = summary(path)
    assert not info['indexed'] and info['message_count'] == 25501
    with pytest.warns(RecordingWarning):
        assert sum(1 for _ in iter_raw(path)) == 25501


def test_damaged_summary_with_no_crc_is_an_error_or_a_full_read(tmp_path, run5):
    """Writers may leave the summary CRC at 0; then a damaged chunk index must still end in
    a RecordingError, a correct read or a read that warns it is partial -- not a crash, and
    not messages lost without a word."""
    data = bytearray(run5.read_bytes())
    data[len(data) - 8 - 4:len(data) - 8] = b'\0\0\0\0'
    start = _summary_start(data)
    index = [pos for pos, op, _ in records(data) if op == Opcode.CHUNK_INDEX and pos > start]
    outcomes = set()
    for pos in index[:3]:
        for off, value in ((9 + 16, 2 ** 40), (9 + 16, 1), (9 + 24, 5), (9 + 0, 2 ** 63)):
            bad = bytearray(data)
            bad[pos + off:pos + off + 8] = struct.pack('<Q', value)
            path = tmp_path / 'bad.mcap'
            path.write_bytes(bytes(bad))
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter('always')
                try:
                    n = sum(1 for _ in bounded(lambda: list(iter_raw(path))))
                    bounded(lambda: summary(path))
                except RecordingError:
                    outcomes.add('error')
                    continue
            # a read that lost messages is a partial result: it must say so
            warned = any(issubclass(w.category, RecordingWarning) for w in caught)
            assert n == 25501 or warned, f'{n} of 25501 messages, no warning ({pos}+{off})'
            outcomes.add('read' if n == 25501 else 'short, warned')
    assert 'error' in outcomes, outcomes


# --------------------------------------------------------------------------- wrong schemas

IMU = 'sensor_msgs/msg/Imu'
F64 = 'std_msgs/msg/Float64'


def _schema_case(tmp_path, name, s_enc, text, m_enc, payloads, topic='/rig/accel'):
    return write_mcap(tmp_path / 's.mcap', 'ros2', [(topic, name, s_enc, text, m_enc,
                                                     payloads)])


def test_schema_that_does_not_match_the_bytes(tmp_path, capsys):
    """Imu schema, Float64 bytes: the decoder fails -- one line naming topic and time."""
    f64 = [encode(F64, {'data': float(i)}) for i in range(100)]
    path = _schema_case(tmp_path, IMU, 'ros2msg', msgdefs.schema_text(IMU).encode(), 'cdr',
                        f64)
    with pytest.raises(RecordingError, match="cannot decode a sensor_msgs/msg/Imu message on "
                                             "'/rig/accel' at log time 1000000000 ns"):
        list(iter_messages(path))
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and str(path) in error_line(err)
    assert replay_core(path)[0] == 100   # replay republishes bytes, it does not decode


@pytest.mark.parametrize('text', [b'float64\n', b'this is } not = a msg\n', b'\xff\xfe\x00',
                                  b'int32 x\n===\nMSG: nope\n'])
def test_garbage_schema_text(tmp_path, capsys, text):
    """Unparseable schema text is a RecordingError with the parser's complaint in the same
    line; before, the vendored rosidl parser also printed 'Error with: ...' to stderr."""
    path = _schema_case(tmp_path, IMU, 'ros2msg', text, 'cdr', imu_bytes(100))
    capsys.readouterr()
    with pytest.raises(RecordingError, match="cannot parse the schema of '/rig/accel'"):
        list(iter_messages(path))
    assert capsys.readouterr().err == ''
    # the fast loader reads Imu by type name and byte layout, so the data still loads
    with pytest.warns(DatasetWarning, match='no /drive/state'):
        assert len(load_recording(path, fast=True)['/rig/accel']) == 100
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 0


def test_unknown_message_type(tmp_path, capsys):
    payload = b'\x00\x01\x00\x00' + struct.pack('<di', 1.5, 3)
    path = _schema_case(tmp_path, 'foo_msgs/msg/Bar', 'ros2msg', b'float64 a\nint32 b\n', 'cdr',
                        [payload] * 50, topic='/foo')
    assert [m.a for *_, m in iter_messages(path)] == [1.5] * 50
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and 'the recording has /foo' in error_line(err)
    assert replay_core(path)[0] == 50


def test_json_encoded_channel(tmp_path, capsys):
    path = _schema_case(tmp_path, IMU, 'jsonschema', b'{"type": "object"}', 'json',
                        [b'{"linear_acceleration": {"x": 1}}'] * 50)
    with pytest.warns(RecordingWarning, match='not CDR'):
        assert list(iter_messages(path)) == []
    assert list(iter_raw(path)) == []
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2 and str(path) in error_line(err)
    assert replay_core(path)[0] == 0


def test_channel_without_schema(tmp_path, capsys):
    path = tmp_path / 's.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros2', library='t')
        cid = w.register_channel('/rig/accel', 'cdr', 0, {})
        for i, p in enumerate(imu_bytes(20)):
            w.add_message(cid, 10 ** 9 + i * 10 ** 6, p, 10 ** 9 + i * 10 ** 6)
        w.finish()
    with pytest.warns(RecordingWarning, match='not CDR with a ros2msg schema'):
        assert list(iter_messages(path)) == []
    rc, _, err = run_cli(capsys, 'analyze', str(path), '--out', str(tmp_path / 'o'))
    assert rc == 2


# --------------------------------------------------------------------------- import

MAP = """time: {column: t, unit: s}
topics:
  /rig/accel:
    x: {column: ax, unit: g}
    y: {column: ay, unit: g}
"""
GOOD = 't,ax,ay\n' + ''.join(f'{i * 0.001:g},{np.sin(i / 10):.6f},{np.cos(i / 10):.6f}\n'
                             for i in range(100))


def _import(tmp_path, capsys, src: Path, mapping: str = MAP) -> tuple[int, str, Path]:
    m = tmp_path / 'map.yaml'
    m.write_bytes(mapping.encode() if isinstance(mapping, str) else mapping)
    out = tmp_path / 'out.mcap'
    rc, _, err = run_cli(capsys, 'import', str(src), '--mapping', str(m), '--out', str(out))
    if rc == 2:
        assert not out.exists(), 'a refused import left an output file'
    return rc, err, out


@pytest.mark.parametrize('content, fragment', [
    (b'', 'empty CSV file'),
    (b't,ax,ay\n', 'no data rows'),
    (b't,ax,ay', 'no data rows'),
    (GOOD.replace(',', ';').replace('.', ',').encode(), "line 2: not a number in ['0', "),
    (b't,ax,ay\n' + b'0,1e308,1\n' * 3, 'value 1e+308 at row 0 overflows in the conversion'),
    (b't,ax,ay\n0,1e309,1\n0.1,1,1\n', 'non-finite value at row 0'),
    (b't,ax,ay\n0,nan,1\n0.1,1,1\n', 'non-finite value at row 0'),
    (b't,ax,ay\n0,1,1\n0.1,-inf,1\n', 'non-finite value at row 1'),
    (b't,ax,ay\n0,1,1\nnan,1,1\n', "time column 't': non-finite value at row 1"),
    (b't,ax,ay\n' + b'1e300,1,1\n2e300,1,1\n', 'outside 0 .. 2.14748e+09 s'),
    (b't,ax,ax,ay\n0,1,2,3\n0.1,1,2,3\n', "column 'ax' appears more than once"),
    (b't,t,ax,ay\n0,5,1,2\n0.1,6,1,2\n', "column 't' appears more than once"),
    ('t,äx,ay\n0,1,2\n'.encode('latin-1'), 'not UTF-8 text (byte 0xe4 at offset 2)'),
    (bytes(range(256)) * 8, 'not UTF-8 text'),
    (b't,ax,ay\n"' + b'x' * 200_000 + b'",1,2\n', 'field larger than field limit'),
    (b't,ax,ay\n0,1,2\n0.1,1\n', 'line 3: 2 values for 3 columns'),
    # a second text row reads as a units row (names, then units), so text starts failing
    # as data on line 3
    (b'hello world\nthis is text\n', 'no data rows below the header'),
    (b'hello world\nthis is text\nmore text\n', 'line 3: not a number'),
])
def test_bad_csv(tmp_path, capsys, content, fragment):
    src = tmp_path / 'daq.csv'
    src.write_bytes(content)
    rc, err, _ = _import(tmp_path, capsys, src)
    assert rc == 2 and fragment in error_line(err) and str(src) in error_line(err)


@pytest.mark.parametrize('variant', ['bom', 'semicolons', 'tabs', 'crlf', 'quoted',
                                     'huge but finite'])
def test_csv_variants_that_import(tmp_path, capsys, variant):
    text = GOOD
    if variant == 'bom':          # Excel "CSV UTF-8"; the first header was '\ufefft' before
        text = '\ufeff' + text
    elif variant == 'semicolons':
        text = text.replace(',', ';')
    elif variant == 'tabs':
        text = text.replace(',', '\t')
    elif variant == 'crlf':
        text = text.replace('\n', '\r\n')
    elif variant == 'quoted':
        text = '\n'.join(','.join(f'"{c}"' for c in line.split(','))
                         for line in text.splitlines()) + '\n'
    else:
        text = 't,ax,ay\n' + ''.join(f'{i * 0.001:g},1e300,-1e300\n' for i in range(100))
    src = tmp_path / 'daq.csv'
    src.write_bytes(text.encode('utf-8'))
    rc, _, out = _import(tmp_path, capsys, src)
    assert rc == 0
    ax = [m.linear_acceleration.x for _, _, _, _, m in iter_messages(out)]
    expect = 1e300 if variant == 'huge but finite' else np.sin(0.1)
    assert len(ax) == 100 and ax[1] == pytest.approx(expect * 9.80665, rel=1e-4)


def _mat_header(text: bytes, version: bytes) -> bytes:
    return text.ljust(116, b' ') + b'\x00' * 8 + version + b'IM'


@pytest.mark.parametrize('kind, fragment', [
    ('text', 'not a readable MATLAB file'),
    ('empty', 'not a readable MATLAB file (MatReadError'),          # MatReadError before
    ('header cut', 'not a readable MATLAB file (IndexError'),       # IndexError before
    ('half', 'not a readable MATLAB file'),
    ('corrupt zlib', 'not a readable MATLAB file'),                 # zlib.error before
    ('v7.3', 'MATLAB v7.3 (HDF5) files are not supported'),
    ('v7.3 header only', 'MATLAB v7.3 (HDF5) files are not supported'),
    ('complex', "'ax' is not a numeric vector (complex128, shape (100,))"),
    ('matrix', "'ax' is not a numeric vector (float64, shape (100, 2))"),
    ('no vectors', 'no numeric vector variables'),
    ('huge', 'overflows in the conversion to SI'),                  # wrote inf before
    ('nan', 'non-finite value at row 0'),
])
def test_bad_mat(tmp_path, capsys, kind, fragment):
    src = tmp_path / 'daq.mat'
    t = np.arange(100) * 0.001
    good = {'t': t, 'ax': np.sin(t), 'ay': np.cos(t)}
    if kind == 'text':
        src.write_text('this is really a text file pretending to be a mat file\n' * 10)
    elif kind == 'empty':
        src.write_bytes(b'')
    elif kind in ('header cut', 'half'):
        savemat(src, good)
        data = src.read_bytes()
        src.write_bytes(data[:100] if kind == 'header cut' else data[:len(data) // 2])
    elif kind == 'corrupt zlib':
        savemat(src, good, do_compression=True)
        data = bytearray(src.read_bytes())
        data[300:310] = b'\0' * 10
        src.write_bytes(bytes(data))
    elif kind.startswith('v7.3'):
        head = _mat_header(b'MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .',
                           b'\x00\x02')
        src.write_bytes(head if kind.endswith('only') else
                        head.ljust(512, b'\0') + b'\x89HDF\r\n\x1a\n' + b'\0' * 1000)
    elif kind == 'complex':
        savemat(src, {**good, 'ax': np.sin(t) + 1j})
    elif kind == 'matrix':
        savemat(src, {**good, 'ax': np.ones((100, 2))})
    elif kind == 'no vectors':
        savemat(src, {'t': 1.0, 'ax': 'text'})
    elif kind == 'huge':
        savemat(src, {**good, 'ax': np.full(100, 1e308)})
    else:
        savemat(src, {**good, 'ax': np.full(100, np.nan)})
    rc, err, _ = _import(tmp_path, capsys, src)
    assert rc == 2 and fragment in error_line(err) and str(src) in error_line(err)


@pytest.mark.parametrize('mapping, fragment', [
    (MAP.replace('column: ax', 'column: [ax]'), "column ['ax'] must be a column name"),
    (MAP.replace('unit: g}\n    y', 'unit: [g]}\n    y'), "unit ['g'] must be a string"),
    (MAP.replace('unit: s', 'unit: [s]'), "unit ['s'] must be a string"),
    (MAP.replace('topics:', 'start_time: .nan\ntopics:'), 'start_time nan: expected'),
    (MAP.replace('topics:', 'start_time: .inf\ntopics:'), 'start_time inf: expected'),
    (MAP.replace('topics:', 'start_time: true\ntopics:'), 'start_time True: expected'),
    (MAP.replace('topics:', 'start_time: -5\ntopics:'), 'outside 0 .. 2.14748e+09 s'),
    (MAP.replace('topics:', 'start_time: 1900-01-01T00:00:00Z\ntopics:'), 'outside 0 ..'),
    (MAP.replace('topics:', 'start_time: 2600-01-01T00:00:00Z\ntopics:'), 'outside 0 ..'),
    (MAP.replace('{column: t, unit: s}', '{rate: true}'), 'time.rate True must be'),
    (MAP.replace('unit: g}\n', 'unit: g}\n    frame_id: 5\n', 1), 'frame_id: 5 must be'),
    (MAP.replace('/rig/accel:', '/rig/accel: {x: [x]: 1}'), 'is not valid YAML'),
    (bytes(range(128, 256)), 'is not UTF-8 text'),
])
def test_bad_mapping(tmp_path, capsys, mapping, fragment):
    src = tmp_path / 'daq.csv'
    src.write_text(GOOD)
    rc, err, _ = _import(tmp_path, capsys, src, mapping)
    assert rc == 2 and fragment in error_line(err), err


def test_import_checks_run_before_the_output_exists(tmp_path, capsys):
    """A stamp outside the int32 seconds of builtin_interfaces/Time used to fail while
    writing, leaving a half-written output that blocked the next attempt."""
    src = tmp_path / 'daq.csv'
    src.write_text(GOOD)
    rc, err, out = _import(tmp_path, capsys, src,
                           MAP.replace('topics:', 'start_time: 1900-01-01T00:00:00Z\ntopics:'))
    assert rc == 2 and not out.exists()


def test_summary_crc_covers_what_the_spec_says(run5):
    """The footer CRC the reader checks is the one mcap writes (summary to footer fields)."""
    data = run5.read_bytes()
    crc = struct.unpack_from('<I', data, len(data) - 8 - 4)[0]
    assert crc and zlib.crc32(data[_summary_start(data):len(data) - 8 - 4]) == crc

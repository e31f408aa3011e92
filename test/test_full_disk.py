"""A full disk during ``drill-twin lab --record``: a clean stop, one error line, data saved.

A small tmpfs is mounted for the recording (root only; skipped with the reason otherwise).
The lab must stop by itself (drive first), print one error line naming the file and what
was saved, no traceback, exit 1, and the recording must read back up to its last chunk.
"""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest

from drill_twin.recording.format import RecordingWarning
from drill_twin.recording.reader import iter_messages

pytestmark = pytest.mark.slow


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / 'small'
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip('mounting a small tmpfs needs root')
    done = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=3m', 'tmpfs', str(mnt)],
                          capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f'cannot mount a tmpfs here: {done.stderr.strip()}')
    yield mnt
    subprocess.run(['umount', '-l', str(mnt)], check=False)


def test_a_full_disk_stops_the_lab_cleanly(small_fs):
    rec = small_fs / 'run.mcap'
    done = subprocess.run(
        [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--duration', '40',
         '--speed-rpm', '100', '--record', str(rec)],
        capture_output=True, text=True, timeout=240)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert 'Traceback' not in out
    errors = [line for line in done.stderr.splitlines() if 'No space left' in line]
    assert len(errors) == 1, out
    assert str(rec) in errors[0] and 'messages' in errors[0] and 'MB' in errors[0]
    assert 'warning:' in done.stderr and 'MB free' in done.stderr   # the start-up check
    assert 'STOPPED EARLY' in done.stdout
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RecordingWarning)
        topics = [topic for topic, *_ in iter_messages(rec)]
    assert topics.count('/rig/accel') > 1000
    saved = int(errors[0].split(' messages (')[0].rsplit(' ', 1)[1])
    assert len(topics) >= saved          # every message the error line counts reads back
    assert 'controlled stop' in done.stderr or 'servo drive shut down' in done.stderr

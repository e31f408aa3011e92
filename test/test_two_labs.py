"""Two labs started on one domain: the second refuses to start, the first keeps its drive."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from drill_twin.recording.reader import iter_messages

pytestmark = pytest.mark.slow

FIRST_RPM, SECOND_RPM = 50.0, 100.0


def lab(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--no-report',
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ))


def test_a_second_lab_on_the_domain_refuses_and_the_first_keeps_its_drive(tmp_path):
    record = tmp_path / 'a.mcap'
    first = lab('--duration', '30', '--speed-rpm', str(FIRST_RPM), '--record', str(record))
    try:
        time.sleep(8.0)
        second = lab('--duration', '12', '--speed-rpm', str(SECOND_RPM))
        _, err = second.communicate(timeout=120)
        out, first_err = first.communicate(timeout=300)
    finally:
        for p in (first, locals().get('second')):
            if p is not None and p.poll() is None:
                p.kill()
    assert second.returncode == 2, err
    lines = [line for line in err.splitlines() if not line.startswith('[')]
    assert len(lines) == 1, err
    assert 'another drive' in lines[0] and '/servo_drive' in lines[0]
    assert '--domain-id' in lines[0]
    assert first.returncode == 0, first_err
    assert 'completed' in out

    own = FIRST_RPM * 2 * math.pi / 60
    commands, speeds = [], []
    for topic, _, t_ns, _, msg in iter_messages(record, ['/drive/command', '/drive/state']):
        if topic == '/drive/command':
            commands.append((t_ns, msg.data))
        else:
            speeds.append(msg.velocity[0])
    # only the first lab's operator commanded, only its drive published states
    assert commands and all(0.0 <= v <= own + 1e-9 for _, v in commands)
    assert speeds and max(speeds) <= own * (1 + 1e-6)
    # and its profile ran to the end: the last non-zero command ~30 s after the first
    running = [t for t, v in commands if v > 0.0]
    assert (running[-1] - commands[0][0]) / 1e9 > 28.0

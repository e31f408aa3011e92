"""`drill-twin lab`: the whole lab, live and against a recording, in one process or several."""
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from drill_twin.cli.main import main
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.summary import summary

PER_SAMPLE = ('/rig/accel', '/rig/torque', '/rig/truth', '/twin/state', '/twin/accel',
              '/twin/mud_force', '/twin/contact_force')


def _stamps(path, topic):
    return np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                     for _, _, _, _, m in iter_messages(path, [topic])], dtype=np.int64)


def _positions(path, topic):
    """{stamp: (x, y, twist)} of a rotor JointState stream."""
    return {t: np.array(m.position[:3]) for t, m in zip(
        _stamps(path, topic), (m for *_, m in iter_messages(path, [topic])))}


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('lab')
    rec = out / 'run.mcap'
    # every sample recorded is this run's claim, also on a shared, loaded machine: the
    # capacity check (its own test below) would stop a run the load slows down
    assert main(['lab', '--duration', '6', '--speed-rpm', '100', '--record', str(rec),
                 '--report', str(out / 'report'), '--capacity-check', 'off']) == 0
    return rec, out / 'report'


@pytest.mark.slow
def test_live_lab_records_every_sample_of_every_stream(live_run):
    rec, _ = live_run
    info = summary(rec)
    assert info['indexed']
    counts = {t: info['topics'][t]['count'] for t in PER_SAMPLE}
    # every stream: every sample, over the stamps all streams of a node cover (the recorder
    # joins each stream when it discovers it; with --processes multi it runs in a process
    # of its own, so the rig's three streams can join a tick apart)
    for group in ('/rig/', '/twin/'):
        stamps = {t: _stamps(rec, t) for t in PER_SAMPLE if t.startswith(group)}
        lo = max(int(v[0]) for v in stamps.values())
        hi = min(int(v[-1]) for v in stamps.values())
        inside = {t: int(np.sum((v >= lo) & (v <= hi))) for t, v in stamps.items()}
        assert len(set(inside.values())) == 1, (inside, counts)
    assert counts['/rig/accel'] > 5500                    # ~6 s at 1 kHz (plus start-up)
    for topic, perf in (('/rig/accel', '/rig/performance'), ('/twin/state', '/twin/performance')):
        d = np.diff(_stamps(rec, topic))
        assert np.all(d > 0), f'{topic}: duplicate or out-of-order stamps'
        if np.any(d != 1_000_000):
            # only the documented catch-up policy may leave a gap: an overloaded machine
            # makes the model skip a backlog, and it must say so on its diagnostics
            skips = max([float(kv.value) for *_, m in iter_messages(rec, [perf])
                         for kv in m.status[0].values if kv.key == 'backlog_skips'],
                        default=0.0)
            assert skips > 0, f'{topic}: gaps in the 1 ms grid without a reported skip'
    # rig and twin streams cover the same run (they join the recording as the recorder
    # discovers them; the assimilating twin runs behind the measurements it receives, a
    # block or two, more on a loaded machine: 73 ms seen on this shared 2-core one, far
    # below its 1 s max_backlog)
    rig_t, twin_t = _stamps(rec, '/rig/truth'), _stamps(rec, '/twin/state')
    assert abs(int(rig_t[-1]) - int(twin_t[-1])) <= 250_000_000
    assert min(rig_t[-1], twin_t[-1]) - max(rig_t[0], twin_t[0]) > 5e9
    # the drive followed the operator's profile
    w = [m.velocity[0] for *_, m in iter_messages(rec, ['/drive/state'])]
    assert max(w) == pytest.approx(100 * np.pi / 30, rel=0.01)


@pytest.mark.slow
def test_live_lab_ends_with_the_analysis_report(live_run):
    _, report = live_run
    assert (report / 'report.md').exists() and (report / 'summary.json').exists()


@pytest.mark.slow
def test_lab_against_a_recording(tmp_path):
    sim = tmp_path / 'sim.mcap'
    assert main(['simulate', '--duration', '4', '--speed-rpm', '50', '--out', str(sim),
                 '--no-progress']) == 0
    rec = tmp_path / 'twin.mcap'
    # the open-loop twin: its agreement with the simulated rig is what the model guarantees
    # (the assimilating default is checked in test_twin_assimilation.py)
    assert main(['lab', '--replay', str(sim), '--record', str(rec), '--twin-set',
                 'estimator.enabled=false', '--report', str(tmp_path / 'report')]) == 0
    info = summary(rec)
    assert info['topics']['/rig/accel']['count'] == summary(sim)['topics']['/rig/accel'][
        'count']
    n_twin = info['topics']['/twin/state']['count']
    assert n_twin > 3000                                   # the twin ran on the recording
    # the twin ran in the recording's time: its stamps lie inside the recording's span
    t_twin = _stamps(rec, '/twin/state')
    t_meas = _stamps(sim, '/rig/accel')
    assert t_meas[0] - 10**9 <= t_twin[0] and t_twin[-1] <= t_meas[-1] + 10**9
    # and it reproduces the simulated rig sample by sample. Both run the same model from
    # the same initial state on the same 1 ms grid; the one difference is the drive: the
    # simulation integrates the servo, the twin follows its 100 Hz /drive/state samples
    # linearly interpolated. Through the 0-50 rpm ramp that interpolation shifts the rotor
    # angle by well under 1 mrad (measured: 0.5 mrad of twist), which moves the ~4 mm
    # orbit by a few um (measured: 2.8 um RMS, 5 um at most). The bounds leave a factor
    # of 4-7: a 1 degree phase error of the twin (70 um) fails them.
    truth = _positions(sim, '/rig/truth')
    twin = _positions(rec, '/twin/state')
    common = sorted(set(truth) & set(twin))
    assert len(common) > 3000
    err = np.array([truth[t] - twin[t] for t in common])          # (x, y, twist)
    radial = np.hypot(err[:, 0], err[:, 1])
    assert np.sqrt(np.mean(radial ** 2)) < 20e-6 and radial.max() < 30e-6, radial.max()
    assert np.abs(err[:, 2]).max() < 2e-3                         # twist, rad


@pytest.mark.slow
@pytest.mark.parametrize('processes', ['single', 'multi'])
def test_lab_replay_at_rate_two_records_every_replayed_message(tmp_path, capfd, processes):
    """A replay has no real-time duty: at rate 2 it holds while the recorder (in the lab's
    process, or in its own: its PROGRESS lines) or the twin is behind, so every replayed
    message is recorded, and the summary says the rate achieved."""
    from drill_twin.recording.summary import recorded_loss
    sim = tmp_path / 'sim.mcap'
    assert main(['simulate', '--duration', '4', '--speed-rpm', '100', '--out', str(sim),
                 '--no-progress']) == 0
    rec = tmp_path / 'twin.mcap'
    capfd.readouterr()
    assert main(['lab', '--replay', str(sim), '--rate', '2', '--record', str(rec),
                 '--no-report', '--processes', processes]) == 0
    out = capfd.readouterr().out
    source = summary(sim)['topics']
    loss = recorded_loss(rec)
    replayed = [t for t in ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque',
                            '/rig/truth') if t in source]
    assert len(replayed) == 5
    for topic in replayed:         # the recording's loss table: every one, none lost
        assert loss[topic] == {'received': source[topic]['count'], 'lost': 0}, topic
    # and what the twin published is recorded too (it skips a backlog visibly, if any) --
    # in one process all of it; with the recorder in its own process the replay holds on
    # the recorder's PROGRESS figures, up to 5 ms old, and the twin's catch-up bursts can
    # still outrun it: 17 of 3980 /twin/contact_force lost in one of four runs (counted
    # by the recorder's sequence accounting, issue 14 open), so there the bound is 1 %
    twin = {t: v for t, v in loss.items() if t.startswith('/twin/')}
    assert twin['/twin/state']['received'] > 3000
    if processes == 'single':
        assert all(v['lost'] == 0 for v in twin.values()), twin
    else:
        assert all(v['lost'] <= 0.01 * v['received'] for v in twin.values()), twin
    m = re.search(r'replayed: \d+ messages; rate 2 requested, ([0-9.]+) effective '
                  r'\(flow control: ', out)
    assert m, out
    assert 0.01 < float(m.group(1)) <= 2.05


def test_lab_refuses_bad_input(tmp_path, capsys):
    existing = tmp_path / 'keep.mcap'
    existing.write_bytes(b'x')
    assert main(['lab', '--duration', '1', '--record', str(existing)]) == 2
    assert 'overwrite' in capsys.readouterr().err
    assert main(['lab', '--duration', '1', '--speed-rpm', '900']) == 2
    assert 'drive.max_speed' in capsys.readouterr().err


# -- the multi-process lab (--processes multi): supervision, signals, no orphans -----------
class _LabProcess:
    """``drill-twin lab`` as a child process of the test, its stdout read line by line."""

    def __init__(self, tmp_path, *extra: str) -> None:
        self.rec = tmp_path / 'multi.mcap'
        self.lines: list[str] = []
        self.err = tmp_path / 'lab.err'
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'drill_twin.cli.main', 'lab', '--processes', 'multi',
             '--record', str(self.rec), '--no-report', *extra],
            stdout=subprocess.PIPE, stderr=open(self.err, 'wb'), start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            self.lines.append(raw.decode(errors='replace'))

    def children(self, timeout: float = 120.0) -> dict[str, int]:
        """{role: pid} from the lab's 'processes:' line, once every child is up."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc.poll() is None:
            for line in list(self.lines):
                if line.startswith('lab: processes:'):
                    return {r: int(p) for r, p in re.findall(r'(\w+) \(pid (\d+)\)', line)}
            time.sleep(0.1)
        raise AssertionError('the lab did not report its processes:\n' + self.stderr())

    def running(self, timeout: float = 120.0) -> None:
        """Wait until the operator enabled the drive and 2 s of the profile passed."""
        end = time.monotonic() + timeout
        while 'drive enabled; profile started' not in self.stderr():
            assert time.monotonic() < end and self.proc.poll() is None, self.stderr()
            time.sleep(0.1)
        time.sleep(2.0)

    def wait(self, timeout: float = 120.0) -> int:
        rc = self.proc.wait(timeout=timeout)
        self._reader.join(5)
        return rc

    def stderr(self) -> str:
        return self.err.read_text(errors='replace')

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)


def _gone(pids, timeout: float = 30.0) -> bool:
    """True once no process of ``pids`` exists (zombies of an ended parent count as gone)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        alive = []
        for pid in pids:
            try:
                with open(f'/proc/{pid}/stat') as f:
                    if f.read().rsplit(')', 1)[1].split()[0] != 'Z':
                        alive.append(pid)
            except OSError:
                pass
        if not alive:
            return True
        time.sleep(0.1)
    return False


def _children_of(lab_pid: int) -> list[int]:
    """Pids of the lab children started by ``lab_pid`` (their spec names the parent)."""
    found = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/cmdline', 'rb') as f:
                    cmd = f.read().decode(errors='replace')
            except OSError:
                continue
            if 'drill_twin.cli.lab_procs' in cmd and f'"parent": {lab_pid}' in cmd:
                found.append(int(entry))
    return found


@pytest.fixture
def multi_lab(tmp_path):
    made = []

    def start(*extra):
        made.append(_LabProcess(tmp_path, *extra))
        return made[-1]
    yield start
    for lab in made:
        lab.kill()


@pytest.mark.slow
@pytest.mark.parametrize('sig', ['SIGTERM', 'SIGINT'])
def test_multi_process_lab_stops_on_a_signal_children_gone_recording_indexed(multi_lab, sig):
    lab = multi_lab('--duration', '120', '--speed-rpm', '60', '--capacity-check', 'off')
    children = lab.children()
    assert set(children) == {'lab', 'drive', 'recorder', 'analysis'}, children
    lab.running()
    assert lab.proc.poll() is None, lab.stderr()
    os.kill(lab.proc.pid, getattr(signal, sig))
    assert lab.wait(120) == 0, lab.stderr()
    assert _gone(children.values()), 'a child process outlived the lab'
    out = ''.join(lab.lines)
    assert 'STOPPED EARLY' in out and 'CPU time: lab' in out
    info = summary(lab.rec)
    assert info['indexed'] and info['topics']['/rig/accel']['count'] > 0
    # the drive's controlled stop is in the recording: its last state is at rest
    w = [m.velocity[0] for *_, m in iter_messages(lab.rec, ['/drive/state'])]
    assert max(w) > 1.0 and w[-1] == 0.0


@pytest.mark.slow
def test_a_signal_while_the_children_start_stops_the_lab_cleanly(multi_lab):
    lab = multi_lab('--duration', '120', '--speed-rpm', '60', '--capacity-check', 'off')
    end = time.monotonic() + 120
    while not _children_of(lab.proc.pid):                 # the children are being started
        assert time.monotonic() < end and lab.proc.poll() is None, lab.stderr()
        time.sleep(0.05)
    started = _children_of(lab.proc.pid)
    os.kill(lab.proc.pid, signal.SIGTERM)
    assert lab.wait(120) == 0, lab.stderr()
    assert 'Traceback' not in lab.stderr(), lab.stderr()
    assert 'STOPPED EARLY' in ''.join(lab.lines)
    assert _gone(started) and not _children_of(lab.proc.pid)


@pytest.mark.slow
def test_a_killed_child_is_reported_and_the_lab_stops_safely(multi_lab):
    lab = multi_lab('--duration', '120', '--speed-rpm', '60', '--capacity-check', 'off')
    children = lab.children()
    lab.running()
    os.kill(children['analysis'], signal.SIGKILL)
    assert lab.wait(120) == 1
    err = lab.stderr()
    assert (f'the analysis process (pid {children["analysis"]}) ended unexpectedly '
            '(killed by SIGKILL): stopping the lab') in err, err
    assert _gone(children.values())
    assert summary(lab.rec)['indexed']                   # the recorder closed its file
    w = [m.velocity[0] for *_, m in iter_messages(lab.rec, ['/drive/state'])]
    assert w[-1] == 0.0                                  # and the drive stopped


@pytest.mark.slow
def test_a_killed_lab_leaves_no_orphan(multi_lab):
    lab = multi_lab('--duration', '120', '--speed-rpm', '60', '--capacity-check', 'off')
    children = lab.children()
    os.kill(lab.proc.pid, signal.SIGKILL)                # no chance to stop its children
    lab.wait(30)
    assert _gone([p for r, p in children.items() if r != 'lab'], 60.0), \
        'child processes outlived a killed lab'


@pytest.mark.slow
def test_a_daq_rate_beyond_the_machine_is_refused_within_seconds(multi_lab):
    # 20 kHz (the highest sensors.rate the model accepts) is beyond a 2-core machine: the
    # lab stops once the capacity check has judged the rig and the twin, saying why (exit 3)
    lab = multi_lab('--duration', '60', '--speed-rpm', '60', '--set', 'sensors.rate=20000')
    # and its recorder child was started with a queue as deep as the streams' history at
    # that rate (bench_recorder --history: a shorter one loses what a stall leaves queued)
    specs, end = [], time.monotonic() + 120
    while not specs and time.monotonic() < end and lab.proc.poll() is None:
        for pid in _children_of(lab.proc.pid):
            with open(f'/proc/{pid}/cmdline', 'rb') as f:
                cmd = f.read().decode(errors='replace')
            if '"role": "recorder"' in cmd:
                specs.append(json.loads(cmd.split('\0')[-2]))
        time.sleep(0.05)
    assert specs and specs[0]['overrides']['queue_depth'] == 10000, specs
    assert lab.wait(180) == 3
    err = lab.stderr()
    assert 'OVERLOAD: sensors.rate = 20000 Hz is more than this machine sustains' in err, err
    assert summary(lab.rec)['indexed']


def test_the_capacity_check_judges_the_model_nodes_after_they_are_up():
    from types import SimpleNamespace

    from drill_twin.cli.lab_procs import (CAPACITY_JUDGE_S, CAPACITY_SETTLE_S,
                                          CapacityCheck)

    class Node:
        """A model node whose model advances ``rtf`` x the fake wall clock."""

        def __init__(self, rtf):
            self.rtf, self.wall, self.model_ns = rtf, 0.0, 0
            self.stats = SimpleNamespace(skips=0)

        @property
        def model_time_ns(self):
            return self.model_ns

        def get_clock(self):
            return SimpleNamespace(now=lambda: SimpleNamespace(
                nanoseconds=int(self.wall * 1e9)))

        def advance(self, dt):
            self.wall += dt
            self.model_ns = int(self.model_ns + self.rtf * dt * 1e9)

    def run(nodes, seconds, **kw):
        t = [0.0]
        check = CapacityCheck(nodes, 5000.0, started=0.0, clock=lambda: t[0], **kw)
        check.arm()
        while t[0] < seconds and check.verdict() is None and check.enabled:
            t[0] += 0.1
            for node in nodes.values():
                node.advance(0.1)
        return check, t[0]

    # keeps up: judged after settle + judge time, then done
    check, t = run({'rig': Node(1.0), 'twin': Node(1.0)}, 30.0)
    assert check.reason is None and not check.enabled
    assert t == pytest.approx(CAPACITY_SETTLE_S + CAPACITY_JUDGE_S, abs=0.25)
    assert check.figures['rig'] == pytest.approx(1.0, abs=0.01)
    # a twin at 0.8 x real time: refused once its lag passes 0.5 s (2.5 s)
    check, t = run({'rig': Node(1.0), 'twin': Node(0.8)}, 30.0)
    assert check.reason.startswith('OVERLOAD: sensors.rate = 5000 Hz is more than this '
                                   'machine sustains: the twin lags real time by')
    assert 'rig' not in check.reason.split('sustains:')[1].split('(needs')[0]
    assert t < 5.0
    # slower than 0.9 x but never 0.5 s behind within the judged window: the rate decides
    check, t = run({'rig': Node(0.85)}, 30.0)
    assert 'the rig ran at 0.85 x real time' in check.reason
    # a skipped backlog is overload at once
    nodes = {'rig': Node(1.0)}
    t = [0.0]
    check = CapacityCheck(nodes, 1000.0, started=0.0, clock=lambda: t[0])
    check.arm()
    t[0] = CAPACITY_SETTLE_S + 0.1
    nodes['rig'].advance(t[0])
    assert check.verdict() is None
    nodes['rig'].stats.skips += 1
    assert 'the rig skipped 1 backlog(s)' in check.verdict()
    # switched off: no verdict
    check, _ = run({'rig': Node(0.1)}, 10.0, enabled=False)
    assert check.reason is None

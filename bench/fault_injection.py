"""Fault injection on the live lab run as separate processes (issue "Reliability", item 7).

Every node runs as its own executable (``servo_drive``, ``rig``, ``accelerometer``,
``strain_gauge``, ``twin``, ``analysis``, ``recorder``), each with ``--ros-args
--params-file config/lab.yaml``, on a private ``ROS_DOMAIN_ID`` with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. This script plays the operator: an in-script
rclpy node (EventsExecutor in a thread) enables the drive through ``/drive/enable``,
commands a speed on ``/drive/command`` at 10 Hz and counts every message it receives per
topic (raw subscriptions, RELIABLE, depth 5000, with the publisher's source timestamp, so a
message is identified in a recording by topic and publish time). Faults and their bounds:

b) SIGTERM and SIGINT to the recorder (run first, on a lab where nothing was killed yet):
   exit 0, a complete indexed file (summary present), zero messages lost against the
   script's subscriber over the span both were subscribed (per topic: from the first
   recorded message, or 1 s after the recorder logged joining a topic it never recorded,
   to the signal).
a) SIGKILL the recorder: the file holds every message up to ``flush_interval`` (1 s)
   before the kill (age of the last recorded message; messages the script received but
   the file lacks must all be younger than that); ``mcap_io.recover()`` copies every
   readable message and ``drill-twin analyze`` opens the copy; a restarted recorder
   records every topic again within 8 s.
c) kill -9 and restart the twin, then the rig: the drive state goes on (>= 80 % of its
   100 Hz), the other model node keeps publishing, the restarted node's first message
   reaches the script within ``RESTART_BOUND_S`` of its start, and the analysis
   (``/diagnostics`` counters ``*_gaps``, ``*_missing`` and a 'gap(s)' message) reports
   the gap, with a length between the down time and the gap the script saw.
d) SIGTERM to the servo drive: after its controlled stop (ramp within
   ``drive.max_acceleration``) the last ``/drive/state`` has zero speed, for the script
   and for the rig and twin (``*/performance``: ``drive_stale`` = 1, speed exactly 0);
   SIGKILL: the rig and twin hold the last speed after ``drive_timeout``. After each, a
   restarted drive is followed again.
e) 10 000 commands as fast as possible (valid, NaN, out of range, +max, -max in turn):
   ``/drive/state`` never exceeds ``drive.max_speed`` or ``drive.max_acceleration``; the
   refusals counted by the drive (its throttled warning carries the running count: the
   script sends one NaN marker after the 1 s throttle before and after, and reads the
   count from the log) equal the invalid commands sent; the same mix paced at 500/s
   shows what the drive counts when every command arrives; the next valid command is
   followed within the ramp time.
f) damaged recordings (truncated at several points, bytes flipped in a copy of the
   SIGTERM recording of b, the SIGKILLed file of a): ``drill-twin analyze``,
   ``drill-twin replay --rate 50`` and ``mcap_io.recover`` (in a subprocess) exit 0
   (partial result) or 2 (one-line error), within a timeout, without a traceback.

Prints the details of each case, then a table (fault, bound, measured, PASS/FAIL) and
exits 1 if any row fails. Children run in their own process groups and are always ended
(finally blocks, atexit, SIGINT/SIGTERM of this script); every wait is bounded.

Run: ``/work/venv/bin/python bench/fault_injection.py [--quick] [--cases abcdef]
[--domain-id N] [--keep] [--fastdds-transports UDPv4]`` (full run ~2.7 min on 2 CPUs,
``--quick`` ~1.5 min). ``--fastdds-transports`` sets ``FASTDDS_BUILTIN_TRANSPORTS`` for
every process (UDPv4 avoids Fast DDS's shared-memory ports, which a SIGKILL leaves
behind).
"""
from __future__ import annotations

import argparse
import atexit
from array import array
from bisect import bisect_left
from concurrent.futures import ThreadPoolExecutor
import inspect
import math
import os
from pathlib import Path
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from typing import Any, Callable, Optional
import warnings

import yaml

REPO = Path(__file__).resolve().parents[1]
PARAMS = REPO / 'config' / 'lab.yaml'
NS = 1_000_000_000
SPEED = 10.472          # rad/s (100 rpm), the run speed
TARGET2 = 5.236         # rad/s (50 rpm), the command after the flood
FLOOD_N = 10_000
RESTART_BOUND_S = 10.0  # process start -> first message of a restarted node
LAB_NODES = ('servo_drive', 'rig', 'accelerometer', 'strain_gauge', 'twin', 'analysis')

#: topic -> (module, type); every one is counted by the script's node
TOPICS = {
    '/drive/command': ('std_msgs.msg', 'Float64'),
    '/drive/state': ('sensor_msgs.msg', 'JointState'),
    '/rig/truth': ('sensor_msgs.msg', 'JointState'),
    '/rig/samples': ('std_msgs.msg', 'Float64MultiArray'),
    '/rig/accel': ('sensor_msgs.msg', 'Imu'),
    '/rig/torque': ('geometry_msgs.msg', 'WrenchStamped'),
    '/rig/performance': ('diagnostic_msgs.msg', 'DiagnosticArray'),
    '/twin/state': ('sensor_msgs.msg', 'JointState'),
    '/twin/accel': ('sensor_msgs.msg', 'Imu'),
    '/twin/mud_force': ('geometry_msgs.msg', 'WrenchStamped'),
    '/twin/contact_force': ('geometry_msgs.msg', 'WrenchStamped'),
    '/twin/performance': ('diagnostic_msgs.msg', 'DiagnosticArray'),
    '/analysis/accel_filtered': ('geometry_msgs.msg', 'Vector3Stamped'),
    '/analysis/twin_accel_filtered': ('geometry_msgs.msg', 'Vector3Stamped'),
    '/analysis/psd': ('std_msgs.msg', 'Float64MultiArray'),
    '/analysis/metrics': ('diagnostic_msgs.msg', 'DiagnosticArray'),
    '/diagnostics': ('diagnostic_msgs.msg', 'DiagnosticArray'),
}
NO_HEADER = {'/drive/command', '/rig/samples', '/analysis/psd'}
#: topics the lab must be publishing before the cases start
READY_TOPICS = ('/drive/state', '/rig/truth', '/rig/accel', '/rig/torque', '/twin/state',
                '/analysis/accel_filtered', '/diagnostics')
REFUSED_RE = re.compile(r'\((\d+) refused so far\)')
JOIN_RE = re.compile(r'\[(\d+)\.(\d+)\] \[recorder\]: recording (\S+) \[')
#: a topic joined but never recorded is compared from this long after the join, s
JOIN_ALLOWANCE_S = 1.0

# -- child processes (always ended) -------------------------------------------------------
_CHILDREN: set = set()
_CHILDREN_LOCK = threading.Lock()


def _killpg(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _kill_children() -> None:
    """atexit / emergency: SIGKILL every child process group still running."""
    with _CHILDREN_LOCK:
        procs = list(_CHILDREN)
    for proc in procs:
        if proc.poll() is None:
            _killpg(proc, signal.SIGKILL)
    for proc in procs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


atexit.register(_kill_children)


def _popen(args: list[str], **kwargs: Any) -> subprocess.Popen:
    proc = subprocess.Popen(args, start_new_session=True, stdin=subprocess.DEVNULL, **kwargs)
    with _CHILDREN_LOCK:
        _CHILDREN.add(proc)
    return proc


def _forget(proc: subprocess.Popen) -> None:
    with _CHILDREN_LOCK:
        _CHILDREN.discard(proc)


class CmdResult:
    def __init__(self, args, rc, out, err, wall, timed_out):
        self.args, self.rc, self.out, self.err = args, rc, out, err
        self.wall, self.timed_out = wall, timed_out

    @property
    def traceback(self) -> bool:
        return 'Traceback (most recent call last)' in (self.out + self.err)


def run_cmd(args: list[str], timeout: float, env: Optional[dict] = None) -> CmdResult:
    """Run a command in its own process group; SIGKILL the group after ``timeout`` s."""
    t0 = time.monotonic()
    proc = _popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                  errors='replace', env=env)
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        _killpg(proc, signal.SIGKILL)
        try:
            out, err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            out, err = '', ''
    finally:
        if proc.poll() is None:
            _killpg(proc, signal.SIGKILL)
        _forget(proc)
    return CmdResult(args, None if timed_out else proc.returncode, out or '', err or '',
                     time.monotonic() - t0, timed_out)


class Lab:
    """The lab's executables, one process (group) each, logs in ``workdir``."""

    def __init__(self, bin_dir: Path, params: Path, workdir: Path, env: dict):
        self.bin_dir, self.params, self.workdir, self.env = bin_dir, params, workdir, env
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.started_ns: dict[str, int] = {}
        self._runs: dict[str, int] = {}

    def start(self, name: str, *ros_params: str) -> int:
        """Start executable ``name`` (``-p`` ros_params after the params file); start ns."""
        if self.alive(name):
            raise RuntimeError(f'{name} is already running')
        n = self._runs[name] = self._runs.get(name, 0) + 1
        log = self.workdir / f'{name}.{n}.log'
        args = [str(self.bin_dir / name), '--ros-args', '--params-file', str(self.params)]
        for p in ros_params:
            args += ['-p', p]
        t = time.time_ns()
        with open(log, 'wb') as f:
            self.procs[name] = _popen(args, stdout=f, stderr=subprocess.STDOUT, env=self.env)
        self.logs[name] = log
        self.started_ns[name] = t
        return t

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def signal(self, name: str, sig: int) -> int:
        """Send ``sig`` to the process group of ``name``; returns the time (ns) just before."""
        t = time.time_ns()
        _killpg(self.procs[name], sig)
        return t

    def wait(self, name: str, timeout: float) -> Optional[int]:
        """Exit status within ``timeout`` s, or None (still running)."""
        p = self.procs[name]
        try:
            rc = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        _forget(p)
        return rc

    def stop(self, name: str, timeout: float = 10.0) -> Optional[int]:
        """SIGINT, then SIGTERM, then SIGKILL, each bounded; returns the exit status."""
        if name not in self.procs:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0),
                          (signal.SIGKILL, 3.0)):
            if not self.alive(name):
                break
            self.signal(name, sig)
            rc = self.wait(name, wait)
            if rc is not None:
                return rc
        return self.procs[name].poll()

    def stop_all(self, timeout: float = 10.0) -> dict[str, Optional[int]]:
        running = [n for n in self.procs if self.alive(n)]
        for name in running:
            self.signal(name, signal.SIGINT)
        deadline = time.monotonic() + timeout
        rcs = {}
        for name in running:
            rcs[name] = self.wait(name, max(0.1, deadline - time.monotonic()))
        for name in running:
            if rcs[name] is None:
                rcs[name] = self.stop(name, 1.0)
        return rcs

    def log_text(self, name: str) -> str:
        try:
            return self.logs[name].read_text(errors='replace')
        except (KeyError, OSError):
            return ''

    def wait_log(self, name: str, pred: Callable[[str], bool], timeout: float) -> bool:
        return wait_until(lambda: pred(self.log_text(name)), timeout)


def wait_until(pred: Callable[[], bool], timeout: float, poll: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)


# -- the script's own ROS node ------------------------------------------------------------
class TopicLog:
    """Receive time, publisher source time and header stamp of every message, ns."""

    __slots__ = ('recv', 'src', 'stamp')

    def __init__(self) -> None:
        self.recv, self.src, self.stamp = array('q'), array('q'), array('q')

    def index_after(self, t_ns: int) -> int:
        return bisect_left(self.recv, t_ns)

    def count(self, t0: int, t1: int) -> int:
        return bisect_left(self.recv, t1) - bisect_left(self.recv, t0)


def _values(status) -> dict:
    out = {}
    for kv in status.values:
        try:
            out[kv.key] = float(kv.value)
        except ValueError:
            out[kv.key] = kv.value
    return out


def _level(status) -> int:
    lvl = status.level
    return lvl[0] if isinstance(lvl, (bytes, bytearray)) else int(lvl)


_TWO_ARGS = inspect.Signature([
    inspect.Parameter('msg', inspect.Parameter.POSITIONAL_ONLY),
    inspect.Parameter('info', inspect.Parameter.POSITIONAL_ONLY)])


class Probe:
    """The operator and the witness: commands, enable service, per-topic message log."""

    def __init__(self) -> None:
        import importlib

        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.serialization import deserialize_message
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64
        from std_srvs.srv import SetBool

        from drill_twin.recording.mcap_io import header_stamp_ns
        from drill_twin.nodes._common import COMMAND_QOS, make_executor

        self._rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('fault_injector', context=self.ctx)
        self.types = {t: getattr(importlib.import_module(m), n) for t, (m, n) in TOPICS.items()}
        self.logs = {t: TopicLog() for t in TOPICS}
        self.drive: list[tuple[int, float, float, int]] = []   # stamp, speed, effort, recv
        self.perf: dict[str, list[tuple[int, dict]]] = {'rig': [], 'twin': []}
        self.diags: list[tuple[int, int, str, dict]] = []       # recv, level, message, values
        self._deser, self._stamp_of = deserialize_message, header_stamp_ns
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        for topic, msg_type in self.types.items():
            self.node.create_subscription(msg_type, topic, self._callback(topic), qos,
                                          raw=True)
        self._Float64 = Float64
        self.cmd_pub = self.node.create_publisher(Float64, '/drive/command', COMMAND_QOS)
        self._SetBool = SetBool
        self.enable_client = self.node.create_client(SetBool, '/drive/enable')
        self.speed: Optional[float] = None      # the 10 Hz command; None = silent
        self.commands_sent = 0
        self.node.create_timer(0.1, self._command_tick)
        self.executor = make_executor('events', context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='probe-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from drill_twin.nodes._common import spin_until_stopped
        try:
            spin_until_stopped(self.executor, self._stop, context=self.ctx)
        except Exception as exc:  # noqa: BLE001 - report, the main thread decides
            print(f'probe executor stopped: {type(exc).__name__}: {exc}', file=sys.stderr)

    def _callback(self, topic: str):
        log = self.logs[topic]
        recv_add, src_add, stamp_add = log.recv.append, log.src.append, log.stamp.append
        header = topic not in NO_HEADER
        stamp_of = self._stamp_of
        decode = {'/drive/state': self._on_drive, '/rig/performance': self._on_perf,
                  '/twin/performance': self._on_perf,
                  '/diagnostics': self._on_diag}.get(topic)
        clock = time.time_ns

        def callback(msg, info=None):
            if info is None:  # rclpy 7.1's EventsExecutor passes one (msg, info) tuple
                msg, info = msg
            now = clock()
            recv_add(now)
            src_add(info.get('source_timestamp') or now)
            if header:
                stamp_add(stamp_of(msg) or 0)
            if decode is not None:
                decode(topic, now, msg)
        # advertise two arguments, so that rclpy hands over the message info
        callback.__signature__ = _TWO_ARGS
        return callback

    def _on_drive(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        if m.velocity:
            t = m.header.stamp.sec * NS + m.header.stamp.nanosec
            self.drive.append((t, float(m.velocity[0]),
                               float(m.effort[0]) if m.effort else math.nan, now))

    def _on_perf(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        if m.status:
            self.perf[topic.split('/')[1]].append((now, _values(m.status[0])))

    def _on_diag(self, topic: str, now: int, raw: bytes) -> None:
        m = self._deser(raw, self.types[topic])
        for st in m.status:
            if st.name == 'drill_twin/analysis':
                self.diags.append((now, _level(st), st.message, _values(st)))

    def _command_tick(self) -> None:
        if self.speed is not None:
            self.publish(self.speed)

    def publish(self, value: float) -> None:
        self.cmd_pub.publish(self._Float64(data=float(value)))
        self.commands_sent += 1

    def enable(self, on: bool = True, timeout: float = 20.0) -> tuple[bool, str]:
        """Call /drive/enable; (success, message), bounded by ``timeout`` s.

        Retried every second: after a SIGKILL the dead server stays in the graph until
        its DDS lease expires, and a request sent before the new server is matched is
        never answered.
        """
        deadline = time.monotonic() + timeout
        client = self.enable_client
        if not wait_until(client.service_is_ready, timeout):
            return False, 'service /drive/enable not available'
        while time.monotonic() < deadline:
            fut = client.call_async(self._SetBool.Request(data=on))
            if wait_until(fut.done, min(1.0, max(0.05, deadline - time.monotonic()))):
                r = fut.result()
                return (bool(r.success), r.message) if r is not None else (False, 'no result')
            fut.cancel()
            client.remove_pending_request(fut)
        return False, f'no reply from /drive/enable within {timeout:g} s'

    # -- queries --------------------------------------------------------------------------
    def drive_speed(self) -> Optional[float]:
        return self.drive[-1][1] if self.drive else None

    def wait_speed(self, target: float, tol: float, timeout: float,
                   after_ns: int = 0) -> Optional[int]:
        """Receive time of the first drive state after ``after_ns`` within ``tol``."""
        found: list[int] = []

        def check() -> bool:
            for t, v, _, recv in reversed(self.drive[-50:]):
                if recv < after_ns:
                    break
                if abs(v - target) <= tol:
                    found.append(recv)
                    return True
            return False
        return found[0] if wait_until(check, timeout) else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        try:
            self.executor.shutdown()
        except Exception:  # noqa: BLE001
            pass
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


# -- recordings ---------------------------------------------------------------------------
def read_recording(path: Path) -> tuple[dict[str, tuple[array, array]], list[str]]:
    """topic -> (log times, publish times) of every readable message; warnings."""
    from drill_twin.recording.mcap_io import iter_raw
    out: dict[str, tuple[array, array]] = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        for topic, _t, log_ns, pub_ns, _d, _m in iter_raw(path):
            entry = out.get(topic)
            if entry is None:
                entry = out[topic] = (array('q'), array('q'))
            entry[0].append(log_ns)
            entry[1].append(pub_ns)
    return out, [str(w.message) for w in caught]


def compare(probe: Probe, recorded: dict, topics: list[str], t_end_ns: int,
            joined: dict[str, int]) -> dict:
    """Messages the probe received before ``t_end_ns`` vs the recording, per topic.

    The span of a topic starts at its first recorded message (the recorder joins topics
    as it discovers them); a topic the recorder joined (``joined``: topic -> time of its
    'recording ...' log line) without recording anything is compared from
    ``JOIN_ALLOWANCE_S`` after the join. A message is identified by its publisher source
    time. For the first lost message of a topic, ``where`` gives its publish time after
    the span start and the recorder's receive-time gap around it (s).
    """
    per_topic, lost_recv, where = {}, [], {}
    for topic in topics:
        rec = recorded.get(topic) or (array('q'), array('q'))
        log = probe.logs[topic]
        n = log.index_after(t_end_ns)
        if rec[1]:
            start = min(rec[1])
        elif topic in joined:
            start = joined[topic] + int(JOIN_ALLOWANCE_S * NS)
        else:
            per_topic[topic] = (0, 0, 0)
            continue
        rec_pub = set(rec[1])
        in_span = lost = 0
        for i in range(n):
            s = log.src[i]
            if s < start:
                continue
            in_span += 1
            if s not in rec_pub:
                lost += 1
                lost_recv.append(log.recv[i])
                if lost == 1:
                    pubs = sorted(zip(rec[1], rec[0]))
                    j = bisect_left(pubs, (s, 0))
                    stall = (pubs[j][1] - pubs[j - 1][1]) / NS if 0 < j < len(pubs) else None
                    where[topic] = ((s - start) / NS, stall)
        per_topic[topic] = (in_span, in_span - lost, lost)
    return {'topics': per_topic, 'received': sum(v[0] for v in per_topic.values()),
            'matched': sum(v[1] for v in per_topic.values()),
            'lost': sum(v[2] for v in per_topic.values()),
            'oldest_lost_ns': min(lost_recv) if lost_recv else None,
            'newest_lost_ns': max(lost_recv) if lost_recv else None, 'where': where}


def recording_info(path: Path) -> tuple[Optional[dict], str]:
    from drill_twin.errors import RecordingError
    from drill_twin.recording.mcap_io import summary
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            return summary(path), ''
    except (RecordingError, OSError) as exc:
        return None, str(exc)


RECOVER_CODE = '''
import sys, warnings
from drill_twin.errors import RecordingError
from drill_twin.recording.mcap_io import recover, summary
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter('always')
    try:
        n = recover(sys.argv[1], sys.argv[2], overwrite=True)
    except RecordingError as exc:
        print(f'error: {exc}')
        sys.exit(2)
s = summary(sys.argv[2])
print(f'recovered {n} messages ({len(w)} warning(s)); copy indexed={s["indexed"]}, '
      f'{s["message_count"]} messages, {s["duration_s"]:.2f} s')
'''


# -- the bench ----------------------------------------------------------------------------
class Row:
    def __init__(self, case: str, fault: str, bound: str, measured: str, ok: bool,
                 note: str = ''):
        self.case, self.fault, self.bound, self.measured = case, fault, bound, measured
        self.ok, self.note = ok, note


def _s(ns: Optional[float]) -> str:
    return '-' if ns is None else f'{ns / NS:.3f} s'


class Bench:
    def __init__(self, args: argparse.Namespace, workdir: Path, env: dict):
        self.args, self.work, self.env = args, workdir, env
        self.quick = args.quick
        self.rec_s = 3.0 if self.quick else 6.0
        self.outage_s = 1.5 if self.quick else 2.5
        self.rows: list[Row] = []
        self.lab = Lab(Path(args.bin_dir), Path(args.params), workdir, env)
        self.probe: Optional[Probe] = None
        self.killed_file: Optional[Path] = None
        self.complete_file: Optional[Path] = None
        self.recorder_file: Optional[Path] = None
        params = yaml.safe_load(Path(args.params).read_text()) or {}

        def param(node: str, key: str, default: float) -> float:
            for sec in (node, '/**'):
                v = ((params.get(sec) or {}).get('ros__parameters') or {}).get(key)
                if v is not None:
                    return float(v)
            return default
        from drill_twin.config import Config
        cfg = Config()
        self.max_speed = param('servo_drive', 'drive.max_speed', cfg.drive.max_speed)
        self.max_acc = param('servo_drive', 'drive.max_acceleration',
                             cfg.drive.max_acceleration)
        self.tau = param('servo_drive', 'drive.time_constant', cfg.drive.time_constant)
        self.drive_rate = param('servo_drive', 'publish_rate', 100.0)
        self.flush_s = param('recorder', 'flush_interval', 1.0)
        self.drive_timeout = max(param('rig', 'drive_timeout', 0.5),
                                 param('twin', 'drive_timeout', 0.5))
        self.compare_topics = list(TOPICS)

    def add(self, *args: Any, **kwargs: Any) -> Row:
        row = Row(*args, **kwargs)
        self.rows.append(row)
        mark = 'PASS' if row.ok else 'FAIL'
        print(f'  -> [{mark}] {row.fault}: {row.measured}' + (f' ({row.note})' if row.note
                                                            else ''))
        return row

    # -- lab ------------------------------------------------------------------------------
    def start_lab(self) -> None:
        print(f'lab: {len(LAB_NODES)} executables + recorder, ROS_DOMAIN_ID='
              f'{self.env["ROS_DOMAIN_ID"]}, logs in {self.work}')
        self.probe = Probe()
        for name in LAB_NODES:
            self.lab.start(name)
        t0 = time.monotonic()
        ok = wait_until(lambda: all(len(self.probe.logs[t].recv) for t in READY_TOPICS)
                        or not all(self.lab.alive(n) for n in LAB_NODES), 60.0)
        dead = [n for n in LAB_NODES if not self.lab.alive(n)]
        if not ok or dead:
            missing = [t for t in READY_TOPICS if not len(self.probe.logs[t].recv)]
            tails = {n: self.lab.log_text(n)[-400:] for n in dead}
            raise RuntimeError(f'lab did not come up: dead {dead} {tails}, silent {missing}')
        done, msg = self.probe.enable(True)
        if not done:
            raise RuntimeError(f'drive enable failed: {msg}')
        self.probe.speed = SPEED
        reached = self.probe.wait_speed(SPEED, 0.01, SPEED / self.max_acc + 5.0)
        if reached is None:
            raise RuntimeError(f'drive did not reach {SPEED} rad/s '
                               f'(at {self.probe.drive_speed()})')
        print(f'lab up in {time.monotonic() - t0:.1f} s; drive enabled, at {SPEED} rad/s')

    def start_recorder(self, path: Path) -> int:
        """Start the recorder on ``path``; returns when it has joined every compared topic."""
        t = self.lab.start('recorder', f'output:={path}', 'overwrite:=true')
        self.recorder_file = path
        wanted = [t_ for t_ in self.compare_topics if t_ != '/drive/command'
                  or self.probe_hears_itself()]
        ok = self.lab.wait_log('recorder', lambda text: all(
            f'recording {topic} [' in text for topic in wanted), 30.0)
        if not ok:
            if not self.lab.alive('recorder'):
                raise RuntimeError(f'recorder exited: {self.lab.log_text("recorder")[-500:]}')
            print('  warning: the recorder has not joined every topic after 30 s')
        time.sleep(0.5)   # the joins' first messages
        # a writer's matched-reader count is what DDS really connected (the graph only
        # lists endpoints): the script's /drive/command writer should see the recorder
        self.cmd_matched = self.probe.cmd_pub.get_subscription_count()
        return t

    def joined(self) -> dict[str, int]:
        """topic -> time (ns) the current recorder logged joining it."""
        return {m.group(3): int(m.group(1)) * NS + int(m.group(2).ljust(9, '0')[:9])
                for m in JOIN_RE.finditer(self.lab.log_text('recorder'))}

    def probe_hears_itself(self) -> bool:
        return len(self.probe.logs['/drive/command'].recv) > 0

    def restart_drive(self) -> tuple[float, float, dict]:
        """Start servo_drive, enable it, command SPEED.

        Returns (enable s, at-speed s) from the start and the first rig/twin performance
        reports after the drive reached its speed.
        """
        t0 = self.lab.start('servo_drive')
        ok, msg = self.probe.enable(True, 30.0)
        t_en = time.time_ns()
        if not ok:
            raise RuntimeError(f'restarted drive: enable failed: {msg}')
        self.probe.speed = SPEED
        t_at = self.probe.wait_speed(SPEED, 0.01, SPEED / self.max_acc + 5.0, after_ns=t_en)
        if t_at is None:
            raise RuntimeError('restarted drive did not reach speed')
        perf = self.wait_perf(t_at + int(0.2 * NS))
        return (t_en - t0) / NS, (t_at - t0) / NS, perf

    @staticmethod
    def perf_text(perf: dict) -> str:
        out = []
        for p, v in perf.items():
            if v is None:
                out.append(f'{p}: no report')
                continue
            drops = {k[len('drive_dropped_'):]: v[k] for k in v
                     if k.startswith('drive_dropped_') and v[k]}
            out.append(f'{p}: stale {v.get("drive_stale", math.nan):g}, speed '
                       f'{v.get("drive_speed_rad_s", math.nan):g}'
                       + (f', dropped {drops}' if drops else ''))
        return '; '.join(out)

    def follows(self, perf: dict, speed: float) -> bool:
        return all(v is not None and v.get('drive_stale') == 0.0
                   and abs(v.get('drive_speed_rad_s', math.nan) - speed) < 0.01
                   for v in perf.values())

    # -- a) SIGKILL the recorder --------------------------------------------------------
    def case_a(self) -> None:
        print('\n(a) SIGKILL the recorder mid-run')
        path = self.work / 'a_sigkill.mcap'
        self.start_recorder(path)
        time.sleep(self.rec_s)
        joined = self.joined()
        t_kill = self.lab.signal('recorder', signal.SIGKILL)
        rc = self.lab.wait('recorder', 5.0)
        time.sleep(0.3)
        self.killed_file = path
        recorded, warns = read_recording(path)
        topics = [t for t in self.compare_topics if t in recorded or t in joined]
        c = compare(self.probe, recorded, topics, t_kill, joined)
        last_log = max(max(v[0]) for v in recorded.values()) if recorded else None
        age = None if last_log is None else t_kill - last_log
        n_rec = sum(len(v[0]) for v in recorded.values())
        span_rate = sum(self.probe.logs[t].count(t_kill - 2 * NS, t_kill) for t in topics) / 2
        oldest = None if c['oldest_lost_ns'] is None else t_kill - c['oldest_lost_ns']
        print(f'  recorder rc {rc}; file {path.stat().st_size} bytes, {n_rec} readable '
              f'messages, {len(warns)} RecordingWarning(s): {warns[0][:110] if warns else ""}')
        print(f'  script received {c["received"]} messages on {len(topics)} topics up to the '
              f'kill (in span), file has {c["matched"]} of them, lost {c["lost"]} '
              f'(= {c["lost"] / max(span_rate, 1e-9):.3f} s at {span_rate:.0f} msg/s); '
              f'oldest lost received {_s(oldest)} before the kill')
        self.print_per_topic(c, only_lost=True)
        tol = 0.02
        self.add('a', 'recorder SIGKILL: age of last recorded msg',
                 f'<= {self.flush_s:g} s (flush_interval)', f'{_s(age)} before the kill',
                 age is not None and age <= (self.flush_s + tol) * NS and rc == -9)
        self.add('a', 'recorder SIGKILL: msgs lost (received - rec.)',
                 f'only the last {self.flush_s:g} s',
                 f'{c["received"]} - {c["matched"]} = {c["lost"]} lost, oldest '
                 f'{_s(oldest)} old', c['received'] > 0 and
                 (oldest is None or oldest <= (self.flush_s + tol) * NS))
        # restart to a new file: records again
        path2 = self.work / 'a_restarted.mcap'
        t0 = time.time_ns()
        self.start_recorder(path2)

        wanted = [t_ for t_ in self.compare_topics if len(self.probe.logs[t_].recv)]
        state: dict = {}

        def all_topics() -> bool:
            info, state['err'] = recording_info(path2)
            state['info'] = info
            topics = info['topics'] if info else {}
            state['missing'] = [t_ for t_ in wanted if not topics.get(t_, {}).get('count')]
            return not state['missing']
        ok = wait_until(all_topics, 8.0, poll=0.5)
        t1 = time.time_ns()
        info, missing = state.get('info'), state.get('missing', wanted)
        n = info['message_count'] if info else 0
        print(f'  restarted recorder: {n} messages on disk {(t1 - t0) / NS:.2f} s after its '
              f'start; topics without a message: {missing or "none"}; the script\'s '
              f'/drive/command writer is matched with {self.cmd_matched} reader(s) '
              f'(a SIGKILLed reader counts until its DDS lease expires)')
        self.add('a', 'recorder restarted to a new file', 'records every topic again (8 s)',
                 f'{len(wanted) - len(missing)}/{len(wanted)} topics, {n} msgs on disk '
                 f'{(t1 - t0) / NS:.1f} s after start', ok and n > 0,
                 '' if ok else f'nothing recorded on {", ".join(missing)}: the restarted '
                 'recorder is not matched by those publishers (Fast DDS SHM port of the '
                 'SIGKILLed process)')

    def print_per_topic(self, c: dict, only_lost: bool = False) -> None:
        for topic, (n, m, lost) in c['topics'].items():
            if lost or not only_lost:
                at = c['where'].get(topic)
                extra = '' if at is None else (
                    f'  (first lost {at[0]:.3f} s into the span; recorder receive gap '
                    f'around it {"-" if at[1] is None else f"{at[1]:.3f} s"})')
                print(f'    {topic:<30} received {n:>6}  recorded {m:>6}  lost {lost:>4}{extra}')

    # -- b) SIGTERM / SIGINT to the recorder ---------------------------------------------
    def case_b(self) -> None:
        for sig, name, fname in ((signal.SIGTERM, 'SIGTERM', 'b_sigterm.mcap'),
                                 (signal.SIGINT, 'SIGINT', 'b_sigint.mcap')):
            print(f'\n(b) {name} to the recorder')
            path = self.work / fname
            if not (self.lab.alive('recorder') and self.recorder_file == path):
                if self.lab.alive('recorder'):
                    self.lab.stop('recorder')
                self.start_recorder(path)
            time.sleep(self.rec_s)
            joined = self.joined()
            t_sig = self.lab.signal('recorder', sig)
            rc = self.lab.wait('recorder', 15.0)
            stop_s = (time.time_ns() - t_sig) / NS
            info, err = recording_info(path)
            indexed = bool(info and info['indexed'])
            recorded, warns = read_recording(path)
            topics = [t for t in self.compare_topics if t in recorded or t in joined]
            c = compare(self.probe, recorded, topics, t_sig, joined)
            print(f'  recorder rc {rc} after {stop_s:.2f} s; indexed {indexed}, '
                  f'{info["message_count"] if info else 0} messages, {len(warns)} warning(s) '
                  f'{err}')
            ages = '' if not c['lost'] else (
                f' (received by the script {(t_sig - c["newest_lost_ns"]) / 1e6:.1f} to '
                f'{(t_sig - c["oldest_lost_ns"]) / 1e6:.1f} ms before the signal)')
            print(f'  over the common span: script received {c["received"]}, file has '
                  f'{c["matched"]}, lost {c["lost"]}{ages}')
            self.print_per_topic(c, only_lost=True)
            if sig == signal.SIGTERM:
                self.complete_file = path if indexed else self.complete_file
            self.add('b', f'recorder {name}: file complete, msgs lost',
                     'rc 0, indexed, 0 lost',
                     f'rc {rc}, indexed {"yes" if indexed else "NO"}, {c["lost"]} lost of '
                     f'{c["received"]}', rc == 0 and indexed and c['lost'] == 0
                     and c['received'] > 0 and not warns)

    # -- c) kill -9 and restart the twin and the rig --------------------------------------
    def case_c(self) -> None:
        for name, topic, other, stream in (('twin', '/twin/state', '/rig/truth', 'twin_state'),
                                           ('rig', '/rig/truth', '/twin/state', 'truth')):
            print(f'\n(c) kill -9 the {name}, restart it')
            probe = self.probe
            log = probe.logs[topic]
            before = [d for d in probe.diags if d[0] < time.time_ns()]
            diag0 = before[-1][3] if before else {}
            t_kill = self.lab.signal(name, signal.SIGKILL)
            rc = self.lab.wait(name, 5.0)
            time.sleep(self.outage_s)
            t_start = self.lab.start(name)
            got = wait_until(lambda: log.index_after(t_start) < len(log.recv), 30.0)
            i_old = max(0, log.index_after(t_kill) - 1)
            if not got:
                self.add('c', f'{name} kill -9 / restart', f'resumes <= {RESTART_BOUND_S:g} s',
                         f'no {topic} within 30 s of the restart', False,
                         self.lab.log_text(name)[-300:])
                continue
            i_new = log.index_after(t_start)
            t_first = log.recv[i_new]
            resume = (t_first - t_start) / NS
            span = max(1, t_first - t_kill)
            drive_hz = probe.logs['/drive/state'].count(t_kill, t_first) / (span / NS)
            other_hz = probe.logs[other].count(t_kill, t_first) / (span / NS)
            effort = [e for t, _v, e, recv in probe.drive if t_kill + NS < recv < t_first]
            # the analysis reports on its next period(s) after the first new sample
            wait_until(lambda: any(d[0] > t_first + int(1.2 * NS) for d in probe.diags), 6.0)
            after = [d for d in probe.diags if d[0] > t_first + int(1.2 * NS)]
            diag1 = after[0][3] if after else {}
            msgs = [d[2] for d in probe.diags if t_kill < d[0] <= (after[0][0] if after
                                                                   else t_kill)]
            gaps = diag1.get(f'{stream}_gaps', 0) - diag0.get(f'{stream}_gaps', 0)
            missing = diag1.get(f'{stream}_missing', 0) - diag0.get(f'{stream}_missing', 0)
            rate = diag1.get(f'{stream}_nominal_rate_hz') or 1000.0
            rep_gap = (missing + gaps) / rate
            # every stamp gap the script saw up to that report (a restarted node may skip
            # backlog while it warms up): the analysis counts all of them
            t_diag = after[0][0] if after else time.time_ns()
            j_end = max(i_new, log.index_after(t_diag - int(0.1 * NS)))
            st = log.stamp[i_old:j_end]
            jumps = [b - a for a, b in zip(st, st[1:]) if b - a > 1.5 * NS / rate]
            seen_gap = sum(jumps) / NS
            said = any(f'{topic}: ' in m and 'gap(s)' in m for m in msgs)
            print(f'  {name} rc {rc}; restarted after {self.outage_s:g} s outage; first '
                  f'{topic} {resume:.2f} s after the process start')
            print(f'  during the outage: /drive/state {drive_hz:.1f} Hz, {other} '
                  f'{other_hz:.0f} Hz' + (f', drive effort {effort[-1]:g} N*m' if effort
                                           else ''))
            print(f'  {topic} stamps: the script saw {len(jumps)} gap(s) totalling '
                  f'{seen_gap:.3f} s up to the next analysis report (largest '
                  f'{max(jumps, default=0) / NS:.3f} s); the node was down '
                  f'{(t_start - log.stamp[i_new - 1]) / NS:.3f} s (last sample -> restart)')
            print(f'  analysis /diagnostics: '
                  f'{stream}_gaps +{gaps:g}, {stream}_missing +{missing:g} '
                  f'(= {rep_gap:.3f} s at {rate:g} Hz); messages: '
                  f'{"; ".join(sorted(set(m[:90] for m in msgs)))[:300]}')
            ok_rest = rc == -9 and drive_hz >= 0.8 * self.drive_rate and other_hz > 100
            ok_resume = resume <= RESTART_BOUND_S
            # the true gap lies between the down time (last old sample -> process start)
            # and what the script saw (it may match the new writer later than the analysis)
            down = (t_start - log.stamp[i_new - 1]) / NS
            ok_gap = gaps >= 1 and down - 0.02 <= rep_gap <= seen_gap + 0.02
            self.add('c', f'{name} kill -9: others keep running',
                     f'drive state >= {0.8 * self.drive_rate:g} Hz',
                     f'drive {drive_hz:.0f} Hz, {other} {other_hz:.0f} Hz', ok_rest)
            self.add('c', f'{name} restart: resumes publishing',
                     f'<= {RESTART_BOUND_S:g} s after start', f'{resume:.2f} s', ok_resume)
            self.add('c', f'{name} gap in analysis diagnostics',
                     'reported, down time <= length <= seen',
                     f'reported {gaps:g} gap(s), {rep_gap:.3f} s; down {down:.3f} s, seen '
                     f'{seen_gap:.3f} s ({len(jumps)} gap(s))', ok_gap and said)
            time.sleep(1.0)

    # -- d) the servo drive dies --------------------------------------------------------
    def wait_perf(self, t_ns: int, timeout: float = 8.0) -> dict[str, Optional[dict]]:
        """The first rig and twin performance reports received after ``t_ns``."""
        def first() -> dict[str, Optional[dict]]:
            return {p: next((v for recv, v in items if recv > t_ns), None)
                    for p, items in self.probe.perf.items()}
        wait_until(lambda: all(v is not None for v in first().values()),
                   timeout + max(0.0, (t_ns - time.time_ns()) / NS))
        return first()

    def case_d(self) -> None:
        print('\n(d) SIGTERM the servo drive')
        probe = self.probe
        v_before = probe.drive_speed()
        t_sig = self.lab.signal('servo_drive', signal.SIGTERM)
        rc = self.lab.wait('servo_drive', 15.0)
        t_exit = time.time_ns()
        exit_s = (t_exit - t_sig) / NS
        time.sleep(0.3)
        after = [d for d in probe.drive if d[3] >= t_sig]
        last = probe.drive[-1] if probe.drive else None
        # a controlled stop (ramp at max_acceleration) may precede the final zero state
        ramp_acc = max((abs(b[1] - a[1]) / ((b[0] - a[0]) / NS)
                        for a, b in zip(after, after[1:-1]) if b[0] > a[0]), default=0.0)
        # ramp, plus up to 0.5 s waiting for the final zero state to be acknowledged,
        # plus 1 s of process start-up/shutdown slack
        stop_bound = abs(v_before or 0.0) / self.max_acc + 1.5
        perf = self.wait_perf(t_exit + int((self.drive_timeout + 1.0) * NS))
        held = self.perf_text(perf)
        tail = ', '.join(f'{d[1]:.6g}' for d in after[-3:])
        print(f'  drive rc {rc} {exit_s:.2f} s after the signal (bound {stop_bound:.2f} s); '
              f'speed before {v_before}; {len(after)} state(s) after the signal (ramp '
              f'{ramp_acc:.3f} rad/s^2), last speeds {tail}; then {held}')
        final_zero = (bool(after) and last is not None and last[1] == 0.0 and rc == 0
                      and exit_s <= stop_bound and ramp_acc <= self.max_acc * (1 + 1e-6))
        models_zero = all(v is not None and v.get('drive_stale') == 1.0
                          and v.get('drive_speed_rad_s') == 0.0 for v in perf.values())
        self.add('d', 'drive SIGTERM: last /drive/state', 'speed 0 (script, rig, twin)',
                 f'rc {rc} after {exit_s:.2f} s, {v_before:.3f} -> {last[1]:g} rad/s '
                 f'({len(after)} states, ramp {ramp_acc:.2f} rad/s^2); {held}',
                 final_zero and models_zero,
                 '' if final_zero and models_zero else
                 'the final zero state did not reach every subscriber: it is published '
                 'right before the node is destroyed (servo_drive.close)')
        t_en, t_at, perf = self.restart_drive()
        print(f'  drive restarted: enabled {t_en:.2f} s, at speed {t_at:.2f} s after start; '
              f'{self.perf_text(perf)}')
        self.add('d', 'drive restarted after SIGTERM', 'rig/twin follow it again',
                 self.perf_text(perf), self.follows(perf, SPEED))

        print('\n(d) SIGKILL the servo drive')
        time.sleep(0.5)
        v_last = probe.drive_speed()
        t_kill = self.lab.signal('servo_drive', signal.SIGKILL)
        rc = self.lab.wait('servo_drive', 5.0)
        t_check = t_kill + int((self.drive_timeout + 1.0) * NS)
        perf = self.wait_perf(t_check)
        truth_hz = probe.logs['/rig/truth'].count(t_check, time.time_ns()) / (
            (time.time_ns() - t_check) / NS)
        ok = rc == -9 and truth_hz > 500
        parts = []
        for p, v in perf.items():
            if v is None:
                ok = False
                parts.append(f'{p}: no report')
                continue
            stale, speed = v.get('drive_stale'), v.get('drive_speed_rad_s')
            ok &= stale == 1.0 and abs(speed - v_last) <= 1e-4 * max(1.0, abs(v_last))
            parts.append(f'{p}: stale {stale:g}, holds {speed:g}')
        print(f'  drive rc {rc}; last speed {v_last}; {"; ".join(parts)}; rig/truth '
              f'{truth_hz:.0f} Hz')
        self.add('d', 'drive SIGKILL: rig/twin hold last speed',
                 f'stale=1, speed = last ({v_last:.4g})', '; '.join(parts), ok)
        t_en, t_at, perf = self.restart_drive()
        print(f'  drive restarted: enabled {t_en:.2f} s, at speed {t_at:.2f} s after start; '
              f'{self.perf_text(perf)}')
        self.add('d', 'drive restarted after SIGKILL', 'rig/twin follow it again',
                 self.perf_text(perf), self.follows(perf, SPEED))

    # -- e) command flood ----------------------------------------------------------------
    def refused_counts(self) -> list[int]:
        return [int(m) for m in REFUSED_RE.findall(self.lab.log_text('servo_drive'))]

    def refusal_marker(self) -> Optional[int]:
        """Send one NaN (after the 1 s log throttle) and read the drive's running count."""
        n0 = len(self.refused_counts())
        time.sleep(1.2)
        self.probe.publish(math.nan)
        ok = wait_until(lambda: len(self.refused_counts()) > n0, 5.0)
        return self.refused_counts()[-1] if ok else None

    def flood_values(self, n: int, seed: int) -> tuple[list[float], int]:
        """valid, NaN, +max, out of range, -max in turn; returns (values, invalid count)."""
        rng = random.Random(seed)
        vmax = self.max_speed
        bad = (vmax * 1.001, -vmax * 1.5, math.inf, -math.inf, 1e9, -1e300)
        values, invalid = [], 0
        for i in range(n):
            v = (rng.uniform(-vmax, vmax), math.nan, vmax, bad[(i // 5) % len(bad)],
                 -vmax)[i % 5]
            invalid += not (math.isfinite(v) and abs(v) <= vmax)
            values.append(v)
        return values, invalid

    def case_e(self) -> None:
        print(f'\n(e) flood /drive/command with {FLOOD_N} commands')
        probe = self.probe
        if not self.lab.alive('servo_drive'):
            self.restart_drive()
        elif abs((probe.drive_speed() or 0.0) - SPEED) > 0.01:
            ok, msg = probe.enable(True)
            probe.speed = SPEED
            if not ok or probe.wait_speed(SPEED, 0.01, SPEED / self.max_acc + 5.0) is None:
                raise RuntimeError(f'drive not running before the flood: {msg}')
        vmax = self.max_speed
        r0 = self.refusal_marker()
        values, invalid = self.flood_values(FLOOD_N, 11)
        cmd_log = probe.logs['/drive/command']
        probe.speed = None
        time.sleep(0.15)
        n_cmd0 = len(cmd_log.recv)
        t0 = time.time_ns()
        for v in values:
            probe.publish(v)
        t1 = time.time_ns()
        probe.speed = TARGET2        # the next valid command, then 10 Hz
        v_end = probe.drive_speed()
        ramp = abs(v_end - TARGET2) / self.max_acc + 5 * self.tau + 0.5
        t_follow = probe.wait_speed(TARGET2, 0.01, ramp + 5.0, after_ns=t1)
        follow = None if t_follow is None else (t_follow - t1) / NS
        r1 = self.refusal_marker()
        heard = len(cmd_log.recv) - n_cmd0
        rejected = None if r0 is None or r1 is None else r1 - r0 - 1
        # the same mix paced at 500/s: what the drive counts when every command arrives
        paced, paced_invalid = self.flood_values(1000, 12)
        probe.speed = None
        t2 = time.monotonic()
        for i, v in enumerate(paced):
            delay = t2 + i / 500.0 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            probe.publish(v)
        probe.speed = TARGET2
        r2 = self.refusal_marker()
        paced_rejected = None if r1 is None or r2 is None else r2 - r1 - 1
        t_end = time.time_ns()
        states = [d for d in probe.drive if t0 - NS <= d[3] <= t_end]
        vs = [abs(v) for _, v, _, _ in states]
        acc = [abs(b[1] - a[1]) / ((b[0] - a[0]) / NS)
               for a, b in zip(states, states[1:]) if b[0] > a[0]]
        v_peak = max(vs) if vs else math.nan
        a_peak = max(acc) if acc else math.nan
        rate = FLOOD_N / max(1e-9, (t1 - t0) / NS)
        print(f'  flood: {FLOOD_N} commands ({invalid} invalid) in {(t1 - t0) / NS:.3f} s '
              f'({rate:.0f}/s); the script\'s own /drive/command subscriber (depth 5000) got '
              f'{heard} (incl. markers)')
        print(f'  drive refusal count (log): {r0} before, {r1} after (2 NaN markers) -> '
              f'{rejected} refused in the flood')
        print(f'  paced: 1000 commands ({paced_invalid} invalid) at 500/s -> '
              f'{paced_rejected} refused (count {r2})')
        print(f'  /drive/state over {len(states)} states: peak |speed| {v_peak:.4f} rad/s '
              f'(max {vmax:g}), peak |accel| {a_peak:.4f} rad/s^2 (max {self.max_acc:g})')
        print(f'  after the flood ({v_end:.3f} rad/s) {TARGET2} rad/s commanded: reached in '
              f'{"-" if follow is None else f"{follow:.3f}"} s (ramp bound {ramp:.2f} s)')
        self.add('e', 'flood: speed / acceleration limits',
                 f'|w| <= {vmax:g}, |dw/dt| <= {self.max_acc:g}',
                 f'{v_peak:.4f} rad/s, {a_peak:.4f} rad/s^2 ({len(states)} states)',
                 len(states) > 100 and v_peak <= vmax * (1 + 1e-9)
                 and a_peak <= self.max_acc * (1 + 1e-6))
        # Documented bound: every invalid command that reaches the drive is refused and
        # counted (paced run: all of them reach it). A flood faster than the drive's
        # executor overflows its KEEP_LAST queue (COMMAND_QOS depth): those commands are
        # dropped by DDS before the drive sees them -- never acted upon, so the limits
        # above still hold -- and are reported here, not counted as refusals.
        note = '' if rejected == invalid else (
            f'{invalid - (rejected or 0)} invalid flood commands were dropped by DDS before '
            f'the drive (queue depth {_command_depth()}, {rate:.0f} cmd/s); never acted upon')
        self.add('e', 'flood: invalid commands refused and counted',
                 'paced: all counted; flood: refused <= invalid, none acted upon',
                 f'{rejected} of {invalid} reached and refused ({rate:.0f} cmd/s); '
                 f'paced 500/s: {paced_rejected} of {paced_invalid}',
                 paced_rejected == paced_invalid and (rejected or 0) <= invalid, note)
        self.add('e', 'flood: next valid command followed',
                 f'<= {ramp:.2f} s (ramp + 5 tau + 0.5)',
                 '-' if follow is None else f'{follow:.2f} s to {TARGET2} rad/s',
                 follow is not None and follow <= ramp)

    # -- f) damaged recordings -----------------------------------------------------------
    def make_variants(self, src: Path) -> list[tuple[str, Path]]:
        data = src.read_bytes()
        n = len(data)
        d = self.work / 'damaged'
        d.mkdir(exist_ok=True)
        out = []
        cuts = ([0, 20, n // 2, n - 1] if self.quick else
                [0, 8, 20, n // 10, n // 3, n // 2, 3 * n // 4, 9 * n // 10, n - 100, n - 1])
        for c in cuts:
            p = d / f'trunc_{c}.mcap'
            p.write_bytes(data[:c])
            out.append((f'truncated at {c} B ({100 * c / n:.0f} %)', p))
        rng = random.Random(5)

        def flipped(label: str, name: str, positions: list[int]) -> None:
            buf = bytearray(data)
            for pos in positions:
                buf[pos] ^= 0xFF
            p = d / name
            p.write_bytes(bytes(buf))
            out.append((label, p))
        tail = max(64, n // 50)
        flipped('64 bytes flipped in the chunks', 'flip_chunks.mcap',
                [rng.randrange(n // 5, 4 * n // 5) for _ in range(64)])
        flipped('16 bytes flipped in the summary', 'flip_summary.mcap',
                [rng.randrange(n - tail, n - 40) for _ in range(16)])
        flipped('header length field flipped', 'flip_header.mcap', [15])
        if not self.quick:
            flipped('footer magic flipped', 'flip_footer.mcap', [n - 3])
            flipped('first chunk length flipped', 'flip_chunk_length.mcap',
                    [self.first_chunk_offset(data) + 8])
            flipped('1 byte flipped mid-file', 'flip_one.mcap', [n // 2])
        if self.killed_file is not None and self.killed_file.exists():
            out.append(('unfinished (SIGKILLed recorder, a)', self.killed_file))
        return out

    @staticmethod
    def first_chunk_offset(data: bytes) -> int:
        import struct
        pos = 8
        while pos + 9 <= len(data):
            op, length = struct.unpack_from('<BQ', data, pos)
            if op == 0x06:
                return pos
            pos += 9 + length
        return 8

    def tool_cmds(self, path: Path, tag: str) -> list[tuple[str, list[str], float]]:
        py = sys.executable
        cli = str(Path(self.args.bin_dir) / 'drill-twin')
        return [('analyze', [cli, 'analyze', str(path), '--out', str(self.work / f'an_{tag}')],
                 120.0),
                ('replay', [cli, 'replay', str(path), '--rate', '50', '--no-progress'], 60.0),
                ('recover', [py, '-c', RECOVER_CODE, str(path),
                             str(self.work / f'rec_{tag}.mcap')], 60.0)]

    @staticmethod
    def one_line(tool: str, r: CmdResult) -> str:
        if r.timed_out:
            return f'TIMEOUT after {r.wall:.0f} s'
        if r.traceback:
            lines = [ln for ln in r.err.splitlines() if ln.strip()]
            return 'TRACEBACK: ' + (lines[-1] if lines else '?')
        lines = [ln.strip() for ln in (r.out + '\n' + r.err).splitlines() if ln.strip()]
        keys = {'analyze': ('error', 'analysed'), 'replay': ('error', 'replayed'),
                'recover': ('error', 'recovered')}[tool]
        for key in keys:
            for ln in lines:
                if key in ln and 'warning' not in ln[:30]:
                    return ln
        return lines[-1] if lines else '(no output)'

    def run_tools(self, jobs: list[tuple[str, str, list[str], float]]) -> list:
        """(label, tool, args, timeout) -> results, two at a time."""
        def run(job):
            label, tool, cmd, timeout = job
            return label, tool, run_cmd(cmd, timeout, self.env)
        with ThreadPoolExecutor(max_workers=2) as pool:
            return list(pool.map(run, jobs))

    def offline(self) -> None:
        """Recovery of the SIGKILLed file (a) and the damaged files (f), lab stopped."""
        jobs = []
        if 'a' in self.args.cases and self.killed_file is not None:
            rec = self.work / 'a_recovered.mcap'
            jobs.append(('a', 'recover', [sys.executable, '-c', RECOVER_CODE,
                                          str(self.killed_file), str(rec)], 60.0))
        if 'f' in self.args.cases:
            src = self.complete_file
            if src is None:
                src = self.work / 'simulated.mcap'
                print('\n(f) no live recording of b: simulating one')
                run_cmd([str(Path(self.args.bin_dir) / 'drill-twin'), 'simulate',
                         '--duration', '6', '--out', str(src), '--overwrite'], 120.0,
                        self.env)
            variants = self.make_variants(src)
            for i, (label, path) in enumerate(variants):
                for tool, cmd, timeout in self.tool_cmds(path, f'f{i}'):
                    jobs.append((label, tool, cmd, timeout))
        if not jobs:
            return
        a_jobs = [j for j in jobs if j[0] == 'a']
        if a_jobs:
            print('\n(a) recover() the SIGKILLed file, then drill-twin analyze the copy')
            (_, _, r), = self.run_tools(a_jobs)
            rec = self.work / 'a_recovered.mcap'
            readable = None
            if self.killed_file is not None:
                recorded, _ = read_recording(self.killed_file)
                readable = sum(len(v[0]) for v in recorded.values())
            m = re.search(r'recovered (\d+) messages', r.out)
            copied = int(m.group(1)) if m else None
            print(f'  recover: rc {r.rc}, {self.one_line("recover", r)}')
            an = run_cmd([str(Path(self.args.bin_dir) / 'drill-twin'), 'analyze', str(rec),
                          '--out', str(self.work / 'an_a_recovered')], 120.0, self.env)
            head = self.one_line('analyze', an)
            print(f'  analyze: rc {an.rc} in {an.wall:.1f} s: ' + ' | '.join(
                ln.strip() for ln in an.out.splitlines()[:3]))
            self.add('a', 'recover() + analyze of the killed file',
                     'copy = readable msgs; analyze rc 0',
                     f'{copied} of {readable} copied; analyze rc {an.rc}',
                     r.rc == 0 and copied == readable and an.rc == 0 and not an.traceback,
                     '' if an.rc == 0 else head)
        f_jobs = [j for j in jobs if j[0] != 'a']
        if f_jobs:
            print(f'\n(f) damaged recordings: {len(f_jobs) // 3} files x analyze / replay '
                  '--rate 50 / recover')
            results = self.run_tools(f_jobs)
            bad: dict[str, list[str]] = {'analyze': [], 'replay': [], 'recover': []}
            count: dict[str, int] = {k: 0 for k in bad}
            worst: dict[str, float] = {k: 0.0 for k in bad}
            for label, tool, r in results:
                line = self.one_line(tool, r)
                ok = not r.timed_out and not r.traceback and r.rc in (0, 2)
                count[tool] += 1
                worst[tool] = max(worst[tool], r.wall)
                if not ok:
                    bad[tool].append(f'{label}: {line}')
                print(f'  {label:<38} {tool:<8} rc {str(r.rc):>4} {r.wall:5.1f} s  '
                      f'{line[:150]}{"" if ok else "   <-- FAIL"}')
            for tool in ('analyze', 'replay', 'recover'):
                self.add('f', f'damaged files: {tool}',
                         'rc 0/2, no hang, no traceback',
                         f'{count[tool] - len(bad[tool])}/{count[tool]} ok, slowest '
                         f'{worst[tool]:.1f} s', not bad[tool], '; '.join(bad[tool])[:300])

    # -- run ------------------------------------------------------------------------------
    def run(self) -> int:
        t0 = time.monotonic()
        # b first: its recorders start on a lab where nothing was killed yet
        online = [c for c in 'bacde' if c in self.args.cases]
        try:
            if online:
                self.start_lab()
                for case in online:
                    try:
                        getattr(self, f'case_{case}')()
                    except Exception as exc:  # noqa: BLE001 - a case failing is a result
                        self.add(case, f'case {case} aborted', 'runs to the end',
                                 f'{type(exc).__name__}: {exc}'[:200], False)
                        dead = [n for n in LAB_NODES if not self.lab.alive(n)]
                        for name in dead:
                            print(f'  restarting {name} after the aborted case')
                            if name == 'servo_drive':
                                try:
                                    self.restart_drive()
                                except Exception:  # noqa: BLE001
                                    pass
                            else:
                                self.lab.start(name)
        finally:
            rcs = self.lab.stop_all()
            if self.probe is not None:
                self.probe.close()
                self.probe = None
        if rcs:
            print(f'\nlab stopped (SIGINT): exit status {rcs}')
        self.offline()
        wall = time.monotonic() - t0
        self.print_table(wall)
        return 0 if self.rows and all(r.ok for r in self.rows) else 1

    def print_table(self, wall: float) -> None:
        w = (3, 44, 34, 48)
        print(f'\nfault injection: {len(self.rows)} checks, {wall:.0f} s'
              f'{" (--quick)" if self.quick else ""}')
        head = (f'{"":<{w[0]}}{"fault":<{w[1]}}{"expected bound":<{w[2]}}'
                f'{"measured":<{w[3]}}result')
        print(head)
        print('-' * len(head))
        for r in self.rows:
            meas = textwrap.wrap(r.measured, w[3] - 2) or ['']
            bound = textwrap.wrap(r.bound, w[2] - 2) or ['']
            fault = textwrap.wrap(r.fault, w[1] - 2) or ['']
            n = max(len(meas), len(bound), len(fault))
            for i in range(n):
                cells = [r.case if i == 0 else '', fault[i] if i < len(fault) else '',
                         bound[i] if i < len(bound) else '', meas[i] if i < len(meas) else '']
                tail = ('PASS' if r.ok else 'FAIL') if i == 0 else ''
                print(f'{cells[0]:<{w[0]}}{cells[1]:<{w[1]}}{cells[2]:<{w[2]}}'
                      f'{cells[3]:<{w[3]}}{tail}')
            if r.note and not r.ok:
                for ln in textwrap.wrap(f'note: {r.note}', sum(w) - w[0]):
                    print(f'{"":<{w[0]}}{ln}')
        failed = [r for r in self.rows if not r.ok]
        print(f'{len(self.rows) - len(failed)} PASS, {len(failed)} FAIL')


def parse_args(argv: Optional[list[str]]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true',
                   help='shorter recordings and outages, fewer damaged files')
    p.add_argument('--cases', default='abcdef', help='subset of abcdef (default: all)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID (default: 100 + pid %% 100)')
    p.add_argument('--params', default=str(PARAMS), help='parameter file (config/lab.yaml)')
    p.add_argument('--bin-dir', default=str(Path(sys.executable).parent),
                   help='directory of the executables (default: the interpreter\'s)')
    p.add_argument('--keep', action='store_true', help='keep the work directory')
    p.add_argument('--fastdds-transports', metavar='KIND',
                   help='FASTDDS_BUILTIN_TRANSPORTS for every process (e.g. UDPv4; '
                   'default: as in the environment)')
    args = p.parse_args(argv)
    if set(args.cases) - set('abcdef'):
        p.error(f'--cases {args.cases!r}: letters of abcdef only')
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        p.error('--domain-id must be in [0, 232]')
    missing = [n for n in LAB_NODES + ('recorder', 'drill-twin')
               if not (Path(args.bin_dir) / n).exists()]
    if missing:
        p.error(f'{", ".join(missing)} not found in {args.bin_dir} (--bin-dir)')
    return args


def main(argv: Optional[list[str]] = None) -> int:
    args = parse_args(argv)
    domain = args.domain_id if args.domain_id is not None else 100 + os.getpid() % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1',
               RCUTILS_LOGGING_BUFFERED_STREAM='0', RCUTILS_COLORIZED_OUTPUT='0')
    env.pop('ROS_STATIC_PEERS', None)
    if args.fastdds_transports:
        env['FASTDDS_BUILTIN_TRANSPORTS'] = args.fastdds_transports
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    if args.fastdds_transports:
        os.environ['FASTDDS_BUILTIN_TRANSPORTS'] = args.fastdds_transports
    os.environ.pop('ROS_STATIC_PEERS', None)
    workdir = Path(tempfile.mkdtemp(prefix='fault_injection_'))

    def on_signal(sig, _frame):
        raise SystemExit(128 + sig)
    signal.signal(signal.SIGTERM, on_signal)
    bench = Bench(args, workdir, env)
    rc = 1
    try:
        rc = bench.run()
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        rc = 130
    finally:
        if bench.probe is not None:
            bench.probe.close()
        bench.lab.stop_all(3.0)
        _kill_children()
        if args.keep or rc != 0:
            print(f'work directory kept: {workdir}')
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return rc


def _command_depth() -> int:
    """Depth of the drive's /drive/command subscription queue."""
    from drill_twin.nodes._common import COMMAND_QOS
    return COMMAND_QOS.depth


if __name__ == '__main__':
    sys.exit(main())

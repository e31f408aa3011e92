"""The multi-process lab: nodes of ``drill-twin lab`` in child processes, supervised.

With ``--processes multi`` the lab starts the servo drive (live runs), the recorder and
the analysis node each in a process of its own (this module run as
``python -m drill_twin.cli.lab_procs SPEC``), with the lab's parameters file and
overrides; the rig, the DAQ nodes, the twin, the operator and the Foxglove bridge stay in
the lab's process. Two cores then share the work that one GIL serialised, and the drive's
control loop and watchdog run in a process that no data load reaches.

Supervision (:class:`Supervisor`):

* start: each child prints ``READY`` once its node exists; the lab waits for every child
  (at most :data:`START_TIMEOUT` s, else it stops and says which did not start);
* a child that ends while the lab runs is reported on stderr (name, pid, exit status or
  signal) and the lab stops safely (drive ramp, recording closed): it is not restarted --
  a recording with a silent hole, or a drive that comes back by itself, is worse than a
  run that ends and says why;
* stop: SIGTERM to the drive and the analysis first (the drive's controlled stop, at most
  ``stop_timeout`` s, is recorded), then -- once the drive printed ``STOPPED`` (at rest,
  its final zero state sent), at the latest ``stop_timeout`` + 1 s later -- to the recorder
  (:data:`CLOSE_GRACE` s to finish its file); a child still alive after its time is
  killed (SIGKILL) and reported;
* no orphan: every child asks the kernel for SIGTERM when the lab's process dies
  (``prctl(PR_SET_PDEATHSIG)``), and also ends when its stdin -- a pipe only the lab
  holds -- reaches end of file (the lab was killed before the prctl took effect, or
  prctl is unavailable); each child has a process group of its own, so a terminal's
  Ctrl-C reaches the lab alone, which stops the children in order.

The drive and the recorder children ask for the niceness :data:`NICE` gives where the
system permits it, so the drive's 100 Hz control loop and watchdog keep their rate, and
the recorder its queues short, on a machine loaded beyond its cores.

Each child ends by printing ``RESULT {json}``: its exit status, its CPU time (user +
system, s) and, for the recorder, the messages recorded and lost per topic and its error.
A recorder started for a replay also prints ``PROGRESS {json}`` lines
(:mod:`drill_twin.cli.lab_flow`).
"""
from __future__ import annotations

import ctypes
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Optional

#: longest wait for a child's ``READY``, s (a loaded 2-core machine imports rclpy in ~3 s)
START_TIMEOUT = 60.0
#: after its SIGTERM, the recorder child has this long to finish its file, s (measured: it
#: closes in well under a second on an idle machine; at load 30 on 2 cores 3 s were not
#: enough, and a killed recorder leaves a file without index)
CLOSE_GRACE = 10.0
ROLES = ('drive', 'recorder', 'analysis')
#: after its close, the drive child waits this long at most for the recorder to acknowledge
#: its states (at load 24 the 0.5 s of close() left the last 0.6 s of the ramp unrecorded)
STATE_DELIVERY_S = 2.0
#: the capacity check (:class:`CapacityCheck`): once every node is up, after SETTLE_S,
#: for JUDGE_S the rig and the twin keep at least RTF x real time, lag at most BACKLOG_S
#: and skip no backlog
CAPACITY_SETTLE_S = 1.0
CAPACITY_JUDGE_S = 2.0
CAPACITY_RTF = 0.9
CAPACITY_BACKLOG_S = 0.5
PR_SET_PDEATHSIG = 1
#: the children's niceness when the system permits it (root or CAP_SYS_NICE), else they
#: keep the lab's: the drive's control loop and watchdog keep their 100 Hz on a machine
#: loaded beyond its cores (the CFS weight of nice -10 is ~9x that of nice 0), and the
#: recorder, which must take every message, is served before the producers
NICE = {'drive': -10, 'recorder': -5}


class Child:
    """One child process of the lab and what it reported on stdout."""

    def __init__(self, role: str, spec: dict) -> None:
        self.role = role
        self.ready = threading.Event()
        self.stopped = threading.Event()  # the drive: controlled stop and close done
        self.result: Optional[dict] = None
        self.progress: dict = {}  # the recorder's last PROGRESS line (flow control)
        self.expected_end = False
        env = dict(os.environ, DRILL_TWIN_DDS_SETUP='0', PYTHONUNBUFFERED='1')
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'drill_twin.cli.lab_procs',
             json.dumps(dict(spec, role=role, parent=os.getpid()))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, start_new_session=True)
        self._reader = threading.Thread(target=self._read, name=f'lab-{role}', daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.decode(errors='replace').rstrip('\n')
            if line == 'READY':
                self.ready.set()
            elif line == 'STOPPED':
                self.stopped.set()
            elif line.startswith('PROGRESS '):
                try:
                    self.progress = json.loads(line[9:])
                except ValueError:
                    pass
            elif line.startswith('RESULT '):
                try:
                    self.result = json.loads(line[7:])
                except ValueError:
                    pass
            elif line:
                print(f'[{self.role}] {line}', flush=True)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self, timeout: float) -> bool:
        """True if the child ended within ``timeout`` s (its stdout read to the end)."""
        try:
            self.proc.wait(timeout=max(0.0, timeout))
        except subprocess.TimeoutExpired:
            return False
        self._reader.join(2.0)
        return True

    def describe_end(self) -> str:
        rc = self.proc.returncode
        if rc is None:
            return 'still running'
        if rc < 0:
            return f'killed by {signal.Signals(-rc).name}'
        return f'exit status {rc}'


class Supervisor:
    """The lab's child processes: started, watched, stopped in order (module docstring)."""

    def __init__(self, roles, spec: dict, overrides: dict[str, dict]) -> None:
        self.children: dict[str, Child] = {}
        self.failure: Optional[str] = None
        self.record_failure = False  # the failure is the recorder's own write error
        try:
            for role in roles:
                self.children[role] = Child(role, dict(spec, overrides=overrides.get(role, {})))
        except BaseException:
            self.terminate()
            raise

    def wait_ready(self, spin, stop_requested, timeout: float = START_TIMEOUT) -> bool:
        """Spin (``spin(until, timeout)``) until every child is ready (True) or
        ``stop_requested()`` (False: a signal); DrillTwinError if a child ended or did not
        start in time."""
        from drill_twin.errors import DrillTwinError
        spin(lambda: stop_requested() or self.ended() is not None
             or all(c.ready.is_set() for c in self.children.values()), timeout)
        if stop_requested():
            return False
        gone = self.ended()
        if gone is not None:
            raise DrillTwinError(f'lab: the {gone.role} process ended at start-up '
                                 f'({gone.describe_end()})')
        late = [c.role for c in self.children.values() if not c.ready.is_set()]
        if late:
            raise DrillTwinError(f'lab: the {", ".join(late)} process(es) did not start '
                                 f'within {timeout:g} s')
        return True

    def ended(self) -> Optional[Child]:
        """The first child that ended without being told to, else None."""
        for child in self.children.values():
            if not child.expected_end and not child.alive:
                return child
        return None

    def check(self) -> bool:
        """True (once reported on stderr) when a child ended unexpectedly: the lab stops."""
        if self.failure is None:
            gone = self.ended()
            if gone is not None:
                gone.wait(0.0)  # its RESULT line read
                error = (gone.result or {}).get('record_error')
                if error:  # a write error (a full disk): the recorder's error line says it
                    self.failure = f'the recorder stopped: {error}'
                    self.record_failure = True
                    return True
                self.failure = (f'the {gone.role} process (pid {gone.proc.pid}) ended '
                                f'unexpectedly ({gone.describe_end()}): stopping the lab')
                print(f'drill-twin lab: {self.failure}', file=sys.stderr, flush=True)
        return self.failure is not None

    def stop(self, roles, spin, timeout: float, sig: Optional[int] = signal.SIGTERM,
             kill: bool = True, done=None) -> None:
        """``sig`` to ``roles``, spin until ``done(child)`` (default: it ended) holds for
        each or ``timeout`` s passed; then SIGKILL those still running (with ``kill``)."""
        done = done or (lambda c: not c.alive)
        children = [self.children[r] for r in roles if r in self.children and
                    self.children[r].alive]
        for child in children:
            child.expected_end = True
            if sig is not None:
                child.signal(sig)
        deadline = time.monotonic() + timeout
        while not spin(lambda: all(done(c) for c in children),
                       deadline - time.monotonic()) and time.monotonic() < deadline:
            # a signal ended the spin early: pass it on (a second one cuts the drive's
            # controlled stop short, as for the servo_drive executable)
            for child in children:
                if child.alive:
                    child.signal(sig or signal.SIGTERM)
        for child in children:
            if child.alive and not kill:
                continue
            if child.alive:
                print(f'drill-twin lab: the {child.role} process did not end within '
                      f'{timeout:g} s of its SIGTERM: killed', file=sys.stderr, flush=True)
                child.signal(signal.SIGKILL)
            child.wait(5.0)

    def signal(self, roles, sig: int) -> None:
        for role in roles:
            if role in self.children:
                self.children[role].signal(sig)

    def terminate(self) -> None:
        """Last resort (an exception in the lab): SIGTERM all, SIGKILL after 3 s."""
        for child in self.children.values():
            child.expected_end = True
            child.signal(signal.SIGTERM)
        end = time.monotonic() + 3.0
        for child in self.children.values():
            if not child.wait(end - time.monotonic()):
                child.signal(signal.SIGKILL)
                child.wait(2.0)

    def result(self, role: str) -> Optional[dict]:
        child = self.children.get(role)
        return None if child is None else child.result

    def recorder_progress(self):
        """The recorder child's progress (:class:`drill_twin.cli.lab_flow.RecorderProgress`,
        for the replay's flow control), None without one reporting it."""
        from drill_twin.cli.lab_flow import RecorderProgress
        child = self.children.get('recorder')
        return None if child is None or not child.progress else RecorderProgress(child)

    def cpu(self) -> dict[str, float]:
        """CPU time (s) each child reported."""
        return {r: c.result['cpu_s'] for r, c in self.children.items()
                if c.result and 'cpu_s' in c.result}


def drive_stop_timeout(config: str | None) -> float:
    """The drive's ``stop_timeout`` as the parameters file sets it (else its default)."""
    from drill_twin.nodes.servo_drive import DRIVE_EXTRAS
    value = DRIVE_EXTRAS['stop_timeout'][0]
    if config:
        import yaml
        try:
            with open(config) as f:
                doc = yaml.safe_load(f) or {}
        except (OSError, yaml.YAMLError):
            return value
        for section in ('/**', 'servo_drive', '/servo_drive'):
            params = ((doc.get(section) or {}).get('ros__parameters') or {})
            if isinstance(params.get('stop_timeout'), (int, float)):
                value = float(params['stop_timeout'])
    return value


class CapacityCheck:
    """Does the machine sustain the DAQ rate? Judged on the model nodes in the first seconds.

    From :meth:`arm` (every node up) the check skips ``CAPACITY_SETTLE_S`` (start-up
    transients), then watches the rig and the twin (objects of the lab's own process: read
    directly, so an executor buried in callbacks does not delay the verdict) for
    ``CAPACITY_JUDGE_S``: a node that skips a backlog, lags real time by more than
    ``CAPACITY_BACKLOG_S`` or advances its model slower than ``CAPACITY_RTF`` x real time
    makes :meth:`verdict` return the reason the run stops (printed once on stderr). After
    the judged window the check is done; the nodes' own catch-up policy and the recorder's
    loss accounting report what a later slow-down costs.
    """

    def __init__(self, nodes: dict, rate: float, started: float, enabled: bool = True,
                 clock=time.monotonic) -> None:
        self.nodes = nodes
        self.rate = rate
        self.started = started
        self.enabled = enabled
        self.clock = clock
        self.reason: Optional[str] = None
        self.figures: dict[str, float] = {}
        self.armed: Optional[float] = None
        self._base: dict[str, tuple[float, int, int]] = {}

    def arm(self) -> None:
        self.armed = self.clock()

    def _why(self, name: str, node, now: float) -> Optional[str]:
        model = node.model_time_ns
        if model is None:
            return None
        if name not in self._base:
            self._base[name] = (now, model, node.stats.skips)
            return None
        t0, m0, skips0 = self._base[name]
        wall_ns = int(now * 1e9)
        backlog = (node.get_clock().now().nanoseconds - model) * 1e-9
        if node.stats.skips > skips0:
            return f'the {name} skipped {(node.stats.skips - skips0)} backlog(s)'
        if backlog > CAPACITY_BACKLOG_S:
            return f'the {name} lags real time by {backlog:.2f} s'
        if now - t0 >= CAPACITY_JUDGE_S:
            rtf = (model - m0) / max(1, wall_ns - int(t0 * 1e9))
            self.figures[name] = rtf
            if rtf < CAPACITY_RTF:
                return f'the {name} ran at {rtf:.2f} x real time'
        return None

    def verdict(self) -> Optional[str]:
        if not self.enabled or self.armed is None or self.reason is not None:
            return self.reason
        now = self.clock()
        if now - self.armed < CAPACITY_SETTLE_S:
            return None
        slow = [why for why in (self._why(n, node, now) for n, node in self.nodes.items())
                if why]
        if slow:
            self.reason = (
                f'OVERLOAD: sensors.rate = {self.rate:g} Hz is more than this machine '
                f'sustains: {"; ".join(slow)} (needs >= {CAPACITY_RTF:g} x real time, at '
                f'most {CAPACITY_BACKLOG_S:g} s behind, no skip); stopped '
                f'{now - self.started:.1f} s after start ({now - self.armed:.1f} s after '
                'every node was up). Lower sensors.rate (or --capacity-check off to run '
                'behind real time)')
            print(f'drill-twin lab: {self.reason}', file=sys.stderr, flush=True)
            self.enabled = False
        elif len(self.figures) == len(self.nodes):
            self.enabled = False  # judged: the machine keeps up
        return self.reason


# -- the child side ---------------------------------------------------------------------------
def _die_with_parent(parent: int) -> None:
    """SIGTERM when the lab's process dies: prctl, and a thread watching stdin for EOF."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the lab died before the prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)

    def watch() -> None:
        try:  # the raw descriptor: a buffered sys.stdin would block interpreter shutdown
            while os.read(0, 4096):
                pass
        except OSError:
            pass
        if os.getppid() != parent:
            os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name='parent-watch', daemon=True).start()


_TELL_LOCK = threading.Lock()


def _tell(line: str) -> None:
    """One protocol line to the lab, whole (one write under a lock: the recorder's
    PROGRESS thread and the main thread both tell -- ``print`` writes the text and its
    newline apart, and a READY line interleaved with a PROGRESS one was lost, so the lab
    gave up on the recorder's start); a lab that is gone (closed pipe) means: stop."""
    try:
        with _TELL_LOCK:
            sys.stdout.write(line + '\n')
            sys.stdout.flush()
    except (BrokenPipeError, ValueError):
        os.kill(os.getpid(), signal.SIGTERM)


def _make_node(role: str, overrides: dict[str, Any]):
    from rclpy.parameter import Parameter
    params = [Parameter(k, value=v) for k, v in overrides.items()]
    if role == 'drive':
        from drill_twin.nodes.servo_drive import ServoDriveNode
        return ServoDriveNode(parameter_overrides=params)
    if role == 'recorder':
        from drill_twin.nodes.recorder import RecorderNode
        return RecorderNode(parameter_overrides=params)
    if role == 'analysis':
        from drill_twin.nodes.analysis import AnalysisNode
        return AnalysisNode(parameter_overrides=params)
    raise ValueError(f'lab child role {role!r} is invalid: expected one of {ROLES}')


def _lost(recorder) -> dict[str, int]:
    """Messages lost per topic: the closed recording's loss record (the node's own counters
    are gone with its subscriptions once it closed), else what the node counted."""
    from drill_twin.errors import DrillTwinError
    from drill_twin.recording.summary import summary
    if recorder.error is None:
        try:
            return {t: int(v['lost']) for t, v in summary(recorder.output)['loss'].items()}
        except (DrillTwinError, OSError, KeyError, TypeError, ValueError):
            pass
    return dict(recorder.lost_counts)


def child_main(argv: Optional[list] = None) -> int:
    """``python -m drill_twin.cli.lab_procs SPEC``: one node of the lab (module docstring)."""
    from drill_twin.nodes.runtime import run_nodes
    spec = json.loads((sys.argv if argv is None else argv)[1])
    _die_with_parent(int(spec['parent']))
    role = spec['role']
    made: list = []
    if role in NICE:  # before rclpy starts its threads: they inherit the niceness
        try:
            os.setpriority(os.PRIO_PROCESS, 0, min(NICE[role], os.getpriority(
                os.PRIO_PROCESS, 0)))
        except OSError:
            print(f'drill-twin lab ({role}): niceness {NICE[role]} not permitted; it runs '
                  f'at {os.getpriority(os.PRIO_PROCESS, 0)}', file=sys.stderr)

    def factory():
        node = _make_node(role, spec.get('overrides', {}))
        made.append(node)
        if role == 'drive':  # at rest and the zero state out: the recorder may finish
            close = node.close

            def close_and_tell() -> None:
                close()
                # the ramp and the final zero state reach the recorder before it stops
                # (close() waits 0.5 s; a recorder behind by a loaded machine needs more)
                node.wait_state_delivered(STATE_DELIVERY_S)
                _tell('STOPPED')
            node.close = close_and_tell
        if role == 'recorder' and spec.get('progress'):  # the lab's replay holds on it
            from drill_twin.cli.lab_flow import report_progress
            ended = threading.Event()
            rec_close = node.close

            def close_and_end() -> None:
                ended.set()
                rec_close()
            node.close = close_and_end
            ended.set()  # one line now, before READY: the lab has figures at once
            report_progress(node, ended, _tell)
            ended.clear()
            threading.Thread(target=report_progress, args=(node, ended, _tell),
                             name='progress', daemon=True).start()
        _tell('READY')
        return node

    def failed() -> bool:
        return bool(role == 'recorder' and made and made[0].error)

    rc = run_nodes([factory], [f'lab_{role}', '--executor', spec.get('executor', 'events'),
                               *spec.get('ros_args', [])], prog=f'drill-twin lab ({role})',
                   until=failed)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    result: dict[str, Any] = {'rc': rc, 'cpu_s': usage.ru_utime + usage.ru_stime}
    if made and role == 'recorder':
        rec = made[0]
        result.update(recorded=dict(rec.message_counts), lost=_lost(rec),
                      record_error=rec.error)
        rc = 1 if rec.error else rc
    if made and role == 'drive':
        result['drive_rejected'] = made[0].rejected
    try:
        with _TELL_LOCK:    # whole, as every protocol line (_tell)
            sys.stdout.write('RESULT ' + json.dumps(result) + '\n')
            sys.stdout.flush()
    except (BrokenPipeError, ValueError):  # the lab is gone: nobody to tell
        sys.stdout = None
    return rc


if __name__ == '__main__':
    sys.exit(child_main())

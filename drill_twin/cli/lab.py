"""``drill-twin lab``: the whole simulated lab in one process, launch-free.

Composes the servo drive, the virtual rig, the accelerometer and strain-gauge DAQ nodes,
the real-time twin, the analysis node, the recorder and an operator that enables the drive
and plays the speed profile -- all in one EventsExecutor, over real topics (Fast DDS) --
then runs ``drill-twin analyze`` on the recording.

With ``--replay FILE`` the rig side comes from a recording instead: the replay node
republishes the measured streams with ``/clock``, and the twin, analysis and recorder run
on that simulated time, so the new recording holds measurement and twin side by side.

Parameters: ``--config`` takes a ROS 2 parameter file (``config/lab.yaml``: sections per
node name, ``/**`` for all), exactly what each executable takes with
``--ros-args --params-file``; ``--set key=value`` overrides a model key in the rig and the
twin, ``--rig-set`` / ``--twin-set`` in one of them only.
"""
from __future__ import annotations

import argparse
import os
import resource
import signal
import sys
import threading
import time
from pathlib import Path

from drill_twin.errors import ConfigError

MEASURED_TOPICS = ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque',
                   '/rig/truth')
DEFAULT_PROCESSES = 'single'
#: --capacity-check auto judges DAQ rates above this (the shipped config/lab.yaml rate):
#: at the default rate an overloaded machine runs behind and reports it (skips, RTF)
CAPACITY_AUTO_ABOVE_HZ = 1000.0
#: exit status of a run the capacity check stopped
EXIT_OVERLOAD = 3


def add_parser(sub: argparse._SubParsersAction) -> None:
    from drill_twin.cli.options import add_speed_options, positive_float
    p = sub.add_parser(
        'lab', help='run the simulated lab (drive, rig, DAQ, twin, analysis, recorder)',
        description=__doc__.split('\n\n')[1])
    p.add_argument('--duration', type=positive_float, default=60.0, metavar='S',
                   help='length of the speed profile, s (default 60)')
    add_speed_options(p)
    p.add_argument('--config', metavar='PARAMS.yaml',
                   help='ROS 2 parameter file for the nodes (default: the installed '
                   'config/lab.yaml; "none" for the built-in defaults)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='model parameter for rig and twin (repeatable)')
    p.add_argument('--rig-set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--twin-set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--record', metavar='FILE.mcap', help='record every topic to this file')
    p.add_argument('--overwrite', action='store_true', help='replace an existing recording')
    p.add_argument('--report', metavar='DIR',
                   help='analysis report directory (default: FILE_report next to --record)')
    p.add_argument('--no-report', action='store_true', help='skip the analysis report')
    p.add_argument('--replay', metavar='FILE',
                   help='drive the twin from a recorded experiment instead of the rig')
    p.add_argument('--rate', type=positive_float, default=1.0,
                   help='replay speed factor (with --replay)')
    p.add_argument('--match-timeout', type=float, default=5.0, metavar='S',
                   help='with --replay: longest wait for the subscriptions on the replayed '
                   'topics to match before the first message (default 5; 0: at once)')
    p.add_argument('--delay', type=float, default=0.0, metavar='S',
                   help='with --replay: sleep S seconds more before the first message')
    p.add_argument('--executor', choices=('events', 'single', 'multi'), default='events')
    p.add_argument('--processes', choices=('single', 'multi'), default=DEFAULT_PROCESSES,
                   help='single: every node in this process; multi: the drive, the '
                   'recorder and the analysis in child processes of their own, supervised '
                   '(default: %(default)s; README, "The live lab")')
    p.add_argument('--capacity-check', choices=('auto', 'on', 'off'), default='auto',
                   help='stop within seconds, saying why (exit status 3), when the rig or '
                   'the twin cannot keep real time once the lab is up; auto (default): for '
                   'a sensors.rate above the shipped 1000 Hz; on: at every rate; off: run '
                   'on behind real time')
    p.add_argument('--domain-id', type=int, metavar='N',
                   help="ROS_DOMAIN_ID for this lab (default: the environment's)")
    p.add_argument('--foxglove', nargs='?', const='', metavar='[HOST:]PORT',
                   help='serve the live topics to Foxglove at ws://HOST:PORT (default '
                   '127.0.0.1:8765; another host exposes the data to that network)')
    p.set_defaults(func=cmd_lab)


def _overrides(*items: list[str], prefix: str = '') -> list:
    """``--set``-style items (later ones win) as rclpy Parameters, keys starting ``prefix``."""
    from rclpy.parameter import Parameter

    from drill_twin.config import parse_set
    values = {k: v for item in items for k, v in parse_set(item).items()}
    return [Parameter(k, value=v) for k, v in values.items() if k.startswith(prefix)]


#: SIGINT/SIGTERM received during the current ``cmd_lab`` (its handlers append to it)
_SIGNALS: list = []


def cmd_lab(args: argparse.Namespace) -> int:
    """The lab command; SIGINT/SIGTERM are stop requests from its first line to the end of
    the run (one received while the lab still starts up stops it as soon as it is up)."""
    _SIGNALS.clear()
    previous = {s: signal.signal(s, lambda *_: _SIGNALS.append(time.monotonic()))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _cmd_lab(args, previous)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _cmd_lab(args: argparse.Namespace, handlers: dict) -> int:
    from drill_twin.cli.lab_output import check_free_space, print_result
    from drill_twin.config import Config
    if args.domain_id is not None:
        if not 0 <= args.domain_id <= 232:
            raise ConfigError(f'--domain-id {args.domain_id} is out of range: [0, 232]')
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    # keep the lab's DDS traffic on this computer unless the user chose otherwise
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.record and os.path.exists(args.record) and not args.overwrite:
        raise ConfigError(f'refusing to overwrite existing recording {args.record!r} '
                          f'(--overwrite replaces it)')
    if args.record:
        check_free_space(args)
    if args.replay:
        result = _run_replay(args)
    else:
        from drill_twin.cli.options import profile_from_args
        from drill_twin.studies.simulate import check_profile
        cfg = Config()
        profile = profile_from_args(args, cfg, args.duration)
        check_profile(cfg, profile)
        result = _run_live(args, profile)
    for s, h in handlers.items():  # the report is not a lab run: signals act as usual
        signal.signal(s, h)
    print_result(result)
    if result.get('overload'):
        print(f'drill-twin lab: {result["overload"]}', file=sys.stderr)
        return EXIT_OVERLOAD
    if result.get('record_error') or result.get('child_failure'):
        return 1
    if args.record and not args.no_report:
        from drill_twin.analysis.run import AnalysisSettings
        from drill_twin.cli.analyze import analyze_to_report
        report = args.report or str(Path(args.record).with_suffix('')) + '_report'
        analyze_to_report([args.record], report, AnalysisSettings())
        print(f'report: {report}/report.md')
    return 0


class _Lab:
    """The nodes of one lab run in one executor of a private context, shut down together;
    with ``--processes multi`` also the child processes (:mod:`drill_twin.cli.lab_procs`)."""

    def __init__(self, args: argparse.Namespace) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        from drill_twin.nodes.access import refuse_second_drive
        from drill_twin.nodes.runtime import make_executor, prepare_middleware
        from drill_twin.resources import config_file
        if args.config is None:
            args.config = config_file('lab.yaml')
        elif args.config == 'none':
            args.config = None
        if args.config and not os.path.exists(args.config):
            raise ConfigError(f'--config {args.config!r}: no such file')
        self.args = args
        self.ros_args = ['--ros-args', '--params-file', args.config] if args.config else []
        prepare_middleware()
        self.context = rclpy.Context()
        rclpy.init(args=['drill-twin-lab'] + self.ros_args, context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.nodes: list = []
        try:  # labs do not meet by accident: another drive on this domain is an error
            self.claim = refuse_second_drive(self.context)
        except BaseException:
            rclpy.try_shutdown(context=self.context)
            raise
        self.executor = make_executor(args.executor, context=self.context)
        self._halt = threading.Event()
        self._threads: list = []
        self.supervisor = None
        self.recorder_node = None
        self.started = time.monotonic()

    @property
    def multi(self) -> bool:
        return getattr(self.args, 'processes', 'single') == 'multi'

    def __enter__(self) -> '_Lab':
        return self

    def __exit__(self, *exc) -> None:
        """The drive ramps to rest first, then every node closes (final publications)."""
        import rclpy

        from drill_twin.nodes.runtime import close_nodes, stop_nodes
        try:
            if self.supervisor is not None:
                self.stop_children()
            self._halt.set()
            for thread, executor in self._threads:
                thread.join(2.0)
                executor.shutdown()
            stop_nodes(self.nodes)
            close_nodes(self.nodes, self.executor)
        finally:
            if self.supervisor is not None:
                self.supervisor.terminate()
            rclpy.try_shutdown(context=self.context)

    def add(self, node_class, overrides=(), **kwargs):
        """A ``node_class`` node of the lab's context with these parameter overrides."""
        node = node_class(context=self.context, parameter_overrides=list(overrides), **kwargs)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def add_in_thread(self, node_class, overrides=()):
        """A node with its own executor on its own thread: its timers keep their rate
        whatever load the main executor carries (the drive's control loop and watchdog)."""
        from drill_twin.nodes.runtime import make_executor, spin_until
        node = node_class(context=self.context, parameter_overrides=list(overrides))
        self.nodes.append(node)
        executor = make_executor('single', context=self.context)
        executor.add_node(node)
        thread = threading.Thread(target=spin_until, args=(executor, self._halt.is_set),
                                  name=node.get_name(), daemon=True)
        thread.start()
        self._threads.append((thread, executor))
        return node

    @property
    def stop_requested(self) -> bool:
        """A SIGINT/SIGTERM arrived since the lab command began."""
        return bool(_SIGNALS)

    def spin(self, until, timeout: float) -> bool:
        """Spin until ``until()``, a new SIGINT/SIGTERM or ``timeout`` s; True if ``until``
        held."""
        from drill_twin.nodes.runtime import spin_until
        seen = len(_SIGNALS)
        spin_until(self.executor, lambda: len(_SIGNALS) > seen or until(), timeout)
        return until()

    def start_children(self, roles, overrides: dict[str, dict], progress=False) -> None:
        """With ``--processes multi``: start ``roles`` in child processes (``progress``:
        the recorder reports its counts, for the replay's flow control)."""
        from drill_twin.cli.lab_procs import Supervisor
        self.supervisor = Supervisor(roles, {'executor': self.args.executor, 'progress':
                                             progress, 'ros_args': self.ros_args}, overrides)

    def wait_children(self) -> None:
        if self.supervisor is not None:
            if not self.supervisor.wait_ready(self.spin, lambda: self.stop_requested):
                return
            print('lab: processes: lab (pid %d), ' % os.getpid() + ', '.join(
                f'{c.role} (pid {c.proc.pid})' for c in self.supervisor.children.values()),
                flush=True)

    def failed(self) -> bool:
        """The recorder stopped with an error, or a child process ended unexpectedly."""
        rec = self.recorder_node
        if rec is not None and rec.error is not None:
            return True
        return self.supervisor is not None and self.supervisor.check()

    def wait_delivered(self, timeout: float) -> bool:
        """Wait (at most ``timeout`` s in all) until every reliable subscriber -- the
        recorder in its own process above all -- acknowledged what this process's nodes
        published; True if all did. Before the recorder is told to stop, so that what is in
        flight to a recorder behind by a loaded machine is recorded, not cut off."""
        from rclpy.duration import Duration
        if self.supervisor is None or 'recorder' not in self.supervisor.children:
            return True
        end = time.monotonic() + timeout
        acked = True
        for node in self.nodes:
            for pub in list(node.publishers):
                left = end - time.monotonic()
                try:
                    acked = pub.wait_for_all_acked(Duration(seconds=max(0.0, left))) and acked
                except Exception:  # noqa: BLE001 - a best-effort wait
                    acked = False
        return acked

    def stop_children(self) -> None:
        """The drive's controlled stop and the analysis' end (recorded), then the recorder."""
        from drill_twin.cli.lab_procs import CLOSE_GRACE, drive_stop_timeout
        sup = self.supervisor
        if sup is None or getattr(sup, 'stopped', False):
            return
        sup.stopped = True
        t0 = time.monotonic()
        # the drive ramps to rest while the recorder still records; once it is at rest
        # (STOPPED: its final zero state sent; at most stop_timeout + 1 s, so that the
        # recording is indexed within the documented stop time) the recorder finishes the
        # file while the drive's and the analysis' processes end
        sup.stop(['drive', 'analysis'], self.spin, drive_stop_timeout(self.args.config) + 1.0,
                 kill=False, done=lambda c: (c.stopped.is_set() or not c.alive)
                 if c.role == 'drive' else True)
        t1 = time.monotonic()
        sup.stop(['recorder'], self.spin, CLOSE_GRACE)
        sup.stop(['drive', 'analysis'], self.spin, 2.0, sig=None)
        self.stop_s = {'drive': t1 - t0, 'recorder': time.monotonic() - t1}

    def recorder_overrides(self, *extra) -> dict:
        if not self.args.record:
            return {}
        return {'output': self.args.record, 'overwrite': bool(self.args.overwrite), **dict(extra)}

    def recorder(self, args: argparse.Namespace, *extra):
        """The recorder node if ``--record`` was given (single process), else None."""
        if not args.record:
            return None
        from rclpy.parameter import Parameter

        from drill_twin.nodes.recorder import RecorderNode
        self.recorder_node = self.add(RecorderNode, [
            Parameter('output', value=args.record),
            Parameter('overwrite', value=bool(args.overwrite)), *extra])
        return self.recorder_node

    def recorded(self) -> dict:
        """What the recorder wrote and missed per topic (its loss accounting), and why it
        stopped if it did (the error line it logged); the processes' CPU time."""
        out: dict = {}
        if self.supervisor is not None:
            sup = self.supervisor
            usage = resource.getrusage(resource.RUSAGE_SELF)
            out['cpu_s'] = {'lab': usage.ru_utime + usage.ru_stime, **sup.cpu()}
            out['stop_s'] = getattr(self, 'stop_s', None)
            if sup.failure and not sup.record_failure:
                out['child_failure'] = sup.failure
            drive = sup.result('drive')
            if drive is not None:
                out['drive_rejected'] = drive.get('drive_rejected')
            if 'recorder' in sup.children:
                rec = sup.result('recorder') or {}
                return {**out, 'recorded': rec.get('recorded', {}), 'lost': rec.get('lost', {}),
                        'record_error': rec.get('record_error') or (
                            None if rec else 'the recorder process reported nothing')}
        else:
            usage = resource.getrusage(resource.RUSAGE_SELF)
            out['cpu_s'] = {'lab': usage.ru_utime + usage.ru_stime}
        rec = self.recorder_node
        if rec is None:
            return {**out, 'recorded': None}
        return {**out, 'recorded': dict(rec.message_counts), 'lost': rec.lost_counts,
                'record_error': rec.error}


def add_foxglove(lab: '_Lab', args: argparse.Namespace, *extra):
    """The Foxglove bridge node if ``--foxglove`` was given, else None."""
    if getattr(args, 'foxglove', None) is None:
        return None
    from rclpy.parameter import Parameter

    from drill_twin.nodes.foxglove_bridge import FoxgloveBridgeNode, parse_address
    host, port = parse_address(args.foxglove)
    return lab.add(FoxgloveBridgeNode, [Parameter('host', value=host),
                                        Parameter('port', value=port), *extra])


def _rate(args) -> float:
    from drill_twin.config import parse_set
    return float(parse_set(args.set + args.rig_set).get('sensors.rate', 1000.0))


def _run_live(args, profile) -> dict:
    from rclpy.parameter import Parameter

    from drill_twin.cli.lab_procs import CapacityCheck
    from drill_twin.nodes.analysis import AnalysisNode
    from drill_twin.nodes.operator import OperatorNode, PerformanceMonitor
    from drill_twin.nodes.rig import RigNode
    from drill_twin.nodes.sensors import AccelerometerNode, StrainGaugeNode
    from drill_twin.nodes.servo_drive import ServoDriveNode
    from drill_twin.nodes.twin import TwinNode
    from drill_twin.nodes.qos import recorder_queue_depth
    depth = recorder_queue_depth(_rate(args))
    with _Lab(args) as lab:
        common = _overrides(args.set)
        if lab.multi:
            lab.start_children(['drive', 'analysis'] + (['recorder'] if args.record else []),
                               {'recorder': lab.recorder_overrides(('queue_depth', depth))})
            drive = None
        else:
            lab.recorder(args, Parameter('queue_depth', value=depth))
        add_foxglove(lab, args)
        if not lab.multi:
            drive = lab.add_in_thread(ServoDriveNode)
        rig = lab.add(RigNode, common + _overrides(args.rig_set))
        sensors = _overrides(args.set, args.rig_set, prefix='sensors.')
        lab.add(AccelerometerNode, sensors)
        lab.add(StrainGaugeNode, sensors)
        twin = lab.add(TwinNode, common + _overrides(args.twin_set))
        if not lab.multi:
            lab.add(AnalysisNode)
        monitor = lab.add(PerformanceMonitor)
        capacity = CapacityCheck({'rig': rig, 'twin': twin}, rig.rate, lab.started,
                                 args.capacity_check == 'on' or (
                                     args.capacity_check == 'auto'
                                     and rig.rate > CAPACITY_AUTO_ABOVE_HZ))
        lab.wait_children()
        capacity.arm()
        # let the recorder and every subscriber discover the publishers first
        lab.spin(lambda: lab.failed() or lab.stop_requested, 1.5 if args.record else 0.5)
        operator = lab.add(OperatorNode, profile=profile, duration=args.duration)
        t0 = time.monotonic()
        finished = lab.spin(lambda: operator.done or lab.failed() or lab.stop_requested
                            or bool(capacity.verdict()), args.duration + 30.0) \
            and operator.done
        operator.finish()
        rig.pause()         # no new block: the DAQ nodes and the analysis take the last one
        twin.pause()
        lab.spin(lab.failed, 0.3)       # last messages in flight
        lab.wait_delivered(0.5 if lab.stop_requested else 3.0)
        lab.stop_children()
        recorded = lab.recorded()
        return {'mode': 'live', 'processes': args.processes,
                'finished': finished and not lab.failed() and capacity.reason is None,
                'wall_s': time.monotonic() - t0, 'overload': capacity.reason,
                'commands': operator.commands_sent,
                'drive_rejected': drive.rejected if drive is not None else None,
                **monitor.summary(), **recorded, 'record': args.record}


def _run_replay(args) -> dict:
    from rclpy.parameter import Parameter

    from drill_twin.cli.lab_flow import hold_replay
    from drill_twin.cli.replay import replay_figures
    from drill_twin.errors import RecordingError
    from drill_twin.nodes.analysis import AnalysisNode
    from drill_twin.nodes.operator import PerformanceMonitor
    from drill_twin.nodes.replay import ReplayNode
    from drill_twin.nodes.twin import TwinNode
    from drill_twin.recording.summary import summary
    info = summary(args.replay) if not os.path.isdir(args.replay) else {'topics': {}}
    if info['topics'] and '/drive/state' not in info['topics']:
        raise RecordingError(f'{args.replay}: no /drive/state topic: the twin needs the '
                             'measured drive speed')
    sim = Parameter('use_sim_time', value=True)
    exclude = Parameter('exclude', Parameter.Type.STRING_ARRAY, ['/clock'])
    with _Lab(args) as lab:
        if lab.multi:
            lab.start_children(['analysis'] + (['recorder'] if args.record else []), {
                'recorder': lab.recorder_overrides(('use_sim_time', True),
                                                   ('exclude', ['/clock'])),
                'analysis': {'use_sim_time': True}}, progress=True)
        else:
            lab.recorder(args, sim, exclude)
        add_foxglove(lab, args, sim)
        twin = lab.add(TwinNode, [sim] + _overrides(args.set) + _overrides(args.twin_set))
        monitor = lab.add(PerformanceMonitor, [sim], prefixes=('twin',))
        if not lab.multi:
            lab.add(AnalysisNode, [sim])
        replay = lab.add(ReplayNode, [
            Parameter('file', value=str(args.replay)), Parameter('clock', value=True),
            Parameter('rate', value=float(args.rate)),
            Parameter('match_timeout', value=float(args.match_timeout)),
            Parameter('delay', value=float(args.delay)),
            Parameter('topics', Parameter.Type.STRING_ARRAY, list(MEASURED_TOPICS))])
        lab.wait_children()
        # the replay holds while the recorder (here, or in its process) or the twin is behind
        recorder = lab.recorder_node or (lab.supervisor and lab.supervisor.recorder_progress())
        if recorder is not None:
            hold_replay(replay.replayer, recorder, [twin])
        lab.spin(lambda: lab.failed() or lab.stop_requested, 1.5)
        t0 = time.monotonic()
        if not lab.stop_requested:
            replay.start()
        r = replay.replayer   # the time limit grows by what flow control held it
        limit = (r.end_ns - r.start_ns) * 1e-9 / args.rate + 60.0
        finished = lab.spin(lambda: replay.finished.is_set() or lab.failed()
                            or lab.stop_requested
                            or time.monotonic() - t0 > limit + r.stats.held_s, None) \
            and replay.finished.is_set()
        lab.spin(lab.failed, 0.5)
        replay.replayer.stop()
        lab.wait_delivered(0.5 if lab.stop_requested else 5.0)
        lab.stop_children()
        if replay.error:
            raise replay.error
        recorded = lab.recorded()
        return {'mode': 'replay', 'processes': args.processes,
                'finished': finished and not lab.failed(),
                'wall_s': time.monotonic() - t0,
                **replay_figures(replay.replayer, args.rate), **monitor.summary(),
                **recorded, 'record': args.record}

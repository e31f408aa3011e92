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
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

from drill_twin.errors import ConfigError

MEASURED_TOPICS = ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque',
                   '/rig/truth')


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


def cmd_lab(args: argparse.Namespace) -> int:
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
        _check_free_space(args)
    if args.replay:
        result = _run_replay(args)
    else:
        from drill_twin.cli.options import profile_from_args
        from drill_twin.studies.simulate import check_profile
        cfg = Config()
        profile = profile_from_args(args, cfg, args.duration)
        check_profile(cfg, profile)
        result = _run_live(args, profile)
    _print_result(result)
    if result.get('record_error'):
        return 1
    if args.record and not args.no_report:
        from drill_twin.analysis.run import AnalysisSettings
        from drill_twin.cli.analyze import analyze_to_report
        report = args.report or str(Path(args.record).with_suffix('')) + '_report'
        analyze_to_report([args.record], report, AnalysisSettings())
        print(f'report: {report}/report.md')
    return 0


def _check_free_space(args: argparse.Namespace) -> None:
    """Warn when the recording's directory has less free space than the run will write.

    Estimate from measured lab recordings: about 0.25 MB per second of run plus 0.35 MB per
    second and kHz of DAQ rate (``sensors.rate`` from ``--set``/``--rig-set``, else 1 kHz);
    with ``--replay`` twice the size of the replayed recording.
    """
    import shutil

    from drill_twin.config import parse_set
    folder = os.path.dirname(os.path.abspath(args.record))
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # the recorder names the unusable path itself
    if args.replay:
        need = 2 * sum(os.path.getsize(os.path.join(d, f)) for d, _, files
                       in os.walk(args.replay) for f in files) if os.path.isdir(
            args.replay) else 2 * os.path.getsize(args.replay)
    else:
        rate = float(parse_set(args.set + args.rig_set).get('sensors.rate', 1000.0))
        need = args.duration * (0.25e6 + 0.35e6 * rate / 1000.0)
    if free < need:
        print(f'drill-twin lab: warning: {free / 1e6:.0f} MB free in {folder}, the recording '
              f'needs about {need / 1e6:.0f} MB; it stops cleanly when the disk is full',
              file=sys.stderr)


class _Lab:
    """The nodes of one lab run in one executor of a private context, shut down together."""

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
        ros_args = ['--ros-args', '--params-file', args.config] if args.config else []
        prepare_middleware()
        self.context = rclpy.Context()
        rclpy.init(args=['drill-twin-lab'] + ros_args, context=self.context,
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

    def __enter__(self) -> '_Lab':
        return self

    def __exit__(self, *exc) -> None:
        """The drive ramps to rest first, then every node closes (final publications)."""
        import rclpy

        from drill_twin.nodes.runtime import close_nodes, stop_nodes
        try:
            self._halt.set()
            for thread, executor in self._threads:
                thread.join(2.0)
                executor.shutdown()
            stop_nodes(self.nodes)
            close_nodes(self.nodes, self.executor)
        finally:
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

    def spin(self, until, timeout: float) -> bool:
        """Spin until ``until()``, SIGINT/SIGTERM or ``timeout`` s; True if ``until`` held."""
        from drill_twin.nodes.runtime import spin_until
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set())
                    for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            spin_until(self.executor, lambda: stop.is_set() or until(), timeout)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        return until()

    def recorder(self, args: argparse.Namespace, *extra):
        """The recorder node if ``--record`` was given, else None."""
        if not args.record:
            return None
        from rclpy.parameter import Parameter

        from drill_twin.nodes.recorder import RecorderNode
        return self.add(RecorderNode, [Parameter('output', value=args.record),
                                       Parameter('overwrite', value=bool(args.overwrite)),
                                       *extra])


def add_foxglove(lab: '_Lab', args: argparse.Namespace, *extra):
    """The Foxglove bridge node if ``--foxglove`` was given, else None."""
    if getattr(args, 'foxglove', None) is None:
        return None
    from rclpy.parameter import Parameter

    from drill_twin.nodes.foxglove_bridge import FoxgloveBridgeNode, parse_address
    host, port = parse_address(args.foxglove)
    return lab.add(FoxgloveBridgeNode, [Parameter('host', value=host),
                                        Parameter('port', value=port), *extra])


def _run_live(args, profile) -> dict:
    from drill_twin.nodes.analysis import AnalysisNode
    from drill_twin.nodes.operator import OperatorNode, PerformanceMonitor
    from drill_twin.nodes.rig import RigNode
    from drill_twin.nodes.sensors import AccelerometerNode, StrainGaugeNode
    from drill_twin.nodes.servo_drive import ServoDriveNode
    from drill_twin.nodes.twin import TwinNode
    with _Lab(args) as lab:
        common = _overrides(args.set)
        recorder = lab.recorder(args)
        add_foxglove(lab, args)
        drive = lab.add_in_thread(ServoDriveNode)
        rig = lab.add(RigNode, common + _overrides(args.rig_set))
        sensors = _overrides(args.set, args.rig_set, prefix='sensors.')
        lab.add(AccelerometerNode, sensors)
        lab.add(StrainGaugeNode, sensors)
        twin = lab.add(TwinNode, common + _overrides(args.twin_set))
        lab.add(AnalysisNode)
        monitor = lab.add(PerformanceMonitor)
        # let the recorder and every subscriber discover the publishers first
        lab.spin(lambda: False, 1.5 if recorder else 0.5)
        operator = lab.add(OperatorNode, profile=profile, duration=args.duration)
        t0 = time.monotonic()
        finished = lab.spin(lambda: operator.done or _failed(recorder), args.duration + 30.0)
        rig.pause()         # no new block: the DAQ nodes and the analysis take the last one
        twin.pause()
        lab.spin(lambda: _failed(recorder), 0.3)       # last messages in flight
        return {'mode': 'live', 'finished': finished and not _failed(recorder),
                'wall_s': time.monotonic() - t0,
                'commands': operator.commands_sent, 'drive_rejected': drive.rejected,
                **monitor.summary(), **_recorded(recorder), 'record': args.record}


def _run_replay(args) -> dict:
    from rclpy.parameter import Parameter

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
    with _Lab(args) as lab:
        recorder = lab.recorder(args, sim,
                                Parameter('exclude', Parameter.Type.STRING_ARRAY, ['/clock']))
        add_foxglove(lab, args, sim)
        lab.add(TwinNode, [sim] + _overrides(args.set) + _overrides(args.twin_set))
        monitor = lab.add(PerformanceMonitor, [sim], prefixes=('twin',))
        lab.add(AnalysisNode, [sim])
        replay = lab.add(ReplayNode, [
            Parameter('file', value=str(args.replay)), Parameter('clock', value=True),
            Parameter('rate', value=float(args.rate)),
            Parameter('match_timeout', value=float(args.match_timeout)),
            Parameter('delay', value=float(args.delay)),
            Parameter('topics', Parameter.Type.STRING_ARRAY, list(MEASURED_TOPICS))])
        lab.spin(lambda: False, 1.5)
        t0 = time.monotonic()
        replay.start()
        finished = lab.spin(lambda: replay.finished.is_set() or _failed(recorder),
                            (replay.replayer.end_ns - replay.replayer.start_ns) * 1e-9
                            / args.rate + 60.0)
        lab.spin(lambda: _failed(recorder), 0.5)
        if replay.error:
            raise replay.error
        return {'mode': 'replay', 'finished': finished and not _failed(recorder),
                'wall_s': time.monotonic() - t0,
                'replayed': dict(replay.replayer.stats.published),
                'lateness': replay.replayer.stats.lateness_summary(), **monitor.summary(),
                **_recorded(recorder), 'record': args.record}


def _failed(recorder) -> bool:
    return recorder is not None and recorder.error is not None


def _recorded(recorder) -> dict:
    """What the recorder wrote and missed per topic (its loss accounting), and why it
    stopped if it did (the error line it logged)."""
    if recorder is None:
        return {'recorded': None}
    return {'recorded': dict(recorder.message_counts), 'lost': recorder.lost_counts,
            'record_error': recorder.error}


def _print_result(r: dict) -> None:
    print(f'lab ({r["mode"]}): {"completed" if r["finished"] else "STOPPED EARLY"} in '
          f'{r["wall_s"]:.1f} s wall time')
    for key in ('rig', 'twin'):
        if r.get(key):
            shown = ', '.join(f'{k} {v:.3g}' if isinstance(v, float) and math.isfinite(v)
                              else f'{k} {v}' for k, v in r[key].items())
            print(f'  {key}: {shown}')
    if r.get('replayed'):
        print(f'  replayed: {sum(r["replayed"].values())} messages; lateness '
              f'median {r["lateness"]["median_ms"]:.3f} ms, p99 {r["lateness"]["p99_ms"]:.2f} ms')
    if r.get('recorded') is not None:
        lost = r.get('lost') or {}
        total = sum(lost.values())
        state = (f'LOST {total} messages (gaps in the publication sequence numbers)'
                 if total else '0 lost')
        if r.get('record_error'):
            state += ' -- STOPPED early (see the recorder error above)'
        print(f'  recorded to {r["record"]}: {state}')
        print(f'    {"topic":<26} {"recorded":>8} {"lost":>8}')
        for topic, n in sorted(r['recorded'].items()):
            print(f'    {topic:<26} {n:>8} {lost.get(topic, 0):>8}')
    sys.stdout.flush()

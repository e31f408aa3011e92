"""The ``drill-twin`` command: offline simulation, analysis, the live lab, replay, import.

Every subcommand turns package errors (:class:`~drill_twin.errors.DrillTwinError`)
into a one-line message and exit status 2 -- never a traceback for bad input.
"""
from __future__ import annotations

import argparse
import math
import sys
from typing import Callable

from drill_twin.config import load_config, parse_set
from drill_twin.errors import ConfigError, DrillTwinError

RPM = math.pi / 30.0
SUBCOMMANDS: dict[str, Callable[[argparse._SubParsersAction], None]] = {}


def subcommand(fn: Callable[[argparse._SubParsersAction], None]):
    SUBCOMMANDS[fn.__name__.removeprefix('_add_')] = fn
    return fn


def add_config_options(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeated ``--set key=value`` (keys of config/defaults.yaml)."""
    p.add_argument('--config', metavar='FILE', help='YAML parameter file (config/*.yaml)')
    p.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                   help='override one parameter, e.g. --set mud.enabled=false (repeatable)')


def add_speed_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument('--speed-rpm', type=float, metavar='N', help='constant drive speed, rpm')
    g.add_argument('--speed', type=float, metavar='RAD_PER_S',
                   help='constant drive speed, rad/s (default: drive.speed)')
    g.add_argument('--steps-rpm', metavar='T:RPM,...',
                   help='speed steps, e.g. 0:50,20:100 (50 rpm from 0 s, 100 rpm from 20 s)')
    g.add_argument('--ramp-rpm', metavar='FROM:TO',
                   help='linear speed ramp over the whole duration, e.g. 20:150')


def config_from_args(args: argparse.Namespace):
    overrides = parse_set(args.set)
    if getattr(args, 'seed', None) is not None:
        overrides['sensors.seed'] = args.seed
    return load_config(args.config, overrides)


def profile_from_args(args: argparse.Namespace, cfg, duration: float):
    from drill_twin.model.profile import SpeedProfile
    if args.speed_rpm is not None:
        return SpeedProfile.constant(args.speed_rpm * RPM)
    if args.speed is not None:
        return SpeedProfile.constant(args.speed)
    if args.steps_rpm:
        return SpeedProfile.parse_steps_rpm(args.steps_rpm)
    if args.ramp_rpm:
        try:
            a, b = (float(v) for v in args.ramp_rpm.split(':'))
        except ValueError:
            raise ConfigError(f'--ramp-rpm {args.ramp_rpm!r} is invalid: expected FROM:TO '
                              f'in rpm, e.g. 20:150') from None
        return SpeedProfile.ramp_rpm(a, b, duration)
    return SpeedProfile.constant(cfg.drive.speed)


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f'{text!r} must be a positive number')
    return v


# -- simulate ------------------------------------------------------------------------------
@subcommand
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser('simulate', help='offline run of the virtual rig to an MCAP file',
                       description='Simulate the virtual rig faster than real time and '
                       'write the contract topics to a ROS 2 MCAP recording.')
    p.add_argument('--duration', type=positive_float, default=30.0, metavar='S',
                   help='model time to simulate, s (default 30)')
    add_speed_options(p)
    add_config_options(p)
    p.add_argument('--seed', type=int, help='sensor noise seed (sensors.seed)')
    p.add_argument('--out', required=True, metavar='FILE.mcap', help='output recording')
    p.add_argument('--overwrite', action='store_true', help='replace an existing file')
    p.add_argument('--start-at-speed', action='store_true',
                   help='start already spinning at the first command (no run-up)')
    p.add_argument('--drive-rate', type=positive_float, default=100.0, metavar='HZ',
                   help='/drive/state rate, Hz (default 100)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from drill_twin.cli.progress import ProgressBar
    from drill_twin.recording.writer import McapRecorder
    from drill_twin.studies.simulate import default_start_ns, run_simulation

    from drill_twin.studies.simulate import check_profile
    cfg = config_from_args(args)
    profile = profile_from_args(args, cfg, args.duration)
    check_profile(cfg, profile)
    bar = ProgressBar(args.duration, 'simulate', 'model-s', disable=args.no_progress,
                      bar_format='{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]')
    # chunks close by size, not wall time, so the same seed gives the same bytes
    with bar, McapRecorder(args.out, overwrite=args.overwrite, flush_interval_s=None) as rec:
        result = run_simulation(cfg, args.duration, rec, profile=profile,
                                start_ns=default_start_ns(), drive_rate=args.drive_rate,
                                start_at_speed=args.start_at_speed, progress=bar.update_to)
    print(f'wrote {args.out}: {result.duration_s:g} s of model time, '
          f'{sum(result.counts.values())} messages')
    print(result.describe(cfg.clearance))
    print_recording_summary(args.out)
    return 0


def print_recording_summary(path: str) -> None:
    """Per-topic type, count and rate of a recording, as a table."""
    from drill_twin.recording.summary import summary
    info = summary(path)
    print(f'{"topic":<22} {"type":<32} {"count":>8} {"rate_hz":>9}')
    for topic, t in info['topics'].items():
        rate = f'{t["rate_hz"]:.1f}' if t.get('rate_hz') else '-'
        print(f'{topic:<22} {t["type"]:<32} {t["count"]:>8} {rate:>9}')


# -- config --------------------------------------------------------------------------------
@subcommand
def _add_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser('config', help='show or check parameters',
                       description='Print the documented defaults, or check a config file '
                       'and --set overrides and print the resulting parameter set.')
    add_config_options(p)
    p.add_argument('--defaults', action='store_true', help='print config/defaults.yaml')
    p.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    from drill_twin.config import defaults_yaml
    if args.defaults:
        sys.stdout.write(defaults_yaml())
        return 0
    cfg = config_from_args(args)
    for key, value in cfg.to_dict().items():
        print(f'{key} = {value!r}')
    return 0


# -- entry point ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='drill-twin', description='Drill-string rig digital twin (ROS 2 Jazzy).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for add in SUBCOMMANDS.values():
        add(sub)
    _add_optional_subcommands(sub)
    return parser


def _add_optional_subcommands(sub: argparse._SubParsersAction) -> None:
    """Subcommands living in their own modules (each registers an ``add_parser``)."""
    import importlib
    for module in ('cli.analyze', 'cli.lab', 'cli.replay', 'cli.import_data', 'cli.sweep',
                   'cli.paper'):
        try:
            mod = importlib.import_module(f'drill_twin.{module}')
        except ModuleNotFoundError as exc:
            if exc.name == f'drill_twin.{module}':
                continue
            raise
        mod.add_parser(sub)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DrillTwinError as exc:
        print(f'drill-twin {args.command}: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'drill-twin {args.command}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0


if __name__ == '__main__':
    sys.exit(main())


__all__ = ['main', 'build_parser', 'add_config_options', 'add_speed_options',
           'config_from_args', 'profile_from_args', 'positive_float']

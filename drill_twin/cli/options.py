"""Options the subcommands share: parameter files and overrides, speed profiles, numbers."""
from __future__ import annotations

import argparse
import math

from drill_twin.config import Config, load_config, parse_set
from drill_twin.contract.units import RPM
from drill_twin.errors import ConfigError


def add_config_options(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and repeated ``--set key=value`` (keys of config/defaults.yaml)."""
    p.add_argument('--config', metavar='FILE', help='YAML parameter file (config/*.yaml)')
    p.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                   help='override one parameter, e.g. --set mud.enabled=false (repeatable)')


def add_speed_options(p: argparse.ArgumentParser) -> None:
    """The drive speed: constant (rpm or rad/s), steps or a ramp (one of them)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument('--speed-rpm', type=float, metavar='N', help='constant drive speed, rpm')
    g.add_argument('--speed', type=float, metavar='RAD_PER_S',
                   help='constant drive speed, rad/s (default: drive.speed)')
    g.add_argument('--steps-rpm', metavar='T:RPM,...',
                   help='speed steps, e.g. 0:50,20:100 (50 rpm from 0 s, 100 rpm from 20 s)')
    g.add_argument('--ramp-rpm', metavar='FROM:TO',
                   help='linear speed ramp over the whole duration, e.g. 20:150')


def config_from_args(args: argparse.Namespace) -> Config:
    """The :class:`Config` of ``--config``, ``--set`` and (if present) ``--seed``."""
    overrides = parse_set(args.set)
    if getattr(args, 'seed', None) is not None:
        overrides['sensors.seed'] = args.seed
    return load_config(args.config, overrides)


def profile_from_args(args: argparse.Namespace, cfg: Config, duration: float):
    """The :class:`~drill_twin.model.profile.SpeedProfile` of the speed options.

    ``duration`` (s) is the length of a ``--ramp-rpm``; without a speed option the
    profile is the constant ``drive.speed`` of ``cfg``.
    """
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
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f'{text!r} must be a positive number')
    return v

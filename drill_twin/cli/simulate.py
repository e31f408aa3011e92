"""``drill-twin simulate``: the virtual rig faster than real time, to an MCAP recording."""
from __future__ import annotations

import argparse

from drill_twin.cli.options import (add_config_options, add_speed_options, config_from_args,
                                    positive_float, profile_from_args)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``simulate`` with the ``drill-twin`` subcommand parser."""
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
    cfg = config_from_args(args)
    simulate_to_file(cfg, profile_from_args(args, cfg, args.duration), args.duration,
                     args.out, overwrite=args.overwrite, drive_rate=args.drive_rate,
                     start_at_speed=args.start_at_speed, progress=not args.no_progress)
    return 0


def simulate_to_file(cfg, profile, duration: float, out: str, *, overwrite: bool = False,
                     drive_rate: float = 100.0, start_at_speed: bool = False,
                     progress: bool = True):
    """Simulate ``duration`` s of model time into the recording ``out``; print its summary.

    Parameters
    ----------
    cfg : Config
    profile : SpeedProfile
        Drive speed command over model time (rad/s).
    duration : float
        Model time, s.
    out : str
        Output ``.mcap`` path (refused if it exists, unless ``overwrite``).
    drive_rate : float
        ``/drive/state`` rate, Hz.
    start_at_speed : bool
        Start spinning at the first command (no run-up).
    progress : bool
        A progress bar on a terminal's stderr.

    Returns
    -------
    SimulationResult
    """
    from drill_twin.cli.progress import ProgressBar
    from drill_twin.recording.writer import McapRecorder
    from drill_twin.studies.simulate import check_profile, default_start_ns, run_simulation
    check_profile(cfg, profile)
    bar = ProgressBar(duration, 'simulate', 'model-s', disable=not progress,
                      bar_format='{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]')
    # chunks close by size, not wall time, so the same seed gives the same bytes
    with bar, McapRecorder(out, overwrite=overwrite, flush_interval_s=None) as rec:
        result = run_simulation(cfg, duration, rec, profile=profile,
                                start_ns=default_start_ns(), drive_rate=drive_rate,
                                start_at_speed=start_at_speed, progress=bar.update_to)
    print(f'wrote {out}: {result.duration_s:g} s of model time, '
          f'{sum(result.counts.values())} messages')
    print(result.describe(cfg.clearance))
    print_recording_summary(out)
    return result


def print_recording_summary(path: str) -> None:
    """Per-topic type, count and rate of a recording, as a table."""
    from drill_twin.recording.summary import summary
    info = summary(path)
    print(f'{"topic":<22} {"type":<32} {"count":>8} {"rate_hz":>9}')
    for topic, t in info['topics'].items():
        rate = f'{t["rate_hz"]:.1f}' if t.get('rate_hz') else '-'
        print(f'{topic:<22} {t["type"]:<32} {t["count"]:>8} {rate:>9}')

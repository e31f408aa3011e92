"""``drill-twin sweep``: parametric studies over a grid of parameter keys."""
from __future__ import annotations

import argparse
from pathlib import Path

from drill_twin.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from drill_twin.cli.options import add_config_options, positive_float
    p = sub.add_parser(
        'sweep', help='parametric study over a grid of parameter keys',
        description='Run the model over the product of --grid axes (any parameter key of '
        'config/defaults.yaml, plus speed_rpm), each case from rest for --duration s, '
        'dropping the first --transient s, and write one row of metrics per case. '
        'A re-run reuses the cases already in --out.',
        epilog='example: drill-twin sweep --grid speed_rpm=20:150:14 --grid '
        'mud.enabled=true,false --out sweep.csv --plots sweep_plots')
    p.add_argument('--grid', action='append', required=True, metavar='KEY=VALUES',
                   help='an axis: KEY=a,b,c or KEY=START:STOP:COUNT (repeatable)')
    add_config_options(p)
    p.add_argument('--duration', type=positive_float, default=120.0, metavar='S',
                   help='model time per case, s (default 120)')
    p.add_argument('--transient', type=float, default=60.0, metavar='S',
                   help='initial model time dropped from the metrics, s (default 60)')
    p.add_argument('--rate', type=positive_float, default=200.0, metavar='HZ',
                   help='output sample rate for the metrics, Hz (default 200)')
    p.add_argument('--out', required=True, metavar='FILE.csv', help='result table (CSV)')
    p.add_argument('--plots', metavar='DIR', help='write the standard figures here')
    p.add_argument('--map', metavar='KEY1,KEY2', help='axes of the contact map '
                   '(default: the first two grid keys)')
    mode = p.add_mutually_exclusive_group()
    mode.add_argument('--serial', action='store_true', help='one case after another')
    mode.add_argument('--scheduler', metavar='ADDRESS',
                      help='an existing Dask scheduler, e.g. tcp://10.0.0.5:8786')
    p.add_argument('--workers', type=int, metavar='N',
                   help='local Dask cluster size (default: one process per core)')
    p.add_argument('--no-progress', action='store_true')
    p.set_defaults(func=cmd_sweep)


def check_out_dir(out: str) -> None:
    """Refuse ``--out`` whose directory does not exist, before any case runs (ConfigError:
    one line, exit 2); the directory is not created, as ``simulate --out`` does not."""
    parent = Path(out).parent
    if not parent.is_dir():
        raise ConfigError(f'--out {out!r}: directory {str(parent)!r} does not exist '
                          f'(create it first)')


def cmd_sweep(args: argparse.Namespace) -> int:
    from drill_twin.cli.options import config_from_args
    from drill_twin.cli.progress import ProgressBar
    from drill_twin.studies.sweep import SweepSettings, expand_grid, run_sweep
    check_out_dir(args.out)
    cfg = config_from_args(args)
    settings = SweepSettings(args.duration, args.transient, args.rate)
    keys, cases = expand_grid(args.grid)
    mode = 'serial' if args.serial else 'dask'
    with ProgressBar(len(cases), 'sweep', 'case', disable=args.no_progress) as bar:
        rows = run_sweep(cfg, keys, cases, settings, Path(args.out), mode=mode,
                         workers=args.workers, scheduler=args.scheduler,
                         progress=lambda done, total: bar.update_to(done))
    print(f'{len(rows)} cases in {args.out}')
    if args.plots:
        from drill_twin.studies.sweep_plots import plot_sweep
        map_keys = args.map.split(',') if args.map else None
        for path in plot_sweep(rows, keys, Path(args.plots), cfg.clearance, map_keys):
            print(f'wrote {path}')
    return 0

"""``drill-twin paper``: regenerate the simulation side of the paper's Figs. 5-8."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from drill_twin.cli.options import add_config_options, positive_float
    p = sub.add_parser(
        'paper', help="reproduce the paper's figures (orbits, mud forces, spectra)",
        description="Simulate the shipped configuration at the paper's two drive speeds "
        '(50 and 100 rpm, with mud), from rest, and analyse both runs side by side with the '
        "paper's processing (3rd-order Butterworth 20 Hz, PSD): orbit (Fig. 5), mud force "
        '(Fig. 6), spectra (Figs. 7-8), summary.json and report.md in --out.')
    p.add_argument('--out', default='docs/paper', metavar='DIR',
                   help='output directory (default docs/paper)')
    p.add_argument('--duration', type=positive_float, default=240.0, metavar='S',
                   help='model time per run, s (default 240: the free whirl of the run-up '
                   'needs ~2 min to die out)')
    p.add_argument('--skip', type=positive_float, default=180.0, metavar='S',
                   help='analyse after this many seconds (default 180)')
    p.add_argument('--rate', type=positive_float, default=250.0, metavar='HZ',
                   help='DAQ rate of the runs, Hz (default 250: ample for 0-25 Hz)')
    p.add_argument('--keep-recordings', action='store_true',
                   help='keep the two .mcap files in --out')
    add_config_options(p)
    p.set_defaults(func=cmd_paper)


def cmd_paper(args: argparse.Namespace) -> int:
    from drill_twin.analysis.run import AnalysisSettings
    from drill_twin.cli.analyze import analyze_to_report
    from drill_twin.cli.simulate import simulate_to_file
    from drill_twin.config import load_config, parse_set
    from drill_twin.contract.units import RPM
    from drill_twin.model.profile import SpeedProfile
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.config, {'sensors.rate': args.rate, **parse_set(args.set)})
    runs = []
    for rpm in (50, 100):
        path = out / f'sim_{rpm}rpm.mcap'
        simulate_to_file(cfg, SpeedProfile.constant(rpm * RPM), args.duration, str(path),
                         overwrite=True, drive_rate=args.rate / 5, progress=False)
        runs.append(path)
    try:
        analyze_to_report([str(p) for p in runs], str(out), AnalysisSettings(skip_s=args.skip))
    finally:
        if not args.keep_recordings:
            for path in runs:
                path.unlink(missing_ok=True)
    return 0

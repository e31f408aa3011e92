"""``drill-twin calibrate``: model parameters from a recording's instrument topics.

::

    drill-twin calibrate FILE.mcap --fit KEY [--fit KEY ...] [--config FILE]
                         [--set KEY=VALUE ...] [--window START:END] --out PARAMS.yaml

Fits the keys to /rig/accel, /rig/torque and /drive/state (nothing else is read), prints
each estimate with its 95 % interval (Newey-West: valid for autocorrelated residuals too),
the fit residual, and the keys the recording cannot determine (they keep their prior),
and writes PARAMS.yaml: a ROS 2 parameter file for the twin that ``simulate --config``,
``lab --config`` and ``ros2 run drill_twin twin --ros-args --params-file`` accept.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from drill_twin.errors import ConfigError

INSTRUMENT_TOPICS = ('/rig/accel', '/rig/torque', '/drive/state')


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``calibrate`` with the ``drill-twin`` subcommand parser."""
    from drill_twin.cli.options import add_config_options
    from drill_twin.studies.fit_keys import FIT_KEYS
    p = sub.add_parser(
        'calibrate', help='estimate model parameters from a recording (accel, torque, drive)',
        description='Output-error least squares of model parameters against the '
        'accelerometer and torque of a recording, driven by its measured drive motion; '
        'writes a parameter file for the twin.')
    p.add_argument('file', metavar='FILE.mcap', help='recording (simulate, lab, import)')
    p.add_argument('--fit', action='append', default=[], metavar='KEY', required=True,
                   help='parameter to estimate (repeatable): ' + ', '.join(FIT_KEYS))
    add_config_options(p)
    p.add_argument('--window', metavar='START:END',
                   help='fit window, s from the recording start (default: up to one second '
                   'before the first stator contact)')
    p.add_argument('--max-iterations', type=int, default=40, metavar='N',
                   help='most residual evaluations of each least-squares stage (default 40)')
    p.add_argument('--out', required=True, metavar='PARAMS.yaml', help='parameter file')
    p.add_argument('--overwrite', action='store_true', help='replace an existing file')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_calibrate)


def _window(text: str | None) -> tuple[float, float | None] | None:
    if text is None:
        return None
    try:
        a, b = text.split(':')
        start, end = float(a or 0.0), (float(b) if b else None)
    except ValueError:
        raise ConfigError(f'--window {text!r} is invalid: expected START:END in s, '
                          f'e.g. 0:40') from None
    if start < 0 or (end is not None and end <= start):
        raise ConfigError(f'--window {text!r} is invalid: need 0 <= START < END')
    return start, end


def cmd_calibrate(args: argparse.Namespace) -> int:
    from drill_twin.cli.options import config_from_args
    from drill_twin.cli.progress import ProgressBar, warnings_as_lines
    from drill_twin.recording.dataset import load_recording
    from drill_twin.studies.calibrate import calibrate

    if Path(args.out).exists() and not args.overwrite:
        raise ConfigError(f'refusing to overwrite {args.out!r} (--overwrite replaces it)')
    if not Path(args.out).parent.is_dir():
        raise ConfigError(f'--out {args.out!r}: directory {str(Path(args.out).parent)!r} '
                          f'does not exist (create it first)')
    if args.max_iterations < 1:
        raise ConfigError(f'--max-iterations {args.max_iterations} must be >= 1')
    cfg = config_from_args(args)
    window = _window(args.window)
    with warnings_as_lines('drill-twin calibrate'):
        rec = load_recording(args.file, topics=INSTRUMENT_TOPICS)
    # one step per Jacobian (a simulation per fitted key); the stages' count is not known
    bar = ProgressBar(None, 'calibrate', ' Jacobians', disable=args.no_progress)
    with bar:
        result = calibrate(rec, cfg, tuple(args.fit), window=window,
                           max_nfev=args.max_iterations, progress=bar.update_to)
    for line in report_lines(result):
        print(line)
    Path(args.out).write_text(params_yaml(result, args.file))
    print(f'wrote {args.out}')
    return 0


def report_lines(result) -> list[str]:
    """The estimates, their intervals and the fit residual as printed lines."""
    lines = [f'fit window {result.window_s[0]:.2f}..{result.window_s[1]:.2f} s, '
             f'{result.nfev} simulations, reduced chi-square {result.chi2_reduced:.3f}',
             f'intervals: Newey-West sandwich, Bartlett window {result.bartlett_lag} samples '
             f'(1: white residuals; longer: autocorrelated, the intervals widened for it)']
    lines += [f'note: {n}' for n in result.notes]
    lines.append(f'{"parameter":<26} {"prior":>11} {"estimate":>11} {"95 % interval":>25}')
    for e in result.estimates:
        lo, hi = e.interval
        shown = f'[{lo:.5g}, {hi:.5g}]' if e.determined else 'not determined'
        lines.append(f'{e.key:<26} {e.prior:>11.5g} {e.value:>11.5g} {shown:>25}')
    lines.append(f'unbalance phase {result.phase_rad:+.4f} rad (std {result.phase_std_rad:.1g})'
                 ' from the drive angle zero')
    for ch, rms in result.rms.items():
        lines.append(f'residual {ch}: RMS {rms:.4g} (noise std {result.noise[ch]:.4g})')
    for e in result.estimates:
        if not e.determined:
            lines.append(f'not determined: {e.key} keeps its prior {e.prior:g}: {e.reason}')
    return lines


def params_yaml(result, source: str) -> str:
    """PARAMS.yaml text: the twin's parameters (every key off the defaults, and the fit)."""
    from drill_twin.config import Config
    defaults = Config().to_dict()
    fitted = {e.key for e in result.estimates}
    values = {k: v for k, v in result.config.to_dict().items()
              if k in fitted or v != defaults[k]}
    head = [f'# drill-twin calibrate {source}: window {result.window_s[0]:.2f}..'
            f'{result.window_s[1]:.2f} s, reduced chi-square {result.chi2_reduced:.3f}, '
            f'Bartlett window {result.bartlett_lag} samples']
    for e in result.estimates:
        lo, hi = e.interval
        head.append(f'#   {e.key}: {e.value:.6g} (95 % [{lo:.6g}, {hi:.6g}])' if e.determined
                    else f'#   {e.key}: not determined, prior kept ({e.reason})')
    head.append('# Use: drill-twin simulate --config THIS, drill-twin lab --config THIS')
    body = yaml.safe_dump({'twin': {'ros__parameters': values}}, sort_keys=False)
    return '\n'.join(head) + '\n' + body

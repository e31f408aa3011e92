"""``drill-twin config``: print the documented defaults, or check a parameter set."""
from __future__ import annotations

import argparse
import sys

from drill_twin.cli.options import add_config_options, config_from_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``config`` with the ``drill-twin`` subcommand parser."""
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

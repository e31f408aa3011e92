"""The ``drill-twin`` command: offline simulation, analysis, the live lab, replay, import.

Every subcommand turns package errors (:class:`~drill_twin.errors.DrillTwinError`)
into a one-line message and exit status 2 -- never a traceback for bad input.
"""
from __future__ import annotations

import argparse
import sys

from drill_twin.cli import (analyze, calibrate, config, import_data, lab, paper, replay, simulate,
                            sweep)
from drill_twin.errors import DrillTwinError

#: the subcommand modules, in the order of ``drill-twin --help``; each has ``add_parser``
SUBCOMMANDS = (simulate, config, analyze, calibrate, lab, replay, import_data, sweep, paper)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='drill-twin', description='Drill-string rig digital twin (ROS 2 Jazzy).')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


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

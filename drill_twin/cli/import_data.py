"""``drill-twin import``: CSV / MATLAB DAQ files into contract MCAP recordings."""
from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'import', help='convert a CSV or .mat DAQ file to a contract MCAP recording',
        description='Convert lab DAQ time series (CSV with a header row, or MATLAB v5/v7 '
        '.mat vectors) into a ROS 2 MCAP recording of the contract topics, following a '
        'YAML mapping (which column or expression of columns feeds which topic field, in '
        'which unit; where time comes from). Columns the mapping does not name are carried '
        'as /daq/<name> (std_msgs/Float64) unless listed under "ignore". See '
        'examples/daq_mapping.yaml and examples/torsion_mapping.yaml.')
    p.add_argument('file', metavar='FILE', help='.csv or .mat file')
    p.add_argument('--mapping', required=True, metavar='MAP.yaml', help='column mapping')
    p.add_argument('--out', required=True, metavar='FILE.mcap', help='output recording')
    p.add_argument('--overwrite', action='store_true', help='replace an existing file')
    p.set_defaults(func=cmd_import)


def cmd_import(args: argparse.Namespace) -> int:
    from drill_twin.recording.importer import import_file, load_mapping, prepare
    from drill_twin.recording.writer import McapRecorder
    mapping = load_mapping(args.mapping)
    prepared = prepare(args.file, mapping)           # every check before the file opens
    with McapRecorder(args.out, overwrite=args.overwrite, flush_interval_s=None) as rec:
        counts = import_file(args.file, mapping, rec, prepared)
    from drill_twin.cli.simulate import print_recording_summary
    print(f'wrote {args.out}: {sum(counts.values())} messages from {args.file}')
    for column, topic in prepared.carried.items():
        print(f'  unmapped column {column!r} carried as {topic}')
    for name, what in prepared.skipped.items():
        print(f'  variable {name!r} not imported: {what}')
    if prepared.ignored:
        print(f'  ignored (mapping "ignore"): {", ".join(prepared.ignored)}')
    print_recording_summary(args.out)
    return 0

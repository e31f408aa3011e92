"""What ``drill-twin lab`` prints: the start-up free-space check and the end-of-run summary."""
from __future__ import annotations

import argparse
import math
import os
import sys


def check_free_space(args: argparse.Namespace) -> None:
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


def print_result(r: dict) -> None:
    print(f'lab ({r["mode"]}): {"completed" if r["finished"] else "STOPPED EARLY"} in '
          f'{r["wall_s"]:.1f} s wall time')
    for key in ('rig', 'twin'):
        if r.get(key):
            shown = ', '.join(f'{k} {v:.3g}' if isinstance(v, float) and math.isfinite(v)
                              else f'{k} {v}' for k, v in r[key].items())
            print(f'  {key}: {shown}')
    if r.get('cpu_s'):
        wall = max(r['wall_s'], 1e-9)
        print('  CPU time: ' + ', '.join(f'{k} {v:.1f} s' for k, v in r['cpu_s'].items())
              + f' (total {sum(r["cpu_s"].values()):.1f} s; run {wall:.1f} s wall)')
    if r.get('stop_s'):
        print('  child processes stopped in: ' + ', '.join(
            f'{k} {v:.1f} s' for k, v in r['stop_s'].items()))
    if r.get('child_failure'):
        print(f'  {r["child_failure"].upper()[:1]}{r["child_failure"][1:]}')
    if r.get('overload'):
        print(f'  {r["overload"]}')
    if r.get('replayed'):
        from drill_twin.cli.replay import rate_line
        print(f'  replayed: {sum(r["replayed"].values())} messages; '
              + (f'{rate_line(r["replay_rate"])}; ' if r.get('replay_rate') else '')
              + f'lateness median {r["lateness"]["median_ms"]:.3f} ms, '
              f'p99 {r["lateness"]["p99_ms"]:.2f} ms')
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

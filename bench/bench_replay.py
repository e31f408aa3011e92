"""``drill-twin lab --replay`` at rising rates: what the recorder lost, the rate achieved.

Per source recording and replay rate, one ``lab --replay SRC --rate R --record FILE
--no-report`` run (a child process, ``--processes single`` unless ``--modes`` says
otherwise): per recorded topic the messages recorded and lost (the recorder's loss
record), split into the replayed topics and the twin's outputs; the effective replay rate
the lab reports against the requested one (flow control holds); the twin's real-time
factor (median of its 1 s windows, sim time) and, from its last ``/twin/performance`` in
the recording, overruns, backlog skips and filter resets; the lab's CPU time and wall time;
the schedule lateness p99; the load average (1 min) before the run.

Sources (``--sources``): ``daq``, the 20 s 1 kHz DAQ export of examples/daq_torsion.mat
imported with its start time moved 7 years ahead (as test_daq_replay.py); ``sim``, a
``--sim-duration`` s (30) 100 rpm ``drill-twin simulate`` recording (with /rig/accel).

``--baseline DIR``: also run the code of another checkout (``git archive COMMIT | tar -x -C
DIR``) side by side, PYTHONPATH=DIR, interleaved with this one run by run ("before" /
"after"). Run: ``python bench/bench_replay.py [--rates 1,2,4] [--sources daq,sim]
[--baseline /tmp/base]``. Figures: bench/README.md.
"""
from __future__ import annotations

import datetime as dt
import math
import os
import re
import sys
import tempfile
from pathlib import Path

from common import arg_parser, isolate_ros, load_average, REPO, run_cmd
from bench_lab import run_lab

#: the topics a lab replay republishes (drill_twin.cli.lab.MEASURED_TOPICS)
REPLAYED = ('/drive/command', '/drive/state', '/rig/accel', '/rig/torque', '/rig/truth')
TWIN = ('/twin/state', '/twin/accel', '/twin/mud_force', '/twin/contact_force',
        '/twin/innovation')


def make_sources(names: list[str], tmp: Path, sim_duration: float) -> dict[str, Path]:
    made = {}
    cli = [sys.executable, '-m', 'drill_twin.cli.main']
    if 'daq' in names:
        year = dt.datetime.now(dt.timezone.utc).year + 7
        mapping = tmp / 'm.yaml'
        mapping.write_text((REPO / 'examples' / 'torsion_mapping.yaml').read_text().replace(
            'start_time: 2018-06-01T09:30:00Z', f'start_time: {year}-06-01T09:30:00Z'))
        made['daq'] = tmp / 'daq.mcap'
        r = run_cmd(cli + ['import', str(REPO / 'examples' / 'daq_torsion.mat'), '--mapping',
                           str(mapping), '--out', str(made['daq'])], 300)
        assert r.rc == 0, r.err[-2000:]
    if 'sim' in names:
        made['sim'] = tmp / 'sim.mcap'
        r = run_cmd(cli + ['simulate', '--duration', f'{sim_duration:g}', '--speed-rpm', '100',
                           '--out', str(made['sim']), '--no-progress'], 600)
        assert r.rc == 0, r.err[-2000:]
    return made


def twin_counters(rec: Path) -> dict:
    """overruns, backlog_skips, filter_resets of the twin's last /twin/performance."""
    from drill_twin.recording.reader import iter_messages
    last = None
    try:
        for *_, msg in iter_messages(rec, ['/twin/performance']):
            last = msg
    except Exception:  # noqa: BLE001 - an unreadable recording shows as nan
        return {}
    if last is None:
        return {}
    values = {kv.key: float(kv.value) for kv in last.status[0].values}
    return {k: values.get(k, math.nan) for k in ('overruns', 'backlog_skips', 'filter_resets')}


def figures(source: Path, rec: Path, r: dict) -> dict:
    from drill_twin.recording.summary import recorded_loss, summary
    want = summary(source)['topics']
    loss = recorded_loss(rec) or {}
    replayed = [t for t in REPLAYED if t in want]
    out = {'replayed_sent': sum(want[t]['count'] for t in replayed),
           'replayed_recorded': sum(loss.get(t, {}).get('received', 0) for t in replayed),
           'replayed_lost': sum(loss.get(t, {}).get('lost', 0) for t in replayed),
           'twin_lost': sum(loss.get(t, {}).get('lost', 0) for t in TWIN),
           'twin_recorded': loss.get('/twin/state', {}).get('received', 0),
           'lost_total': sum(v.get('lost', 0) for v in loss.values())}
    m = re.search(r'rate ([0-9.]+) requested, ([0-9.]+) effective', r['out'])
    out['effective'] = float(m.group(2)) if m else math.nan
    m = re.search(r'lateness median ([0-9.]+) ms, p99 ([0-9.]+) ms', r['out'])
    out['late_p99_ms'] = float(m.group(2)) if m else math.nan
    out.update(twin_counters(rec))
    return out


def main() -> int:
    ap = arg_parser(__doc__)
    ap.add_argument('--rates', type=lambda t: [float(v) for v in t.split(',')],
                    default=[1.0, 2.0, 4.0])
    ap.add_argument('--sources', type=lambda t: t.split(','), default=['daq', 'sim'])
    ap.add_argument('--sim-duration', type=float, default=30.0)
    ap.add_argument('--modes', type=lambda t: t.split(','), default=['single'])
    ap.add_argument('--baseline', metavar='DIR', help='checkout of the code to compare with')
    ap.add_argument('--repeats', type=int, default=1)
    args = ap.parse_args()
    isolate_ros(150, 50)
    tmp = Path(tempfile.mkdtemp(prefix='bench_replay_'))
    sources = make_sources(args.sources, tmp, args.sim_duration)
    codes = [('after', None)] + ([('before', args.baseline)] if args.baseline else [])
    print(f'load average at start: {load_average()}', flush=True)
    print('| source | rate | code | mode | load | rc | replayed lost (recorded of sent) | '
          'twin outputs lost (/twin/state recorded) | effective rate | twin RTF | overruns | '
          'skips | resets | lateness p99 ms | CPU s / wall s |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|', flush=True)
    for name, src in sources.items():
        for rate in args.rates:
            for _ in range(args.repeats):
                for mode in args.modes:
                    for code, path in codes:
                        env_path = os.environ.pop('PYTHONPATH', None)
                        if path:
                            os.environ['PYTHONPATH'] = path
                        load = load_average(1)
                        rec = tmp / f'{name}_{rate:g}_{code}_{mode}.mcap'
                        try:
                            r = run_lab(['--processes', mode, '--replay', str(src),
                                         '--rate', f'{rate:g}'], rec, 0.0,
                                        60.0 / rate + 240.0)
                        finally:
                            os.environ.pop('PYTHONPATH', None)
                            if env_path is not None:
                                os.environ['PYTHONPATH'] = env_path
                        f = figures(src, rec, r) if rec.exists() else {}
                        print(f'| {name} | {rate:g} | {code} | {mode} | {load} | {r["rc"]} | '
                              f'{f.get("replayed_lost")} ({f.get("replayed_recorded")} of '
                              f'{f.get("replayed_sent")}) | {f.get("twin_lost")} '
                              f'({f.get("twin_recorded")}) | '
                              f'{f.get("effective", math.nan):.3g} | {r["twin_rtf"]:.3f} | '
                              f'{f.get("overruns", math.nan):g} | '
                              f'{f.get("backlog_skips", math.nan):g} | '
                              f'{f.get("filter_resets", math.nan):g} | '
                              f'{f.get("late_p99_ms", math.nan):.3g} | '
                              f'{r["cpu_total_s"]:.1f} / {r["wall_s"]:.1f} |', flush=True)
                        if r['rc'] != 0:
                            print(r['err'][-1500:], flush=True)
    print(f'load average at end: {load_average()}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

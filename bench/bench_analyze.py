"""Cost of ``drill-twin analyze`` on a 10-minute recording, per stage, and of a campaign.

Simulates the recording first (skipped with ``--recording``), then times load, analysis,
figures and report (medians of ``--repeats``), the whole ``drill-twin analyze`` command
in a fresh process with its peak memory (``VmHWM``), and with ``--decoder`` the
decoder load path once. ``--campaign N`` analyses N one-minute recordings (``--distinct``
of them simulated, the rest copies) serially and on a local Dask cluster of ``--workers``.
``--memory BUDGET`` instead: for each recording (``--recording``, repeatable, or one
simulated of ``--duration``) the command in a fresh process in memory and with
``--memory-budget BUDGET`` (segmented), side by side: wall time, peak RSS, the decoded
arrays' estimate, the segments, and how far the two summary.json are apart.
``--against TREE``: the command in fresh processes, this checkout and the package in TREE
(e.g. ``git archive REV | tar -x -C TREE``) taking turns ``--repeats`` times: median wall
and CPU seconds (the children's user + system), the load average, and whether the two
``summary.json`` and ``report.md`` are identical.
Run: ``python bench/bench_analyze.py [--duration 600] [--rpm 100] [--repeats 3]
[--recording FILE.mcap] [--decoder] [--campaign 50 --distinct 5 --workers 2]
[--memory 512M] [--against TREE]``.
Figures: ``bench/README.md``.
"""
import contextlib
import io
import json
from pathlib import Path
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

from common import arg_parser, timed
from drill_twin.analysis.figures import make_figures
from drill_twin.analysis.offline import process
from drill_twin.analysis.report import write_report
from drill_twin.analysis.run import AnalysisSettings
from drill_twin.cli.main import main as cli_main
from drill_twin.recording.dataset import load_recording
from drill_twin.recording.summary import summary
from drill_twin.studies.campaign import run_campaign

_COMMAND = """
import json, sys, time
t0 = time.perf_counter()
with open('/proc/self/clear_refs', 'w') as f:
    f.write('5')                 # restart the peak RSS: it is inherited from the parent
from drill_twin.cli.main import main
main(['analyze', sys.argv[1], '--out', sys.argv[2]] + sys.argv[3:])
with open('/proc/self/status') as f:
    peak = int(next(line for line in f if line.startswith('VmHWM')).split()[1])
print(json.dumps({'wall_s': time.perf_counter() - t0, 'peak_kb': peak}))
"""


def _simulate(path: Path, duration: float, rpm: float) -> float:
    with contextlib.redirect_stdout(io.StringIO()):
        return timed(lambda: cli_main(['simulate', '--duration', f'{duration:g}',
                                       '--speed-rpm', f'{rpm:g}', '--out', str(path),
                                       '--no-progress']))[1]


def _command(path: str, out: Path, *extra: str) -> dict:
    done = subprocess.run([sys.executable, '-c', _COMMAND, path, str(out), *extra],
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _stages(path: str, tmp: Path, repeats: int, decoder: bool) -> None:
    info = summary(path)
    dur = info['duration_s']
    size = Path(path).stat().st_size / 1e6
    print(f'recording: {dur:g} s, {info["message_count"]} messages, {size:.0f} MB; '
          f'median of {repeats} repeat(s) on this machine')
    keys = ('load', 'analysis', 'figures', 'report', 'total')
    times = {k: [] for k in keys}
    cpus = {k: [] for k in keys}       # CPU s of the process (all threads): a loaded
    for k in range(repeats):           # machine inflates it far less than wall time
        c0 = time.process_time()
        rec, t_load = timed(lambda: load_recording(path))
        c1 = time.process_time()
        run, t_proc = timed(lambda: process(rec))
        c2 = time.process_time()
        out = tmp / f'out{k}'
        out.mkdir()
        _, t_fig = timed(lambda: make_figures(out, [run]))
        c3 = time.process_time()
        _, t_rep = timed(lambda: write_report(out, [run], figures=False))
        c4 = time.process_time()
        for key, value, cpu in zip(keys, (t_load, t_proc, t_fig, t_rep,
                                          t_load + t_proc + t_fig + t_rep),
                                   (c1 - c0, c2 - c1, c3 - c2, c4 - c3, c4 - c0)):
            times[key].append(value)
            cpus[key].append(cpu)
    print(f'{"stage":<40}{"s":>9}{"x real time":>14}{"CPU s":>9}')
    for key, values in times.items():
        med = statistics.median(values)
        print(f'{key:<40}{med:>9.2f}{dur / med:>14.1f}{statistics.median(cpus[key]):>9.2f}')
    cmd = _command(path, tmp / 'cmd')
    print(f'{"drill-twin analyze (fresh process)":<40}{cmd["wall_s"]:>9.2f}'
          f'{dur / cmd["wall_s"]:>14.1f}   peak RSS {cmd["peak_kb"] / 1024:.0f} MB')
    load = statistics.median(times['load'])
    print(f'load: {1e6 * load / info["message_count"]:.2f} us per message')
    if decoder:
        _, t_slow = timed(lambda: load_recording(path, fast=False))
        print(f'{"load, decoder path (1 run)":<40}{t_slow:>9.2f}{dur / t_slow:>14.1f}'
              f'   ({t_slow / load:.0f}x the columnar load)')


def _memory(paths: list[str], tmp: Path, budget: str) -> None:
    """In-memory and segmented ``drill-twin analyze`` of each recording, side by side."""
    from drill_twin.analysis.accumulate import summary_differences
    from drill_twin.analysis.budget import decoded_bytes_estimate
    print(f'{"recording":<28}{"path":<12}{"wall s":>8}{"peak RSS MB":>13}{"/ arrays":>10}'
          f'{"segments":>10}')
    for k, path in enumerate(paths):
        dur = summary(path)['duration_s']
        arrays = decoded_bytes_estimate(path)
        docs = {}
        for mode, extra in (('in memory', ('--memory-budget', '1T')),
                            ('segmented', ('--memory-budget', budget))):
            out = tmp / f'mem{k}_{mode[:2]}'
            cmd = _command(path, out, *extra)
            doc = json.loads((out / 'summary.json').read_text())['runs'][0]
            docs[mode] = doc
            seg = doc['settings'].get('streaming', {}).get('n_segments', '-')
            print(f'{Path(path).name + f" ({dur:.0f} s)":<28}{mode:<12}{cmd["wall_s"]:>8.1f}'
                  f'{cmd["peak_kb"] / 1024:>13.0f}{cmd["peak_kb"] * 1024 / arrays:>10.2f}'
                  f'{seg:>10}')
        diff = summary_differences(docs['in memory'], docs['segmented'])
        worst = {kind: max((v for key, v in diff.items() if (
            '_int_' in key or key.startswith('orbit_integrated')) == (kind == 'integrated')),
            default=0.0) for kind in ('other', 'integrated')}
        top = sorted(((v, key) for key, v in diff.items()), reverse=True)[:3]
        print(f'  decoded arrays ~{arrays / 2 ** 20:.0f} MB; largest scaled difference: '
              f'{worst["other"]:.1e} (all but the integrated), {worst["integrated"]:.1e} '
              f'(integrated; worst: {", ".join(f"{key} {v:.1e}" for v, key in top)})')


def _against(path: str, tmp: Path, tree: str, repeats: int) -> None:
    """The command of this checkout and of the package in ``tree``, taking turns."""
    import os
    import resource
    here = str(Path(__file__).resolve().parents[1])
    trees = (('before', tree), ('this checkout', here))
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name, _ in trees}
    loads = []
    for _ in range(repeats):
        for name, root in trees:
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            done = subprocess.run([sys.executable, '-c', _COMMAND, path,
                                   str(tmp / f'against {name}')], check=True,
                                  capture_output=True, text=True,
                                  env=dict(os.environ, PYTHONPATH=root))
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            wall = json.loads(done.stdout.strip().splitlines()[-1])['wall_s']
            runs[name].append((wall, r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime))
            loads.append(os.getloadavg()[0])
    print(f'drill-twin analyze in fresh processes, {repeats} turns each (median):')
    for name, root in trees:
        walls, cpus = zip(*runs[name])
        print(f'  {name:<15}{statistics.median(walls):>7.2f} s wall{statistics.median(cpus):>7.2f}'
              f' CPU-s   ({root})')
    same = all((tmp / 'against before' / f).read_bytes()
               == (tmp / 'against this checkout' / f).read_bytes()
               for f in ('summary.json', 'report.md'))
    print(f'  summary.json and report.md identical: {same}; load average (1 min) '
          f'{min(loads):.1f}-{max(loads):.1f}')


def _campaign(tmp: Path, n: int, distinct: int, workers: int) -> None:
    folder = tmp / 'campaign'
    folder.mkdir()
    t_sim = 0.0
    for k in range(n):
        path = folder / f'run{k:03d}.mcap'
        if k < distinct:
            t_sim += _simulate(path, 60.0, 40.0 + 80.0 * k / max(distinct - 1, 1))
        else:
            shutil.copy(folder / f'run{k % distinct:03d}.mcap', path)
    paths = sorted(str(p) for p in folder.iterdir())
    print(f'campaign: {n} one-minute recordings ({distinct} simulated in {t_sim:.0f} s, the '
          'rest copies)')
    settings = AnalysisSettings()
    rows, t_serial = timed(lambda: run_campaign(paths, tmp / 'serial', settings,
                                                mode='serial'))
    rows_d, t_dask = timed(lambda: run_campaign(paths, tmp / 'dask', settings, mode='dask',
                                                workers=workers))
    ok = sum(r['status'] == 'ok' for r in rows_d)
    print(f'serial {t_serial:.1f} s, Dask ({workers} workers, cluster start-up included) '
          f'{t_dask:.1f} s: {t_serial / t_dask:.2f}x; {ok} of {n} rows ok, '
          f'{len(list((tmp / "dask").glob("*/summary.json")))} reports')


def main(argv=None):
    parser = arg_parser(__doc__)
    parser.add_argument('--duration', type=float, default=600.0, help='s of model time')
    parser.add_argument('--rpm', type=float, default=100.0, help='drive speed, rpm')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--recording', action='append',
                        help='use this MCAP file instead of simulating (--memory: repeatable)')
    parser.add_argument('--memory', metavar='BUDGET',
                        help='compare in-memory and segmented analysis at this budget')
    parser.add_argument('--decoder', action='store_true', help='time the decoder path too')
    parser.add_argument('--against', metavar='TREE', help='the command of this checkout '
                        'against the package in TREE (e.g. an older git archive)')
    parser.add_argument('--campaign', type=int, default=0, metavar='N',
                        help='also run a campaign of N one-minute recordings')
    parser.add_argument('--distinct', type=int, default=5)
    parser.add_argument('--workers', type=int, default=2)
    args = parser.parse_args(argv)
    warnings.simplefilter('ignore')
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        paths = args.recording or []
        path = paths[0] if paths else None
        if path is None:
            path = str(tmp / 'bench.mcap')
            t_sim = _simulate(Path(path), args.duration, args.rpm)
            print(f'simulated {args.duration:g} s at {args.rpm:g} rpm in {t_sim:.1f} s')
        if args.memory:
            _memory(paths or [path], tmp, args.memory)
            return
        if args.against:
            _against(path, tmp, args.against, args.repeats)
            return
        _stages(path, tmp, args.repeats, args.decoder)
        if args.campaign:
            _campaign(tmp, args.campaign, min(args.distinct, args.campaign), args.workers)


if __name__ == '__main__':
    main()

"""Cost of ``drill-twin analyze`` on a 10-minute recording, per stage, and of a campaign.

Simulates the recording first (skipped with ``--recording``), then times load, analysis,
figures and report (medians of ``--repeats``), the whole ``drill-twin analyze`` command
in a fresh process with its peak memory (``VmHWM``), and with ``--decoder`` the
decoder load path once. ``--campaign N`` analyses N one-minute recordings (``--distinct``
of them simulated, the rest copies) serially and on a local Dask cluster of ``--workers``.
Run: ``python bench/bench_analyze.py [--duration 600] [--rpm 100] [--repeats 3]
[--recording FILE.mcap] [--decoder] [--campaign 50 --distinct 5 --workers 2]``.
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
main(['analyze', sys.argv[1], '--out', sys.argv[2]])
with open('/proc/self/status') as f:
    peak = int(next(line for line in f if line.startswith('VmHWM')).split()[1])
print(json.dumps({'wall_s': time.perf_counter() - t0, 'peak_kb': peak}))
"""


def _simulate(path: Path, duration: float, rpm: float) -> float:
    with contextlib.redirect_stdout(io.StringIO()):
        return timed(lambda: cli_main(['simulate', '--duration', f'{duration:g}',
                                       '--speed-rpm', f'{rpm:g}', '--out', str(path),
                                       '--no-progress']))[1]


def _command(path: str, out: Path) -> dict:
    done = subprocess.run([sys.executable, '-c', _COMMAND, path, str(out)], check=True,
                          capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _stages(path: str, tmp: Path, repeats: int, decoder: bool) -> None:
    info = summary(path)
    dur = info['duration_s']
    size = Path(path).stat().st_size / 1e6
    print(f'recording: {dur:g} s, {info["message_count"]} messages, {size:.0f} MB; '
          f'median of {repeats} repeat(s) on this machine')
    times = {k: [] for k in ('load', 'analysis', 'figures', 'report', 'total')}
    for k in range(repeats):
        rec, t_load = timed(lambda: load_recording(path))
        run, t_proc = timed(lambda: process(rec))
        out = tmp / f'out{k}'
        out.mkdir()
        _, t_fig = timed(lambda: make_figures(out, [run]))
        _, t_rep = timed(lambda: write_report(out, [run], figures=False))
        for key, value in zip(times, (t_load, t_proc, t_fig, t_rep,
                                      t_load + t_proc + t_fig + t_rep)):
            times[key].append(value)
    print(f'{"stage":<40}{"s":>9}{"x real time":>14}')
    for key, values in times.items():
        med = statistics.median(values)
        print(f'{key:<40}{med:>9.2f}{dur / med:>14.1f}')
    cmd = _command(path, tmp / 'cmd')
    print(f'{"drill-twin analyze (fresh process)":<40}{cmd["wall_s"]:>9.2f}'
          f'{dur / cmd["wall_s"]:>14.1f}   peak RSS {cmd["peak_kb"] / 1024:.0f} MB')
    load = statistics.median(times['load'])
    print(f'load: {1e6 * load / info["message_count"]:.2f} us per message')
    if decoder:
        _, t_slow = timed(lambda: load_recording(path, fast=False))
        print(f'{"load, decoder path (1 run)":<40}{t_slow:>9.2f}{dur / t_slow:>14.1f}'
              f'   ({t_slow / load:.0f}x the columnar load)')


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
    parser.add_argument('--recording', help='use this MCAP file instead of simulating')
    parser.add_argument('--decoder', action='store_true', help='time the decoder path too')
    parser.add_argument('--campaign', type=int, default=0, metavar='N',
                        help='also run a campaign of N one-minute recordings')
    parser.add_argument('--distinct', type=int, default=5)
    parser.add_argument('--workers', type=int, default=2)
    args = parser.parse_args(argv)
    warnings.simplefilter('ignore')
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        path = args.recording
        if path is None:
            path = str(tmp / 'bench.mcap')
            t_sim = _simulate(Path(path), args.duration, args.rpm)
            print(f'simulated {args.duration:g} s at {args.rpm:g} rpm in {t_sim:.1f} s')
        _stages(path, tmp, args.repeats, args.decoder)
        if args.campaign:
            _campaign(tmp, args.campaign, min(args.distinct, args.campaign), args.workers)


if __name__ == '__main__':
    main()

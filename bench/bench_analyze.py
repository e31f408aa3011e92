"""Cost of ``drill-twin analyze`` on a 10-minute recording, per stage, against real time.

Simulates the recording first (skipped with ``--recording``), then times load, analysis,
figures and report (medians of ``--repeats``) and the decoder load path once.
Run: ``python bench/bench_analyze.py [--duration 600] [--rpm 100] [--repeats 3]
[--recording FILE.mcap]``. Figures: ``bench/README.md``.
"""
import contextlib
import io
from pathlib import Path
import statistics
import tempfile
import warnings

from common import arg_parser, timed
from drill_twin.analysis.figures import make_figures
from drill_twin.analysis.offline import process
from drill_twin.analysis.report import write_report
from drill_twin.cli.main import main as cli_main
from drill_twin.recording.dataset import load_recording
from drill_twin.recording.summary import summary


def main(argv=None):
    parser = arg_parser(__doc__)
    parser.add_argument('--duration', type=float, default=600.0, help='s of model time')
    parser.add_argument('--rpm', type=float, default=100.0, help='drive speed, rpm')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--recording', help='use this MCAP file instead of simulating')
    args = parser.parse_args(argv)

    warnings.simplefilter('ignore')
    with tempfile.TemporaryDirectory() as tmp:
        path = args.recording
        if path is None:
            path = str(Path(tmp) / 'bench.mcap')
            with contextlib.redirect_stdout(io.StringIO()):
                _, t_sim = timed(lambda: cli_main([
                    'simulate', '--duration', f'{args.duration:g}', '--speed-rpm',
                    f'{args.rpm:g}', '--out', path, '--no-progress']))
            print(f'simulated {args.duration:g} s at {args.rpm:g} rpm in {t_sim:.1f} s')
        info = summary(path)
        dur = info['duration_s']
        size = Path(path).stat().st_size / 1e6
        print(f'recording: {dur:g} s, {info["message_count"]} messages, {size:.0f} MB; '
              f'median of {args.repeats} repeat(s) on this machine')

        times = {k: [] for k in ('load', 'analysis', 'figures', 'report', 'total')}
        for k in range(args.repeats):
            rec, t_load = timed(lambda: load_recording(path))
            run, t_proc = timed(lambda: process(rec))
            out = Path(tmp) / f'out{k}'
            out.mkdir()
            _, t_fig = timed(lambda: make_figures(out, [run]))
            _, t_rep = timed(lambda: write_report(out, [run], figures=False))
            for key, value in zip(times, (t_load, t_proc, t_fig, t_rep,
                                          t_load + t_proc + t_fig + t_rep)):
                times[key].append(value)
        _, t_slow = timed(lambda: load_recording(path, fast=False))

        print(f'{"stage":<34}{"s":>9}{"x real time":>14}')
        for key, values in times.items():
            med = statistics.median(values)
            print(f'{key:<34}{med:>9.2f}{dur / med:>14.1f}')
        print(f'{"load, decoder path (1 run)":<34}{t_slow:>9.2f}{dur / t_slow:>14.1f}')
        print(f'fast load is {t_slow / statistics.median(times["load"]):.1f}x the decoder '
              'path; per message: '
              f'{1e6 * statistics.median(times["load"]) / info["message_count"]:.1f} us fast, '
              f'{1e6 * t_slow / info["message_count"]:.1f} us decoded')


if __name__ == '__main__':
    main()

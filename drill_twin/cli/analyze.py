"""``drill-twin analyze``: the paper's signal analysis of a recording, as a report.

::

    drill-twin analyze FILE.mcap --out DIR [--compare OTHER.mcap] [--start S] [--end S]
                       [--skip S] [--cutoff HZ] [--order N] [--clearance M]
                       [--memory-budget SIZE]
    drill-twin analyze A.mcap B.mcap ... | --campaign DIR --out DIR [--serial | --scheduler
                       ADDR] [--workers N] [--no-progress]

Writes ``orbit.png``, ``time_histories.png``, ``forces.png``, ``psd.png`` (and
``spectrogram.png`` when the drive speed varies), ``summary.json`` and ``report.md`` into
DIR and prints the key numbers. ``--start``/``--end`` (s from the recording start) apply
to both files. Several recordings (or ``--campaign``: each given path, a directory's
recordings) are a campaign: one report per recording in ``DIR/<name>/`` and the table
``DIR/campaign.csv``, run on Dask (:mod:`drill_twin.studies.campaign`). Errors (missing,
unreadable or non-MCAP file, an empty window, a bad setting) end with one line and exit
status 2; in a campaign, a failed recording is a row with its error.

``--memory-budget SIZE`` (default 4G): a recording whose in-memory analysis would need more
(estimated from its index) is analysed in time segments instead
(:mod:`drill_twin.analysis.streaming`), with a progress bar on stderr; the same
summary.json within the bounds of docs/design.md (Analysis, "Bounded memory").
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
import threading


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds') from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f'{text!r} must be a time >= 0 s')
    return v


def _size(text: str) -> float:
    from drill_twin.analysis.budget import parse_size
    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``analyze`` with the ``drill-twin`` subcommand parser."""
    from drill_twin.cli.options import positive_float
    p = sub.add_parser(
        'analyze', help='orbit, spectra and forces of a recording (paper processing)',
        description='Analyse a ROS 2 MCAP recording as in the paper: 3rd-order Butterworth '
        'low-pass at 20 Hz applied zero-phase (offline), Welch PSD, orbit metrics, mud and '
        'contact forces; write figures, summary.json and report.md.')
    p.add_argument('file', nargs='+', metavar='FILE.mcap',
                   help='recording (simulate, recorder, rosbag2); several: a campaign')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--compare', metavar='OTHER.mcap',
                   help='second recording laid side by side (e.g. 100 rpm vs 50 rpm)')
    p.add_argument('--start', type=_seconds, metavar='S',
                   help='window start, s from the recording start (default 0)')
    p.add_argument('--end', type=_seconds, metavar='S',
                   help='window end, s from the recording start (default: the end)')
    p.add_argument('--skip', type=_seconds, metavar='S',
                   help='start-up transient discarded from the window start, s (default: '
                   'max(25 %% of the window, drive settling time), at most half the window)')
    p.add_argument('--cutoff', type=positive_float, default=20.0, metavar='HZ',
                   help='low-pass cut-off, Hz (default 20, as in the paper)')
    p.add_argument('--order', type=int, default=3, metavar='N',
                   help='Butterworth order (default 3, as in the paper)')
    p.add_argument('--clearance', type=positive_float, metavar='M',
                   help='radial clearance for the orbit plot, m (default: configuration, '
                   '0.015)')
    p.add_argument('--memory-budget', type=_size, metavar='SIZE',
                   help='RSS the analysis may use, e.g. 2G or 512M (default 4G); a recording '
                   'that needs more in memory is analysed in time segments (streaming)')
    p.add_argument('--campaign', action='store_true', help='analyse each recording on its '
                   'own (a directory: its .mcap files and bags), with a table of all')
    mode = p.add_mutually_exclusive_group()
    mode.add_argument('--serial', action='store_true',
                      help='campaign: one recording after another')
    mode.add_argument('--scheduler', metavar='ADDRESS',
                      help='campaign: an existing Dask scheduler, e.g. tcp://10.0.0.5:8786')
    p.add_argument('--workers', type=int, metavar='N',
                   help='campaign: local Dask cluster size (default: one process per core)')
    p.add_argument('--no-progress', action='store_true', help='campaign: no progress bar')
    p.set_defaults(func=cmd_analyze)


def cmd_analyze(args: argparse.Namespace) -> int:
    """Run the analysis; package errors propagate to ``cli.main`` (exit status 2)."""
    if not (args.campaign or len(args.file) > 1):   # a campaign analyses in its workers
        _import_in_background()     # first: the settings' own imports take ~0.3 s
    from drill_twin.analysis.run import AnalysisSettings
    from drill_twin.errors import AnalysisError

    settings = AnalysisSettings(cutoff_hz=args.cutoff, order=args.order, skip_s=args.skip,
                                clearance_m=args.clearance)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise AnalysisError(f'empty time window: --end {args.end:g} s is not after '
                            f'--start {args.start:g} s')
    out = Path(args.out)
    if out.exists() and not out.is_dir():     # before minutes of loading, not after
        raise AnalysisError(f'output {args.out!r} exists and is not a directory')
    if args.campaign or len(args.file) > 1:
        if args.compare:
            raise AnalysisError('--compare takes one FILE, not a campaign of recordings')
        return _campaign(args, settings)
    analyze_to_report(args.file + ([args.compare] if args.compare else []), args.out,
                      settings, args.start, args.end, memory_budget=args.memory_budget)
    return 0


def _campaign(args: argparse.Namespace, settings) -> int:
    from drill_twin.cli.progress import ProgressBar
    from drill_twin.studies.campaign import campaign_recordings, run_campaign, TABLE_NAME
    recordings = campaign_recordings(args.file)
    with ProgressBar(len(recordings), 'analyze', 'recording',
                     disable=args.no_progress) as bar:
        rows = run_campaign(recordings, args.out, settings, args.start, args.end,
                            mode='serial' if args.serial else 'dask', workers=args.workers,
                            scheduler=args.scheduler,
                            progress=lambda done, total: bar.update_to(done))
    failed = [r for r in rows if r['status'] != 'ok']
    for r in failed:
        print(f'{r["recording"]}: failed: {r["error"]}')
    print(f'{len(rows) - len(failed)} of {len(rows)} recordings analysed; table: '
          f'{Path(args.out) / TABLE_NAME}')
    return 0


def analyze_to_report(paths: list, out, settings, start: float | None = None,
                      end: float | None = None, *, memory_budget: float | None = None
                      ) -> dict:
    """Analyse recordings side by side into the report directory ``out``; print the summary.

    ``settings`` is an :class:`~drill_twin.analysis.run.AnalysisSettings`; ``start`` /
    ``end`` (s from each recording's start) bound the window; ``memory_budget`` (bytes,
    default ``budget.DEFAULT_BUDGET_BYTES``): a recording that would need more in
    memory is analysed in segments. Returns the summary dict.
    """
    from drill_twin.analysis.budget import DEFAULT_BUDGET_BYTES, plan
    from drill_twin.cli.progress import ProgressBar, warnings_as_lines
    from drill_twin.recording.dataset import load_recording
    importing = _import_in_background()     # scipy and matplotlib while the data loads
    budget = DEFAULT_BUDGET_BYTES if memory_budget is None else memory_budget
    runs = []
    with warnings_as_lines('drill-twin analyze'):
        for path in paths:
            segment_s = plan(path, budget, start, end, settings)
            if segment_s is None:
                with ProgressBar(100, f'load {Path(path).name}', '%') as bar:
                    rec = load_recording(path, start, end,
                                         progress=lambda f: bar.update_to(100 * f))
                importing.join()
                from drill_twin.analysis.offline import process
                runs.append(process(rec, settings))
                continue
            importing.join()
            from drill_twin.analysis.streaming import process_streaming
            with ProgressBar(100, f'analyze {Path(path).name} in {segment_s:g} s segments',
                             '%') as bar:
                runs.append(process_streaming(path, settings, start, end, segment_s=segment_s,
                                              progress=lambda f: bar.update_to(100 * f)))
    from drill_twin.analysis.report import format_text_summary, write_report
    doc = write_report(out, runs, parallel=True)    # the thread is done: fork is safe
    print(format_text_summary(doc))
    return doc


def _import_analysis() -> None:
    # Imported for their side effect (sys.modules); an import that fails here fails again,
    # with its traceback, where the main thread imports the module.
    try:
        import drill_twin.analysis.offline  # noqa: F401  (scipy.signal), needed first
        import drill_twin.analysis.report  # noqa: F401  (figures: matplotlib)
        import drill_twin.analysis.streaming  # noqa: F401
    except Exception:       # the main thread's import reports it
        pass


_IMPORTING: list[threading.Thread] = []


def _import_in_background() -> threading.Thread:
    """A thread importing the analysis (scipy.signal, matplotlib: ~1.5 CPU-s) while the
    main thread plans and loads: the load inflates chunks with the GIL released. Started
    once per process; later calls return it."""
    if not _IMPORTING:
        thread = threading.Thread(target=_import_analysis, name='analyze-imports',
                                  daemon=True)
        thread.start()
        _IMPORTING.append(thread)
    return _IMPORTING[0]

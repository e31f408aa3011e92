"""Campaigns: many recordings analysed as independent tasks into one table and their reports.

Each recording is loaded, analysed and reported into its own directory (as ``drill-twin
analyze FILE`` does) on the Dask engine of the sweeps (:func:`~drill_twin.studies.sweep.
dask_client`) or serially; the table has one row per recording with the key numbers of
its ``summary.json``, and a recording that fails is a row with its error.
"""
from __future__ import annotations

import csv
import os
from pathlib import Path
import time
from typing import Any, Callable, Optional, Sequence
import warnings

from drill_twin.analysis.report import KEY_ROWS
from drill_twin.errors import AnalysisError
from drill_twin.studies.sweep import dask_client

TABLE_NAME = 'campaign.csv'
#: key paths of ``summary.json`` run entries tabulated per recording (SI, as in the file)
KEY_PATHS = tuple(dict.fromkeys('.'.join(path) for _, _, path, _ in KEY_ROWS))
COLUMNS = ('recording', 'report', 'status', 'error', 'warnings', 'duration_s',
           'window_s', 'wall_time_s') + KEY_PATHS


def campaign_recordings(paths: Sequence[os.PathLike | str]) -> list[str]:
    """The recordings of a campaign: each path, a directory's ``*.mcap`` files and bags.

    A directory with a ``metadata.yaml`` is one (bag) recording; any other directory
    stands for its ``.mcap`` files and bag subdirectories, sorted by name.
    """
    found: list[str] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / 'metadata.yaml').exists():
            inner = sorted(c for c in p.iterdir() if c.suffix == '.mcap'
                           or (c.is_dir() and (c / 'metadata.yaml').exists()))
            if not inner:
                raise AnalysisError(f'{p}: a directory without recordings (.mcap files or '
                                    'bag directories)')
            found += [str(c) for c in inner]
        else:
            found.append(str(p))
    return found


def report_names(recordings: Sequence[str]) -> list[str]:
    """One report directory name per recording: its file stem, made unique."""
    names: list[str] = []
    for path in recordings:
        stem = Path(path).name.removesuffix('.mcap') or 'recording'
        name, k = stem, 2
        while name in names:
            name, k = f'{stem}_{k}', k + 1
        names.append(name)
    return names


def _lookup(run: dict, key: str) -> Any:
    v: Any = run
    for part in key.split('.'):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


def analyze_recording(path: str, out_dir: str, settings: Any, start: Optional[float],
                      end: Optional[float]) -> dict[str, Any]:
    """Analyse one recording into ``out_dir``; its table row (errors become the row).

    ``settings`` is an :class:`~drill_twin.analysis.run.AnalysisSettings`; ``start`` /
    ``end`` bound the window in s from the recording start.
    """
    from drill_twin.analysis.offline import process
    from drill_twin.analysis.report import write_report
    from drill_twin.recording.dataset import load_recording
    t0 = time.perf_counter()
    row: dict[str, Any] = {'recording': path, 'report': out_dir}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            doc = write_report(out_dir, [process(load_recording(path, start, end), settings)])
        run = doc['runs'][0]
        row.update(status='ok', error='', warnings=len({str(w.message) for w in caught}),
                   duration_s=_lookup(run, 'recording.duration_s'),
                   window_s=_lookup(run, 'window.duration_s'))
        row.update({k: _lookup(run, k) for k in KEY_PATHS})
    except Exception as exc:          # a failed recording is a row, not an aborted campaign
        row.update(status='failed', error=' '.join(f'{type(exc).__name__}: {exc}'.split()))
    row['wall_time_s'] = time.perf_counter() - t0
    return row


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)                 # round-trips: the table holds what summary.json holds
    return '' if v is None else v


def write_table(path: os.PathLike | str, rows: Sequence[dict[str, Any]]) -> None:
    """The campaign table as CSV (:data:`COLUMNS`; empty cell: no value or a failed run)."""
    with open(path, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction='ignore')
        w.writeheader()
        for row in rows:
            w.writerow({k: _fmt(row.get(k)) for k in COLUMNS})


def run_campaign(recordings: Sequence[str], out: os.PathLike | str, settings: Any,
                 start: Optional[float] = None, end: Optional[float] = None, *,
                 mode: str = 'dask', workers: Optional[int] = None,
                 scheduler: Optional[str] = None,
                 progress: Optional[Callable[[int, int], None]] = None
                 ) -> list[dict[str, Any]]:
    """Analyse every recording into ``out/<name>/`` and write ``out/campaign.csv``.

    ``mode``: 'serial', or 'dask' (``scheduler`` address, or a local cluster of
    ``workers`` processes). Returns the rows in the order of ``recordings``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(p, str(out / n)) for p, n in zip(recordings, report_names(recordings))]
    rows: dict[int, dict[str, Any]] = {}
    if progress:
        progress(0, len(tasks))
    if mode == 'serial':
        for k, (path, report) in enumerate(tasks):
            rows[k] = analyze_recording(path, report, settings, start, end)
            if progress:
                progress(len(rows), len(tasks))
    elif mode == 'dask':
        from dask.distributed import as_completed
        with dask_client(workers, scheduler) as (client, _):
            futures = {client.submit(analyze_recording, path, report, settings, start, end,
                                     pure=False): k for k, (path, report) in enumerate(tasks)}
            for fut in as_completed(futures):
                rows[futures[fut]] = fut.result()
                if progress:
                    progress(len(rows), len(tasks))
    else:
        raise AnalysisError(f'campaign mode {mode!r} is invalid: serial or dask')
    ordered = [rows[k] for k in range(len(tasks))]
    write_table(out / TABLE_NAME, ordered)
    return ordered

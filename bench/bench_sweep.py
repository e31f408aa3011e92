"""Sweep throughput: cases per minute for 60 s cases, serial vs a Dask local cluster.

A 100-case study (10 speeds x mud on/off x 5 friction values), run serially, on a new and
on a running local cluster; prints cases/min, the speed-ups and whether the tables agree
(they must: the model is deterministic). Run: ``python bench/bench_sweep.py [--workers N]``.
Figures: ``bench/README.md``.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from common import arg_parser
from drill_twin.config import Config
from drill_twin.studies.sweep import SweepSettings, expand_grid, run_sweep


def main() -> None:
    ap = arg_parser(__doc__)
    ap.add_argument('--workers', type=int, default=os.cpu_count())
    args = ap.parse_args()
    keys, cases = expand_grid(['speed_rpm=20:150:10', 'mud.enabled=true,false',
                               'contact.friction=0.2:0.4:5'])
    settings = SweepSettings(duration=60.0, transient=30.0)
    tmp = Path(tempfile.mkdtemp(prefix='bench_sweep_'))
    results = {}
    from dask.distributed import LocalCluster
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    print(f'local Dask cluster of {args.workers} processes started in '
          f'{time.perf_counter() - t0:.1f} s')
    try:
        for mode, label, scheduler in (('serial', 'serial', None),
                                       ('dask', 'dask (new cluster)', None),
                                       ('dask', 'dask (running cluster)',
                                        cluster.scheduler_address)):
            t0 = time.perf_counter()
            rows = run_sweep(Config(), keys, cases, settings, tmp / f'{len(results)}.csv',
                             mode=mode, workers=args.workers, scheduler=scheduler)
            wall = time.perf_counter() - t0
            results[label] = (wall, rows)
            print(f'{label:>22}: {len(rows)} cases in {wall:.1f} s = '
                  f'{60 * len(rows) / wall:.0f} cases/min')
    finally:
        cluster.close()
    strip = [[{k: v for k, v in r.items() if k != 'wall_time_s'} for r in rows]
             for _, rows in results.values()]
    serial = results['serial'][0]
    print(f'speed-up with {args.workers} workers: {serial / results["dask (new cluster)"][0]:.2f}x'
          f' including cluster start-up, {serial / results["dask (running cluster)"][0]:.2f}x'
          f' on a running cluster; tables identical: {all(t == strip[0] for t in strip)}')


if __name__ == '__main__':
    main()

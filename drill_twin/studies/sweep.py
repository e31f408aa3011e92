"""Parametric studies: run the model over a grid of parameter keys and tabulate the response.

A case (configuration overrides; ``speed_rpm`` sets ``drive.speed`` in rpm) is simulated
from rest for ``duration`` s; after the first ``transient`` s one row of :data:`COLUMNS` is
computed with the shared metrics. Rows are keyed by a hash of every input, so a re-run
reuses them. Cases run serially or on Dask; the model is deterministic, so both agree.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import yaml

from drill_twin.config import Config, parameter_specs
from drill_twin.contract.units import RPM
from drill_twin.errors import ConfigError, DrillTwinError
from drill_twin.model.rotor import Model, ModelDivergedError
from drill_twin.model.stability import growth_rate
from drill_twin.signals.metrics import spectrum_metrics, sync_frequency
from drill_twin.signals.orbit import orbit_metrics
from drill_twin.signals.spectra import psd

SWEEP_VERSION = 2  # bump when the metrics or the model change meaning

METRICS = ('mean_radius_m', 'radial_spread_m', 'max_radius_m', 'aspect_ratio',
           'whirl_direction', 'whirl_frequency_hz', 'dominant_frequency_hz',
           'synchronous_ratio', 'mud_force_rms_n', 'contact_force_rms_n', 'contact_fraction',
           'growth_rate_per_s', 'linear_stable', 'diverged', 'wall_time_s')
COLUMNS = ('case_id', 'speed_rpm') + METRICS


@dataclass(frozen=True)
class SweepSettings:
    """How each case is run: ``duration`` and ``transient`` in s, ``sample_rate`` in Hz."""

    duration: float = 60.0
    transient: float = 20.0
    sample_rate: float = 200.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f'--duration {self.duration!r} must be a positive number of s')
        if not (0 <= self.transient < self.duration):
            raise ConfigError(f'--transient {self.transient!r} is out of range: allowed '
                              f'[0, {self.duration:g}) s (below --duration)')
        if self.duration - self.transient < 10.0:
            raise ConfigError(f'--duration minus --transient is '
                              f'{self.duration - self.transient:g} s: at least 10 s are '
                              f'needed for a 0.1 Hz spectrum')


def _parse_values(key: str, text: str) -> list[Any]:
    """``'20:150:14'`` (linspace, inclusive) or ``'a,b,c'`` (YAML scalars)."""
    if text.count(':') == 2 and ',' not in text:
        try:
            a, b, n = text.split(':')
            n_i = int(n)
            if n_i < 1:
                raise ValueError
            return [float(v) for v in np.linspace(float(a), float(b), n_i)]
        except ValueError:
            raise ConfigError(f'--grid {key}={text!r} is invalid: expected START:STOP:COUNT '
                              f'(e.g. 20:150:14) or a comma list') from None
    values = [yaml.safe_load(v) for v in text.split(',') if v.strip() != '']
    if not values:
        raise ConfigError(f'--grid {key}= needs at least one value')
    return values


def expand_grid(specs: Sequence[str]) -> tuple[list[str], list[dict[str, Any]]]:
    """``['speed_rpm=20:150:14', 'mud.enabled=true,false']`` -> (keys, list of cases)."""
    known = {k for k, _, _ in parameter_specs()} | {'speed_rpm'}
    axes: dict[str, list[Any]] = {}
    for spec in specs:
        if '=' not in spec:
            raise ConfigError(f'--grid {spec!r} is invalid: expected KEY=VALUES')
        key, text = (s.strip() for s in spec.split('=', 1))
        if key not in known:
            raise ConfigError(f'--grid key {key!r} is not a parameter key '
                              f'(see drill-twin config --defaults; or speed_rpm)')
        if key in axes:
            raise ConfigError(f'--grid key {key!r} given twice')
        axes[key] = _parse_values(key, text)
    if 'speed_rpm' in axes and 'drive.speed' in axes:
        raise ConfigError('give the speed as speed_rpm or drive.speed, not both')
    keys = list(axes)
    cases = [dict(zip(keys, combo)) for combo in itertools.product(*axes.values())]
    return keys, cases


def case_config(base: Config, case: dict[str, Any]) -> Config:
    """The full configuration of one case (validated: bad grid values fail early)."""
    overrides = {k: v for k, v in case.items() if k != 'speed_rpm'}
    if 'speed_rpm' in case:
        overrides['drive.speed'] = float(case['speed_rpm']) * RPM
    return base.replace(**overrides)


def case_id(cfg: Config, settings: SweepSettings) -> str:
    """Stable identity of a case: hash of every input that determines its row."""
    blob = json.dumps({'cfg': cfg.to_dict(), 'duration': settings.duration,
                       'transient': settings.transient, 'rate': settings.sample_rate,
                       'version': SWEEP_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_case(cfg: Config, settings: SweepSettings) -> dict[str, Any]:
    """Simulate one case and return its metrics row (without the grid columns)."""
    t0 = time.perf_counter()
    omega = cfg.drive.speed
    fs = settings.sample_rate
    model = Model(cfg, sample_rate=fs)             # from rest, through the servo ramp
    row: dict[str, Any] = {'case_id': case_id(cfg, settings),
                           'speed_rpm': omega / RPM,
                           'growth_rate_per_s': growth_rate(cfg, omega)}
    row['linear_stable'] = row['growth_rate_per_s'] < 0
    try:
        model.advance(int(round(settings.transient * fs)), omega)
        out = model.advance(int(round((settings.duration - settings.transient) * fs)), omega)
    except ModelDivergedError:
        row.update({m: math.nan for m in METRICS if m not in row})
        row.update(diverged=True, whirl_direction='none',
                   wall_time_s=time.perf_counter() - t0)
        return row
    orbit = orbit_metrics(out.x, out.y, fs=fs)
    spectrum = spectrum_metrics(*psd(np.column_stack([out.x, out.y]), fs),
                                sync_frequency(omega))
    row.update({k: getattr(orbit, k) for k in METRICS[:6]})       # the orbit's columns
    row.update({
        'dominant_frequency_hz': spectrum.dominant_frequency_hz,
        'synchronous_ratio': spectrum.synchronous_ratio,
        'mud_force_rms_n': float(np.sqrt(np.mean(out.mud_fx ** 2 + out.mud_fy ** 2))),
        'contact_force_rms_n': float(np.sqrt(np.mean(out.contact_fx ** 2
                                                     + out.contact_fy ** 2))),
        'contact_fraction': float(np.mean(out.normal_force > 0)),
        'diverged': False,
        'wall_time_s': time.perf_counter() - t0,
    })
    return row


def _run_one(base: dict[str, Any], case: dict[str, Any],
             settings: SweepSettings) -> dict[str, Any]:
    """Worker entry point (picklable arguments only)."""
    cfg = case_config(Config.from_mapping(base), case)
    return {**case, **run_case(cfg, settings)}


def _run_batch(base: dict[str, Any], cases: list[dict[str, Any]],
               settings: SweepSettings) -> list[dict[str, Any]]:
    """Several cases in one task: a case costs less than Dask's per-task overhead."""
    return [_run_one(base, c, settings) for c in cases]


def _fmt(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return 'true' if v else 'false'
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def read_table(path: Path) -> list[dict[str, Any]]:
    """Rows of an existing sweep CSV (values parsed back to numbers/bools)."""
    if not path.exists():
        return []
    with open(path, newline='') as f:
        return [{k: _parse_cell(v) for k, v in raw.items()} for raw in csv.DictReader(f)]


def _parse_cell(text: str) -> Any:
    if text in ('true', 'false'):
        return text == 'true'
    try:
        return int(text) if text.lstrip('-').isdigit() else float(text)
    except ValueError:
        return text


class TableWriter:
    """Appends rows to the sweep CSV as cases finish, so an interrupted sweep resumes."""

    def __init__(self, path: Path, grid_keys: Sequence[str]):
        self.columns = list(grid_keys) + [c for c in COLUMNS if c not in grid_keys]
        existing = read_table(path)
        if existing and list(existing[0].keys()) != self.columns:
            raise DrillTwinError(
                f'{path} holds a sweep with other columns ({", ".join(existing[0])}); '
                f'choose another --out or delete it')
        new = not path.exists() or path.stat().st_size == 0
        self._f = open(path, 'a', newline='')
        self._w = csv.DictWriter(self._f, fieldnames=self.columns, extrasaction='ignore')
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: _fmt(row.get(k, '')) for k in self.columns})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def run_sweep(base: Config, grid_keys: Sequence[str], cases: Iterable[dict[str, Any]],
              settings: SweepSettings, out: Path, *, mode: str = 'dask',
              workers: int | None = None, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> list[dict[str, Any]]:
    """Run every case not already in ``out`` and return all rows in grid order.

    ``mode``: 'serial', or 'dask' (``scheduler`` address, or a local cluster of
    ``workers`` single-threaded processes, default one per core).
    """
    cases = list(cases)
    configs = [case_config(base, c) for c in cases]          # validate the whole grid first
    ids = [case_id(c, settings) for c in configs]
    done = {r['case_id']: r for r in read_table(out)}
    todo = [i for i, cid in enumerate(ids) if cid not in done]
    writer = TableWriter(out, grid_keys)
    base_map = base.to_dict()
    finished = len(cases) - len(todo)
    if progress:
        progress(finished, len(cases))
    try:
        if mode == 'serial' or not todo:
            rows = (_run_one(base_map, cases[i], settings) for i in todo)
        elif mode == 'dask':
            rows = _dask_map(base_map, [cases[i] for i in todo], settings, workers, scheduler)
        else:
            raise ConfigError(f'sweep mode {mode!r} is invalid: serial or dask')
        for row in rows:
            writer.write(row)
            done[row['case_id']] = row
            finished += 1
            if progress:
                progress(finished, len(cases))
    finally:
        writer.close()
    return [done[cid] for cid in ids]


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None):
    """A Dask ``(client, worker count)``: on ``scheduler`` (address), or on a local cluster
    of ``workers`` single-threaded processes (default one per core), closed on exit."""
    from dask.distributed import Client, LocalCluster
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        n = workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    try:
        yield client, max(1, len(client.scheduler_info().get('workers', {})) or (workers or 1))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _dask_map(base_map, cases, settings, workers, scheduler):
    from dask.distributed import as_completed
    with dask_client(workers, scheduler) as (client, n_workers):
        # ~4 batches per worker: balances the load, amortises the per-task overhead
        size = max(1, math.ceil(len(cases) / (4 * n_workers)))
        batches = [cases[i:i + size] for i in range(0, len(cases), size)]
        futures = [client.submit(_run_batch, base_map, b, settings, pure=False)
                   for b in batches]
        for fut in as_completed(futures):
            yield from fut.result()

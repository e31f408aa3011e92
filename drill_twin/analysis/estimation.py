"""The estimator's record, offline: innovation statistics, parameter estimates over time,
and the estimated orbit over the accelerometer-integrated one.

Reads /twin/innovation (a contract stream), /twin/parameters and /twin/performance
(DiagnosticArray KeyValues); a recording without /twin/innovation has no estimation
section. The summary fields are in docs/summary-schema.md ("estimation").
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from drill_twin.analysis.figures import new_figure, save_png
from drill_twin.analysis.run import RunAnalysis, Series
from drill_twin.recording.dataset import Recording
from drill_twin.recording.reader import iter_messages

#: samples per NIS window (the estimator's default ``estimator.nis_window``)
NIS_WINDOW = 200
#: the estimated and measured orbit are compared over the last this many s of the span
ORBIT_TAIL_S = 20.0
PARAMETERS_TOPIC, PERFORMANCE_TOPIC = '/twin/parameters', '/twin/performance'


@dataclass
class ParameterTrack:
    """One estimated parameter over time (``t_s`` from the recording start)."""

    unit: str
    t_s: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)
    std: list[float] = field(default_factory=list)
    prior: float = math.nan
    prior_std: float = math.nan
    informed: bool = False

    def to_json(self) -> dict[str, Any]:
        last = (self.value[-1], self.std[-1]) if self.value else (math.nan, math.nan)
        return {'value': last[0], 'std': last[1], 'unit': self.unit, 'prior': self.prior,
                'prior_std': self.prior_std, 'informed': self.informed,
                'samples': len(self.value)}


@dataclass
class Estimation:
    """What the estimator's topics say over the analysis span."""

    innovation: dict[str, Any]
    parameters: dict[str, ParameterTrack]
    orbit: Optional[dict[str, Any]]
    orbit_lines: Optional[tuple[np.ndarray, ...]] = None   # est x, y, measured x, y (m)

    def to_json(self) -> dict[str, Any]:
        return {'innovation': self.innovation,
                'parameters': {k: p.to_json() for k, p in self.parameters.items()},
                'orbit_vs_measured': self.orbit}


def innovation_stats(rec: Recording, span: tuple[float, float]) -> Optional[dict[str, Any]]:
    """NIS mean, windows in the chi-square 95 % band, gated and predict-only counts."""
    s = rec.get('/twin/innovation')
    if s is None or 'nis' not in s:
        return None
    t = s.t_s(rec.t0_ns)
    sel = (t >= span[0]) & (t <= span[1])
    nis, dof, gated = s['nis'][sel], s['dof'][sel], s['gated'][sel] > 0.5
    used = (dof > 0) & ~gated & np.isfinite(nis)
    in_band, windows = 0, 0
    idx = np.nonzero((dof > 0) & np.isfinite(nis) | gated)[0]
    # imported here: the estimator pulls in numba (~0.5 s) for a recording without it too
    from drill_twin.model.estimator import nis_band
    for k in range(0, idx.size - NIS_WINDOW + 1, NIS_WINDOW):
        w = idx[k:k + NIS_WINDOW]
        ok = used[w]
        n_dof = int(dof[w][ok].sum())
        if n_dof == 0:
            continue
        windows += 1
        lo, hi = nis_band(n_dof)
        in_band += int(lo <= float(nis[w][ok].sum()) <= hi)
    per_dof = nis[used] / dof[used]
    return {'samples': int(sel.sum()), 'updates': int(used.sum()),
            'nis_mean': float(per_dof.mean()) if per_dof.size else math.nan,
            'nis_window_samples': NIS_WINDOW, 'nis_windows': windows,
            'nis_windows_in_band_fraction': in_band / windows if windows else math.nan,
            'gated': int(gated.sum()), 'predict_only': int((dof == 0).sum())}


def _diagnostics(rec: Recording) -> tuple[dict[str, ParameterTrack], dict[str, float]]:
    """Parameter tracks of /twin/parameters and the last /twin/performance KeyValues."""
    tracks: dict[str, ParameterTrack] = {}
    perf: dict[str, float] = {}
    try:
        messages = list(iter_messages(rec.path, (PARAMETERS_TOPIC, PERFORMANCE_TOPIC)))
    except Exception:  # noqa: BLE001 -- a bag directory or damaged file: no diagnostics
        return tracks, perf
    for topic, _, log_ns, _, msg in messages:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        t_s = ((stamp or log_ns) - rec.t0_ns) * 1e-9
        for status in msg.status:
            kv = {v.key: v.value for v in status.values}
            if topic == PERFORMANCE_TOPIC:
                perf.update({k: _number(v) for k, v in kv.items()})
                continue
            for key, unit in ((k, kv.get(f'{k}.unit', '')) for k in kv if '.' in k
                              and f'{k}.std' in kv):
                p = tracks.setdefault(key, ParameterTrack(unit))
                p.t_s.append(t_s)
                p.value.append(_number(kv[key]))
                p.std.append(_number(kv[f'{key}.std']))
                p.prior = _number(kv.get(f'{key}.prior', 'nan'))
                p.prior_std = _number(kv.get(f'{key}.prior_std', 'nan'))
                p.informed = kv.get(f'{key}.informed', 'false') == 'true'
    return tracks, perf


def _number(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _orbit(series: dict[str, Series], rec: Recording, span: tuple[float, float]
           ) -> tuple[Optional[dict[str, Any]], Optional[tuple[np.ndarray, ...]]]:
    """RMS distance between the estimated and the accelerometer-integrated orbit."""
    mx, my = (('disp_int_x', 'disp_int_y') if 'disp_int_x' in series
              else ('disp_x', 'disp_y'))
    if 'twin_disp_x' not in series or mx not in series or (
            mx == 'disp_x' and '/rig/truth' in rec):
        return None, None
    m_x, m_y = series[mx], series[my]
    tail = (m_x.t_s >= max(span[0], span[1] - ORBIT_TAIL_S)) & m_x.span
    if tail.sum() < 16:
        return None, None
    t = m_x.t_s[tail]
    e_x, e_y = series['twin_disp_x'], series['twin_disp_y']
    ex, ey = np.interp(t, e_x.t_s, e_x.y), np.interp(t, e_y.t_s, e_y.y)
    ex, ey = ex - ex.mean(), ey - ey.mean()   # the integrated orbit has no mean
    gx, gy = m_x.y[tail] - m_x.y[tail].mean(), m_y.y[tail] - m_y.y[tail].mean()
    radius = float(np.mean(np.hypot(gx, gy)))
    dist = float(np.sqrt(np.mean((ex - gx) ** 2 + (ey - gy) ** 2)))
    return ({'window_s': float(t[-1] - t[0]), 'measured_mean_radius_m': radius,
             'estimated_mean_radius_m': float(np.mean(np.hypot(ex, ey))),
             'rms_distance_m': dist,
             'rms_distance_over_radius': dist / radius if radius > 0 else math.nan,
             'measured': m_x.source}, (ex, ey, gx, gy))


def estimation_summary(rec: Recording, series: dict[str, Series],
                       span: tuple[float, float]) -> Optional[Estimation]:
    """The estimator's record over ``span`` (s from the recording start), or None.

    Parameters
    ----------
    rec : Recording
        With /twin/innovation (else None is returned).
    series : dict of str to Series
        The run's series (``twin_disp_*`` and the integrated ``disp_*``), for the orbit.
    span : (float, float)
        Analysis span, s.
    """
    stats = innovation_stats(rec, span)
    if stats is None:
        return None
    tracks, perf = _diagnostics(rec)
    stats['resets'] = int(perf['filter_resets']) if math.isfinite(
        perf.get('filter_resets', math.nan)) else None
    orbit, lines = _orbit(series, rec, span)
    return Estimation(stats, tracks, orbit, lines)


def estimation_figure(runs: Sequence[RunAnalysis], target: Path) -> bool:
    """Draw ``target`` (``estimation.png``: parameters over time, the estimated over the
    measured orbit) for the runs that have an estimation; False when none has (a figure
    of :func:`~drill_twin.analysis.figures.make_figures`)."""
    runs = [r for r in runs if getattr(r, 'estimation', None) is not None]
    if not runs:
        return False
    n_par = max(1, max(len(r.estimation.parameters) for r in runs))
    fig = new_figure(5.5 * len(runs) + 4.0, 2.0 * n_par + 1.0)
    grid = fig.add_gridspec(n_par, 2 * len(runs))
    for col, r in enumerate(runs):
        est = r.estimation
        for row, (key, p) in enumerate(est.parameters.items()):
            ax = fig.add_subplot(grid[row, 2 * col])
            v, s = np.array(p.value), np.array(p.std)
            ax.plot(p.t_s, v, 'tab:blue', lw=1.0, label='estimate')
            ax.fill_between(p.t_s, v - 2 * s, v + 2 * s, color='tab:blue', alpha=0.2,
                            label='+- 2 std')
            if math.isfinite(p.prior):
                ax.axhline(p.prior, color='k', ls='--', lw=0.8, label='prior')
            ax.set_ylabel(f'{key}\n({p.unit})', fontsize=8)
            ax.grid(True, lw=0.3)
            if row == len(est.parameters) - 1:
                ax.set_xlabel('time (s)')
        ax = fig.add_subplot(grid[:, 2 * col + 1])
        ax.set_aspect('equal')
        if est.orbit_lines is not None:
            ex, ey, gx, gy = (1e3 * a for a in est.orbit_lines)
            ax.plot(gx, gy, color='0.6', lw=0.8, label='measured (accelerometer, integrated)')
            ax.plot(ex, ey, 'tab:red', lw=0.8, label='estimate (/twin/state)')
            ax.legend(fontsize=7, loc='lower center')
        ax.set(xlabel='x (mm)', ylabel='y (mm)', title=f'{r.label}: last {ORBIT_TAIL_S:g} s')
        ax.grid(True, lw=0.3)
    save_png(fig, target)
    return True


def _or_na(value: float | None, fmt: str) -> str:
    """``fmt`` of a finite number, else 'n/a' (None or NaN: not enough data)."""
    return 'n/a' if value is None or not math.isfinite(value) else fmt.format(value)


def estimation_markdown(run: dict[str, Any]) -> list[str]:
    """The report.md lines of one run entry's ``estimation`` (none without it)."""
    est = run.get('estimation')
    if not est:
        return []
    i = est['innovation']
    # a run with too few updates has no NIS mean or band fraction (NaN -> None in JSON)
    nis_mean = _or_na(i['nis_mean'], '{:.3g}')
    frac = i['nis_windows_in_band_fraction']
    in_band = _or_na(None if frac is None else 100 * frac, '{:.0f} %')
    lines = [f'### Estimation: {run["label"]}', '',
             f'- Innovations: {i["updates"]} updates of {i["samples"]} samples, NIS/dof mean '
             f'{nis_mean} (1 when consistent); '
             f'{in_band} of {i["nis_windows"]} windows '
             f'of {i["nis_window_samples"]} samples in the chi-square 95 % band; '
             f'{i["gated"]} gated, {i["predict_only"]} predict-only, '
             f'{i["resets"] if i["resets"] is not None else "?"} filter resets.']
    o = est.get('orbit_vs_measured')
    if o:
        lines.append(f'- Estimated vs accelerometer-integrated orbit (last '
                     f'{o["window_s"]:.0f} s, means removed): RMS distance '
                     f'{1e3 * o["rms_distance_m"]:.3g} mm on a '
                     f'{1e3 * o["measured_mean_radius_m"]:.3g} mm orbit '
                     f'({100 * o["rms_distance_over_radius"]:.1f} %).')
    if est['parameters']:
        lines += ['', '| parameter | unit | estimate | std | prior | informed |',
                  '|---|---|---:|---:|---:|---|']
        for key, p in est['parameters'].items():
            lines.append(f'| {key} | {p["unit"]} | {p["value"]:.6g} | {p["std"]:.3g} | '
                         f'{p["prior"]:.6g} | {"yes" if p["informed"] else "no (at prior)"} |')
    return lines + ['']

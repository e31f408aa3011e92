"""Figures of a parametric sweep table (PNG, drawn like the report's figures)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from drill_twin.analysis.figures import new_figure, save_png


def _groups(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    """Rows grouped by the values of every grid key other than the speed."""
    other = [k for k in keys if k not in ('speed_rpm', 'drive.speed')]
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault(tuple((k, r.get(k)) for k in other), []).append(r)
    for g in out.values():
        g.sort(key=lambda r: r['speed_rpm'])
    return out


def _label(group: tuple) -> str:
    return ', '.join(f'{k}={v}' for k, v in group) or 'all cases'


def plot_sweep(rows: Sequence[dict[str, Any]], keys: Sequence[str], out_dir: Path,
               clearance: float, map_keys: Sequence[str] | None = None) -> list[Path]:
    """Write the standard sweep figures; returns the PNG paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    groups = _groups(rows, keys)

    def save(fig, name: str) -> None:
        save_png(fig, out_dir / name)
        paths.append(out_dir / name)

    # response vs speed (mean radius, radial spread)
    fig = new_figure(11, 4)
    ax = fig.subplots(1, 2)
    for g, rs in groups.items():
        s = [r['speed_rpm'] for r in rs]
        ax[0].plot(s, [1e3 * r['mean_radius_m'] for r in rs], 'o-', label=_label(g))
        ax[1].plot(s, [1e3 * r['radial_spread_m'] for r in rs], 'o-', label=_label(g))
    ax[0].axhline(1e3 * clearance, color='k', ls='--', lw=0.8, label='clearance')
    ax[0].set(xlabel='drive speed (rpm)', ylabel='mean orbit radius (mm)')
    ax[1].set(xlabel='drive speed (rpm)', ylabel='radial spread, std of r (mm)')
    ax[0].legend(fontsize=7)
    save(fig, 'response_vs_speed.png')

    def vs_speed(key: str, style: str) -> tuple[Any, Any]:
        fig = new_figure(6, 4)
        ax = fig.subplots()
        for g, rs in groups.items():
            ax.plot([r['speed_rpm'] for r in rs], [r[key] for r in rs], style, label=_label(g))
        return fig, ax

    fig, ax = vs_speed('mud_force_rms_n', 'o-')
    ax.set(xlabel='drive speed (rpm)', ylabel='mud force RMS (N)', yscale='symlog')
    ax.legend(fontsize=7)
    save(fig, 'mud_force_vs_speed.png')

    # whirl frequency vs speed, with the 1x line
    fig, ax = vs_speed('whirl_frequency_hz', 'o')
    s_all = np.array(sorted({r['speed_rpm'] for r in rows}))
    if s_all.size:
        ax.plot(s_all, s_all / 60, 'k--', lw=0.8, label='1x (synchronous)')
    ax.axhline(0, color='k', lw=0.5)
    ax.set(xlabel='drive speed (rpm)', ylabel='whirl frequency (Hz, < 0 backward)')
    ax.legend(fontsize=7)
    save(fig, 'whirl_frequency_vs_speed.png')

    # contact / stability map over two grid keys
    mk = list(map_keys or list(keys)[:2])
    if len(mk) == 2:
        a_vals = sorted({r[mk[0]] for r in rows}, key=_sort_key)
        b_vals = sorted({r[mk[1]] for r in rows}, key=_sort_key)
        grid = np.full((len(b_vals), len(a_vals)), math.nan)
        unstable = np.zeros_like(grid, dtype=bool)
        for r in rows:
            i, j = b_vals.index(r[mk[1]]), a_vals.index(r[mk[0]])
            grid[i, j] = np.fmax(grid[i, j], r['contact_fraction'])
            unstable[i, j] |= not bool(r['linear_stable'])
        fig = new_figure(7, 4)
        ax = fig.subplots()
        im = ax.imshow(grid, origin='lower', aspect='auto', vmin=0, vmax=1, cmap='viridis')
        jj, ii = np.nonzero(unstable.T)
        ax.plot(jj, ii, 'rx', label='linearly unstable (mud whirl)')
        ax.set_xticks(range(len(a_vals)), [_short(v) for v in a_vals], rotation=45, fontsize=7)
        ax.set_yticks(range(len(b_vals)), [_short(v) for v in b_vals], fontsize=7)
        ax.set(xlabel=mk[0], ylabel=mk[1], title='stator contact fraction')
        fig.colorbar(im, ax=ax)
        if unstable.any():
            ax.legend(fontsize=7, loc='upper left')
        save(fig, 'contact_map.png')
    return paths


def _sort_key(v: Any):
    return (0, float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) \
        else (1, str(v))


def _short(v: Any) -> str:
    return f'{v:.3g}' if isinstance(v, float) else str(v)

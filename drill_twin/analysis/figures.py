"""The report's figures (PNG), in the style of the paper's Figs. 5-8.

Matplotlib's object API on the Agg canvas (no pyplot, whatever ``MPLBACKEND`` says); one
column or colour per run. Lines longer than twice the axes' width in pixels are drawn as
their min/max envelope, one min and one max per pixel column; the orbit shows the last
``ORBIT_TAIL_S`` s of the span at full rate.
"""
from __future__ import annotations

import functools
import math
from pathlib import Path
import re
from typing import Any, Callable, Optional, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure, SubplotParams
from matplotlib.ticker import LogFormatterSciNotation
import numpy as np

from drill_twin.analysis.run import RunAnalysis, Series
from drill_twin.analysis.split import split_run

#: Longest line drawn as is (samples); longer ones are reduced to a min/max envelope.
MAX_LINE_POINTS = 6000
#: The orbit plot shows this much of the end of the analysis span, s.
ORBIT_TAIL_S = 20.0
#: Run colours for overlays (paper Fig. 6: low speed red, high speed blue).
RUN_COLOURS = ('tab:red', 'tab:blue')
XY_COLOURS = ('tab:blue', 'tab:orange')
DPI = 110


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_LINE_POINTS
              ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` of (t, y): the min and max of each bucket, in time order."""
    n = y.size
    if n <= max_points:
        return t, y
    k = int(math.ceil(n / (max_points // 2)))
    m = n // k
    block = y[:m * k].reshape(m, k)
    lo, hi = np.argmin(block, axis=1), np.argmax(block, axis=1)
    idx = np.column_stack([np.minimum(lo, hi), np.maximum(lo, hi)]) + (np.arange(m) * k)[:, None]
    idx = idx.ravel()
    return t[idx], y[idx]


_SUPERSCRIPT = str.maketrans('0123456789-', '⁰¹²³⁴⁵⁶⁷⁸⁹⁻')


class _LogFormatter(LogFormatterSciNotation):
    """Log-axis labels as ``10⁻⁵`` in plain text: matplotlib's own labels are mathtext,
    whose parser was about half the time of the PSD figure."""

    def __call__(self, x: float, pos: Optional[int] = None) -> str:
        text = super().__call__(x, pos)
        m = re.fullmatch(r'\$\\mathdefault\{(?:([0-9.]+)\\times)?10\^\{([-0-9]+)\}\}\$',
                         text)
        if m is None:
            return text
        return (f'{m[1]}×' if m[1] else '') + '10' + m[2].translate(_SUPERSCRIPT)


def _log_y(ax: Any) -> None:
    """A log y axis labelled by :class:`_LogFormatter`."""
    ax.set_yscale('log')
    ax.yaxis.set_major_formatter(_LogFormatter())
    ax.yaxis.set_minor_formatter(_LogFormatter(labelOnlyBase=False))


def new_figure(width: float, height: float, grid: Optional[tuple[int, int]] = None, *,
               left: float = 0.85, right: float = 0.2, top: float = 0.4, bottom: float = 0.5,
               hgap: float = 0.15, wgap: float = 0.85) -> Figure:
    """A figure of ``width`` x ``height`` inches on its own Agg canvas (no pyplot).

    Without ``grid`` the layout is matplotlib's constrained layout; with ``grid`` (rows,
    columns of the subplots to come) the margins and gaps are fixed, in inches: the
    constrained layout measures every label once more before the draw, which costs about
    a third of a figure's time.
    """
    if grid is None:
        fig = Figure(figsize=(width, height), dpi=DPI, layout='constrained')
    else:
        rows, cols = grid
        ax_h = max(height - top - bottom - (rows - 1) * hgap, 0.5) / rows
        ax_w = max(width - left - right - (cols - 1) * wgap, 0.5) / cols
        fig = Figure(figsize=(width, height), dpi=DPI, subplotpars=SubplotParams(
            left=left / width, right=1 - right / width, bottom=bottom / height,
            top=1 - top / height, hspace=hgap / ax_h, wspace=wgap / ax_w))
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: Path) -> None:
    """Write ``fig`` to ``path`` as PNG."""
    fig.savefig(path, dpi=DPI, format='png')


def _columns(ax: Any) -> int:
    """Twice the axes' width in pixels: a min and a max per pixel column (at most
    ``MAX_LINE_POINTS``)."""
    fig = ax.get_figure()
    px = ax.get_position().width * fig.get_figwidth() * fig.dpi
    return int(min(MAX_LINE_POINTS, max(200, 2 * math.ceil(px))))


def _line(ax: Any, s: Series, scale: float = 1.0, **kw: Any) -> None:
    t, y = _envelope(s.t_s, s.y * scale, _columns(ax))
    ax.plot(t, y, lw=0.7, **kw)


def _shade_skip(ax: Any, run: RunAnalysis) -> None:
    w = run.window
    if w.skip_s > 0:
        ax.axvspan(w.start_s, w.analysis_start_s, color='0.85', zorder=0, lw=0)


_ORBIT_LINES = (
    (('disp_int_x', 'disp_int_y'), dict(color='0.45', lw=0.5, ls=':'), 'from accelerometer'),
    (('disp_x', 'disp_y'), dict(color='tab:blue', lw=0.6), 'primary'),
    (('twin_disp_x', 'twin_disp_y'), dict(color='tab:green', lw=0.5), 'twin'),
)


def orbit_figure(runs: Sequence[RunAnalysis], path: Path) -> bool:
    """Rotor-centre orbit in mm inside the clearance circle, one panel per run."""
    usable = [r for r in runs if 'disp_x' in r.series and r.series['disp_x'].ys.size]
    if not usable:
        return False
    fig = new_figure(5.2 * len(runs), 5.6)
    axes = fig.subplots(1, len(runs), squeeze=False)[0]
    reach = max([r.settings.clearance for r in runs]
                + [float(np.max(np.abs(r.series[k].ys))) for r in usable
                   for k in ('disp_x', 'disp_y')])
    lim = 1e3 * reach * 1.12
    phi = np.linspace(0, 2 * np.pi, 361)
    for ax, r in zip(axes, runs):
        ax.set_aspect('equal')
        ax.set(xlim=(-lim, lim), ylim=(-lim, lim))
        c = 1e3 * r.settings.clearance
        ax.plot(c * np.cos(phi), c * np.sin(phi), 'k--', lw=1.0,
                label=f'clearance {c:.1f} mm (stator)')
        ax.plot(0, 0, 'k+', ms=8)
        ax.set(xlabel='x (mm)', ylabel='y (mm)')
        ax.grid(True, lw=0.3)
        if 'disp_x' not in r.series:
            ax.set_title(f'{r.label}\nno displacement')
            continue
        t_end = r.span_s[1]
        tail = max(r.span_s[0], t_end - ORBIT_TAIL_S)
        for (nx, ny), style, name in _ORBIT_LINES:
            if nx not in r.series:
                continue
            sx, sy = r.series[nx], r.series[ny]
            sel = sx.span & (sx.t_s >= tail)
            label = sx.source.split(' (')[0] if name == 'primary' else name
            ax.plot(1e3 * sx.y[sel], 1e3 * sy.y[sel], label=label, **style)
        o = r.orbits.get('orbit')
        ax.set_title(f'{r.label}\nlast {min(ORBIT_TAIL_S, t_end - r.span_s[0]):.0f} s: '
                     f'mean r {1e3 * (o.metrics.mean_radius_m if o else math.nan):.2f} mm, '
                     f'{o.metrics.whirl_direction if o else "?"} whirl', fontsize=9)
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc='outside lower center',
               ncols=min(4, len(handles)), fontsize=8, frameon=False)
    save_png(fig, path)
    return True


_HISTORY_ROWS = (
    ('acceleration (m/s²)', ('accel_x', 'accel_y'), 1.0, None),
    ('velocity (mm/s)', ('vel_x', 'vel_y'), 1e3, ('vel_int_x',)),
    ('displacement (mm)', ('disp_x', 'disp_y'), 1e3, ('disp_int_x',)),
    ('shaft torque (N m)', ('torque',), 1.0, None),
)


def time_history_figure(runs: Sequence[RunAnalysis], path: Path) -> bool:
    """Acceleration, velocity, displacement and torque against time, a column per run."""
    rows = [row for row in _HISTORY_ROWS if any(row[1][0] in r.series for r in runs)]
    if not rows:
        return False
    fig = new_figure(6.5 * len(runs), 1.9 * len(rows) + 0.6, (len(rows), len(runs)))
    axes = fig.subplots(len(rows), len(runs), squeeze=False, sharex='col')
    for j, r in enumerate(runs):
        for i, (ylabel, names, scale, extra) in enumerate(rows):
            ax = axes[i, j]
            _shade_skip(ax, r)
            for k, name in enumerate(names):
                if name in r.series:
                    _line(ax, r.series[name], scale, color=XY_COLOURS[k % 2],
                          label=name.rsplit('_', 1)[-1] if len(names) > 1 else None)
            for name in extra or ():
                if name in r.series:
                    _line(ax, r.series[name], scale, color='k', ls=':', alpha=0.7,
                          label='x from accelerometer')
            ax.set_ylabel(ylabel, fontsize=8)
            ax.grid(True, lw=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc='upper right', fontsize=7, ncols=3)
        axes[0, j].set_title(f'{r.label} (grey: skipped start-up)', fontsize=9)
        axes[-1, j].set_xlabel('time from recording start (s)')
    save_png(fig, path)
    return True


def forces_figure(runs: Sequence[RunAnalysis], path: Path) -> bool:
    """Mud-force magnitude (linear and log) and contact force, runs overlaid (Fig. 6)."""
    have_mud = any('mud_force' in r.series for r in runs)
    have_contact = any('contact_force' in r.series for r in runs)
    if not (have_mud or have_contact):
        return False
    panels = []
    if have_mud:
        panels.append(('mud_force', '|mud force| (N)', 'linear'))
        if len(runs) > 1:   # runs of very different force levels: both visible on a log axis
            panels.append(('mud_force', '|mud force| (N), log scale', 'log'))
    if have_contact:
        panels.append(('contact_force', '|contact force| (N)', 'linear'))
    fig = new_figure(9.0, 2.2 * len(panels) + 0.6, (len(panels), 1))
    axes = fig.subplots(len(panels), 1, squeeze=False, sharex=True)[:, 0]
    for ax, (name, ylabel, yscale) in zip(axes, panels):
        for j, r in enumerate(runs):
            if name not in r.series:
                continue
            s = r.series[name]
            f = r.forces.get(name.split('_')[0])
            label = r.label
            if f:
                label += f': mean {f.mean_n:.3g} N, RMS {f.rms_n:.3g} N'
            if yscale == 'log':
                floor = float(np.min(s.ys[s.ys > 0])) / 2 if np.any(s.ys > 0) else 1e-6
                t, y = _envelope(s.t_s[s.span], np.maximum(s.ys, floor), _columns(ax))
                ax.plot(t, y, lw=0.7, color=RUN_COLOURS[j % 2], label=r.label)
            else:
                _line(ax, s, 1.0, color=RUN_COLOURS[j % 2], label=label)
            if len(runs) == 1:
                _shade_skip(ax, r)
        if yscale == 'log':
            _log_y(ax)
        else:
            ax.set_yscale(yscale)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc='upper right', fontsize=7)
    axes[0].set_title('Drill-mud and stator-contact forces (filtered, zero phase)', fontsize=9)
    axes[-1].set_xlabel('time from recording start (s)')
    save_png(fig, path)
    return True


_PSD_ROWS = (
    ('displacement (m²/Hz)', ('disp_x', 'disp_y', 'disp_int_x', 'twin_disp_x')),
    ('acceleration ((m/s²)²/Hz)', ('accel_x', 'accel_y', 'twin_accel_x')),
    ('shaft torque ((N m)²/Hz)', ('torque',)),
    ('|mud force| (N²/Hz)', ('mud_force',)),
)
_PSD_STYLE = {
    **{f'{q}_{a}': dict(color=XY_COLOURS[k], label=a) for q in ('disp', 'accel')
       for k, a in enumerate('xy')},
    **{f'twin_{q}_x': dict(color='tab:green', label='twin x') for q in ('disp', 'accel')},
    'disp_int_x': dict(color='k', ls=':', label='x from accelerometer'),
    'torque': dict(color='tab:purple', label=None),
    'mud_force': dict(color='tab:brown', label=None),
}


def _mark_harmonics(ax: Any, f_sync: Optional[float], n: int, f_max: float) -> None:
    if not f_sync:
        return
    for k in range(1, n + 1):
        fk = k * f_sync
        if fk > f_max:
            break
        ax.axvline(fk, color='0.35', ls='--', lw=0.7, zorder=1)
        ax.text(fk, 1.0 - 0.07 * (k - 1), f' {k}x', transform=ax.get_xaxis_transform(),
                fontsize=7, va='top', ha='left', color='0.25')


def psd_figure(runs: Sequence[RunAnalysis], path: Path) -> bool:
    """Welch PSDs on a log scale with 1x and harmonics marked, a column per run."""
    rows = [row for row in _PSD_ROWS if any(n in r.spectra for r in runs for n in row[1])]
    if not rows:
        return False
    cutoff = max(r.settings.cutoff_hz for r in runs)
    fig = new_figure(6.0 * len(runs), 2.3 * len(rows) + 0.6, (len(rows), len(runs)), wgap=0.25)
    axes = fig.subplots(len(rows), len(runs), squeeze=False, sharex=True, sharey='row')
    for j, r in enumerate(runs):
        for i, (ylabel, names) in enumerate(rows):
            ax = axes[i, j]
            top = 0.0
            for name in names:
                if name not in r.spectra:
                    continue
                f, p = r.spectra[name]
                sel = (f > 0) & (f <= 1.25 * cutoff)
                if not np.any(p[sel] > 0):
                    continue
                _log_y(ax)
                ax.plot(f[sel], np.maximum(p[sel], 1e-300), lw=0.8, **_PSD_STYLE[name])
                top = max(top, float(p[sel].max()))
            if top > 0:
                ax.set_ylim(top * 1e-9, top * 5)
            _mark_harmonics(ax, r.f_sync, r.settings.n_harmonics, 1.25 * cutoff)
            ax.axvline(r.settings.cutoff_hz, color='tab:red', lw=0.6, ls=':', zorder=1)
            ax.set_xlim(0, 1.25 * cutoff)
            ax.grid(True, lw=0.3, which='major')
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc='lower left', fontsize=7, ncols=2)
        sync = f'1x = {r.f_sync:.3f} Hz' if r.f_sync else 'no 1x'
        axes[0, j].set_title(f'{r.label}: {sync}; dotted red: {r.settings.cutoff_hz:g} Hz '
                             'cut-off', fontsize=9)
        axes[-1, j].set_xlabel('frequency (Hz)')
    # the limits of the loudest run per row, so a quiet run's floor cannot hide a loud run
    for i in range(len(rows)):
        tops = [ax.get_ylim()[1] for ax in axes[i]]
        for ax in axes[i]:
            ax.set_ylim(max(tops) * 2e-10, max(tops))
    save_png(fig, path)
    return True


def spectrogram_figure(runs: Sequence[RunAnalysis], path: Path) -> bool:
    """Spectrogram of the displacement (or acceleration) with the drive's 1x, 2x lines."""
    usable = [r for r in runs if r.spectrogram is not None]
    if not usable:
        return False
    fig = new_figure(6.5 * len(usable), 4.2)
    axes = fig.subplots(1, len(usable), squeeze=False)[0]
    for ax, r in zip(axes, usable):
        sg = r.spectrogram
        f, t, sxx = sg.f, sg.t, sg.S
        sel = f <= 1.25 * r.settings.cutoff_hz
        level = 10 * np.log10(np.maximum(sxx[sel], 1e-300))
        vmax = float(level.max())
        mesh = ax.pcolormesh(t, f[sel], level, shading='nearest', cmap='viridis',
                             vmin=vmax - 80, vmax=vmax, rasterized=True)
        fig.colorbar(mesh, ax=ax, label=f'{sg.label} PSD (dB re 1 {sg.unit}²/Hz)')
        if r.drive_speed is not None:
            td, wd = r.drive_speed
            for k, colour in ((1, 'tab:red'), (2, 'tab:orange')):
                ax.plot(td, k * np.abs(wd) / (2 * np.pi), color=colour, lw=1.0,
                        ls='-' if k == 1 else '--', label=f'{k}x drive speed')
            ax.legend(loc='upper left', fontsize=7)
        ax.set(ylim=(0, 1.25 * r.settings.cutoff_hz), xlabel='time from recording start (s)',
               ylabel='frequency (Hz)')
        ax.set_title(f'{r.label}: {sg.label}', fontsize=9)
    save_png(fig, path)
    return True


_FIGURES = (('orbit', orbit_figure), ('time_histories', time_history_figure),
            ('forces', forces_figure), ('psd', psd_figure),
            ('spectrogram', spectrogram_figure))

Draw = Callable[[Sequence[RunAnalysis], Path], bool]


def _draw(draw: Draw, runs: Sequence[RunAnalysis], target: Path) -> bool:
    if draw(runs, target):
        return True
    if target.exists():
        target.unlink()   # a stale figure from an earlier run would be misleading
    return False


def make_figures(out_dir: Path | str, runs: Sequence[RunAnalysis], *,
                 extra: Sequence[tuple[str, Draw]] = (), parallel: bool = False
                 ) -> dict[str, str]:
    """Draw every figure the runs have data for into ``out_dir``.

    ``extra``: more (key, draw) pairs, drawn after these (``draw(runs, path)`` returns
    whether it drew). ``parallel``: share the figures with a forked child
    (:func:`~drill_twin.analysis.split.split_run`: two cores; only where this is the
    process's only thread), otherwise one after the other; the same files either way.

    Returns
    -------
    dict of str to str
        Figure key -> file name (``orbit.png``, ``time_histories.png``, ``forces.png``,
        ``psd.png`` and, when a run's drive speed varies, ``spectrogram.png``), in that
        order.
    """
    out = Path(out_dir)
    figures = [*_FIGURES, *extra]
    # jobs at even positions go to the child: time histories and forces there, the orbit
    # and the PSD here (0.5-0.6 s each side on this machine), then alternately
    order = [1, 0, *range(2, len(figures))]
    jobs = [functools.partial(_draw, figures[k][1], runs, out / f'{figures[k][0]}.png')
            for k in order]
    drawn = dict(zip(order, split_run(jobs, parallel)))
    return {key: f'{key}.png' for k, (key, _) in enumerate(figures) if drawn[k]}

"""The report of one analysed run, or two side by side: ``summary.json`` (its schema
version and key-number table; fields in docs/summary-schema.md), ``report.md``, the
figures, and the terminal summary."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from drill_twin.analysis.estimation import estimation_figure, estimation_markdown
from drill_twin.analysis.figures import make_figures
from drill_twin.analysis.run import RunAnalysis
from drill_twin.errors import AnalysisError

#: Version of the ``summary.json`` schema, bumped when a key is removed or changes meaning.
SCHEMA_VERSION = 1
SCHEMA = f'drill_twin.analysis/{SCHEMA_VERSION}'

#: Rows of the key-number table: (label, unit, path into the run summary, scale). Without
#: displacement or acceleration (a torsional experiment) the torque rows come first.
KEY_ROWS: list[tuple[str, str, tuple[str, ...], float]] = [
    ('mean drive speed', 'rpm', ('drive', 'mean_rpm'), 1.0),
    ('drive speed std', 'rpm', ('drive', 'std_rpm'), 1.0),
    ('1x frequency', 'Hz', ('drive', 'sync_frequency_hz'), 1.0),
    ('analysis span', 's', ('window', 'analysis_duration_s'), 1.0),
    ('displacement x: dominant frequency', 'Hz',
     ('signals', 'disp_x', 'dominant_frequency_hz'), 1.0),
    ('displacement x: synchronous ratio', '-', ('signals', 'disp_x', 'synchronous_ratio'), 1.0),
    ('displacement y: synchronous ratio', '-', ('signals', 'disp_y', 'synchronous_ratio'), 1.0),
    ('acceleration x: dominant frequency', 'Hz',
     ('signals', 'accel_x', 'dominant_frequency_hz'), 1.0),
    ('acceleration x: synchronous ratio', '-',
     ('signals', 'accel_x', 'synchronous_ratio'), 1.0),
    ('acceleration x: RMS (mean removed)', 'm/s^2', ('signals', 'accel_x', 'std'), 1.0),
    ('orbit: mean radius', 'mm', ('orbit', 'mean_radius_m'), 1e3),
    ('orbit: radial spread', 'mm', ('orbit', 'radial_spread_m'), 1e3),
    ('orbit: mean radius / clearance', '-', ('orbit', 'mean_radius_over_clearance'), 1.0),
    ('orbit: aspect ratio', '-', ('orbit', 'aspect_ratio'), 1.0),
    ('orbit: whirl direction', '', ('orbit', 'whirl_direction'), 1.0),
    ('orbit: whirl frequency (orbit)', 'Hz', ('orbit', 'whirl_frequency_hz'), 1.0),
    ('orbit: strongest whirl line (spectrum of x+iy)', 'Hz',
     ('orbit', 'whirl_peak_frequency_hz'), 1.0),
    ('orbit: forward power fraction', '-', ('orbit', 'forward_power_fraction'), 1.0),
    ('orbit: contact fraction', '-', ('orbit', 'contact_fraction'), 1.0),
    ('integrated orbit: mean radius', 'mm', ('orbit_integrated', 'mean_radius_m'), 1e3),
    ('integrated orbit: radius error vs truth', '%',
     ('orbit_integrated', 'mean_radius_error'), 100.0),
    ('mud force: mean', 'N', ('forces', 'mud', 'mean_n'), 1.0),
    ('mud force: RMS', 'N', ('forces', 'mud', 'rms_n'), 1.0),
    ('mud force: std / mean', '-', ('forces', 'mud', 'variation'), 1.0),
    ('contact force: mean', 'N', ('forces', 'contact', 'mean_n'), 1.0),
    ('contact force: max', 'N', ('forces', 'contact', 'max_n'), 1.0),
    ('shaft torque: dominant frequency (stick-slip)', 'Hz',
     ('signals', 'torque', 'dominant_frequency_hz'), 1.0),
    ('shaft torque: mean', 'N*m', ('signals', 'torque', 'mean'), 1.0),
    ('shaft torque: RMS', 'N*m', ('signals', 'torque', 'rms'), 1.0),
]


def _value(run: dict, path: tuple[str, ...], scale: float) -> Any:
    v: Any = run
    for key in path:
        if not isinstance(v, dict) or key not in v:
            return None
        v = v[key]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return None if not math.isfinite(v) else v * scale
    return v


def comparison_table(runs: Sequence[dict]) -> list[dict[str, Any]]:
    """Key numbers of each run side by side (``ratio`` = last / first where numeric).

    ``runs`` are run entries of ``summary.json`` documents (:attr:`RunAnalysis.summary`,
    or loaded from files of any version of this schema): rows are looked up by key path
    and a missing key gives ``None``.
    """
    rows = []
    lateral = any(k in r.get('signals', {}) for r in runs for k in ('disp_x', 'accel_x'))
    order = KEY_ROWS if lateral else sorted(KEY_ROWS, key=lambda row: row[2][1] != 'torque')
    for label, unit, path, scale in order:
        values = [_value(r, path, scale) for r in runs]
        if all(v is None for v in values):
            continue
        ratio = None
        if (len(values) == 2 and all(isinstance(v, (int, float)) for v in values)
                and values[0] and unit not in ('%', 's')):
            ratio = values[1] / values[0]
        rows.append({'quantity': label, 'unit': unit, 'key': '.'.join(path),
                     'values': values, 'ratio': ratio})
    return rows


def json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars and arrays as Python types and NaN/inf as None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def build_summary(runs: Sequence[RunAnalysis], figures: Optional[dict[str, str]] = None
                  ) -> dict[str, Any]:
    """The ``summary.json`` document: schema, runs, comparison (two runs), figures; NaN
    and infinities as ``null`` (JSON has no NaN)."""
    doc: dict[str, Any] = {'schema': SCHEMA, 'generator': 'drill-twin analyze',
                           'runs': [r.summary for r in runs]}
    if len(runs) > 1:
        doc['comparison'] = comparison_table([r.summary for r in runs])
    doc['figures'] = dict(figures or {})
    return json_safe(doc)


def _fmt(v: Any) -> str:
    if v is None:
        return '-'
    if isinstance(v, (str, int)):
        return str(v)
    if v == 0:
        return '0'
    a = abs(v)
    if a >= 1e4 or a < 1e-3:
        return f'{v:.3e}'
    return f'{v:.4g}'


_FIGURE_TITLES = {
    'orbit': 'Whirl orbit (paper Fig. 5)',
    'time_histories': 'Time histories: acceleration, velocity, displacement, torque',
    'forces': 'Mud and contact forces (paper Fig. 6)',
    'psd': 'Power spectral density, 1x and harmonics marked (paper Figs. 7-8)',
    'spectrogram': 'Spectrogram (drive speed varies)',
    'estimation': 'Estimator: parameters over time, estimated over measured orbit',
}


def _ordinal(n: int) -> str:
    suffix = 'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')
    return f'{n}{suffix}'


def _markdown(doc: dict[str, Any]) -> str:
    runs = doc['runs']
    lines = ['# drill_twin analysis: ' + ' vs '.join(r['label'] for r in runs), '']
    lines += [f'**{line}**' if 'LOST' in line else line
              for line in filter(None, map(loss_line, runs))]
    lines += [''] if lines[-1] else []
    st = runs[0]['settings']
    filt, welch = st['filter'], st['psd']
    segment = (f'{welch["nperseg"]} samples at {_fmt(welch["fs_hz"])} Hz'
               if welch.get('nperseg') else 'segment x sample rate of each signal')
    accel = any('accel_x' in r['signals'] for r in runs)
    lines += ['## Processing', '',
              f'- Low-pass: {_ordinal(filt["order"])}-order Butterworth, '
              f'{filt["cutoff_hz"]:g} Hz cut-off, applied **zero-phase** '
              '(`scipy.signal.sosfiltfilt`, forward and backward: no delay, offline only; the '
              'effective magnitude is |H|^2, -6 dB at the cut-off).',
              f'- PSD: Welch, {welch["window"]} window, {welch["segment_s"]:g} s '
              f'segments ({segment}), {100 * welch["overlap"]:g} % overlap, '
              f'{welch["resolution_hz"]:g} Hz bins; 1x = mean drive speed / 2 pi, '
              'synchronous ratio = power within max(3 bins, 10 % of 1x) of 1x over the power '
              f'above {st["min_frequency_hz"]:g} Hz.',
              '- Displacement: ' + '; '.join(
                  f'{r["label"]}: {r["orbit"]["source"] if "orbit" in r else "none"}'
                  for r in runs) + '.' + (
                  ' Acceleration is integrated with a '
                  f'{st["integration"]["highpass_hz"]:g} Hz drift high-pass of order '
                  f'{st["integration"]["order"]} (applied once to velocity and displacement).'
                  if accel else '')]
    if any('orbit' in r or 'orbit_integrated' in r for r in runs):
        lines.append(f'- Clearance (stator circle in the orbit plot): '
                     f'{1e3 * st["clearance_m"]:.1f} mm.')
    lines.append('')
    lines += ['## Recordings', '']
    for r in runs:
        w = r['window']
        lines += [f'**{r["label"]}** -- `{r["recording"]["path"]}`: window {w["start_s"]:.2f}'
                  f'-{w["end_s"]:.2f} s, first {w["skip_s"]:.2f} s skipped as start-up '
                  f'transient ({w["skip_rule"]}); analysed {w["analysis_start_s"]:.2f}-'
                  f'{w["analysis_end_s"]:.2f} s.', '',
                  '| topic | type | samples | rate (Hz) | time | irregular |',
                  '|---|---|---:|---:|---|---|']
        for topic, t in r['recording']['topics'].items():
            flag = 'no'
            if t['irregular']:
                flag = f'yes ({t["n_gaps"]} gaps, max {t["max_gap_s"]:.3g} s)'
            lines.append(f'| {topic} | {t["type"]} | {t["count"]} | {_fmt(t["rate_hz"])} | '
                         f'{t["time_source"]} | {flag} |')
        if r['recording']['missing_topics']:
            lines += ['', 'Not in the window: ' + ', '.join(
                f'`{t}`' for t in r['recording']['missing_topics']) + '.']
        if r['recording'].get('other_topics'):
            lines += ['', 'Also in the file, not analysed: ' + ', '.join(
                f'`{t}`' for t in r['recording']['other_topics']) + '.']
        lines.append('')
    lines += ['## Key numbers', '']
    rows = doc.get('comparison') or comparison_table(runs)
    multi = len(runs) > 1
    heads = [r['label'] for r in runs] + ['ratio'] if multi else ['value']
    lines += ['| quantity | unit | ' + ' | '.join(heads) + ' |',
              '|---|---|' + '---:|' * len(heads)]
    for row in rows:
        cells = row['values'] + ([row['ratio']] if multi else [])
        lines.append(f'| {row["quantity"]} | {row["unit"]} | '
                     + ' | '.join(_fmt(v) for v in cells) + ' |')
    estimation = [line for r in runs for line in estimation_markdown(r)]
    if estimation:
        lines += ['', '## Estimated vs measured', ''] + estimation[:-1]
    lines += ['', '## Figures', '']
    for key, fname in doc.get('figures', {}).items():
        lines += [f'### {_FIGURE_TITLES.get(key, key)}', '', f'![{key}]({fname})', '']
    notes = [(r['label'], n) for r in runs for n in r['notes'] + r['warnings']]
    if notes:
        lines += ['## Notes', '']
        lines += [f'- {label}: {n}' for label, n in notes]
        lines.append('')
    return '\n'.join(lines)


def write_report(out_dir: os.PathLike | str, runs: Sequence[RunAnalysis], *,
                 figures: bool = True, parallel: bool = False) -> dict[str, Any]:
    """Write the figures, ``summary.json`` and ``report.md`` into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Output directory (created if needed; files in it are replaced).
    runs : sequence of RunAnalysis
        One run, or two to compare side by side (first = reference for ratios).
    figures : bool
        Draw the PNG figures (default True).
    parallel : bool
        Draw them on two cores, half in a forked child (default False: only where this
        is the process's only thread, e.g. not in a Dask worker).

    Returns
    -------
    dict
        The summary document as written, with ``files``: the paths written.

    Raises
    ------
    AnalysisError
        ``out_dir`` is not a directory or cannot be created; not one or two runs.
    """
    if not 1 <= len(runs) <= 2:
        raise AnalysisError(f'write_report takes one or two runs, got {len(runs)}')
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise AnalysisError(f'output {str(out)!r} exists and is not a directory')
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AnalysisError(f'cannot create output directory {str(out)!r}: '
                            f'{exc.strerror or exc}') from None
    figs = make_figures(out, runs, extra=(('estimation', estimation_figure),),
                        parallel=parallel) if figures else {}
    doc = build_summary(runs, figs)
    files = [str(out / f) for f in figs.values()]
    (out / 'summary.json').write_text(json.dumps(doc, indent=2) + '\n')
    (out / 'report.md').write_text(_markdown(doc))
    files += [str(out / 'summary.json'), str(out / 'report.md')]
    return {**doc, 'files': files}


def loss_line(run: dict[str, Any]) -> str:
    """'<label>: LOST n of m messages (topic: n, ...)' or '... 0 lost ...'; '' without a
    loss record (a recording from another recorder)."""
    loss = run.get('loss')
    if not loss:
        return ''
    lost = {t: v['lost'] for t, v in sorted(loss.items()) if v['lost']}
    total = sum(v['received'] + v['lost'] for v in loss.values())
    if not lost:
        return f'{run["label"]}: 0 messages lost (recorder sequence accounting, {total} published)'
    return (f'{run["label"]}: LOST {sum(lost.values())} of {total} messages published while '
            'recording (' + ', '.join(f'{t}: {n}' for t, n in lost.items()) + ')')


def format_text_summary(doc: dict[str, Any]) -> str:
    """A few lines of key numbers per run, for the terminal."""
    lines = []
    for r in doc['runs']:
        if loss_line(r):
            lines.append(loss_line(r))
        d, o, fo = r['drive'], r.get('orbit', {}), r.get('forces', {})
        disp = r['signals'].get('disp_x', {})
        lines.append(f'{r["label"]}: analysed {r["window"]["analysis_start_s"]:.1f}-'
                     f'{r["window"]["analysis_end_s"]:.1f} s (skipped '
                     f'{r["window"]["skip_s"]:.1f} s)')
        if d.get('mean_rpm') is not None:
            lines.append(f'  drive   {d["mean_rpm"]:.2f} rpm mean, '
                         f'{_fmt(d.get("std_rpm"))} rpm std, 1x = '
                         f'{_fmt(d.get("sync_frequency_hz"))} Hz')
        if disp:
            lines.append(f'  disp x  dominant {_fmt(disp.get("dominant_frequency_hz"))} Hz, '
                         f'synchronous ratio {_fmt(disp.get("synchronous_ratio"))}')
        if o:
            lines.append(f'  orbit   mean radius {1e3 * o["mean_radius_m"]:.2f} mm '
                         f'(clearance {1e3 * o["clearance_m"]:.1f} mm), spread '
                         f'{1e3 * o["radial_spread_m"]:.2f} mm, contact fraction '
                         f'{_fmt(o.get("contact_fraction"))}')
            lines.append(f'  whirl   {o["whirl_direction"]}, '
                         f'{_fmt(o.get("whirl_frequency_hz"))} Hz mean rate, strongest line '
                         f'{_fmt(o.get("whirl_peak_frequency_hz"))} Hz')
        oi = r.get('orbit_integrated')
        if oi and oi.get('mean_radius_error') is not None:
            lines.append(f'  accel   integrated orbit radius {1e3 * oi["mean_radius_m"]:.2f} mm '
                         f'({100 * oi["mean_radius_error"]:+.1f} % vs truth)')
        tq = r['signals'].get('torque')
        if tq:
            lines.append(f'  torque  dominant {_fmt(tq.get("dominant_frequency_hz"))} Hz, '
                         f'mean {_fmt(tq.get("mean"))} N*m, RMS {_fmt(tq.get("rms"))} N*m')
        if 'mud' in fo:
            lines.append(f'  mud     RMS {_fmt(fo["mud"]["rms_n"])} N, std/mean '
                         f'{_fmt(fo["mud"]["variation"])}')
    files = doc.get('files')
    if files:
        lines.append('wrote ' + ', '.join(os.path.basename(f) for f in files) + ' in '
                     + os.path.dirname(files[0]))
    return '\n'.join(lines)

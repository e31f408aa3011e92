"""Offline analysis of a recording, as in the paper, and the report it writes.

:func:`process` (or :func:`analyze` for just the numbers) takes a
:class:`~drill_twin.recording.dataset.Recording` and applies the paper's processing (DESIGN.md
section 6):

1. every signal is low-pass filtered with a 3rd-order Butterworth at 20 Hz, **zero phase**
   (:func:`~drill_twin.signals.dsp.zero_phase_lowpass`, ``sosfiltfilt``: offline only, no
   delay; the forward-backward magnitude is ``|H|**2``, -6 dB at the cut-off). Streams with
   gaps or jitter are first resampled uniformly (:meth:`Stream.uniform`);
2. the start-up transient is discarded (:func:`choose_skip`);
3. Welch PSD (Hann, 10 s segments, 50 % overlap: 0.1 Hz bins), dominant frequency, share of
   power at the synchronous frequency 1x = mean drive speed / 2 pi and at its harmonics,
   RMS;
4. orbit metrics of the rotor-centre displacement (:func:`~drill_twin.signals.orbit.orbit_metrics`)
   plus the signed whirl frequency from the two-sided spectrum of ``x + i y``, the
   contact fraction and the radius relative to the clearance.

Displacement comes from ``/rig/truth`` when the recording has it (simulation). Without
truth (a real measurement) it is integrated from ``/rig/accel``
(:func:`~drill_twin.signals.dsp.integrate_acceleration`, drift high-pass 0.3 Hz, order 3);
with both, the integrated one is reported beside the truth as a check of the method.

:func:`write_report` writes the figures (:mod:`drill_twin.analysis.figures`),
``summary.json`` and ``report.md`` for one run or two side by side.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
import json
import math
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from scipy import signal as sp_signal

from drill_twin.signals import dsp
from drill_twin.config import Config
from drill_twin.recording.dataset import Recording, Stream
from drill_twin.errors import AnalysisError
from drill_twin.signals.orbit import orbit_metrics

__all__ = ['AnalysisSettings', 'RunAnalysis', 'Series', 'analyze', 'process', 'choose_skip',
           'build_summary', 'comparison_table', 'write_report', 'format_text_summary',
           'SCHEMA']

SCHEMA = 'drill_twin.analysis/1'
TWO_PI = 2.0 * math.pi
RAD_S_TO_RPM = 30.0 / math.pi
#: Peaks below this frequency (Hz) are drift, not dynamics (also the floor of the ratios).
MIN_FREQ_HZ = 0.1


@dataclass(frozen=True)
class AnalysisSettings:
    """Everything the analysis can be told; validated on construction.

    Parameters
    ----------
    cutoff_hz : float
        Low-pass cut-off, Hz (paper: 20).
    order : int
        Butterworth order (paper: 3).
    skip_s : float or None
        Start-up transient to discard, s from the window start; None chooses it
        (:func:`choose_skip`).
    skip_fraction : float
        Automatic skip: at least this fraction of the window (default 0.25).
    settle_tolerance : float
        Automatic skip: the drive counts as settled once it stays within this fraction of
        its final speed (default 0.02).
    psd_segment_s : float
        Welch segment length, s (default 10 s: 0.1 Hz bins).
    psd_overlap : float
        Welch overlap as a fraction of the segment, [0, 1) (default 0.5).
    psd_window : str
        Welch window (default 'hann').
    integration_highpass_hz : float
        Drift high-pass of the acceleration integration, Hz (default 0.3, below 1x at
        50 rpm).
    integration_order : int
        Order of that high-pass (default 3: flatter in band than 2 and less sensitive
        to sensor noise below the corner).
    n_harmonics : int
        Harmonics of 1x reported and marked (default 3).
    clearance_m : float or None
        Radial clearance, m; None takes it from the default configuration (15 mm).
    contact_threshold_n : float
        Contact-force magnitude above which a sample counts as in contact, N.
    """

    cutoff_hz: float = 20.0
    order: int = 3
    skip_s: Optional[float] = None
    skip_fraction: float = 0.25
    settle_tolerance: float = 0.02
    psd_segment_s: float = 10.0
    psd_overlap: float = 0.5
    psd_window: str = 'hann'
    integration_highpass_hz: float = 0.3
    integration_order: int = 3
    n_harmonics: int = 3
    clearance_m: Optional[float] = None
    contact_threshold_n: float = 1e-6

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise AnalysisError(f'{key} = {getattr(self, key)!r} is out of range: '
                                    f'allowed range {allowed}')

        def pos(v: Any) -> bool:
            return isinstance(v, (int, float)) and math.isfinite(v) and v > 0

        need(pos(self.cutoff_hz), 'cutoff_hz', '(0, fs/2) Hz')
        need(isinstance(self.order, int) and 1 <= self.order <= dsp.MAX_ORDER, 'order',
             f'1..{dsp.MAX_ORDER}')
        need(self.skip_s is None or (isinstance(self.skip_s, (int, float))
                                     and math.isfinite(self.skip_s) and self.skip_s >= 0),
             'skip_s', '[0, window length) s')
        need(0.0 <= self.skip_fraction < 1.0, 'skip_fraction', '[0, 1)')
        need(0.0 < self.settle_tolerance < 1.0, 'settle_tolerance', '(0, 1)')
        need(pos(self.psd_segment_s), 'psd_segment_s', '(0, inf) s')
        need(0.0 <= self.psd_overlap < 1.0, 'psd_overlap', '[0, 1)')
        need(pos(self.integration_highpass_hz), 'integration_highpass_hz', '(0, fs/2) Hz')
        need(isinstance(self.integration_order, int) and 1 <= self.integration_order <= 10,
             'integration_order', '1..10')
        need(isinstance(self.n_harmonics, int) and 1 <= self.n_harmonics <= 10,
             'n_harmonics', '1..10')
        need(self.clearance_m is None or pos(self.clearance_m), 'clearance_m', '(0, inf) m')
        need(self.contact_threshold_n >= 0, 'contact_threshold_n', '[0, inf) N')

    @property
    def clearance(self) -> float:
        """Radial clearance in m (given, or that of the default configuration)."""
        return Config().clearance if self.clearance_m is None else float(self.clearance_m)


@dataclass
class Series:
    """One filtered signal over the whole window, with the analysis span marked.

    ``t_s`` in s from the recording start; ``y`` filtered (zero phase), in ``unit``;
    ``raw`` the unfiltered samples on the same grid; ``span`` the boolean mask of the
    analysis span.
    """

    name: str
    label: str
    unit: str
    source: str
    t_s: np.ndarray
    y: np.ndarray
    raw: np.ndarray
    span: np.ndarray
    fs: float
    filtered: bool = True

    @property
    def ys(self) -> np.ndarray:
        """Filtered samples in the analysis span."""
        return self.y[self.span]


@dataclass
class RunAnalysis:
    """What :func:`process` found: the JSON-able summary and the arrays the figures need."""

    label: str
    recording: Recording
    settings: AnalysisSettings
    summary: dict[str, Any]
    series: dict[str, Series] = field(default_factory=dict)
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    whirl_spectrum: Optional[tuple[np.ndarray, np.ndarray]] = None
    drive: Optional[tuple[np.ndarray, np.ndarray]] = None    # t_s, omega (rad/s)
    spectrogram: Optional[dict[str, Any]] = None
    f_sync: Optional[float] = None
    span_s: tuple[float, float] = (0.0, 0.0)

    @property
    def speed_varies(self) -> bool:
        """True when the drive speed changes within the window (steps, ramp)."""
        return bool(self.summary['drive'].get('speed_varies', False))


# --------------------------------------------------------------------------- drive

def _drive_speed(rec: Recording) -> Optional[tuple[np.ndarray, np.ndarray]]:
    ds = rec.get('/drive/state')
    if ds is None or 'omega' not in ds:
        return None
    ok = np.isfinite(ds['omega'])
    if not ok.any():
        return None
    return ds.t_s(rec.t0_ns)[ok], ds['omega'][ok]


def _settle_time(t: np.ndarray, w: np.ndarray, window: tuple[float, float],
                 tolerance: float) -> float:
    """First time (s) after which the speed stays within ``tolerance`` of its final value."""
    w0, w1 = window
    tail = w[t >= w1 - 0.25 * (w1 - w0)]
    final = float(np.median(tail if tail.size else w[-1:]))
    tol = max(tolerance * abs(final), 0.01)
    outside = np.flatnonzero(np.abs(w - final) > tol)
    if outside.size == 0:
        return float(t[0])
    if outside[-1] + 1 >= t.size:
        return float(t[-1])
    return float(t[outside[-1] + 1])


def _speed_varies(rec: Recording, t: Optional[np.ndarray], w: Optional[np.ndarray],
                  window: tuple[float, float]) -> bool:
    cmd = rec.get('/drive/command')
    if cmd is not None and np.unique(np.round(cmd['command'], 9)).size > 1:
        return True
    if t is None or w is None:
        return False
    half = w[t >= 0.5 * (window[0] + window[1])]
    if half.size < 2:
        return False
    spread = float(np.percentile(half, 95) - np.percentile(half, 5))
    return spread > max(0.05 * abs(float(np.mean(half))), 0.1)


def choose_skip(rec: Recording, settings: AnalysisSettings) -> tuple[float, str, float]:
    """Start-up transient to discard, s from the window start.

    Rule (when ``settings.skip_s`` is None): the larger of ``skip_fraction`` (25 %) of the
    window and the time the drive speed takes to settle (stay within
    ``settle_tolerance``, 2 %, of its median over the last quarter of the window), capped
    at half the window. The drive settles in about a second, but the rotor's lateral free
    whirl decays far more slowly (a 50 rpm orbit needs tens of seconds), hence the 25 %
    floor. When the speed changes within the window (several commands, or a spread of the
    drive speed over the second half of more than 5 %) only the 25 % rule applies and the
    spectrogram shows the whole window.

    Returns
    -------
    skip_s : float
        Seconds discarded from the window start.
    rule : str
        How it was chosen (for the report).
    settle_s : float
        When the drive settled, s from the recording start (NaN without /drive/state).
    """
    w0, w1 = rec.window_start_s, rec.window_end_s
    dur = w1 - w0
    drive = _drive_speed(rec)
    settle = math.nan
    if drive is not None:
        settle = _settle_time(drive[0], drive[1], (w0, w1), settings.settle_tolerance)
    if settings.skip_s is not None:
        skip, rule = float(settings.skip_s), 'given (--skip)'
    else:
        frac = settings.skip_fraction * dur
        varies = _speed_varies(rec, *(drive or (None, None)), (w0, w1))
        if drive is None or varies:
            skip = frac
            rule = (f'{100 * settings.skip_fraction:g} % of the window'
                    + (' (drive speed varies)' if varies else ' (no /drive/state)'))
        else:
            skip = min(max(frac, settle - w0), 0.5 * dur)
            rule = (f'max({100 * settings.skip_fraction:g} % of the window, drive settled '
                    f'within {100 * settings.settle_tolerance:g} % at {settle - w0:.2f} s), '
                    'at most half the window')
    if not 0 <= skip < dur:
        raise AnalysisError(f'skip of {skip:g} s leaves nothing of the {dur:g} s window '
                            f'({w0:g} s to {w1:g} s)')
    return skip, rule, settle


def _drive_summary(rec: Recording, drive: Optional[tuple[np.ndarray, np.ndarray]],
                   span: tuple[float, float], varies: bool, settle: float,
                   notes: list[str]) -> tuple[dict[str, Any], Optional[float]]:
    out: dict[str, Any] = {'source': None, 'speed_varies': varies,
                           'settle_time_s': settle}
    if drive is not None:
        t, w = drive
        sel = (t >= span[0]) & (t <= span[1])
        if sel.sum() >= 1:
            ws = w[sel]
            out.update(source='/drive/state', n_samples=int(ws.size))
            for key, value in (('mean', ws.mean()), ('std', ws.std()), ('min', ws.min()),
                               ('max', ws.max())):
                out[f'{key}_rad_s'] = float(value)
                out[f'{key}_rpm'] = float(value) * RAD_S_TO_RPM
    if out['source'] is None:
        cmd = rec.get('/drive/command')
        if cmd is not None:
            t = cmd.t_s(rec.t0_ns)
            value = float(cmd['command'][np.flatnonzero(t <= span[1])[-1]]
                          if np.any(t <= span[1]) else cmd['command'][0])
            out.update(source='/drive/command', mean_rad_s=value,
                       mean_rpm=value * RAD_S_TO_RPM)
            notes.append('no /drive/state: the 1x frequency is the commanded speed')
        else:
            notes.append('no /drive/state or /drive/command: no 1x frequency, no '
                         'synchronous ratios')
    mean = out.get('mean_rad_s')
    f_sync = abs(mean) / TWO_PI if mean is not None and abs(mean) > 1e-6 else None
    out['sync_frequency_hz'] = f_sync
    return out, f_sync


# --------------------------------------------------------------------------- signals

def _has_values(stream: Stream, name: str) -> bool:
    """True if column ``name`` holds at least one finite sample."""
    return bool(np.isfinite(np.asarray(stream[name], dtype=float)).any())


def _grid(stream: Stream, names: Sequence[str], t0_ns: int
          ) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    t_ns, cols = stream.uniform(names)
    fs = stream.fs
    for name, col in cols.items():
        bad = ~np.isfinite(col)
        if bad.all():
            raise AnalysisError(f'{stream.topic} column {name} has no finite sample')
        if bad.any():
            ok = ~bad
            cols[name] = np.interp(np.arange(col.size), np.flatnonzero(ok), col[ok])
    return (t_ns - t0_ns).astype(np.float64) * 1e-9, cols, fs


def _lowpass(block: np.ndarray, fs: float, settings: AnalysisSettings, what: str,
             notes: list[str]) -> tuple[np.ndarray, bool]:
    if settings.cutoff_hz >= fs / 2:
        notes.append(f'{what}: sampled at {fs:g} Hz, below twice the {settings.cutoff_hz:g} Hz '
                     'cut-off; left unfiltered')
        return block, False
    try:
        return dsp.zero_phase_lowpass(block, fs, settings.cutoff_hz, settings.order), True
    except AnalysisError as exc:
        notes.append(f'{what}: not filtered ({exc})')
        return block, False


def _chuck_to_stator(rec: Recording, t_s: np.ndarray, ax: np.ndarray, ay: np.ndarray,
                     notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Rotate chuck-frame readings into the stator frame by the rotor angle beta."""
    ds = rec.get('/drive/state')
    if ds is None or 'phi' not in ds:
        notes.append('/rig/accel is in the rotating chuck frame but there is no /drive/state '
                     'angle to rotate it by; analysed as if in the stator frame')
        return ax, ay
    beta = np.interp(t_s, ds.t_s(rec.t0_ns), np.unwrap(ds['phi']))
    rotor = rec.get('/rig/truth') or rec.get('/twin/state')
    if rotor is not None and 'twist' in rotor:
        beta = beta + np.interp(t_s, rotor.t_s(rec.t0_ns), rotor['twist'])
        how = f'drive angle + twist from {rotor.topic}'
    else:
        how = 'drive angle only (no twist measured)'
    notes.append(f'/rig/accel rotated from the chuck frame to the stator frame by {how}')
    cb, sb = np.cos(beta), np.sin(beta)
    return cb * ax - sb * ay, sb * ax + cb * ay


def _add_pair(out: dict[str, Series], names: tuple[str, str], labels: tuple[str, str],
              unit: str, source: str, t_s: np.ndarray, raw: np.ndarray,
              filt: np.ndarray, span: tuple[float, float], fs: float, filtered: bool) -> None:
    mask = (t_s >= span[0]) & (t_s <= span[1])
    for k in range(raw.shape[1]):
        out[names[k]] = Series(names[k], labels[k], unit, source, t_s, filt[:, k],
                               raw[:, k], mask, fs, filtered)


def _build_series(rec: Recording, settings: AnalysisSettings, span: tuple[float, float],
                  notes: list[str]) -> dict[str, Series]:
    out: dict[str, Series] = {}
    t0 = rec.t0_ns

    def pair(topic: str, cols: tuple[str, str], names: tuple[str, str],
             labels: tuple[str, str], unit: str) -> Optional[tuple]:
        stream = rec.get(topic)
        if stream is None or len(stream) < 16 or not all(c in stream for c in cols):
            return None
        if not all(_has_values(stream, c) for c in cols):
            # e.g. a measured /rig/truth (imported probe data) carries no contact force
            notes.append(f'{topic}: no {", ".join(cols)} values; not analysed')
            return None
        t_s, data, fs = _grid(stream, cols, t0)
        raw = np.column_stack([data[c] for c in cols])
        if topic == '/rig/accel' and stream.frame_id == 'chuck':
            raw = np.column_stack(_chuck_to_stator(rec, t_s, raw[:, 0], raw[:, 1], notes))
        filt, ok = _lowpass(raw, fs, settings, topic, notes)
        _add_pair(out, names, labels, unit, f'{topic} {cols[0]}, {cols[1]}', t_s, raw, filt,
                  span, fs, ok)
        return t_s, filt, fs, ok

    acc = pair('/rig/accel', ('ax', 'ay'), ('accel_x', 'accel_y'),
               ('acceleration x', 'acceleration y'), 'm/s^2')
    truth = pair('/rig/truth', ('x', 'y'), ('disp_x', 'disp_y'),
                 ('displacement x', 'displacement y'), 'm')
    if truth is not None:
        pair('/rig/truth', ('xd', 'yd'), ('vel_x', 'vel_y'), ('velocity x', 'velocity y'),
             'm/s')
    if acc is not None:
        t_s, a_filt, fs, ok = acc
        try:
            vel, disp = dsp.integrate_acceleration(
                a_filt, fs, highpass=settings.integration_highpass_hz,
                order=settings.integration_order)
        except AnalysisError as exc:
            notes.append(f'no displacement from /rig/accel: {exc}')
        else:
            src = (f'integrated from /rig/accel (drift high-pass '
                   f'{settings.integration_highpass_hz:g} Hz, order {settings.integration_order})')
            if truth is None:
                names_d, names_v, tag = ('disp_x', 'disp_y'), ('vel_x', 'vel_y'), ''
            else:
                names_d, names_v = ('disp_int_x', 'disp_int_y'), ('vel_int_x', 'vel_int_y')
                tag = ' (integrated)'
            _add_pair(out, names_d, (f'displacement x{tag}', f'displacement y{tag}'), 'm', src,
                      t_s, disp, disp, span, fs, ok)
            _add_pair(out, names_v, (f'velocity x{tag}', f'velocity y{tag}'), 'm/s', src,
                      t_s, vel, vel, span, fs, ok)
    for topic, col, name, label, unit in (
            ('/rig/torque', 'tz', 'torque', 'shaft torque (strain gauge)', 'N*m'),
            ('/drive/state', 'effort', 'drive_effort', 'drive reaction torque', 'N*m')):
        stream = rec.get(topic)
        if stream is None or len(stream) < 16 or col not in stream \
                or not _has_values(stream, col):
            continue
        t_s, data, fs = _grid(stream, (col,), t0)
        raw = data[col][:, None]
        filt, ok = _lowpass(raw, fs, settings, topic, notes)
        _add_pair(out, (name, ''), (label, ''), unit, f'{topic} {col}', t_s, raw, filt, span,
                  fs, ok)
    contact_src = '/twin/contact_force'
    if rec.get(contact_src) is None and rec.get('/rig/truth') is not None:
        contact_src = '/rig/truth'
    for topic, cols, name, label in (
            ('/twin/mud_force', ('fx', 'fy'), 'mud', 'mud force'),
            (contact_src, ('fx', 'fy') if contact_src != '/rig/truth'
             else ('contact_fx', 'contact_fy'), 'contact', 'contact force')):
        got = pair(topic, cols, (f'{name}_fx', f'{name}_fy'), (f'{label} x', f'{label} y'), 'N')
        if got is None:
            continue
        t_s, filt, fs, ok = got
        mag_f = np.hypot(filt[:, 0], filt[:, 1])[:, None]
        raw_c = np.column_stack([out[f'{name}_fx'].raw, out[f'{name}_fy'].raw])
        mag_r = np.hypot(raw_c[:, 0], raw_c[:, 1])[:, None]
        _add_pair(out, (f'{name}_force', ''), (f'{label} magnitude', ''), 'N',
                  f'|{topic} {cols[0]}, {cols[1]}|', t_s, mag_r, mag_f, span, fs, ok)
    pair('/twin/state', ('x', 'y'), ('twin_disp_x', 'twin_disp_y'),
         ('twin displacement x', 'twin displacement y'), 'm')
    pair('/twin/accel', ('ax', 'ay'), ('twin_accel_x', 'twin_accel_y'),
         ('twin acceleration x', 'twin acceleration y'), 'm/s^2')
    return out


def _spectrum(y: np.ndarray, fs: float, settings: AnalysisSettings
              ) -> tuple[np.ndarray, np.ndarray, int, int]:
    n = y.shape[0]
    nperseg = max(2, min(n, int(round(settings.psd_segment_s * fs))))
    noverlap = min(nperseg - 1, int(round(settings.psd_overlap * nperseg)))
    f, p = dsp.psd(y, fs, nperseg=nperseg, noverlap=noverlap, window=settings.psd_window)
    return f, p, nperseg, noverlap


def _signal_metrics(s: Series, f_sync: Optional[float], settings: AnalysisSettings
                    ) -> tuple[dict[str, Any], Optional[tuple[np.ndarray, np.ndarray]]]:
    y = s.ys
    out: dict[str, Any] = {'label': s.label, 'unit': s.unit, 'source': s.source,
                           'fs_hz': s.fs, 'n_samples': int(y.size), 'filtered': s.filtered}
    if y.size == 0:
        return out, None
    out.update(mean=float(y.mean()), std=float(y.std()), rms=float(np.sqrt(np.mean(y * y))),
               peak=float(np.max(np.abs(y))))
    try:
        f, p, nperseg, noverlap = _spectrum(y, s.fs, settings)
    except AnalysisError as exc:
        out['psd_error'] = str(exc)
        return out, None
    peaks = dsp.find_peaks_spectrum(f, p, n=3, min_freq=MIN_FREQ_HZ)
    dom = peaks[0][0] if peaks else math.nan
    out.update(nperseg=nperseg, noverlap=noverlap, resolution_hz=float(f[1] - f[0]),
               dominant_frequency_hz=dom,
               peaks=[{'frequency_hz': fp, 'psd': pp} for fp, pp in peaks])
    out['dominant_order'] = dom / f_sync if f_sync else None
    ratio, harmonics = math.nan, []
    if f_sync and MIN_FREQ_HZ < f_sync <= f[-1]:
        try:
            ratio = dsp.synchronous_ratio(f, p, f_sync, floor=MIN_FREQ_HZ)
            harmonics = dsp.harmonic_bands(f, p, f_sync, settings.n_harmonics,
                                           floor=MIN_FREQ_HZ)
        except AnalysisError:
            pass
    out['synchronous_ratio'] = ratio
    out['harmonic_shares'] = harmonics
    return out, (f, p)


# --------------------------------------------------------------------------- orbit

def _whirl_spectrum(x: np.ndarray, y: np.ndarray, fs: float, settings: AnalysisSettings
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided Welch PSD of ``z = x + i y`` (m**2/Hz), frequencies ascending.

    Positive frequencies are forward (counter-clockwise) whirl, negative backward.
    """
    z = x + 1j * y
    n = z.size
    nperseg = max(2, min(n, int(round(settings.psd_segment_s * fs))))
    noverlap = min(nperseg - 1, int(round(settings.psd_overlap * nperseg)))
    f, p = sp_signal.welch(z, fs=fs, window=settings.psd_window, nperseg=nperseg,
                           noverlap=noverlap, detrend='constant', return_onesided=False,
                           scaling='density')
    order = np.argsort(f)
    return f[order], p[order]


def _orbit(sx: Series, sy: Series, f_sync: Optional[float], settings: AnalysisSettings,
           contact: Optional[Series]) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]:
    x, y = sx.ys, sy.ys
    om = orbit_metrics(x, y, fs=sx.fs)
    clearance = settings.clearance
    f, p = _whirl_spectrum(x, y, sx.fs, settings)
    band = np.abs(f) > MIN_FREQ_HZ
    k = int(np.flatnonzero(band)[np.argmax(p[band])])
    fw = float(f[k])
    if 0 < k < f.size - 1 and p[k - 1] > 0 and p[k + 1] > 0:
        a, b, c = np.log(p[k - 1:k + 2])
        den = a - 2 * b + c
        if den < 0:
            fw += 0.5 * (a - c) / den * float(f[k + 1] - f[k])
    df = float(f[1] - f[0])
    fwd = float(p[f > MIN_FREQ_HZ].sum() * df)
    bwd = float(p[f < -MIN_FREQ_HZ].sum() * df)
    om.update(source=sx.source, clearance_m=clearance,
              mean_radius_over_clearance=om['mean_radius_m'] / clearance,
              beyond_clearance_fraction=float(np.mean(np.hypot(x, y) > clearance)),
              whirl_peak_frequency_hz=fw,
              forward_power_fraction=fwd / (fwd + bwd) if fwd + bwd > 0 else math.nan,
              whirl_order=abs(fw) / f_sync if f_sync else None)
    if contact is not None:
        c = contact.raw[contact.span]
        om['contact_fraction'] = float(np.mean(c > settings.contact_threshold_n))
        om['contact_source'] = contact.source
    return om, (f, p)


# --------------------------------------------------------------------------- driver

def _settings_summary(settings: AnalysisSettings, series: dict[str, Series]) -> dict:
    fs_main = next((series[k].fs for k in ('disp_x', 'accel_x') if k in series), None)
    nperseg = None if fs_main is None else int(round(settings.psd_segment_s * fs_main))
    return {
        'filter': {'type': 'butterworth', 'btype': 'lowpass', 'order': settings.order,
                   'cutoff_hz': settings.cutoff_hz, 'zero_phase': True,
                   'implementation': 'scipy.signal.sosfiltfilt (forward and backward: no '
                   'delay, offline only; magnitude |H|^2, -6 dB at the cut-off)'},
        'psd': {'method': 'welch', 'window': settings.psd_window,
                'segment_s': settings.psd_segment_s, 'overlap': settings.psd_overlap,
                'nperseg': nperseg,
                'noverlap': None if nperseg is None else int(round(settings.psd_overlap
                                                                   * nperseg)),
                'fs_hz': fs_main, 'detrend': 'constant', 'scaling': 'density',
                'resolution_hz': 1.0 / settings.psd_segment_s,
                'note': 'per signal: nperseg = segment_s * fs, shortened to the span if '
                'shorter'},
        'integration': {'highpass_hz': settings.integration_highpass_hz,
                        'order': settings.integration_order,
                        'method': 'drill_twin.signals.dsp.integrate_acceleration (trapezoid, '
                        'detrend, zero-phase DCT high-pass) on the filtered acceleration'},
        'n_harmonics': settings.n_harmonics, 'min_frequency_hz': MIN_FREQ_HZ,
        'clearance_m': settings.clearance,
        'contact_threshold_n': settings.contact_threshold_n,
        'parameters': asdict(settings),
    }


def _default_label(rec: Recording, drive: dict[str, Any]) -> str:
    name = os.path.basename(rec.path)
    rpm = drive.get('mean_rpm')
    if rpm is None:
        return name
    return f'{name} ({rpm:.0f} rpm{", varying" if drive.get("speed_varies") else ""})'


def process(recording: Recording, settings: Optional[AnalysisSettings] = None, *,
            label: Optional[str] = None) -> RunAnalysis:
    """Analyse a loaded recording; see the module docstring for the steps.

    Parameters
    ----------
    recording : Recording
        From :func:`~drill_twin.recording.dataset.load_recording`.
    settings : AnalysisSettings, optional
        Defaults: the paper's processing.
    label : str, optional
        Name of the run in figures and tables (default: file name and mean speed).

    Returns
    -------
    RunAnalysis
        ``summary`` is the JSON-able result (see :func:`analyze`).

    Raises
    ------
    AnalysisError
        Nothing left after the skip, or no signal that can be analysed.
    """
    settings = settings or AnalysisSettings()
    rec = recording
    notes: list[str] = []
    skip, rule, settle = choose_skip(rec, settings)
    span = (rec.window_start_s + skip, rec.window_end_s)
    drive_arr = _drive_speed(rec)
    varies = _speed_varies(rec, *(drive_arr or (None, None)),
                           (rec.window_start_s, rec.window_end_s))
    drive, f_sync = _drive_summary(rec, drive_arr, span, varies, settle, notes)
    rates = [s.rate_hz for s in rec.streams.values() if s.rate_hz]
    if rates and settings.cutoff_hz >= max(rates) / 2:
        raise AnalysisError(f'cutoff = {settings.cutoff_hz:g} Hz is out of range: allowed '
                            f'0 < cutoff < fs/2 = {max(rates) / 2:g} Hz (fastest stream of '
                            f'{rec.path} at {max(rates):g} Hz)')
    series = _build_series(rec, settings, span, notes)
    if not series:
        counts = ', '.join(f'{t}: {len(s)}' for t, s in rec.streams.items()) or 'none'
        raise AnalysisError(f'{rec.path}: nothing to analyse in the window '
                            f'{rec.window_start_s:g}-{rec.window_end_s:g} s: a signal needs '
                            f'at least 16 samples (samples per topic: {counts})')
    signals: dict[str, Any] = {}
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, s in series.items():
        metrics, spec = _signal_metrics(s, f_sync, settings)
        signals[name] = metrics
        if spec is not None:
            spectra[name] = spec
    if not spectra:
        raise AnalysisError(f'{rec.path}: the analysis span {span[0]:g}-{span[1]:g} s is too '
                            f'short for a spectrum of any signal')
    contact = series.get('contact_force')
    summary: dict[str, Any] = {}
    whirl = None
    for key, (nx, ny) in (('orbit', ('disp_x', 'disp_y')),
                          ('orbit_integrated', ('disp_int_x', 'disp_int_y')),
                          ('orbit_twin', ('twin_disp_x', 'twin_disp_y'))):
        if nx in series and series[nx].ys.size >= 16:
            om, ws = _orbit(series[nx], series[ny], f_sync, settings, contact)
            summary[key] = om
            if key == 'orbit':
                whirl = ws
    if 'orbit' in summary and 'orbit_integrated' in summary:
        truth_r = summary['orbit']['mean_radius_m']
        summary['orbit_integrated']['mean_radius_error'] = (
            summary['orbit_integrated']['mean_radius_m'] / truth_r - 1.0 if truth_r else None)
    forces: dict[str, Any] = {}
    for name in ('mud', 'contact'):
        s = series.get(f'{name}_force')
        if s is not None and s.ys.size:
            m = s.ys
            forces[name] = {'mean_n': float(m.mean()), 'rms_n': float(np.sqrt(np.mean(m * m))),
                            'std_n': float(m.std()), 'max_n': float(m.max()),
                            'variation': float(m.std() / m.mean()) if m.mean() > 0 else None,
                            'source': s.source}
    dur = rec.window_duration_s
    summary = {
        'label': label or _default_label(rec, drive),
        'recording': rec.describe(),
        'window': {'start_s': rec.window_start_s, 'end_s': rec.window_end_s,
                   'duration_s': dur, 'skip_s': skip, 'skip_rule': rule,
                   'analysis_start_s': span[0], 'analysis_end_s': span[1],
                   'analysis_duration_s': span[1] - span[0]},
        'settings': _settings_summary(settings, series),
        'drive': drive,
        'signals': signals,
        **summary,
        'forces': forces,
        'notes': notes,
        'warnings': list(rec.warnings),
    }
    run = RunAnalysis(summary['label'], rec, settings, summary, series, spectra, whirl,
                      drive_arr, None, f_sync, span)
    if varies:
        run.spectrogram = _spectrogram(series, rec)
    return run


def _spectrogram(series: dict[str, Series], rec: Recording) -> Optional[dict[str, Any]]:
    name = next((k for k in ('disp_x', 'accel_x', 'twin_disp_x') if k in series), None)
    if name is None:
        return None
    s = series[name]
    try:
        f, t, sxx = dsp.spectrogram(s.y, s.fs)
    except AnalysisError:
        return None
    return {'name': name, 'label': s.label, 'unit': s.unit, 'f': f,
            't': t + float(s.t_s[0]), 'S': sxx}


def analyze(recording: Recording, settings: Optional[AnalysisSettings] = None) -> dict:
    """The analysis of one recording as a JSON-able dict.

    Keys: ``label``; ``recording`` (path, topics with counts, rates, time source and
    irregularity flags, missing topics); ``window`` (start, end, skip and its rule, the
    analysis span; s from the recording start); ``settings`` (filter order and cut-off,
    zero phase; PSD method, window, nperseg, noverlap; integration; clearance);
    ``drive`` (mean, std, min, max in rad/s and rpm, ``sync_frequency_hz`` = 1x,
    ``speed_varies``, ``settle_time_s``); ``signals`` (per signal: ``unit``, ``source``,
    ``fs_hz``, ``mean``, ``std``, ``rms``, ``peak``, ``dominant_frequency_hz``,
    ``dominant_order``, ``synchronous_ratio``, ``harmonic_shares``, ``peaks``,
    ``nperseg``...); ``orbit`` (``orbit_metrics`` keys -- ``mean_radius_m``,
    ``radial_spread_m``, ``aspect_ratio``, ``whirl_direction``, ``whirl_frequency_hz``...
    -- plus ``whirl_peak_frequency_hz`` (strongest line of the two-sided spectrum of
    x + iy, signed: + forward),
    ``forward_power_fraction``, ``clearance_m``, ``mean_radius_over_clearance``,
    ``contact_fraction``); ``orbit_integrated`` (from the accelerometer, with
    ``mean_radius_error`` against the truth) and ``orbit_twin`` when available;
    ``forces`` (mud and contact force magnitude: mean, rms, std, max, variation = std /
    mean, N); ``notes`` and ``warnings``. Units are SI unless the key says otherwise.
    """
    return process(recording, settings).summary


# --------------------------------------------------------------------------- outputs

#: Rows of the key-number table: (label, unit, path into the run summary, scale).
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
    ('shaft torque: mean', 'N*m', ('signals', 'torque', 'mean'), 1.0),
    ('shaft torque: RMS', 'N*m', ('signals', 'torque', 'rms'), 1.0),
]


def _lookup(d: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _value(run: dict, path: tuple[str, ...], scale: float) -> Any:
    v = _lookup(run, path)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return None if not math.isfinite(v) else v * scale
    return v


def comparison_table(runs: Sequence[dict]) -> list[dict[str, Any]]:
    """Key numbers of each run side by side (``ratio`` = last / first where numeric)."""
    rows = []
    for label, unit, path, scale in KEY_ROWS:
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


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    return value


def build_summary(runs: Sequence[RunAnalysis], figures: Optional[dict[str, str]] = None
                  ) -> dict[str, Any]:
    """The ``summary.json`` document: schema, runs, comparison (two runs), figures.

    NaN and infinities become ``null`` (JSON has no NaN).
    """
    doc: dict[str, Any] = {'schema': SCHEMA, 'generator': 'drill-twin analyze',
                           'runs': [r.summary for r in runs]}
    if len(runs) > 1:
        doc['comparison'] = comparison_table([r.summary for r in runs])
    doc['figures'] = dict(figures or {})
    return _json_safe(doc)


def _fmt(v: Any) -> str:
    if v is None:
        return '-'
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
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
}


def _ordinal(n: int) -> str:
    suffix = 'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')
    return f'{n}{suffix}'


def _markdown(doc: dict[str, Any]) -> str:
    runs = doc['runs']
    lines = ['# drill_twin analysis: ' + ' vs '.join(r['label'] for r in runs), '']
    first = runs[0]
    st = first['settings']
    filt = st['filter']
    lines += ['## Processing', '',
              f'- Low-pass: {_ordinal(filt["order"])}-order Butterworth, '
              f'{filt["cutoff_hz"]:g} Hz cut-off, applied **zero-phase** '
              '(`scipy.signal.sosfiltfilt`, forward and backward: no delay, offline only; the '
              'effective magnitude is |H|^2, -6 dB at the cut-off).',
              f'- PSD: Welch, {st["psd"]["window"]} window, {st["psd"]["segment_s"]:g} s '
              f'segments ({st["psd"]["nperseg"]} samples at {_fmt(st["psd"]["fs_hz"])} Hz), '
              f'{100 * st["psd"]["overlap"]:g} % overlap, {st["psd"]["resolution_hz"]:g} Hz '
              'bins; 1x = mean drive speed / 2 pi, synchronous ratio = power within '
              'max(3 bins, 10 % of 1x) of 1x over the power above '
              f'{st["min_frequency_hz"]:g} Hz.',
              '- Displacement: ' + '; '.join(
                  f'{r["label"]}: {r["orbit"]["source"] if "orbit" in r else "none"}'
                  for r in runs) + '. Acceleration is integrated with a '
              f'{st["integration"]["highpass_hz"]:g} Hz drift high-pass of order '
              f'{st["integration"]["order"]} (applied once to velocity and displacement).',
              f'- Clearance (stator circle in the orbit plot): '
              f'{1e3 * st["clearance_m"]:.1f} mm.', '']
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
            lines.append('')
            lines.append('Not in the window: ' + ', '.join(
                f'`{t}`' for t in r['recording']['missing_topics']) + '.')
        lines.append('')
    lines += ['## Key numbers', '']
    rows = doc.get('comparison') or comparison_table(runs)
    if len(runs) > 1:
        lines += ['| quantity | unit | ' + ' | '.join(r['label'] for r in runs) + ' | ratio |',
                  '|---|---|' + '---:|' * len(runs) + '---:|']
        for row in rows:
            lines.append(f'| {row["quantity"]} | {row["unit"]} | '
                         + ' | '.join(_fmt(v) for v in row['values'])
                         + f' | {_fmt(row["ratio"])} |')
    else:
        lines += ['| quantity | unit | value |', '|---|---|---:|']
        for row in rows:
            lines.append(f'| {row["quantity"]} | {row["unit"]} | {_fmt(row["values"][0])} |')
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
                 figures: bool = True) -> dict[str, Any]:
    """Write the figures, ``summary.json`` and ``report.md`` into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Output directory (created if needed; files in it are replaced).
    runs : sequence of RunAnalysis
        One run, or two to compare side by side (first = reference for ratios).
    figures : bool
        Draw the PNG figures (default True).

    Returns
    -------
    dict
        The summary document (as written to ``summary.json``) with ``files``: the paths
        written.

    Raises
    ------
    AnalysisError
        ``out_dir`` exists and is not a directory, or cannot be created; no or more than
        two runs.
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
    figs: dict[str, str] = {}
    if figures:
        from drill_twin.analysis.figures import make_figures
        figs = make_figures(out, runs)
    doc = build_summary(runs, figs)
    files = [str(out / f) for f in figs.values()]
    (out / 'summary.json').write_text(json.dumps(doc, indent=2) + '\n')
    (out / 'report.md').write_text(_markdown(doc))
    files += [str(out / 'summary.json'), str(out / 'report.md')]
    return {**doc, 'files': files}


def format_text_summary(doc: dict[str, Any]) -> str:
    """A few lines of key numbers per run, for the terminal."""
    lines = []
    for r in doc['runs']:
        d, o, fo = r['drive'], r.get('orbit', {}), r.get('forces', {})
        sig = r['signals']
        disp = sig.get('disp_x', {})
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
        if 'mud' in fo:
            lines.append(f'  mud     RMS {_fmt(fo["mud"]["rms_n"])} N, std/mean '
                         f'{_fmt(fo["mud"]["variation"])}')
    files = doc.get('files')
    if files:
        lines.append('wrote ' + ', '.join(os.path.basename(f) for f in files) + ' in '
                     + os.path.dirname(files[0]))
    return '\n'.join(lines)

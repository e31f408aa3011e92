"""The paper's offline processing of a recording (docs/design.md, Analysis).

:func:`process`: zero-phase low-pass of every signal, start-up skip (:func:`choose_skip`),
Welch PSDs with the shared metrics, orbit and whirl metrics against the clearance, force
statistics. Displacement is ``/rig/truth`` when recorded, else integrated from
``/rig/accel``; with both, the integrated orbit is reported beside the truth as a check.
"""
from __future__ import annotations

from dataclasses import asdict, replace
import math
import os
from typing import Any, Optional

import numpy as np

from drill_twin.analysis.estimation import estimation_summary
from drill_twin.analysis.run import (AnalysisSettings, DriveSummary, ForceSummary,
                                     OrbitSummary, RunAnalysis, Series, SignalSummary,
                                     Spectrogram, WindowSummary)
from drill_twin.analysis.series import build_series
from drill_twin.errors import AnalysisError
from drill_twin.recording.dataset import Recording
from drill_twin.signals.metrics import (signal_stats, spectrum_metrics, sync_frequency,
                                        whirl_metrics)
from drill_twin.signals.orbit import orbit_metrics
from drill_twin.signals.spectra import (LOW_FREQUENCY_FLOOR_HZ, psd, spectrogram,
                                        welch_segments, whirl_psd)

#: Orbits analysed: summary key -> (x, y) series.
ORBITS = (('orbit', ('disp_x', 'disp_y')), ('orbit_integrated', ('disp_int_x', 'disp_int_y')),
          ('orbit_twin', ('twin_disp_x', 'twin_disp_y')))


def drive_speed(rec: Recording) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Finite ``/drive/state`` speed samples: (t in s from the recording start, rad/s)."""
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


def speed_varies(rec: Recording, t: Optional[np.ndarray], w: Optional[np.ndarray],
                 window: tuple[float, float]) -> bool:
    """True when several speeds are commanded or the speed spreads over the window's
    second half (95th - 5th percentile above 5 % of its mean, at least 0.1 rad/s)."""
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


def choose_skip(rec: Recording, settings: AnalysisSettings,
                drive: Optional[tuple[np.ndarray, np.ndarray]], varies: bool
                ) -> tuple[float, str, float]:
    """Start-up transient to discard, s from the window start.

    Rule (when ``settings.skip_s`` is None): the larger of ``skip_fraction`` (25 %) of the
    window and the time the drive speed takes to settle (stay within
    ``settle_tolerance``, 2 %, of its median over the last quarter of the window), capped
    at half the window (the rotor's free whirl decays far more slowly than the drive
    settles, hence the 25 % floor). When the speed ``varies`` (:func:`speed_varies`) only
    the 25 % rule applies. ``drive`` is :func:`drive_speed`.

    Returns
    -------
    skip_s, rule, settle_s : float, str, float
        Seconds discarded from the window start; how (for the report); when the drive
        settled, s from the recording start (NaN without /drive/state).
    """
    w0, w1 = rec.window_start_s, rec.window_end_s
    dur = w1 - w0
    settle = math.nan
    if drive is not None:
        settle = _settle_time(drive[0], drive[1], (w0, w1), settings.settle_tolerance)
    if settings.skip_s is not None:
        skip, rule = float(settings.skip_s), 'given (--skip)'
    else:
        frac = settings.skip_fraction * dur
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


def drive_summary(rec: Recording, drive: Optional[tuple[np.ndarray, np.ndarray]],
                  span: tuple[float, float], varies: bool, settle: float,
                  notes: list[str]) -> DriveSummary:
    """Drive speed over the analysis ``span`` (s): ``/drive/state`` statistics, else the
    command in force at the span end, else nothing (a note says which)."""
    if drive is not None:
        t, w = drive
        ws = w[(t >= span[0]) & (t <= span[1])]
        if ws.size >= 1:
            mean = float(ws.mean())
            return DriveSummary('/drive/state', varies, settle, int(ws.size), mean,
                                float(ws.std()), float(ws.min()), float(ws.max()),
                                sync_frequency(mean))
    cmd = rec.get('/drive/command')
    if cmd is None:
        notes.append('no /drive/state or /drive/command: no 1x frequency, no '
                     'synchronous ratios')
        return DriveSummary(None, varies, settle)
    t = cmd.t_s(rec.t0_ns)
    value = float(cmd['command'][np.flatnonzero(t <= span[1])[-1]]
                  if np.any(t <= span[1]) else cmd['command'][0])
    notes.append('no /drive/state: the 1x frequency is the commanded speed')
    return DriveSummary('/drive/command', varies, settle, mean_rad_s=value,
                        sync_frequency_hz=sync_frequency(value))


def _signal_summary(s: Series, f_sync: Optional[float], settings: AnalysisSettings
                    ) -> tuple[SignalSummary, Optional[tuple[np.ndarray, np.ndarray]]]:
    y = s.ys
    head = dict(label=s.label, unit=s.unit, source=s.source, fs_hz=s.fs,
                n_samples=int(y.size), filtered=s.filtered)
    if y.size == 0:
        return SignalSummary(**head), None
    stats = signal_stats(y)
    nperseg, noverlap = welch_segments(s.fs, y.shape[0], settings.psd_segment_s,
                                       settings.psd_overlap)
    try:
        f, p = psd(y, s.fs, nperseg=nperseg, noverlap=noverlap, window=settings.psd_window)
    except AnalysisError as exc:
        return SignalSummary(**head, stats=stats, psd_error=str(exc)), None
    sm = spectrum_metrics(f, p, f_sync, n_peaks=3, n_harmonics=settings.n_harmonics)
    order = sm.dominant_frequency_hz / f_sync if f_sync else None
    return SignalSummary(**head, stats=stats, nperseg=nperseg, noverlap=noverlap,
                         spectrum=sm, dominant_order=order), (f, p)


def _orbit(sx: Series, sy: Series, f_sync: Optional[float], settings: AnalysisSettings,
           contact: Optional[Series]) -> tuple[OrbitSummary, tuple[np.ndarray, np.ndarray]]:
    x, y = sx.ys, sy.ys
    nperseg, noverlap = welch_segments(sx.fs, x.size, settings.psd_segment_s,
                                       settings.psd_overlap)
    f, p = whirl_psd(x, y, sx.fs, nperseg=nperseg, noverlap=noverlap,
                     window=settings.psd_window)
    whirl = whirl_metrics(f, p)
    clearance = settings.clearance
    contact_fraction = contact_source = None
    if contact is not None:
        c = contact.raw[contact.span]
        contact_fraction = float(np.mean(c > settings.contact_threshold_n))
        contact_source = contact.source
    return OrbitSummary(
        orbit_metrics(x, y, fs=sx.fs), whirl, sx.source, clearance,
        float(np.mean(np.hypot(x, y) > clearance)),
        abs(whirl.peak_frequency_hz) / f_sync if f_sync else None,
        contact_fraction, contact_source), (f, p)


def processing_record(settings: AnalysisSettings, series: dict[str, Series]) -> dict[str, Any]:
    """The ``settings`` entry of a run in ``summary.json``."""
    fs_main = next((series[k].fs for k in ('disp_x', 'accel_x', 'torque') if k in series),
                   next((s.fs for s in series.values()), None))
    nperseg = noverlap = None
    if fs_main is not None:
        nperseg, noverlap = welch_segments(fs_main, None, settings.psd_segment_s,
                                           settings.psd_overlap)
    return {
        'filter': {'type': 'butterworth', 'btype': 'lowpass', 'order': settings.order,
                   'cutoff_hz': settings.cutoff_hz, 'zero_phase': True,
                   'implementation': 'scipy.signal.sosfiltfilt (forward and backward: no '
                   'delay, offline only; magnitude |H|^2, -6 dB at the cut-off)'},
        'psd': {'method': 'welch', 'window': settings.psd_window,
                'segment_s': settings.psd_segment_s, 'overlap': settings.psd_overlap,
                'nperseg': nperseg, 'noverlap': noverlap,
                'fs_hz': fs_main, 'detrend': 'constant', 'scaling': 'density',
                'resolution_hz': 1.0 / settings.psd_segment_s,
                'note': 'per signal: nperseg = segment_s * fs, shortened to the span if '
                'shorter'},
        'integration': {'highpass_hz': settings.integration_highpass_hz,
                        'order': settings.integration_order,
                        'method': 'drill_twin.signals.dsp.integrate_acceleration (trapezoid, '
                        'detrend, zero-phase DCT high-pass) on the filtered acceleration'},
        'n_harmonics': settings.n_harmonics, 'min_frequency_hz': LOW_FREQUENCY_FLOOR_HZ,
        'clearance_m': settings.clearance,
        'contact_threshold_n': settings.contact_threshold_n,
        'parameters': asdict(settings),
    }


def compare_integrated_orbit(orbits: dict[str, Any]) -> None:
    """With both the measured orbit (truth) and the accelerometer-integrated one, mark the
    integrated one compared and give its mean-radius error against the truth (in place)."""
    if 'orbit' in orbits and 'orbit_integrated' in orbits:
        truth_r = orbits['orbit'].metrics.mean_radius_m
        oi = orbits['orbit_integrated']
        orbits['orbit_integrated'] = replace(
            oi, compared_to_truth=True,
            mean_radius_error=oi.metrics.mean_radius_m / truth_r - 1.0 if truth_r else None)


def default_label(rec: Recording, drive: DriveSummary) -> str:
    name, rpm = os.path.basename(rec.path), drive.mean_rpm
    if rpm is None:
        return name
    return f'{name} ({rpm:.0f} rpm{", varying" if drive.speed_varies else ""})'


def _forces(series: dict[str, Series]) -> dict[str, ForceSummary]:
    forces = {}
    for name in ('mud', 'contact'):
        s = series.get(f'{name}_force')
        if s is not None and s.ys.size:
            st = signal_stats(s.ys)          # a magnitude: peak is the maximum
            forces[name] = ForceSummary(st.mean, st.rms, st.std, st.peak,
                                        st.std / st.mean if st.mean > 0 else None, s.source)
    return forces


def _spectrogram(series: dict[str, Series]) -> Optional[Spectrogram]:
    name = next((k for k in ('disp_x', 'accel_x', 'twin_disp_x') if k in series), None)
    if name is None:
        return None
    s = series[name]
    try:
        f, t, sxx = spectrogram(s.y, s.fs)
    except AnalysisError:
        return None
    return Spectrogram(name, s.label, s.unit, f, t + float(s.t_s[0]), sxx)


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
        Typed results; ``summary`` is the JSON-able entry (docs/summary-schema.md).

    Raises
    ------
    AnalysisError
        Nothing left after the skip, or no signal that can be analysed.
    """
    settings = settings or AnalysisSettings()
    rec = recording
    notes: list[str] = []
    drive_arr = drive_speed(rec)
    varies = speed_varies(rec, *(drive_arr or (None, None)),
                          (rec.window_start_s, rec.window_end_s))
    skip, rule, settle = choose_skip(rec, settings, drive_arr, varies)
    span = (rec.window_start_s + skip, rec.window_end_s)
    drive = drive_summary(rec, drive_arr, span, varies, settle, notes)
    f_sync = drive.sync_frequency_hz
    rates = [s.rate_hz for s in rec.streams.values() if s.rate_hz]
    if rates and settings.cutoff_hz >= max(rates) / 2:
        raise AnalysisError(f'cutoff = {settings.cutoff_hz:g} Hz is out of range: allowed '
                            f'0 < cutoff < fs/2 = {max(rates) / 2:g} Hz (fastest stream of '
                            f'{rec.path} at {max(rates):g} Hz)')
    series = build_series(rec, settings, span, notes)
    if not series:
        counts = ', '.join(f'{t}: {len(s)}' for t, s in rec.streams.items()) or 'none'
        raise AnalysisError(f'{rec.path}: nothing to analyse in the window '
                            f'{rec.window_start_s:g}-{rec.window_end_s:g} s: a signal needs '
                            f'at least 16 samples (samples per topic: {counts})')
    signals: dict[str, SignalSummary] = {}
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, s in series.items():
        signals[name], spec = _signal_summary(s, f_sync, settings)
        if spec is not None:
            spectra[name] = spec
    if not spectra:
        raise AnalysisError(f'{rec.path}: the analysis span {span[0]:g}-{span[1]:g} s is too '
                            f'short for a spectrum of any signal')
    orbits: dict[str, OrbitSummary] = {}
    whirl = None
    for key, (nx, ny) in ORBITS:
        if nx in series and series[nx].ys.size >= 16:
            orbits[key], ws = _orbit(series[nx], series[ny], f_sync, settings,
                                     series.get('contact_force'))
            if key == 'orbit':
                whirl = ws
    compare_integrated_orbit(orbits)
    window = WindowSummary(rec.window_start_s, rec.window_end_s, rec.window_duration_s, skip,
                           rule, span[0], span[1], span[1] - span[0])
    return RunAnalysis(label or default_label(rec, drive), rec, settings, window, drive,
                       signals, orbits, _forces(series), processing_record(settings, series),
                       notes, series, spectra, whirl, drive_arr,
                       _spectrogram(series) if varies else None, f_sync, span,
                       estimation_summary(rec, series, span))


def analyze(recording: Recording, settings: Optional[AnalysisSettings] = None
            ) -> dict[str, Any]:
    """The analysis of one recording as the JSON-able run entry of ``summary.json`` (every
    key and unit in docs/summary-schema.md)."""
    return process(recording, settings).summary

"""The drive speed of a recording and the start-up skip rule of the offline analysis."""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from drill_twin.analysis.run import AnalysisSettings, DriveSummary
from drill_twin.errors import AnalysisError
from drill_twin.recording.dataset import Recording
from drill_twin.signals.metrics import sync_frequency

__all__ = ['choose_skip', 'drive_speed', 'drive_summary', 'speed_varies']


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
    drive = drive_speed(rec)
    settle = math.nan
    if drive is not None:
        settle = _settle_time(drive[0], drive[1], (w0, w1), settings.settle_tolerance)
    if settings.skip_s is not None:
        skip, rule = float(settings.skip_s), 'given (--skip)'
    else:
        frac = settings.skip_fraction * dur
        varies = speed_varies(rec, *(drive or (None, None)), (w0, w1))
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

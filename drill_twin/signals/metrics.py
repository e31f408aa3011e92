"""Response metrics shared by the offline report, the live analysis and the sweep.

Metrics of a one-sided PSD, of the two-sided whirl spectrum of ``x + i y``, signal
statistics and the synchronous frequency; content at or below
:data:`~drill_twin.signals.spectra.LOW_FREQUENCY_FLOOR_HZ` is drift in all of them.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike

from drill_twin.errors import AnalysisError
from drill_twin.signals.spectra import (find_peaks_spectrum, harmonic_bands,
                                        LOW_FREQUENCY_FLOOR_HZ, synchronous_ratio)

#: Drive speeds below this (rad/s) have no synchronous frequency.
MIN_SPEED_RAD_S = 1e-6


def sync_frequency(speed_rad_s: float) -> Optional[float]:
    """Synchronous (1x) frequency ``|speed| / 2 pi`` in Hz of a drive speed in rad/s; None
    when the speed is not finite or below ``MIN_SPEED_RAD_S`` (standstill)."""
    speed = float(speed_rad_s)
    if not math.isfinite(speed) or abs(speed) <= MIN_SPEED_RAD_S:
        return None
    return abs(speed) / (2.0 * math.pi)


@dataclass(frozen=True)
class SignalStats:
    """Mean, standard deviation, RMS and peak ``max |y|`` of a signal, in its unit."""

    mean: float
    std: float
    rms: float
    peak: float


def signal_stats(y: ArrayLike) -> SignalStats:
    """:class:`SignalStats` of a non-empty 1-D signal (any unit)."""
    a = np.asarray(y, dtype=np.float64)
    return SignalStats(float(a.mean()), float(a.std()), float(np.sqrt(np.mean(a * a))),
                       float(np.max(np.abs(a))))


@dataclass(frozen=True)
class SpectrumMetrics:
    """What a one-sided PSD says about the response (frequencies in Hz); the synchronous
    ratio is NaN without a synchronous frequency in ``(floor, f_max]``."""

    dominant_frequency_hz: float             # strongest peak above the floor; NaN: none
    peaks: tuple[tuple[float, float], ...]   # (frequency, PSD), strongest first
    synchronous_ratio: float
    harmonic_shares: tuple[float, ...]       # at 1x .. n x; empty: not computed
    resolution_hz: float                     # bin width


def spectrum_metrics(f: ArrayLike, p: ArrayLike, f_sync: Optional[float], *,
                     n_peaks: int = 1, n_harmonics: int = 0) -> SpectrumMetrics:
    """Dominant frequency, peaks, synchronous ratio and harmonic shares of a PSD.

    Parameters
    ----------
    f : array_like, shape (m,)
        Frequencies, Hz.
    p : array_like, shape (m,) or (m, n_channels)
        One-sided PSD; channels (e.g. x and y) are summed first.
    f_sync : float or None
        Synchronous frequency, Hz (:func:`sync_frequency`).
    n_peaks, n_harmonics : int
        Peaks and harmonic shares reported (0: none).

    Raises
    ------
    AnalysisError
        ``f``, ``p`` are not a valid spectrum.
    """
    f_a = np.asarray(f, dtype=np.float64)
    p_a = np.asarray(p, dtype=np.float64)
    total = p_a.sum(axis=1) if p_a.ndim == 2 else p_a
    peaks = tuple(find_peaks_spectrum(f_a, total, n=n_peaks, min_freq=LOW_FREQUENCY_FLOOR_HZ))
    ratio, shares = math.nan, ()
    if f_sync is not None and LOW_FREQUENCY_FLOOR_HZ < f_sync <= f_a[-1]:
        try:
            ratio = float(synchronous_ratio(f_a, total, f_sync, floor=LOW_FREQUENCY_FLOOR_HZ))
            if n_harmonics:
                shares = tuple(harmonic_bands(f_a, total, f_sync, n_harmonics,
                                              floor=LOW_FREQUENCY_FLOOR_HZ))
        except AnalysisError:
            pass
    return SpectrumMetrics(peaks[0][0] if peaks else math.nan, peaks, ratio, shares,
                           float(f_a[1] - f_a[0]))


@dataclass(frozen=True)
class WhirlMetrics:
    """Whirl seen in the two-sided spectrum of ``x + i y``.

    ``peak_frequency_hz``: strongest line above the floor in ``|f|``, signed (+ forward),
    Hz, refined by a parabola through the log-power of its bin and neighbours;
    ``forward_power_fraction``: power at ``f > floor`` over the power at ``|f| > floor``
    (NaN without power).
    """

    peak_frequency_hz: float
    forward_power_fraction: float


def whirl_metrics(f: ArrayLike, p: ArrayLike) -> WhirlMetrics:
    """:class:`WhirlMetrics` of a two-sided PSD (:func:`~drill_twin.signals.spectra.whirl_psd`)."""
    f_a = np.asarray(f, dtype=np.float64)
    p_a = np.asarray(p, dtype=np.float64)
    band = np.abs(f_a) > LOW_FREQUENCY_FLOOR_HZ
    if not band.any():
        raise AnalysisError(f'no frequency bin above {LOW_FREQUENCY_FLOOR_HZ:g} Hz')
    k = int(np.flatnonzero(band)[np.argmax(p_a[band])])
    fw = float(f_a[k])
    if 0 < k < f_a.size - 1 and p_a[k - 1] > 0 and p_a[k + 1] > 0:
        a, b, c = np.log(p_a[k - 1:k + 2])
        den = a - 2 * b + c
        if den < 0:
            fw += 0.5 * (a - c) / den * float(f_a[k + 1] - f_a[k])
    df = float(f_a[1] - f_a[0])
    fwd = float(p_a[f_a > LOW_FREQUENCY_FLOOR_HZ].sum() * df)
    bwd = float(p_a[f_a < -LOW_FREQUENCY_FLOOR_HZ].sum() * df)
    return WhirlMetrics(fw, fwd / (fwd + bwd) if fwd + bwd > 0 else math.nan)

"""Spectra of the rig and twin signals: Welch PSD, whirl PSD, spectrogram, peaks, shares.

Time on axis 0, extra axes are channels; bad input raises
:class:`~drill_twin.errors.AnalysisError` naming the value and what is allowed.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from drill_twin.errors import AnalysisError
from drill_twin.signals.validate import check_fs, check_int, check_signal, check_spectrum

#: Target frequency resolution of :func:`psd` (Hz): 10 s segments at any rate.
PSD_RESOLUTION_HZ = 0.1
#: Default segment length of :func:`spectrogram` (s): 0.25 Hz bins, a column a second.
SPECTROGRAM_SEGMENT_S = 4.0
#: Shortest record :func:`psd` accepts (samples).
MIN_PSD_SAMPLES = 16

#: Hz. Peaks at or below it are not reported and its bins are left out of every power
#: total: the Hann main-lobe half-width at 0.1 Hz bins, where mean and drift leak.
LOW_FREQUENCY_FLOOR_HZ = 0.2

FloatArray = NDArray[np.float64]


def psd(x: ArrayLike, fs: float, *, nperseg: int | None = None,
        noverlap: int | None = None, window: str | tuple = 'hann',
        detrend: str | bool = 'constant') -> tuple[FloatArray, FloatArray]:
    """One-sided power spectral density by Welch's method.

    Defaults: Hann segments of :func:`welch_segments` (10 s, 0.1 Hz bins) with 50 %
    overlap; a record shorter than one segment gives a single periodogram of the whole
    record (resolution ``fs / n``). Density scaling: ``sum(P) * df`` is the variance of a
    stationary signal (Parseval).

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Signal, time on axis 0, at least 16 samples.
    fs : float
        Sampling rate in Hz.
    nperseg, noverlap : int, optional
        Segment length (``2..n``) and overlap (``0..nperseg - 1``, default half), samples.
    window, detrend : optional
        Window for :func:`scipy.signal.get_window` (default Hann); per-segment
        detrending, 'constant' (default: the mean), 'linear' or False.

    Returns
    -------
    f : ndarray, shape (nperseg // 2 + 1,)
        Frequencies in Hz.
    P : ndarray, shape (len(f),) or (len(f), n_channels)
        PSD in (unit of x)**2 / Hz.
    """
    fs = check_fs(fs)
    arr = check_signal(x, min_samples=MIN_PSD_SAMPLES)
    return _welch(arr, fs, nperseg, noverlap, window, detrend, onesided=True)


def welch_segments(fs: float, n: int | None = None,
                   segment_s: float = 1.0 / PSD_RESOLUTION_HZ,
                   overlap: float = 0.5) -> tuple[int, int]:
    """Welch segment length and overlap, in samples.

    ``nperseg = round(segment_s * fs)`` (10 s by default: ``PSD_RESOLUTION_HZ`` bins),
    shortened to a record of ``n`` samples when given and shorter; ``noverlap =
    floor(overlap * nperseg)``, below ``nperseg``. ``fs`` in Hz, ``segment_s`` in s,
    ``overlap`` a fraction in [0, 1).
    """
    nperseg = max(2, int(round(segment_s * fs)))
    if n is not None:
        nperseg = max(2, min(int(n), nperseg))
    return nperseg, min(nperseg - 1, int(overlap * nperseg))


def whirl_psd(x: ArrayLike, y: ArrayLike, fs: float, *, nperseg: int | None = None,
              noverlap: int | None = None, window: str | tuple = 'hann',
              detrend: str | bool = 'constant') -> tuple[FloatArray, FloatArray]:
    """Two-sided Welch PSD of ``z = x + i y``, frequencies ascending.

    Positive frequencies are forward (counter-clockwise) whirl, negative backward. Same
    segment defaults and arguments as :func:`psd`; ``x``, ``y`` in m give m**2/Hz.

    Returns
    -------
    f : ndarray, shape (nperseg,)
        Frequencies in Hz, ascending, negative first.
    P : ndarray, shape (nperseg,)
        PSD in (unit of x)**2 / Hz.
    """
    fs = check_fs(fs)
    xa = check_signal(x, 'x', min_samples=MIN_PSD_SAMPLES, max_ndim=1)
    ya = check_signal(y, 'y', min_samples=MIN_PSD_SAMPLES, max_ndim=1)
    if xa.size != ya.size:
        raise AnalysisError(f'x and y must have the same length, got {xa.size} and {ya.size}')
    f, p = _welch(xa + 1j * ya, fs, nperseg, noverlap, window, detrend, onesided=False)
    order = np.argsort(f)
    return f[order], p[order]


def _segments(n: int, nperseg: int | None, noverlap: int | None, default: int,
              quarters: int) -> tuple[int, int]:
    """Checked segment length and overlap; the default overlap is ``quarters / 4`` of it."""
    nperseg = default if nperseg is None else check_int(nperseg, 'nperseg', 2, n)
    if noverlap is None:
        return nperseg, (quarters * nperseg) // 4
    return nperseg, check_int(noverlap, 'noverlap', 0, nperseg - 1)


def _welch(arr: np.ndarray, fs: float, nperseg: int | None, noverlap: int | None,
           window: str | tuple, detrend: str | bool, onesided: bool
           ) -> tuple[FloatArray, FloatArray]:
    n = arr.shape[0]
    nperseg, noverlap = _segments(n, nperseg, noverlap, welch_segments(fs, n)[0], 2)
    if isinstance(detrend, str) and detrend in ('constant', 'c'):
        detrend = _demean          # scipy's own 'constant' rule, without its per-call checks
    return signal.welch(arr, fs=fs, window=window, nperseg=nperseg, noverlap=noverlap,
                        detrend=detrend, return_onesided=onesided, scaling='density',
                        axis=0, average='mean')


def _demean(segment: np.ndarray) -> np.ndarray:
    """``scipy.signal.detrend(segment, type='constant')`` (time on the last axis), the same
    arithmetic: scipy calls it once per Welch segment, and its checks cost ~10x the mean."""
    return segment - np.mean(segment, axis=-1, keepdims=True)


def spectrogram(x: ArrayLike, fs: float, *, nperseg: int | None = None,
                noverlap: int | None = None, window: str | tuple = 'hann',
                detrend: str | bool = 'constant'
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Short-time PSD for speed ramps (wraps :func:`scipy.signal.spectrogram`).

    Defaults: Hann segments of ``SPECTROGRAM_SEGMENT_S`` (or the whole record if shorter)
    with 75 % overlap, density scaling.

    Parameters
    ----------
    x, fs, nperseg, noverlap, window, detrend
        As in :func:`psd`.

    Returns
    -------
    f : ndarray
        Frequencies in Hz.
    t : ndarray
        Segment centres in s from the first sample.
    S : ndarray, shape (len(f), len(t)) or (n_channels, len(f), len(t))
        PSD per segment in (unit of x)**2 / Hz.
    """
    fs = check_fs(fs)
    arr = check_signal(x, min_samples=MIN_PSD_SAMPLES)
    n = arr.shape[0]
    nperseg, noverlap = _segments(n, nperseg, noverlap,
                                  min(n, round(SPECTROGRAM_SEGMENT_S * fs)), 3)
    return signal.spectrogram(arr.T, fs=fs, window=window, nperseg=nperseg,
                              noverlap=noverlap, detrend=detrend, return_onesided=True,
                              scaling='density', axis=-1, mode='psd')


def find_peaks_spectrum(f: ArrayLike, P: ArrayLike, n: int = 5,
                        min_freq: float = LOW_FREQUENCY_FLOOR_HZ, *,
                        interpolate: bool = True) -> list[tuple[float, float]]:
    """Strongest local maxima of a PSD.

    Parameters
    ----------
    f : array_like, shape (m,)
        Frequencies in Hz (uniform bins for the interpolation to be exact).
    P : array_like, shape (m,)
        PSD, e.g. from :func:`psd`.
    n : int, optional
        Number of peaks to return at most.
    min_freq : float, optional
        Peaks below this frequency (Hz) are ignored (DC and drift).
    interpolate : bool, optional
        Refine each peak with a parabola through the log-power of the peak bin and its
        neighbours (exact for a Gaussian main lobe).

    Returns
    -------
    list of (float, float)
        ``(frequency in Hz, PSD in unit**2/Hz)``, strongest first (never an end bin).
    """
    f_a, p_a = check_spectrum(f, P)
    if p_a.ndim != 1:
        raise AnalysisError(f'P must be 1-D for peak search, got shape {p_a.shape}')
    n = check_int(n, 'n', 0)
    idx, _ = signal.find_peaks(p_a)
    idx = idx[f_a[idx] >= min_freq]
    idx = idx[np.argsort(p_a[idx], kind='stable')[::-1][:n]]
    out = []
    for i in idx:
        fi, pi = float(f_a[i]), float(p_a[i])
        lo, mid, hi = p_a[i - 1], p_a[i], p_a[i + 1]
        if interpolate and lo > 0 and hi > 0:
            a, b, c = math.log(lo), math.log(mid), math.log(hi)
            den = a - 2.0 * b + c
            if den < 0:
                d = 0.5 * (a - c) / den                  # in bins, |d| <= 0.5
                fi += d * 0.5 * (f_a[i + 1] - f_a[i - 1])
                pi = math.exp(b - 0.25 * (a - c) * d)
        out.append((fi, pi))
    return out


def synchronous_ratio(f: ArrayLike, P: ArrayLike, f_sync: float, *,
                      half_width: float | None = None,
                      floor: float = LOW_FREQUENCY_FLOOR_HZ) -> Any:
    """Share of the power that lies at the synchronous (1x) frequency.

    ``power(|f - f_sync| <= half_width) / power(f > floor)``, both as ``sum(P * df)``:
    1 for a pure 1x response, near 0 when other dynamics dominate.

    Parameters
    ----------
    f, P : array_like
        One-sided PSD (``P`` may be 2-D, one column per channel).
    f_sync : float
        Synchronous frequency in Hz (drive speed / 2 pi).
    half_width : float, optional
        Half-width of the 1x band in Hz. Default ``max(3 * df, 0.1 * f_sync)``: all of a
        Hann-windowed tone, with room for drive-speed wander.
    floor : float, optional
        Bins at or below this frequency (Hz) are left out of the total (DC, drift).

    Returns
    -------
    float or ndarray
        The ratio in [0, 1] (per channel for a 2-D ``P``); NaN if there is no power.
    """
    return _band_shares(f, P, [float(f_sync)], half_width, floor)[0]


def harmonic_bands(f: ArrayLike, P: ArrayLike, f_sync: float, n_harmonics: int = 3, *,
                   half_width: float | None = None,
                   floor: float = LOW_FREQUENCY_FLOOR_HZ) -> list[Any]:
    """Shares of power at ``k * f_sync`` for ``k = 1 .. n_harmonics``.

    Same definitions as :func:`synchronous_ratio` (whose value is element 0). Bands
    must not overlap, so ``half_width < f_sync / 2``; a harmonic above the last
    frequency bin gives NaN.
    """
    n_harmonics = check_int(n_harmonics, 'n_harmonics', 1)
    centres = [k * float(f_sync) for k in range(1, n_harmonics + 1)]
    return _band_shares(f, P, centres, half_width, floor)


def _band_shares(f: ArrayLike, P: ArrayLike, centres: list[float],
                 half_width: float | None, floor: float) -> list[Any]:
    f_a, p_a = check_spectrum(f, P)
    f_sync = centres[0]
    if not (math.isfinite(f_sync) and floor < f_sync <= f_a[-1]):
        raise AnalysisError(f'f_sync must be floor < f_sync <= {f_a[-1]:g} Hz '
                            f'(floor={floor:g} Hz), got {f_sync!r}')
    if half_width is None:
        hw = max(3.0 * float(np.median(np.diff(f_a))), 0.1 * f_sync)
    else:
        hw = float(half_width)
    if not (math.isfinite(hw) and hw > 0):
        raise AnalysisError(f'half_width must be > 0 Hz, got {half_width!r}')
    if len(centres) > 1 and hw >= f_sync / 2:
        raise AnalysisError(f'half_width must be < f_sync/2 = {f_sync / 2:g} Hz so that '
                            f'harmonic bands do not overlap, got {hw:g} Hz')
    w = np.gradient(f_a)                 # check_spectrum: at least two bins
    wp = w.reshape(-1, *([1] * (p_a.ndim - 1))) * p_a
    total = wp[f_a > floor].sum(axis=0)
    with np.errstate(invalid='ignore', divide='ignore'):
        shares = []
        for fc in centres:
            if fc > f_a[-1]:
                share = np.full_like(total, np.nan)
            else:
                band = (np.abs(f_a - fc) <= hw) & (f_a > floor)
                share = wp[band].sum(axis=0) / total
            shares.append(float(share) if np.ndim(share) == 0 else share)
    return shares

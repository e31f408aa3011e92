"""Signal processing for the rig and the twin: filtering, spectra, integration, peaks.

The processing chain follows the paper (DESIGN.md section 6): a 3rd-order Butterworth
low-pass at 20 Hz, then a power spectral density. Everything here is plain NumPy/SciPy
(no ROS), time runs along axis 0, and extra axes are channels: a signal is a 1-D array of
``n`` samples or an ``(n, n_channels)`` array.

Two filtering paths exist on purpose:

* :class:`StreamingLowpass` is *causal* (``sosfilt`` carrying its state ``zi`` between
  calls) and is what a node uses on live data. It delays the signal: the group delay of
  the default 3rd-order 20 Hz filter at 1 kHz is 15.9 ms at low frequency, i.e. 4.8 deg
  of phase at 0.83 Hz and 9.6 deg at 1.67 Hz.
* :func:`zero_phase_lowpass` (``sosfiltfilt``) has no delay but needs the whole record,
  so it is for offline analysis only.

Invalid input (bad rates or cut-offs, empty or non-finite arrays, records too short for
the requested analysis) raises :class:`~drill_twin.errors.AnalysisError` with a
message that names the value and what is allowed.
"""
from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft
from scipy import integrate, signal

from drill_twin.errors import AnalysisError

__all__ = [
    'PSD_RESOLUTION_HZ', 'SPECTROGRAM_SEGMENT_S', 'design_lowpass', 'StreamingLowpass',
    'zero_phase_lowpass', 'psd', 'band_power', 'integrate_acceleration',
    'integration_gain', 'find_peaks_spectrum', 'synchronous_ratio', 'harmonic_bands',
    'spectrogram',
]

#: Target frequency resolution of :func:`psd` (Hz): 10 s segments at any rate, so the
#: 0.83 Hz and 1.67 Hz drive lines sit 8.3 and 16.7 bins from DC and features 0.2 Hz
#: apart are resolved.
PSD_RESOLUTION_HZ = 0.1
#: Default segment length of :func:`spectrogram` (s): 0.25 Hz resolution, a column
#: every second with 75 % overlap -- enough to follow a 50 -> 100 rpm ramp.
SPECTROGRAM_SEGMENT_S = 4.0
#: Shortest record :func:`psd` accepts (samples).
MIN_PSD_SAMPLES = 16
MAX_ORDER = 10

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- checks

def _check_fs(fs: float) -> float:
    try:
        fs_f = float(fs)
    except (TypeError, ValueError):
        raise AnalysisError(f'fs must be a positive sampling rate in Hz, got {fs!r}') from None
    if not math.isfinite(fs_f) or fs_f <= 0.0:
        raise AnalysisError(f'fs must be a finite sampling rate > 0 Hz, got {fs!r}')
    return fs_f


def _check_order(order: int) -> int:
    try:
        n = operator.index(order)
    except TypeError:
        raise AnalysisError(
            f'order must be an integer in 1..{MAX_ORDER}, got {order!r}') from None
    if isinstance(order, bool) or not 1 <= n <= MAX_ORDER:
        raise AnalysisError(f'order must be an integer in 1..{MAX_ORDER}, got {order!r}')
    return n


def _check_int(value: int, name: str, lo: int, hi: float = math.inf) -> int:
    try:
        v = operator.index(value)
    except TypeError:
        v = None
    if v is None or isinstance(value, bool) or not lo <= v <= hi:
        rng = f'{lo} <= {name}' + ('' if hi == math.inf else f' <= {hi}')
        raise AnalysisError(f'{name} must be an integer, {rng}, got {value!r}')
    return v


def _check_corner(value: float, fs: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise AnalysisError(f'{name} must be a frequency in Hz, got {value!r}') from None
    nyq = fs / 2.0
    if not (math.isfinite(v) and 0.0 < v < nyq):
        raise AnalysisError(
            f'{name} must be 0 < {name} < fs/2 (fs={fs:g} Hz -> fs/2={nyq:g} Hz), '
            f'got {value!r} Hz')
    return v


def _check_signal(x: ArrayLike, name: str = 'x', min_samples: int = 1,
                  max_ndim: int = 2) -> FloatArray:
    """Return ``x`` as a float64 array (time on axis 0) or raise AnalysisError."""
    try:
        arr = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise AnalysisError(f'{name} is not a numeric array: {exc}') from None
    if np.iscomplexobj(arr):
        raise AnalysisError(f'{name} must be real-valued, got dtype {arr.dtype}')
    try:
        arr = arr.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        raise AnalysisError(f'{name} is not a numeric array: {exc}') from None
    if arr.ndim == 0 or arr.ndim > max_ndim:
        shape = '(n,)' if max_ndim == 1 else '(n,) or (n, n_channels)'
        raise AnalysisError(f'{name} must have shape {shape}, got shape {arr.shape}')
    n = arr.shape[0]
    if n == 0 or arr.size == 0:
        raise AnalysisError(f'{name} is empty (shape {arr.shape}); '
                            f'need at least {min_samples} sample(s)')
    if n < min_samples:
        raise AnalysisError(f'{name} has {n} sample(s); need at least {min_samples}')
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.flatnonzero(~finite.reshape(n, -1).all(axis=1))
        raise AnalysisError(
            f'{name} contains non-finite values (NaN or inf) in {bad.size} sample(s), '
            f'first at index {bad[0]}; drop or interpolate them before analysis')
    return arr


def _check_spectrum(f: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
    f_a = _check_signal(f, 'f', min_samples=2, max_ndim=1)
    p_a = _check_signal(P, 'P', min_samples=2)
    if p_a.shape[0] != f_a.shape[0]:
        raise AnalysisError(f'P has {p_a.shape[0]} frequency bins but f has {f_a.shape[0]}')
    if np.any(np.diff(f_a) <= 0):
        raise AnalysisError('f must be strictly increasing (Hz)')
    if np.any(p_a < 0):
        raise AnalysisError('P must be a power spectral density (>= 0)')
    return f_a, p_a


# --------------------------------------------------------------------------- filters

def design_lowpass(fs: float, cutoff: float = 20.0, order: int = 3) -> FloatArray:
    """Design a digital Butterworth low-pass as second-order sections.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz, > 0.
    cutoff : float, optional
        -3 dB frequency in Hz, ``0 < cutoff < fs/2``. The paper uses 20 Hz.
    order : int, optional
        Filter order, 1..10 (paper: 3, i.e. 18 dB/octave roll-off).

    Returns
    -------
    sos : ndarray, shape (ceil(order / 2), 6)
        Second-order sections for :func:`scipy.signal.sosfilt`.

    Raises
    ------
    AnalysisError
        If ``fs``, ``cutoff`` or ``order`` is out of range.
    """
    fs = _check_fs(fs)
    cutoff = _check_corner(cutoff, fs, 'cutoff')
    order = _check_order(order)
    return signal.butter(order, cutoff, btype='lowpass', fs=fs, output='sos')


class StreamingLowpass:
    """Causal Butterworth low-pass for a live multi-channel stream.

    The filter state (``zi`` of :func:`scipy.signal.sosfilt`) is carried between calls,
    so the output does not depend on how the stream is cut into blocks: feeding it
    sample by sample (:meth:`step`), in blocks of any size (:meth:`process`) or both
    mixed gives the same samples as one ``sosfilt`` over the whole record. On the first
    sample the state is set to the steady state of a constant input equal to that
    sample (``sosfilt_zi(sos) * x0``), so a signal sitting at an offset shows no
    start-up transient.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz.
    cutoff : float, optional
        -3 dB frequency in Hz (default 20 Hz, as in the paper).
    order : int, optional
        Butterworth order (default 3).
    n_channels : int, optional
        Number of channels. If omitted it is taken from the first sample or block.

    Notes
    -----
    The filter is causal, hence delayed: 15.9 ms group delay at low frequency for the
    defaults at 1 kHz. Compare it only with other causally filtered signals, or use
    :func:`zero_phase_lowpass` offline.

    :meth:`step` runs the same direct-form II transposed recursion as ``sosfilt``, in
    the same operation order, on Python floats: about 20x cheaper per call than
    ``sosfilt`` for a single sample. The state moves between the two representations
    only when the calling pattern changes.
    """

    def __init__(self, fs: float, cutoff: float = 20.0, order: int = 3, *,
                 n_channels: int | None = None) -> None:
        self.sos = design_lowpass(fs, cutoff, order)
        self.fs = float(fs)
        self.cutoff = float(cutoff)
        self.order = operator.index(order)
        self._zi_unit = signal.sosfilt_zi(self.sos)            # (n_sections, 2)
        self._coef = [tuple(row) for row in self.sos.tolist()]
        if n_channels is not None:
            n_channels = _check_int(n_channels, 'n_channels', 1)
        self._n_fixed = n_channels
        self.reset()

    # -- state ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the state; the next sample re-initialises it to steady state."""
        self.n_channels: int | None = self._n_fixed
        self._zi: FloatArray | None = None      # (n_sections, 2, n_channels), for sosfilt
        self._zl: list[list[float]] | None = None   # [channel][2*section + k], for step

    @property
    def initialised(self) -> bool:
        """True once a sample has been seen since construction or :meth:`reset`."""
        return self._zi is not None or self._zl is not None

    @property
    def state(self) -> FloatArray | None:
        """Copy of the filter state, shape (n_sections, 2, n_channels), or None."""
        self._to_array()
        return None if self._zi is None else self._zi.copy()

    def _to_array(self) -> None:
        if self._zl is not None:
            n_sec = len(self._coef)
            self._zi = np.array(self._zl, dtype=np.float64).reshape(-1, n_sec, 2)
            self._zi = np.ascontiguousarray(self._zi.transpose(1, 2, 0))
            self._zl = None

    def _to_lists(self) -> None:
        if self._zi is not None:
            self._zl = self._zi.transpose(2, 0, 1).reshape(self._zi.shape[2], -1).tolist()
            self._zi = None

    def _init_channels(self, n_ch: int, what: str) -> None:
        if self.n_channels is None:
            self.n_channels = n_ch
        elif n_ch != self.n_channels:
            raise AnalysisError(
                f'{what} has {n_ch} channel(s) but this filter carries {self.n_channels}')

    # -- filtering ------------------------------------------------------------------
    def process(self, block: ArrayLike) -> FloatArray:
        """Filter the next block of samples.

        Parameters
        ----------
        block : array_like, shape (n,) or (n, n_channels)
            Next ``n`` samples (same unit as the output), time on axis 0. A 1-D block is
            a single-channel stream; ``n`` may be 0.

        Returns
        -------
        ndarray, same shape as ``block``
            Filtered samples.

        Raises
        ------
        AnalysisError
            If the block holds NaN/inf (the state is left untouched) or its channel
            count differs from the stream's.
        """
        try:
            arr = np.asarray(block, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise AnalysisError(f'block is not a real numeric array: {exc}') from None
        if arr.ndim not in (1, 2):
            raise AnalysisError(
                f'block must have shape (n,) or (n, n_channels), got shape {arr.shape}')
        x2 = arr if arr.ndim == 2 else arr[:, None]
        if x2.shape[0] == 0:
            return arr.copy()
        self._init_channels(x2.shape[1], 'block')
        if not np.isfinite(x2).all():
            raise AnalysisError('block contains NaN or inf; the filter state was not updated')
        self._to_array()
        if self._zi is None:
            self._zi = self._zi_unit[:, :, None] * x2[0][None, None, :]
        y, self._zi = signal.sosfilt(self.sos, x2, axis=0, zi=self._zi)
        return y.reshape(arr.shape)

    def step(self, sample: ArrayLike) -> Any:
        """Filter one sample (the fast path for per-message callbacks).

        Parameters
        ----------
        sample : float or array_like, shape (n_channels,)
            One sample of every channel.

        Returns
        -------
        float or ndarray, shape (n_channels,)
            The filtered sample (a float for a scalar input).

        Raises
        ------
        AnalysisError
            If the sample is not finite (state untouched) or has the wrong channel count.
        """
        if isinstance(sample, np.ndarray):
            scalar = sample.ndim == 0
            if sample.ndim > 1 or sample.dtype.kind not in 'fiu':
                raise AnalysisError('sample must be a real scalar or shape (n_channels,), '
                                    f'got shape {sample.shape} dtype {sample.dtype}')
            values = [sample.item()] if scalar else sample.tolist()
        else:
            scalar = not isinstance(sample, (list, tuple))
            try:
                values = [float(sample)] if scalar else [float(v) for v in sample]
            except (TypeError, ValueError):
                raise AnalysisError(
                    f'sample must be a real scalar or sequence of them, got {sample!r}'
                ) from None
        self._init_channels(len(values), 'sample')
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            raise AnalysisError('sample contains NaN or inf; the filter state was not updated')
        self._to_lists()
        if self._zl is None:
            unit = self._zi_unit.ravel().tolist()
            self._zl = [[u * v for u in unit] for v in values]
        out = []
        for x, z in zip(values, self._zl):
            for i, (b0, b1, b2, _, a1, a2) in enumerate(self._coef):
                j = 2 * i
                y = b0 * x + z[j]                    # same order as scipy's _sosfilt
                z[j] = b1 * x - a1 * y + z[j + 1]
                z[j + 1] = b2 * x - a2 * y
                x = y
            out.append(x)
        return out[0] if scalar else np.array(out)


def zero_phase_lowpass(x: ArrayLike, fs: float, cutoff: float = 20.0,
                       order: int = 3) -> FloatArray:
    """Zero-phase Butterworth low-pass of a whole record (offline only).

    Runs the filter of :func:`design_lowpass` forwards and backwards
    (:func:`scipy.signal.sosfiltfilt`, odd extension at the ends). The result has no
    delay but is non-causal: it needs the whole record and must not be used on live
    data. The magnitude response is ``|H|**2``: -6 dB (not -3 dB) at ``cutoff`` and
    twice the roll-off (36 dB/octave for order 3).

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Signal, time on axis 0.
    fs : float
        Sampling rate in Hz.
    cutoff : float, optional
        Cut-off of the underlying filter in Hz (default 20).
    order : int, optional
        Order of the underlying filter (default 3).

    Returns
    -------
    ndarray, same shape as ``x``
        Filtered signal, same unit as ``x``.

    Raises
    ------
    AnalysisError
        On bad parameters, empty or non-finite input, or a record too short to pad.
    """
    sos = design_lowpass(fs, cutoff, order)
    arr = _check_signal(x)
    try:
        return signal.sosfiltfilt(sos, arr, axis=0)
    except ValueError as exc:
        raise AnalysisError(
            f'record of {arr.shape[0]} samples is too short for zero-phase filtering '
            f'({exc})') from None


# --------------------------------------------------------------------------- spectra

def psd(x: ArrayLike, fs: float, *, nperseg: int | None = None,
        noverlap: int | None = None, window: str | tuple = 'hann',
        detrend: str | bool = 'constant') -> tuple[FloatArray, FloatArray]:
    """One-sided power spectral density by Welch's method.

    Defaults suit 0.8-20 Hz whirl content at a 1 kHz DAQ: Hann segments of
    ``ceil(fs / PSD_RESOLUTION_HZ)`` samples (10 s, 0.1 Hz bins) with 50 % overlap, so a
    60 s record averages 11 segments. A record shorter than one such segment falls back
    to a single Hann-windowed periodogram of the whole record (resolution ``fs / n``),
    i.e. resolution is kept as fine as the record allows rather than traded for
    averaging.

    Scaling is ``'density'``: ``P`` is in unit**2/Hz and ``sum(P) * df`` equals the
    window-weighted mean square of the (segment-detrended) signal, i.e. its variance
    for a stationary signal (Parseval).

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Signal, time on axis 0, at least 16 samples.
    fs : float
        Sampling rate in Hz.
    nperseg : int, optional
        Segment length in samples, ``2 <= nperseg <= n``.
    noverlap : int, optional
        Overlap in samples, ``0 <= noverlap < nperseg`` (default ``nperseg // 2``).
    window : str or tuple, optional
        Window for :func:`scipy.signal.get_window` (default Hann).
    detrend : {'constant', 'linear', False}, optional
        Per-segment detrending (default: remove the mean).

    Returns
    -------
    f : ndarray, shape (nperseg // 2 + 1,)
        Frequencies in Hz.
    P : ndarray, shape (len(f),) or (len(f), n_channels)
        PSD in (unit of x)**2 / Hz.
    """
    fs = _check_fs(fs)
    arr = _check_signal(x, min_samples=MIN_PSD_SAMPLES)
    n = arr.shape[0]
    if nperseg is None:
        nperseg = min(n, math.ceil(fs / PSD_RESOLUTION_HZ))
    else:
        nperseg = _check_int(nperseg, 'nperseg', 2, n)
    if noverlap is None:
        noverlap = nperseg // 2
    else:
        noverlap = _check_int(noverlap, 'noverlap', 0, nperseg - 1)
    f, p = signal.welch(arr, fs=fs, window=window, nperseg=nperseg, noverlap=noverlap,
                        detrend=detrend, return_onesided=True, scaling='density',
                        axis=0, average='mean')
    return f, p


def spectrogram(x: ArrayLike, fs: float, *, nperseg: int | None = None,
                noverlap: int | None = None, window: str | tuple = 'hann',
                detrend: str | bool = 'constant'
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Short-time PSD for speed ramps (wraps :func:`scipy.signal.spectrogram`).

    Defaults: Hann segments of ``SPECTROGRAM_SEGMENT_S`` = 4 s (0.25 Hz bins; shorter
    records use one segment of the whole record) with 75 % overlap, i.e. one column
    per second, density scaling.

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Signal, time on axis 0, at least 16 samples.
    fs : float
        Sampling rate in Hz.
    nperseg, noverlap : int, optional
        Segment length and overlap in samples.
    window, detrend : optional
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
    fs = _check_fs(fs)
    arr = _check_signal(x, min_samples=MIN_PSD_SAMPLES)
    n = arr.shape[0]
    if nperseg is None:
        nperseg = min(n, round(SPECTROGRAM_SEGMENT_S * fs))
    else:
        nperseg = _check_int(nperseg, 'nperseg', 2, n)
    if noverlap is None:
        noverlap = (3 * nperseg) // 4
    else:
        noverlap = _check_int(noverlap, 'noverlap', 0, nperseg - 1)
    return signal.spectrogram(arr.T, fs=fs, window=window, nperseg=nperseg,
                              noverlap=noverlap, detrend=detrend, return_onesided=True,
                              scaling='density', axis=-1, mode='psd')


def _bin_widths(f: FloatArray) -> FloatArray:
    return np.gradient(f) if f.size > 1 else np.ones_like(f)


def band_power(f: ArrayLike, P: ArrayLike, f_lo: float, f_hi: float) -> Any:
    """Power in ``f_lo <= f <= f_hi`` (Hz): ``sum(P * df)`` over those bins.

    Returns a float, or an array per channel for a 2-D ``P``, in (unit of x)**2.
    """
    f_a, p_a = _check_spectrum(f, P)
    sel = (f_a >= f_lo) & (f_a <= f_hi)
    w = _bin_widths(f_a)[sel]
    out = np.tensordot(w, p_a[sel], axes=(0, 0))
    return float(out) if np.ndim(out) == 0 else out


def find_peaks_spectrum(f: ArrayLike, P: ArrayLike, n: int = 5, min_freq: float = 0.1, *,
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
        neighbours (exact for a Gaussian main lobe; typically within a few hundredths
        of a bin for a Hann window).

    Returns
    -------
    list of (float, float)
        ``(frequency in Hz, PSD value in unit**2/Hz)``, strongest first. End bins are
        never reported (they are not local maxima).
    """
    f_a, p_a = _check_spectrum(f, P)
    if p_a.ndim != 1:
        raise AnalysisError(f'P must be 1-D for peak search, got shape {p_a.shape}')
    n = _check_int(n, 'n', 0)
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


def _default_half_width(f: FloatArray, f_sync: float) -> float:
    df = float(np.median(np.diff(f)))
    return max(3.0 * df, 0.1 * f_sync)


def synchronous_ratio(f: ArrayLike, P: ArrayLike, f_sync: float, *,
                      half_width: float | None = None, floor: float = 0.1) -> Any:
    """Share of the power that lies at the synchronous (1x) frequency.

    ``power(|f - f_sync| <= half_width) / power(f > floor)``, both as ``sum(P * df)``.
    1 for a pure 1x response, near 0 when other dynamics dominate (paper, 100 rpm).

    Parameters
    ----------
    f, P : array_like
        One-sided PSD (``P`` may be 2-D, one column per channel).
    f_sync : float
        Synchronous frequency in Hz (drive speed / 2 pi).
    half_width : float, optional
        Half-width of the 1x band in Hz. Default ``max(3 * df, 0.1 * f_sync)``: three
        bins hold > 99.9 % of a Hann-windowed tone wherever it falls between bins, and
        10 % of f_sync tolerates drive-speed wander.
    floor : float, optional
        Bins at or below this frequency (Hz) are left out of the total (DC, drift).

    Returns
    -------
    float or ndarray
        The ratio in [0, 1] (per channel for a 2-D ``P``); NaN if there is no power.
    """
    return _band_shares(f, P, [float(f_sync)], half_width, floor)[0]


def harmonic_bands(f: ArrayLike, P: ArrayLike, f_sync: float, n_harmonics: int = 3, *,
                   half_width: float | None = None, floor: float = 0.1) -> list[Any]:
    """Shares of power at ``k * f_sync`` for ``k = 1 .. n_harmonics``.

    Same definitions as :func:`synchronous_ratio` (whose value is element 0). Bands
    must not overlap, so ``half_width < f_sync / 2``; a harmonic above the last
    frequency bin gives NaN.
    """
    n_harmonics = _check_int(n_harmonics, 'n_harmonics', 1)
    centres = [k * float(f_sync) for k in range(1, n_harmonics + 1)]
    return _band_shares(f, P, centres, half_width, floor)


def _band_shares(f: ArrayLike, P: ArrayLike, centres: list[float],
                 half_width: float | None, floor: float) -> list[Any]:
    f_a, p_a = _check_spectrum(f, P)
    f_sync = centres[0]
    if not (math.isfinite(f_sync) and floor < f_sync <= f_a[-1]):
        raise AnalysisError(f'f_sync must be floor < f_sync <= {f_a[-1]:g} Hz '
                            f'(floor={floor:g} Hz), got {f_sync!r}')
    hw = _default_half_width(f_a, f_sync) if half_width is None else float(half_width)
    if not (math.isfinite(hw) and hw > 0):
        raise AnalysisError(f'half_width must be > 0 Hz, got {half_width!r}')
    if len(centres) > 1 and hw >= f_sync / 2:
        raise AnalysisError(f'half_width must be < f_sync/2 = {f_sync / 2:g} Hz so that '
                            f'harmonic bands do not overlap, got {hw:g} Hz')
    w = _bin_widths(f_a)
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


# --------------------------------------------------------------------------- integration

def integration_gain(f: ArrayLike, highpass: float = 0.3, order: int = 2) -> Any:
    """Amplitude factor :func:`integrate_acceleration` applies at frequency ``f`` (Hz).

    ``1 / sqrt(1 + (highpass / f)**(2 * order))``, the magnitude of a Butterworth
    high-pass; 0 at DC. With the defaults: 0.9916 at 0.83 Hz, 0.9995 at 1.67 Hz.
    """
    f_a = np.abs(np.asarray(f, dtype=np.float64))
    with np.errstate(divide='ignore'):
        g = np.where(f_a > 0, 1.0 / np.sqrt(1.0 + (highpass / f_a) ** (2 * order)), 0.0)
    return float(g) if g.ndim == 0 else g


def _dct_highpass(x: FloatArray, fs: float, highpass: float, order: int) -> FloatArray:
    """Zero-phase high-pass with a Butterworth magnitude, applied in the DCT-II domain.

    The DCT-II is the DFT of the record mirrored about its ends, so the periodic
    extension has no jump and the filter causes no wrap-around leakage.
    """
    n = x.shape[0]
    c = sp_fft.dct(x, type=2, axis=0, norm='ortho')
    gain = integration_gain(np.arange(n) * (fs / (2.0 * n)), highpass, order)
    c *= gain.reshape(-1, *([1] * (x.ndim - 1)))
    return sp_fft.idct(c, type=2, axis=0, norm='ortho')


def integrate_acceleration(a: ArrayLike, fs: float, *, highpass: float | None = 0.3,
                           order: int = 2) -> tuple[FloatArray, FloatArray]:
    """Velocity and displacement from acceleration, with drift control (offline).

    Method:

    1. remove the mean of ``a`` (sensor bias; unobservable anyway);
    2. trapezoidal integration to velocity, then remove the least-squares line (the
       unknown initial velocity and residual bias);
    3. trapezoidal integration of that velocity to displacement, remove its
       least-squares line (unknown initial position);
    4. one zero-phase high-pass of Butterworth magnitude (``order``, -3 dB at
       ``highpass``) on each result, applied in the DCT domain (mirror extension, no
       wrap-around) to remove the random-walk drift that noise integrates into.

    The high-pass is applied once per output -- not after every integration step -- so
    the in-band amplitude factor is :func:`integration_gain` (0.9916 at 0.83 Hz, 0.9995
    at 1.67 Hz with the defaults); trapezoidal integration itself is phase-exact and its
    gain error is ``(w dt)**2 / 12``, 2e-6 at 0.83 Hz and 1 kHz. Keep ``highpass`` a few
    times below the band of interest; results are least reliable within about
    ``1 / highpass`` seconds of either end.

    Parameters
    ----------
    a : array_like, shape (n,) or (n, n_channels)
        Acceleration in m/s**2, time on axis 0, uniformly sampled.
    fs : float
        Sampling rate in Hz.
    highpass : float or None, optional
        High-pass corner in Hz (default 0.3, below the 0.83 Hz drive line). None skips
        step 4 (polynomial drift removal only).
    order : int, optional
        Butterworth order of the high-pass (default 2). Below ``highpass`` the
        displacement response to acceleration noise falls as ``f**(order - 2)``, so
        ``order >= 3`` is advisable for noisy sensors.

    Returns
    -------
    velocity : ndarray, same shape as ``a``
        In m/s.
    displacement : ndarray, same shape as ``a``
        In m.

    Raises
    ------
    AnalysisError
        On bad parameters, non-finite input, or a record shorter than ``1 / highpass``.
    """
    fs = _check_fs(fs)
    order = _check_order(order)
    arr = _check_signal(a, 'a', min_samples=3)
    n = arr.shape[0]
    if highpass is not None:
        highpass = _check_corner(highpass, fs, 'highpass')
        if n / fs < 1.0 / highpass:
            raise AnalysisError(
                f'record of {n / fs:g} s is shorter than 1/highpass = {1 / highpass:g} s; '
                'drift cannot be told apart from signal')
    dt = 1.0 / fs
    a0 = arr - arr.mean(axis=0)
    vel = signal.detrend(integrate.cumulative_trapezoid(a0, dx=dt, axis=0, initial=0.0),
                         axis=0, type='linear')
    disp = signal.detrend(integrate.cumulative_trapezoid(vel, dx=dt, axis=0, initial=0.0),
                          axis=0, type='linear')
    if highpass is not None:
        vel = _dct_highpass(vel, fs, highpass, order)
        disp = _dct_highpass(disp, fs, highpass, order)
    return vel, disp

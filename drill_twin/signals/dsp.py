"""Time-domain signal processing: Butterworth low-pass (causal and zero-phase), integration.

Time runs along axis 0, extra axes are channels; bad input raises
:class:`~drill_twin.errors.AnalysisError` naming the value and what is allowed.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft
from scipy import integrate, signal

from drill_twin.errors import AnalysisError
from drill_twin.signals.validate import (check_corner, check_fs, check_int, check_order,
                                         check_signal)

FloatArray = NDArray[np.float64]


def design_lowpass(fs: float, cutoff: float = 20.0, order: int = 3) -> FloatArray:
    """Design a digital Butterworth low-pass as second-order sections.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz, > 0.
    cutoff : float, optional
        -3 dB frequency in Hz, ``0 < cutoff < fs/2`` (paper: 20 Hz).
    order : int, optional
        Filter order, 1..10 (paper: 3).

    Returns
    -------
    sos : ndarray, shape (ceil(order / 2), 6)
        Second-order sections for :func:`scipy.signal.sosfilt`.

    Raises
    ------
    AnalysisError
        If ``fs``, ``cutoff`` or ``order`` is out of range.
    """
    fs = check_fs(fs)
    cutoff = check_corner(cutoff, fs, 'cutoff')
    order = check_order(order)
    return signal.butter(order, cutoff, btype='lowpass', fs=fs, output='sos')


class StreamingLowpass:
    """Causal Butterworth low-pass for a live multi-channel stream (delayed: compare it only
    with causally filtered signals, docs/design.md, Analysis).

    The state is carried between calls: :meth:`step` (the ``sosfilt`` recursion on Python
    floats), :meth:`process` (blocks of any size) or both mixed give the samples of one
    ``sosfilt`` over the whole record. The first sample sets the state to the steady state
    of a constant input equal to it (``sosfilt_zi(sos) * x0``): no start-up transient.

    Parameters
    ----------
    fs, cutoff, order : float, float, int
        Sampling rate and -3 dB frequency in Hz, Butterworth order: as in
        :func:`design_lowpass` (defaults 20 Hz and 3).
    n_channels : int, optional
        Number of channels. If omitted it is taken from the first sample or block.
    """

    def __init__(self, fs: float, cutoff: float = 20.0, order: int = 3, *,
                 n_channels: int | None = None) -> None:
        self.sos = design_lowpass(fs, cutoff, order)
        self.fs = float(fs)
        self._zi_unit = signal.sosfilt_zi(self.sos)            # (n_sections, 2)
        self._coef = [tuple(row) for row in self.sos.tolist()]
        if n_channels is not None:
            n_channels = check_int(n_channels, 'n_channels', 1)
        self._n_fixed = n_channels
        self.reset()

    def reset(self) -> None:
        """Forget the state; the next sample re-initialises it to steady state."""
        self.n_channels: int | None = self._n_fixed
        self._zi: FloatArray | None = None      # (n_sections, 2, n_channels), for sosfilt
        self._zl: list[list[float]] | None = None   # [channel][2*section + k], for step

    @property
    def initialised(self) -> bool:
        """True once a sample has been seen since construction or :meth:`reset`."""
        return self._zi is not None or self._zl is not None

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

    def process(self, block: ArrayLike) -> FloatArray:
        """Filter the next block of samples.

        Parameters
        ----------
        block : array_like, shape (n,) or (n, n_channels)
            Next ``n`` samples, time on axis 0 (1-D: one channel; ``n`` may be 0).

        Returns
        -------
        ndarray, same shape and unit as ``block``
            Filtered samples.

        Raises
        ------
        AnalysisError
            NaN/inf in the block (state left untouched) or another channel count.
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

    The filter of :func:`design_lowpass` forwards and backwards
    (:func:`scipy.signal.sosfiltfilt`): no delay, but non-causal (not for live data); the
    magnitude is ``|H|**2``, -6 dB at ``cutoff`` with twice the roll-off.

    Parameters
    ----------
    x : array_like, shape (n,) or (n, n_channels)
        Signal, time on axis 0.
    fs, cutoff, order : float, float, int
        Of the underlying filter, as in :func:`design_lowpass` (Hz, Hz, -).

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
    arr = check_signal(x)
    try:
        return signal.sosfiltfilt(sos, arr, axis=0)
    except ValueError as exc:
        raise AnalysisError(
            f'record of {arr.shape[0]} samples is too short for zero-phase filtering '
            f'({exc})') from None


def integration_gain(f: ArrayLike, highpass: float = 0.3, order: int = 2) -> Any:
    """Amplitude factor :func:`integrate_acceleration` applies at frequency ``f`` (Hz).

    ``1 / sqrt(1 + (highpass / f)**(2 * order))``, a Butterworth high-pass magnitude; 0 at DC.
    """
    f_a = np.abs(np.asarray(f, dtype=np.float64))
    with np.errstate(divide='ignore'):
        g = np.where(f_a > 0, 1.0 / np.sqrt(1.0 + (highpass / f_a) ** (2 * order)), 0.0)
    return float(g) if g.ndim == 0 else g


def _dct_highpass(x: FloatArray, fs: float, highpass: float, order: int) -> FloatArray:
    """Zero-phase Butterworth-magnitude high-pass in the DCT-II domain (mirror: no wrap)."""
    n = x.shape[0]
    c = sp_fft.dct(x, type=2, axis=0, norm='ortho')
    gain = integration_gain(np.arange(n) * (fs / (2.0 * n)), highpass, order)
    c *= gain.reshape(-1, *([1] * (x.ndim - 1)))
    return sp_fft.idct(c, type=2, axis=0, norm='ortho')


def integrate_acceleration(a: ArrayLike, fs: float, *, highpass: float | None = 0.3,
                           order: int = 2) -> tuple[FloatArray, FloatArray]:
    """Velocity and displacement from acceleration, with drift control (offline).

    The mean of ``a`` is removed, each trapezoidal integration (to velocity, then
    displacement) is followed by removing its least-squares line (unknown initial value),
    and one zero-phase high-pass of Butterworth magnitude (DCT domain: no wrap-around)
    removes the random-walk drift from each result; its in-band factor is
    :func:`integration_gain`. Keep ``highpass`` a few times below the band of interest;
    results are least reliable within about ``1 / highpass`` s of either end.

    Parameters
    ----------
    a : array_like, shape (n,) or (n, n_channels)
        Acceleration in m/s**2, time on axis 0, uniformly sampled.
    fs : float
        Sampling rate in Hz.
    highpass : float or None, optional
        High-pass corner in Hz (default 0.3); None: line removal only.
    order : int, optional
        Butterworth order of the high-pass (default 2; ``>= 3`` for noisy sensors).

    Returns
    -------
    velocity, displacement : ndarray, same shape as ``a``
        In m/s and m.

    Raises
    ------
    AnalysisError
        On bad parameters, non-finite input, or a record shorter than ``1 / highpass``.
    """
    fs = check_fs(fs)
    order = check_order(order)
    arr = check_signal(a, 'a', min_samples=3)
    n = arr.shape[0]
    if highpass is not None:
        highpass = check_corner(highpass, fs, 'highpass')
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

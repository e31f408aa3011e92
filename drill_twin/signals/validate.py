"""Argument checks of the signal-processing modules: each returns the value coerced (float,
int or float64 array) or raises :class:`~drill_twin.errors.AnalysisError` naming the value
and what is allowed."""
from __future__ import annotations

import math
import operator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drill_twin.errors import AnalysisError

#: Highest Butterworth order accepted.
MAX_ORDER = 10

FloatArray = NDArray[np.float64]


def check_fs(fs: float) -> float:
    """A sampling rate in Hz: finite and > 0."""
    try:
        fs_f = float(fs)
    except (TypeError, ValueError):
        raise AnalysisError(f'fs must be a positive sampling rate in Hz, got {fs!r}') from None
    if not math.isfinite(fs_f) or fs_f <= 0.0:
        raise AnalysisError(f'fs must be a finite sampling rate > 0 Hz, got {fs!r}')
    return fs_f


def check_order(order: int) -> int:
    """A filter order: an integer in 1..MAX_ORDER."""
    try:
        n = operator.index(order)
    except TypeError:
        n = None
    if n is None or isinstance(order, bool) or not 1 <= n <= MAX_ORDER:
        raise AnalysisError(f'order must be an integer in 1..{MAX_ORDER}, got {order!r}')
    return n


def check_int(value: int, name: str, lo: int, hi: float = math.inf) -> int:
    """An integer ``lo <= value <= hi`` (booleans refused)."""
    try:
        v = operator.index(value)
    except TypeError:
        v = None
    if v is None or isinstance(value, bool) or not lo <= v <= hi:
        rng = f'{lo} <= {name}' + ('' if hi == math.inf else f' <= {hi}')
        raise AnalysisError(f'{name} must be an integer, {rng}, got {value!r}')
    return v


def check_corner(value: float, fs: float, name: str) -> float:
    """A filter corner frequency in Hz: ``0 < value < fs / 2``."""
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


def check_signal(x: ArrayLike, name: str = 'x', min_samples: int = 1,
                 max_ndim: int = 2) -> FloatArray:
    """``x`` as a finite, real float64 array, time on axis 0, at least ``min_samples`` long."""
    try:
        arr = np.asarray(x)
        if np.iscomplexobj(arr):
            raise AnalysisError(f'{name} must be real-valued, got dtype {arr.dtype}')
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


def check_spectrum(f: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """A frequency axis (strictly increasing, Hz) and a PSD (>= 0) with as many bins."""
    f_a = check_signal(f, 'f', min_samples=2, max_ndim=1)
    p_a = check_signal(P, 'P', min_samples=2)
    if p_a.shape[0] != f_a.shape[0]:
        raise AnalysisError(f'P has {p_a.shape[0]} frequency bins but f has {f_a.shape[0]}')
    if np.any(np.diff(f_a) <= 0):
        raise AnalysisError('f must be strictly increasing (Hz)')
    if np.any(p_a < 0):
        raise AnalysisError('P must be a power spectral density (>= 0)')
    return f_a, p_a

"""Mergeable accumulators of the segmented (bounded-memory) analysis.

Each takes the samples of a long series one block after another and gives what the
in-memory analysis computes from the whole series (docs/design.md, Analysis, "Bounded
memory"): statistics (Chan's merge of count, mean and squared deviations), Welch PSDs (the
same segments as one ``scipy.signal.welch`` over the whole series, summed), exact order
statistics and percentiles of a series kept in a temporary file (:class:`Spill`), and the
orbit metrics of :func:`~drill_twin.signals.orbit.orbit_metrics` from such a file; and
:func:`summary_differences`, how far two runs' summary.json entries are apart (tests, bench).
"""
from __future__ import annotations

import math
import os
import tempfile
from typing import Callable, Iterator, Optional

import numpy as np

from drill_twin.signals.metrics import SignalStats
from drill_twin.signals.orbit import MIN_CONSISTENCY, OrbitMetrics, STATIONARY_TOL_M, ellipse
from drill_twin.signals.spectra import psd, spectrogram, whirl_psd

#: Rows per block read back from a :class:`Spill` (4 MB of float64 pairs: the passes'
#: temporaries, a few times that, are the same for any length of recording).
BLOCK = 1 << 18
#: Order statistics: candidates are sorted in memory once this few are left.
_SELECT_LIMIT = 1 << 18
_BINS = 4096


class Stats:
    """Mean, std, RMS and peak ``max |y|`` of a series given block by block."""

    def __init__(self) -> None:
        self.n, self.mean, self.m2, self.sq, self.peak = 0, 0.0, 0.0, 0.0, 0.0

    def add(self, y: np.ndarray) -> None:
        if y.size == 0:
            return
        n_b, mean_b = y.size, float(y.mean())
        m2_b = float(np.sum((y - mean_b) ** 2))
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean += delta * n_b / n
        self.m2 += m2_b + delta * delta * self.n * n_b / n
        self.sq += float(np.sum(y * y))
        self.peak = max(self.peak, float(np.max(np.abs(y))))
        self.n = n

    def result(self) -> SignalStats:
        return SignalStats(self.mean, math.sqrt(self.m2 / self.n), math.sqrt(self.sq / self.n),
                           self.peak)


class Welch:
    """Welch PSD (one-sided, or two-sided of ``x + i y`` for the whirl) of a series given
    block by block: the segments of one Welch over the whole series (start at its first
    sample, step ``nperseg - noverlap``, a trailing part segment dropped), each periodogram
    computed by the same :mod:`~drill_twin.signals.spectra` call, averaged at the end."""

    def __init__(self, fs: float, nperseg: int, noverlap: int, window: str,
                 whirl: bool = False) -> None:
        self.fs, self.nperseg, self.noverlap, self.window = fs, nperseg, noverlap, window
        self.whirl = whirl
        self.step = nperseg - noverlap
        self._buf: Optional[np.ndarray] = None
        self.f: Optional[np.ndarray] = None
        self._sum: Optional[np.ndarray] = None
        self.n_segments = 0
        self.n = 0

    def add(self, y: np.ndarray) -> None:
        self.n += y.shape[0]
        buf = y if self._buf is None else np.concatenate([self._buf, y])
        k = (buf.shape[0] - self.noverlap) // self.step if buf.shape[0] >= self.nperseg else 0
        if k > 0:
            use = buf[:(k - 1) * self.step + self.nperseg]
            kw = dict(nperseg=self.nperseg, noverlap=self.noverlap, window=self.window)
            if self.whirl:
                self.f, p = whirl_psd(use.real, use.imag, self.fs, **kw)
            else:
                self.f, p = psd(use, self.fs, **kw)
            self._sum = p * k if self._sum is None else self._sum + p * k
            self.n_segments += k
            buf = buf[k * self.step:]
        self._buf = buf.copy()

    def result(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(f, P) as :func:`~drill_twin.signals.spectra.psd` / ``whirl_psd`` give; None
        before a whole segment."""
        if self._sum is None:
            return None
        return self.f, self._sum / self.n_segments


class Frames:
    """Short-time PSD (:func:`~drill_twin.signals.spectra.spectrogram`) of a series given
    block by block: the columns of one spectrogram over the whole series (``nperseg``
    samples from its first, 75 % overlap), averaged in groups of ``group`` adjacent
    columns (1: as they are). ``t0`` is the time (s) of the series' first sample."""

    def __init__(self, fs: float, nperseg: int, t0: float, group: int = 1) -> None:
        self.fs, self.nperseg, self.group = fs, nperseg, max(1, int(group))
        self.noverlap = 3 * nperseg // 4
        self.step = nperseg - self.noverlap
        self._buf: Optional[np.ndarray] = None
        self._t0 = t0                              # time of the buffer's first sample
        self.f: Optional[np.ndarray] = None
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self.t: list[np.ndarray] = []
        self.S: list[np.ndarray] = []

    def add(self, y: np.ndarray) -> None:
        buf = y if self._buf is None else np.concatenate([self._buf, y])
        k = (buf.shape[0] - self.noverlap) // self.step if buf.shape[0] >= self.nperseg else 0
        if k > 0:
            use = buf[:(k - 1) * self.step + self.nperseg]
            self.f, t, sxx = spectrogram(use, self.fs, nperseg=self.nperseg,
                                         noverlap=self.noverlap)
            self._pending.append((t + self._t0, sxx))
            buf = buf[k * self.step:]
            self._t0 += k * self.step / self.fs
            self._flush(final=False)
        self._buf = buf.copy()

    def _flush(self, final: bool) -> None:
        t = np.concatenate([p[0] for p in self._pending]) if self._pending else np.empty(0)
        if t.size == 0:
            return
        sxx = np.concatenate([p[1] for p in self._pending], axis=-1)
        m = t.size // self.group if not final else math.ceil(t.size / self.group)
        done = min(m * self.group, t.size)
        if self.group == 1:
            self.t.append(t[:done])
            self.S.append(sxx[..., :done])
        else:
            for j in range(m):
                sl = slice(j * self.group, min((j + 1) * self.group, t.size))
                self.t.append(np.array([t[sl].mean()]))
                self.S.append(sxx[..., sl].mean(axis=-1, keepdims=True))
        self._pending = [(t[done:], sxx[..., done:])] if done < t.size else []

    def result(self) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(f, t, S) as :func:`~drill_twin.signals.spectra.spectrogram` with the times
        shifted by ``t0``; None before a whole segment."""
        self._flush(final=True)
        if self.f is None or not self.t:
            return None
        return self.f, np.concatenate(self.t), np.concatenate(self.S, axis=-1)


class Spill:
    """Float64 rows of ``width`` columns appended to a temporary file and read back in
    blocks: the series an order statistic or the orbit metrics need whole, off the heap."""

    def __init__(self, width: int, directory: Optional[str] = None) -> None:
        self.width = width
        fd, self.path = tempfile.mkstemp(prefix='drill_twin_spill_', suffix='.f8',
                                         dir=directory)
        self._file = os.fdopen(fd, 'w+b')
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=np.float64).reshape(-1, self.width)
        self._file.write(rows.tobytes())
        self.n += rows.shape[0]

    def blocks(self, stop: Optional[int] = None, block: int = BLOCK
               ) -> Iterator[np.ndarray]:
        """Rows ``0 .. stop`` (default all), ``block`` rows at a time, shape (m, width)."""
        self._file.flush()
        stop = self.n if stop is None else min(int(stop), self.n)
        self._file.seek(0)
        done = 0
        while done < stop:
            m = min(block, stop - done)
            data = np.fromfile(self._file, dtype=np.float64, count=m * self.width)
            yield data.reshape(m, self.width)
            done += m

    def close(self) -> None:
        self._file.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


def order_statistic(blocks: Callable[[], Iterator[np.ndarray]], k: int) -> float:
    """The ``k``-th smallest (0-based) of the values ``blocks()`` yields, exactly.

    Histogram refinement: each pass bins the remaining candidates (a monotone map of the
    value, so a bin is a value interval) and keeps the bin holding rank ``k``, until few
    enough are left to sort.
    """
    levels: list[tuple[float, float, int]] = []     # (origin, scale, bin kept) per pass

    def candidates(c: np.ndarray) -> np.ndarray:
        for origin, scale, j in levels:
            c = c[_bin(c, origin, scale) == j]
        return c

    lo, hi, total = math.inf, -math.inf, 0
    for c in blocks():
        if c.size:
            lo, hi, total = min(lo, float(c.min())), max(hi, float(c.max())), total + c.size
    if not 0 <= k < total:
        raise IndexError(f'rank {k} of {total} values')
    if lo == hi:
        return lo
    below = 0
    while total > _SELECT_LIMIT and hi > lo and math.isfinite(_BINS / (hi - lo)):
        scale = _BINS / (hi - lo)
        counts = np.zeros(_BINS, dtype=np.int64)
        for c in blocks():
            counts += np.bincount(_bin(candidates(c.ravel()), lo, scale), minlength=_BINS)
        cum = np.cumsum(counts)
        j = int(np.searchsorted(cum, k - below, side='right'))
        levels.append((lo, scale, j))
        if counts[j] == total:            # no progress (rounding): sort what is left
            break
        below += int(cum[j - 1]) if j else 0
        total = int(counts[j])
        lo, hi = lo + j / scale, lo + (j + 1) / scale
    got = np.sort(np.concatenate([candidates(c.ravel()) for c in blocks()]))
    return float(got[k - below])


def _bin(c: np.ndarray, origin: float, scale: float) -> np.ndarray:
    return np.clip(((c - origin) * scale).astype(np.int64), 0, _BINS - 1)


def percentile(blocks: Callable[[], Iterator[np.ndarray]], n: int, q: float) -> float:
    """``np.percentile(values, q)`` (linear method) of the ``n`` values ``blocks()`` yields."""
    quantile = q / 100.0
    h = (n - 1) * quantile                    # numpy's virtual index, linear method
    i = int(math.floor(h))
    gamma = h - i
    a = order_statistic(blocks, min(max(i, 0), n - 1))
    b = order_statistic(blocks, min(i + 1, n - 1)) if gamma > 0 else a
    diff = b - a
    return b - diff * (1 - gamma) if gamma >= 0.5 else a + diff * gamma


def _theta_blocks(spill: Spill, cx: float, cy: float) -> Iterator[np.ndarray]:
    """``np.unwrap(np.arctan2(y - cy, x - cx))`` of the spilled orbit, block by block."""
    prev_raw = prev_unwrapped = None
    for b in spill.blocks():
        raw = np.arctan2(b[:, 1] - cy, b[:, 0] - cx)
        if prev_raw is None:
            out = np.unwrap(raw)
        else:
            out = np.unwrap(np.concatenate([[prev_raw], raw]))[1:] + (prev_unwrapped - prev_raw)
        prev_raw, prev_unwrapped = float(raw[-1]), float(out[-1])
        yield out


def _theta_pass(spill: Spill, cx: float, cy: float) -> tuple[float, float, float]:
    """First and last unwrapped angle and the travel ``sum |dtheta|``."""
    first = last = None
    travel = 0.0
    for th in _theta_blocks(spill, cx, cy):
        if first is None:
            first = float(th[0])
        else:
            travel += abs(float(th[0]) - last)
        travel += float(np.abs(np.diff(th)).sum())
        last = float(th[-1])
    return first, last, travel


def _whole_turns(spill: Spill, cx: float, cy: float, first: float, last: float
                 ) -> tuple[int, float]:
    sign = 1.0 if last >= first else -1.0
    n_turns = int(((last - first) * sign) // (2.0 * math.pi))
    if n_turns < 1:
        return 0, math.nan
    target = 2.0 * math.pi * n_turns
    offset, prev = 0, None
    for th in _theta_blocks(spill, cx, cy):
        swept = (th - first) * sign
        hit = np.flatnonzero(swept >= target)
        if hit.size:
            k = int(hit[0])
            before = prev if k == 0 else float(swept[k - 1])
            return n_turns, offset + k - 1 + (target - before) / (float(swept[k]) - before)
        prev = float(swept[-1])
        offset += th.size
    return 0, math.nan          # pragma: no cover - the last angle reaches the target


def _mean_xy(spill: Spill, stop: Optional[int] = None) -> tuple[float, float]:
    sx, sy = Stats(), Stats()
    for b in spill.blocks(stop):
        sx.add(b[:, 0])
        sy.add(b[:, 1])
    return sx.mean, sy.mean


def spilled_orbit_metrics(spill: Spill, fs: float,
                          stationary_tol_m: float = STATIONARY_TOL_M) -> OrbitMetrics:
    """:func:`~drill_twin.signals.orbit.orbit_metrics` (``fs`` given) of the (x, y) rows of
    ``spill``, the same steps pass by pass: percentiles exact, sums merged by block."""
    n = spill.n
    r = Stats()
    for b in spill.blocks():
        r.add(np.hypot(b[:, 0], b[:, 1]))
    cx, cy = _mean_xy(spill)
    first, last, travel = _theta_pass(spill, cx, cy)
    consistency = abs(last - first) / travel if travel > 0 else 0.0
    stop = None
    n_turns, k_turns = _whole_turns(spill, cx, cy, first, last)
    if consistency >= MIN_CONSISTENCY and n_turns >= 1:
        for _ in range(2):
            stop = max(int(round(k_turns)), 3)
            cx, cy = _mean_xy(spill, stop)
            first, last, travel = _theta_pass(spill, cx, cy)
            n_turns, k_turns = _whole_turns(spill, cx, cy, first, last)
            if n_turns < 1:
                break
        consistency = abs(last - first) / travel if travel > 0 else 0.0
    m = 0
    sums = np.zeros(5)
    d_max, d_sum = 0.0, 0.0
    for b in spill.blocks():
        dx, dy = b[:, 0] - cx, b[:, 1] - cy
        d = np.hypot(dx, dy)
        d_max, d_sum = max(d_max, float(d.max())), d_sum + float(d.sum())
    for b in spill.blocks(stop):
        dx, dy = b[:, 0] - cx, b[:, 1] - cy
        sums += (dx.sum(), dy.sum(), (dx * dx).sum(), (dy * dy).sum(), (dx * dy).sum())
        m += dx.size
    mx, my = sums[0] / m, sums[1] / m
    cov = np.array([[sums[2] / m - mx * mx, sums[4] / m - mx * my],
                    [sums[4] / m - mx * my, sums[3] / m - my * my]])
    semi_minor, semi_major, angle = ellipse(cov)
    stationary = d_max <= stationary_tol_m
    aspect = math.nan if stationary else semi_minor / semi_major
    swept = last - first
    whirls = not stationary and consistency >= MIN_CONSISTENCY
    direction = ('forward' if swept > 0 else 'backward') if whirls else 'none'
    duration = (n - 1) / fs
    if not whirls:
        freq = 0.0
    elif n_turns >= 1:
        i0 = int(math.floor(k_turns))
        t_end = (((i0 + 1) / fs - i0 / fs) * (k_turns - i0) + i0 / fs)
        freq = math.copysign(n_turns, swept) / t_end
    else:
        freq = swept / (2.0 * math.pi * duration)

    def radii() -> Iterator[np.ndarray]:
        for b in spill.blocks():
            yield np.hypot(b[:, 0], b[:, 1])

    rs = r.result()
    return OrbitMetrics(cx, cy, rs.mean, rs.std, percentile(radii, n, 5),
                        percentile(radii, n, 95), rs.peak, d_sum / n, semi_major,
                        semi_minor, angle, aspect, direction, freq, consistency, n, duration)


def _scale(a: dict, path: tuple[str, ...], value: float) -> float:
    """What a difference at ``path`` is measured against (never below |value|)."""
    scale = abs(value)
    if len(path) >= 2 and path[0] == 'signals':
        rms = a['signals'][path[1]].get('rms')
        if isinstance(rms, float):
            scale = max(scale, rms)
    elif path and path[0].startswith('orbit') and path[-1].endswith('_m'):
        scale = max(scale, a[path[0]]['clearance_m'])
    elif path and path[-1] in ('major_axis_angle_rad',):
        scale = max(scale, math.pi)
    if path and (path[-1].endswith(('_fraction', '_ratio', '_error', '_shares', '_order'))
                 or path[-1] in ('whirl_consistency', 'aspect_ratio')):
        scale = max(scale, 1.0)          # a share or ratio: differences of it, not relative
    return scale


def summary_differences(a: dict, b: dict) -> dict[str, float]:
    """Scaled difference of every number of two runs' summaries (key -> difference);
    a key in one only, or a differing string, is infinite (``settings.streaming`` skipped)."""
    out: dict[str, float] = {}

    def walk(x, y, path):
        key = '.'.join(map(str, path))
        if isinstance(x, dict) and isinstance(y, dict):
            for k in set(x) | set(y):
                if path == ('settings',) and k == 'streaming':
                    continue
                if k not in x or k not in y:
                    out[f'{key}.{k}'] = math.inf
                else:
                    walk(x[k], y[k], path + (k,))
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y)):
                walk(u, v, path + (i,))
        elif (isinstance(x, float) and isinstance(y, (int, float))
              and not isinstance(y, bool)):
            d = abs(x - y)
            if d:
                out[key] = d / _scale(a, tuple(p for p in path if isinstance(p, str)),
                                      x)
        elif x != y:
            out[key] = math.inf
    walk(a, b, ())
    return out

"""Sample buffers of the live analysis: ordering, drop and gap policy, causal low-pass.

On the stamps (integer ns): non-finite, duplicate and out-of-order samples are dropped and
counted, so buffers stay strictly increasing; an interval over ``GAP_FACTOR`` nominal
periods is a gap (counted), over ``RESET_GAP_PERIODS`` it restarts the filter. The nominal
period is ``1 / sample_rate`` or (``sample_rate = 0``) the median of the first ``PREROLL``
intervals, re-estimated every 1024 samples; filtered samples are released once it is known.
"""
from __future__ import annotations

import math
from typing import Iterable, Optional, Protocol

import numpy as np

from drill_twin.contract.units import NS_PER_S as NS
from drill_twin.errors import AnalysisError, ConfigError
from drill_twin.signals.dsp import StreamingLowpass

#: Status of :meth:`SampleBuffer.append`.
ACCEPTED, GAP, NAN, DUPLICATE, OUT_OF_ORDER = 'accepted', 'gap', 'nan', 'duplicate', \
    'out_of_order'
PREROLL = 16
GAP_FACTOR = 1.5
RESET_GAP_PERIODS = 10
#: Data-quality counters of every buffer.
COUNTERS = ('accepted', 'nan', 'duplicate', 'out_of_order', 'gaps', 'missing')


class StreamSettings(Protocol):
    """What a :class:`FilteredStream` reads of its settings."""

    cutoff: float     # Hz
    order: int
    sample_rate: float    # Hz, 0 = estimate
    window: float     # s

    def check_rate(self, fs: float, what: str = ...) -> None:
        """Raise ConfigError unless the cut-off is below ``fs / 2``."""


class SampleBuffer:
    """Strictly time-ordered samples of an n-channel stream; keeps the last ``span_s``.

    Parameters
    ----------
    n_channels, span_s : int, float
        Values per sample; history kept before the newest sample, s.
    nominal_rate : float, optional
        Sample rate in Hz; None or 0 estimates it (median interval) from the data.
    """

    def __init__(self, n_channels: int, span_s: float,
                 nominal_rate: Optional[float] = None) -> None:
        self.n_channels = int(n_channels)
        self.span_ns = int(span_s * NS)
        self._t = np.empty(1024, dtype=np.int64)
        self._x = np.empty((1024, self.n_channels), dtype=np.float64)
        self._len = 0
        self._fixed = bool(nominal_rate)
        self.dt_ns: Optional[float] = NS / nominal_rate if nominal_rate else None
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.last_interval_ns = 0

    def __len__(self) -> int:
        return self._len

    @property
    def rate_hz(self) -> Optional[float]:
        """Nominal sample rate, Hz (None until known)."""
        return NS / self.dt_ns if self.dt_ns else None

    def append(self, t_ns: int, values: Iterable[float]) -> str:
        """Add one sample; return ACCEPTED, GAP, NAN, DUPLICATE or OUT_OF_ORDER."""
        vals = [float(v) for v in values]
        if len(vals) != self.n_channels:
            raise AnalysisError(f'sample has {len(vals)} values, the stream carries '
                                f'{self.n_channels}')
        if not all(map(math.isfinite, vals)):
            self.counts['nan'] += 1
            return NAN
        t_ns = int(t_ns)
        status = ACCEPTED
        n = self._len
        if n:
            last = int(self._t[n - 1])
            if t_ns <= last:
                status = DUPLICATE if t_ns == last else OUT_OF_ORDER
                self.counts[status] += 1
                return status
            dt = t_ns - last
            self.last_interval_ns = dt
            if self.dt_ns and dt > GAP_FACTOR * self.dt_ns:
                self.counts['gaps'] += 1
                self.counts['missing'] += max(0, int(round(dt / self.dt_ns)) - 1)
                status = GAP
        if n == self._t.shape[0]:
            n = self._make_room()
        self._t[n] = t_ns
        self._x[n] = vals
        self._len = n + 1
        self.counts['accepted'] += 1
        accepted = self.counts['accepted']
        if not self._fixed and (accepted == PREROLL + 1 or accepted % 1024 == 0):
            tail = self._t[max(0, self._len - 1025):self._len]
            self.dt_ns = float(np.median(np.diff(tail)))
        return status

    def _make_room(self) -> int:
        n = self._len
        cut = int(np.searchsorted(self._t[:n], self._t[n - 1] - self.span_ns, 'left'))
        if cut > n // 4:  # enough stale samples: drop them
            keep = n - cut
            self._t[:keep] = self._t[cut:n]
            self._x[:keep] = self._x[cut:n]
            self._len = keep
            return keep
        size = 2 * self._t.shape[0]          # rows past n are never read
        self._t = np.resize(self._t, size)
        self._x = np.resize(self._x, (size, self.n_channels))
        return n

    def view(self, span_ns: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (stamps in ns, values) of the last ``span_ns`` (all if None)."""
        n = self._len
        t = self._t[:n]
        i0 = 0
        if span_ns is not None and n:
            i0 = int(np.searchsorted(t, t[-1] - span_ns, 'left'))
        return t[i0:].copy(), self._x[i0:n].copy()

    def set_span(self, span_s: float) -> None:
        """Change how much history is kept, s."""
        self.span_ns = int(span_s * NS)

    def clear(self) -> None:
        """Forget the samples (not the counters, nor the nominal period)."""
        self._len = 0


class FilteredStream:
    """An x-y stream low-passed on arrival; raw and filtered samples both buffered.

    Parameters
    ----------
    settings : StreamSettings
        E.g. :class:`drill_twin.analysis.live.AnalysisSettings`.
    n_channels, label : int, str
        Values per sample (2: x, y); name in error messages (e.g. the topic).
    """

    def __init__(self, settings: StreamSettings, n_channels: int = 2,
                 label: str = 'stream') -> None:
        self.label = label
        self.n_channels = n_channels
        span = settings.window + 1.0
        self.raw = SampleBuffer(n_channels, span, settings.sample_rate or None)
        self.filtered = SampleBuffer(n_channels, span, settings.sample_rate or None)
        self.settings = settings
        self._lp: Optional[StreamingLowpass] = None
        self._pending: list[tuple[int, list[float]]] = []
        self.error: Optional[str] = None
        self.resets = 0

    @property
    def fs(self) -> Optional[float]:
        """Sample rate the filter was designed for, Hz (None before the pre-roll ends)."""
        return self._lp.fs if self._lp is not None else None

    def reconfigure(self, settings: StreamSettings) -> None:
        """Apply new settings; a new filter design restarts the filtered stream."""
        old, self.settings = self.settings, settings
        for buf in (self.raw, self.filtered):
            buf.set_span(settings.window + 1.0)
        design = (settings.cutoff, settings.order, settings.sample_rate)
        if (old.cutoff, old.order, old.sample_rate) != design:
            if settings.sample_rate:
                self.raw.dt_ns = NS / settings.sample_rate
            self._lp = None
            self.error = None
            self.filtered.clear()

    def _design(self) -> bool:
        fs = self.settings.sample_rate or self.raw.rate_hz
        if fs is None or (not self.settings.sample_rate
                          and self.raw.counts['accepted'] <= PREROLL):
            return False
        try:
            self.settings.check_rate(fs, self.label)
            self._lp = StreamingLowpass(fs, self.settings.cutoff, self.settings.order,
                                        n_channels=self.n_channels)
        except (ConfigError, AnalysisError) as exc:
            self.error = str(exc)
            return False
        self.error = None
        return True

    def push(self, t_ns: int, values: Iterable[float]) -> list[tuple[int, np.ndarray]]:
        """Add one raw sample; return the filtered samples released, ``[(t_ns, y)]``.

        Normally one sample; none for a dropped sample or during the pre-roll; the whole
        pre-roll at once when it ends.
        """
        vals = [float(v) for v in values]
        status = self.raw.append(t_ns, vals)
        if status in (NAN, DUPLICATE, OUT_OF_ORDER):
            return []
        if self._lp is None:
            if self.error is not None:  # bad design (cutoff >= fs/2): wait for new settings
                return []
            self._pending.append((int(t_ns), vals))
            if not self._design():
                if self.error is not None:
                    self._pending.clear()
                return []
            ts, vs = zip(*self._pending)
            self._pending.clear()
            out = list(zip(ts, self._lp.process(np.array(vs))))
            for t, y in out:
                self.filtered.append(t, y)
            return out
        if status == GAP and self.raw.dt_ns and \
                self.raw.last_interval_ns > RESET_GAP_PERIODS * self.raw.dt_ns:
            self._lp.reset()
            self.resets += 1
        y = self._lp.step(vals)
        self.filtered.append(t_ns, y)
        return [(int(t_ns), y)]

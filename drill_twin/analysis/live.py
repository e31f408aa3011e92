"""Live analysis of the rig and twin streams: the ROS-free core of the ``analysis`` node.

Streams (names used in metrics and PSD rows; the node maps topics onto them):

* ``rig_accel``, ``twin_accel`` -- x-y acceleration, m/s^2. Each is low-pass filtered on
  arrival by a causal Butterworth (:class:`~drill_twin.signals.dsp.StreamingLowpass`,
  3rd order, 20 Hz by default as in the paper; state carried between samples), and the
  filtered samples are what the spectra and the residual use.
* ``truth``, ``twin_state`` -- x-y rotor-centre position, m (orbit metrics, spectra).
* ``drive`` -- drive speed, rad/s (the synchronous frequency ``|mean speed| / 2 pi``).

Sample policy (per stream, on the sample *stamps*, integer ns):

* a sample with a NaN/inf component is dropped and counted (``nan``);
* a stamp equal to the last accepted one is a duplicate, an earlier one is out of order:
  both are dropped and counted (``duplicate``, ``out_of_order``) -- the buffers stay
  strictly increasing, which the orbit and spectrum code require;
* an interval longer than ``GAP_FACTOR`` nominal periods is a gap: the sample is kept,
  the gap and the samples missing in it are counted; after a gap of more than
  ``RESET_GAP_PERIODS`` periods the filter restarts from the steady state of the next
  sample instead of ringing on the jump;
* the drive state (a timer-driven ~100 Hz status) has its gaps counted, not warned about;
* the nominal period is ``1 / sample_rate`` or, with ``sample_rate = 0``, the median
  interval of the first ``PREROLL`` intervals (re-estimated every 1024 samples); the
  first filtered samples are released once it is known (a 16-sample pre-roll).

Every ``period`` s :meth:`LiveAnalyzer.analyse` looks at the last ``window`` s of each
stream: the samples are linearly interpolated onto a uniform grid (bridging gaps and
dropped samples), Welch PSDs (:func:`~drill_twin.signals.dsp.psd`: 10 s Hann segments, 0.1 Hz
bins, or one periodogram of a shorter record) are put on the frequency axis of the first
available stream (``rig_accel`` first), the dominant frequency, the synchronous ratio at
the drive frequency, the orbit metrics and the residuals rig - twin are computed, and a
status (OK / WARN / ERROR with reasons) is derived.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
import math
from typing import Any, Iterable, Mapping, Optional

import numpy as np

from drill_twin.config import check_value
from drill_twin.signals.dsp import find_peaks_spectrum, psd, StreamingLowpass, synchronous_ratio
from drill_twin.errors import AnalysisError, ConfigError
from drill_twin.signals.orbit import orbit_metrics

__all__ = ['AnalysisResult', 'AnalysisSettings', 'FilteredStream', 'LiveAnalyzer',
           'PSD_ROWS', 'SampleBuffer', 'settings_specs', 'OK', 'WARN', 'ERROR']

NS = 1_000_000_000
OK, WARN, ERROR = 0, 1, 2
#: Status of :meth:`SampleBuffer.append`.
ACCEPTED, GAP, NAN, DUPLICATE, OUT_OF_ORDER = 'accepted', 'gap', 'nan', 'duplicate', \
    'out_of_order'
PREROLL = 16
GAP_FACTOR = 1.5
RESET_GAP_PERIODS = 10
#: Peaks below this frequency (Hz) are drift, not whirl.
MIN_PEAK_HZ = 0.2
#: Shortest record (s) analysed (or the whole window if shorter).
MIN_SPAN_S = 1.0
ACCEL_STREAMS = ('rig_accel', 'twin_accel')
POSITION_STREAMS = ('truth', 'twin_state')
#: Rows of the PSD matrix (``/analysis/psd``): the frequency axis, then x and y of each
#: stream; rows of a stream without data are NaN.
PSD_ROWS = ('frequency_hz', 'rig_accel_x', 'rig_accel_y', 'twin_accel_x', 'twin_accel_y',
            'truth_x', 'truth_y', 'twin_state_x', 'twin_state_y')
_ORBIT_KEYS = ('mean_radius_m', 'radial_spread_m', 'orbit_radius_m', 'max_radius_m',
               'aspect_ratio', 'whirl_direction', 'whirl_frequency_hz')
_COUNTERS = ('accepted', 'nan', 'duplicate', 'out_of_order', 'gaps', 'missing')


def _s(default: Any, unit: str, lo: float, hi: float, desc: str,
       lo_open: bool = False) -> Any:
    return field(default=default, metadata=dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open,
                                                hi_open=False, desc=desc, choices=None))


@dataclass(frozen=True)
class AnalysisSettings:
    """Analysis parameters (the analysis node's ROS parameters), validated on construction.

    Raises
    ------
    ConfigError
        A value out of range; the message names the key, the value and the range.
    """

    cutoff: float = _s(20.0, 'Hz', 0.0, 10000.0, 'low-pass cut-off; must be below half the '
                       'sample rate (paper: 20 Hz)', lo_open=True)
    order: int = _s(3, '-', 1, 10, 'Butterworth low-pass order (paper: 3)')
    period: float = _s(1.0, 's', 0.05, 60.0, 'analysis (PSD, metrics, status) period')
    window: float = _s(10.0, 's', 0.5, 600.0, 'analysis window: the last window s of data')
    residual_warn: float = _s(0.5, '-', 0.0, 100.0, 'relative RMS residual rig - twin '
                              '(accel and position) above which the status is WARN')
    sample_rate: float = _s(0.0, 'Hz', 0.0, 100000.0, 'nominal sample rate of the streams; '
                            '0 estimates it from the first samples')
    psd_max_frequency: float = _s(50.0, 'Hz', 0.0, 100000.0, 'highest frequency in the '
                                  'published PSD', lo_open=True)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = check_value(f.name, getattr(self, f.name), f.metadata, f.default)
            object.__setattr__(self, f.name, value)

    def check_rate(self, fs: float, what: str = 'the stream') -> None:
        """Raise ConfigError unless ``cutoff < fs / 2``."""
        if not self.cutoff < fs / 2:
            raise ConfigError(
                f'cutoff = {self.cutoff!r} is out of range: allowed range (0, {fs / 2:g}) Hz '
                f'(below half the {fs:g} Hz sample rate of {what})')


def settings_specs() -> dict[str, tuple[Any, dict]]:
    """``name -> (default, metadata)`` of every setting (for ROS parameter descriptors)."""
    return {f.name: (f.default, dict(f.metadata)) for f in fields(AnalysisSettings)}


# ----------------------------------------------------------------------------- buffers

class SampleBuffer:
    """Strictly time-ordered samples of an n-channel stream; keeps the last ``span_s``.

    Parameters
    ----------
    n_channels : int
        Values per sample.
    span_s : float
        Samples older than ``span_s`` before the newest one may be discarded, in s.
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
        self.counts = dict.fromkeys(_COUNTERS, 0)
        self.last_interval_ns = 0

    def __len__(self) -> int:
        return self._len

    @property
    def last_t(self) -> Optional[int]:
        """Newest accepted stamp, ns (None while empty)."""
        return int(self._t[self._len - 1]) if self._len else None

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
                kind = 'duplicate' if t_ns == last else 'out_of_order'
                self.counts[kind] += 1
                return DUPLICATE if t_ns == last else OUT_OF_ORDER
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
        size = 2 * self._t.shape[0]
        self._t = np.resize(self._t, size)
        x = np.empty((size, self.n_channels))
        x[:n] = self._x[:n]
        self._x = x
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
    settings : AnalysisSettings
        ``cutoff``, ``order``, ``sample_rate``, ``window`` are used.
    n_channels : int
        Values per sample (2: x, y).
    label : str
        Name used in error messages (e.g. the topic).
    """

    def __init__(self, settings: AnalysisSettings, n_channels: int = 2,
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

    def reconfigure(self, settings: AnalysisSettings) -> None:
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
            ts = [t for t, _ in self._pending]
            ys = self._lp.process(np.array([v for _, v in self._pending]))
            self._pending.clear()
            out = list(zip(ts, ys))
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


# ----------------------------------------------------------------------------- analysis

@dataclass
class AnalysisResult:
    """What one analysis pass found.

    Attributes
    ----------
    frequency_hz : ndarray
        Common frequency axis of the spectra, Hz (empty when no stream had enough data).
    psd : dict
        ``PSD_ROWS[1:]`` name -> PSD on ``frequency_hz``: (m/s^2)^2/Hz for the
        accelerations, m^2/Hz for the positions; NaN rows for streams without data.
    metrics : dict
        Named numbers (and the whirl directions), units in the key names.
    level : int
        OK, WARN or ERROR.
    messages : list of str
        Why the level is not OK.
    """

    frequency_hz: np.ndarray
    psd: dict
    metrics: dict
    level: int = OK
    messages: list = field(default_factory=list)

    def psd_matrix(self) -> np.ndarray:
        """(len(PSD_ROWS), n_bins) array: row 0 the frequencies, then PSD_ROWS[1:]."""
        return np.vstack([self.frequency_hz] + [self.psd[r] for r in PSD_ROWS[1:]])

    @property
    def summary(self) -> str:
        """One line: 'OK' or the reasons joined by '; '."""
        return '; '.join(self.messages) if self.messages else 'OK'


def _uniform(t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float]:
    """Resample onto a uniform grid at the median rate: (values, fs in Hz)."""
    dt = float(np.median(np.diff(t)))
    fs = NS / dt
    rel = (t - t[0]).astype(np.float64)
    n = int(rel[-1] // dt) + 1
    grid = np.arange(n) * dt
    return np.column_stack([np.interp(grid, rel, x[:, k]) for k in range(x.shape[1])]), fs


def _residual(a: tuple, b: tuple) -> Optional[tuple[float, float]]:
    """RMS of a - b (b interpolated on a's stamps over the overlap) and RMS(a - b)/RMS(a)."""
    (ta, xa), (tb, xb) = a, b
    if len(ta) < 2 or len(tb) < 2:
        return None
    lo, hi = max(ta[0], tb[0]), min(ta[-1], tb[-1])
    sel = (ta >= lo) & (ta <= hi)
    if sel.sum() < 16:
        return None
    t_rel = (ta[sel] - lo).astype(np.float64)
    tb_rel = (tb - lo).astype(np.float64)
    xb_i = np.column_stack([np.interp(t_rel, tb_rel, xb[:, k]) for k in range(xb.shape[1])])
    d = xa[sel] - xb_i
    rms = math.sqrt(float(np.mean(np.sum(d * d, axis=1))))
    ref = math.sqrt(float(np.mean(np.sum(xa[sel] ** 2, axis=1))))
    return rms, (rms / ref if ref > 0 else math.nan)


class LiveAnalyzer:
    """Buffers, filters and periodic analysis of the rig and twin streams.

    Parameters
    ----------
    settings : AnalysisSettings, optional
    labels : mapping, optional
        Stream name -> label for messages (the node passes its topic names).
    """

    def __init__(self, settings: Optional[AnalysisSettings] = None,
                 labels: Optional[Mapping[str, str]] = None) -> None:
        self.settings = settings or AnalysisSettings()
        self.labels = {n: n for n in ACCEL_STREAMS + POSITION_STREAMS + ('drive',)}
        self.labels.update(labels or {})
        s = self.settings
        self.accel = {n: FilteredStream(s, 2, self.labels[n]) for n in ACCEL_STREAMS}
        self.position = {n: SampleBuffer(2, s.window + 1.0, s.sample_rate or None)
                         for n in POSITION_STREAMS}
        # the drive state comes at its own rate (~100 Hz): always estimated
        self.drive = SampleBuffer(1, s.window + 1.0)
        self._seen = {n: dict(b.counts) for n, b in self._buffers().items()}

    def _buffers(self) -> dict[str, SampleBuffer]:
        out = {n: s.raw for n, s in self.accel.items()}
        out.update(self.position)
        out['drive'] = self.drive
        return out

    # -- input ----------------------------------------------------------------------------
    def add_accel(self, name: str, t_ns: int, x: float, y: float) -> list:
        """Add an acceleration sample (m/s^2); return the filtered samples released."""
        return self.accel[name].push(t_ns, (x, y))

    def add_position(self, name: str, t_ns: int, x: float, y: float) -> str:
        """Add a rotor-centre position sample (m)."""
        return self.position[name].append(t_ns, (x, y))

    def add_drive_speed(self, t_ns: int, speed: float) -> str:
        """Add a drive-speed sample (rad/s)."""
        return self.drive.append(t_ns, (speed,))

    def reconfigure(self, settings: AnalysisSettings) -> None:
        """Apply new settings (a new filter design restarts the filtered streams)."""
        self.settings = settings
        for stream in self.accel.values():
            stream.reconfigure(settings)
        for buf in list(self.position.values()) + [self.drive]:
            buf.set_span(settings.window + 1.0)

    def stream_rate(self) -> Optional[float]:
        """Sample rate of the first accel stream whose rate is known, Hz."""
        for stream in self.accel.values():
            if stream.fs or stream.raw.rate_hz:
                return stream.fs or stream.raw.rate_hz
        return None

    # -- analysis -------------------------------------------------------------------------
    def analyse(self) -> AnalysisResult:
        """Spectra, metrics, residuals and status over the last ``window`` s."""
        s = self.settings
        window_ns = int(s.window * NS)
        min_span_ns = int(min(MIN_SPAN_S, s.window) * NS)
        metrics: dict[str, Any] = {'window_s': s.window}
        errors: list[str] = []
        problems: list[str] = []

        data = {n: st.filtered.view(window_ns) for n, st in self.accel.items()}
        data.update({n: b.view(window_ns) for n, b in self.position.items()})
        spectra: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, (t, x) in data.items():
            metrics[f'{name}_samples_in_window'] = int(len(t))
            if len(t) < 16 or t[-1] - t[0] < min_span_ns:
                continue
            metrics[f'{name}_span_s'] = (t[-1] - t[0]) / NS
            metrics[f'{name}_rms'] = math.sqrt(float(np.mean(np.sum(x * x, axis=1))))
            try:
                xu, fs = _uniform(t, x)
                metrics[f'{name}_rate_hz'] = fs
                spectra[name] = psd(xu, fs)
            except AnalysisError as exc:
                errors.append(f'{self.labels[name]}: {exc}')
        for name, stream in self.accel.items():
            if stream.error:
                errors.append(stream.error)

        # drive frequency
        t_d, v_d = self.drive.view(window_ns)
        f_drive = math.nan
        if len(t_d):
            speed = float(np.mean(v_d[:, 0]))
            f_drive = abs(speed) / (2 * math.pi)
            metrics['drive_speed_rad_s'] = speed
        else:
            problems.append(f'no data on {self.labels["drive"]}: no synchronous ratio')
        metrics['drive_frequency_hz'] = f_drive

        # spectra on a common axis, dominant frequency, synchronous ratio
        freq = np.empty(0)
        for name in ACCEL_STREAMS + POSITION_STREAMS:
            if name in spectra:
                f0 = spectra[name][0]
                freq = f0[f0 <= s.psd_max_frequency]
                break
        rows = {}
        for name in ACCEL_STREAMS + POSITION_STREAMS:
            for k, axis in enumerate('xy'):
                if name in spectra:
                    f, p = spectra[name]
                    rows[f'{name}_{axis}'] = np.interp(freq, f, p[:, k], left=np.nan,
                                                       right=np.nan)
                else:
                    rows[f'{name}_{axis}'] = np.full(freq.shape, np.nan)
            dom = ratio = math.nan
            if name in spectra:
                f, p = spectra[name]
                total = p.sum(axis=1)
                try:
                    peaks = find_peaks_spectrum(f, total, n=1, min_freq=MIN_PEAK_HZ)
                    if peaks:
                        dom = peaks[0][0]
                    if math.isfinite(f_drive) and 0.1 < f_drive <= f[-1]:
                        ratio = float(synchronous_ratio(f, total, f_drive))
                except AnalysisError as exc:
                    errors.append(f'{self.labels[name]}: {exc}')
            metrics[f'{name}_dominant_frequency_hz'] = dom
            metrics[f'{name}_synchronous_ratio'] = ratio

        # orbits
        for name in POSITION_STREAMS:
            t, x = data[name]
            if len(t) < 3:
                continue
            try:
                om = orbit_metrics(x[:, 0], x[:, 1], t=(t - t[0]) * 1e-9)
            except AnalysisError as exc:
                errors.append(f'{self.labels[name]}: {exc}')
                continue
            for key in _ORBIT_KEYS:
                metrics[f'{name}_orbit_{key}'] = om[key]

        # residuals rig - twin
        for kind, a, b, unit in (('accel', 'rig_accel', 'twin_accel', 'm_s2'),
                                 ('position', 'truth', 'twin_state', 'm')):
            res = _residual(data[a], data[b])
            rms, rel = res if res is not None else (math.nan, math.nan)
            metrics[f'{kind}_residual_rms_{unit}'] = rms
            metrics[f'{kind}_residual_relative'] = rel
            if math.isfinite(rel) and rel > s.residual_warn:
                problems.append(f'{kind} residual {self.labels[a]} - {self.labels[b]} is '
                                f'{rel:.3g} of the signal RMS (> residual_warn = '
                                f'{s.residual_warn:g})')

        # phase-insensitive comparison: in the rolling-contact regime (100 rpm) rig and twin
        # whirl at the same radius and rate but their phases drift apart, so the sample-wise
        # residuals above approach sqrt(2) even when the model is right.
        for key, out in (('mean_radius_m', 'orbit_radius_residual_m'),
                         ('whirl_frequency_hz', 'whirl_frequency_residual_hz')):
            a, b = (metrics.get(f'{n}_orbit_{key}') for n in POSITION_STREAMS)
            metrics[out] = float(a - b) if a is not None and b is not None else math.nan

        # data quality: totals, and what happened since the last pass
        for name, buf in self._buffers().items():
            label = self.labels[name]
            c, seen = buf.counts, self._seen[name]
            for key in _COUNTERS:
                metrics[f'{name}_{key}'] = c[key]
            new = {k: c[k] - seen[k] for k in _COUNTERS}
            if buf.rate_hz:
                metrics[f'{name}_nominal_rate_hz'] = buf.rate_hz
            dropped = new['nan'] + new['duplicate'] + new['out_of_order']
            if dropped:
                problems.append(f'{label}: dropped {new["nan"]} non-finite, '
                                f'{new["duplicate"]} duplicate and {new["out_of_order"]} '
                                'out-of-order sample(s) since the last report')
            # The drive state is a timer-driven ~100 Hz status, not a sampled signal: its
            # jitter is not lost data, so its gaps are counted but not warned about.
            if new['gaps'] and name != 'drive':
                problems.append(f'{label}: {new["gaps"]} gap(s), ~{new["missing"]} '
                                'sample(s) missing since the last report')
            if c['accepted'] and not new['accepted'] and name != 'drive':
                problems.append(f'{label}: no new samples since the last report')
            self._seen[name] = dict(c)
        if not self.accel['rig_accel'].raw.counts['accepted']:
            problems.insert(0, f'no data on {self.labels["rig_accel"]}')
        elif 'rig_accel' not in spectra and not self.accel['rig_accel'].error:
            problems.insert(0, f'{self.labels["rig_accel"]}: waiting for '
                            f'{min(MIN_SPAN_S, s.window):g} s of data')

        level = ERROR if errors else WARN if problems else OK
        return AnalysisResult(freq, rows, metrics, level, errors + problems)

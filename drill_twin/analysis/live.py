"""Live analysis of the rig and twin streams: the ROS-free core of the ``analysis`` node.

Streams: ``rig_accel``, ``twin_accel`` (x-y acceleration, m/s^2, causally low-passed on
arrival), ``truth``, ``twin_state`` (x-y rotor centre, m) and ``drive`` (speed, rad/s).
:meth:`LiveAnalyzer.analyse` takes the last ``window`` s of each, resampled uniformly:
spectra, shared metrics, orbits, residuals rig - twin and a status (OK / WARN / ERROR).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
import math
from typing import Any, Mapping, Optional

import numpy as np

from drill_twin.analysis.buffers import COUNTERS, FilteredStream, SampleBuffer
from drill_twin.config import check_value, param_field
from drill_twin.contract.units import NS_PER_S as NS
from drill_twin.errors import AnalysisError, ConfigError
from drill_twin.signals.metrics import spectrum_metrics, sync_frequency
from drill_twin.signals.orbit import orbit_metrics
from drill_twin.signals.spectra import psd

OK, WARN, ERROR = 0, 1, 2
#: Shortest record (s) analysed (or the whole window if shorter).
MIN_SPAN_S = 1.0
ACCEL_STREAMS = ('rig_accel', 'twin_accel')
POSITION_STREAMS = ('truth', 'twin_state')
#: Rows of the PSD matrix (``/analysis/psd``): the frequency axis, then x and y of each
#: stream; rows of a stream without data are NaN.
PSD_ROWS = ('frequency_hz', 'rig_accel_x', 'rig_accel_y', 'twin_accel_x', 'twin_accel_y',
            'truth_x', 'truth_y', 'twin_state_x', 'twin_state_y')
ORBIT_KEYS = ('mean_radius_m', 'radial_spread_m', 'orbit_radius_m', 'max_radius_m',
              'aspect_ratio', 'whirl_direction', 'whirl_frequency_hz')


@dataclass(frozen=True)
class AnalysisSettings:
    """Analysis parameters (the analysis node's ROS parameters), validated on construction:
    a value out of range raises ConfigError naming the key, the value and the range."""

    cutoff: float = param_field(20.0, 'Hz', 0.0, 10000.0, lo_open=True,
                                desc='low-pass cut-off; must be below half the sample '
                                'rate (paper: 20 Hz)')
    order: int = param_field(3, '-', 1, 10, desc='Butterworth low-pass order (paper: 3)')
    period: float = param_field(1.0, 's', 0.05, 60.0,
                                desc='analysis (PSD, metrics, status) period')
    window: float = param_field(10.0, 's', 0.5, 600.0,
                                desc='analysis window: the last window s of data')
    residual_warn: float = param_field(0.5, '-', 0.0, 100.0,
                                       desc='relative RMS residual rig - twin (accel and '
                                       'position) above which the status is WARN')
    sample_rate: float = param_field(0.0, 'Hz', 0.0, 100000.0,
                                     desc='nominal sample rate of the streams; 0 estimates '
                                     'it from the first samples')
    psd_max_frequency: float = param_field(50.0, 'Hz', 0.0, 100000.0, lo_open=True,
                                           desc='highest frequency in the published PSD')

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


@dataclass
class AnalysisResult:
    """What one analysis pass found: spectra, named metrics (units in the key names), the
    level (OK, WARN or ERROR) and the messages saying why it is not OK."""

    frequency_hz: np.ndarray     # axis of the spectra, Hz; empty: no stream had enough data
    psd: dict                    # PSD_ROWS[1:] -> (m/s^2)^2/Hz or m^2/Hz; NaN without data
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
        return {**{n: s.raw for n, s in self.accel.items()}, **self.position,
                'drive': self.drive}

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
        return next((s.fs or s.raw.rate_hz for s in self.accel.values()
                     if s.fs or s.raw.rate_hz), None)

    def analyse(self) -> AnalysisResult:
        """Spectra, metrics, residuals and status over the last ``window`` s."""
        window_ns = int(self.settings.window * NS)
        out = _Pass({'window_s': self.settings.window})
        data = {n: st.filtered.view(window_ns) for n, st in self.accel.items()}
        data.update({n: b.view(window_ns) for n, b in self.position.items()})
        spectra = self._spectra(data, out)
        f_sync = self._drive_frequency(window_ns, out)
        freq, rows = self._psd_rows(spectra)
        self._spectral_metrics(spectra, f_sync, out)
        self._orbits(data, out)
        self._residuals(data, out)
        self._data_quality(out)
        if not self.accel['rig_accel'].raw.counts['accepted']:
            out.problems.insert(0, f'no data on {self.labels["rig_accel"]}')
        elif 'rig_accel' not in spectra and not self.accel['rig_accel'].error:
            out.problems.insert(0, f'{self.labels["rig_accel"]}: waiting for '
                                f'{min(MIN_SPAN_S, self.settings.window):g} s of data')
        level = ERROR if out.errors else WARN if out.problems else OK
        return AnalysisResult(freq, rows, out.metrics, level, out.errors + out.problems)

    def _spectra(self, data: dict[str, tuple], out: _Pass
                 ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Welch PSD of every stream with enough data (uniformly resampled first)."""
        min_span_ns = int(min(MIN_SPAN_S, self.settings.window) * NS)
        spectra = {}
        for name, (t, x) in data.items():
            out.metrics[f'{name}_samples_in_window'] = int(len(t))
            if len(t) < 16 or t[-1] - t[0] < min_span_ns:
                continue
            out.metrics[f'{name}_span_s'] = (t[-1] - t[0]) / NS
            out.metrics[f'{name}_rms'] = math.sqrt(float(np.mean(np.sum(x * x, axis=1))))
            try:
                xu, fs = _uniform(t, x)
                out.metrics[f'{name}_rate_hz'] = fs
                spectra[name] = psd(xu, fs)
            except AnalysisError as exc:
                out.errors.append(f'{self.labels[name]}: {exc}')
        out.errors.extend(st.error for st in self.accel.values() if st.error)
        return spectra

    def _drive_frequency(self, window_ns: int, out: _Pass) -> Optional[float]:
        """Mean drive speed over the window -> ``drive_frequency_hz``; the 1x frequency."""
        t_d, v_d = self.drive.view(window_ns)
        if not len(t_d):
            out.problems.append(f'no data on {self.labels["drive"]}: no synchronous ratio')
            out.metrics['drive_frequency_hz'] = math.nan
            return None
        speed = float(np.mean(v_d[:, 0]))
        out.metrics['drive_speed_rad_s'] = speed
        out.metrics['drive_frequency_hz'] = abs(speed) / (2 * math.pi)
        return sync_frequency(speed)

    def _psd_rows(self, spectra: dict[str, tuple[np.ndarray, np.ndarray]]
                  ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The spectra on the frequency axis of the first stream that has one."""
        f0 = next((spectra[n][0] for n in ACCEL_STREAMS + POSITION_STREAMS if n in spectra),
                  np.empty(0))
        freq = f0[f0 <= self.settings.psd_max_frequency]
        rows = {}
        for name in ACCEL_STREAMS + POSITION_STREAMS:
            for k, axis in enumerate('xy'):
                if name in spectra:
                    f, p = spectra[name]
                    rows[f'{name}_{axis}'] = np.interp(freq, f, p[:, k], left=np.nan,
                                                       right=np.nan)
                else:
                    rows[f'{name}_{axis}'] = np.full(freq.shape, np.nan)
        return freq, rows

    def _spectral_metrics(self, spectra: dict[str, tuple[np.ndarray, np.ndarray]],
                          f_sync: Optional[float], out: _Pass) -> None:
        """Dominant frequency and synchronous ratio of x + y power of every stream."""
        for name in ACCEL_STREAMS + POSITION_STREAMS:
            dom = ratio = math.nan
            if name in spectra:
                try:
                    sm = spectrum_metrics(*spectra[name], f_sync)
                    dom, ratio = sm.dominant_frequency_hz, sm.synchronous_ratio
                except AnalysisError as exc:
                    out.errors.append(f'{self.labels[name]}: {exc}')
            out.metrics[f'{name}_dominant_frequency_hz'] = dom
            out.metrics[f'{name}_synchronous_ratio'] = ratio

    def _orbits(self, data: dict[str, tuple], out: _Pass) -> None:
        """Orbit metrics of the position streams, on their stamps."""
        for name in POSITION_STREAMS:
            t, x = data[name]
            if len(t) < 3:
                continue
            try:
                om = orbit_metrics(x[:, 0], x[:, 1], t=(t - t[0]) * 1e-9)
            except AnalysisError as exc:
                out.errors.append(f'{self.labels[name]}: {exc}')
                continue
            for key in ORBIT_KEYS:
                out.metrics[f'{name}_orbit_{key}'] = getattr(om, key)

    def _residuals(self, data: dict[str, tuple], out: _Pass) -> None:
        """Sample-wise residuals rig - twin and the phase-insensitive orbit residuals."""
        for kind, a, b, unit in (('accel', 'rig_accel', 'twin_accel', 'm_s2'),
                                 ('position', 'truth', 'twin_state', 'm')):
            res = _residual(data[a], data[b])
            rms, rel = res if res is not None else (math.nan, math.nan)
            out.metrics[f'{kind}_residual_rms_{unit}'] = rms
            out.metrics[f'{kind}_residual_relative'] = rel
            if math.isfinite(rel) and rel > self.settings.residual_warn:
                out.problems.append(f'{kind} residual {self.labels[a]} - {self.labels[b]} is '
                                    f'{rel:.3g} of the signal RMS (> residual_warn = '
                                    f'{self.settings.residual_warn:g})')
        # Rolling contact (100 rpm): same radius and rate but drifting phases take the
        # sample-wise residuals towards sqrt(2); these compare what the phase does not touch.
        for key, name in (('mean_radius_m', 'orbit_radius_residual_m'),
                          ('whirl_frequency_hz', 'whirl_frequency_residual_hz')):
            a, b = (out.metrics.get(f'{n}_orbit_{key}') for n in POSITION_STREAMS)
            out.metrics[name] = float(a - b) if a is not None and b is not None else math.nan

    def _data_quality(self, out: _Pass) -> None:
        """Counters per stream, and what happened to them since the last pass."""
        for name, buf in self._buffers().items():
            label = self.labels[name]
            c, seen = buf.counts, self._seen[name]
            for key in COUNTERS:
                out.metrics[f'{name}_{key}'] = c[key]
            new = {k: c[k] - seen[k] for k in COUNTERS}
            if buf.rate_hz:
                out.metrics[f'{name}_nominal_rate_hz'] = buf.rate_hz
            if new['nan'] + new['duplicate'] + new['out_of_order']:
                out.problems.append(f'{label}: dropped {new["nan"]} non-finite, '
                                    f'{new["duplicate"]} duplicate and {new["out_of_order"]} '
                                    'out-of-order sample(s) since the last report')
            # The drive state is a timer-driven ~100 Hz status, not a sampled signal: its
            # jitter is not lost data, so its gaps are counted but not warned about.
            if new['gaps'] and name != 'drive':
                out.problems.append(f'{label}: {new["gaps"]} gap(s), ~{new["missing"]} '
                                    'sample(s) missing since the last report')
            if c['accepted'] and not new['accepted'] and name != 'drive':
                out.problems.append(f'{label}: no new samples since the last report')
            self._seen[name] = dict(c)


@dataclass
class _Pass:
    """What one analysis pass collects: metrics, errors (ERROR) and problems (WARN)."""

    metrics: dict[str, Any]
    errors: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

"""What the offline analysis of one recording produces: settings, series and results.

The result dataclasses are typed; ``to_json`` gives each one's entry of ``summary.json``
(docs/summary-schema.md), and :attr:`RunAnalysis.summary` the whole run entry.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, Optional, TYPE_CHECKING

import numpy as np

from drill_twin.config import check_value, Config, param_field
from drill_twin.contract.units import RAD_S_TO_RPM
from drill_twin.errors import AnalysisError, ConfigError
from drill_twin.recording.dataset import Recording
from drill_twin.recording.summary import recorded_loss
from drill_twin.signals.validate import MAX_ORDER

if TYPE_CHECKING:   # annotations only: signals.metrics imports scipy.signal (~1 s), which
    # ``drill-twin analyze`` imports in the background while the recording loads
    from drill_twin.signals.metrics import SignalStats, SpectrumMetrics, WhirlMetrics
    from drill_twin.signals.orbit import OrbitMetrics


@dataclass(frozen=True)
class AnalysisSettings:
    """Everything the offline analysis can be told: unit, range and meaning of each field
    in its metadata (:func:`~drill_twin.config.param_field`). Validated on construction: a
    value out of range raises AnalysisError naming the key, the value and the range."""

    cutoff_hz: float = param_field(20.0, 'Hz', 0.0, lo_open=True,
                                   desc='low-pass cut-off (paper: 20), below fs/2')
    order: int = param_field(3, '-', 1, MAX_ORDER, desc='Butterworth order (paper: 3)')
    skip_s: Optional[float] = param_field(None, 's', 0.0, desc='start-up transient discarded '
                                          'from the window start; None: choose_skip')
    skip_fraction: float = param_field(0.25, '-', 0.0, 1.0, hi_open=True,
                                       desc='automatic skip: at least this much of the window')
    settle_tolerance: float = param_field(0.02, '-', 0.0, 1.0, lo_open=True, hi_open=True,
                                          desc='automatic skip: the drive has settled once '
                                          'within this fraction of its final speed')
    psd_segment_s: float = param_field(10.0, 's', 0.0, lo_open=True,
                                       desc='Welch segment length (10 s: 0.1 Hz bins)')
    psd_overlap: float = param_field(0.5, '-', 0.0, 1.0, hi_open=True,
                                     desc='Welch overlap, fraction of a segment')
    psd_window: str = param_field('hann', '-', desc='Welch window (scipy.signal.get_window)')
    integration_highpass_hz: float = param_field(0.3, 'Hz', 0.0, lo_open=True,
                                                 desc='drift high-pass of the acceleration '
                                                 'integration (below 1x at 50 rpm)')
    integration_order: int = param_field(3, '-', 1, 10, desc='order of that high-pass (3: '
                                         'flatter in band than 2, less sensitive to noise '
                                         'below the corner)')
    n_harmonics: int = param_field(3, '-', 1, 10, desc='harmonics of 1x reported and marked')
    clearance_m: Optional[float] = param_field(None, 'm', 0.0, lo_open=True,
                                               desc='radial clearance; None: that of the '
                                               'default configuration (15 mm)')
    contact_threshold_n: float = param_field(1e-6, 'N', 0.0, desc='contact-force magnitude '
                                             'above which a sample is in contact')

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if (value is None and f.default is None) or f.name == 'psd_window':
                continue     # None chooses automatically; scipy checks the window
            try:
                value = check_value(f.name, value, f.metadata, f.default)
            except ConfigError as exc:
                raise AnalysisError(str(exc)) from None
            object.__setattr__(self, f.name, value)

    @property
    def clearance(self) -> float:
        """Radial clearance in m (given, or that of the default configuration)."""
        return Config().clearance if self.clearance_m is None else float(self.clearance_m)


@dataclass
class Series:
    """One filtered signal over the whole window, with the analysis span marked."""

    name: str
    label: str
    unit: str
    source: str
    t_s: np.ndarray       # s from the recording start
    y: np.ndarray         # filtered (zero phase), in unit
    raw: np.ndarray       # unfiltered, same grid
    span: np.ndarray      # boolean mask of the analysis span
    fs: float             # Hz
    filtered: bool = True

    @property
    def ys(self) -> np.ndarray:
        """Filtered samples in the analysis span."""
        return self.y[self.span]


@dataclass(frozen=True)
class WindowSummary:
    """The time window, s from the recording start, and the start-up skip."""

    start_s: float
    end_s: float
    duration_s: float
    skip_s: float
    skip_rule: str
    analysis_start_s: float
    analysis_end_s: float
    analysis_duration_s: float


@dataclass(frozen=True)
class DriveSummary:
    """Drive speed over the analysis span, rad/s; the 1x frequency, Hz.

    ``source`` is ``/drive/state`` (statistics), ``/drive/command`` (the command in
    force at the span end: ``mean_rad_s`` only) or None (nothing: no 1x frequency).
    """

    source: Optional[str]
    speed_varies: bool
    settle_time_s: float
    n_samples: Optional[int] = None
    mean_rad_s: Optional[float] = None
    std_rad_s: Optional[float] = None
    min_rad_s: Optional[float] = None
    max_rad_s: Optional[float] = None
    sync_frequency_hz: Optional[float] = None

    @property
    def mean_rpm(self) -> Optional[float]:
        """Mean speed in rpm (None without a speed)."""
        return None if self.mean_rad_s is None else self.mean_rad_s * RAD_S_TO_RPM

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {'source': self.source, 'speed_varies': self.speed_varies,
                               'settle_time_s': self.settle_time_s}
        if self.n_samples is not None:
            out['n_samples'] = self.n_samples
            for key in ('mean', 'std', 'min', 'max'):
                value = getattr(self, f'{key}_rad_s')
                out[f'{key}_rad_s'] = value
                out[f'{key}_rpm'] = value * RAD_S_TO_RPM
        elif self.mean_rad_s is not None:
            out.update(mean_rad_s=self.mean_rad_s, mean_rpm=self.mean_rpm)
        out['sync_frequency_hz'] = self.sync_frequency_hz
        return out


@dataclass(frozen=True)
class SignalSummary:
    """Statistics and spectrum of one :class:`Series` over the analysis span."""

    label: str
    unit: str
    source: str
    fs_hz: float
    n_samples: int
    filtered: bool
    stats: Optional[SignalStats] = None
    psd_error: Optional[str] = None
    nperseg: Optional[int] = None
    noverlap: Optional[int] = None
    spectrum: Optional[SpectrumMetrics] = None
    dominant_order: Optional[float] = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {'label': self.label, 'unit': self.unit, 'source': self.source,
                               'fs_hz': self.fs_hz, 'n_samples': self.n_samples,
                               'filtered': self.filtered}
        if self.stats is not None:
            out.update(asdict(self.stats))
        if self.psd_error is not None:
            out['psd_error'] = self.psd_error
        sp = self.spectrum
        if sp is not None:
            out.update(nperseg=self.nperseg, noverlap=self.noverlap,
                       resolution_hz=sp.resolution_hz,
                       dominant_frequency_hz=sp.dominant_frequency_hz,
                       peaks=[{'frequency_hz': f, 'psd': p} for f, p in sp.peaks],
                       dominant_order=self.dominant_order,
                       synchronous_ratio=sp.synchronous_ratio,
                       harmonic_shares=list(sp.harmonic_shares))
        return out


@dataclass(frozen=True)
class OrbitSummary:
    """An orbit (truth, integrated or twin) against the clearance, with its whirl."""

    metrics: OrbitMetrics
    whirl: WhirlMetrics
    source: str
    clearance_m: float
    beyond_clearance_fraction: float
    whirl_order: Optional[float]
    contact_fraction: Optional[float] = None
    contact_source: Optional[str] = None
    #: Set on the integrated orbit when a truth orbit exists: radius / truth radius - 1.
    compared_to_truth: bool = False
    mean_radius_error: Optional[float] = None

    def to_json(self) -> dict[str, Any]:
        m = self.metrics
        out = asdict(m)
        out.update(source=self.source, clearance_m=self.clearance_m,
                   mean_radius_over_clearance=m.mean_radius_m / self.clearance_m,
                   beyond_clearance_fraction=self.beyond_clearance_fraction,
                   whirl_peak_frequency_hz=self.whirl.peak_frequency_hz,
                   forward_power_fraction=self.whirl.forward_power_fraction,
                   whirl_order=self.whirl_order)
        if self.contact_fraction is not None:
            out.update(contact_fraction=self.contact_fraction,
                       contact_source=self.contact_source)
        if self.compared_to_truth:
            out['mean_radius_error'] = self.mean_radius_error
        return out


@dataclass(frozen=True)
class ForceSummary:
    """Statistics of a force magnitude over the span, N; ``variation`` = std / mean."""

    mean_n: float
    rms_n: float
    std_n: float
    max_n: float
    variation: Optional[float]
    source: str


@dataclass(frozen=True)
class Spectrogram:
    """Short-time PSD of one series: ``f`` in Hz, ``t`` in s from the recording start."""

    name: str
    label: str
    unit: str
    f: np.ndarray
    t: np.ndarray
    S: np.ndarray


@dataclass
class RunAnalysis:
    """What :func:`~drill_twin.analysis.offline.process` found, typed, with the arrays the
    figures need."""

    label: str
    recording: Recording
    settings: AnalysisSettings
    window: WindowSummary
    drive: DriveSummary
    signals: dict[str, SignalSummary]
    orbits: dict[str, OrbitSummary]
    forces: dict[str, ForceSummary]
    processing: dict[str, Any]
    notes: list[str]
    series: dict[str, Series] = field(default_factory=dict)
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    whirl_spectrum: Optional[tuple[np.ndarray, np.ndarray]] = None
    drive_speed: Optional[tuple[np.ndarray, np.ndarray]] = None    # t_s, omega (rad/s)
    spectrogram: Optional[Spectrogram] = None
    f_sync: Optional[float] = None
    span_s: tuple[float, float] = (0.0, 0.0)
    #: the estimator's record (analysis.estimation.Estimation); None without /twin/innovation
    estimation: Optional[Any] = None

    @property
    def summary(self) -> dict[str, Any]:
        """The run's entry of ``summary.json`` (before NaN -> null)."""
        return {'label': self.label,
                'recording': self.recording.describe(),
                'loss': recorded_loss(self.recording.path),
                'window': asdict(self.window),
                'settings': self.processing,
                'drive': self.drive.to_json(),
                'signals': {k: s.to_json() for k, s in self.signals.items()},
                **{k: o.to_json() for k, o in self.orbits.items()},
                'forces': {k: asdict(f) for k, f in self.forces.items()},
                **({'estimation': self.estimation.to_json()} if self.estimation else {}),
                'notes': list(self.notes),
                'warnings': list(self.recording.warnings)}

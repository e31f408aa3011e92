"""The ``summary.json`` document: schema version, key-number table, JSON conversion.

The fields are documented in docs/summary-schema.md.
"""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

from drill_twin.analysis.run import RunAnalysis

__all__ = ['KEY_ROWS', 'SCHEMA', 'SCHEMA_VERSION', 'build_summary', 'comparison_table',
           'json_safe']

#: Version of the ``summary.json`` schema: bump when a key is removed or changes meaning
#: (adding a key is compatible).
SCHEMA_VERSION = 1
SCHEMA = f'drill_twin.analysis/{SCHEMA_VERSION}'


#: Rows of the key-number table: (label, unit, path into the run summary, scale).
KEY_ROWS: list[tuple[str, str, tuple[str, ...], float]] = [
    ('mean drive speed', 'rpm', ('drive', 'mean_rpm'), 1.0),
    ('drive speed std', 'rpm', ('drive', 'std_rpm'), 1.0),
    ('1x frequency', 'Hz', ('drive', 'sync_frequency_hz'), 1.0),
    ('analysis span', 's', ('window', 'analysis_duration_s'), 1.0),
    ('displacement x: dominant frequency', 'Hz',
     ('signals', 'disp_x', 'dominant_frequency_hz'), 1.0),
    ('displacement x: synchronous ratio', '-', ('signals', 'disp_x', 'synchronous_ratio'), 1.0),
    ('displacement y: synchronous ratio', '-', ('signals', 'disp_y', 'synchronous_ratio'), 1.0),
    ('acceleration x: dominant frequency', 'Hz',
     ('signals', 'accel_x', 'dominant_frequency_hz'), 1.0),
    ('acceleration x: synchronous ratio', '-',
     ('signals', 'accel_x', 'synchronous_ratio'), 1.0),
    ('acceleration x: RMS (mean removed)', 'm/s^2', ('signals', 'accel_x', 'std'), 1.0),
    ('orbit: mean radius', 'mm', ('orbit', 'mean_radius_m'), 1e3),
    ('orbit: radial spread', 'mm', ('orbit', 'radial_spread_m'), 1e3),
    ('orbit: mean radius / clearance', '-', ('orbit', 'mean_radius_over_clearance'), 1.0),
    ('orbit: aspect ratio', '-', ('orbit', 'aspect_ratio'), 1.0),
    ('orbit: whirl direction', '', ('orbit', 'whirl_direction'), 1.0),
    ('orbit: whirl frequency (orbit)', 'Hz', ('orbit', 'whirl_frequency_hz'), 1.0),
    ('orbit: strongest whirl line (spectrum of x+iy)', 'Hz',
     ('orbit', 'whirl_peak_frequency_hz'), 1.0),
    ('orbit: forward power fraction', '-', ('orbit', 'forward_power_fraction'), 1.0),
    ('orbit: contact fraction', '-', ('orbit', 'contact_fraction'), 1.0),
    ('integrated orbit: mean radius', 'mm', ('orbit_integrated', 'mean_radius_m'), 1e3),
    ('integrated orbit: radius error vs truth', '%',
     ('orbit_integrated', 'mean_radius_error'), 100.0),
    ('mud force: mean', 'N', ('forces', 'mud', 'mean_n'), 1.0),
    ('mud force: RMS', 'N', ('forces', 'mud', 'rms_n'), 1.0),
    ('mud force: std / mean', '-', ('forces', 'mud', 'variation'), 1.0),
    ('contact force: mean', 'N', ('forces', 'contact', 'mean_n'), 1.0),
    ('contact force: max', 'N', ('forces', 'contact', 'max_n'), 1.0),
    ('shaft torque: mean', 'N*m', ('signals', 'torque', 'mean'), 1.0),
    ('shaft torque: RMS', 'N*m', ('signals', 'torque', 'rms'), 1.0),
]


def _lookup(d: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _value(run: dict, path: tuple[str, ...], scale: float) -> Any:
    v = _lookup(run, path)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return None if not math.isfinite(v) else v * scale
    return v


def comparison_table(runs: Sequence[dict]) -> list[dict[str, Any]]:
    """Key numbers of each run side by side (``ratio`` = last / first where numeric).

    ``runs`` are run entries of ``summary.json`` documents (:attr:`RunAnalysis.summary`,
    or loaded from files of any version of this schema): rows are looked up by key path
    and a missing key gives ``None``.
    """
    rows = []
    for label, unit, path, scale in KEY_ROWS:
        values = [_value(r, path, scale) for r in runs]
        if all(v is None for v in values):
            continue
        ratio = None
        if (len(values) == 2 and all(isinstance(v, (int, float)) for v in values)
                and values[0] and unit not in ('%', 's')):
            ratio = values[1] / values[0]
        rows.append({'quantity': label, 'unit': unit, 'key': '.'.join(path),
                     'values': values, 'ratio': ratio})
    return rows


def json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars and arrays as Python types and NaN/inf as None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def build_summary(runs: Sequence[RunAnalysis], figures: Optional[dict[str, str]] = None
                  ) -> dict[str, Any]:
    """The ``summary.json`` document: schema, runs, comparison (two runs), figures.

    NaN and infinities become ``null`` (JSON has no NaN).
    """
    doc: dict[str, Any] = {'schema': SCHEMA, 'generator': 'drill-twin analyze',
                           'runs': [r.summary for r in runs]}
    if len(runs) > 1:
        doc['comparison'] = comparison_table([r.summary for r in runs])
    doc['figures'] = dict(figures or {})
    return json_safe(doc)

"""Whirl-orbit metrics of the rotor centre (x, y) in the stationary stator frame.

x, y in m from the stator centre, z up (docs/design.md, Interface contract). *Forward*
whirl is counter-clockwise seen from +z (the sense of positive drive rotation),
*backward* clockwise. The paper's "radial spread" and "thin annulus" are
``radial_spread_m`` against ``mean_radius_m``; a circular orbit has ``aspect_ratio`` ~1.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from numpy.typing import ArrayLike

from drill_twin.errors import AnalysisError
from drill_twin.signals.validate import check_fs, check_signal

#: Orbits that never leave their centre by more than this (m) are stationary ('none').
STATIONARY_TOL_M = 1e-9
#: Whirl needs ``|sum(dtheta)| / sum(|dtheta|)`` at least this large; noise about a
#: fixed point gives a random walk of the angle with a value near 0, a clean orbit 1.
MIN_CONSISTENCY = 0.5


@dataclass(frozen=True)
class OrbitMetrics:
    """Size, shape, centre and whirl of an orbit; fields as in :func:`orbit_metrics`."""

    centre_x_m: float
    centre_y_m: float
    mean_radius_m: float
    radial_spread_m: float
    radius_p5_m: float
    radius_p95_m: float
    max_radius_m: float
    orbit_radius_m: float
    semi_major_m: float
    semi_minor_m: float
    major_axis_angle_rad: float
    aspect_ratio: float
    whirl_direction: str
    whirl_frequency_hz: float
    whirl_consistency: float
    n_samples: int
    duration_s: float


def orbit_metrics(x: ArrayLike, y: ArrayLike, *, fs: float | None = None,
                  t: ArrayLike | None = None,
                  stationary_tol_m: float = STATIONARY_TOL_M) -> OrbitMetrics:
    """Size, shape, centre and whirl of a rotor-centre orbit.

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Rotor-centre position in m, stationary frame, n >= 3.
    fs : float, optional
        Sampling rate in Hz (uniform sampling).
    t : array_like, shape (n,), optional
        Sample times in s, strictly increasing (for integer-nanosecond stamps pass
        ``(t_ns - t_ns[0]) * 1e-9``). Give ``fs`` or ``t``; with neither,
        ``whirl_frequency_hz`` is NaN.
    stationary_tol_m : float, optional
        Orbit size (m) below which the rotor counts as stationary.

    Returns
    -------
    OrbitMetrics
        ``centre_x_m``, ``centre_y_m``: mean position (m) over the longest leading span of
        whole turns (the whole record without one turn or a consistent whirl).
        ``mean_radius_m``, ``radial_spread_m``, ``radius_p5_m``, ``radius_p95_m``,
        ``max_radius_m``: mean, standard deviation, 5th and 95th percentiles and maximum of
        ``r = hypot(x, y)``, the distance from the *stator* centre, m.
        ``orbit_radius_m``: mean distance from the *orbit* centre, m.
        ``semi_major_m``, ``semi_minor_m``, ``major_axis_angle_rad``: ``sqrt(2 *
        eigenvalue)`` of the covariance about the orbit centre over the same span (exact
        for an ellipse), m; major-axis angle from +x in (-pi/2, pi/2].
        ``aspect_ratio``: ``semi_minor_m / semi_major_m`` in [0, 1]; NaN when stationary.
        ``whirl_direction``: ``'forward'``, ``'backward'`` or ``'none'`` (stationary or
        no consistent sense of rotation).
        ``whirl_frequency_hz``: signed mean rate of the unwrapped polar angle about the
        orbit centre, Hz: whole turns over the (interpolated) time they took, or with less
        than one turn net angle / duration / 2 pi; 0.0 for ``'none'``, NaN without a time
        base. Needs an orbit enclosing its centre and under half a turn per sample.
        ``whirl_consistency``: ``|sum(dtheta)| / sum(|dtheta|)`` in [0, 1].
        ``n_samples``, ``duration_s``: record size; duration NaN without a time base.

    Raises
    ------
    AnalysisError
        On empty, non-finite or mismatched inputs, or a bad time base.
    """
    xa = check_signal(x, 'x', min_samples=3, max_ndim=1)
    ya = check_signal(y, 'y', min_samples=3, max_ndim=1)
    n = xa.size
    if ya.size != n:
        raise AnalysisError(f'x and y must have the same length, got {n} and {ya.size}')
    if fs is not None and t is not None:
        raise AnalysisError('give either fs or t, not both')
    tt = None
    if fs is not None:
        tt = np.arange(n) / check_fs(fs)
    elif t is not None:
        tt = check_signal(t, 't', min_samples=3, max_ndim=1)
        if tt.size != n:
            raise AnalysisError(f't must have the same length as x ({n}), got {tt.size}')
        if np.any(np.diff(tt) <= 0):
            raise AnalysisError('t must be strictly increasing (s)')
    duration = math.nan if tt is None else float(tt[-1] - tt[0])

    r = np.hypot(xa, ya)
    # The mean over a part turn is biased, so once the whirl is established centre and
    # shape are re-estimated over whole turns (twice: the span depends on the centre).
    cx, cy = float(xa.mean()), float(ya.mean())
    theta = np.unwrap(np.arctan2(ya - cy, xa - cx))
    consistency = _consistency(theta)
    span = slice(None)
    n_turns, k_turns = _whole_turns(theta)
    if consistency >= MIN_CONSISTENCY and n_turns >= 1:
        for _ in range(2):
            span = slice(0, max(int(round(k_turns)), 3))
            cx, cy = float(xa[span].mean()), float(ya[span].mean())
            theta = np.unwrap(np.arctan2(ya - cy, xa - cx))
            n_turns, k_turns = _whole_turns(theta)
            if n_turns < 1:
                break
        consistency = _consistency(theta)
    dx, dy = xa - cx, ya - cy
    cov = np.cov(np.vstack([dx[span], dy[span]]), bias=True)
    semi_minor, semi_major, angle = ellipse(cov)
    stationary = float(np.max(np.hypot(dx, dy))) <= stationary_tol_m
    aspect = math.nan if stationary else semi_minor / semi_major

    swept = float(theta[-1] - theta[0])
    whirls = not stationary and consistency >= MIN_CONSISTENCY
    direction = ('forward' if swept > 0 else 'backward') if whirls else 'none'
    if tt is None:
        freq = math.nan
    elif not whirls:
        freq = 0.0
    elif n_turns >= 1:
        t_end = float(np.interp(k_turns, np.arange(n), tt))
        freq = math.copysign(n_turns, swept) / (t_end - tt[0])
    else:
        freq = swept / (2.0 * math.pi * duration)

    return OrbitMetrics(cx, cy, float(r.mean()), float(r.std()), float(np.percentile(r, 5)),
                        float(np.percentile(r, 95)), float(r.max()),
                        float(np.hypot(dx, dy).mean()), semi_major, semi_minor, angle, aspect,
                        direction, freq, consistency, n, duration)


def ellipse(cov: np.ndarray) -> tuple[float, float, float]:
    """Semi-minor and semi-major axes (m) and the major axis' angle (rad, in (-pi/2, pi/2])
    of the orbit ellipse whose centred 2x2 position covariance is ``cov`` (a circle of
    radius r has variance r^2/2 per axis: axis = sqrt(2 * eigenvalue))."""
    evals, evecs = np.linalg.eigh(cov)                 # ascending
    evals = np.clip(evals, 0.0, None)
    semi_minor, semi_major = (math.sqrt(2.0 * v) for v in evals)
    angle = math.atan2(evecs[1, 1], evecs[0, 1])
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return semi_minor, semi_major, angle


def _consistency(theta: np.ndarray) -> float:
    """``|sum(dtheta)| / sum(|dtheta|)``: 1 for a steady whirl, ~0 for noise."""
    d = np.diff(theta)
    travel = float(np.abs(d).sum())
    return abs(float(d.sum())) / travel if travel > 0 else 0.0


def _whole_turns(theta: np.ndarray) -> tuple[int, float]:
    """Whole turns completed and the fractional sample index where the last one ends."""
    swept = (theta - theta[0]) * (1.0 if theta[-1] >= theta[0] else -1.0)
    n_turns = int(swept[-1] // (2.0 * math.pi))
    if n_turns < 1:
        return 0, math.nan
    target = 2.0 * math.pi * n_turns
    k = int(np.argmax(swept >= target))               # >= 1 since swept[0] == 0
    frac = (target - swept[k - 1]) / (swept[k] - swept[k - 1])
    return n_turns, k - 1 + frac

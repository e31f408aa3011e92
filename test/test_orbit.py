"""Orbit metrics on synthetic circles and ellipses: size, shape, centre, whirl."""
import ast
import math
from pathlib import Path

import numpy as np
import pytest

from drill_twin.signals import orbit
from drill_twin.errors import AnalysisError
from drill_twin.signals.orbit import orbit_metrics

FS = 1000.0


def _ellipse(a, b, f_whirl, *, cx=0.0, cy=0.0, tilt=0.0, duration=12.0, phase=0.3):
    """Ellipse with semi-axes a >= b (m); f_whirl > 0 is counter-clockwise (forward)."""
    t = np.arange(round(duration * FS)) / FS
    th = 2 * np.pi * f_whirl * t + phase
    u, v = a * np.cos(th), b * np.sin(th)
    c, s = math.cos(tilt), math.sin(tilt)
    return cx + c * u - s * v, cy + s * u + c * v, t


def test_orbit_module_imports_no_ros():
    tree = ast.parse(Path(orbit.__file__).read_text())
    mods = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    mods += [n.module or '' for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [m for m in mods if m.startswith('rclpy') or m.split('.')[0].endswith('_msgs')]


def test_centred_circle():
    # 0.83 Hz over 12 s: 9.96 turns, deliberately not whole periods.
    x, y, _ = _ellipse(4e-3, 4e-3, 0.83)
    m = orbit_metrics(x, y, fs=FS)
    assert m.mean_radius_m == pytest.approx(4e-3, rel=1e-12)
    assert m.radial_spread_m < 1e-15
    assert m.radius_p5_m == pytest.approx(4e-3) == m.radius_p95_m
    assert m.max_radius_m == pytest.approx(4e-3)
    assert m.aspect_ratio == pytest.approx(1.0, abs=0.01)
    # Centre from whole turns only; left over is the one-sample quantisation of the span
    # (~R / samples in the span = 3e-7 m); the plain mean would be off by ~R / 60.
    assert abs(m.centre_x_m) < 1e-6 and abs(m.centre_y_m) < 1e-6
    assert m.whirl_direction == 'forward'
    assert m.whirl_frequency_hz == pytest.approx(0.83, rel=1e-3)
    assert m.whirl_consistency == pytest.approx(1.0)


def test_offset_circle_radius_from_stator_vs_orbit_centre():
    x, y, _ = _ellipse(2e-3, 2e-3, 1.0, cx=5e-3, cy=-3e-3, duration=10.0)
    m = orbit_metrics(x, y, fs=FS)
    assert m.centre_x_m == pytest.approx(5e-3, abs=1e-12)
    assert m.centre_y_m == pytest.approx(-3e-3, abs=1e-12)
    assert m.orbit_radius_m == pytest.approx(2e-3, rel=1e-6)
    d = math.hypot(5e-3, 3e-3)
    assert m.max_radius_m == pytest.approx(d + 2e-3, rel=1e-5)
    assert d - 2e-3 < m.radius_p5_m < m.mean_radius_m < m.radius_p95_m < d + 2e-3
    assert m.radial_spread_m > 1e-3                # not a thin annulus about the stator
    assert m.whirl_frequency_hz == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize('tilt', [0.0, 0.6, -1.2, math.pi / 2])
def test_ellipse_aspect_ratio_and_axes(tilt):
    x, y, _ = _ellipse(6e-3, 1.5e-3, 2.0, cx=1e-3, tilt=tilt, duration=5.0)  # 10 turns
    m = orbit_metrics(x, y, fs=FS)
    assert m.aspect_ratio == pytest.approx(0.25, rel=1e-6)
    assert m.semi_major_m == pytest.approx(6e-3, rel=1e-6)
    assert m.semi_minor_m == pytest.approx(1.5e-3, rel=1e-6)
    d_angle = (m.major_axis_angle_rad - tilt + math.pi / 2) % math.pi - math.pi / 2
    assert abs(d_angle) < 1e-6
    # Unwrapped-angle rate is exact for an ellipse; an r^2-weighted rate would not be.
    assert m.whirl_frequency_hz == pytest.approx(2.0, rel=1e-6)


def test_thin_annulus_vs_circle_radial_spread():
    # Paper section 6: at 100 rpm the orbit is a thin annulus; r barely varies.
    rng = np.random.default_rng(7)
    t = np.arange(20000) / FS
    th = 2 * np.pi * 1.67 * t
    r = 10e-3 + 0.2e-3 * rng.standard_normal(t.size)
    m = orbit_metrics(r * np.cos(th), r * np.sin(th), t=t)
    assert m.radial_spread_m == pytest.approx(0.2e-3, rel=0.05)
    assert m.radius_p95_m - m.radius_p5_m == pytest.approx(2 * 1.645 * 0.2e-3, rel=0.05)
    assert m.mean_radius_m == pytest.approx(10e-3, rel=1e-3)
    assert m.whirl_direction == 'forward'


@pytest.mark.parametrize('f_whirl', [0.83, 3.1, 25.0])
def test_backward_whirl_is_clockwise_and_negative(f_whirl):
    x, y, t = _ellipse(3e-3, 2e-3, -f_whirl, duration=4.0)
    m = orbit_metrics(x, y, t=t)
    assert m.whirl_direction == 'backward'
    assert m.whirl_frequency_hz == pytest.approx(-f_whirl, rel=1e-6)
    fwd = orbit_metrics(x[::-1], y[::-1], t=t)        # same path, reversed in time
    assert fwd.whirl_direction == 'forward'
    assert fwd.whirl_frequency_hz == pytest.approx(f_whirl, rel=1e-6)


def test_time_base_from_t_and_fs_agree_and_nonuniform_t():
    x, y, t = _ellipse(3e-3, 3e-3, 1.5, duration=6.0)
    a = orbit_metrics(x, y, fs=FS)
    b = orbit_metrics(x, y, t=t + 123.0)
    assert a.whirl_frequency_hz == pytest.approx(b.whirl_frequency_hz, rel=1e-12)
    assert math.isnan(orbit_metrics(x, y).whirl_frequency_hz)
    assert orbit_metrics(x, y).whirl_direction == 'forward'
    # Jittered stamps (e.g. from a recording): the angle is sampled at the true times.
    rng = np.random.default_rng(3)
    tj = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 6000))
    thj = 2 * np.pi * 1.5 * tj
    mj = orbit_metrics(np.cos(thj), np.sin(thj), t=tj)
    assert mj.whirl_frequency_hz == pytest.approx(1.5, rel=1e-6)


def test_stationary_and_noise_only_orbits_have_no_whirl():
    x = np.full(5000, 1e-3)
    m = orbit_metrics(x, -x, fs=FS)
    assert m.whirl_direction == 'none' and m.whirl_frequency_hz == 0.0
    assert math.isnan(m.aspect_ratio)
    assert m.mean_radius_m == pytest.approx(math.sqrt(2) * 1e-3)
    rng = np.random.default_rng(11)
    xn, yn = 1e-5 * rng.standard_normal((2, 60000))
    mn = orbit_metrics(xn, yn, fs=FS)
    assert mn.whirl_direction == 'none' and mn.whirl_consistency < 0.1
    assert mn.aspect_ratio == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize('args,kw,match', [
    (([], []), {}, 'empty'),
    (([1.0, 2.0, np.nan], [0.0, 0.0, 0.0]), {}, 'non-finite'),
    ((np.ones(10), np.ones(9)), {}, 'same length'),
    ((np.ones((10, 2)), np.ones(10)), {}, 'shape'),
    ((np.ones(10), np.ones(10)), {'fs': 0.0}, 'fs'),
    ((np.ones(10), np.ones(10)), {'fs': FS, 't': np.arange(10.0)}, 'either'),
    ((np.ones(10), np.ones(10)), {'t': np.r_[0.0, np.arange(9.0)]}, 'increasing'),
    ((np.ones(10), np.ones(10)), {'t': np.arange(9.0)}, 'same length'),
])
def test_bad_inputs_raise_analysis_error(args, kw, match):
    with pytest.raises(AnalysisError, match=match):
        orbit_metrics(*args, **kw)

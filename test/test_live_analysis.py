"""core.live_analysis: sample policy, ring buffer, streaming filter, spectra, residuals."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from drill_twin.errors import ConfigError
from drill_twin.analysis.buffers import (DUPLICATE, FilteredStream, GAP, NAN, OUT_OF_ORDER,
                                         SampleBuffer)
from drill_twin.analysis.live import AnalysisSettings, ERROR, LiveAnalyzer, OK, PSD_ROWS, WARN

NS = 1_000_000_000
T0 = 1_545_955_200 * NS  # 2018-12-28T00:00:00Z, the simulator's epoch
OMEGA = 5.236            # 50 rpm, rad/s
F_DRIVE = OMEGA / (2 * math.pi)  # 0.8333 Hz


def orbit(fs: float, seconds: float, r: float = 4e-3, omega: float = OMEGA,
          phase: float = 0.0):
    """Stamps (ns) and a circular forward whirl: positions (m) and accelerations (m/s^2)."""
    n = int(round(seconds * fs))
    k = np.arange(n)
    t_ns = T0 + (k * (NS / fs)).round().astype(np.int64)
    th = omega * k / fs + phase
    pos = np.column_stack([r * np.cos(th), r * np.sin(th)])
    return t_ns, pos, -omega ** 2 * pos


def feed(an: LiveAnalyzer, t_ns, pos, acc, *, twin=True, drive_every=10, noise=0.0,
         seed=0):
    rng = np.random.default_rng(seed)
    meas = acc + noise * rng.standard_normal(acc.shape)
    for i, t in enumerate(t_ns.tolist()):
        an.add_accel('rig_accel', t, *meas[i])
        an.add_position('truth', t, *pos[i])
        if twin:
            an.add_accel('twin_accel', t, *acc[i])
            an.add_position('twin_state', t, *pos[i])
        if drive_every and i % drive_every == 0:
            an.add_drive_speed(t, OMEGA)


# -- settings --------------------------------------------------------------------------------
def test_settings_validate_with_key_value_and_range():
    assert AnalysisSettings().cutoff == 20.0 and AnalysisSettings().order == 3
    with pytest.raises(ConfigError, match=r'window = 1000.0 is out of range: allowed range '
                                          r'\[0.5, 600\] s'):
        AnalysisSettings(window=1000.0)
    with pytest.raises(ConfigError, match=r'order = 11 is out of range'):
        AnalysisSettings(order=11)
    with pytest.raises(ConfigError, match=r'cutoff = 0.0 is out of range: allowed range '
                                          r'\(0, 10000\] Hz'):
        AnalysisSettings(cutoff=0.0)
    with pytest.raises(ConfigError, match=r'cutoff = 20.0 is out of range: allowed range '
                                          r'\(0, 15\) Hz'):
        AnalysisSettings().check_rate(30.0)


# -- ring buffer and sample policy -------------------------------------------------------------
def test_buffer_drops_nan_duplicates_out_of_order_and_counts_gaps():
    buf = SampleBuffer(2, span_s=10.0, nominal_rate=1000.0)
    ms = 1_000_000
    assert buf.append(T0, (1.0, 2.0)) == 'accepted'
    assert buf.append(T0 + ms, (math.nan, 2.0)) == NAN
    assert buf.append(T0 + ms, (1.0, math.inf)) == NAN
    assert buf.append(T0 + ms, (1.0, 2.0)) == 'accepted'
    assert buf.append(T0 + ms, (5.0, 5.0)) == DUPLICATE
    assert buf.append(T0, (5.0, 5.0)) == OUT_OF_ORDER
    assert buf.append(T0 + 5 * ms, (3.0, 4.0)) == GAP  # 3 samples missing
    assert buf.counts == {'accepted': 3, 'nan': 2, 'duplicate': 1, 'out_of_order': 1,
                          'gaps': 1, 'missing': 3}
    t, x = buf.view()
    assert t.tolist() == [T0, T0 + ms, T0 + 5 * ms]
    assert x.tolist() == [[1.0, 2.0], [1.0, 2.0], [3.0, 4.0]]


def test_buffer_keeps_the_last_span_and_estimates_the_rate():
    buf = SampleBuffer(1, span_s=2.0)
    fs = 500.0
    n = 20_000  # 40 s: the buffer compacts many times
    for k in range(n):
        buf.append(T0 + int(k * NS / fs), (float(k),))
    assert buf.rate_hz == pytest.approx(fs)
    assert len(buf) < n
    t, x = buf.view(int(2.0 * NS))
    assert x[-1, 0] == n - 1 and len(t) == int(2.0 * fs) + 1
    assert np.all(np.diff(x[:, 0]) == 1.0)       # contiguous, ordered
    assert np.all(np.diff(t) > 0)


def test_streaming_filter_equals_batch_sosfilt():
    fs, n = 1000.0, 3000
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.standard_normal((n, 2)), axis=0) * 0.01 + 0.3
    t_ns = T0 + np.arange(n) * 1_000_000
    stream = FilteredStream(AnalysisSettings(), label='/rig/accel')
    out = []
    for t, v in zip(t_ns.tolist(), x):
        out.extend(stream.push(t, v))
    assert len(out) == n                         # the pre-roll is released, not lost
    assert stream.fs == pytest.approx(fs)
    assert [t for t, _ in out] == t_ns.tolist()
    sos = signal.butter(3, 20.0, fs=fs, output='sos')
    zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    ref, _ = signal.sosfilt(sos, x, axis=0, zi=zi)
    np.testing.assert_allclose(np.array([y for _, y in out]), ref, rtol=0, atol=1e-12)
    # Invariant: DC gain 1 -- a constant passes unchanged (steady-state start).
    const = FilteredStream(AnalysisSettings(sample_rate=1000.0))
    ys = [y for k in range(200) for _, y in const.push(T0 + k * 1_000_000, (2.5, -1.0))]
    np.testing.assert_allclose(ys, [[2.5, -1.0]] * 200, atol=1e-12)


def test_stream_nan_is_dropped_and_long_gap_restarts_the_filter():
    stream = FilteredStream(AnalysisSettings(sample_rate=1000.0))
    for k in range(100):
        assert len(stream.push(T0 + k * 1_000_000, (1.0, 1.0))) == 1
    assert stream.push(T0 + 100 * 1_000_000, (math.nan, 1.0)) == []
    # 1 s gap, then a jump to 5: restarted at steady state, no ringing on the jump
    (t, y), = stream.push(T0 + 1100 * 1_000_000, (5.0, 5.0))
    np.testing.assert_allclose(y, [5.0, 5.0])
    assert stream.resets == 1
    assert stream.raw.counts['nan'] == 1 and stream.raw.counts['gaps'] == 1


def test_cutoff_above_nyquist_is_an_error_not_a_crash():
    an = LiveAnalyzer(AnalysisSettings(cutoff=20.0))
    t_ns, pos, acc = orbit(30.0, 5.0)            # 30 Hz stream: 20 Hz > fs/2
    feed(an, t_ns, pos, acc)
    res = an.analyse()
    assert res.level == ERROR
    assert 'cutoff = 20.0 is out of range' in res.summary


# -- analysis ----------------------------------------------------------------------------------
def test_psd_peaks_at_the_drive_frequency_for_a_50_rpm_orbit():
    fs = 500.0
    an = LiveAnalyzer()
    t_ns, pos, acc = orbit(fs, 12.0)
    feed(an, t_ns, pos, acc, noise=0.02)
    res = an.analyse()
    assert res.level == OK, res.summary
    f = res.frequency_hz
    df = f[1] - f[0]
    assert df == pytest.approx(0.1)               # 10 s window -> 0.1 Hz bins
    assert f[-1] <= 50.0
    mat = res.psd_matrix()
    assert mat.shape == (len(PSD_ROWS), f.size)
    for row in ('rig_accel_x', 'rig_accel_y', 'truth_x', 'twin_state_y'):
        peak = f[np.argmax(res.psd[row])]
        assert abs(peak - F_DRIVE) <= df, (row, peak)
    m = res.metrics
    assert m['drive_frequency_hz'] == pytest.approx(F_DRIVE)
    for name in ('rig_accel', 'twin_accel', 'truth', 'twin_state'):
        assert abs(m[f'{name}_dominant_frequency_hz'] - F_DRIVE) <= df
        assert m[f'{name}_synchronous_ratio'] > 0.95
    # Parseval on the noise-free twin acceleration: sum(P) df = mean square per axis.
    power = np.nansum(res.psd['twin_accel_x']) * df
    assert power == pytest.approx((4e-3 * OMEGA ** 2) ** 2 / 2, rel=0.05)
    assert m['truth_orbit_mean_radius_m'] == pytest.approx(4e-3, rel=1e-6)
    assert m['truth_orbit_whirl_direction'] == 'forward'
    assert m['truth_orbit_whirl_frequency_hz'] == pytest.approx(F_DRIVE, rel=1e-3)
    assert m['position_residual_rms_m'] == 0.0
    assert m['orbit_radius_residual_m'] == 0.0 and m['whirl_frequency_residual_hz'] == 0.0
    assert m['accel_residual_relative'] < 0.2     # filtered sensor noise only


def test_residual_above_threshold_warns():
    an = LiveAnalyzer(AnalysisSettings(residual_warn=0.5))
    t_ns, pos, acc = orbit(200.0, 6.0)
    _, pos_b, acc_b = orbit(200.0, 6.0, phase=math.pi / 2)   # twin a quarter turn off
    for i, t in enumerate(t_ns.tolist()):
        an.add_accel('rig_accel', t, *acc[i])
        an.add_accel('twin_accel', t, *acc_b[i])
        an.add_position('truth', t, *pos[i])
        an.add_position('twin_state', t, *pos_b[i])
        an.add_drive_speed(t, OMEGA)
    res = an.analyse()
    assert res.level == WARN
    assert res.metrics['position_residual_relative'] == pytest.approx(math.sqrt(2), rel=1e-3)
    assert 'residual' in res.summary and 'residual_warn = 0.5' in res.summary
    # Same orbit, other phase: the phase-insensitive comparison sees no difference.
    assert abs(res.metrics['orbit_radius_residual_m']) < 1e-9
    assert abs(res.metrics['whirl_frequency_residual_hz']) < 1e-6


def test_no_data_and_bad_samples_are_reported():
    an = LiveAnalyzer(labels={'rig_accel': '/rig/accel'})
    res = an.analyse()
    assert res.level == WARN and res.summary.startswith('no data on /rig/accel')
    assert res.frequency_hz.size == 0
    t_ns, pos, acc = orbit(200.0, 3.0)
    acc[50] = np.nan
    feed(an, t_ns, pos, acc, twin=False)
    an.add_accel('rig_accel', int(t_ns[-1]), 0.0, 0.0)       # duplicate
    an.add_accel('rig_accel', int(t_ns[-10]), 0.0, 0.0)      # out of order
    res = an.analyse()
    assert res.level == WARN
    assert '/rig/accel: dropped 1 non-finite, 1 duplicate and 1 out-of-order' in res.summary
    assert res.metrics['rig_accel_nan'] == 1
    assert abs(res.metrics['rig_accel_dominant_frequency_hz'] - F_DRIVE) < 0.35
    assert np.isnan(res.psd['twin_accel_x']).all()           # no twin: NaN rows
    # Next pass: nothing new -> stale, but the old drops are not repeated.
    res = an.analyse()
    assert 'dropped' not in res.summary and 'no new samples' in res.summary

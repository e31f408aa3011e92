"""DSP core: filter invariants, streaming == batch, Parseval, peaks, integration."""
import ast
import math
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from scipy import signal

from drill_twin.signals import dsp, metrics, spectra
from drill_twin.errors import AnalysisError

FS = 1000.0
RNG = np.random.default_rng(20181228)


def _db(h):
    return 20.0 * np.log10(np.abs(h))


def _gain(sos, f, fs=FS):
    _, h = signal.sosfreqz(sos, worN=np.atleast_1d(np.asarray(f, float)), fs=fs)
    return np.abs(h)


def _t(duration, fs=FS):
    return np.arange(round(duration * fs)) / fs


# ------------------------------------------------------------------ core stays ROS-free

@pytest.mark.parametrize('module', [dsp, spectra])
def test_dsp_module_imports_no_ros(module):
    tree = ast.parse(Path(module.__file__).read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or '' for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    bad = [m for m in names if m.split('.')[0] == 'rclpy' or m.split('.')[0].endswith('_msgs')]
    assert not bad


# ------------------------------------------------------------------ filter design

@pytest.mark.parametrize('fs,cutoff,order', [(1000, 20, 3), (1000, 5, 2), (250, 60, 5),
                                             (1000, 20, 1), (2000, 20, 10)])
def test_lowpass_dc_gain_cutoff_and_stability(fs, cutoff, order):
    sos = dsp.design_lowpass(fs, cutoff, order)
    assert sos.shape == (math.ceil(order / 2), 6)
    assert _gain(sos, 0.0, fs)[0] == pytest.approx(1.0, abs=1e-12)
    # butter's Wn is the half-power point by definition.
    assert _db(_gain(sos, cutoff, fs))[0] == pytest.approx(-10 * math.log10(2), abs=1e-9)
    poles = np.concatenate([np.roots(sec[3:]) for sec in sos])
    assert poles.size >= order and np.all(np.abs(poles) < 1.0)
    # Monotonic (Butterworth: maximally flat, no ripple) up to Nyquist.
    g = _gain(sos, np.linspace(0, fs / 2, 400), fs)
    assert np.all(np.diff(g) <= 1e-12)


def test_lowpass_rolloff_18_db_per_octave_for_order_3():
    # Analog slope: far above the cut-off |H| ~ (fc/f)^3, so 4x -> 8x loses 20*3*log10(2)
    # = 18.06 dB. At fs = 1 kHz the bilinear transform warps f to tan(pi f / fs), which
    # adds 60*log10(tan(pi*160/fs) / tan(pi*80/fs) / 2) = +1.75 dB; at fs = 100 kHz the
    # warp is < 0.01 dB, so there the octave must be 18.06 dB to 0.05 dB, and at 1 kHz it
    # must match the warped prediction to 0.01 dB (the neglected "1 +" term is 9e-4 dB).
    fc = 20.0
    for fs, tol in ((100e3, 0.05), (FS, 0.01)):
        sos = dsp.design_lowpass(fs, fc, 3)
        drop = (_db(_gain(sos, 4 * fc, fs)) - _db(_gain(sos, 8 * fc, fs)))[0]
        warp = np.tan(np.pi * 8 * fc / fs) / np.tan(np.pi * 4 * fc / fs)
        assert drop == pytest.approx(60 * math.log10(warp), abs=tol)
        if fs == 100e3:
            assert drop == pytest.approx(60 * math.log10(2), abs=tol)
    assert 18.0 < drop < 20.0


@pytest.mark.parametrize('kw,match', [
    (dict(fs=1000, cutoff=500), r'0 < cutoff < fs/2 \(fs=1000 Hz -> fs/2=500 Hz\)'),
    (dict(fs=1000, cutoff=600), 'cutoff'),
    (dict(fs=1000, cutoff=0), 'cutoff'),
    (dict(fs=1000, cutoff=-3), 'cutoff'),
    (dict(fs=1000, cutoff=float('nan')), 'cutoff'),
    (dict(fs=0, cutoff=20), 'fs'),
    (dict(fs=float('inf'), cutoff=20), 'fs'),
    (dict(fs=1000, order=0), r'1\.\.10'),
    (dict(fs=1000, order=11), r'1\.\.10'),
    (dict(fs=1000, order=2.5), 'order'),
    (dict(fs=1000, order=True), 'order'),
])
def test_design_rejects_bad_parameters(kw, match):
    with pytest.raises(AnalysisError, match=match):
        dsp.design_lowpass(**kw)


# ------------------------------------------------------------------ streaming

def _reference(x, fs=FS, cutoff=20.0, order=3):
    sos = dsp.design_lowpass(fs, cutoff, order)
    x2 = x.reshape(len(x), -1)
    zi = signal.sosfilt_zi(sos)[:, :, None] * x2[0]
    return signal.sosfilt(sos, x2, axis=0, zi=zi)[0].reshape(x.shape)


@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(0, 400), max_size=25),
       n_ch=st.integers(1, 4), seed=st.integers(0, 2**32 - 1),
       per_sample=st.lists(st.booleans(), min_size=26, max_size=26))
def test_streaming_equals_batch_for_any_split(cuts, n_ch, seed, per_sample):
    x = np.random.default_rng(seed).normal(3.0, 1.0, (400, n_ch))
    ref = _reference(x)
    filt = dsp.StreamingLowpass(FS)
    edges = [0, *sorted(cuts), 400]
    out = []
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        if per_sample[k]:
            out.extend(filt.step(row)[None, :] for row in x[a:b])
        else:
            out.append(filt.process(x[a:b]))         # includes empty blocks
    y = np.concatenate(out)
    assert y.shape == x.shape
    # Same recursion in the same order: equal to rounding (in practice bit for bit).
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-12)


def test_streaming_single_channel_shapes_and_scalar_step():
    x = RNG.normal(size=300)
    filt = dsp.StreamingLowpass(FS)
    y1 = filt.process(x[:100])
    assert y1.shape == (100,)
    y2 = np.array([filt.step(v) for v in x[100:]])
    assert isinstance(filt.step(0.0), float)
    np.testing.assert_allclose(np.r_[y1, y2], _reference(x), atol=1e-12)
    # Lists, tuples and ndarrays are the same sample.
    a, b, c = dsp.StreamingLowpass(FS), dsp.StreamingLowpass(FS), dsp.StreamingLowpass(FS)
    for row in RNG.normal(size=(20, 2)):
        ya, yb, yc = a.step(row), b.step(list(row)), c.step(tuple(row))
        assert np.array_equal(ya, yb) and np.array_equal(ya, yc)
    with pytest.raises(AnalysisError, match='sample'):
        a.step('x')
    with pytest.raises(AnalysisError, match='block'):
        a.process([['a', 'b']])


def test_steady_state_init_has_no_transient():
    x = np.full((2000, 3), [1.5e-3, -2.0, 9.81])
    filt = dsp.StreamingLowpass(FS)
    np.testing.assert_allclose(filt.process(x), x, rtol=1e-12)
    filt.reset()
    assert not filt.initialised
    y = np.array([filt.step(row) for row in x[:50]])
    np.testing.assert_allclose(y, x[:50], rtol=1e-12)
    # Without the steady-state init a zero-state filter would start at 0 and ring.
    cold = signal.sosfilt(filt.sos, x, axis=0)
    assert abs(cold[0, 2]) < 0.01 * 9.81


def test_streaming_passes_band_and_attenuates_out_of_band():
    t = _t(10)
    y = dsp.StreamingLowpass(FS).process(np.sin(2 * np.pi * 0.83 * t)
                                         + np.sin(2 * np.pi * 160 * t))
    f, p = spectra.psd(y[2000:], FS, nperseg=8000)
    g = np.sqrt(p[np.argmin(abs(f - 160))] / p[np.argmin(abs(f - 0.83))])
    assert g == pytest.approx(_gain(dsp.design_lowpass(FS), 160)[0], rel=0.2)


def test_streaming_rejects_nan_without_corrupting_state():
    x = RNG.normal(size=(200, 2))
    filt = dsp.StreamingLowpass(FS)
    y1 = filt.process(x[:100])
    with pytest.raises(AnalysisError, match='NaN'):
        filt.process(np.array([[1.0, np.nan]]))
    with pytest.raises(AnalysisError, match='NaN'):
        filt.step([np.inf, 0.0])
    y2 = filt.process(x[100:])
    np.testing.assert_allclose(np.r_[y1, y2], _reference(x), atol=1e-12)
    with pytest.raises(AnalysisError, match='channel'):
        filt.process(np.zeros((3, 3)))
    with pytest.raises(AnalysisError, match='channel'):
        filt.step(1.0)


# ------------------------------------------------------------------ zero-phase

def test_zero_phase_lowpass_has_no_delay_and_squared_gain():
    t = _t(20)
    f0 = 15.0
    x = np.sin(2 * np.pi * f0 * t)
    y = dsp.zero_phase_lowpass(x, FS)
    mid = slice(5000, 15000)
    g2 = _gain(dsp.design_lowpass(FS), f0)[0] ** 2
    np.testing.assert_allclose(y[mid], g2 * x[mid], atol=1e-6)   # no phase shift
    xy = np.c_[x, 2 * x]
    np.testing.assert_allclose(dsp.zero_phase_lowpass(xy, FS)[:, 1], 2 * y, atol=1e-12)


def test_zero_phase_rejects_short_or_bad_records():
    with pytest.raises(AnalysisError, match='too short'):
        dsp.zero_phase_lowpass(np.ones(5), FS)
    with pytest.raises(AnalysisError, match='empty'):
        dsp.zero_phase_lowpass([], FS)
    with pytest.raises(AnalysisError, match='non-finite'):
        dsp.zero_phase_lowpass(np.r_[np.ones(100), np.nan], FS)


# ------------------------------------------------------------------ PSD

def test_psd_defaults_give_0p1_hz_bins_and_parseval_for_noise_plus_tone():
    t = _t(60)
    x = 0.7 * RNG.standard_normal(t.size) + 2.0 * np.sin(2 * np.pi * 0.83 * t) + 5.0
    f, p = spectra.psd(x, FS)
    df = f[1] - f[0]
    assert df == pytest.approx(spectra.PSD_RESOLUTION_HZ)
    assert f[-1] == pytest.approx(FS / 2)
    # Integral of the one-sided density = variance. 60 s of noise: the estimate's own
    # scatter is ~1 %, hence 3 %.
    assert np.sum(p) * df == pytest.approx(np.var(x), rel=0.03)


@pytest.mark.parametrize('n', [60000, 25000, 4000, 300])
def test_psd_parseval_for_a_tone_at_any_record_length(n):
    x = np.sin(2 * np.pi * 7.3 * np.arange(n) / FS + 0.4)
    f, p = spectra.psd(x, FS)
    # Short records fall back to one periodogram of the whole record.
    assert f[1] == pytest.approx(max(spectra.PSD_RESOLUTION_HZ, FS / n))
    assert np.sum(p) * (f[1] - f[0]) == pytest.approx(0.5, rel=0.03)


def test_psd_multichannel_matches_per_channel():
    x = RNG.standard_normal((5000, 3))
    f, p = spectra.psd(x, FS, nperseg=1000)
    assert p.shape == (f.size, 3)
    np.testing.assert_allclose(p[:, 1], spectra.psd(x[:, 1], FS, nperseg=1000)[1])


@pytest.mark.parametrize('f0', [0.83, 1.67, 3.37, 12.345])
def test_sine_peaks_at_its_frequency(f0):
    t = _t(60)
    x = np.sin(2 * np.pi * f0 * t + 1.0) + 0.05 * RNG.standard_normal(t.size)
    f, p = spectra.psd(x, FS)
    df = f[1] - f[0]
    assert abs(f[np.argmax(p)] - f0) <= df / 2
    (fp, pp), = spectra.find_peaks_spectrum(f, p, n=1)
    assert abs(fp - f0) <= 0.1 * df                  # interpolation: better than a bin
    assert pp >= p.max()


def test_find_peaks_returns_strongest_first_above_min_freq():
    t = _t(60)
    x = (1.0 * np.sin(2 * np.pi * 0.83 * t) + 0.5 * np.sin(2 * np.pi * 2.49 * t)
         + 0.25 * np.sin(2 * np.pi * 9.1 * t) + 3.0 * np.sin(2 * np.pi * 0.05 * t))
    f, p = spectra.psd(x, FS)
    peaks = spectra.find_peaks_spectrum(f, p, n=3, min_freq=0.5)
    freqs = [round(fr, 1) for fr, _ in peaks]
    assert freqs == [0.8, 2.5, 9.1]
    powers = [pw for _, pw in peaks]
    assert powers == sorted(powers, reverse=True)
    assert len(spectra.find_peaks_spectrum(f, p, n=50, min_freq=0.5)) <= 50
    assert spectra.find_peaks_spectrum(f, np.ones_like(f)) == []


def test_psd_rejects_bad_input():
    with pytest.raises(AnalysisError, match='empty'):
        spectra.psd(np.array([]), FS)
    with pytest.raises(AnalysisError, match='non-finite.*first at index 7'):
        spectra.psd(np.r_[np.zeros(7), np.nan, np.zeros(100)], FS)
    with pytest.raises(AnalysisError, match='at least 16'):
        spectra.psd(np.ones(10), FS)
    with pytest.raises(AnalysisError, match='nperseg'):
        spectra.psd(np.ones(100), FS, nperseg=200)
    with pytest.raises(AnalysisError, match='noverlap'):
        spectra.psd(np.ones(100), FS, nperseg=50, noverlap=50)
    with pytest.raises(AnalysisError, match='real-valued'):
        spectra.psd(np.ones(100, complex), FS)
    with pytest.raises(AnalysisError, match='fs'):
        spectra.psd(np.ones(100), -1.0)


def test_spectrogram_tracks_a_speed_ramp():
    t = _t(40)
    f_inst = 0.83 + (1.67 - 0.83) * t / t[-1]          # 50 -> 100 rpm
    x = np.sin(2 * np.pi * np.cumsum(f_inst) / FS)
    f, tt, s = spectra.spectrogram(x, FS)
    assert f[1] == pytest.approx(1 / spectra.SPECTROGRAM_SEGMENT_S)
    assert tt[1] - tt[0] == pytest.approx(1.0)
    ridge = f[np.argmax(s, axis=0)]
    expect = 0.83 + (1.67 - 0.83) * tt / t[-1]
    assert np.max(np.abs(ridge - expect)) <= f[1]
    _, _, s3 = spectra.spectrogram(np.c_[x, x, x], FS)
    assert s3.shape == (3, *s.shape)


# ------------------------------------------------------------------ synchronous share

def test_synchronous_ratio_is_one_for_pure_1x():
    t = _t(60)
    for f0 in (0.83, 1.67):
        f, p = spectra.psd(np.sin(2 * np.pi * f0 * t + 0.2), FS)
        assert spectra.synchronous_ratio(f, p, f0) > 0.999


def test_synchronous_ratio_of_a_mixture_matches_power_shares():
    t = _t(60)
    f0, a1, a2, sigma = 1.67, 1.0, 1.5, 0.8
    x = (a1 * np.sin(2 * np.pi * f0 * t) + a2 * np.sin(2 * np.pi * 4.3 * t)
         + sigma * RNG.standard_normal(t.size))
    f, p = spectra.psd(x, FS)
    hw = 0.3
    # White noise spreads sigma^2 evenly over 0..fs/2; the 1x band holds 2*hw of it.
    noise_band = sigma**2 * 2 * hw / (FS / 2)
    total = a1**2 / 2 + a2**2 / 2 + sigma**2 * (1 - 0.1 / (FS / 2))
    expect = (a1**2 / 2 + noise_band) / total
    got = spectra.synchronous_ratio(f, p, f0, half_width=hw)
    assert got == pytest.approx(expect, rel=0.03)
    assert spectra.synchronous_ratio(f, p, f0) == pytest.approx(got, rel=1e-9)  # default hw
    h = spectra.harmonic_bands(f, p, f0, 3, half_width=hw)
    assert h[0] == pytest.approx(got)
    assert h[1] < 0.01 and h[2] < 0.01
    pp = np.c_[p, p]
    np.testing.assert_allclose(spectra.synchronous_ratio(f, pp, f0), [got, got])


def test_synchronous_ratio_rejects_bad_arguments():
    f, p = spectra.psd(RNG.standard_normal(2000), FS)
    with pytest.raises(AnalysisError, match='f_sync'):
        spectra.synchronous_ratio(f, p, 900.0)
    with pytest.raises(AnalysisError, match='half_width'):
        spectra.synchronous_ratio(f, p, 5.0, half_width=0.0)
    with pytest.raises(AnalysisError, match='overlap'):
        spectra.harmonic_bands(f, p, 1.0, half_width=0.6)
    with pytest.raises(AnalysisError, match='bins'):
        spectra.synchronous_ratio(f[:-1], p, 5.0)
    assert math.isnan(spectra.harmonic_bands(f, p, 300.0, 2)[1])


# ------------------------------------------------------------------ integration

@pytest.mark.parametrize('f0', [0.83, 1.67])
@pytest.mark.parametrize('phase', [0.0, 1.1])
def test_integrating_acceleration_recovers_displacement(f0, phase):
    t = _t(60)
    amp, w = 1.2e-3, 2 * np.pi * f0
    d_true = amp * np.sin(w * t + phase) + 4e-3          # offset is unobservable
    a = -amp * w**2 * np.sin(w * t + phase) + 0.02       # + accelerometer bias
    v, d = dsp.integrate_acceleration(a, FS)
    inner = (t > 5) & (t < t[-1] - 5)                   # > 1/highpass from the ends

    def fitted_amplitude(sig):
        m = np.c_[np.sin(w * t[inner]), np.cos(w * t[inner]), np.ones(inner.sum())]
        c = np.linalg.lstsq(m, sig[inner], rcond=None)[0]
        return math.hypot(c[0], c[1])

    assert fitted_amplitude(d) == pytest.approx(amp, rel=0.01)
    assert fitted_amplitude(v) == pytest.approx(amp * w, rel=0.01)
    # The loss is exactly the documented high-pass gain; integration adds no phase.
    g = dsp.integration_gain(f0)
    assert fitted_amplitude(d) == pytest.approx(g * amp, rel=5e-4)
    assert np.max(np.abs(d[inner] - g * (d_true[inner] - 4e-3))) < 0.01 * amp
    v_true = amp * w * np.cos(w * t + phase)
    assert np.max(np.abs(v[inner] - g * v_true[inner])) < 0.01 * amp * w


def test_integration_controls_drift_from_noise_and_bias():
    t = _t(60)
    a = 0.05 + RNG.normal(0.0, 0.01, t.size)             # bias + noise, no motion
    v, d = dsp.integrate_acceleration(a, FS, order=4)
    raw = np.cumsum(np.cumsum(a)) / FS**2                # ~ 0.05 * 60**2 / 2 = 90 m
    assert np.max(np.abs(raw)) > 50.0
    # What remains is band-limited noise: analytic rms ~4e-5 m for this noise level and
    # order 4, larger only within ~1/highpass of the ends.
    assert np.max(np.abs(d)) < 1e-3 and np.max(np.abs(v)) < 1e-3
    assert np.std(d[5000:-5000]) < 1e-4
    v2, d2 = dsp.integrate_acceleration(np.c_[a, -a], FS, order=4)
    np.testing.assert_allclose(d2[:, 1], -d, atol=1e-15)


def test_integration_rejects_bad_input():
    with pytest.raises(AnalysisError, match='shorter than 1/highpass'):
        dsp.integrate_acceleration(np.zeros(1000), FS)
    with pytest.raises(AnalysisError, match='non-finite'):
        dsp.integrate_acceleration(np.r_[np.zeros(5000), np.nan], FS)
    with pytest.raises(AnalysisError, match='empty'):
        dsp.integrate_acceleration([], FS)
    with pytest.raises(AnalysisError, match='highpass'):
        dsp.integrate_acceleration(np.zeros(5000), FS, highpass=600)
    v, d = dsp.integrate_acceleration(np.zeros(100), FS, highpass=None)
    assert not d.any()


# ------------------------------------------------------------------ Welch settings, whirl, metrics

def test_welch_segments_are_the_psd_defaults():
    assert spectra.welch_segments(FS) == (10000, 5000)              # 10 s, 0.1 Hz bins
    assert spectra.welch_segments(FS, 8001) == (8001, 4000)         # shortened to the record
    assert spectra.welch_segments(200.0, None, 4.0, 0.75) == (800, 600)
    x = RNG.standard_normal(30000)
    f, p = spectra.psd(x, FS)
    f2, p2 = spectra.psd(x, FS, nperseg=10000, noverlap=5000)
    np.testing.assert_array_equal(p, p2)


@pytest.mark.parametrize('sense', [1.0, -1.0])
def test_whirl_psd_puts_forward_whirl_at_positive_frequency(sense):
    t = _t(30)
    x, y = 3e-3 * np.cos(2 * np.pi * 0.83 * t), sense * 3e-3 * np.sin(2 * np.pi * 0.83 * t)
    f, p = spectra.whirl_psd(x, y, FS)
    assert np.all(np.diff(f) > 0)
    w = metrics.whirl_metrics(f, p)
    assert w.peak_frequency_hz == pytest.approx(sense * 0.83, abs=0.01)
    assert w.forward_power_fraction == pytest.approx(1.0 if sense > 0 else 0.0, abs=1e-6)
    with pytest.raises(AnalysisError, match='same length'):
        spectra.whirl_psd(x, y[:-1], FS)


def test_spectrum_metrics_ignore_the_low_frequency_floor():
    t = _t(60)
    drift = 5.0 * np.sin(2 * np.pi * 0.1 * t)                      # at the floor: drift
    f, p = spectra.psd(np.c_[drift + np.sin(2 * np.pi * 0.83 * t), drift], FS)
    sm = metrics.spectrum_metrics(f, p, 0.83, n_peaks=3, n_harmonics=2)
    assert sm.dominant_frequency_hz == pytest.approx(0.83, abs=0.01)
    assert all(fp > spectra.LOW_FREQUENCY_FLOOR_HZ for fp, _ in sm.peaks)
    assert sm.synchronous_ratio > 0.99 and len(sm.harmonic_shares) == 2
    # a drive slower than the floor has no synchronous ratio (and no error)
    slow = metrics.spectrum_metrics(f, p, 0.15)
    assert math.isnan(slow.synchronous_ratio) and slow.harmonic_shares == ()
    assert math.isnan(metrics.spectrum_metrics(f, p, None).synchronous_ratio)
    assert metrics.sync_frequency(0.0) is None
    assert metrics.sync_frequency(-2 * math.pi) == pytest.approx(1.0)

"""The segmented (bounded-memory) analysis gives the in-memory analysis' summary.json.

Issue 13: ``drill-twin analyze --memory-budget`` reads a long recording in time segments;
its numbers must equal those of the in-memory path key by key, within the bounds of
docs/design.md (Analysis, "Bounded memory"): ``EXACT`` for everything but the signals
integrated from the accelerometer, ``INTEGRATED`` for those.
"""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from drill_twin.analysis.accumulate import (Frames, order_statistic, percentile, Spill,
                                            spilled_orbit_metrics, Stats,
                                            summary_differences, Welch)
from drill_twin.signals.orbit import orbit_metrics
from drill_twin.signals.spectra import psd, spectrogram

#: Relative difference (to the value, or for a near-zero one to its signal's RMS or the
#: clearance) allowed between the paths: rounding of merged sums.
EXACT = 1e-9
#: The same for the accelerometer-integrated signals and orbit, whose mean and line
#: removal and drift high-pass act on each segment with its margins, not the whole record:
#: averages (RMS, radii, centre, percentiles, frequencies, shares) ...
INTEGRATED = 5e-4
#: ... and single-sample extremes (peak, max radius), the radial spread and the count
#: beyond the clearance.
INTEGRATED_EXTREME = 0.1
_EXTREMES = ('.peak', '.max_radius_m', '.beyond_clearance_fraction', '.radial_spread_m')


def _integrated(key: str) -> bool:
    return '_int_' in key or key.startswith('orbit_integrated')


def _check(a: dict, b: dict) -> None:
    """Every difference of the two run entries within its bound."""
    diff = summary_differences(a, b)
    if max(a['orbit_integrated']['aspect_ratio'], b['orbit_integrated']['aspect_ratio']) > 0.99:
        diff.pop('orbit_integrated.major_axis_angle_rad', None)   # a circle has no axis
    exact = {k: v for k, v in diff.items() if not _integrated(k) and v > EXACT}
    assert not exact, exact
    loose = {k: v for k, v in diff.items() if _integrated(k) and v > (
        INTEGRATED_EXTREME if k.endswith(_EXTREMES) else INTEGRATED)}
    assert not loose, loose


# -- accumulators (fast) ---------------------------------------------------------------------
def _blocks(v: np.ndarray, sizes=(1, 7, 1000, 33_333, 250_000)):
    def gen():
        at, k = 0, 0
        while at < v.size:
            n = sizes[k % len(sizes)]
            yield v[at:at + n]
            at, k = at + n, k + 1
    return gen


@pytest.mark.parametrize('kind', ['normal', 'ties', 'constant'])
def test_percentiles_are_exact(kind):
    rng = np.random.default_rng(3)
    v = {'normal': rng.normal(size=600_000),
         'ties': rng.integers(0, 5, size=600_000).astype(float),
         'constant': np.full(300_000, 0.015)}[kind]
    for q in (0, 5, 50, 95, 100):
        assert percentile(_blocks(v), v.size, q) == np.percentile(v, q), q
    assert order_statistic(_blocks(v), 12345) == np.sort(v)[12345]


def test_stats_and_welch_merge_to_the_whole_series():
    rng = np.random.default_rng(4)
    fs = 1000.0
    t = np.arange(123_457) / fs
    y = np.sin(2 * np.pi * 8.8 * t) + 0.1 * rng.normal(size=t.size) + 0.2
    s, w = Stats(), Welch(fs, 10_000, 5_000, 'hann')
    for b in _blocks(y)():
        s.add(b)
        w.add(b)
    st = s.result()
    assert st.mean == pytest.approx(y.mean(), rel=1e-12)
    assert st.std == pytest.approx(y.std(), rel=1e-12)
    assert st.rms == pytest.approx(np.sqrt(np.mean(y * y)), rel=1e-12)
    assert st.peak == np.max(np.abs(y))
    f, p = psd(y, fs, nperseg=10_000, noverlap=5_000)
    fw, pw = w.result()
    np.testing.assert_array_equal(fw, f)
    np.testing.assert_allclose(pw, p, rtol=1e-12, atol=1e-15 * p.max())


def test_spectrogram_frames_merge_to_the_whole_series():
    rng = np.random.default_rng(6)
    fs = 1000.0
    t = np.arange(61_234) / fs
    y = np.sin(2 * np.pi * (1 + 0.05 * t) * t) + 0.1 * rng.normal(size=t.size)
    f, tt, sxx = spectrogram(y, fs)
    whole, grouped = Frames(fs, 4000, 2.5), Frames(fs, 4000, 2.5, group=7)
    for b in _blocks(y)():
        whole.add(b)
        grouped.add(b)
    fw, tw, sw = whole.result()
    np.testing.assert_array_equal(fw, f)
    np.testing.assert_allclose(tw, tt + 2.5, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sw, sxx, rtol=1e-12, atol=0)
    _, tg, sg = grouped.result()
    assert tg.size == math.ceil(tt.size / 7)
    np.testing.assert_allclose(sg[:, 1], sxx[:, 7:14].mean(axis=1), rtol=1e-12)


def test_spilled_orbit_metrics_equal_the_in_memory_ones():
    rng = np.random.default_rng(5)
    t = np.arange(300_000) / 1000.0
    x = 0.010 * np.cos(-2 * np.pi * 8.8 * t) + 2e-4 * rng.normal(size=t.size) + 0.001
    y = 0.012 * np.sin(-2 * np.pi * 8.8 * t)
    spill = Spill(2)
    try:
        for k in range(0, t.size, 77_777):
            spill.append(np.column_stack([x[k:k + 77_777], y[k:k + 77_777]]))
        got = spilled_orbit_metrics(spill, 1000.0)
    finally:
        spill.close()
    want = orbit_metrics(x, y, fs=1000.0)
    assert got.whirl_direction == want.whirl_direction == 'backward'
    for name in want.__dataclass_fields__:
        a, b = getattr(want, name), getattr(got, name)
        if isinstance(a, float):
            assert b == pytest.approx(a, rel=1e-12, abs=1e-15), name


# -- the recording, both paths ---------------------------------------------------------------
@pytest.fixture(scope='module')
def sim(tmp_path_factory):
    from conftest import simulated_recording
    return simulated_recording(tmp_path_factory, 'stream', 90.0, 100.0)


@pytest.mark.slow
def test_segmented_summary_equals_in_memory(sim, tmp_path, monkeypatch):
    import tempfile
    from drill_twin.analysis.offline import process
    from drill_twin.analysis.report import json_safe
    from drill_twin.analysis.streaming import process_streaming
    from conftest import load_quietly
    a = json_safe(process(load_quietly(sim)).summary)
    spill_dir = tmp_path / 'spill'
    spill_dir.mkdir()
    monkeypatch.setattr(tempfile, 'tempdir', str(spill_dir))
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        run = process_streaming(sim, segment_s=15.0)
    # the series spilled to disk are gone with the analysis (a campaign of long recordings
    # must not fill /tmp: one spill file per topic and segment was left behind once)
    assert not list(spill_dir.iterdir())
    b = json_safe(run.summary)
    assert b['settings']['streaming']['n_segments'] == 6
    _check(a, b)
    # the figures' series: bounded, and the orbit tail at full rate
    s = run.series['disp_x']
    tail = s.t_s >= run.span_s[1] - 20.0
    assert np.allclose(np.diff(s.t_s[tail]), 1e-3)
    assert np.max(np.abs(s.ys)) == pytest.approx(a['signals']['disp_x']['peak'], rel=1e-12)


@pytest.mark.slow
def test_cli_memory_budget_streams_and_reports(sim, tmp_path, capsys):
    from drill_twin.cli.main import main
    assert main(['analyze', str(sim), '--out', str(tmp_path / 'mem')]) == 0
    assert main(['analyze', str(sim), '--out', str(tmp_path / 'seg'),
                 '--memory-budget', '64M']) == 0
    a = json.loads((tmp_path / 'mem' / 'summary.json').read_text())
    b = json.loads((tmp_path / 'seg' / 'summary.json').read_text())
    assert 'streaming' not in a['runs'][0]['settings']
    assert b['runs'][0]['settings']['streaming']['n_segments'] >= 2
    assert (tmp_path / 'seg' / 'orbit.png').stat().st_size > 10_000
    _check(a['runs'][0], b['runs'][0])


@pytest.mark.parametrize('text', ['0', '-0.5G', 'lots', '2X'])
def test_bad_memory_budget_is_refused(text, tmp_path, capsys):
    from drill_twin.cli.main import main
    with pytest.raises(SystemExit) as exc:
        main(['analyze', 'x.mcap', '--out', str(tmp_path), f'--memory-budget={text}'])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert repr(text) in err and 'K, M, G or T' in err


@pytest.mark.slow
def test_segmented_estimation_section_equals_in_memory(tmp_path_factory):
    """A recording with the estimator's topics: the estimation section (innovation
    statistics, parameters, estimated vs measured orbit) is the in-memory one."""
    from test_analyze_estimation import recordings
    from drill_twin.analysis.offline import process
    from drill_twin.analysis.report import json_safe
    from drill_twin.analysis.run import AnalysisSettings
    from drill_twin.analysis.streaming import process_streaming
    from conftest import load_quietly
    with_est, _ = recordings.__wrapped__(tmp_path_factory)
    settings = AnalysisSettings(skip_s=0.0)
    a = json_safe(process(load_quietly(with_est), settings).summary)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        b = json_safe(process_streaming(with_est, settings, segment_s=10.0).summary)
    assert 'estimation' in a and a['estimation']['innovation']
    diff = summary_differences(a['estimation'], b['estimation'])
    assert not {k: v for k, v in diff.items() if v > EXACT}, diff

"""``drill-twin analyze`` and :mod:`drill_twin.analysis`: the paper's findings from a recording.

The recordings are 20 s ``simulate`` runs at the paper's two speeds, made once per module.
What must come out (docs/design.md, "What the paper reports"):

* 50 rpm: the displacement spectrum peaks at the drive frequency 0.833 Hz; the response
  is mostly synchronous; forward whirl well inside the 15 mm clearance, no contact.
* 100 rpm: the rotor rolls backwards along the stator (mean radius at the clearance,
  contact all the time); the synchronous share is tiny; the mud force is ~100x larger.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
import warnings

import matplotlib.image
import numpy as np
import pytest
from scipy import fft

from drill_twin.cli.main import main
from drill_twin.signals import dsp
from drill_twin.recording.dataset import DatasetWarning, load_recording
from drill_twin.errors import AnalysisError
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.writer import McapRecorder
from drill_twin.signals.orbit import orbit_metrics
from drill_twin.analysis.offline import analyze, process
from drill_twin.analysis.report import comparison_table, SCHEMA_VERSION, write_report
from drill_twin.analysis.run import AnalysisSettings

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
FIGURES = ('orbit', 'time_histories', 'forces', 'psd')
CLEARANCE = 0.015  # m, (D_s - D_r) / 2 of the default configuration
F_DRIVE_50 = 50 / 60  # Hz


def _simulate(path: Path, *extra: str) -> Path:
    assert main(['simulate', '--out', str(path), '--no-progress', '--seed', '3', *extra]) == 0
    return path


def _quiet_load(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', DatasetWarning)
        return load_recording(*args, **kwargs)


@pytest.fixture(scope='module')
def sims(tmp_path_factory) -> dict[int, Path]:
    tmp = tmp_path_factory.mktemp('sims')
    with contextlib.redirect_stdout(io.StringIO()):
        return {rpm: _simulate(tmp / f'r{rpm}.mcap', '--duration', '20', '--speed-rpm',
                               str(rpm)) for rpm in (50, 100)}


@pytest.fixture(scope='module')
def analysed(sims, tmp_path_factory) -> dict[int, tuple]:
    """rpm -> (RunAnalysis, summary document, output directory)."""
    out = {}
    for rpm, path in sims.items():
        run = process(_quiet_load(path))
        if rpm == 50:      # the files of one report are checked; 100 rpm: the numbers
            target = tmp_path_factory.mktemp(f'report{rpm}')
            out[rpm] = (run, write_report(target, [run]), target)
        else:
            out[rpm] = (run, None, None)
    return out


def _run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(['analyze', *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _check_png(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 200 and image.shape[1] > 200
    assert image[..., :3].std() > 0.01          # not a blank canvas
    return image.shape[1], image.shape[0]


# -- outputs -----------------------------------------------------------------------------------
def test_report_writes_every_file(analysed):
    _, doc, target = analysed[50]
    assert doc['figures'] == {k: f'{k}.png' for k in FIGURES}   # no spectrogram: constant
    for key in FIGURES:
        _check_png(target / f'{key}.png')
    assert not (target / 'spectrogram.png').exists()
    report = (target / 'report.md').read_text()
    for key in FIGURES:
        assert f']({key}.png)' in report
    assert 'zero-phase' in report and '3rd-order Butterworth' in report
    assert '| orbit: mean radius | mm |' in report
    assert {str(target / f) for f in ('summary.json', 'report.md')} <= set(doc['files'])


def test_summary_json_schema(analysed):
    _, _, target = analysed[50]
    doc = json.loads((target / 'summary.json').read_text(),
                     parse_constant=lambda c: pytest.fail(f'{c} in summary.json'))
    assert doc['schema'] == 'drill_twin.analysis/1' and len(doc['runs']) == 1
    run = doc['runs'][0]
    for key in ('label', 'recording', 'window', 'settings', 'drive', 'signals', 'orbit',
                'orbit_integrated', 'forces', 'notes', 'warnings'):
        assert key in run, key
    for key in ('mean', 'std', 'min', 'max'):
        assert f'{key}_rad_s' in run['drive'] and f'{key}_rpm' in run['drive']
    assert run['drive']['mean_rpm'] == pytest.approx(50.0, rel=1e-6)
    assert run['drive']['sync_frequency_hz'] == pytest.approx(F_DRIVE_50, rel=1e-6)
    for name in ('accel_x', 'accel_y', 'disp_x', 'disp_y', 'disp_int_x', 'torque',
                 'mud_force', 'contact_force'):
        sig = run['signals'][name]
        for key in ('dominant_frequency_hz', 'synchronous_ratio', 'rms', 'unit', 'source',
                    'nperseg', 'noverlap'):
            assert key in sig, (name, key)
    for key in ('mean_radius_m', 'radial_spread_m', 'aspect_ratio', 'whirl_direction',
                'whirl_frequency_hz', 'contact_fraction', 'clearance_m'):
        assert key in run['orbit'], key
    st = run['settings']
    assert st['filter'] | {'implementation': None} == {
        'type': 'butterworth', 'btype': 'lowpass', 'order': 3, 'cutoff_hz': 20.0,
        'zero_phase': True, 'implementation': None}
    assert (st['psd']['method'], st['psd']['window']) == ('welch', 'hann')
    assert (st['psd']['nperseg'], st['psd']['noverlap']) == (10000, 5000)   # 10 s at 1 kHz
    w = run['window']
    assert (w['start_s'], w['end_s'], w['skip_s']) == (0.0, 20.0, 5.0)   # 25 % of 20 s
    assert w['analysis_start_s'] == 5.0 and 'skip_rule' in w


# -- the paper's findings ----------------------------------------------------------------------
def test_50rpm_is_synchronous_forward_whirl_inside_the_clearance(analysed):
    run, _, _ = analysed[50]
    s = run.summary
    df = s['signals']['disp_x']['resolution_hz']
    for axis in ('disp_x', 'disp_y', 'accel_x'):
        sig = s['signals'][axis]
        assert abs(sig['dominant_frequency_hz'] - F_DRIVE_50) <= df, axis   # within a bin
        assert sig['synchronous_ratio'] > 0.5, axis
    o = s['orbit']
    assert o['whirl_direction'] == 'forward' and o['forward_power_fraction'] > 0.9
    assert o['mean_radius_m'] < 0.5 * CLEARANCE        # "closer to the centre"
    assert o['max_radius_m'] < CLEARANCE and o['contact_fraction'] == 0.0
    assert o['aspect_ratio'] > 0.9                     # near-circular
    assert abs(o['whirl_peak_frequency_hz'] - F_DRIVE_50) <= df


def test_100rpm_rolls_backwards_on_the_stator(analysed):
    run, _, _ = analysed[100]
    s = run.summary
    o = s['orbit']
    assert o['whirl_direction'] == 'backward' and o['whirl_frequency_hz'] < 0
    assert o['forward_power_fraction'] < 0.1
    # rolling contact: at the clearance to within the contact-spring penetration and the
    # 20 Hz low-pass (|H|^2 = 0.993 at the ~8.8 Hz whirl), i.e. a few per cent
    assert o['mean_radius_m'] == pytest.approx(CLEARANCE, rel=0.03)
    assert o['radial_spread_m'] < 0.05 * o['mean_radius_m']      # a thin annulus
    assert o['contact_fraction'] > 0.95
    for axis in ('disp_x', 'disp_y'):
        assert s['signals'][axis]['synchronous_ratio'] < 0.3
    # backward rolling near R * Omega / delta = 0.08 * 10.47 / 0.015 rad/s = 8.9 Hz
    assert -10.0 < o['whirl_frequency_hz'] < -7.0


def test_mud_force_much_larger_at_100rpm(analysed):
    low, high = analysed[50][0].summary['forces'], analysed[100][0].summary['forces']
    assert high['mud']['rms_n'] > 20 * low['mud']['rms_n']
    assert high['contact']['mean_n'] > 0 and low['contact']['max_n'] == 0


def test_integrated_displacement_agrees_with_truth(analysed):
    """Orbit from the accelerometer vs /rig/truth at 50 rpm.

    The integration's drift high-pass (0.3 Hz, order 3) passes the 0.83 Hz synchronous
    orbit at 0.9987 but also attenuates the slow content of a 20 s run: the decaying free
    whirl near 0.48 Hz (gain ~0.93) and the sub-0.1 Hz drift of the orbit centre (removed).
    So the radius may fall short of the truth by a few per cent (5 % allowed), while it
    must match the truth passed through the *same* high-pass to well under 1 %: what is
    left then is sensor noise, bias and trapezoid error (2e-6 at 0.83 Hz).
    """
    run, _, _ = analysed[50]
    o, oi = run.summary['orbit'], run.summary['orbit_integrated']
    assert abs(oi['mean_radius_error']) < 0.05
    assert oi['whirl_direction'] == 'forward'
    sx, sy = run.series['disp_x'], run.series['disp_y']
    n, fs = sx.y.size, sx.fs
    gain = dsp.integration_gain(np.arange(n) * fs / (2 * n), 0.3, 3)

    def highpass(v):
        return fft.idct(fft.dct(v, type=2, norm='ortho') * gain, type=2, norm='ortho')

    ref = orbit_metrics(highpass(sx.y)[sx.span], highpass(sy.y)[sy.span], fs=fs)
    assert oi['mean_radius_m'] == pytest.approx(ref.mean_radius_m, rel=0.01)
    assert o['mean_radius_m'] > 0
    ix = run.series['disp_int_x'].ys
    rms_err = math.sqrt(np.mean((ix - highpass(sx.y)[sx.span]) ** 2))
    assert rms_err < 0.05 * math.sqrt(np.mean(ix ** 2))


# -- command line ------------------------------------------------------------------------------
def test_compare_lays_two_runs_side_by_side(sims, analysed, tmp_path, capsys):
    code, out, err = _run_cli(capsys, str(sims[50]), '--compare', str(sims[100]), '--out',
                              str(tmp_path / 'cmp'))
    assert code == 0, err
    assert 'r50.mcap (50 rpm)' in out and 'r100.mcap (100 rpm)' in out
    doc = json.loads((tmp_path / 'cmp' / 'summary.json').read_text())
    assert [r['label'] for r in doc['runs']] == ['r50.mcap (50 rpm)', 'r100.mcap (100 rpm)']
    rows = {row['key']: row for row in doc['comparison']}
    mud = rows['forces.mud.rms_n']
    assert mud['ratio'] > 20 and mud['values'][1] > mud['values'][0]
    assert rows['orbit.whirl_direction']['values'] == ['forward', 'backward']
    report = (tmp_path / 'cmp' / 'report.md').read_text()
    assert '| quantity | unit | r50.mcap (50 rpm) | r100.mcap (100 rpm) | ratio |' in report
    for key in FIGURES:
        w, h = _check_png(tmp_path / 'cmp' / f'{key}.png')
        single_w, single_h = _check_png(analysed[50][2] / f'{key}.png')
        if key == 'forces':     # runs overlaid, plus a log-scale panel
            assert w == single_w and h > 1.2 * single_h, (w, h, single_w, single_h)
        else:                   # one column of panels per run
            assert w > 1.5 * single_w, (key, w, single_w)


def test_window_and_skip_options(sims, tmp_path, capsys):
    code, out, err = _run_cli(capsys, str(sims[50]), '--out', str(tmp_path / 'w'),
                              '--start', '6', '--end', '16', '--skip', '2')
    assert code == 0, err
    run = json.loads((tmp_path / 'w' / 'summary.json').read_text())['runs'][0]
    w = run['window']
    assert (w['start_s'], w['end_s'], w['skip_s']) == (6.0, 16.0, 2.0)
    assert (w['analysis_start_s'], w['analysis_end_s']) == (8.0, 16.0)
    assert abs(run['signals']['accel_x']['n_samples'] - 8000) <= 1
    assert run['signals']['accel_x']['nperseg'] == 8000      # segment shortened to the span
    assert 'analysed 8.0-16.0 s' in out


def test_default_skip_follows_the_window(sims):
    rec = _quiet_load(sims[50], start_s=4.0, end_s=16.0)
    s = analyze(rec)
    assert s['window']['skip_s'] == pytest.approx(3.0)          # 25 % of 12 s
    assert s['signals']['disp_x']['n_samples'] == pytest.approx(9000, abs=1)


@pytest.mark.parametrize('argv, message', [
    (['{missing}'], 'cannot open recording'),
    (['{text}'], 'is not an MCAP file'),
    (['{r50}', '--start', '30'], 'empty time window'),
    (['{r50}', '--start', '10', '--end', '5'], 'empty time window'),
    (['{r50}', '--start', '19.999'], 'nothing to analyse in the window'),
    (['{r50}', '--skip', '25'], 'leaves nothing'),
    (['{r50}', '--order', '0'], 'order = 0 is out of range'),
    (['{r50}', '--cutoff', '600'], 'cutoff = 600 Hz is out of range'),
    (['{r50}', '--out', '{text}'], 'exists and is not a directory'),
])
def test_bad_input_gives_one_line_and_status_2(sims, tmp_path, capsys, argv, message):
    text = tmp_path / 'notes.txt'
    text.write_text('hello\n')
    names = {'missing': str(tmp_path / 'nope.mcap'), 'text': str(text), 'r50': str(sims[50])}
    argv = [a.format(**names) for a in argv]
    if '--out' not in argv:
        argv += ['--out', str(tmp_path / 'out')]
    code, _, err = _run_cli(capsys, *argv)
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.startswith('drill-twin analyze: error:')]
    assert len(lines) == 1 and message in lines[0], err


def test_settings_are_validated():
    with pytest.raises(AnalysisError, match='psd_overlap = 1.0 is out of range'):
        AnalysisSettings(psd_overlap=1.0)
    with pytest.raises(AnalysisError, match='order = 11'):
        AnalysisSettings(order=11)


# -- recordings that are not a full simulation ------------------------------------------------
def _copy_topics(src: Path, dst: Path, pairs: list[tuple[str, str]]) -> None:
    """Re-record topics of ``src`` under new names (``pairs``: (old, new), old repeatable)."""
    names: dict[str, list[str]] = {}
    for old, new in pairs:
        names.setdefault(old, []).append(new)
    with McapRecorder(dst) as rec:
        for topic, type_name, log_ns, pub_ns, msg in iter_messages(src, topics=list(names)):
            for new in names[topic]:
                rec.add_channel(new, type_name)
                rec.write(new, msg, log_ns, pub_ns)


def test_live_measurement_without_truth_integrates_the_accelerometer(
        sims, analysed, tmp_path):
    """What the real rig records: sensors and drive, plus the twin's prediction.

    No /rig/truth, no model forces; /twin/state and /twin/accel stand in for a twin that
    predicts the rig perfectly (copies of the simulated truth and accelerometer).
    """
    meas = tmp_path / 'measured.mcap'
    _copy_topics(sims[50], meas, [('/rig/accel', '/rig/accel'), ('/rig/torque', '/rig/torque'),
                                  ('/drive/state', '/drive/state'),
                                  ('/rig/truth', '/twin/state'), ('/rig/accel', '/twin/accel')])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        rec = load_recording(meas)
    # truth, model forces and commands are optional: listed, not warned about
    assert not [w for w in caught if issubclass(w.category, DatasetWarning)]
    assert {'/rig/truth', '/twin/mud_force', '/twin/contact_force'} <= set(rec.missing)
    run = process(rec)
    s = run.summary
    o = s['orbit']
    assert o['source'].startswith('integrated from /rig/accel')
    truth = analysed[50][0].summary['orbit']
    assert o['mean_radius_m'] == pytest.approx(truth['mean_radius_m'], rel=0.05)
    assert o['whirl_direction'] == 'forward' and 'contact_fraction' not in o
    # the twin's orbit is analysed alongside: here it is the truth itself (the copy has
    # no /drive/command at 0 s, so it starts 1 ms later and the span shifts by 1 ms)
    assert s['orbit_twin']['mean_radius_m'] == pytest.approx(truth['mean_radius_m'],
                                                             rel=1e-3)
    assert s['signals']['twin_disp_x']['synchronous_ratio'] == pytest.approx(
        analysed[50][0].summary['signals']['disp_x']['synchronous_ratio'], rel=1e-3)
    assert s['signals']['twin_accel_x']['rms'] == pytest.approx(
        s['signals']['accel_x']['rms'], rel=1e-9)
    assert s['forces'] == {}
    doc = write_report(tmp_path / 'meas', [run])
    assert set(doc['figures']) == {'orbit', 'time_histories', 'psd'}   # no model forces
    report = (tmp_path / 'meas' / 'report.md').read_text()
    assert 'forces.png' not in report and 'integrated from /rig/accel' in report


def test_chuck_frame_accelerometer_is_rotated_into_the_stator_frame(tmp_path):
    path = tmp_path / 'chuck.mcap'
    with contextlib.redirect_stdout(io.StringIO()):
        _simulate(path, '--duration', '20', '--speed-rpm', '50', '--set',
                  'sensors.accel_frame=chuck')
    rec = _quiet_load(path)
    assert rec['/rig/accel'].frame_id == 'chuck'
    run = process(rec)
    assert any('rotated from the chuck frame' in n for n in run.summary['notes'])
    assert abs(run.summary['orbit_integrated']['mean_radius_error']) < 0.05
    assert run.summary['signals']['accel_x']['dominant_frequency_hz'] == pytest.approx(
        F_DRIVE_50, abs=0.1)


def test_speed_ramp_gets_a_spectrogram(tmp_path, capsys):
    path = tmp_path / 'ramp.mcap'
    with contextlib.redirect_stdout(io.StringIO()):
        _simulate(path, '--duration', '12', '--ramp-rpm', '30:90')
    code, _, err = _run_cli(capsys, str(path), '--out', str(tmp_path / 'ramp'))
    assert code == 0, err
    doc = json.loads((tmp_path / 'ramp' / 'summary.json').read_text())
    run = doc['runs'][0]
    assert run['drive']['speed_varies'] is True
    assert run['window']['skip_s'] == pytest.approx(3.0)        # 25 %: no settling rule
    assert doc['figures']['spectrogram'] == 'spectrogram.png'
    _check_png(tmp_path / 'ramp' / 'spectrogram.png')
    assert '](spectrogram.png)' in (tmp_path / 'ramp' / 'report.md').read_text()


def test_comparison_reads_run_entries_of_older_summaries(analysed):
    """Rows are looked up by key path: an entry lacking keys (an older writer) gives None."""
    _, _, target = analysed[50]
    new = json.loads((target / 'summary.json').read_text())
    assert new['schema'] == f'drill_twin.analysis/{SCHEMA_VERSION}'
    old = json.loads(json.dumps(new['runs'][0]))
    del old['orbit']['whirl_peak_frequency_hz'], old['forces']
    rows = {r['key']: r for r in comparison_table([old, new['runs'][0]])}
    assert rows['orbit.whirl_peak_frequency_hz']['values'][0] is None
    assert rows['forces.mud.rms_n']['values'][0] is None
    assert rows['orbit.mean_radius_m']['ratio'] == pytest.approx(1.0)

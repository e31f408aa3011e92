"""`drill-twin import`: DAQ CSV / MAT files into contract MCAP, and its error messages."""
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.io import savemat

from drill_twin.cli.main import main
from drill_twin.recording.reader import iter_messages

ROOT = Path(__file__).resolve().parents[1]
EX = ROOT / 'examples'
G = 9.80665


def _import(src, mapping, out):
    return main(['import', str(src), '--mapping', str(mapping), '--out', str(out)])


@pytest.mark.parametrize('src', ['daq_50rpm.csv', 'daq_50rpm.mat'])
def test_example_imports_with_units_converted(tmp_path, src):
    out = tmp_path / 'lab.mcap'
    assert _import(EX / src, EX / 'daq_mapping.yaml', out) == 0
    raw = np.loadtxt(EX / 'daq_50rpm.csv', delimiter=',', skiprows=1)
    msgs = {}
    for topic, _, log_ns, _, msg in iter_messages(out):
        msgs.setdefault(topic, []).append((log_ns, msg))
    assert {t: len(v) for t, v in msgs.items()} == {
        '/rig/accel': 2000, '/rig/torque': 2000, '/drive/state': 2000, '/rig/truth': 2000}
    acc = np.array([m.linear_acceleration.x for _, m in msgs['/rig/accel']])
    np.testing.assert_allclose(acc, raw[:, 1] * G, rtol=1e-8)      # g -> m/s^2
    x = np.array([m.position[0] for _, m in msgs['/rig/truth']])
    np.testing.assert_allclose(x, raw[:, 3] * 1e-3, rtol=1e-8)      # mm -> m
    w = np.array([m.velocity[0] for _, m in msgs['/drive/state']])
    np.testing.assert_allclose(w, raw[:, 6] * math.pi / 30, rtol=1e-8)  # rpm -> rad/s
    tq = np.array([m.wrench.torque.z for _, m in msgs['/rig/torque']])
    np.testing.assert_allclose(tq, raw[:, 5] * 1e-3, rtol=1e-8, atol=1e-12)  # N*mm -> N*m
    # stamps: start_time + the time column, exactly (to the ns)
    t0 = 1551434400 * 10**9  # 2019-03-01T10:00:00Z
    stamps = np.array([t for t, _ in msgs['/rig/accel']])
    np.testing.assert_array_equal(stamps - t0, np.round(raw[:, 0] * 1e9).astype(np.int64))
    # the drive angle is integrated from the speed when not mapped
    phi = np.array([m.position[0] for _, m in msgs['/drive/state']])
    assert phi[-1] == pytest.approx(w.mean() * (stamps[-1] - stamps[0]) * 1e-9, rel=1e-3)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


MAP = 'time: {column: t, unit: s}\ntopics:\n  /rig/accel:\n    x: {column: ax, unit: %s}\n'


@pytest.mark.parametrize('csv_text,unit,fragment', [
    ('t,ax\n0,1\n0.1,2\n', 'rpm', "unit 'rpm' is not a acceleration unit ('rpm' is a "
                                  "angular_velocity unit)"),
    ('t,ax\n0,1\n0.1,2\n', 'furlong', "unit 'furlong' is not a acceleration unit"),
    ('t,ay\n0,1\n0.1,2\n', 'g', "column 'ax' not found"),
    ('t,ax\n0,1\n0.1,2\n0.05,3\n', 'g', 'not strictly increasing at row 2'),
    ('t,ax\n0,1\n0.1,x\n', 'g', 'line 3: not a number'),
    ('t,ax\n0,1\n0.1\n', 'g', 'line 3: 1 values for 2 columns'),
    ('t,ax\n', 'g', 'no data rows'),
    ('t,ax\n0,1\n0.1,nan\n', 'g', 'non-finite value at row 1'),
])
def test_bad_files_and_mappings_give_clear_errors(tmp_path, capsys, csv_text, unit, fragment):
    src = _write(tmp_path, 'd.csv', csv_text)
    mapping = _write(tmp_path, 'm.yaml', MAP % unit)
    out = tmp_path / 'o.mcap'
    assert _import(src, mapping, out) == 2
    err = capsys.readouterr().err
    assert fragment in err and 'Traceback' not in err
    assert not out.exists()


def test_mat_with_unequal_lengths_is_refused(tmp_path, capsys):
    src = tmp_path / 'd.mat'
    savemat(src, {'t': np.arange(10) * 0.01, 'ax': np.zeros(9)})
    mapping = _write(tmp_path, 'm.yaml', MAP % 'g')
    assert _import(src, mapping, tmp_path / 'o.mcap') == 2
    assert 'unequal lengths (ax: 9, t: 10)' in capsys.readouterr().err


def test_rate_instead_of_time_column(tmp_path):
    src = _write(tmp_path, 'd.csv', 'ax\n0.1\n0.2\n0.3\n')
    mapping = _write(tmp_path, 'm.yaml',
                     'time: {rate: 500}\ntopics:\n  /rig/accel: {x: {column: ax, unit: g}}\n')
    out = tmp_path / 'o.mcap'
    assert _import(src, mapping, out) == 0
    stamps = [t for _, _, t, _, _ in iter_messages(out)]
    assert stamps == [0, 2_000_000, 4_000_000]


def test_unknown_topic_and_field(tmp_path, capsys):
    src = _write(tmp_path, 'd.csv', 't,ax\n0,1\n0.1,2\n')
    for text, frag in [('time: {column: t, unit: s}\ntopics: {/rig/foo: {x: {column: ax}}}\n',
                        "'/rig/foo' cannot be imported"),
                       ('time: {column: t, unit: s}\ntopics: {/rig/accel: {z: {column: ax}}}\n',
                        '/rig/accel.z: unknown field'),
                       ('topics: {}\n', 'needs a "time" entry')]:
        mapping = _write(tmp_path, 'm.yaml', text)
        assert _import(src, mapping, tmp_path / 'o.mcap') == 2
        assert frag in capsys.readouterr().err


@pytest.mark.parametrize('src', ['daq_50rpm.csv', 'daq_50rpm.mat'])
def test_imported_experiment_goes_through_analyze(tmp_path, src):
    import json
    out = tmp_path / 'lab.mcap'
    assert _import(EX / src, EX / 'daq_mapping.yaml', out) == 0
    assert main(['analyze', str(out), '--out', str(tmp_path / 'report')]) == 0
    doc = json.loads((tmp_path / 'report' / 'summary.json').read_text())
    run = doc['runs'][0]
    text = json.dumps(run)
    assert 'dominant_frequency_hz' in text and 'mean_radius_m' in text
    # the example is a 50 rpm run: the orbit is forward and synchronous
    assert '"whirl_direction": "forward"' in text
    assert (tmp_path / 'report' / 'orbit.png').stat().st_size > 5000


def _topics(path):
    msgs = {}
    for topic, _, log_ns, _, msg in iter_messages(path):
        msgs.setdefault(topic, []).append((log_ns, msg))
    return msgs


def test_torsional_mat_export_keeps_every_channel(tmp_path, capsys):
    """MATLAB v5 vectors of a torsional rig: the twist rate is derived from two speeds,
    the twist integrated from it, the weight on bit carried as an extra topic."""
    from scipy.io import loadmat
    out = tmp_path / 'torsion.mcap'
    assert _import(EX / 'daq_torsion.mat', EX / 'torsion_mapping.yaml', out) == 0
    printed = capsys.readouterr().out
    assert "variable 'fs' not imported" in printed
    raw = loadmat(EX / 'daq_torsion.mat', squeeze_me=True)
    msgs = _topics(out)
    assert sorted(msgs) == ['/daq/bit_speed', '/daq/wob', '/drive/state', '/rig/torque',
                            '/rig/truth']
    assert all(len(v) == raw['time'].size for v in msgs.values())
    rate = np.array([m.velocity[2] for _, m in msgs['/rig/truth']])
    np.testing.assert_allclose(rate, (raw['bit_speed'] - raw['top_speed']) * math.pi / 30,
                               rtol=1e-12, atol=1e-12)
    twist = np.array([m.position[2] for _, m in msgs['/rig/truth']])
    t = raw['time']
    expected = np.concatenate([[0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    np.testing.assert_allclose(twist, expected, atol=1e-9)
    # x, y are not measured: NaN, not a rotor resting at the centre
    assert all(math.isnan(m.position[0]) for _, m in msgs['/rig/truth'][:10])
    wob = np.array([m.data for _, m in msgs['/daq/wob']])
    np.testing.assert_allclose(wob, raw['wob'])
    assert [t for t, _ in msgs['/daq/wob']] == [t for t, _ in msgs['/rig/torque']]


def test_csv_with_units_row_carries_unmapped_columns(tmp_path, capsys):
    src = _write(tmp_path, 'd.csv', 'Time,Top speed,Bit speed,WOB,Temp,Note\n'
                 's,rpm,rpm,kN,degC,-\n0,60,0,1.2,21,1\n0.001,60,30,1.3,21,2\n'
                 '0.002,60,90,1.1,22,3\n')
    mapping = _write(tmp_path, 'm.yaml', 'time: {column: Time}\ntopics:\n  /drive/state:\n'
                     '    velocity: {column: Top speed}\n  /rig/truth:\n'
                     "    twist_rate: {expr: '(`Bit speed` - `Top speed`) / 1', unit: rpm}\n"
                     'ignore: [Note]\n')
    out = tmp_path / 'o.mcap'
    assert _import(src, mapping, out) == 0
    printed = capsys.readouterr().out
    assert "unmapped column 'WOB' carried as /daq/WOB" in printed
    assert "unmapped column 'Temp' carried as /daq/Temp" in printed
    assert 'ignored (mapping "ignore"): Note' in printed
    msgs = _topics(out)
    assert '/daq/Note' not in msgs and '/daq/Bit_speed' not in msgs
    # kN from the units row -> N; an unknown unit (degC) is carried as it is
    assert [m.data for _, m in msgs['/daq/WOB']] == pytest.approx([1200, 1300, 1100])
    assert [m.data for _, m in msgs['/daq/Temp']] == [21, 21, 22]
    w = [m.velocity[0] for _, m in msgs['/drive/state']]
    assert w == pytest.approx([2 * math.pi] * 3)                   # rpm from the units row
    assert [m.velocity[2] for _, m in msgs['/rig/truth']] == pytest.approx(
        [-2 * math.pi, -math.pi, math.pi])


@pytest.mark.parametrize('expr,fragment', [
    ("__import__('os').system('true')", 'is not allowed in expr'),
    ('ax ** 2', "'ax ** 2' is not allowed"),
    ('ax.real', "'ax.real' is not allowed"),
    ('ax +', 'is not valid'),
    ('ax - bx', "column 'bx' not found"),
    ('2 * 3', 'reads no column'),
])
def test_unsafe_or_bad_expressions_are_refused(tmp_path, capsys, expr, fragment):
    src = _write(tmp_path, 'd.csv', 't,ax\n0,1\n0.1,2\n')
    mapping = _write(tmp_path, 'm.yaml', 'time: {column: t, unit: s}\ntopics:\n'
                     f'  /rig/accel:\n    x: {{expr: "{expr}", unit: g}}\n')
    assert _import(src, mapping, tmp_path / 'o.mcap') == 2
    err = capsys.readouterr().err
    assert fragment in err and '/rig/accel.x' in err and 'Traceback' not in err


def test_unit_disagreeing_with_the_units_row_is_refused(tmp_path, capsys):
    src = _write(tmp_path, 'd.csv', 't,ax\ns,g\n0,1\n0.1,2\n')
    assert _import(src, _write(tmp_path, 'm.yaml', MAP % 'm/s^2'), tmp_path / 'o.mcap') == 2
    assert "unit 'm/s^2' disagrees with the file's unit 'g'" in capsys.readouterr().err
    mapping = _write(tmp_path, 'x.yaml', MAP % 'g' + 'extra: {t2: {column: t, unit: furlong}}\n')
    assert _import(src, mapping, tmp_path / 'o.mcap') == 2
    assert "extra.t2: unit 'furlong' is unknown" in capsys.readouterr().err


def test_stray_stamps_before_the_clock_do_not_stretch_the_window(tmp_path):
    """Diagnostics logged at time 0 (a node on sim time before /clock) beside DAQ streams
    stamped in 2018: the analysis window is that of the contract streams, with a warning."""
    import warnings
    from drill_twin.analysis.offline import process
    from drill_twin.analysis.run import AnalysisSettings
    from drill_twin.recording.dataset import load_recording
    from drill_twin.recording.importer import import_file, load_mapping
    from drill_twin.recording.writer import McapRecorder
    out = tmp_path / 'mixed.mcap'
    with McapRecorder(str(out), flush_interval_s=None) as rec:
        import_file(EX / 'daq_torsion.mat', load_mapping(EX / 'torsion_mapping.yaml'), rec)
        rec.add_channel('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')
        rec.write('/diagnostics', {'header': {'stamp': {'sec': 0, 'nanosec': 0}}}, 0, 0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        run = process(load_recording(out), AnalysisSettings())
    assert run.window.start_s == 0.0 and run.window.end_s == pytest.approx(20.0, abs=0.01)
    assert run.window.skip_s == pytest.approx(5.0, abs=0.01)
    assert any('the window is that of the analysed topics' in str(w.message) for w in caught)

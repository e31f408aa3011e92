"""`drill-twin lab`: the whole lab in one process, live and against a recording."""
import numpy as np
import pytest

from drill_twin.cli.main import main
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.summary import summary

PER_SAMPLE = ('/rig/accel', '/rig/torque', '/rig/truth', '/twin/state', '/twin/accel',
              '/twin/mud_force', '/twin/contact_force')


def _stamps(path, topic):
    return np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                     for _, _, _, _, m in iter_messages(path, [topic])], dtype=np.int64)


def _positions(path, topic):
    """{stamp: (x, y, twist)} of a rotor JointState stream."""
    return {t: np.array(m.position[:3]) for t, m in zip(
        _stamps(path, topic), (m for *_, m in iter_messages(path, [topic])))}


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('lab')
    rec = out / 'run.mcap'
    assert main(['lab', '--duration', '6', '--speed-rpm', '100', '--record', str(rec),
                 '--report', str(out / 'report')]) == 0
    return rec, out / 'report'


@pytest.mark.slow
def test_live_lab_records_every_sample_of_every_stream(live_run):
    rec, _ = live_run
    info = summary(rec)
    assert info['indexed']
    counts = {t: info['topics'][t]['count'] for t in PER_SAMPLE}
    rig = {counts[t] for t in PER_SAMPLE if t.startswith('/rig/')}
    twin = {counts[t] for t in PER_SAMPLE if t.startswith('/twin/')}
    assert len(rig) == 1 and len(twin) == 1, counts       # every stream: every sample
    assert counts['/rig/accel'] > 5500                    # ~6 s at 1 kHz (plus start-up)
    for topic, perf in (('/rig/accel', '/rig/performance'), ('/twin/state', '/twin/performance')):
        d = np.diff(_stamps(rec, topic))
        assert np.all(d > 0), f'{topic}: duplicate or out-of-order stamps'
        if np.any(d != 1_000_000):
            # only the documented catch-up policy may leave a gap: an overloaded machine
            # makes the model skip a backlog, and it must say so on its diagnostics
            skips = max([float(kv.value) for *_, m in iter_messages(rec, [perf])
                         for kv in m.status[0].values if kv.key == 'backlog_skips'],
                        default=0.0)
            assert skips > 0, f'{topic}: gaps in the 1 ms grid without a reported skip'
    # rig and twin streams cover the same run (they join the recording as the recorder
    # discovers them, and stop a tick apart at most)
    rig_t, twin_t = _stamps(rec, '/rig/truth'), _stamps(rec, '/twin/state')
    assert abs(int(rig_t[-1]) - int(twin_t[-1])) <= 40_000_000
    assert min(rig_t[-1], twin_t[-1]) - max(rig_t[0], twin_t[0]) > 5e9
    # the drive followed the operator's profile
    w = [m.velocity[0] for *_, m in iter_messages(rec, ['/drive/state'])]
    assert max(w) == pytest.approx(100 * np.pi / 30, rel=0.01)


@pytest.mark.slow
def test_live_lab_ends_with_the_analysis_report(live_run):
    _, report = live_run
    assert (report / 'report.md').exists() and (report / 'summary.json').exists()


@pytest.mark.slow
def test_lab_against_a_recording(tmp_path):
    sim = tmp_path / 'sim.mcap'
    assert main(['simulate', '--duration', '4', '--speed-rpm', '50', '--out', str(sim),
                 '--no-progress']) == 0
    rec = tmp_path / 'twin.mcap'
    # the open-loop twin: its agreement with the simulated rig is what the model guarantees
    # (the assimilating default is checked in test_twin_assimilation.py)
    assert main(['lab', '--replay', str(sim), '--record', str(rec), '--twin-set',
                 'estimator.enabled=false', '--report', str(tmp_path / 'report')]) == 0
    info = summary(rec)
    assert info['topics']['/rig/accel']['count'] == summary(sim)['topics']['/rig/accel'][
        'count']
    n_twin = info['topics']['/twin/state']['count']
    assert n_twin > 3000                                   # the twin ran on the recording
    # the twin ran in the recording's time: its stamps lie inside the recording's span
    t_twin = _stamps(rec, '/twin/state')
    t_meas = _stamps(sim, '/rig/accel')
    assert t_meas[0] - 10**9 <= t_twin[0] and t_twin[-1] <= t_meas[-1] + 10**9
    # and it reproduces the simulated rig sample by sample. Both run the same model from
    # the same initial state on the same 1 ms grid; the one difference is the drive: the
    # simulation integrates the servo, the twin follows its 100 Hz /drive/state samples
    # linearly interpolated. Through the 0-50 rpm ramp that interpolation shifts the rotor
    # angle by well under 1 mrad (measured: 0.5 mrad of twist), which moves the ~4 mm
    # orbit by a few um (measured: 2.8 um RMS, 5 um at most). The bounds leave a factor
    # of 4-7: a 1 degree phase error of the twin (70 um) fails them.
    truth = _positions(sim, '/rig/truth')
    twin = _positions(rec, '/twin/state')
    common = sorted(set(truth) & set(twin))
    assert len(common) > 3000
    err = np.array([truth[t] - twin[t] for t in common])          # (x, y, twist)
    radial = np.hypot(err[:, 0], err[:, 1])
    assert np.sqrt(np.mean(radial ** 2)) < 20e-6 and radial.max() < 30e-6, radial.max()
    assert np.abs(err[:, 2]).max() < 2e-3                         # twist, rad


def test_lab_refuses_bad_input(tmp_path, capsys):
    existing = tmp_path / 'keep.mcap'
    existing.write_bytes(b'x')
    assert main(['lab', '--duration', '1', '--record', str(existing)]) == 2
    assert 'overwrite' in capsys.readouterr().err
    assert main(['lab', '--duration', '1', '--speed-rpm', '900']) == 2
    assert 'drive.max_speed' in capsys.readouterr().err

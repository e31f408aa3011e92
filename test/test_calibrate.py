"""`drill-twin calibrate`: parameters recovered from instrument topics only, with intervals
that cover the truth, refusals of what a recording cannot determine, and bad input."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from drill_twin.cli.main import main
from drill_twin.config import Config, load_config
from drill_twin.model.profile import SpeedProfile
from drill_twin.recording.writer import McapRecorder
from drill_twin.studies.calibrate import Z95, calibrate, covariance, sandwich_covariance
from drill_twin.studies.simulate import run_simulation

INSTRUMENTS = ('/rig/accel', '/rig/torque', '/drive/state')
EXAMPLES = Path(__file__).resolve().parent.parent / 'examples'
#: the dry rig of the recordings: every fitted value off the prior
DRY_TRUTH = {'unbalance.radius': 0.011, 'shaft.lateral_stiffness': 9.9,
             'shaft.lateral_damping': 0.12}
DRY_PRIOR = ['--set', 'mud.enabled=false', '--set', 'unbalance.radius=0.01']


class _Only:
    """A sink that keeps only some topics (the rig's answer key and the twin stripped)."""

    def __init__(self, rec: McapRecorder, topics=INSTRUMENTS):
        self.rec, self.topics = rec, topics

    def add_channel(self, topic, type_name, qos=None):
        return self.rec.add_channel(topic, type_name, qos) if topic in self.topics else -1

    def write(self, topic, msg, log_ns, pub_ns):
        if topic in self.topics:
            self.rec.write(topic, msg, log_ns, pub_ns)


def _record(path: Path, truth: dict, duration: float, ramp_rpm: tuple, seed: int = 0,
            topics=INSTRUMENTS, **extra) -> Path:
    cfg = Config().replace(**{**truth, 'sensors.seed': seed, **extra})
    with McapRecorder(str(path), flush_interval_s=None) as rec:
        run_simulation(cfg, duration, _Only(rec, topics),
                       profile=SpeedProfile.ramp_rpm(*ramp_rpm, duration))
    return path


@pytest.fixture(scope='module')
def dry_runup(tmp_path_factory):
    """16 s run-up through the dry rotor's resonance (29 rpm) at 500 Hz."""
    path = tmp_path_factory.mktemp('cal') / 'dry.mcap'
    return _record(path, {**DRY_TRUTH, 'mud.enabled': False}, 16.0, (22.0, 36.0),
                   **{'sensors.rate': 500.0})


def _run(capsys, *argv):
    code = main(['calibrate', *argv, '--no-progress'])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_dry_runup_recovers_e_kl_cl_with_covering_intervals(dry_runup, tmp_path, capsys):
    out = tmp_path / 'params.yaml'
    code, text, _ = _run(capsys, str(dry_runup), '--fit', 'unbalance.radius',
                         '--fit', 'shaft.lateral_stiffness', '--fit', 'shaft.lateral_damping',
                         *DRY_PRIOR, '--set', 'sensors.rate=500', '--out', str(out))
    assert code == 0, text
    assert 'not determined' not in text and '95 % interval' in text
    assert 'residual ax: RMS' in text
    values = load_config(out).to_dict()   # the file simulate --config reads
    for key, truth in DRY_TRUTH.items():
        assert values[key] == pytest.approx(truth, rel=0.03), key
        row = next(line for line in text.splitlines() if line.startswith(key))
        lo, hi = (float(v) for v in row.split('[')[1].rstrip(']').split(','))
        assert lo <= truth <= hi, row
    assert values['mud.enabled'] is False   # the prior's settings travel with the fit
    # the lab reads the twin's section of a ROS 2 parameter file
    assert 'unbalance.radius' in yaml.safe_load(out.read_text())['twin']['ros__parameters']
    sim = tmp_path / 'next.mcap'
    assert main(['simulate', '--config', str(out), '--duration', '0.5', '--out', str(sim),
                 '--no-progress']) == 0


def test_imported_daq_file_steady_speed_flags_lateral_damping(tmp_path, capsys):
    mcap = tmp_path / 'daq.mcap'
    assert main(['import', str(EXAMPLES / 'daq_50rpm.csv'), '--mapping',
                 str(EXAMPLES / 'daq_mapping.yaml'), '--out', str(mcap)]) == 0
    capsys.readouterr()
    out = tmp_path / 'params.yaml'
    code, text, _ = _run(capsys, str(mcap), '--fit', 'unbalance.radius',
                         '--fit', 'shaft.lateral_damping', '--out', str(out))
    assert code == 0, text
    # 8 s at one steady speed: the unbalance is determined, the damping is not
    assert 'not determined: shaft.lateral_damping keeps its prior 0.1' in text
    values = load_config(out).to_dict()
    assert values['unbalance.radius'] == pytest.approx(0.05, rel=0.01)
    assert values['shaft.lateral_damping'] == 0.1


def test_mud_parameter_of_a_dry_recording_is_refused(dry_runup):
    from drill_twin.recording.dataset import load_recording
    rec = load_recording(dry_runup, topics=INSTRUMENTS)
    cfg = Config().replace(**{'mud.enabled': False, 'unbalance.radius': 0.01,
                              'sensors.rate': 500.0})
    result = calibrate(rec, cfg, ('unbalance.radius', 'mud.damping'), window=(0.0, 8.0))
    mud = next(e for e in result.estimates if e.key == 'mud.damping')
    assert not mud.determined and 'mud.enabled is false' in mud.reason
    assert result.config.mud.damping == cfg.mud.damping
    e = next(e for e in result.estimates if e.key == 'unbalance.radius')
    assert e.determined and np.isfinite(e.std)


def test_bad_input_one_line_exit_2(dry_runup, tmp_path, capsys):
    out = str(tmp_path / 'p.yaml')
    code, _, err = _run(capsys, str(dry_runup), '--fit', 'shaft.stiffness', '--out', out)
    assert code == 2 and "--fit 'shaft.stiffness' is not a parameter" in err
    assert err.count('error:') == 1
    no_accel = _record(tmp_path / 'noacc.mcap', {}, 1.0, (0.0, 30.0),
                       topics=('/rig/torque', '/drive/state'))
    code, _, err = _run(capsys, str(no_accel), '--fit', 'unbalance.radius', '--out', out)
    assert code == 2 and 'has no /rig/accel' in err and err.count('error:') == 1
    code, _, err = _run(capsys, str(dry_runup), '--fit', 'unbalance.radius', *DRY_PRIOR,
                        '--max-iterations', '1', '--out', out)
    assert code == 2 and 'did not converge' in err and err.count('error:') == 1
    assert not Path(out).exists()
    missing = str(tmp_path / 'no_such_dir' / 'p.yaml')
    code, _, err = _run(capsys, str(dry_runup), '--fit', 'unbalance.radius', '--out', missing)
    assert code == 2 and 'does not exist' in err and err.count('error:') == 1


def _ar1(rng, n: int, rho: float) -> np.ndarray:
    """Unit-variance AR(1) noise."""
    from scipy.signal import lfilter
    e = rng.normal(0.0, np.sqrt(1 - rho * rho), n)
    return lfilter([1.0], [1.0, -rho], e)


def test_sandwich_covariance_is_the_white_one_for_white_residuals_and_widens_for_ar1():
    """Two channels of a regression on slow columns (as the model's sensitivities are):
    white residuals give Bartlett window ~1 and the white covariance; AR(1) residuals of
    correlation rho give the long-run factor (1 + rho) / (1 - rho) on the variances (exact
    for columns constant over the correlation time), which the white covariance misses."""
    rng = np.random.default_rng(7)
    n, rho = 20000, 0.8
    t = np.arange(n) / n
    cols = np.column_stack([np.ones(n), np.sin(6 * np.pi * t), np.cos(10 * np.pi * t)])
    jac = np.vstack([cols, 0.5 * cols[:, ::-1]])      # two channels, rows channel by channel
    for r, factor in ((rng.normal(size=2 * n), 1.0),
                      (np.concatenate([_ar1(rng, n, rho), _ar1(rng, n, rho)]),
                       (1 + rho) / (1 - rho))):
        chi2 = float(r @ r) / (r.size - 3)
        cov, lag = sandwich_covariance(jac, r, 2, chi2)
        ratio = np.diag(cov) / np.diag(covariance(jac, chi2))
        assert ratio == pytest.approx(np.full(3, factor), rel=0.25), (lag, ratio)
        assert (lag <= 5) if factor == 1.0 else (lag >= 20), lag
    # a column the residuals do not depend on is not determined
    cov, _ = sandwich_covariance(np.column_stack([jac, np.zeros(2 * n)]), r, 2, chi2)
    assert np.isinf(cov[3, 3]) and np.all(np.isfinite(np.diag(cov)[:3]))


@pytest.mark.slow
def test_intervals_cover_the_truth_over_noise_seeds(dry_runup, tmp_path):
    """95 % intervals over noise seeds: six 16 s dry run-ups through the resonance (e, k_l,
    c_l; seed 0 is the module's recording) and a 90 s ramp across the whirl threshold (D,
    lambda): 20 intervals. If they are honest, the misses are binomial(20, 0.05):
    P(>= 4 misses) = 1.6 %, so at most 3 may miss (intervals half as wide as they should
    be miss a third of the time and pass this with P = 7 %). Every |z| = |error| / sigma
    < 4 (P = 6e-5 each), and the mean |z| within [0.35, 1.4] (0.80 for exact intervals; a
    fit's keys share its noise, so wider than 20 independent values would need): neither
    too narrow nor absurdly wide. All determined (relative std <= 5 %); the accuracy
    targets of the 90 s recordings are bench/bench_calibrate.py's."""
    from drill_twin.recording.dataset import load_recording
    whirl = {'unbalance.radius': 0.02, 'mud.damping': 0.08, 'mud.velocity_ratio': 0.45}
    runs = [(dry_runup, DRY_TRUTH, {'mud.enabled': False, 'unbalance.radius': 0.01})]
    runs += [(_record(tmp_path / f'dry{seed}.mcap', {**DRY_TRUTH, 'mud.enabled': False},
                      16.0, (22.0, 36.0), seed, **{'sensors.rate': 500.0}), DRY_TRUTH,
              runs[0][2]) for seed in range(1, 6)]
    runs.append((_record(tmp_path / 'whirl.mcap', whirl, 90.0, (10.0, 100.0), 1,
                         **{'sensors.rate': 500.0}),
                 {k: whirl[k] for k in ('mud.damping', 'mud.velocity_ratio')},
                 {'unbalance.radius': 0.02}))
    z = []
    for path, truth, prior in runs:
        rec = load_recording(path, topics=INSTRUMENTS)
        cfg = Config().replace(**{**prior, 'sensors.rate': 500.0})
        for e in calibrate(rec, cfg, tuple(truth)).estimates:
            assert e.determined, e
            z.append(abs(e.value - truth[e.key]) / e.std)
    z = np.array(z)
    assert z.size == 20
    assert np.sum(z > Z95) <= 3 and np.all(z < 4.0), z
    assert 0.35 <= z.mean() <= 1.4, z

"""`drill-twin analyze` on a recording with the estimator's topics: innovation statistics,
parameter estimates and the estimated over the measured orbit; without them, no section."""
import copy
import json

import numpy as np
import pytest

from drill_twin.model.estimator import nis_band
from drill_twin.cli.main import main
from drill_twin.config import Config
from drill_twin.contract.messages import encoder
from drill_twin.contract.stamps import stamp_dict
from drill_twin.recording.writer import McapRecorder
from drill_twin.studies.simulate import run_simulation

INNOVATION_COLUMNS = ('nu_ax', 'nu_ay', 'nu_tq', 'std_ax', 'std_ay', 'std_tq', 'nis', 'dof',
                      'gated')
GATED_EVERY, DROPOUT_EVERY = 997, 1499
ME_TRUE, ME_STD = 3.4e-3, 2.0e-5


class _WithEstimator:
    """Sink: the simulation, plus a twin whose estimate is the truth scaled by 1.02 and
    whose innovations are white with the covariance it reports."""

    def __init__(self, rec: McapRecorder):
        self.rec, self.n = rec, 0
        self.rng = np.random.default_rng(5)
        self.innovation = encoder('/twin/innovation', INNOVATION_COLUMNS)
        self.first_ns = None
        for topic, type_name in (('/twin/state', 'sensor_msgs/msg/JointState'),
                                 ('/twin/innovation', 'sensor_msgs/msg/JointState'),
                                 ('/twin/parameters', 'diagnostic_msgs/msg/DiagnosticArray'),
                                 ('/twin/performance', 'diagnostic_msgs/msg/DiagnosticArray')):
            rec.add_channel(topic, type_name)

    def add_channel(self, topic, type_name, qos=None):
        return self.rec.add_channel(topic, type_name, qos)

    def write(self, topic, msg, log_ns, pub_ns):
        self.rec.write(topic, msg, log_ns, pub_ns)
        if topic == '/rig/truth':
            est = copy.deepcopy(msg)
            est['position'][0] *= 1.02
            est['position'][1] *= 1.02
            self.rec.write('/twin/state', est, log_ns, pub_ns)
        if topic != '/rig/accel':
            return
        self.n += 1
        self.first_ns = self.first_ns or log_ns
        std = np.array([0.02, 0.02, 1e-4])
        if self.n % DROPOUT_EVERY == 0:
            row = [np.nan] * 6 + [0.0, 0.0, 0.0]
        else:
            nu = self.rng.normal(0.0, std)
            gated = self.n % GATED_EVERY == 0
            row = list(nu) + list(std) + [float(np.sum((nu / std) ** 2)), 3.0, float(gated)]
        self.rec.write('/twin/innovation', self.innovation(log_ns, row), log_ns, pub_ns)
        if self.n % 1000 == 0:
            self._diagnostics(log_ns)

    def _diagnostics(self, t_ns):
        k = self.n // 1000
        std = ME_STD * (1 + 10 / k)
        values = {'unbalance.me': f'{ME_TRUE * (1 + 0.05 / k):.9g}',
                  'unbalance.me.std': f'{std:.9g}', 'unbalance.me.unit': 'kg*m',
                  'unbalance.me.prior': '0.0034', 'unbalance.me.prior_std': '0.00034',
                  'unbalance.me.informed': 'true',
                  'mud.damping': '0.1', 'mud.damping.std': '0.02', 'mud.damping.unit': 'N*s/m',
                  'mud.damping.prior': '0.1', 'mud.damping.prior_std': '0.02',
                  'mud.damping.informed': 'false'}
        header = {'stamp': stamp_dict(t_ns), 'frame_id': ''}

        def array(name, kv):
            return {'header': header, 'status': [
                {'level': 0, 'name': name, 'message': '', 'hardware_id': 'twin',
                 'values': [{'key': a, 'value': b} for a, b in kv.items()]}]}
        self.rec.write('/twin/parameters', array('twin: parameters', values), t_ns, t_ns)
        self.rec.write('/twin/performance', array('twin: performance',
                                                  {'filter_resets': '1', 'gated': str(k)}),
                       t_ns, t_ns)


@pytest.fixture(scope='module')
def recordings(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('est')
    cfg = Config().replace(**{'drive.speed': 10.47, 'sensors.seed': 3})
    with_est, plain = tmp / 'est.mcap', tmp / 'plain.mcap'
    with McapRecorder(str(with_est), flush_interval_s=None) as rec:
        sink = _WithEstimator(rec)
        run_simulation(cfg, 12.0, sink, start_at_speed=True)
    with McapRecorder(str(plain), flush_interval_s=None) as rec:
        run_simulation(cfg, 12.0, rec, start_at_speed=True)
    return with_est, plain


def _analyze(path, out):
    assert main(['analyze', str(path), '--out', str(out)]) == 0
    return json.loads((out / 'summary.json').read_text()), (out / 'report.md').read_text()


def test_estimation_section(recordings, tmp_path, capsys):
    doc, md = _analyze(recordings[0], tmp_path / 'r')
    capsys.readouterr()
    est = doc['runs'][0]['estimation']
    i = est['innovation']
    assert i['nis_mean'] == pytest.approx(1.0, abs=0.05)   # white, with its own covariance
    assert 0.85 <= i['nis_windows_in_band_fraction'] <= 1.0
    span = doc['runs'][0]['window']
    n = i['samples']
    assert n == pytest.approx(1000 * span['analysis_duration_s'], abs=2)
    assert i['gated'] == pytest.approx(n / GATED_EVERY, abs=1) and i['gated'] > 0
    assert i['predict_only'] == pytest.approx(n / DROPOUT_EVERY, abs=1) and i['predict_only']
    assert i['resets'] == 1
    me = est['parameters']['unbalance.me']
    assert me['value'] == pytest.approx(ME_TRUE * (1 + 0.05 / 12), rel=1e-6)   # last one
    assert me['std'] == pytest.approx(ME_STD * (1 + 10 / 12), rel=1e-6)
    assert me['unit'] == 'kg*m' and me['informed'] and me['samples'] == 12
    assert est['parameters']['mud.damping']['informed'] is False
    o = est['orbit_vs_measured']
    # the estimate is 2 % larger than the truth; the integrated orbit is close to the truth
    assert 0.01 < o['rms_distance_over_radius'] < 0.06
    assert '## Estimated vs measured' in md and 'unbalance.me | kg*m' in md
    assert 'no (at prior)' in md and (tmp_path / 'r' / 'estimation.png').exists()


def test_without_estimator_topics_the_report_is_unchanged(recordings, tmp_path, capsys):
    doc, md = _analyze(recordings[1], tmp_path / 'p')
    capsys.readouterr()
    assert 'estimation' not in doc['runs'][0]
    assert 'Estimated vs measured' not in md
    assert not (tmp_path / 'p' / 'estimation.png').exists()


def test_nis_band_is_the_chi_square_95_percent_interval():
    lo, hi = nis_band(600)
    x = np.random.default_rng(1).chisquare(600, 40000)
    assert np.mean((x >= lo) & (x <= hi)) == pytest.approx(0.95, abs=0.005)
    assert np.mean(x < lo) == pytest.approx(0.025, abs=0.003)


def test_a_run_without_filter_updates_reports_n_a_not_a_traceback():
    """A short or cut recording can carry /twin/innovation with no update in the window:
    its NIS mean and band fraction are NaN (None in summary.json); the report says n/a."""
    from drill_twin.analysis.estimation import estimation_markdown
    run = {'label': 'cut', 'estimation': {
        'innovation': {'samples': 0, 'updates': 0, 'nis_mean': None, 'nis_window_samples': 200,
                       'nis_windows': 0, 'nis_windows_in_band_fraction': float('nan'),
                       'gated': 0, 'predict_only': 0, 'resets': 2},
        'parameters': {}}}
    text = '\n'.join(estimation_markdown(run))
    assert 'NIS/dof mean n/a' in text and 'n/a of 0 windows' in text, text
    run['estimation']['innovation'].update(nis_mean=0.98, nis_windows_in_band_fraction=0.95,
                                           nis_windows=10, updates=2000, samples=2000)
    text = '\n'.join(estimation_markdown(run))
    assert 'NIS/dof mean 0.98' in text and '95 % of 10 windows' in text, text

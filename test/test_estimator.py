"""The twin's Kalman filter against a simulated rig whose parameters differ from the twin's.

The rig is the model itself (other unbalance, mud damping and stiffness) read through the
virtual accelerometer and strain gauge; the filter sees only those readings and the drive.
"""
from __future__ import annotations

import numpy as np
import pytest

from drill_twin.config import Config, ConfigError
from drill_twin.model.estimator import GATED, PREDICT_ONLY, Estimator
from drill_twin.model.rotor import Model, Outputs
from drill_twin.model.sensors import Accelerometer, StrainGauge

RATE = 1000.0
TWIN = Config()
RIG = TWIN.replace(**{'unbalance.radius': 0.055, 'mud.damping': 0.08,
                      'shaft.lateral_stiffness': 9.9})


def simulate(cfg, rpm, seconds, accel=10.0):
    """Drive speed ramping to ``rpm`` at ``accel`` rad/s^2, model outputs, readings."""
    t = np.arange(1, int(seconds * RATE) + 1) / RATE
    omega = np.minimum(t * accel, rpm * np.pi / 30)
    out = Model(cfg, RATE, prescribed=True).advance(len(t), omega)
    z = np.column_stack([Accelerometer(cfg.sensors).sample(out),
                         StrainGauge(cfg.sensors).sample(out)])
    return omega, out, z


def head(sim, n):
    """The first ``n`` samples of a :func:`simulate` result."""
    omega, out, z = sim
    return omega[:n], Outputs(out.t_ns[:n], out.data[:n]), z[:n]


def run(est, omega, z, block=20):
    """Filter in blocks as the node does; (x, y) estimates, innovations, status."""
    xy, innov, status = [], [], []
    for k in range(0, len(omega), block):
        res = est.step(omega[k:k + block], z[k:k + block])
        xy.append(np.column_stack([res.outputs.x, res.outputs.y]))
        innov.append(res.innovation)
        status.append(res.status)
    return np.concatenate(xy), np.concatenate(innov), np.concatenate(status)


@pytest.fixture(scope='module')
def rig50():
    return simulate(RIG, 50, 20.0)


@pytest.fixture(scope='module')
def rig100():
    return simulate(RIG, 100, 20.0)


@pytest.mark.parametrize('method', ['ckf', 'ekf'])
def test_filter_tracks_a_rig_with_other_parameters(rig50, method):
    omega, out, z = rig50
    est = Estimator(TWIN.replace(**{'estimator.method': method}), RATE)
    xy, innov, status = run(est, omega, z)
    last = slice(-5000, None)
    err = np.hypot(xy[last, 0] - out.x[last], xy[last, 1] - out.y[last])
    radius = np.sqrt(np.mean(out.x[last] ** 2 + out.y[last] ** 2))
    assert np.sqrt(np.mean(err ** 2)) < 0.1 * radius
    # the open-loop twin with its own parameters is far off: the filter is what helps
    free = Model(TWIN, RATE, prescribed=True).advance(len(omega), omega)
    open_err = np.hypot(free.x[last] - out.x[last], free.y[last] - out.y[last])
    assert np.sqrt(np.mean(open_err ** 2)) > 3 * np.sqrt(np.mean(err ** 2))
    p = est.parameters()
    me_true = RIG.unbalance.mass * RIG.unbalance.radius
    assert p['unbalance.me']['value'] == pytest.approx(me_true, rel=0.03)
    assert abs(p['unbalance.me']['value'] - me_true) < 3 * p['unbalance.me']['std']
    assert abs(p['unbalance.phase']['value']) < 0.05
    assert p['unbalance.me']['informed'] and p['shaft.lateral_stiffness']['informed']
    assert est.counters.resets == 0


def test_filter_stays_consistent_through_contact_switching(rig100):
    """Run-up into the rub at 100 rpm: free flight, first impacts, rolling contact."""
    omega, out, z = head(rig100, 8000)
    r = np.hypot(out.x, out.y)
    contact = r > RIG.clearance
    assert contact[:1000].sum() == 0 and contact[-1000:].all()   # the run does switch
    est = Estimator(TWIN, RATE)
    xy, innov, status = run(est, omega, z)
    assert est.counters.resets == 0
    assert (status == GATED).sum() < 0.01 * len(status)
    onset = int(np.argmax(contact))
    for window in (slice(onset - 1000, onset), slice(onset, onset + 1000),
                   slice(-1000, None)):
        ok = status[window] == 0
        nis = innov[window][ok, 6].sum() / innov[window][ok, 7].sum()
        assert 0.3 < nis < 2.0, (window, nis)
    err = np.hypot(xy[-1000:, 0] - out.x[-1000:], xy[-1000:, 1] - out.y[-1000:])
    assert err.max() < 0.02 * r[-1000:].mean()


def test_nis_windows_in_rolling_contact_lie_in_their_chi_square_band(rig100):
    """Steady rolling contact at 100 rpm (last 10 s of 20 s): the windows' NIS sums lie in
    the two-sided 95 % chi-square band of their dof sums for at least 85 % of the windows
    (50 windows: 95 % expected; measured 100 % here, 0 % with last session's contact
    process noise), and the accelerometer innovations are white."""
    omega, out, z = rig100
    assert (np.hypot(out.x[-10000:], out.y[-10000:]) > RIG.clearance).all()
    est = Estimator(TWIN, RATE)
    run(est, omega[:10000], z[:10000])
    c0 = (est.counters.nis_windows, est.counters.nis_windows_in_band)
    _, innov, status = run(est, omega[10000:], z[10000:])
    windows = est.counters.nis_windows - c0[0]
    assert windows == 50
    assert est.counters.nis_windows_in_band - c0[1] >= 0.85 * windows
    assert est.counters.resets == 0
    ok = status == 0
    for j in (0, 1):
        e = innov[ok, j] / innov[ok, 3 + j]
        assert abs(np.corrcoef(e[:-1], e[1:])[0, 1]) < 0.1


def test_the_ekf_loses_the_rub_onset_the_cubature_filter_keeps(rig100):
    """Why ``estimator.method`` defaults to ckf: linearised at the mean, the EKF does not
    see the contact its uncertainty straddles (docs/design.md, "Estimation")."""
    omega, out, z = head(rig100, 8000)
    ekf = Estimator(TWIN.replace(**{'estimator.method': 'ekf'}), RATE)
    ckf = Estimator(TWIN, RATE)
    run(ekf, omega, z)
    run(ckf, omega, z)
    assert ckf.counters.resets == 0
    assert ekf.counters.resets >= 1 or ekf.counters.gated > 0.05 * len(omega)


def test_outliers_are_gated_and_counted(rig50):
    omega, out, z = rig50
    z = z[:6000].copy()
    spikes = np.arange(3000, 6000, 300)
    z[spikes, 0] += 2.0                       # 100 sigma spikes on the x axis
    est = Estimator(TWIN, RATE)
    xy, innov, status = run(est, omega[:6000], z)
    assert set(np.flatnonzero(status == GATED)) >= set(spikes)
    assert (status == GATED).sum() <= len(spikes) + 2
    assert est.counters.gated == (status == GATED).sum()
    err = np.hypot(xy[-500:, 0] - out.x[5500:6000], xy[-500:, 1] - out.y[5500:6000])
    assert err.max() < 1e-3


def test_dropout_predicts_and_grows_the_covariance_then_recovers(rig50):
    """One second without readings: predict only, the covariance stays above that of the
    same run with readings (the process noise is small and the free whirl damped, so it
    hardly grows in absolute terms), the estimate keeps following, then it recovers."""
    omega, out, z = rig50
    z = z[:10000]
    zd = z.copy()
    zd[5000:6000] = np.nan

    def stds(readings):
        est = Estimator(TWIN, RATE)
        xs, s = [], []
        for k in range(0, 10000, 20):
            res = est.step(omega[k:k + 20], readings[k:k + 20])
            xs.append(np.column_stack([res.outputs.x, res.outputs.y]))
            s.append(np.sqrt(est.cov[0, 0]))
        return est, np.concatenate(xs), np.array(s)

    _, _, ref = stds(z)
    est, xy, drop = stds(zd)
    assert est.counters.predict_only == 1000
    assert drop[249] == ref[249]              # identical up to the dropout (4.98 s)
    assert drop[299] > 1.05 * ref[299]        # at its end (5.98 s): less certain
    err = np.hypot(xy[5000:6000, 0] - out.x[5000:6000], xy[5000:6000, 1] - out.y[5000:6000])
    assert err.max() < 3 * drop[299] + 1e-4   # predicted through it
    assert drop[-1] < 1.05 * ref[-1]          # and back once the readings came back
    xy, _, status = run(est, omega[10000:10500], np.full((500, 3), np.nan))
    assert (status == PREDICT_ONLY).all()


def test_divergence_is_detected_from_the_nis_and_the_filter_reset(rig50):
    omega, out, z = rig50
    z = z[:8000].copy()
    z[4000:, :2] *= -30.0                     # the accelerometer goes wrong
    est = Estimator(TWIN, RATE)
    run(est, omega[:8000], z)
    assert est.counters.resets >= 1
    assert 'NIS' in est.counters.last_reset


def test_a_parameter_the_data_cannot_inform_stays_at_its_prior():
    dry_twin = TWIN.replace(**{'mud.enabled': False})
    dry_rig = RIG.replace(**{'mud.enabled': False})
    omega, out, z = simulate(dry_rig, 50, 5.0)
    est = Estimator(dry_twin, RATE)
    run(est, omega, z)
    p = est.parameters()
    assert not p['mud.damping']['informed']
    assert p['mud.damping']['value'] == pytest.approx(TWIN.mud.damping, rel=1e-6)
    assert p['mud.damping']['std'] == pytest.approx(TWIN.estimator.damping_std, rel=1e-6)
    assert p['unbalance.me']['informed']


def test_the_filter_method_is_checked_by_name():
    with pytest.raises(ConfigError) as err:
        TWIN.replace(**{'estimator.method': 'ukf'})
    assert "estimator.method = 'ukf'" in str(err.value)
    assert "'ckf', 'ekf'" in str(err.value)
    assert Estimator(TWIN, RATE).block is not Estimator(
        TWIN.replace(**{'estimator.method': 'ekf'}), RATE).block


@pytest.mark.parametrize('method, built, other', [('ckf', 'ukf_block', 'ekf_block'),
                                                   ('ekf', 'ekf_block', 'ukf_block')])
def test_the_filter_kernels_are_ready_when_the_estimator_is_built(method, built, other):
    # a fresh process: the kernels compiled (or loaded from the numba cache) in the
    # constructor, not on the first measurement (a twin that compiled there fell 20 s
    # behind a replay and its lab lost 80 % of the recording)
    import subprocess
    import sys
    code = ('from drill_twin.config import Config\n'
            'from drill_twin.model import _ukf_kernels as U\n'
            'from drill_twin.model.estimator import Estimator\n'
            f'Estimator(Config().replace(**{{"estimator.method": "{method}"}}), 1000.0)\n'
            f'print(len(U.{built}.signatures), len(U.{other}.signatures))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    assert out == ['1', '0']     # the configured filter is ready, the other not built

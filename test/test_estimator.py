"""The twin's Kalman filter against a simulated rig whose parameters differ from the twin's.

The rig is the model itself (other unbalance, mud damping and stiffness) read through the
virtual accelerometer and strain gauge; the filter sees only those readings and the drive.
"""
from __future__ import annotations

import numpy as np
import pytest

from drill_twin.config import Config
from drill_twin.model.estimator import GATED, PREDICT_ONLY, Estimator
from drill_twin.model.rotor import Model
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


def test_filter_tracks_a_rig_with_other_parameters(rig50):
    omega, out, z = rig50
    est = Estimator(TWIN, RATE)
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


def test_filter_stays_consistent_through_contact_switching():
    """Run-up into the rub at 100 rpm: free flight, first impacts, rolling contact."""
    omega, out, z = simulate(RIG, 100, 8.0)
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
    omega, out, z = rig50
    z = z[:10000].copy()
    z[5000:6000] = np.nan                     # one second without any reading
    est = Estimator(TWIN, RATE)
    stds = []
    for k in range(0, 10000, 20):
        est.step(omega[k:k + 20], z[k:k + 20])
        stds.append(np.sqrt(est.cov[0, 0]))
    stds = np.array(stds)
    assert est.counters.predict_only == 1000
    assert stds[299] > 1.1 * stds[249]        # grew during the dropout (5.98 s vs 4.98 s)
    assert stds[-1] < 0.9 * stds[299]         # and shrank once the readings came back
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

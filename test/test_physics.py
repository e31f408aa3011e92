"""Physics of the Jeffcott model against analytic results, its NumPy reference and the
linear stability analysis (stability.py, and the sweep column built on it)."""
import math

import numpy as np
import pytest

from drill_twin.model import _numba_kernels as K
from drill_twin.model import physics as P
from drill_twin.config import Config
from drill_twin.model.rotor import Model
from drill_twin.model.stability import growth_rate, whirl_threshold_closed_form
from drill_twin.studies.sweep import run_case, SweepSettings

RPM = math.pi / 30


def _random_states(cfg, n, rng):
    """States spread over free flight and contact, both spin directions."""
    delta = cfg.clearance
    r = rng.uniform(0.0, 1.3 * delta, n)
    th = rng.uniform(0, 2 * math.pi, n)
    s = np.zeros((n, 8))
    s[:, 0], s[:, 1] = r * np.cos(th), r * np.sin(th)
    s[:, 2] = rng.uniform(-10, 10, n)
    s[:, 3:5] = rng.normal(0, 0.2, (n, 2))
    s[:, 5] = rng.uniform(-15, 15, n)
    s[:, 6] = s[:, 2] + rng.normal(0, 0.05, n)
    s[:, 7] = rng.uniform(-15, 15, n)
    return s


@pytest.mark.parametrize('mud', [True, False])
def test_kernel_rhs_matches_numpy_reference(mud):
    cfg = Config().replace(**{'mud.enabled': mud, 'mud.psi1': 3.0, 'mud.psi2': 0.2,
                              'mud.damping_speed_coeff': 0.01})
    p = P.pack_params(cfg)
    rng = np.random.default_rng(1)
    ds = np.empty(8)
    row = np.empty(P.N_OUT)
    n_contact = 0
    for s in _random_states(cfg, 400, rng):
        cmd = rng.uniform(-20, 20)
        K.rhs(s, p, cmd, ds)
        ref = P.rhs_reference(s, p, cmd)
        # the kernel eliminates x'', y'' analytically; np.linalg.solve works on the full
        # matrix: both exact, so they agree to rounding (relative 1e-9 is ~1e6 ulp headroom)
        np.testing.assert_allclose(ds, ref, rtol=1e-9, atol=1e-9)
        K.outputs(s, p, cmd, row)
        np.testing.assert_allclose(row, P.outputs_reference(s, p, cmd), rtol=1e-9, atol=1e-9)
        n_contact += row[P.COL['normal_force']] > 0
    assert 50 < n_contact < 350, 'sample must cover both free flight and contact'


def test_kernel_integration_matches_numpy_rk4():
    cfg = Config()
    m = Model(cfg, sample_rate=1000.0, omega0=100 * RPM)
    s0 = m.state.copy()
    m.advance(200, 100 * RPM)
    ref = P.rk4_reference(s0, m.params, 100 * RPM, m.h, 200 * m.nsub)
    np.testing.assert_allclose(m.state, ref, rtol=1e-9, atol=1e-12)


def _unbalance_amplitude(cfg, omega):
    """The issue's closed form: |z| and the phase of z relative to the unbalance."""
    mud = cfg.mud.enabled
    mf = cfg.mud.added_mass if mud else 0.0
    d = cfg.mud.damping if mud else 0.0
    lam = cfg.mud.velocity_ratio
    kf = cfg.mud.stiffness if mud else 0.0
    me = cfg.unbalance.mass * cfg.unbalance.radius
    den = (cfg.shaft.lateral_stiffness + kf - (cfg.rotor.mass + cfg.unbalance.mass) * omega**2
           - mf * (1 - lam) ** 2 * omega**2
           + 1j * (cfg.shaft.lateral_damping + d * (1 - lam)) * omega)
    return me * omega**2 / den


@pytest.mark.parametrize('mud,rpm', [(True, 20), (True, 50), (True, 60),
                                     (False, 15), (False, 50), (False, 100)])
def test_linear_unbalance_response(mud, rpm):
    """Steady synchronous whirl, no contact: amplitude and phase of the closed form,
    reached from 20 % off the orbit (so the orbit must attract, not just exist)."""
    # c_l raised so the free transient decays within the run; D, lambda, m_f as shipped.
    cfg = Config().replace(**{'mud.enabled': mud, 'shaft.lateral_damping': 0.3})
    omega = rpm * RPM
    sigma = growth_rate(cfg, omega)
    # with c_l = 0.3 the mud whirl threshold is 66.8 rpm: above it the synchronous orbit
    # is an unstable periodic orbit, not a forced response one can observe
    assert sigma < 0, 'case must be below the whirl threshold'
    z_ref = _unbalance_amplitude(cfg, omega)
    assert abs(z_ref) < 0.8 * cfg.clearance, 'case must stay out of contact'
    m = Model(cfg, sample_rate=500.0)
    s = np.zeros(8)
    # off the orbit by 20 % (not from the centre: the overshoot of that transient reaches
    # the stator at 100 rpm dry, and a rub there sustains itself)
    s[0], s[1] = 1.2 * z_ref.real, 1.2 * z_ref.imag
    s[3], s[4] = (1j * omega * z_ref).real, (1j * omega * z_ref).imag
    s[5] = s[7] = omega
    m.reset(s)
    # the free motion decays at sigma (test_whirl_threshold_in_the_time_domain checks that
    # rate): settle until the 20 % offset is below 2e-4 |z_ref|
    m.advance(int(500 * math.log(1e-3) / sigma), omega)
    out = m.advance(500 * 10, omega)
    assert out.normal_force.max() == 0.0
    z = (out.x + 1j * out.y) * np.exp(-1j * out.beta)  # in the unbalance frame
    z_sim = z.mean()
    # amplitude: the model is exactly linear here, but beta wobbles with the twist
    # oscillation; 0.5 % covers that wobble and the finite averaging window
    assert abs(z_sim) == pytest.approx(abs(z_ref), rel=5e-3)
    phase_err = np.angle(z_sim / z_ref)
    assert abs(phase_err) < 0.01  # rad
    assert np.std(np.abs(z)) / abs(z_ref) < 0.01     # circular synchronous orbit


#: initial offset of the threshold runs, m: any amplitude would do (the model is exactly
#: linear without unbalance and contact); small, so a growing run stays off the stator
X0_THRESHOLD = 1e-8


@pytest.mark.parametrize('c_l', [0.1, 0.3])           # shipped, and the forced-response case
@pytest.mark.parametrize('side', [0.99, 1.01])
def test_whirl_threshold_in_the_time_domain(c_l, side):
    """1 % below the closed-form threshold an offset of the centred rotor decays, 1 % above
    it grows, in both cases at the rate of the linearised eigenvalues (growth_rate)."""
    cfg = Config().replace(**{'shaft.lateral_damping': c_l, 'unbalance.radius': 0.0,
                              'initial.x': X0_THRESHOLD})
    omega = side * whirl_threshold_closed_form(cfg)
    sigma = growth_rate(cfg, omega)
    assert (sigma < 0) == (side < 1)
    # no unbalance: the spin stays exactly at omega, so the lateral motion is the linear
    # system of stability.py; a growing run ends while the radius is below 10 % of the
    # clearance (the start excites the growing mode to ~6 X0: 6 % at the end)
    duration = 240.0 if sigma < 0 else min(240.0, math.log(0.01 * cfg.clearance
                                                           / X0_THRESHOLD) / sigma)
    fs = 50.0
    m = Model(cfg, sample_rate=fs, omega0=omega)
    out = m.advance(int(duration * fs), omega)
    assert out.normal_force.max() == 0.0
    np.testing.assert_array_equal(out.betadot, omega)
    t = out.t_ns * 1e-9
    late = t >= duration / 2                          # the other mode has died out by then
    rate = np.polyfit(t[late], np.log(np.hypot(out.x, out.y)[late]), 1)[0]
    # measured: agreement to 2e-5 (c_l = 0.1 below, where the two modes are close), 3e-7
    # and 1e-11
    assert rate == pytest.approx(sigma, rel=1e-3)


def test_sweep_linear_stable_column_matches_the_time_response():
    """The sweep's ``linear_stable`` against its own run (from rest, through the servo ramp,
    no unbalance): stable cases end below their 1 mm start, unstable ones on the stator."""
    cfg = Config().replace(**{'unbalance.radius': 0.0})
    threshold = whirl_threshold_closed_form(cfg)
    settings = SweepSettings(duration=60.0, transient=40.0)
    # not closer than 5 % below the threshold: the ramp leaves a torsional oscillation
    # whose spin overshoot (~+6 %) pumps the offset while it lasts (at 0.97-0.99 of the
    # threshold the offset is still 1-2 mm at 60 s); with the unbalance on, that transient
    # can even start a rub that persists although the centred rotor is stable
    for fraction in (0.8, 0.9, 0.95, 1.01, 1.05, 1.2):
        row = run_case(cfg.replace(**{'drive.speed': fraction * threshold}), settings)
        assert row['linear_stable'] == (fraction < 1), (fraction, row['growth_rate_per_s'])
        if row['linear_stable']:
            assert row['max_radius_m'] < cfg.initial.x, (fraction, row)
            assert row['contact_fraction'] == 0.0
        else:
            assert row['contact_fraction'] > 0.5, (fraction, row)


@pytest.mark.parametrize('mud', [False, True])
def test_free_decay_frequency_and_damping(mud):
    cfg = Config().replace(**{'mud.enabled': mud, 'unbalance.mass': 0.0,
                              'drive.speed': 0.0, 'initial.x': 5e-3})
    m = Model(cfg, sample_rate=1000.0)
    out = m.advance(30000, 0.0)
    mass = cfg.rotor.mass + (cfg.mud.added_mass if mud else 0.0)
    c = cfg.shaft.lateral_damping + (cfg.mud.damping if mud else 0.0)
    k = cfg.shaft.lateral_stiffness
    wd = math.sqrt(k / mass - (c / (2 * mass)) ** 2)
    x = out.x
    t = out.t_ns * 1e-9
    up = np.where((x[:-1] < 0) & (x[1:] >= 0))[0]
    tz = t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])
    w_meas = 2 * math.pi / np.mean(np.diff(tz))
    assert w_meas == pytest.approx(wd, rel=1e-3)
    # decay rate: straight-line fit of log(peak) against peak time over the positive peaks
    k = np.where((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > 0))[0] + 1
    slope = np.polyfit(t[k], np.log(x[k]), 1)[0]
    assert -slope == pytest.approx(c / (2 * mass), rel=0.01)


def test_torsional_natural_frequency():
    cfg = Config().replace(**{'shaft.torsional_damping': 0.0, 'initial.x': 0.0,
                              'drive.speed': 0.0})
    m = Model(cfg, sample_rate=2000.0)
    s = np.zeros(8)
    s[2] = 0.02                                       # 20 mrad initial twist, drive at rest
    m.reset(s)
    out = m.advance(2000 * 5, 0.0)
    th = out.twist
    t = out.t_ns * 1e-9
    up = np.where((th[:-1] < 0) & (th[1:] >= 0))[0]
    tz = t[up] - th[up] * (t[up + 1] - t[up]) / (th[up + 1] - th[up])
    w_meas = 2 * math.pi / np.mean(np.diff(tz))
    me = cfg.unbalance.mass * cfg.unbalance.radius
    j_eff = cfg.rotor.inertia + cfg.unbalance.mass * cfg.unbalance.radius ** 2
    w_issue = math.sqrt(cfg.shaft.torsional_stiffness / j_eff)
    # the free disk recoils laterally under the unbalance: the exact inertia is the Schur
    # complement J + m e^2 - (m e)^2 / M_l (k_l is negligible at 18 rad/s: k_l/M_l ~ 6 rad^2/s^2)
    ml = cfg.rotor.mass + cfg.unbalance.mass + cfg.mud.added_mass
    w_exact = math.sqrt(cfg.shaft.torsional_stiffness / (j_eff - me * me / ml))
    assert w_meas == pytest.approx(w_exact, rel=2e-3)
    assert w_meas == pytest.approx(w_issue, rel=5e-3)


def _conservative_drift(dt):
    cfg = Config().replace(**{
        'shaft.lateral_damping': 0.0, 'shaft.torsional_damping': 0.0,
        'contact.damping': 0.0, 'contact.friction': 0.0, 'mud.enabled': False,
        'drive.speed': 0.0, 'solver.dt': dt})
    m = Model(cfg, sample_rate=1000.0)
    s = np.zeros(8)
    s[0] = 0.010
    s[4] = 0.6                                        # hits the stator within a few ms
    s[5] = 3.0                                        # spinning, twisting against the drive
    m.reset(s)
    e0 = P.energy(m.state, m.params)
    out = m.advance(5000, 0.0)
    impacts = int(np.sum(np.diff((out.normal_force > 0).astype(int)) == 1))
    e = np.array([P.energy(row[:8], m.params) for row in out.data])
    return np.max(np.abs(e - e0)) / e0, impacts


def test_energy_conserved_without_dissipation():
    """No damping, friction, mud or drive motion: energy is constant, up to RK4 error.

    The penalty contact switches on with a kink at r = delta, which RK4 does not resolve
    exactly: over these ~120 hard impacts (0.6 m/s) the default dt = 5e-4 s drifts by
    several % (below 0.1 % per impact) -- fine for rolling/whirling contact, not for
    impact studies. Asserted: the drift vanishes as dt shrinks, at about second order
    (measured: 1.1e-3 at 5e-5 s, 2.6e-4 at 2.5e-5 s, ratio 4.2).
    """
    drift_coarse, impacts = _conservative_drift(5e-5)
    drift_fine, _ = _conservative_drift(2.5e-5)
    assert impacts > 50, 'the run must include many stator impacts'
    assert drift_fine < 5e-4
    assert drift_coarse / drift_fine > 3.0


def test_energy_balance_with_dissipation_and_drive():
    """Drive work = energy change + dissipation (damping, contact, friction, mud)."""
    cfg = Config().replace(**{'mud.enabled': False})
    m = Model(cfg, sample_rate=2000.0, omega0=100 * RPM)
    out = m.advance(2000 * 4, 100 * RPM)
    p = m.params
    e = np.array([P.energy(row[:8], p) for row in out.data])
    # the shaft's reaction on the drive is K Theta + C Theta' (= shaft_torque); the drive
    # applies the opposite torque, so its power into the string is -shaft_torque * omega_d
    p_drive = -out.shaft_torque * out.omega_d
    # dissipated power (all non-negative by construction)
    p_diss = (cfg.shaft.lateral_damping * (out.xdot**2 + out.ydot**2)
              + cfg.shaft.torsional_damping * out.twist_rate**2)
    r = np.hypot(out.x, out.y)
    with np.errstate(invalid='ignore', divide='ignore'):
        rdot = np.where(r > 0, (out.x * out.xdot + out.y * out.ydot) / r, 0)
        v_rel = np.where(r > 0, (out.x * out.ydot - out.y * out.xdot) / r, 0) \
            + cfg.rotor.diameter / 2 * out.betadot
    ft = out.contact_torque / (cfg.rotor.diameter / 2)
    pen = r > cfg.clearance
    p_diss = p_diss + np.where(pen, cfg.contact.damping * rdot * rdot, 0) - ft * v_rel
    # the normal force is clipped at 0 (no sticking): then the spring term is not
    # conservative; correct with the actual normal force
    n_spring = cfg.contact.stiffness * (r - cfg.clearance)
    clip = pen & (out.normal_force == 0)
    p_diss = p_diss - np.where(clip, -(n_spring * rdot) - cfg.contact.damping * rdot**2, 0)
    dt = 1 / 2000
    lhs = e[-1] - e[0]
    rhs = np.trapezoid(p_drive - p_diss, dx=dt)
    assert out.normal_force.max() > 0, 'the run must include contact'
    # measured mismatch: 0.06 % of the drive work (trapezoid rule at 2 kHz over impacts)
    assert lhs == pytest.approx(rhs, abs=0.005 * np.trapezoid(np.abs(p_drive), dx=dt))


def test_contact_force_only_beyond_clearance():
    cfg = Config()
    p = P.pack_params(cfg)
    row = np.empty(P.N_OUT)
    d = cfg.clearance
    for r, expect in [(0.0, False), (0.5 * d, False), (d, False), (d * 1.0001, True),
                      (1.01 * d, True)]:
        s = np.array([r, 0, 0, 0, 0, 5.0, 0, 5.0])
        K.outputs(s, p, 5.0, row)
        n = row[P.COL['normal_force']]
        assert (n > 0) == expect
        if expect:
            assert n == pytest.approx(cfg.contact.stiffness * (r - d))
            assert row[P.COL['contact_fx']] < 0             # pushes back towards the centre
        else:
            assert row[P.COL['contact_fx']] == row[P.COL['contact_fy']] == 0.0


@pytest.mark.parametrize('spin,whirl', [(5.0, 0.0), (-5.0, 0.0), (0.0, 0.5), (0.0, -0.5),
                                        (5.0, -0.5)])
def test_friction_opposes_slip(spin, whirl):
    cfg = Config()
    p = P.pack_params(cfg)
    row = np.empty(P.N_OUT)
    r = cfg.clearance * 1.001
    for th in np.linspace(0, 2 * math.pi, 7):
        x, y = r * math.cos(th), r * math.sin(th)
        s = np.array([x, y, 0, -whirl * math.sin(th), whirl * math.cos(th), spin, 0, spin])
        K.outputs(s, p, spin, row)
        t_hat = np.array([-math.sin(th), math.cos(th)])
        ft = row[P.COL['contact_fx']] * t_hat[0] + row[P.COL['contact_fy']] * t_hat[1]
        v_rel = whirl + cfg.rotor.diameter / 2 * spin
        assert ft * v_rel < 0                          # opposes the slip
        assert row[P.COL['contact_torque']] * v_rel < 0   # and brakes the spin
        assert abs(ft) <= cfg.contact.friction * row[P.COL['normal_force']] * (1 + 1e-12)


def test_dry_friction_drives_backward_whirl_at_100rpm_with_mud():
    """The shipped configuration: mud whirl grows into a rub that rolls backwards."""
    m = Model(Config(), sample_rate=1000.0, omega0=100 * RPM)
    m.advance(20000, 100 * RPM)
    out = m.advance(5000, 100 * RPM)
    ang = np.unwrap(np.arctan2(out.y, out.x))
    assert ang[-1] - ang[0] < 0                        # clockwise = backward whirl
    assert np.mean(out.normal_force > 0) > 0.9

"""Physics of the Jeffcott model against analytic results and its NumPy reference."""
import math

import numpy as np
import pytest

from drill_twin.model import _numba_kernels as K
from drill_twin.model import physics as P
from drill_twin.config import Config
from drill_twin.model.rotor import Model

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


@pytest.mark.parametrize('mud,rpm', [(True, 20), (True, 50), (True, 70),
                                     (False, 15), (False, 50), (False, 100)])
def test_linear_unbalance_response(mud, rpm):
    """Steady synchronous whirl, no contact: amplitude and phase of the closed form."""
    # c_l raised so the free transient decays within the run; D, lambda, m_f as shipped.
    cfg = Config().replace(**{'mud.enabled': mud, 'shaft.lateral_damping': 0.3})
    omega = rpm * RPM
    z_ref = _unbalance_amplitude(cfg, omega)
    assert abs(z_ref) < 0.8 * cfg.clearance, 'case must stay out of contact'
    m = Model(cfg, sample_rate=500.0)
    s = np.zeros(8)
    s[0], s[1] = z_ref.real, z_ref.imag              # start on the analytic orbit
    s[3], s[4] = (1j * omega * z_ref).real, (1j * omega * z_ref).imag
    s[5] = s[7] = omega
    m.reset(s)
    m.advance(500 * 20, omega)                       # let the twist settle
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

"""Modified Jeffcott rotor (docs/design.md, "The model"): parameters and the NumPy reference.

State vector ``s`` (8 floats, SI units)::

    s = [x, y, beta, xdot, ydot, betadot, phi, omega_d]

x, y: rotor-centre displacement in the stationary (stator) frame, m; beta: absolute rotor
angle, rad; phi: drive angle, rad; omega_d: drive speed, rad/s. The twist is
Theta = beta - phi. :func:`rhs_reference` solves the full 3x3 mass matrix with
``numpy.linalg.solve``; the compiled kernels in :mod:`drill_twin.model._numba_kernels`
must agree with it (tested).

Departures from the paper (docs/design.md, "Departures from the paper"):

* eq. 7 prints the friction condition reversed ("r <= delta"); friction acts only in
  contact, r > delta, like the normal force;
* the paper drops the friction torque; here T_c = R F_t loads the torsional DOF;
* sgn(v_rel) is regularised as tanh(v_rel / v_s) with ``contact.slip_velocity`` = v_s.
  tanh is smooth (RK4 needs a Lipschitz right-hand side) and its slope at zero,
  mu N / v_s, bounds the stiffness the friction adds (docs/design.md, "Numerics");
* the mud force uses the rotor spin beta-dot as Omega (equal to the drive speed in
  steady state), in the stationary frame, acting on the rotor (m_f z'' as added mass).
"""
from __future__ import annotations

import numpy as np

from drill_twin.config import Config

# indices into the packed parameter vector
(P_MR, P_M, P_E, P_J, P_KL, P_CL, P_K, P_C, P_R, P_DELTA, P_KS, P_CS, P_MU, P_VS, P_MUD,
 P_MF, P_D, P_LAM, P_KF, P_DCOEF, P_PSI1, P_PSI2, P_TAU, P_AMAX, P_VMAX,
 P_PRESCRIBED) = range(26)
N_PARAMS = 26

STATE_NAMES = ('x', 'y', 'beta', 'xdot', 'ydot', 'betadot', 'phi', 'omega_d')
# columns of one output sample (state, then derived quantities)
OUT_NAMES = STATE_NAMES + (
    'xddot', 'yddot', 'betaddot',
    'mud_fx', 'mud_fy', 'contact_fx', 'contact_fy', 'contact_torque', 'normal_force',
    'shaft_torque', 'omega_cmd')
N_OUT = len(OUT_NAMES)
COL = {name: i for i, name in enumerate(OUT_NAMES)}


def pack_params(cfg: Config, prescribed: bool = False) -> np.ndarray:
    """Pack a :class:`Config` into the float64 vector the kernels use.

    ``prescribed=True`` selects the prescribed-drive mode of the integrator: the
    per-sample command array is the drive speed itself (the measured motion from
    ``/drive/state``) instead of the servo's speed command; the servo ODE is bypassed.
    """
    p = np.zeros(N_PARAMS)
    p[P_MR] = cfg.rotor.mass
    p[P_M] = cfg.unbalance.mass
    p[P_E] = cfg.unbalance.radius
    p[P_J] = cfg.rotor.inertia
    p[P_KL] = cfg.shaft.lateral_stiffness
    p[P_CL] = cfg.shaft.lateral_damping
    p[P_K] = cfg.shaft.torsional_stiffness
    p[P_C] = cfg.shaft.torsional_damping
    p[P_R] = cfg.rotor.diameter / 2
    p[P_DELTA] = cfg.clearance
    p[P_KS] = cfg.contact.stiffness
    p[P_CS] = cfg.contact.damping
    p[P_MU] = cfg.contact.friction
    p[P_VS] = cfg.contact.slip_velocity
    p[P_MUD] = 1.0 if cfg.mud.enabled else 0.0
    p[P_MF] = cfg.mud.added_mass
    p[P_D] = cfg.mud.damping
    p[P_LAM] = cfg.mud.velocity_ratio
    p[P_KF] = cfg.mud.stiffness
    p[P_DCOEF] = cfg.mud.damping_speed_coeff
    p[P_PSI1] = cfg.mud.psi1
    p[P_PSI2] = cfg.mud.psi2
    p[P_TAU] = cfg.drive.time_constant
    p[P_AMAX] = cfg.drive.max_acceleration
    p[P_VMAX] = cfg.drive.max_speed
    p[P_PRESCRIBED] = 1.0 if prescribed else 0.0
    return p


def initial_state(cfg: Config, omega0: float = 0.0) -> np.ndarray:
    """Rotor at (initial.x, initial.y), untwisted, spinning with the drive at ``omega0``."""
    s = np.zeros(8)
    s[0] = cfg.initial.x
    s[1] = cfg.initial.y
    s[5] = omega0
    s[7] = omega0
    return s


def mud_force(s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Muszynska mud force (F_fx, F_fy) in N, stationary frame, without the added-mass term."""
    if p[P_MUD] == 0.0:
        return np.zeros(2)
    x, y, xd, yd, bd = s[0], s[1], s[3], s[4], s[5]
    u = min(np.hypot(x, y) / p[P_DELTA], 1.0)
    d = p[P_D] + p[P_DCOEF] * abs(bd) + p[P_PSI2] * u * u
    kf = p[P_KF] + p[P_PSI1] * u * u
    lo = p[P_LAM] * bd
    mf = p[P_MF]
    damping = np.array([[d, 2 * lo * mf], [-2 * lo * mf, d]])
    stiffness = np.array([[kf - lo * lo * mf, lo * d], [-lo * d, kf - lo * lo * mf]])
    return -damping @ np.array([xd, yd]) - stiffness @ np.array([x, y])


def contact_force(s: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Stator contact: ((F_cx, F_cy) in N, friction torque T_c in N*m, normal force N in N)."""
    x, y, xd, yd, bd = s[0], s[1], s[3], s[4], s[5]
    r = np.hypot(x, y)
    if r <= p[P_DELTA]:
        return np.zeros(2), 0.0, 0.0
    rdot = (x * xd + y * yd) / r
    normal = max(0.0, p[P_KS] * (r - p[P_DELTA]) + p[P_CS] * rdot)
    v_rel = (x * yd - y * xd) / r + p[P_R] * bd
    ft = -p[P_MU] * normal * np.tanh(v_rel / p[P_VS])
    n_hat = np.array([x, y]) / r
    t_hat = np.array([-y, x]) / r
    return -normal * n_hat + ft * t_hat, p[P_R] * ft, normal


def servo_acceleration(omega_d: float, omega_cmd: float, p: np.ndarray) -> float:
    """First-order speed loop with speed and acceleration limits, in rad/s^2."""
    target = min(max(omega_cmd, -p[P_VMAX]), p[P_VMAX])
    acc = (target - omega_d) / p[P_TAU]
    return min(max(acc, -p[P_AMAX]), p[P_AMAX])


def mass_matrix(s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The 3x3 coupled mass matrix of (x, y, beta)."""
    ml = p[P_MR] + p[P_M] + p[P_MUD] * p[P_MF]
    me = p[P_M] * p[P_E]
    sb, cb = np.sin(s[2]), np.cos(s[2])
    return np.array([[ml, 0.0, -me * sb],
                     [0.0, ml, me * cb],
                     [-me * sb, me * cb, p[P_J] + p[P_M] * p[P_E] ** 2]])


def generalized_forces(s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Right-hand side (f_x, f_y, f_beta) of the mass-matrix equation."""
    x, y, beta, xd, yd, bd, phi, wd = s
    me = p[P_M] * p[P_E]
    fc, tc, _ = contact_force(s, p)
    ff = mud_force(s, p)
    theta, theta_dot = beta - phi, bd - wd
    return np.array([
        me * bd * bd * np.cos(beta) - p[P_CL] * xd - p[P_KL] * x + fc[0] + ff[0],
        me * bd * bd * np.sin(beta) - p[P_CL] * yd - p[P_KL] * y + fc[1] + ff[1],
        -p[P_K] * theta - p[P_C] * theta_dot + tc])


def rhs_reference(s: np.ndarray, p: np.ndarray, omega_cmd: float) -> np.ndarray:
    """ds/dt of the full model (plain NumPy reference for the compiled kernel)."""
    acc = np.linalg.solve(mass_matrix(s, p), generalized_forces(s, p))
    return np.array([s[3], s[4], s[5], acc[0], acc[1], acc[2], s[7],
                     servo_acceleration(s[7], omega_cmd, p)])


def outputs_reference(s: np.ndarray, p: np.ndarray, omega_cmd: float) -> np.ndarray:
    """One output row (see ``OUT_NAMES``) computed with the reference functions."""
    ds = rhs_reference(s, p, omega_cmd)
    fc, tc, normal = contact_force(s, p)
    ff = mud_force(s, p)
    theta, theta_dot = s[2] - s[6], s[5] - s[7]
    shaft = p[P_K] * theta + p[P_C] * theta_dot
    return np.concatenate([s, ds[3:6], ff, fc, [tc, normal, shaft, omega_cmd]])


def energy(s: np.ndarray, p: np.ndarray) -> float:
    """Mechanical energy (kinetic + shaft + contact springs), in J.

    Conserved when every damping, friction, mud circulation and the drive motion are off.
    """
    q_dot = s[3:6]
    kinetic = 0.5 * q_dot @ mass_matrix(s, p) @ q_dot
    r = np.hypot(s[0], s[1])
    pen = max(0.0, r - p[P_DELTA])
    theta = s[2] - s[6]
    return float(kinetic + 0.5 * p[P_KL] * r * r + 0.5 * p[P_K] * theta ** 2
                 + 0.5 * p[P_KS] * pen * pen + 0.5 * p[P_KF] * p[P_MUD] * r * r)


def rk4_reference(s: np.ndarray, p: np.ndarray, omega_cmd: float, h: float,
                  n: int) -> np.ndarray:
    """``n`` classical RK4 steps of size ``h`` with the reference right-hand side."""
    s = np.array(s, dtype=float)
    for _ in range(n):
        k1 = rhs_reference(s, p, omega_cmd)
        k2 = rhs_reference(s + 0.5 * h * k1, p, omega_cmd)
        k3 = rhs_reference(s + 0.5 * h * k2, p, omega_cmd)
        k4 = rhs_reference(s + h * k3, p, omega_cmd)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s

"""Linear stability of the centred, spinning rotor (the mud-whirl threshold).

The lateral equations with the Muszynska mud force, linearised about x = y = 0 at constant
spin (no unbalance, no contact): M_l q'' + C q' + K q = 0, q = (x, y). The cross-coupled
stiffness lam*Omega*D drives the forward whirl mode unstable above a threshold speed
(docs/design.md, "Linear stability").
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from drill_twin.config import Config


def lateral_matrices(cfg: Config, omega: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, C, K) of the linearised lateral system at spin ``omega`` (rad/s)."""
    mud = cfg.mud.enabled
    mf = cfg.mud.added_mass if mud else 0.0
    d = (cfg.mud.damping + cfg.mud.damping_speed_coeff * abs(omega)) if mud else 0.0
    kf = cfg.mud.stiffness if mud else 0.0
    lo = cfg.mud.velocity_ratio * omega if mud else 0.0
    ml = cfg.rotor.mass + cfg.unbalance.mass + mf
    c = cfg.shaft.lateral_damping + d
    k = cfg.shaft.lateral_stiffness + kf - lo * lo * mf
    m = np.eye(2) * ml
    cm = np.array([[c, 2 * lo * mf], [-2 * lo * mf, c]])
    km = np.array([[k, lo * d], [-lo * d, k]])
    return m, cm, km


def growth_rate(cfg: Config, omega: float) -> float:
    """Largest real part of the linearised lateral eigenvalues, 1/s (> 0: unstable)."""
    m, c, k = lateral_matrices(cfg, omega)
    minv = np.linalg.inv(m)
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [-minv @ k, -minv @ c]])
    return float(np.max(np.linalg.eigvals(a).real))


def whirl_threshold(cfg: Config, omega_max: float = 100.0) -> float:
    """Lowest spin speed (rad/s) at which the centred rotor goes unstable; inf if none."""
    grid = np.linspace(0.0, omega_max, 401)
    rates = np.array([growth_rate(cfg, w) for w in grid])
    above = np.nonzero(rates > 0)[0]
    if above.size == 0:
        return math.inf
    i = above[0]
    if i == 0:
        return 0.0
    return float(brentq(lambda w: growth_rate(cfg, w), grid[i - 1], grid[i], xtol=1e-9))


def whirl_threshold_closed_form(cfg: Config) -> float:
    """The closed-form threshold (rad/s) for the shipped case k_f = 0, no D growth.

    lam*Omega_th = sqrt(k_l / (M_l a^2 - 2 m_f a + m_f)), a = D / (c_l + D).
    """
    mf, d = cfg.mud.added_mass, cfg.mud.damping
    ml = cfg.rotor.mass + cfg.unbalance.mass + mf
    a = d / (cfg.shaft.lateral_damping + d)
    den = ml * a * a - 2 * mf * a + mf
    k = cfg.shaft.lateral_stiffness + cfg.mud.stiffness
    return math.sqrt(k / den) / cfg.mud.velocity_ratio

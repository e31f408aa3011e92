"""Compiled kernels of the Jeffcott model (private; use :mod:`drill_twin.model.rotor`).

float64 arrays, ``cache=True``, ``fastmath=False`` (runs repeat bit for bit). The mass
matrix is solved exactly by eliminating x'' and y'' (a Schur complement on the beta row),
as ``numpy.linalg.solve`` does in :mod:`drill_twin.model.physics` (tested).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from drill_twin.model.physics import (P_AMAX, P_C, P_CL, P_CS, P_D, P_DCOEF, P_DELTA, P_E,
                                      P_J, P_K, P_KF, P_KL, P_KS, P_LAM, P_M, P_MF, P_MR, P_MU,
                                      P_MUD, P_PRESCRIBED, P_PSI1, P_PSI2, P_R, P_TAU, P_VMAX,
                                      P_VS)

_JIT = dict(cache=True, fastmath=False, nogil=True)


@njit(**_JIT)
def _forces(x, y, beta, xd, yd, bd, phi, wd, p):
    """Mud force, contact force/torque/normal, and generalized forces."""
    r = math.sqrt(x * x + y * y)
    delta = p[P_DELTA]
    # Muszynska mud force (stationary frame)
    mfx = 0.0
    mfy = 0.0
    if p[P_MUD] != 0.0:
        u = r / delta
        if u > 1.0:
            u = 1.0
        d = p[P_D] + p[P_DCOEF] * abs(bd) + p[P_PSI2] * u * u
        kf = p[P_KF] + p[P_PSI1] * u * u
        lo = p[P_LAM] * bd
        mf = p[P_MF]
        kk = kf - lo * lo * mf
        mfx = -d * xd - 2.0 * lo * mf * yd - kk * x - lo * d * y
        mfy = -d * yd + 2.0 * lo * mf * xd - kk * y + lo * d * x
    # stator contact with regularised Coulomb friction
    cfx = 0.0
    cfy = 0.0
    tc = 0.0
    normal = 0.0
    if r > delta:
        rdot = (x * xd + y * yd) / r
        normal = p[P_KS] * (r - delta) + p[P_CS] * rdot
        if normal < 0.0:
            normal = 0.0
        v_rel = (x * yd - y * xd) / r + p[P_R] * bd
        ft = -p[P_MU] * normal * math.tanh(v_rel / p[P_VS])
        cfx = (-normal * x - ft * y) / r
        cfy = (-normal * y + ft * x) / r
        tc = p[P_R] * ft
    me = p[P_M] * p[P_E]
    sb = math.sin(beta)
    cb = math.cos(beta)
    fx = me * bd * bd * cb - p[P_CL] * xd - p[P_KL] * x + cfx + mfx
    fy = me * bd * bd * sb - p[P_CL] * yd - p[P_KL] * y + cfy + mfy
    fb = -p[P_K] * (beta - phi) - p[P_C] * (bd - wd) + tc
    return fx, fy, fb, sb, cb, mfx, mfy, cfx, cfy, tc, normal


@njit(**_JIT)
def _accelerations(s, p):
    """(x'', y'', beta'') and the force terms at state ``s``."""
    fx, fy, fb, sb, cb, mfx, mfy, cfx, cfy, tc, normal = _forces(
        s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], p)
    ml = p[P_MR] + p[P_M] + p[P_MUD] * p[P_MF]
    me = p[P_M] * p[P_E]
    a = me * sb
    b = me * cb
    jt = p[P_J] + p[P_M] * p[P_E] * p[P_E]
    bdd = (fb + (a * fx - b * fy) / ml) / (jt - me * me / ml)
    xdd = (fx + a * bdd) / ml
    ydd = (fy - b * bdd) / ml
    return xdd, ydd, bdd, mfx, mfy, cfx, cfy, tc, normal


@njit(**_JIT)
def _servo(wd, cmd, p):
    target = cmd
    if target > p[P_VMAX]:
        target = p[P_VMAX]
    elif target < -p[P_VMAX]:
        target = -p[P_VMAX]
    acc = (target - wd) / p[P_TAU]
    if acc > p[P_AMAX]:
        acc = p[P_AMAX]
    elif acc < -p[P_AMAX]:
        acc = -p[P_AMAX]
    return acc


@njit(**_JIT)
def rhs(s, p, cmd, ds):
    """Write ds/dt into ``ds`` (length 8)."""
    xdd, ydd, bdd, _, _, _, _, _, _ = _accelerations(s, p)
    ds[0] = s[3]
    ds[1] = s[4]
    ds[2] = s[5]
    ds[3] = xdd
    ds[4] = ydd
    ds[5] = bdd
    ds[6] = s[7]
    ds[7] = _servo(s[7], cmd, p)


@njit(**_JIT)
def _write_output(s, p, cmd, row):
    xdd, ydd, bdd, mfx, mfy, cfx, cfy, tc, normal = _accelerations(s, p)
    for i in range(8):
        row[i] = s[i]
    row[8] = xdd
    row[9] = ydd
    row[10] = bdd
    row[11] = mfx
    row[12] = mfy
    row[13] = cfx
    row[14] = cfy
    row[15] = tc
    row[16] = normal
    row[17] = p[P_K] * (s[2] - s[6]) + p[P_C] * (s[5] - s[7])
    row[18] = cmd


@njit(**_JIT)
def integrate(s, p, cmd, h, nsub, out):
    """Advance ``s`` in place by ``len(cmd)`` output samples of ``nsub`` RK4 steps of ``h``.

    ``cmd[i]`` is the commanded drive speed held during sample ``i``; row ``i`` of
    ``out`` receives the outputs at the end of sample ``i``. Returns False (and stops)
    if the state stops being finite.

    Prescribed-drive mode (``p[P_PRESCRIBED] != 0``): ``cmd[i]`` is the drive speed
    itself at the end of sample ``i``. The servo ODE is bypassed: within the sample the
    drive speed goes linearly from its value at the start (``s[7]``) to ``cmd[i]``, i.e.
    d(omega_d)/dt is the constant (cmd[i] - s[7]) / sample_dt, which RK4 integrates
    exactly (omega_d linear, phi quadratic); ``s[7]`` is then set to ``cmd[i]`` exactly.
    """
    k1 = np.empty(8)
    k2 = np.empty(8)
    k3 = np.empty(8)
    k4 = np.empty(8)
    tmp = np.empty(8)
    n = cmd.shape[0]
    prescribed = p[P_PRESCRIBED] != 0.0
    for i in range(n):
        c = cmd[i]
        acc = (c - s[7]) / (h * nsub)
        for _ in range(nsub):
            rhs(s, p, c, k1)
            if prescribed:
                k1[7] = acc
            for j in range(8):
                tmp[j] = s[j] + 0.5 * h * k1[j]
            rhs(tmp, p, c, k2)
            if prescribed:
                k2[7] = acc
            for j in range(8):
                tmp[j] = s[j] + 0.5 * h * k2[j]
            rhs(tmp, p, c, k3)
            if prescribed:
                k3[7] = acc
            for j in range(8):
                tmp[j] = s[j] + h * k3[j]
            rhs(tmp, p, c, k4)
            if prescribed:
                k4[7] = acc
            for j in range(8):
                s[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
        if prescribed:
            s[7] = c
        _write_output(s, p, c, out[i])
        for j in range(8):
            if not math.isfinite(s[j]):
                return False
    return True


@njit(**_JIT)
def outputs(s, p, cmd, row):
    """Fill one output row for state ``s`` (no integration)."""
    _write_output(s, p, cmd, row)

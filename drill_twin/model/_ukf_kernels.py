"""Compiled sample step of the twin's cubature (unscented) Kalman filter (private).

Use :class:`drill_twin.model.estimator.Estimator`. The filter state is
``[x, y, beta, xdot, ydot, betadot, m e cos psi, m e sin psi, (D), (k_l)]``; the drive
angle and speed are inputs. Every sigma point is integrated with the model's own kernel
(:func:`drill_twin.model._numba_kernels.integrate`, prescribed drive) after rotating the
rotor and drive angles by the unbalance phase psi, which leaves the twist unchanged and
turns ``m e cos(beta)`` into ``m e cos(beta + psi)``.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from drill_twin.model import _numba_kernels as K
from drill_twin.model.physics import N_OUT, P_D, P_DELTA, P_E, P_KL, P_M

_JIT = dict(cache=True, fastmath=False, nogil=True)

#: kinds of the augmented parameter states (``kinds`` array)
KIND_D, KIND_KL = 2, 3
#: status of a sample (``status`` column of :func:`ukf_block`)
OK, GATED, PREDICT_ONLY, FAILED = 0, 1, 2, 3
#: columns of the innovation block
N_INNOV = 9


@njit(**_JIT)
def _cholesky(a, low):
    """Lower Cholesky factor of ``a`` into ``low``; False if not positive definite."""
    n = a.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                low[i, i] = math.sqrt(s)
            else:
                low[i, j] = s / low[j, j]
        for j in range(i + 1, n):
            low[i, j] = 0.0
    return True


@njit(**_JIT)
def _factor(a, low):
    """Cholesky factor of the covariance ``a``; on a round-off failure the diagonal is
    inflated by 1e-9, 1e-6, then 1e-3 of itself (in place) and the factor retried."""
    if _cholesky(a, low):
        return True
    n = a.shape[0]
    for jitter in (1e-9, 1e-6, 1e-3):
        for i in range(n):
            for j in range(i):
                v = 0.5 * (a[i, j] + a[j, i])
                a[i, j] = v
                a[j, i] = v
            a[i, i] = abs(a[i, i]) * (1.0 + jitter) + 1e-300
        if _cholesky(a, low):
            return True
    return False


@njit(**_JIT)
def _params(pt, p, kinds, pp):
    """Packed model parameters of one sigma point; returns the unbalance phase psi."""
    for i in range(p.shape[0]):
        pp[i] = p[i]
    me = math.hypot(pt[6], pt[7])
    pp[P_E] = me / p[P_M]
    for j in range(kinds.shape[0]):
        if kinds[j] == KIND_D:
            pp[P_D] = max(pt[8 + j], 0.0)
        elif kinds[j] == KIND_KL:
            pp[P_KL] = max(pt[8 + j], 1e-9)
    return math.atan2(pt[7], pt[6]) if me > 0.0 else 0.0


@njit(**_JIT)
def _sigma(m, low, pts):
    """Cubature points m +- sqrt(n) L e_i into the rows of ``pts`` (2n rows)."""
    n = m.shape[0]
    c = math.sqrt(n)
    for i in range(n):
        for j in range(n):
            d = c * low[j, i]
            pts[i, j] = m[j] + d
            pts[n + i, j] = m[j] - d


@njit(**_JIT)
def _moments(pts, m, cov):
    """Mean and covariance of equally weighted points."""
    npts, n = pts.shape
    for j in range(n):
        s = 0.0
        for i in range(npts):
            s += pts[i, j]
        m[j] = s / npts
    for a in range(n):
        for b in range(a + 1):
            s = 0.0
            for i in range(npts):
                s += (pts[i, a] - m[a]) * (pts[i, b] - m[b])
            cov[a, b] = s / npts
            cov[b, a] = cov[a, b]


@njit(**_JIT)
def _measure(pt, p, kinds, phi, wd, chuck, bias, pp, s8, row, zout):
    """Predicted (ax, ay, torque) of one state point at drive angle ``phi``, speed ``wd``."""
    psi = _params(pt, p, kinds, pp)
    s8[0] = pt[0]
    s8[1] = pt[1]
    s8[2] = pt[2] + psi
    s8[3] = pt[3]
    s8[4] = pt[4]
    s8[5] = pt[5]
    s8[6] = phi + psi
    s8[7] = wd
    K.outputs(s8, pp, wd, row)
    ax = row[8]
    ay = row[9]
    if chuck:
        cb = math.cos(pt[2])
        sb = math.sin(pt[2])
        ax, ay = cb * ax + sb * ay, -sb * ax + cb * ay
    zout[0] = ax + bias
    zout[1] = ay + bias
    zout[2] = row[17]
    return psi


@njit(**_JIT)
def ukf_block(m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate, chuck, bias, h, nsub,
              out, innov, status):
    """Filter ``len(cmd)`` samples in place; returns the number of samples done.

    Parameters
    ----------
    m, cov : (n,), (n, n) float64
        State mean and covariance, updated in place (SI units, see the module docstring).
    q : (2, n, n) float64
        Process-noise covariance added per sample: out of contact, in contact (the mean
        rotor centre beyond the clearance before the step).
    p : (N_PARAMS,) float64
        Packed model parameters (prescribed-drive mode).
    kinds : (n - 8,) int64
        Kind of each optional parameter state (``KIND_D``, ``KIND_KL``).
    prior_var : (n,) float64
        Cap of each variance (0: no cap): of the parameters always (one the data do not
        inform keeps its prior), of the rotor state in samples without a measurement (a
        long dropout cannot spread the sigma points deep into the stator).
    drive : (2,) float64
        Drive angle (rad) and speed (rad/s) at the current sample, updated in place.
    cmd : (N,) float64
        Drive speed at the end of each sample, rad/s.
    z, r : (N, 3) float64
        Measurements (ax, ay in the accelerometer frame, m/s^2; shaft torque, N*m; NaN:
        missing) and their variances.
    gate : float
        NIS above which a measurement is rejected as an outlier.
    chuck : bool
        Accelerometer axes rotate with the rotor angle beta.
    bias : float
        Accelerometer bias, m/s^2.
    h, nsub : float, int
        RK4 step (s) and substeps per sample.
    out : (N, N_OUT) float64
        Model outputs at the posterior mean (unshifted angles).
    innov : (N, N_INNOV) float64
        nu_ax, nu_ay, nu_tq, std_ax, std_ay, std_tq, nis, dof, gated.
    status : (N,) int64
        ``OK``, ``GATED``, ``PREDICT_ONLY`` or ``FAILED`` (then the loop stops with
        ``drive`` at the start of the failed sample).
    """
    n = m.shape[0]
    npts = 2 * n
    low = np.zeros((n, n))
    pts = np.empty((npts, n))
    zp = np.empty((npts, 3))
    pp = np.empty(p.shape[0])
    s8 = np.empty(8)
    one = np.empty(1)
    obuf = np.empty((1, N_OUT))
    row = np.empty(N_OUT)
    zm = np.empty(3)
    idx = np.empty(3, np.int64)
    sm = np.empty((3, 3))
    sl = np.empty((3, 3))
    pxz = np.empty((n, 3))
    gain = np.empty((n, 3))
    nu = np.empty(3)
    w = np.empty(3)
    for k in range(cmd.shape[0]):
        status[k] = FAILED
        for j in range(N_INNOV):
            innov[k, j] = np.nan
        # --- predict
        if not _factor(cov, low):
            return k
        _sigma(m, low, pts)
        phi0 = drive[0]
        wd0 = drive[1]
        one[0] = cmd[k]
        phi1 = phi0
        for i in range(npts):
            pt = pts[i]
            psi = _params(pt, p, kinds, pp)
            s8[0] = pt[0]
            s8[1] = pt[1]
            s8[2] = pt[2] + psi
            s8[3] = pt[3]
            s8[4] = pt[4]
            s8[5] = pt[5]
            s8[6] = phi0 + psi
            s8[7] = wd0
            if not K.integrate(s8, pp, one, h, nsub, obuf):
                return k
            for j in range(6):
                pt[j] = s8[j]
            pt[2] -= psi
            phi1 = s8[6] - psi
        drive[0] = phi1
        drive[1] = cmd[k]
        contact = 1 if math.hypot(m[0], m[1]) > p[P_DELTA] else 0
        _moments(pts, m, cov)
        for a in range(n):
            for b in range(n):
                cov[a, b] += q[contact, a, b]
        nz = 0
        for j in range(3):
            if math.isfinite(z[k, j]):
                idx[nz] = j
                nz += 1
        for a in range(6 if nz else 0, n):
            cap = prior_var[a]
            if cap > 0.0 and cov[a, a] > cap:
                f = math.sqrt(cap / cov[a, a])
                for b in range(n):
                    cov[a, b] *= f
                    cov[b, a] *= f
        # --- update
        status[k] = PREDICT_ONLY
        innov[k, 7] = nz
        innov[k, 8] = 0.0
        if nz > 0:
            if not _factor(cov, low):
                status[k] = FAILED
                drive[0] = phi0
                drive[1] = wd0
                return k
            _sigma(m, low, pts)
            for i in range(npts):
                _measure(pts[i], p, kinds, phi1, cmd[k], chuck, bias, pp, s8, row, zp[i])
            for j in range(3):
                s = 0.0
                for i in range(npts):
                    s += zp[i, j]
                zm[j] = s / npts
            for a in range(nz):
                ia = idx[a]
                for b in range(nz):
                    ib = idx[b]
                    s = 0.0
                    for i in range(npts):
                        s += (zp[i, ia] - zm[ia]) * (zp[i, ib] - zm[ib])
                    sm[a, b] = s / npts
                sm[a, a] += r[k, ia]
                nu[a] = z[k, ia] - zm[ia]
                for c in range(n):
                    s = 0.0
                    for i in range(npts):
                        s += (pts[i, c] - m[c]) * (zp[i, ia] - zm[ia])
                    pxz[c, a] = s / npts
            if not _cholesky(sm[:nz, :nz], sl[:nz, :nz]):
                status[k] = FAILED
                drive[0] = phi0
                drive[1] = wd0
                return k
            # w = S^-1 nu by forward/back substitution
            for a in range(nz):
                s = nu[a]
                for b in range(a):
                    s -= sl[a, b] * w[b]
                w[a] = s / sl[a, a]
            nis = 0.0
            for a in range(nz):
                nis += w[a] * w[a]
            for a in range(nz - 1, -1, -1):
                s = w[a]
                for b in range(a + 1, nz):
                    s -= sl[b, a] * w[b]
                w[a] = s / sl[a, a]
            for a in range(nz):
                innov[k, idx[a]] = nu[a]
                innov[k, 3 + idx[a]] = math.sqrt(sm[a, a])
            innov[k, 6] = nis
            if nis > gate:
                status[k] = GATED
                innov[k, 8] = 1.0
            else:
                status[k] = OK
                # gain = Pxz S^-1 (solve with the Cholesky factor, row by row)
                for c in range(n):
                    for a in range(nz):
                        s = pxz[c, a]
                        for b in range(a):
                            s -= sl[a, b] * gain[c, b]
                        gain[c, a] = s / sl[a, a]
                    for a in range(nz - 1, -1, -1):
                        s = gain[c, a]
                        for b in range(a + 1, nz):
                            s -= sl[b, a] * gain[c, b]
                        gain[c, a] = s / sl[a, a]
                # m += Pxz S^-1 nu (w holds S^-1 nu)
                for c in range(n):
                    s = 0.0
                    for a in range(nz):
                        s += pxz[c, a] * w[a]
                    m[c] += s
                # P -= K Pxz^T, symmetrised
                for a in range(n):
                    for b in range(a + 1):
                        s = 0.0
                        for c in range(nz):
                            s += gain[a, c] * pxz[b, c]
                        v = 0.5 * (cov[a, b] + cov[b, a]) - s
                        cov[a, b] = v
                        cov[b, a] = v
        psi = _measure(m, p, kinds, phi1, cmd[k], chuck, bias, pp, s8, row, zm)
        for j in range(N_OUT):
            out[k, j] = row[j]
        out[k, 2] = m[2]
        out[k, 6] = phi1
        if not (math.isfinite(psi) and math.isfinite(m[0]) and math.isfinite(m[3])):
            status[k] = FAILED
            drive[0] = phi0
            drive[1] = wd0
            return k
    return cmd.shape[0]

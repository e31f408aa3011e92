"""Compiled sample steps of the twin's Kalman filters, cubature and extended (private).

Use :class:`drill_twin.model.estimator.Estimator` (``estimator.method``). The filter state
is ``[x, y, beta, xdot, ydot, betadot, m e cos psi, m e sin psi, (D), (k_l)]``; the drive
angle and speed are inputs. Every state point is integrated with the model's own kernel
(:func:`drill_twin.model._numba_kernels.integrate`, prescribed drive) after rotating the
rotor and drive angles by the unbalance phase psi, which leaves the twist unchanged and
turns ``m e cos(beta)`` into ``m e cos(beta + psi)``. The cubature filter
(:func:`ukf_block`) propagates 2n points; the extended filter (:func:`ekf_block`) the mean
and a forward-difference Jacobian (n + 1 integrations); both share the update.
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
#: finite-difference step of the EKF Jacobians, as a fraction of each state's std
FD_STEP = 1e-3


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
def _model_state(pt, p, kinds, phi, wd, pp, s8):
    """Model state ``s8`` and packed parameters ``pp`` of one filter state point at drive
    angle ``phi`` and speed ``wd``, angles shifted by the unbalance phase; returns psi."""
    for i in range(p.shape[0]):
        pp[i] = p[i]
    me = math.hypot(pt[6], pt[7])
    pp[P_E] = me / p[P_M]
    for j in range(kinds.shape[0]):
        if kinds[j] == KIND_D:
            pp[P_D] = max(pt[8 + j], 0.0)
        elif kinds[j] == KIND_KL:
            pp[P_KL] = max(pt[8 + j], 1e-9)
    psi = math.atan2(pt[7], pt[6]) if me > 0.0 else 0.0
    for j in range(6):
        s8[j] = pt[j]
    s8[2] = pt[2] + psi
    s8[6] = phi + psi
    s8[7] = wd
    return psi


@njit(**_JIT)
def _propagate(pt, p, kinds, phi0, wd0, one, h, nsub, pp, s8, obuf):
    """Integrate one state point over a sample in place; the drive angle at its end (NaN
    if the state stopped being finite)."""
    psi = _model_state(pt, p, kinds, phi0, wd0, pp, s8)
    if not K.integrate(s8, pp, one, h, nsub, obuf):
        return np.nan
    for j in range(6):
        pt[j] = s8[j]
    pt[2] -= psi
    return s8[6] - psi


@njit(**_JIT)
def _measure(pt, p, kinds, phi, wd, chuck, bias, pp, s8, row, zout):
    """Predicted (ax, ay, torque) of one state point at drive angle ``phi``, speed ``wd``."""
    psi = _model_state(pt, p, kinds, phi, wd, pp, s8)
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
def _add_noise(m, cov, q, p, zk, prior_var, idx):
    """Process noise of the contact state of ``m``, variance caps; the measured components
    of ``zk`` into ``idx``, returns their number."""
    n = m.shape[0]
    contact = 1 if math.hypot(m[0], m[1]) > p[P_DELTA] else 0
    for a in range(n):
        for b in range(n):
            cov[a, b] += q[contact, a, b]
    nz = 0
    for j in range(3):
        if math.isfinite(zk[j]):
            idx[nz] = j
            nz += 1
    for a in range(6 if nz else 0, n):
        cap = prior_var[a]
        if cap > 0.0 and cov[a, a] > cap:
            f = math.sqrt(cap / cov[a, a])
            for b in range(n):
                cov[a, b] *= f
                cov[b, a] *= f
    return nz


@njit(**_JIT)
def _update(m, cov, zk, rk, zm, pzz, pxz, idx, nz, gate, innov, sm, sl, gain, nu, w):
    """Kalman update of ``m``, ``cov`` from the measured components ``idx[:nz]`` given the
    predicted measurement ``zm``, its covariance ``pzz`` (without R) and the cross
    covariance ``pxz``; innovation row into ``innov``. Returns OK, GATED or FAILED."""
    n = m.shape[0]
    for a in range(nz):
        ia = idx[a]
        for b in range(nz):
            sm[a, b] = pzz[ia, idx[b]]
        sm[a, a] += rk[ia]
        nu[a] = zk[ia] - zm[ia]
    if not _cholesky(sm[:nz, :nz], sl[:nz, :nz]):
        return FAILED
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
        innov[idx[a]] = nu[a]
        innov[3 + idx[a]] = math.sqrt(sm[a, a])
    innov[6] = nis
    if nis > gate:
        innov[8] = 1.0
        return GATED
    # gain = Pxz S^-1 (solve with the Cholesky factor, row by row)
    for c in range(n):
        for a in range(nz):
            s = pxz[c, idx[a]]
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
            s += pxz[c, idx[a]] * w[a]
        m[c] += s
    # P -= K Pxz^T, symmetrised
    for a in range(n):
        for b in range(a + 1):
            s = 0.0
            for c in range(nz):
                s += gain[a, c] * pxz[b, idx[c]]
            v = 0.5 * (cov[a, b] + cov[b, a]) - s
            cov[a, b] = v
            cov[b, a] = v
    return OK


@njit(**_JIT)
def _jacobian_step(cov, a):
    """Forward-difference step of state ``a``: FD_STEP of its std (absolute floor 1e-12)."""
    return FD_STEP * math.sqrt(max(cov[a, a], 0.0)) + 1e-12


@njit(**_JIT)
def _filter_block(ekf, m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate, chuck, bias,
                  h, nsub, out, innov, status):
    """The sample loop of :func:`ukf_block` (``ekf`` False) and :func:`ekf_block`."""
    n = m.shape[0]
    npts = 2 * n
    low = np.zeros((n, n))
    pts = np.empty((npts, n))
    zp = np.empty((npts, 3))
    jac = np.empty((n, n))
    tmp = np.empty((n, n))
    base = np.empty(n)
    pp = np.empty(p.shape[0])
    s8 = np.empty(8)
    one = np.empty(1)
    obuf = np.empty((1, N_OUT))
    row = np.empty(N_OUT)
    zm = np.empty(3)
    zq = np.empty(3)
    pzz = np.empty((3, 3))
    idx = np.empty(3, np.int64)
    sm = np.empty((3, 3))
    sl = np.empty((3, 3))
    pxz = np.empty((n, 3))
    hj = np.empty((3, n))
    gain = np.empty((n, 3))
    nu = np.empty(3)
    w = np.empty(3)
    for k in range(cmd.shape[0]):
        status[k] = FAILED
        for j in range(N_INNOV):
            innov[k, j] = np.nan
        phi0 = drive[0]
        wd0 = drive[1]
        one[0] = cmd[k]
        # --- predict
        if ekf:
            for j in range(n):
                base[j] = m[j]
            phi1 = _propagate(m, p, kinds, phi0, wd0, one, h, nsub, pp, s8, obuf)
            if not math.isfinite(phi1):
                return k
            for a in range(n):
                d = _jacobian_step(cov, a)
                for j in range(n):
                    pts[0, j] = base[j]
                pts[0, a] += d
                if not math.isfinite(_propagate(pts[0], p, kinds, phi0, wd0, one, h, nsub,
                                                pp, s8, obuf)):
                    return k
                for j in range(n):
                    jac[j, a] = (pts[0, j] - m[j]) / d
            # P = F P F^T
            for a in range(n):
                for b in range(n):
                    s = 0.0
                    for c in range(n):
                        s += jac[a, c] * cov[c, b]
                    tmp[a, b] = s
            for a in range(n):
                for b in range(a + 1):
                    s = 0.0
                    for c in range(n):
                        s += tmp[a, c] * jac[b, c]
                    low[a, b] = s
            for a in range(n):
                for b in range(a + 1):
                    cov[a, b] = low[a, b]
                    cov[b, a] = low[a, b]
        else:
            if not _factor(cov, low):
                return k
            _sigma(m, low, pts)
            phi1 = phi0
            for i in range(npts):
                phi1 = _propagate(pts[i], p, kinds, phi0, wd0, one, h, nsub, pp, s8, obuf)
                if not math.isfinite(phi1):
                    return k
            _moments(pts, m, cov)
        drive[0] = phi1
        drive[1] = cmd[k]
        nz = _add_noise(m, cov, q, p, z[k], prior_var, idx)
        # --- update
        status[k] = PREDICT_ONLY
        innov[k, 7] = nz
        innov[k, 8] = 0.0
        if nz > 0:
            if ekf:
                _measure(m, p, kinds, phi1, cmd[k], chuck, bias, pp, s8, row, zm)
                for a in range(n):
                    d = _jacobian_step(cov, a)
                    for j in range(n):
                        base[j] = m[j]
                    base[a] += d
                    _measure(base, p, kinds, phi1, cmd[k], chuck, bias, pp, s8, row, zq)
                    for j in range(3):
                        hj[j, a] = (zq[j] - zm[j]) / d
                for c in range(n):
                    for j in range(3):
                        s = 0.0
                        for a in range(n):
                            s += cov[c, a] * hj[j, a]
                        pxz[c, j] = s
                for i in range(3):
                    for j in range(3):
                        s = 0.0
                        for a in range(n):
                            s += hj[i, a] * pxz[a, j]
                        pzz[i, j] = s
            else:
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
                for a in range(3):
                    for b in range(3):
                        s = 0.0
                        for i in range(npts):
                            s += (zp[i, a] - zm[a]) * (zp[i, b] - zm[b])
                        pzz[a, b] = s / npts
                    for c in range(n):
                        s = 0.0
                        for i in range(npts):
                            s += (pts[i, c] - m[c]) * (zp[i, a] - zm[a])
                        pxz[c, a] = s / npts
            status[k] = _update(m, cov, z[k], r[k], zm, pzz, pxz, idx, nz, gate, innov[k],
                                sm, sl, gain, nu, w)
            if status[k] == FAILED:
                drive[0] = phi0
                drive[1] = wd0
                return k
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


@njit(**_JIT)
def ukf_block(m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate, chuck, bias, h, nsub,
              out, innov, status):
    """Cubature-filter ``len(cmd)`` samples in place; returns the number of samples done.

    Parameters
    ----------
    m, cov : (n,), (n, n) float64
        State mean and covariance, updated in place (SI units, see the module docstring).
    q : (2, n, n) float64
        Process-noise covariance added per sample: out of contact, in contact (the mean
        rotor centre beyond the clearance after the prediction).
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
    return _filter_block(False, m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate,
                         chuck, bias, h, nsub, out, innov, status)


@njit(**_JIT)
def ekf_block(m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate, chuck, bias, h, nsub,
              out, innov, status):
    """Extended-filter ``len(cmd)`` samples in place (arguments as :func:`ukf_block`).

    The transition and measurement Jacobians are forward differences of the compiled
    model with a step of ``FD_STEP`` of each state's current std: P = F P F^T + Q,
    S = H P H^T + R, K = P H^T S^-1.
    """
    return _filter_block(True, m, cov, q, p, kinds, prior_var, drive, cmd, z, r, gate,
                         chuck, bias, h, nsub, out, innov, status)

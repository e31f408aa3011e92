"""The twin's estimator: a Kalman filter on the model, fed by the rig's instruments.

Cubature (``estimator.method: ckf``, the default) or extended (``ekf``): same model, same
update, same gating and divergence handling (docs/design.md, "Estimation", says why ckf).

State, measurement models, noise, gating and divergence handling: docs/design.md,
"Estimation". Inputs per sample: the drive speed (prescribed drive, as the open-loop twin),
the 2-axis accelerometer and the strain-gauge torque (NaN where missing). Parameters
(``estimator.*`` in :mod:`drill_twin.config`).

Example
-------
>>> from drill_twin.config import Config
>>> est = Estimator(Config(), sample_rate=1000.0)
>>> est.reset(angle=0.0, omega=5.236)
>>> res = est.step(np.full(10, 5.236), np.full((10, 3), np.nan))
>>> res.status.tolist() == [PREDICT_ONLY] * 10
True
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from drill_twin.config import Config
from drill_twin.errors import ConfigError
from drill_twin.model import _ukf_kernels as U
from drill_twin.model.physics import N_OUT, pack_params
from drill_twin.model.rotor import Outputs, substeps
from drill_twin.model.sensors import reading_variance

OK, GATED, PREDICT_ONLY, FAILED = U.OK, U.GATED, U.PREDICT_ONLY, U.FAILED
#: columns of :attr:`StepResult.innovation`
INNOVATION_NAMES = ('nu_ax', 'nu_ay', 'nu_tq', 'std_ax', 'std_ay', 'std_tq', 'nis', 'dof',
                    'gated')
#: published parameters: key -> unit
PARAMETER_UNITS = {'unbalance.me': 'kg*m', 'unbalance.phase': 'rad', 'unbalance.radius': 'm',
                   'mud.damping': 'N*s/m', 'shaft.lateral_stiffness': 'N/m'}
#: a parameter counts as informed when its std is below this fraction of its prior std
INFORMED_RATIO = 0.9
#: accelerometer samples a divergence reset fits the whirl it starts from to
WHIRL_SAMPLES = 100


@dataclass(frozen=True)
class StepResult:
    """One block of filtered samples: model outputs at the posterior mean, innovations."""

    outputs: Outputs
    innovation: np.ndarray  # (n, 9), columns INNOVATION_NAMES
    status: np.ndarray      # (n,) OK, GATED, PREDICT_ONLY
    reset: bool             # the filter diverged in this block and was reset


@dataclass
class Counters:
    """Cumulative estimator counts (``/twin/performance``)."""

    updates: int = 0
    gated: int = 0
    predict_only: int = 0
    resets: int = 0
    nis_windows: int = 0
    nis_windows_in_band: int = 0
    bad_windows: int = 0
    last_reset: str = ''


@functools.lru_cache(maxsize=None)
def nis_band(dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band of a sum of NIS values with ``dof`` degrees of freedom."""
    tail = (1.0 - probability) / 2
    return float(chi2.ppf(tail, dof)), float(chi2.ppf(1.0 - tail, dof))


class Estimator:
    """Cubature (or extended) Kalman filter on [x, y, beta, xdot, ydot, betadot,
    m e cos psi, m e sin psi, D, k_l] (the last two as ``estimator.estimate_*`` say).

    Parameters
    ----------
    cfg : Config
        The twin's parameters (the prior of the estimated ones) and ``cfg.estimator``.
    sample_rate : float
        Sample rate of the drive track and the measurements, Hz.
    """

    def __init__(self, cfg: Config, sample_rate: float):
        if cfg.unbalance.mass <= 0.0:
            raise ConfigError('unbalance.mass = 0 is out of range for the estimator: it '
                              'estimates m*e with m fixed; allowed range (0, inf) kg')
        self.sample_rate = float(sample_rate)
        self.counters = Counters()
        self._recent: list[np.ndarray] = []
        self.configure(cfg)
        self.reset(0.0, 0.0)

    def configure(self, cfg: Config) -> None:
        """New parameters and estimator settings; the state is kept when its size is."""
        old = getattr(self, 'kinds', None)
        self.cfg = cfg
        e = cfg.estimator
        self.params = pack_params(cfg, prescribed=True)
        block = U.ekf_block if e.method == 'ekf' else U.ukf_block
        warm = block is not getattr(self, 'block', None)
        self.block = block
        self.nsub, self.h = substeps(1.0 / self.sample_rate, cfg.solver.dt)
        kinds = [U.KIND_D] if e.estimate_damping else []
        kinds += [U.KIND_KL] if e.estimate_stiffness else []
        self.kinds = np.array(kinds, dtype=np.int64)
        me = cfg.unbalance.mass * cfg.unbalance.radius
        self.prior_mean = np.array([0.0] * 6 + [me, 0.0]
                                   + [cfg.mud.damping if k == U.KIND_D
                                      else cfg.shaft.lateral_stiffness for k in kinds])
        par_std = [e.unbalance_std] * 2 + [e.damping_std if k == U.KIND_D else e.stiffness_std
                                           for k in kinds]
        self.prior_std = np.array([e.position_std] * 2 + [e.twist_std]
                                  + [e.velocity_std] * 2 + [e.spin_std] + par_std)
        n = len(self.prior_std)
        # no parameter variance beyond the prior (a parameter the data do not inform keeps
        # its prior); no state variance beyond it while predicting without measurements
        self.prior_var = self.prior_std ** 2
        dt = 1.0 / self.sample_rate
        q = np.zeros((2, n, n))
        for c, lateral in enumerate((e.accel_noise, e.contact_accel_noise)):
            for pos, vel, dens in ((0, 3, lateral), (1, 4, lateral), (2, 5, e.torsion_noise)):
                q[c, pos, pos] = dens ** 2 * dt ** 3 / 3
                q[c, pos, vel] = q[c, vel, pos] = dens ** 2 * dt ** 2 / 2
                q[c, vel, vel] = dens ** 2 * dt
        walks = [e.unbalance_walk] * 2 + [e.damping_walk if k == U.KIND_D else e.stiffness_walk
                                          for k in kinds]
        q[:, 6:, 6:] = np.diag(np.square(walks) * dt)
        self.q = q
        #: samples after a reset without the gate (and without divergence windows)
        self.burn_in = e.nis_window * e.divergence_windows
        self.chuck = cfg.sensors.accel_frame == 'chuck'
        s = cfg.sensors
        self.torque_variance = reading_variance(s.torque_noise, s.torque_resolution)
        if old is not None and (len(old) != len(self.kinds) or (old != self.kinds).any()):
            self.reset(*self.drive)
        if warm:
            self._warm()

    def _warm(self) -> None:
        """Compile (or load from the numba cache) the filter's kernels now, on a scratch
        copy of the prior, so that the first measurement does not wait for it: a cold
        compile takes ~20 s, and a twin that compiles inside a replay or a live run falls
        that far behind (its backlog skipped, its process stalled under the GIL)."""
        n = len(self.prior_std)
        mean, cov = np.zeros(n), np.eye(n) * 1e-6
        mean[6:] = self.prior_mean[6:]
        out, innov = np.empty((2, N_OUT)), np.empty((2, len(INNOVATION_NAMES)))
        self.block(mean, cov, self.q, self.params, self.kinds, self.prior_var,
                   np.zeros(2), np.zeros(2), np.zeros((2, 3)), np.ones((2, 3)), math.inf,
                   self.chuck, self.cfg.sensors.accel_bias, self.h, self.nsub, out, innov,
                   np.empty(2, dtype=np.int64))

    def reset(self, angle: float, omega: float, reason: str = '', *,
              keep_parameters: bool = False) -> None:
        """Back to the prior: rotor centred, untwisted, spinning with the drive at ``angle``
        (rad), ``omega`` (rad/s); parameters at the twin's configured values (or, with
        ``keep_parameters``, at their current estimate and covariance).

        ``reason`` (non-empty) counts the reset as a divergence.
        """
        kept = (self.mean[6:].copy(), self.cov[6:, 6:].copy()) if keep_parameters else None
        self.mean = self.prior_mean.copy()
        self.mean[2] = angle
        self.mean[5] = omega
        self.cov = np.diag(self.prior_std ** 2)
        if kept is not None:
            self.mean[6:], self.cov[6:, 6:] = kept
        if reason:
            self._whirl_start()
        self._recent = []
        self.drive = np.array([angle, omega], dtype=np.float64)
        self._window = [0, 0.0, 0, 0]  # samples, NIS sum, dof sum, gated
        self._bad_run = 0
        self._since_reset = 0
        if reason:
            self.counters.resets += 1
            self.counters.last_reset = reason

    def _whirl_start(self) -> None:
        """Start from the circular whirl the recent accelerometer readings describe.

        For a whirl z = r e^(i w t) the acceleration is -w^2 z: w from the mean phase step
        of a_x + i a_y, then z = -a / w^2 and dz/dt = i w z. Nothing when the readings do
        not turn steadily (|w| below 0.5 rad/s or the steps scattered).
        """
        if len(self._recent) < 2:
            return
        a = np.concatenate(self._recent)[-WHIRL_SAMPLES:]
        c = a[:, 0] + 1j * a[:, 1]
        if self.chuck:  # chuck axes turn with beta ~ phi: back to the stator frame
            c = c * np.exp(1j * a[:, 2])
        c = c[np.isfinite(c)]
        if len(c) < 16:
            return
        steps = np.angle(c[1:] * np.conj(c[:-1]))
        w = float(np.mean(steps)) * self.sample_rate
        if abs(w) < 0.5 or np.std(steps) > 0.5 * abs(np.mean(steps)):
            return
        z = -c[-1] / w ** 2
        v = 1j * w * z
        self.mean[[0, 1, 3, 4]] = z.real, z.imag, v.real, v.imag
        std = min(self.cfg.estimator.position_std, 0.2 * abs(z) + 1e-4)
        for i, sd in ((0, std), (1, std), (3, abs(w) * std), (4, abs(w) * std)):
            self.cov[i, i] = sd ** 2

    def _remember(self, z: np.ndarray, phi: np.ndarray) -> None:
        self._recent.append(np.column_stack([z[:, :2], phi]))
        while sum(len(r) for r in self._recent) > WHIRL_SAMPLES + len(self._recent[0]):
            self._recent.pop(0)

    def step(self, omega: np.ndarray, z: np.ndarray, r: np.ndarray | None = None
             ) -> StepResult:
        """Filter one block of samples.

        Parameters
        ----------
        omega : (n,) float
            Drive speed at the end of each sample, rad/s.
        z : (n, 3) float
            Measured ax, ay (m/s^2, accelerometer frame) and shaft torque (N*m); NaN where
            a reading is missing (predict only for that component).
        r : (n, 3) float, optional
            Variances of ``z`` ((m/s^2)^2, (N*m)^2); default: the configured sensor noise.
        """
        omega = np.ascontiguousarray(omega, dtype=np.float64)
        n = len(omega)
        z = np.ascontiguousarray(z, dtype=np.float64).reshape(n, 3)
        if r is None:
            s = self.cfg.sensors
            r = np.tile([reading_variance(s.accel_noise, s.accel_resolution)] * 2
                        + [self.torque_variance], (n, 1))
        r = np.ascontiguousarray(r, dtype=np.float64).reshape(n, 3)
        out = np.empty((n, N_OUT))
        innov = np.empty((n, len(INNOVATION_NAMES)))
        status = np.empty(n, dtype=np.int64)
        e = self.cfg.estimator
        reset, k, retried = False, 0, -1
        # no gate while converging from the prior: its first innovations are large
        gate = e.gate if self._since_reset >= self.burn_in else math.inf
        self._since_reset += n
        while k < n:
            k += self.block(self.mean, self.cov, self.q, self.params, self.kinds,
                            self.prior_var, self.drive, omega[k:], z[k:], r[k:], gate,
                            self.chuck, self.cfg.sensors.accel_bias, self.h, self.nsub,
                            out[k:], innov[k:], status[k:])
            if k == n:
                break
            # the filter failed at sample k: reset there and retry it once, else skip it
            self.reset(*self.drive, reason='covariance lost positive definiteness or the '
                       'state stopped being finite')
            reset = True
            if retried == k:
                out[k] = np.nan
                innov[k] = np.nan
                self.drive[0] += 0.5 * (self.drive[1] + omega[k]) / self.sample_rate
                self.drive[1] = omega[k]
                self.mean[2], self.mean[5] = self.drive
                k += 1
            retried = k
        self._remember(z, out[:, 6])
        reset |= self._consistency(innov, status)
        t_ns = np.zeros(n, dtype=np.int64)
        return StepResult(Outputs(t_ns, out), innov, status, reset)

    def _consistency(self, innov: np.ndarray, status: np.ndarray) -> bool:
        """NIS windows, counters and the divergence rule; True if the filter was reset."""
        c, e, w = self.counters, self.cfg.estimator, self._window
        c.updates += int((status == OK).sum())
        c.gated += int((status == GATED).sum())
        c.predict_only += int((status == PREDICT_ONLY).sum())
        reset = False
        for row, st in zip(innov, status):
            if st not in (OK, GATED):
                continue
            w[0] += 1
            if st == OK:
                w[1] += row[6]
                w[2] += int(row[7])
            else:
                w[3] += 1
            if w[0] < e.nis_window:
                continue
            c.nis_windows += 1
            if w[2]:
                lo, hi = nis_band(w[2])
                c.nis_windows_in_band += int(lo <= w[1] <= hi)
            bad = w[3] > w[0] // 2 or (w[2] and w[1] / w[2] > e.divergence_ratio)
            c.bad_windows += int(bool(bad))
            self._bad_run = self._bad_run + 1 if bad else 0
            self._window = w = [0, 0.0, 0, 0]
            if self._bad_run >= e.divergence_windows:
                self.reset(*self.drive, reason=f'{self._bad_run} consecutive NIS windows '
                           f'inconsistent (mean NIS/dof > {e.divergence_ratio:g} or most '
                           'samples gated)')
                w = self._window
                reset = True
        return reset

    def parameters(self) -> dict[str, dict[str, float | str | bool]]:
        """Estimates, std, unit, prior, prior std and 'informed' of PARAMETER_UNITS' keys."""
        m, cov, cfg = self.mean, self.cov, self.cfg
        mc, ms = m[6], m[7]
        me = math.hypot(mc, ms)
        g = np.array([mc, ms]) / me if me > 0 else np.array([1.0, 0.0])
        cu = cov[6:8, 6:8]
        me_std = math.sqrt(max(g @ cu @ g, 0.0))
        gp = np.array([-ms, mc]) / me ** 2 if me > 0 else np.zeros(2)
        phase_std = math.sqrt(max(gp @ cu @ gp, 0.0))
        me0 = cfg.unbalance.mass * cfg.unbalance.radius
        u0 = cfg.estimator.unbalance_std
        mass = cfg.unbalance.mass
        rows = {'unbalance.me': (me, me_std, me0, u0),
                'unbalance.phase': (math.atan2(ms, mc), phase_std, 0.0,
                                    u0 / me0 if me0 > 0 else math.pi),
                'unbalance.radius': (me / mass, me_std / mass, cfg.unbalance.radius, u0 / mass)}
        prior = {U.KIND_D: ('mud.damping', cfg.mud.damping, cfg.estimator.damping_std),
                 U.KIND_KL: ('shaft.lateral_stiffness', cfg.shaft.lateral_stiffness,
                             cfg.estimator.stiffness_std)}
        for j, kind in enumerate(self.kinds):
            key, value0, std0 = prior[int(kind)]
            rows[key] = (m[8 + j], math.sqrt(max(cov[8 + j, 8 + j], 0.0)), value0, std0)
        for key, value0, in (('mud.damping', cfg.mud.damping),
                             ('shaft.lateral_stiffness', cfg.shaft.lateral_stiffness)):
            rows.setdefault(key, (value0, 0.0, value0, 0.0))
        return {key: dict(value=float(v), std=float(s), unit=PARAMETER_UNITS[key],
                          prior=float(v0), prior_std=float(s0),
                          informed=bool(s0 > 0 and s < INFORMED_RATIO * s0))
                for key, (v, s, v0, s0) in rows.items()}

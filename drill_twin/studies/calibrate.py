"""Calibration: model parameters from the instrument topics of a recording.

Output-error least squares through the compiled model in prescribed-drive mode (driven by
the measured ``/drive/state`` speed): the residuals are the measured minus the simulated
accelerometer (in its frame) and torque, each divided by its noise std, over a
contact-free window. The unbalance phase and the initial state are nuisance parameters;
the sensor offsets are projected out. Intervals come from a Newey-West sandwich at the
optimum (Jacobian and residuals: honest when the residuals are autocorrelated, e.g.
anti-aliased DAQ noise or model mismatch, and the classic Jacobian covariance when they
are white); a parameter whose relative std or correlation says the recording cannot
determine it is flagged and keeps its prior (docs/design.md, "Calibration").

Size: the fit, its window continuation and its covariance are one estimator; split, each
part would need the others' private state.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Callable, Optional

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.optimize import least_squares

from drill_twin.config import Config, parameter_specs
from drill_twin.studies.fit_keys import FIT_KEYS
from drill_twin.contract import CHUCK_FRAME
from drill_twin.errors import ConfigError, DrillTwinError
from drill_twin.model.physics import COL
from drill_twin.model.rotor import Model, ModelDivergedError
from drill_twin.recording.dataset import Recording

#: config keys ``calibrate --fit`` accepts (continuous model parameters)
#: nuisance parameters: unbalance phase (rad) and the scaled initial-state corrections
NUISANCE = ('unbalance.phase', 'x0', 'y0', 'vx0', 'vy0', 'twist0', 'twist_rate0')
#: a fitted parameter whose relative std exceeds this is not determined
REL_STD_LIMIT = 0.05
#: |correlation| above which two fitted parameters are only determined together
CORR_LIMIT = 0.995
#: two-sided 95 % normal quantile of the intervals
Z95 = 1.959964
#: finite-difference step in the scaled parameters
FD_STEP = 1e-6
#: the fit window must hold at least this much contact-free data, s
MIN_WINDOW_S = 2.0


class CalibrationError(DrillTwinError):
    """The recording cannot be calibrated (missing topics, no window, no convergence)."""


@dataclass
class Estimate:
    """One fitted parameter: value, std and 95 % interval in its config unit."""

    key: str
    prior: float
    value: float
    std: float
    determined: bool = True
    reason: str = ''
    std_white: float = math.nan   # the std if the residuals were white (s^2 (J^T J)^-1)

    @property
    def interval(self) -> tuple[float, float]:
        """95 % interval (normal in log space: never below zero)."""
        rel = self.std / self.value if self.value else math.inf
        return (self.value * math.exp(-Z95 * rel), self.value * math.exp(Z95 * rel))


@dataclass
class Calibration:
    """What :func:`calibrate` found."""

    estimates: list[Estimate]
    config: Config                     # prior with every determined estimate applied
    window_s: tuple[float, float]      # fit window, s from the recording start
    rms: dict[str, float]              # residual RMS per channel, SI units
    noise: dict[str, float]            # measured noise std per channel, SI units
    chi2_reduced: float
    nfev: int
    phase_rad: float                   # unbalance angle relative to the drive's zero
    phase_std_rad: float
    bartlett_lag: int                  # Bartlett window of the sandwich covariance, samples
    notes: list[str] = field(default_factory=list)


@dataclass
class Measurement:
    """The instrument streams on the accelerometer's uniform grid."""

    fs: float
    t0_s: float                 # first sample, s from the recording start
    omega: np.ndarray           # drive speed at every sample, rad/s
    phi0: float                 # drive angle at the first sample, rad
    channels: dict[str, np.ndarray]
    chuck: bool                 # accelerometer in the chuck frame

    @property
    def duration_s(self) -> float:
        return (self.omega.size - 1) / self.fs

    def head(self, end_s: float) -> 'Measurement':
        """The samples up to ``end_s`` (s from the recording start)."""
        n = int((end_s - self.t0_s) * self.fs) + 1
        return Measurement(self.fs, self.t0_s, self.omega[:n], self.phi0,
                           {k: v[:n] for k, v in self.channels.items()}, self.chuck)


def noise_std(y: np.ndarray) -> float:
    """White-noise std of a sampled signal, from the MAD of its second difference."""
    d2 = np.diff(y, 2)
    mad = np.median(np.abs(d2 - np.median(d2)))
    return float(1.4826 * mad / math.sqrt(6.0))


def measurement(rec: Recording, start_s: float = 0.0, end_s: Optional[float] = None
                ) -> Measurement:
    """The accelerometer, torque and drive speed of ``rec`` on one grid, ``start..end`` s.

    Raises CalibrationError if /rig/accel or /drive/state is missing.
    """
    for topic in ('/rig/accel', '/drive/state'):
        if topic not in rec:
            raise CalibrationError(f'{rec.path} has no {topic}: calibrate needs the '
                                   f'accelerometer (/rig/accel) and the drive (/drive/state)')
    acc = rec['/rig/accel']
    t_ns, cols = acc.uniform(('ax', 'ay'))
    t = (t_ns - rec.t0_ns) * 1e-9
    end = t[-1] if end_s is None else end_s
    keep = (t >= start_s) & (t <= end)
    if keep.sum() < MIN_WINDOW_S * acc.fs:
        raise CalibrationError(f'window {start_s:g}..{end:g} s holds {keep.sum()} '
                               f'accelerometer samples: too short to calibrate')
    t = t[keep]
    channels = {'ax': cols['ax'][keep], 'ay': cols['ay'][keep]}
    tq = rec.get('/rig/torque')
    if tq is not None and len(tq) > 2 and 'tz' in tq:
        channels['torque'] = np.interp(t, tq.t_s(rec.t0_ns), tq['tz'])
    drive = rec['/drive/state']
    if 'omega' not in drive:
        raise CalibrationError(f'{rec.path}: /drive/state has no drive speed (velocity)')
    td = drive.t_s(rec.t0_ns)
    omega = np.interp(t, td, drive['omega'])
    phi0 = 0.0
    if 'phi' in drive and np.all(np.isfinite(drive['phi'])) and np.all(np.diff(td) > 0):
        # the angle and its rate together: a cubic between drive samples, not a line
        spline = CubicHermiteSpline(td, drive['phi'], drive['omega'])
        inside = (t >= td[0]) & (t <= td[-1])
        omega[inside] = spline.derivative()(t[inside])
        phi0 = float(spline(np.clip(t[0], td[0], td[-1])))
    return Measurement(acc.fs, float(t[0]), omega, phi0, channels,
                       acc.frame_id == CHUCK_FRAME)


def contact_free_end(rec: Recording, cfg: Config) -> Optional[float]:
    """Time (s from the start) one second before the first sign of stator contact, or None.

    Contact shows as lateral acceleration no free or unbalance-forced orbit inside the
    clearance reaches: mean |a| over 50 ms above 2 delta max(Omega, omega_n)^2 + 6 sigma.
    """
    acc = rec.get('/rig/accel')
    drive = rec.get('/drive/state')
    if acc is None or drive is None or len(acc) < 100:
        return None
    a = np.hypot(acc['ax'], acc['ay'])
    n = max(1, int(0.05 * acc.fs))
    mean = np.convolve(a, np.ones(n) / n, mode='same')
    w_n = math.sqrt(cfg.shaft.lateral_stiffness / (cfg.rotor.mass + cfg.unbalance.mass))
    w = max(float(np.max(np.abs(drive['omega']))), w_n)
    limit = 2.0 * cfg.clearance * w * w + 6.0 * noise_std(acc['ax'])
    hit = np.nonzero(mean > limit)[0]
    if hit.size == 0:
        return None
    return float(acc.t_s(rec.t0_ns)[hit[0]]) - 1.0


class Problem:
    """Weighted residuals of one recording as a function of the scaled parameters.

    ``u = [log p_1 .. log p_k, phase, x0, y0, vx0, vy0, twist0, twist_rate0]``: the fitted
    keys in log space, then the nuisance parameters (positions scaled by the clearance,
    speeds by the clearance times omega_n, twist by 10 mrad).
    """

    def __init__(self, cfg: Config, meas: Measurement, keys: tuple[str, ...]):
        self.cfg, self.meas, self.keys = cfg, meas, keys
        self.noise = {k: max(noise_std(v), 1e-12) for k, v in meas.channels.items()}
        self.scale = np.array([cfg.clearance] * 2 + [cfg.clearance * self._omega_n()] * 2
                              + [0.01, 0.01 * 18.0])
        self.base = self._settled_state()
        self.n_eval = 0

    def _omega_n(self) -> float:
        return math.sqrt(self.cfg.shaft.lateral_stiffness
                         / (self.cfg.rotor.mass + self.cfg.unbalance.mass))

    def _settled_state(self) -> np.ndarray:
        """Lateral state and twist of the prior model after settling at the first speed."""
        w0 = float(self.meas.omega[0])
        base = np.zeros(6)
        if abs(w0) < 1e-6:
            return base
        zeta_w = (self.cfg.shaft.lateral_damping + self.cfg.mud.enabled * self.cfg.mud.damping
                  ) / (2 * (self.cfg.rotor.mass + self.cfg.unbalance.mass))
        model = Model(self.cfg, self.meas.fs, omega0=w0, prescribed=True)
        model.reset_at_rest(0.0, w0)
        try:
            out = model.advance(int(min(60.0, 5.0 / max(zeta_w, 1e-3)) * self.meas.fs), w0)
        except ModelDivergedError:
            return base
        s = model.state
        if math.hypot(s[0], s[1]) >= self.cfg.clearance or out.normal_force[-1] > 0:
            return base
        c, sn = math.cos(-s[2]), math.sin(-s[2])
        base[:] = [c * s[0] - sn * s[1], sn * s[0] + c * s[1],
                   c * s[3] - sn * s[4], sn * s[3] + c * s[4], s[2] - s[6], s[5] - s[7]]
        return base

    def initial_u(self) -> np.ndarray:
        """The prior: fitted keys at their config values, nuisance at zero."""
        values = self.cfg.to_dict()
        return np.concatenate([np.log([float(values[k]) for k in self.keys]),
                               np.zeros(len(NUISANCE))])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``u`` from the parameters' allowed ranges."""
        md = {k: m for k, _, m in parameter_specs()}
        lo = [math.log(max(md[k]['lo'], 1e-12)) for k in self.keys]
        hi = [math.log(md[k]['hi']) if math.isfinite(md[k]['hi']) else np.inf
              for k in self.keys]
        if 'unbalance.radius' in self.keys:
            hi[self.keys.index('unbalance.radius')] = math.log(0.999 * self.cfg.rotor.diameter
                                                               / 2)
        n = len(NUISANCE)
        return np.array(lo + [-np.inf] * n), np.array(hi + [np.inf] * n)

    def config_at(self, u: np.ndarray) -> Config:
        """The prior config with the fitted keys at ``exp(u)``."""
        return self.cfg.replace(**{key: float(np.exp(u[i])) for i, key in enumerate(self.keys)})

    def simulate(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Simulated channels (samples 1..n-1 of the grid) at the parameters ``u``."""
        k = len(self.keys)
        cfg = self.config_at(u)
        phase = u[k]
        corr = u[k + 1:] * self.scale
        lat = self.base[:4] + corr[:4]
        c, sn = math.cos(phase + self.meas.phi0), math.sin(phase + self.meas.phi0)
        w0 = float(self.meas.omega[0])
        phi = self.meas.phi0 + phase
        s = np.array([c * lat[0] - sn * lat[1], sn * lat[0] + c * lat[1],
                      phi + self.base[4] + corr[4],
                      c * lat[2] - sn * lat[3], sn * lat[2] + c * lat[3],
                      w0 + self.base[5] + corr[5], phi, w0])
        model = Model(cfg, self.meas.fs, prescribed=True)
        model.reset(s)
        self.n_eval += 1
        out = model.advance(self.meas.omega.size - 1, self.meas.omega[1:])
        self.last_contact = out.normal_force > 0
        ax, ay = out.xddot, out.yddot
        if self.meas.chuck:
            ang = out.beta - phase
            cb, sb = np.cos(ang), np.sin(ang)
            ax, ay = cb * ax + sb * ay, -sb * ax + cb * ay
        sim = {'ax': ax, 'ay': ay, 'torque': out.data[:, COL['shaft_torque']]}
        return {ch: sim[ch] for ch in self.meas.channels}

    def residuals(self, u: np.ndarray) -> np.ndarray:
        """Measured minus simulated, offsets removed, over the noise std (one vector)."""
        try:
            sim = self.simulate(u)
        except ModelDivergedError:
            return np.full(sum(v.size - 1 for v in self.meas.channels.values()), 1e3)
        parts = []
        for ch, y in self.meas.channels.items():
            r = (y[1:] - sim[ch]) / self.noise[ch]
            parts.append(r - r.mean())
        return np.concatenate(parts)

    def jacobian(self, u: np.ndarray, r0: np.ndarray,
                 columns: Optional[np.ndarray] = None) -> np.ndarray:
        """Forward-difference Jacobian of :meth:`residuals` (one simulation per column)."""
        columns = np.arange(u.size) if columns is None else columns
        jac = np.empty((r0.size, len(columns)))
        for j, i in enumerate(columns):
            du = np.zeros_like(u)
            du[i] = FD_STEP
            jac[:, j] = (self.residuals(u + du) - r0) / FD_STEP
        return jac

    def align_phase(self, u: np.ndarray) -> np.ndarray:
        """``u`` with the unbalance phase that best rotates the simulated onto the measured
        acceleration (the response turns with the unbalance: one complex correlation)."""
        k = len(self.keys)
        try:
            sim = self.simulate(u)
        except ModelDivergedError:
            return u
        a_m = self.meas.channels['ax'][1:] + 1j * self.meas.channels['ay'][1:]
        a_s = sim['ax'] + 1j * sim['ay']
        u = u.copy()
        u[k] += float(np.angle(np.sum((a_m - a_m.mean()) * np.conj(a_s - a_s.mean()))))
        return u

    def first_contact_s(self, u: np.ndarray) -> Optional[float]:
        """Time (s from the recording start) the model at ``u`` first touches the stator."""
        try:
            self.simulate(u)
        except ModelDivergedError:
            return self.meas.t0_s
        hit = np.nonzero(self.last_contact)[0]
        return None if hit.size == 0 else self.meas.t0_s + (hit[0] + 1) / self.meas.fs

    def offsets(self, u: np.ndarray) -> dict[str, float]:
        """The sensor offsets the residuals projected out, SI units."""
        sim = self.simulate(u)
        return {ch: float(np.mean(y[1:] - sim[ch])) for ch, y in self.meas.channels.items()}


def _pseudo_inverse(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J^T J)^-1 through the SVD and the mask of the columns along a singular direction
    of J (their variance is infinite: not determined)."""
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    ok = sv > (sv[0] * 1e-10 if sv.size else 0.0)
    inv = (vt[ok].T / sv[ok] ** 2) @ vt[ok]
    blind = np.sum(vt[~ok] ** 2, axis=0) > 1e-12
    inv[blind, :] = inv[:, blind] = 0.0
    return inv, blind


def covariance(jac: np.ndarray, chi2_reduced: float) -> np.ndarray:
    """s^2 (J^T J)^-1 with s^2 = the reduced chi-square (at least 1): the covariance if the
    residuals were white; a column along a singular direction gets an infinite variance."""
    inv, blind = _pseudo_inverse(jac)
    inv[blind, blind] = np.inf
    return inv * max(chi2_reduced, 1.0)


def bartlett_lag(scores: np.ndarray) -> int:
    """Bartlett window length (samples) for the long-run covariance of ``scores`` (n x p):
    Andrews' (1991) AR(1) plug-in, 1.1447 (alpha n)^(1/3), over the standardised columns
    (1 for white scores; rho clipped at +-0.97; at most n / 10)."""
    n = scores.shape[0]
    g = scores / np.maximum(scores.std(axis=0), 1e-300)
    a, b = g[:-1], g[1:]
    rho = np.clip(np.sum(a * b, axis=0) / np.maximum(np.sum(a * a, axis=0), 1e-300),
                  -0.97, 0.97)
    s2 = np.mean((b - rho * a) ** 2, axis=0)
    num = np.sum(4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2))
    den = np.sum(s2 ** 2 / (1 - rho) ** 4)
    alpha = num / den if den > 0 else 0.0
    return int(min(max(1, math.ceil(1.1447 * (alpha * n) ** (1 / 3))), max(1, n // 10)))


def sandwich_covariance(jac: np.ndarray, r: np.ndarray, n_channels: int,
                        chi2_reduced: float) -> tuple[np.ndarray, int]:
    """Newey-West covariance (J^T J)^-1 S (J^T J)^-1 and its Bartlett window (samples).

    ``jac`` and ``r`` stack ``n_channels`` channels of one sample grid (rows channel by
    channel, as :meth:`Problem.residuals`). S is the long-run covariance of the per-sample
    scores g_t = sum over channels of J_t^T r_t (channels sampled together may correlate)
    with Bartlett weights 1 - |l| / L, computed as overlapping batch means (the window
    sums W_t of L consecutive scores: S = sum W_t W_t^T / L); L from :func:`bartlett_lag`.
    White residuals give L = 1 and S = sum r_t^2 J_t J_t^T, i.e. s^2 J^T J; correlated
    ones widen the intervals by what the correlation costs. The residual variance is not
    taken below the measured noise (S scaled up by 1 / chi2 when chi2 < 1, as the
    classic covariance's s^2 >= 1).
    """
    inv, blind = _pseudo_inverse(jac)
    n, p = r.size // n_channels, jac.shape[1]
    g = np.einsum('cnp,cn->np', jac.reshape(n_channels, n, p), r.reshape(n_channels, n))
    lag = bartlett_lag(g)
    cum = np.vstack([np.zeros((1, p)), np.cumsum(g, axis=0)])
    w = cum[lag:] - cum[:-lag]
    s = (w.T @ w) / lag * (n / (n - lag + 1)) / min(chi2_reduced, 1.0)
    cov = inv @ s @ inv
    cov[blind, :] = cov[:, blind] = 0.0
    cov[blind, blind] = np.inf
    return cov, lag


def _check_keys(cfg: Config, keys: tuple[str, ...]) -> None:
    if not keys:
        raise ConfigError('calibrate needs at least one --fit KEY; allowed keys: '
                          + ', '.join(FIT_KEYS))
    for key in keys:
        if key not in FIT_KEYS:
            raise ConfigError(f'--fit {key!r} is not a parameter calibrate can fit; '
                              f'allowed keys: {", ".join(FIT_KEYS)}')
        if float(cfg.to_dict()[key]) <= 0:
            raise ConfigError(f'--fit {key}: the prior value must be > 0 (set it with '
                              f'--set {key}=VALUE)')
    if len(set(keys)) != len(keys):
        raise ConfigError('--fit lists a key twice')


def calibrate(rec: Recording, cfg: Config, keys: tuple[str, ...], *,
              window: Optional[tuple[float, Optional[float]]] = None,
              max_nfev: int = 40,
              progress: Optional[Callable[[int], None]] = None) -> Calibration:
    """Fit ``keys`` of ``cfg`` (the prior) to the instrument topics of ``rec``.

    Parameters
    ----------
    rec : Recording
        Needs /rig/accel and /drive/state; /rig/torque is used when present.
    cfg : Config
        Prior model: the starting point and every parameter that is not fitted.
    keys : tuple of str
        Config keys to fit (:data:`FIT_KEYS`).
    window : (float, float or None), optional
        Fit window in s from the recording start; default: the start to one second before
        the first stator contact (:func:`contact_free_end`), or the whole recording.
    max_nfev : int
        Most residual evaluations of each least-squares stage (nuisance, then all).
    progress : callable, optional
        Called with the number of Jacobians computed so far.

    Returns
    -------
    Calibration

    Raises
    ------
    ConfigError
        Unknown key or a prior that is not positive.
    CalibrationError
        Missing topics, no usable window, or the fit did not converge.
    """
    keys = tuple(keys)
    _check_keys(cfg, keys)
    notes: list[str] = []
    start, end = window if window is not None else (0.0, None)
    if window is None:
        end = contact_free_end(rec, cfg)
    full = measurement(rec, start, end)
    prob = Problem(cfg, full, keys)
    u = np.clip(prob.initial_u(), *prob.bounds())
    done, fitted_s = [0], 0.0
    for _ in range(1 if window is not None else 5):
        # continuation: the window follows the current model's first contact
        prob.meas = full
        contact = prob.first_contact_s(u) if window is None else None
        if contact is not None:
            if contact - 1.0 - full.t0_s < MIN_WINDOW_S:
                raise CalibrationError(f'the model touches the stator at {contact:.2f} s: '
                                       f'no contact-free window to fit (give --window)')
            prob.meas = full.head(contact - 1.0)
        if done[0] and abs(prob.meas.duration_s - fitted_s) < 0.5:
            break
        # the nuisance first (phase by correlation, then the initial state), then all
        u = prob.align_phase(u)
        u, _ = _fit(prob, u, max_nfev, done, progress, np.arange(len(keys), u.size))
        u, res = _fit(prob, u, max_nfev, done, progress)
        fitted_s = prob.meas.duration_s
    if res.status <= 0 or not np.all(np.isfinite(u)):
        raise CalibrationError(f'the fit did not converge in {max_nfev} iterations '
                               f'({res.message.rstrip(".")}); try a prior closer to the rig '
                               f'(--config/--set) or a shorter --window')
    prob.meas = full.head(full.t0_s + fitted_s)
    end_s = prob.meas.t0_s + prob.meas.duration_s
    if window is None and end_s < rec.window_end_s - 1.5:
        notes.append(f'fit window ends at {end_s:.1f} s, one second before the first stator '
                     f'contact (the contact makes the output error ill-posed)')
    meas = prob.meas
    r = prob.residuals(u)
    dof = max(1, r.size - u.size)
    chi2 = float(r @ r) / dof
    cov, lag = sandwich_covariance(res.jac, r, len(meas.channels), chi2)
    estimates = _estimates(prob, u, cov, keys)
    white = np.diag(covariance(res.jac, chi2))
    for i, e in enumerate(estimates):
        e.std_white = e.value * math.sqrt(white[i])
    sim = prob.simulate(u)
    offsets = prob.offsets(u)
    rms = {ch: float(np.sqrt(np.mean((y[1:] - sim[ch] - offsets[ch]) ** 2)))
           for ch, y in meas.channels.items()}
    good = {e.key: e.value for e in estimates if e.determined}
    k = len(keys)
    return Calibration(estimates, cfg.replace(**good), (meas.t0_s, meas.t0_s
                                                         + meas.duration_s),
                       rms, dict(prob.noise), chi2, prob.n_eval,
                       float(math.remainder(u[k], 2 * math.pi)),
                       float(math.sqrt(cov[k, k])), lag, notes)


def _fit(prob: Problem, u0: np.ndarray, max_nfev: int, done: list[int],
         progress: Optional[Callable[[int], None]], free: Optional[np.ndarray] = None):
    """Trust-region least squares over ``u[free]`` from ``u0``: (u, scipy result)."""
    free = np.arange(u0.size) if free is None else free
    cache: dict[bytes, np.ndarray] = {}

    def full(v: np.ndarray) -> np.ndarray:
        u = u0.copy()
        u[free] = v
        return u

    def fun(v: np.ndarray) -> np.ndarray:
        key = v.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = prob.residuals(full(v))
        return cache[key]

    def jac(v: np.ndarray) -> np.ndarray:
        done[0] += 1
        if progress:
            progress(done[0])
        return prob.jacobian(full(v), fun(v), free)

    lo, hi = prob.bounds()
    res = least_squares(fun, u0[free], jac=jac, bounds=(lo[free], hi[free]), method='trf',
                        x_scale=1.0, max_nfev=max_nfev, xtol=1e-8, ftol=1e-10)
    return full(res.x), res


def _estimates(prob: Problem, u: np.ndarray, cov: np.ndarray,
               keys: tuple[str, ...]) -> list[Estimate]:
    """Values, stds and the identifiability verdict of the fitted keys."""
    prior = prob.cfg.to_dict()
    out = []
    var = np.diag(cov)
    for i, key in enumerate(keys):
        value = float(np.exp(u[i]))
        rel = math.sqrt(var[i]) if np.isfinite(var[i]) else math.inf
        e = Estimate(key, float(prior[key]), value, value * rel)
        if not math.isfinite(rel):
            e.determined = False
            e.reason = 'the simulated outputs do not depend on it over this window'
            if key.startswith('mud.') and not prob.cfg.mud.enabled:
                e.reason += ' (mud.enabled is false)'
        elif rel > REL_STD_LIMIT:
            e.determined = False
            e.reason = (f'relative std {100 * rel:.0f} % > {100 * REL_STD_LIMIT:.0f} %: '
                        f'the recording does not excite it enough')
        out.append(e)
    for i, e in enumerate(out):
        if e.determined or not np.isfinite(var[i]):
            continue
        corr = [(abs(cov[i, j]) / math.sqrt(var[i] * var[j]), keys[j])
                for j in range(len(keys)) if j != i and np.isfinite(var[j])]
        if corr and max(corr)[0] > CORR_LIMIT:
            e.reason += f' (correlation {max(corr)[0]:.3f} with {max(corr)[1]}: only ' \
                        f'their combination is determined)'
    return out

"""The Jeffcott-rotor model as a stepping object: what the rig, the twin and ``simulate`` use.

Example
-------
>>> from drill_twin.config import Config
>>> from drill_twin.model.rotor import Model
>>> m = Model(Config(), sample_rate=1000.0)
>>> out = m.advance(1000, omega_cmd=5.236)      # one second of model time
>>> out.x.shape
(1000,)
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from drill_twin.model import _numba_kernels as K
from drill_twin.config import Config
from drill_twin.errors import DrillTwinError
from drill_twin.model.physics import COL, N_OUT, initial_state, pack_params


class ModelDivergedError(DrillTwinError):
    """The integrated state stopped being finite (step too large or unphysical parameters)."""


@dataclass(frozen=True)
class Outputs:
    """A block of output samples; every attribute is an array of length ``n`` (SI units).

    ``t_ns`` is the model time of each sample in integer nanoseconds (end of the sample).
    Attribute names are those of ``physics.OUT_NAMES`` plus ``twist`` and ``twist_rate``.
    """

    t_ns: np.ndarray
    data: np.ndarray  # (n, N_OUT)

    def __getattr__(self, name: str) -> np.ndarray:
        if name == 'twist':
            return self.data[:, COL['beta']] - self.data[:, COL['phi']]
        if name == 'twist_rate':
            return self.data[:, COL['betadot']] - self.data[:, COL['omega_d']]
        try:
            return self.data[:, COL[name]]
        except KeyError:
            raise AttributeError(name) from None

    def __len__(self) -> int:
        return self.data.shape[0]


def substeps(sample_dt: float, max_dt: float) -> tuple[int, float]:
    """Number of RK4 substeps per output sample and the step actually used (<= max_dt)."""
    n = max(1, math.ceil(sample_dt / max_dt - 1e-9))
    return n, sample_dt / n


class Model:
    """Fixed-step RK4 integration of the 3-DOF model, ``nsub`` substeps per output sample.

    Parameters
    ----------
    cfg : Config
        Model parameters; ``cfg.solver.dt`` is the largest RK4 step, in s.
    sample_rate : float
        Output sample rate, in Hz (defaults to ``cfg.sensors.rate``).
    omega0 : float
        Initial drive (and rotor) speed, in rad/s.
    prescribed : bool
        Prescribed-drive mode: ``advance``'s ``omega_cmd`` is the measured drive speed at
        the end of each sample (linear within the sample) instead of the servo command;
        the servo model (``drive.time_constant`` and limits) is bypassed.
    """

    def __init__(self, cfg: Config, sample_rate: float | None = None, omega0: float = 0.0,
                 *, prescribed: bool = False):
        self.prescribed = bool(prescribed)
        self.sample_rate = float(sample_rate or cfg.sensors.rate)
        self.sample_dt = 1.0 / self.sample_rate
        self.reconfigure(cfg)
        self.state = initial_state(cfg, omega0)
        self.t_ns = 0
        self._sample_ns = 1e9 / self.sample_rate
        self._n_samples = 0
        warm()

    def reset(self, state: np.ndarray | None = None, omega0: float = 0.0,
              angle: float = 0.0) -> None:
        """Back to t = 0 in ``state``, or the initial state with the drive at ``omega0``.

        ``omega0`` in rad/s; ``angle`` (rad) is then the drive and rotor angle.
        """
        if state is None:
            state = initial_state(self.cfg, omega0)
            state[COL['beta']] = state[COL['phi']] = angle
        self.state = np.array(state, dtype=np.float64)
        self.t_ns = 0
        self._n_samples = 0

    def reset_at_rest(self, angle: float, omega: float) -> None:
        """Rotor centred and untwisted, turning with the drive at ``angle`` (rad), ``omega``
        (rad/s); the time is kept."""
        s = np.zeros_like(self.state)
        s[COL['beta']] = s[COL['phi']] = angle
        s[COL['betadot']] = s[COL['omega_d']] = omega
        self.state = s

    def reconfigure(self, cfg: Config) -> None:
        """New parameters for the next samples; the state and the time are kept."""
        self.cfg = cfg
        self.params = pack_params(cfg, prescribed=self.prescribed)
        self.nsub, self.h = substeps(self.sample_dt, cfg.solver.dt)

    @property
    def drive_angle(self) -> float:
        """Drive angle of the current state, rad."""
        return float(self.state[COL['phi']])

    @property
    def drive_speed(self) -> float:
        """Drive speed of the current state, rad/s."""
        return float(self.state[COL['omega_d']])

    def advance(self, n: int, omega_cmd: float | np.ndarray) -> Outputs:
        """Integrate ``n`` output samples; ``omega_cmd`` is a scalar or one value per sample."""
        cmd = np.broadcast_to(np.asarray(omega_cmd, dtype=np.float64), (n,)).copy()
        out = np.empty((n, N_OUT))
        ok = K.integrate(self.state, self.params, cmd, self.h, self.nsub, out)
        idx = self._n_samples + 1 + np.arange(n)
        t_ns = np.round(idx * self._sample_ns).astype(np.int64)
        self._n_samples += n
        self.t_ns = int(round(self._n_samples * self._sample_ns))
        if not ok:
            raise ModelDivergedError(
                f'model state became non-finite before t = {self.t_ns / 1e9:.6f} s '
                f'(solver.dt = {self.cfg.solver.dt:g} s); check the parameters')
        return Outputs(t_ns, out)


@functools.cache
def warm() -> None:
    """Compile (or load from cache) every kernel before the first real-time tick."""
    p = pack_params(Config())
    s = initial_state(Config(), 1.0)
    out = np.empty((2, N_OUT))
    K.integrate(s, p, np.ones(2), 1e-4, 2, out)
    K.outputs(s, p, 1.0, out[0])

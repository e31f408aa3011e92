"""Virtual DAQ sensor models: chuck accelerometer and torque strain gauge.

Both take a block of model :class:`~drill_twin.model.rotor.Outputs` (one row per DAQ
sample) and return what the instrument would read: the true quantity, plus bias, plus
seeded white Gaussian noise, then quantised to the resolution. Same seed, same readings.
"""
from __future__ import annotations

import numpy as np

from drill_twin.config import Sensors
from drill_twin.model.rotor import Outputs

# independent noise streams per instrument, derived from one seed
_STREAM_ACCEL, _STREAM_TORQUE = 0, 1


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, stream])))


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step if step > 0 else x


def reading_variance(noise_std: float, resolution: float) -> float:
    """Variance of one reading: white noise plus uniform quantisation error (in unit^2).

    Products, not powers: a huge configured noise gives inf, never an OverflowError.
    """
    return noise_std * noise_std + resolution * resolution / 12.0


def true_acceleration(out: Outputs, frame: str = 'stator') -> np.ndarray:
    """Rotor-centre lateral acceleration, (n, 2) in m/s^2.

    ``frame='stator'``: stationary x-y axes. ``frame='chuck'``: axes fixed to the rotating
    chuck (rotated by the rotor angle beta), which is where a chuck-mounted sensor points.
    """
    a = np.column_stack([out.xddot, out.yddot])
    if frame == 'chuck':
        cb, sb = np.cos(out.beta), np.sin(out.beta)
        a = np.column_stack([cb * a[:, 0] + sb * a[:, 1], -sb * a[:, 0] + cb * a[:, 1]])
    return a


class Accelerometer:
    """Two-axis accelerometer on the rotor chuck.

    Parameters
    ----------
    cfg : Sensors
        ``accel_frame``, ``accel_noise`` (std, m/s^2), ``accel_bias`` (m/s^2),
        ``accel_resolution`` (m/s^2, 0 = none), ``seed``.
    """

    def __init__(self, cfg: Sensors):
        self.cfg = cfg
        self.frame = cfg.accel_frame
        self._rng = _rng(cfg.seed, _STREAM_ACCEL)

    @property
    def variance(self) -> float:
        """Variance of one reading, in (m/s^2)^2 (noise plus uniform quantisation error)."""
        return reading_variance(self.cfg.accel_noise, self.cfg.accel_resolution)

    def sample(self, out: Outputs) -> np.ndarray:
        """Readings for every sample of ``out``: (n, 2) in m/s^2."""
        a = true_acceleration(out, self.frame) + self.cfg.accel_bias
        if self.cfg.accel_noise > 0:
            a = a + self._rng.normal(0.0, self.cfg.accel_noise, a.shape)
        return _quantise(a, self.cfg.accel_resolution)


class StrainGauge:
    """Torque strain gauge on the shaft: K*Theta + C*Theta_dot plus noise, in N*m."""

    def __init__(self, cfg: Sensors):
        self.cfg = cfg
        self._rng = _rng(cfg.seed, _STREAM_TORQUE)

    @property
    def variance(self) -> float:
        """Variance of one reading, in (N*m)^2."""
        return reading_variance(self.cfg.torque_noise, self.cfg.torque_resolution)

    def sample(self, out: Outputs) -> np.ndarray:
        """Readings for every sample of ``out``: (n,) in N*m."""
        tq = np.asarray(out.shaft_torque, dtype=float)
        if self.cfg.torque_noise > 0:
            tq = tq + self._rng.normal(0.0, self.cfg.torque_noise, tq.shape)
        return _quantise(tq, self.cfg.torque_resolution)

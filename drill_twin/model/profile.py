"""Drive-speed profiles for offline runs: constant, steps, or a linear ramp (rad/s)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drill_twin.contract.units import RPM
from drill_twin.errors import ConfigError


@dataclass(frozen=True)
class SpeedProfile:
    """Piecewise speed command: ``kind`` 'steps' (held) or 'ramp' (linear between points).

    ``times`` in s (ascending, first 0), ``speeds`` in rad/s.
    """

    kind: str
    times: tuple[float, ...]
    speeds: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.kind not in ('steps', 'ramp'):
            raise ConfigError(f'speed profile kind {self.kind!r} is invalid: steps or ramp')
        if not self.times or len(self.times) != len(self.speeds):
            raise ConfigError('speed profile needs as many times as speeds (at least one)')
        if any(not math.isfinite(v) for v in self.times + self.speeds):
            raise ConfigError('speed profile values must be finite')
        if any(b <= a for a, b in zip(self.times, self.times[1:])) or self.times[0] < 0:
            raise ConfigError(f'speed profile times must start at >= 0 s and increase: '
                              f'{list(self.times)}')

    @classmethod
    def constant(cls, speed: float) -> 'SpeedProfile':
        return cls('steps', (0.0,), (float(speed),))

    @classmethod
    def parse_steps_rpm(cls, text: str) -> 'SpeedProfile':
        """``'0:50,20:100'`` -> 50 rpm from 0 s, 100 rpm from 20 s."""
        times, speeds = [], []
        for item in text.split(','):
            parts = item.strip().split(':')
            try:
                if len(parts) != 2:
                    raise ValueError
                times.append(float(parts[0]))
                speeds.append(float(parts[1]))
            except ValueError:
                raise ConfigError(f'--steps-rpm {text!r} is invalid: expected T:RPM,T:RPM,... '
                                  f'(for example 0:50,20:100)') from None
        if times[0] != 0.0:
            times, speeds = [0.0] + times, [0.0] + speeds
        return cls('steps', tuple(times), tuple(s * RPM for s in speeds))

    @classmethod
    def ramp_rpm(cls, start_rpm: float, end_rpm: float, duration: float) -> 'SpeedProfile':
        """Linear ramp from ``start_rpm`` at 0 s to ``end_rpm`` at ``duration``."""
        return cls('ramp', (0.0, float(duration)), (start_rpm * RPM, end_rpm * RPM))

    def at(self, t: np.ndarray | float) -> np.ndarray:
        """Commanded speed at times ``t`` (s), in rad/s."""
        t = np.asarray(t, dtype=float)
        tt, ss = np.array(self.times), np.array(self.speeds)
        if self.kind == 'ramp':
            return np.interp(t, tt, ss)
        idx = np.searchsorted(tt, t, side='right') - 1
        return ss[np.clip(idx, 0, len(ss) - 1)]

    def command_times(self, duration: float, ramp_period: float = 0.1) -> np.ndarray:
        """When a lab operator's script would publish /drive/command, in s."""
        if self.kind == 'steps':
            return np.array([t for t in self.times if t < duration])
        return np.arange(0.0, duration, ramp_period)

    @property
    def max_abs(self) -> float:
        return max(abs(s) for s in self.speeds)

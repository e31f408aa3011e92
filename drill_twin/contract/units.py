"""Units of the contract: SI everywhere, rpm only at named inputs and in reports."""
from __future__ import annotations

import math

#: rpm -> rad/s
RPM = math.pi / 30.0
#: rad/s -> rpm
RAD_S_TO_RPM = 30.0 / math.pi
#: nanoseconds per second (time is integer ns inside the package)
NS_PER_S = 1_000_000_000
#: standard gravity, m/s^2 (the input unit ``g``)
G = 9.80665
#: units accepted where data enter (DAQ import): quantity -> unit -> factor to SI.
#: The first unit of each quantity is its SI unit, the unit of the contract columns.
INPUT_UNITS: dict[str, dict[str, float]] = {
    'time': {'s': 1.0, 'ms': 1e-3, 'us': 1e-6, 'ns': 1e-9},
    'acceleration': {'m/s^2': 1.0, 'mm/s^2': 1e-3, 'g': G},
    'length': {'m': 1.0, 'mm': 1e-3, 'um': 1e-6},
    'velocity': {'m/s': 1.0, 'mm/s': 1e-3},
    'angle': {'rad': 1.0, 'deg': math.pi / 180, 'rev': 2 * math.pi},
    'angular_velocity': {'rad/s': 1.0, 'rpm': RPM, 'Hz': 2 * math.pi, 'deg/s': math.pi / 180},
    'torque': {'N*m': 1.0, 'N*mm': 1e-3},
    'force': {'N': 1.0, 'kN': 1e3},
    'dimensionless': {'-': 1.0},
}


def quantity(si_unit: str) -> str:
    """The quantity of a contract column's SI unit.

    >>> quantity('m/s^2')
    'acceleration'
    """
    for name, units in INPUT_UNITS.items():
        if next(iter(units)) == si_unit:
            return name
    raise KeyError(f'{si_unit!r} is not the SI unit of a quantity in INPUT_UNITS')

"""Units of the contract: SI everywhere, rpm only at named inputs and in reports."""
from __future__ import annotations

import math

#: rpm -> rad/s
RPM = math.pi / 30.0
#: rad/s -> rpm
RAD_S_TO_RPM = 30.0 / math.pi
#: nanoseconds per second (time is integer ns inside the package)
NS_PER_S = 1_000_000_000


def rpm_to_rad_s(rpm: float) -> float:
    """Drive speed in rpm -> rad/s.

    >>> round(rpm_to_rad_s(50.0), 4)
    5.236
    """
    return float(rpm) * RPM


def rad_s_to_rpm(omega: float) -> float:
    """Drive speed in rad/s -> rpm.

    >>> round(rad_s_to_rpm(10.471975511965976), 6)
    100.0
    """
    return float(omega) * RAD_S_TO_RPM

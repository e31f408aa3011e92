"""Time at the contract's edge: integer nanoseconds <-> ``builtin_interfaces/Time``.

Inside the package time is integer ns (as MCAP ``log_time``). A stamp is converted
only where a message is built or read, by the functions here (floor division, so a
negative time has a non-negative ``nanosec`` as rclpy requires).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from drill_twin.contract.units import NS_PER_S


def split_ns(t_ns: int) -> tuple[int, int]:
    """Integer ns -> ``(sec, nanosec)``.

    >>> split_ns(1_500_000_000), split_ns(-1)
    ((1, 500000000), (-1, 999999999))
    """
    return divmod(int(t_ns), NS_PER_S)


def join_ns(sec: int, nanosec: int) -> int:
    """``(sec, nanosec)`` -> integer ns.

    >>> join_ns(1, 500000000)
    1500000000
    """
    return int(sec) * NS_PER_S + int(nanosec)


def stamp_dict(t_ns: int) -> dict:
    """Integer ns -> a ``builtin_interfaces/Time`` as a dict (offline message dicts)."""
    sec, nanosec = split_ns(t_ns)
    return {'sec': sec, 'nanosec': nanosec}


def stamp_to_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (dict, or object with ``sec``/``nanosec``) -> ns."""
    if isinstance(stamp, Mapping):
        return join_ns(stamp['sec'], stamp['nanosec'])
    return join_ns(stamp.sec, stamp.nanosec)


def set_stamp(stamp: Any, t_ns: int) -> None:
    """Write integer ns into a ``builtin_interfaces/Time`` object in place."""
    stamp.sec, stamp.nanosec = split_ns(t_ns)


def split_ns_array(t_ns: np.ndarray) -> tuple[list[int], list[int]]:
    """int64 ns array -> (sec list, nanosec list) of Python ints (rosidl wants int)."""
    t = np.asarray(t_ns, dtype=np.int64)
    return (t // NS_PER_S).tolist(), (t % NS_PER_S).tolist()


def join_ns_array(sec: np.ndarray, nanosec: np.ndarray) -> np.ndarray:
    """Arrays of sec and nanosec -> int64 ns array."""
    return (np.asarray(sec, dtype=np.int64) * NS_PER_S
            + np.asarray(nanosec, dtype=np.int64))


def seconds_to_ns(t_s: float) -> int:
    """Seconds (float) -> integer ns, rounded to the nearest ns."""
    return int(round(float(t_s) * NS_PER_S))


def duration_dict(d_ns: int) -> dict:
    """Integer ns -> a rosbag2 QoS duration ``{sec, nsec}``."""
    sec, nsec = split_ns(d_ns)
    return {'sec': sec, 'nsec': nsec}

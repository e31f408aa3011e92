"""Shared plumbing of the drill_twin nodes: QoS profiles and time stamps.

QoS: every publisher *offers* RELIABLE / VOLATILE / KEEP_LAST. A reliable offer is
compatible with both kinds of subscriber -- the recorder asks for reliable and records
what was offered, a plotting tool may ask for best effort -- while a best-effort offer
would lock lossless consumers out. KEEP_LAST (never KEEP_ALL) keeps a slow subscriber
from blocking the real-time publishers. Depths are about half a second of data, so a
subscriber can stall that long without losing samples. Measured with
``bench/bench_nodes.py`` (2 CPUs, the whole lab composed, 7150 msg/s, a subscriber in
another process): 100 % delivered with a reliable and with a best-effort subscriber;
the reliable one costs the lab 0.26 instead of 0.19 CPU-s per s.
"""
from __future__ import annotations

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

NS_PER_S = 1_000_000_000


def reliable(depth: int) -> QoSProfile:
    """RELIABLE, VOLATILE, KEEP_LAST ``depth``."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(max(1, depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def stream_qos(rate_hz: float) -> QoSProfile:
    """Per-sample sensor streams (/rig/truth, /rig/accel, /twin/...): ~2 s of samples.

    2 s, not 0.5 s: bench/fault_injection.py saw a recorder on a loaded machine lose
    10-80 consecutive samples when DDS resends came after a 0.5 s history had moved on.
    """
    return reliable(min(10000, max(10, int(rate_hz * 2.0))))


#: /drive/state, /rig/samples, diagnostics: low-rate, ~0.5 s or more of messages
STATE_QOS = reliable(50)
#: /drive/command: a command stream; only the latest matters but none may be lost
COMMAND_QOS = reliable(1000)  # a burst of commands is queued, checked and counted, not lost


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer ns."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def set_stamp(stamp, t_ns: int) -> None:
    """Write integer ns into a builtin_interfaces/Time in place."""
    sec, nsec = divmod(int(t_ns), NS_PER_S)
    stamp.sec = sec
    stamp.nanosec = nsec


def split_stamps(t_ns: np.ndarray) -> tuple[list[int], list[int]]:
    """int64 ns array -> (sec list, nanosec list) of Python ints (rosidl wants int)."""
    t = np.asarray(t_ns, dtype=np.int64)
    return (t // NS_PER_S).tolist(), (t % NS_PER_S).tolist()


__all__ = ['COMMAND_QOS', 'STATE_QOS', 'stream_qos', 'reliable', 'stamp_ns', 'set_stamp',
           'split_stamps']

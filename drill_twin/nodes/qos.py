"""QoS of the nodes, and rclpy ``QoSProfile`` <-> :class:`drill_twin.contract.qos.QosOffer`.

Every publisher offers RELIABLE / VOLATILE / KEEP_LAST, with depths of at least half a
second of data (docs/design.md, "QoS"). The rosbag2 ``offered_qos_profiles`` YAML is
written and read only through :mod:`drill_twin.contract.qos`; this module converts the
rclpy side.
"""
from __future__ import annotations

from typing import Any, Iterable

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)

from drill_twin.contract.qos import CHOICES, QosOffer, offers_from_yaml, offers_to_yaml
from drill_twin.errors import RecordingError

_POLICIES = {'history': HistoryPolicy, 'reliability': ReliabilityPolicy,
             'durability': DurabilityPolicy, 'liveliness': LivelinessPolicy}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def reliable(depth: int) -> QoSProfile:
    """RELIABLE, VOLATILE, KEEP_LAST ``depth``."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(max(1, depth)),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def stream_qos(rate_hz: float) -> QoSProfile:
    """Per-sample sensor streams (/rig/truth, /rig/accel, /twin/...): ~2 s of samples.

    2 s: a recorder on a loaded machine needs DDS resends a 0.5 s history no longer holds.
    """
    return reliable(min(10000, max(10, int(rate_hz * 2.0))))


def recorder_queue_depth(rate_hz: float) -> int:
    """A recorder's KEEP_LAST depth for per-sample streams at ``rate_hz``: the history they
    offer (:func:`stream_qos`), at least what they offer at the shipped 1 kHz (2000, the
    recorder's default).

    A reader queue shorter than its publishers' history loses what a stall of the recorder
    leaves queued (bench_recorder ``--history``: 0.16 s of queue lost 5-9 % of 50 k msg/s
    where 1.6 s lost nothing).
    """
    return stream_qos(max(1000.0, rate_hz)).depth


#: /drive/state, /rig/samples, diagnostics: low-rate, ~0.5 s or more of messages
STATE_QOS = reliable(50)
#: /drive/command: a command stream; only the latest matters but none may be lost
COMMAND_QOS = reliable(1000)  # a burst of commands is queued, checked and counted, not lost


def _key(policy: Any, kind: str) -> str:
    key = getattr(policy, 'short_key', 'unknown')
    return key if key in CHOICES[kind] else 'unknown'


def offer_from_profile(q: QoSProfile) -> QosOffer:
    """An rclpy profile (e.g. ``TopicEndpointInfo.qos_profile``) as a :class:`QosOffer`."""
    kw: dict[str, Any] = {k: _key(getattr(q, k), k) for k in _POLICIES}
    kw.update({f'{k}_ns': int(getattr(q, k).nanoseconds) for k in _DURATIONS})
    return QosOffer(depth=int(q.depth), avoid_ros_namespace_conventions=bool(
        q.avoid_ros_namespace_conventions), **kw)


def profile_from_offer(offer: QosOffer, min_depth: int = 1) -> QoSProfile:
    """A publisher profile a subscriber to ``offer`` can match (depth >= ``min_depth``)."""
    return QoSProfile(
        reliability=(ReliabilityPolicy.BEST_EFFORT if offer.reliability == 'best_effort'
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if offer.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE),
        history=(HistoryPolicy.KEEP_ALL if offer.history == 'keep_all'
                 else HistoryPolicy.KEEP_LAST),
        depth=max(offer.depth or 1, min_depth))


def offered_qos_yaml(profiles: Iterable[QoSProfile]) -> str:
    """Offered profiles (one per publisher) as the rosbag2 ``offered_qos_profiles`` YAML."""
    return offers_to_yaml(offer_from_profile(q) for q in profiles)


def qos_from_offer(text: str, default_depth: int = 1000) -> QoSProfile:
    """A publisher QoS for replaying a channel whose ``offered_qos_profiles`` is ``text``.

    The first offered profile, at least ``default_depth`` deep (a 2x burst at 1 kHz); a
    missing or unreadable offer gives RELIABLE, VOLATILE, KEEP_LAST ``default_depth``.
    """
    try:
        offers = offers_from_yaml(text)
    except RecordingError:
        offers = []
    return profile_from_offer(offers[0], default_depth) if offers else reliable(default_depth)


def subscription_qos(profiles: list, depth: int) -> QoSProfile:
    """Subscription QoS matching the offers (rosbag2's adaptive rule, fixed depth).

    Reliable only if every publisher is reliable, transient-local only if every
    publisher is; KEEP_LAST ``depth`` messages.
    """
    is_reliable = bool(profiles) and all(
        q.reliability == ReliabilityPolicy.RELIABLE for q in profiles)
    latched = bool(profiles) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if is_reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

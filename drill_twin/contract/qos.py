"""Offered QoS as rosbag2 Jazzy stores it: the ``offered_qos_profiles`` channel metadata.

:class:`QosOffer` is a ROS-free QoS profile, written to and read from that YAML string
(a sequence of profiles, policies as lower-case strings, unset durations as
``RMW_DURATION_INFINITE``); :mod:`drill_twin.nodes.qos` converts it to rclpy's QoSProfile.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import yaml

from drill_twin.contract.stamps import duration_dict, join_ns
from drill_twin.contract.units import NS_PER_S
from drill_twin.errors import RecordingError

#: rmw's RMW_DURATION_INFINITE, in ns ({sec: 9223372036, nsec: 854775807}).
INFINITE_NS = 9223372036 * NS_PER_S + 854775807
CHOICES = {
    'history': ('keep_last', 'keep_all', 'system_default', 'unknown'),
    'reliability': ('reliable', 'best_effort', 'system_default', 'unknown', 'best_available'),
    'durability': ('volatile', 'transient_local', 'system_default', 'unknown',
                   'best_available'),
    'liveliness': ('automatic', 'manual_by_topic', 'system_default', 'unknown',
                   'best_available'),
}
# rmw enum values as some writers store them (rosbag2 before Jazzy wrote integers)
_ENUM_CODES = {
    'history': {0: 'system_default', 1: 'keep_last', 2: 'keep_all'},
    'reliability': {0: 'system_default', 1: 'reliable', 2: 'best_effort'},
    'durability': {0: 'system_default', 1: 'transient_local', 2: 'volatile'},
    'liveliness': {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic'},
}


@dataclass(frozen=True)
class QosOffer:
    """One publisher's offered QoS, in rosbag2's vocabulary (durations in ns)."""

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = 'automatic'
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for key, allowed in CHOICES.items():
            if getattr(self, key) not in allowed:
                raise RecordingError(
                    f'QoS {key}={getattr(self, key)!r} is not one of {allowed}')
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise RecordingError(f'QoS depth={self.depth!r} must be an integer >= 0')

    def to_dict(self) -> dict:
        """The profile as rosbag2 writes it (key order of rosbag2_storage's encoder)."""
        return {'history': self.history, 'depth': self.depth,
                'reliability': self.reliability, 'durability': self.durability,
                'deadline': duration_dict(self.deadline_ns),
                'lifespan': duration_dict(self.lifespan_ns),
                'liveliness': self.liveliness,
                'liveliness_lease_duration': duration_dict(self.liveliness_lease_duration_ns),
                'avoid_ros_namespace_conventions': bool(self.avoid_ros_namespace_conventions)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> 'QosOffer':
        """Read one profile dict (strings or rmw enum integers; missing keys default)."""
        kw: dict[str, Any] = {}
        for key in CHOICES:
            if key in d:
                v = d[key]
                kw[key] = (_ENUM_CODES[key].get(v, 'unknown') if isinstance(v, int)
                           and not isinstance(v, bool) else str(v).lower())
        if 'depth' in d:
            kw['depth'] = d['depth']
        for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            v = d.get(key)
            if isinstance(v, Mapping) and 'sec' in v:
                kw[key + '_ns'] = join_ns(v['sec'], v.get('nsec', v.get('nanosec', 0)))
        if 'avoid_ros_namespace_conventions' in d:
            kw['avoid_ros_namespace_conventions'] = bool(d['avoid_ros_namespace_conventions'])
        return cls(**kw)


def offers_to_yaml(offers: Iterable[QosOffer]) -> str:
    """Offered profiles -> the ``offered_qos_profiles`` YAML string.

    >>> print(offers_to_yaml([QosOffer(depth=5)]).splitlines()[:2])
    ['- history: keep_last', '  depth: 5']
    """
    return yaml.safe_dump([o.to_dict() for o in offers], sort_keys=False,
                          default_flow_style=False).rstrip('\n')


def offers_from_yaml(text: str) -> list[QosOffer]:
    """Parse an ``offered_qos_profiles`` string; raises RecordingError if it is not one."""
    try:
        parsed = yaml.safe_load(text) if text and text.strip() else []
    except yaml.YAMLError as exc:
        raise RecordingError(f'offered_qos_profiles is not valid YAML: {exc}') from None
    if parsed is None:
        parsed = []
    if not isinstance(parsed, list) or not all(isinstance(p, Mapping) for p in parsed):
        raise RecordingError(
            f'offered_qos_profiles must be a YAML sequence of profiles, got {text!r}')
    return [QosOffer.from_dict(p) for p in parsed]


def qos_profile_yaml(reliability: str = 'reliable', durability: str = 'volatile',
                     history: str = 'keep_last', depth: int = 10) -> str:
    """One offered profile as the YAML string rosbag2 Jazzy stores per channel."""
    return offers_to_yaml([QosOffer(history=history, depth=depth, reliability=reliability,
                                    durability=durability)])

"""QoS profiles as rosbag2 (jazzy) records them in a channel's ``offered_qos_profiles``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable


__all__ = ['INFINITE_DURATION', 'QosProfile', 'qos_profiles_yaml']

#: ``RMW_DURATION_INFINITE`` as rosbag2 writes it, (sec, nsec).
INFINITE_DURATION = (9223372036, 854775807)

@dataclass(frozen=True)
class QosProfile:
    """A QoS profile as rosbag2 records it (``rmw_qos_profile_t`` with policy names).

    Durations are ``(sec, nsec)``; policies are rmw's lower-case names (``keep_last``,
    ``reliable``, ``transient_local``, ``automatic``, ``unknown``, ...).
    """

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: tuple[int, int] = INFINITE_DURATION
    lifespan: tuple[int, int] = INFINITE_DURATION
    liveliness: str = 'automatic'
    liveliness_lease_duration: tuple[int, int] = INFINITE_DURATION
    avoid_ros_namespace_conventions: bool = False

    def to_dict(self) -> dict:
        """The YAML map rosbag2 writes (``Rosbag2QoS`` encode, version 9)."""
        def t(v):
            return {'sec': int(v[0]), 'nsec': int(v[1])}
        return {
            'history': self.history, 'depth': int(self.depth),
            'reliability': self.reliability, 'durability': self.durability,
            'deadline': t(self.deadline), 'lifespan': t(self.lifespan),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': t(self.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(self.avoid_ros_namespace_conventions),
        }


def qos_profiles_yaml(profiles: Iterable[QosProfile]) -> str:
    """``offered_qos_profiles`` text, laid out as yaml-cpp's ``YAML::Dump`` does."""
    items = []
    for p in profiles:
        lines = []
        for key, value in p.to_dict().items():
            if isinstance(value, dict):
                lines.append(f'{key}:')
                lines.extend(f'  {k}: {v}' for k, v in value.items())
            elif isinstance(value, bool):
                lines.append(f'{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{key}: {value}')
        items.append('- ' + '\n  '.join(lines))
    return '\n'.join(items) if items else '[]'

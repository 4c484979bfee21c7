"""Names of the live view: its derived topics (relative, like ``inv_ros.topics``) and port."""

from __future__ import annotations

from inv_ros import topics

__all__ = ['DEFAULT_PORT', 'DEFAULT_HOST', 'U_ENVELOPE', 'REGION', 'DECISIONS_TABLE',
           'VIEW_TOPICS', 'DIAGNOSTICS', 'FEEDER_BUS_VOLTAGES', 'view_topics', 'served_topics']

#: The Foxglove WebSocket port (Foxglove's own default) and the address bound by default.
DEFAULT_PORT = 8765
DEFAULT_HOST = '127.0.0.1'

U_ENVELOPE = 'view/u_envelope'          # VoltageEnvelope, one per envelope_steps truth steps
REGION = 'view/region'                  # AchievableRegion, region_rate Hz
DECISIONS_TABLE = 'view/decisions_table'   # DecisionTable, on every decision

#: Relative derived topic -> message type.
VIEW_TOPICS = {
    U_ENVELOPE: 'inv_interfaces/msg/VoltageEnvelope',
    REGION: 'inv_interfaces/msg/AchievableRegion',
    DECISIONS_TABLE: 'inv_interfaces/msg/DecisionTable',
}

#: The grid diagnostics (absolute, as ROS tools expect it), served when it exists.
DIAGNOSTICS = '/diagnostics'

#: A feeder's bus voltages (the grid node in its namespace), served with ``feeder_topic``.
FEEDER_BUS_VOLTAGES = topics.qualified(topics.FEEDER_NAMESPACE, topics.BUS_VOLTAGES)


def view_topics(namespace: str = topics.DEFAULT_NAMESPACE) -> dict:
    """Fully qualified derived topic -> type of the view of ``namespace``."""
    return {topics.qualified(namespace, n): t for n, t in VIEW_TOPICS.items()}


def served_topics(namespace: str = topics.DEFAULT_NAMESPACE) -> dict:
    """Every topic the view of ``namespace`` serves (suite topics, then derived ones)."""
    out = dict(topics.suite_topics(namespace))
    out.update(view_topics(namespace))
    return out

"""Fully qualified names of one suite in a namespace (from :mod:`inv_ros.topics`).

The nodes resolve every name relative to their namespace; this module gives
the launcher side (Suite, ``up``, ``admit``, ``node``) the resulting absolute
names: :func:`suite_names` and :func:`recorded_topics`.
"""

from __future__ import annotations

from inv_ros import topics as T

__all__ = ['FLEET_NAMESPACE', 'admission_namespace', 'suite_names', 'recorded_topics',
           'check_namespace']

#: The fleet dispatcher's namespace; also the name of the fleet's state file.
FLEET_NAMESPACE = '/fleet'


def admission_namespace(namespace: str = T.DEFAULT_NAMESPACE) -> str:
    """The namespace the admission node of the suite in ``namespace`` runs in: the suite's."""
    return check_namespace(namespace)


def check_namespace(namespace: str) -> str:
    """``namespace`` normalised to ``/a/b``; ValueError if it is not a ROS namespace."""
    if not isinstance(namespace, str):
        raise ValueError(f'namespace {namespace!r} is not a string')
    ns = '/' + namespace.strip('/')
    parts = ns[1:].split('/')
    if ns == '/' or any(not p or not (p[0].isalpha() or p[0] == '_')
                        or not all(c.isalnum() or c == '_' for c in p) for p in parts):
        raise ValueError(f'namespace {namespace!r} is not a ROS namespace like /inverter '
                         '(letters, digits, _; not starting with a digit)')
    return ns


def suite_names(namespace: str = T.DEFAULT_NAMESPACE) -> dict:
    """Relative name (see inv_ros.topics) -> fully qualified name, plus the node names
    ``sim``, ``controller``, ``admission``."""
    ns = check_namespace(namespace)
    adm = admission_namespace(ns)
    out = {n: T.qualified(ns, n) for n in T.TOPIC_TYPES}
    out[T.DECISIONS] = T.qualified(adm, T.DECISIONS)
    out[T.REQUEST_SETPOINT] = T.qualified(adm, T.REQUEST_SETPOINT)
    out.update(sim=T.qualified(ns, 'sim'), controller=T.qualified(ns, 'controller'),
               admission=T.qualified(adm, 'admission'))
    return out


def recorded_topics(namespace: str = T.DEFAULT_NAMESPACE) -> dict:
    """Fully qualified topic -> message type of every topic the suite publishes."""
    names = suite_names(namespace)
    out = {names[n]: ty for n, ty in T.TOPIC_TYPES.items()}
    # the admission node's grid-envelope state (ROS convention: absolute /diagnostics)
    out['/diagnostics'] = 'diagnostic_msgs/msg/DiagnosticArray'
    return out

"""Declarative ROS parameter specs shared by the nodes.

The specs are plain data in ``inv_core.paramspec``; :func:`declare` turns them
into declared ROS parameters with descriptors, and refuses (ValueError, one
sentence each) an override of the wrong type or out of range, and an override
of a parameter the node does not have (``-p gian:=...`` is an error, not ignored).
"""

from __future__ import annotations


__all__ = ['ParamSpec', 'declare', 'describe', 'unknown_overrides']

from inv_core.paramspec import ParamSpec, describe  # noqa: E402  (re-exported)


def unknown_overrides(node) -> list:
    """Names of parameter overrides (``-p``, params files, ``parameter_overrides``) that
    ``node`` did not declare.

    rclpy keeps the overrides in ``Node._parameter_overrides`` and has no public
    accessor; this is the one place that reads it (``tests/integration/test_faults.py``
    fails loudly if a new rclpy moves it).
    """
    overrides = getattr(node, '_parameter_overrides', None)
    if overrides is None:
        raise RuntimeError('rclpy.Node no longer has _parameter_overrides: '
                           'inv_ros.rosparam.unknown_overrides needs an update')
    return sorted(n for n in overrides if not node.has_parameter(n))


def declare(node, specs) -> dict:
    """Declare every spec on ``node`` with a descriptor; return name -> value.

    Raises
    ------
    ValueError
        An override of the wrong type or out of range (naming the parameter),
        or overrides of parameters the node does not declare.
    """
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange,
                                    ParameterDescriptor)
    out = {}
    for s in specs:
        desc = ParameterDescriptor(description=s.text(), read_only=s.read_only)
        if s.choices:
            desc.additional_constraints = 'one of: ' + ', '.join(map(str, s.choices))
        if s.min is not None and s.max is not None:
            if isinstance(s.default, bool):
                pass
            elif isinstance(s.default, int):
                desc.integer_range = [IntegerRange(from_value=int(s.min), to_value=int(s.max), step=0)]
            elif isinstance(s.default, float):
                desc.floating_point_range = [FloatingPointRange(
                    from_value=float(s.min), to_value=float(s.max), step=0.0)]
        try:
            out[s.name] = node.declare_parameter(s.name, s.default, desc).value
        except Exception as exc:  # noqa: BLE001  rclpy's exceptions: one sentence with the name
            text = ' '.join(str(exc).split())
            raise ValueError(f'parameter {s.name!r}: {text} (expected {type(s.default).__name__}'
                             + (f' in [{s.min:g}, {s.max:g}]' if s.min is not None
                                and s.max is not None else '') + ')') from None
        if s.choices and out[s.name] not in s.choices:
            raise ValueError(f'parameter {s.name!r} is {out[s.name]!r}, expected one of: '
                             + ', '.join(map(str, s.choices)))
    unknown = unknown_overrides(node)
    if unknown:
        raise ValueError(f'unknown parameter(s) for node {node.get_name()!r}: '
                         f'{", ".join(unknown)} (known: {", ".join(s.name for s in specs)})')
    return out

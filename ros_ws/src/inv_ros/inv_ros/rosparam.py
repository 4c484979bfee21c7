"""Declarative ROS parameter specs shared by the nodes.

The specs are plain data in ``inv_core.paramspec``; :func:`declare` turns them
into declared ROS parameters with descriptors.
"""

from __future__ import annotations


__all__ = ['ParamSpec', 'declare', 'describe']

from inv_core.paramspec import ParamSpec, describe  # noqa: E402  (re-exported)


def declare(node, specs) -> dict:
    """Declare every spec on ``node`` with a descriptor; return name -> value."""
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
        out[s.name] = node.declare_parameter(s.name, s.default, desc).value
    return out

"""Declarative ROS parameter specs shared by the nodes.

The specs are plain data (importable without ROS); :func:`declare` is the
only function here that touches rclpy, imported lazily, so ``inv_core`` stays
usable without a ROS installation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ['ParamSpec', 'declare', 'describe']


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: default, description with unit, range, read-only."""

    name: str
    default: Any
    description: str
    unit: str = ''
    min: float | None = None
    max: float | None = None
    read_only: bool = False
    choices: tuple = ()

    def text(self) -> str:
        parts = [self.description]
        if self.unit:
            parts.append(f'[{self.unit}]')
        if self.choices:
            parts.append('one of: ' + ', '.join(map(str, self.choices)))
        return ' '.join(parts)


def describe(specs) -> str:
    """Markdown table of the specs (for docs and --help)."""
    rows = ['| parameter | default | unit | description |', '|---|---|---|---|']
    for s in specs:
        rows.append(f'| `{s.name}` | `{s.default!r}` | {s.unit} | {s.text()} |')
    return '\n'.join(rows)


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

"""Declarative node-parameter specs (plain data, no ROS).

A :class:`ParamSpec` says a parameter's name, default, description with unit,
range and whether it is read-only; ``inv_ros.rosparam.declare`` turns specs into
declared ROS parameters with descriptors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ['ParamSpec', 'describe']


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

"""Plant parameters of the grid-connected inverter (paper Table I by default)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ['PlantParams', 'PARAM_UNITS', 'PLANT_PARAM_SPECS', 'plant_params_from']

#: Unit of each field, for parameter descriptors and messages.
PARAM_UNITS = {
    'r': 'ohm',
    'l': 'H',
    'omega': 'rad/s',
    'vg_min': 'V',
    'vg_max': 'V',
    'u_min': 'V',
    'u_max': 'V',
}


@dataclass(frozen=True)
class PlantParams:
    """Filter, grid and voltage-limit parameters.

    Parameters
    ----------
    r : float
        Filter resistance R, ohm.
    l : float
        Filter inductance L, henry.
    omega : float
        Grid angular frequency, rad/s.
    vg_min, vg_max : float
        Bounds of the grid voltage magnitude V_G, volts.
    u_min, u_max : float
        Limits of the inverter output voltage magnitude U, volts.

    Raises
    ------
    ValueError
        If a field is not a finite positive number, or a pair of bounds is not
        strictly ordered. The message names the field.
    """

    r: float = 0.12
    l: float = 0.004
    omega: float = 314.0
    vg_min: float = 105.6
    vg_max: float = 114.4
    u_min: float = 104.5
    u_max: float = 115.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(
                    f'PlantParams.{f.name} must be a number, got {value!r}')
            if not math.isfinite(value):
                raise ValueError(
                    f'PlantParams.{f.name} must be finite, got {value!r}')
            if value <= 0.0:
                raise ValueError(
                    f'PlantParams.{f.name} must be positive '
                    f'({PARAM_UNITS[f.name]}), got {value!r}')
            object.__setattr__(self, f.name, float(value))
        if not self.vg_min < self.vg_max:
            raise ValueError(
                f'PlantParams.vg_min ({self.vg_min} V) must be below '
                f'vg_max ({self.vg_max} V)')
        if not self.u_min < self.u_max:
            raise ValueError(
                f'PlantParams.u_min ({self.u_min} V) must be below '
                f'u_max ({self.u_max} V)')

    @property
    def d_min(self) -> float:
        """Lower bound of d = V_G^2, V^2."""
        return self.vg_min ** 2

    @property
    def d_max(self) -> float:
        """Upper bound of d = V_G^2, V^2."""
        return self.vg_max ** 2

    def as_dict(self) -> dict:
        """The fields as a plain dict (for YAML, messages, reports)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _plant_specs():
    from inv_core.paramspec import ParamSpec
    d = PlantParams()
    text = {
        'r': 'filter resistance R', 'l': 'filter inductance L',
        'omega': 'grid angular frequency', 'vg_min': 'lower bound of the grid voltage V_G',
        'vg_max': 'upper bound of the grid voltage V_G',
        'u_min': 'lower limit of the inverter voltage U', 'u_max': 'upper limit of the inverter voltage U',
    }
    return tuple(ParamSpec(f'plant.{name}', getattr(d, name), text[name], PARAM_UNITS[name],
                           read_only=True) for name in PARAM_UNITS)


def plant_params_from(values: dict) -> PlantParams:
    """PlantParams from a ``{'plant.r': ..., ...}`` parameter dict (ValueError if invalid)."""
    return PlantParams(**{name: values[f'plant.{name}'] for name in PARAM_UNITS})
PLANT_PARAM_SPECS = _plant_specs()

"""Plant parameters of the grid-connected inverter (paper Table I by default)."""

from __future__ import annotations

from dataclasses import dataclass, fields

from inv_core.checks import real
from inv_core.paramspec import ParamSpec

__all__ = ['PlantParams', 'PARAM_UNITS', 'PLANT_PARAM_SPECS', 'plant_params_from',
           'plausible_grid_band']

#: Range of every field (in its unit): positive, and far from the float limits so that
#: squares and ratios (``d = V_G^2``, ``R/L``, ``1.5/L``) stay finite.
PARAM_MIN, PARAM_MAX = 1e-12, 1e12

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


def plausible_grid_band(vg_min: float, vg_max: float) -> tuple[float, float]:
    """The band ``[vg_min / 2, 2 vg_max]`` (V) in which a measured V_G is a reading of the plant.

    The controller commands no measurement outside it (the law would cancel a ``d`` the
    plant does not have), so the simulator refuses a grid profile that leaves it: values
    outside ``[vg_min, vg_max]`` simulate faults, values outside this band would only stall
    the loop (lockstep, or ``timing: wait``, waits for a command that never comes).
    ValueError for bounds that are not finite real numbers.
    """
    return 0.5 * real('vg_min', vg_min, unit='V'), 2.0 * real('vg_max', vg_max, unit='V')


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
        If a field is not a real number (:mod:`inv_core.checks`: bool, complex,
        str, None, Decimal, ``10**400`` refused) in ``[PARAM_MIN, PARAM_MAX]``, or a
        pair of bounds is not strictly ordered. The message names the field. Never
        any other exception.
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
            unit = PARAM_UNITS[f.name]
            value = real(f'PlantParams.{f.name}', getattr(self, f.name), unit=unit)
            if value <= 0.0:
                raise ValueError(f'PlantParams.{f.name} must be positive ({unit}), got {value!r}')
            if not PARAM_MIN <= value <= PARAM_MAX:
                raise ValueError(f'PlantParams.{f.name} = {value!r} {unit} is out of range '
                                 f'[{PARAM_MIN:g}, {PARAM_MAX:g}]')
            object.__setattr__(self, f.name, value)
        if not self.vg_min < self.vg_max:
            raise ValueError(
                f'PlantParams.vg_min ({self.vg_min} V) must be below '
                f'vg_max ({self.vg_max} V)')
        if not self.u_min < self.u_max:
            raise ValueError(
                f'PlantParams.u_min ({self.u_min} V) must be below '
                f'u_max ({self.u_max} V)')

    @property
    def vg_plausible(self) -> tuple[float, float]:
        """:func:`plausible_grid_band` of this plant's V_G bounds, V."""
        return plausible_grid_band(self.vg_min, self.vg_max)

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
    """PlantParams from a ``{'plant.r': ..., ...}`` parameter dict (ValueError if it is
    not a dict, misses a key or a value is invalid; never any other exception)."""
    if not isinstance(values, dict):
        raise ValueError(f'plant parameters must be a dict, got {type(values).__name__}')
    missing = [f'plant.{n}' for n in PARAM_UNITS if f'plant.{n}' not in values]
    if missing:
        raise ValueError(f'plant parameters miss {", ".join(missing)}')
    return PlantParams(**{name: values[f'plant.{name}'] for name in PARAM_UNITS})
PLANT_PARAM_SPECS = _plant_specs()

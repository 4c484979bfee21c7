"""SunSpec register maps built from pysunspec2's model definitions (never by hand).

A model's points, their offsets from the model's start (the ID register is offset 0, L is 1),
sizes, types, scale-factor points, access and symbols are read from the JSON definition that
ships inside pysunspec2 (``sunspec2/models/json/model_<id>.json``, read from pysunspec2's own
directory: its ``get_model_def`` would look in the working directory first); the suite's own
vendor model (:data:`VENDOR_MODEL_ID`, the simulated device's step counter) is defined in the
same JSON format beside this module (``model_64900.json``; pysunspec2's client reads it with
``sunspec2.device.set_model_defs_path([models_dir, VENDOR_MODEL_DIR])``).

Exceptions: :class:`SunSpecError` (one line) for a model without a definition, a definition the
suite cannot lay out (repeating groups, unknown types), or a layout that is not SunSpec's.

A device layout (:func:`device_layout`) is the SunSpec map as the specification lays it out:
the marker "SunS" at the base register (40000, 0 or 50000), then each model as its ID, its
length L (registers after ID and L) and its points, ending with the end model ``0xFFFF``
(length 0).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from sunspec2 import device as _ss_device
from sunspec2 import mb as _ss_mb
from sunspec2 import mdef as _ss_mdef

__all__ = ['SunSpecError', 'PointDef', 'ModelMap', 'DeviceLayout', 'model_definition',
           'model_map', 'device_layout', 'VENDOR_MODEL_ID', 'VENDOR_MODEL_DIR', 'BASE_ADDRESSES',
           'MARKER', 'END_MODEL_ID']

#: Base registers a SunSpec client tries, in order (the specification's three).
BASE_ADDRESSES = (40000, 0, 50000)
#: "SunS" as two registers.
MARKER = (0x5375, 0x6E53)
END_MODEL_ID = _ss_mb.SUNS_END_MODEL_ID
#: The suite's vendor model: the simulated device's control step counter and its apply record.
VENDOR_MODEL_ID = 64900   # vendor range 64000-64999; not one pysunspec2 ships a definition for
#: Directory of the vendor model's JSON definition (add it to pysunspec2's model path to let
#: its client read the vendor model too).
VENDOR_MODEL_DIR = Path(__file__).resolve().parent


class SunSpecError(ValueError):
    """A SunSpec map, value or device that is not what the suite needs (one-line message)."""


@dataclass(frozen=True)
class PointDef:
    """One point of a model, as its definition states it.

    ``offset`` counts registers from the model's first register (its ID); ``sf`` is the
    name of the scale-factor point, an integer exponent fixed by the definition, or None.
    Points of a (non-repeating) group are named ``Group.Point``.
    """

    name: str
    offset: int
    size: int
    type: str
    sf: str | int | None = None
    access: str = 'R'
    mandatory: bool = False
    units: str = ''
    symbols: dict = field(default_factory=dict)

    @property
    def writable(self) -> bool:
        return self.access == 'RW'


@dataclass(frozen=True)
class ModelMap:
    """A model's points by name, in register order; ``length`` is its L."""

    model_id: int
    name: str
    length: int
    points: dict

    def point(self, name: str) -> PointDef:
        try:
            return self.points[name]
        except KeyError:
            raise SunSpecError(f'model {self.model_id} ({self.name}) has no point {name!r}') from None

    @property
    def size(self) -> int:
        """Registers of the whole model, ID and L included."""
        return self.length + 2


def model_definition(model_id: int) -> dict:
    """The JSON definition of ``model_id``: pysunspec2's (``sunspec2/models/json``), or the
    suite's vendor model."""
    if model_id == VENDOR_MODEL_ID:
        path = VENDOR_MODEL_DIR / f'model_{VENDOR_MODEL_ID}.json'
        return json.loads(path.read_text(encoding='utf-8'))
    # pysunspec2's own files, not get_model_def(): that one looks in the working directory first
    path = Path(_ss_device.models_dir) / 'json' / _ss_mdef.to_json_filename(int(model_id))
    try:
        return json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError) as exc:
        raise SunSpecError(f'no SunSpec definition of model {model_id}: {exc}') from None


def _points(group: dict, offset: int, prefix: str, out: dict) -> int:
    for p in group.get(_ss_mdef.POINTS, []):
        ptype = p[_ss_mdef.TYPE]
        info = _ss_mb.point_type_info.get(ptype)
        if info is None:
            raise SunSpecError(f'point {prefix}{p["name"]} has unknown type {ptype!r}')
        size = int(p.get(_ss_mdef.SIZE) or info.len)
        if info.len is not None and size != info.len:
            raise SunSpecError(f'point {prefix}{p["name"]}: size {size} != {info.len} of {ptype}')
        sf = p.get(_ss_mdef.SF)
        if sf is not None:
            try:
                sf = int(sf)
            except ValueError:
                sf = (prefix + sf) if prefix and sf not in out else sf
        name = prefix + p['name']
        out[name] = PointDef(name=name, offset=offset, size=size, type=ptype, sf=sf,
                             access=p.get(_ss_mdef.ACCESS, 'R'),
                             mandatory=p.get(_ss_mdef.MANDATORY) == 'M',
                             units=p.get(_ss_mdef.UNITS, '') or '',
                             symbols={s['name']: s['value'] for s in p.get(_ss_mdef.SYMBOLS, [])})
        offset += size
    for g in group.get(_ss_mdef.GROUPS, []):
        count = g.get(_ss_mdef.COUNT, 1)
        if not isinstance(count, int) or count != 1:
            raise SunSpecError(f'group {prefix}{g["name"]} repeats ({count!r}): repeating '
                               'groups are not supported')
        offset = _points(g, offset, f'{prefix}{g["name"]}.', out)
    return offset


def model_map(model_id: int, definition: dict | None = None) -> ModelMap:
    """The register map of ``model_id`` from its definition (SunSpecError if unusable)."""
    d = definition if definition is not None else model_definition(model_id)
    group = d[_ss_mdef.GROUP]
    points: dict = {}
    end = _points(group, 0, '', points)
    for name in ('ID', 'L'):
        if name not in points:
            raise SunSpecError(f'model {model_id} has no {name} point')
    if d.get(_ss_mdef.ID, model_id) != model_id:
        raise SunSpecError(f'definition of model {d.get(_ss_mdef.ID)} given for {model_id}')
    return ModelMap(model_id=int(model_id), name=str(group.get(_ss_mdef.NAME, '')),
                    length=end - 2, points=points)


@dataclass(frozen=True)
class DeviceLayout:
    """Where each model sits: ``addresses[model_id]`` is the register of its ID."""

    base: int
    models: tuple
    addresses: dict

    @property
    def end_address(self) -> int:
        """Register of the end model's ID (``0xFFFF``; its L, 0, follows)."""
        last = self.models[-1]
        return self.addresses[last.model_id] + last.size

    @property
    def size(self) -> int:
        """Registers from the base to the end model's L, inclusive."""
        return self.end_address + 2 - self.base

    def model(self, model_id: int) -> ModelMap:
        for m in self.models:
            if m.model_id == model_id:
                return m
        raise SunSpecError(f'the device has no model {model_id}')

    def address(self, model_id: int, point: str) -> int:
        """Absolute register of ``point`` of ``model_id``."""
        return self.addresses[model_id] + self.model(model_id).point(point).offset


def device_layout(model_ids, base: int = 40000) -> DeviceLayout:
    """The SunSpec map of a device with these models, in this order, from ``base``."""
    if base not in BASE_ADDRESSES:
        raise SunSpecError(f'base register {base} is not one of {BASE_ADDRESSES}')
    models = tuple(model_map(int(m)) for m in model_ids)
    if not models or models[0].model_id != 1:
        raise SunSpecError('the first model of a SunSpec device is model 1 (common)')
    addresses = {}
    addr = base + 2
    for m in models:
        if m.model_id in addresses:
            raise SunSpecError(f'model {m.model_id} appears twice')
        addresses[m.model_id] = addr
        addr += m.size
    if addr + 2 > 0x10000:
        raise SunSpecError(f'the map does not fit below register 65536 from base {base}')
    return DeviceLayout(base=base, models=models, addresses=addresses)

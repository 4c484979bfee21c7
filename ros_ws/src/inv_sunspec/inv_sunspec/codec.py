"""Point values <-> registers, scale factors and "not implemented" sentinels.

The bytes of every type and its sentinel are pysunspec2's (:data:`sunspec2.mb.point_type_info`,
:func:`sunspec2.mb.create_unimpl_value`); this module adds the scale factor (value =
raw * 10^sf), the quantisation of a setpoint to the integer that is written (certify that one,
not the requested value), and :class:`ModelValues`, the registers of one model read at once.
"""

from __future__ import annotations

import math
import struct

from sunspec2 import mb as _ss_mb

from inv_sunspec.models import ModelMap, PointDef, SunSpecError

__all__ = ['regs_to_bytes', 'bytes_to_regs', 'decode_raw', 'encode_raw', 'unimplemented',
           'is_implemented', 'int_range', 'quantise', 'scaled', 'ModelValues', 'SF_MIN', 'SF_MAX']

#: Scale factors SunSpec allows (``sunssf``: -10 ... 10).
SF_MIN, SF_MAX = -10, 10

_INT_RANGES = {
    'int16': (-(1 << 15), (1 << 15) - 1), 'uint16': (0, (1 << 16) - 1),
    'int32': (-(1 << 31), (1 << 31) - 1), 'uint32': (0, (1 << 32) - 1),
    'int64': (-(1 << 63), (1 << 63) - 1), 'uint64': (0, (1 << 64) - 1),
    'enum16': (0, (1 << 16) - 1), 'bitfield16': (0, (1 << 16) - 1), 'count': (0, (1 << 16) - 1),
    'acc16': (0, (1 << 16) - 1), 'enum32': (0, (1 << 32) - 1), 'bitfield32': (0, (1 << 32) - 1),
    'acc32': (0, (1 << 32) - 1), 'acc64': (0, (1 << 64) - 1), 'sunssf': (SF_MIN, SF_MAX),
    'pad': (0, (1 << 16) - 1),
}


def regs_to_bytes(regs) -> bytes:
    return struct.pack(f'>{len(regs)}H', *regs)


def bytes_to_regs(data: bytes) -> list:
    return list(struct.unpack(f'>{len(data) // 2}H', data))


def _info(point: PointDef):
    return _ss_mb.point_type_info[point.type]


def unimplemented(point: PointDef) -> list:
    """The registers of ``point``'s "not implemented" value."""
    return bytes_to_regs(_ss_mb.create_unimpl_value(point.type, point.size * 2))


def decode_raw(point: PointDef, regs):
    """The raw value of ``point`` from its registers, or None if "not implemented"."""
    if len(regs) != point.size:
        raise SunSpecError(f'{point.name}: {len(regs)} registers, its size is {point.size}')
    data = regs_to_bytes(regs)
    value = _info(point).data_to(data)
    if point.type == 'pad':
        return value
    if point.type == 'string':
        return value if data[:1] != b'\0' else None
    return None if data == _ss_mb.create_unimpl_value(point.type, point.size * 2) else value


def encode_raw(point: PointDef, value) -> list:
    """The registers of raw ``value`` (None: "not implemented"); SunSpecError if it does not
    fit the type or is the type's sentinel."""
    if value is None:
        return unimplemented(point)
    rng = int_range(point)
    if rng is not None:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SunSpecError(f'{point.name} ({point.type}) takes an integer, got {value!r}')
        if not rng[0] <= value <= rng[1]:
            raise SunSpecError(f'{point.name} = {value} is outside {point.type} '
                               f'[{rng[0]}, {rng[1]}]')
    data = _info(point).to_data(value, point.size * 2)
    if point.type != 'pad' and data == _ss_mb.create_unimpl_value(point.type, point.size * 2):
        raise SunSpecError(f'{point.name} = {value!r} is the "not implemented" value of '
                           f'{point.type}')
    if len(data) != point.size * 2:
        raise SunSpecError(f'{point.name}: {len(data)} bytes for {point.size} registers')
    return bytes_to_regs(data)


def is_implemented(point: PointDef, regs) -> bool:
    return decode_raw(point, regs) is not None


def int_range(point: PointDef) -> tuple | None:
    """``(lo, hi)`` of the integers ``point`` holds, its sentinel excluded (None: not an
    integer type)."""
    rng = _INT_RANGES.get(point.type)
    if rng is None or point.type == 'sunssf':
        return rng
    lo, hi = rng
    sentinel = _ss_mb.unimpl_value.get(point.type)
    if sentinel == lo:
        lo += 1
    elif sentinel == hi:
        hi -= 1
    return lo, hi


def scaled(raw: int, sf: int) -> float:
    """``raw * 10^sf``."""
    return float(raw) * 10.0 ** int(sf)


def quantise(point: PointDef, value: float, sf: int) -> int:
    """The raw integer that best represents ``value`` with scale factor ``sf`` (round half to
    even); SunSpecError if ``value`` is not finite or does not fit ``point``'s type."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SunSpecError(f'{point.name}: {value!r} is not a finite number')
    if isinstance(sf, bool) or not isinstance(sf, int) or not SF_MIN <= sf <= SF_MAX:
        raise SunSpecError(f'{point.name}: scale factor {sf!r} is not an integer in '
                           f'[{SF_MIN}, {SF_MAX}]')
    rng = int_range(point)
    if rng is None:
        raise SunSpecError(f'{point.name} ({point.type}) is not an integer point')
    raw = value / 10.0 ** sf
    if not rng[0] - 0.5 <= raw <= rng[1] + 0.5:
        raise SunSpecError(f'{point.name} = {value:g} {point.units} does not fit {point.type} with '
                           f'scale factor {sf} (range {scaled(rng[0], sf):g} ... '
                           f'{scaled(rng[1], sf):g})')
    q = int(round(raw))
    if not rng[0] <= q <= rng[1]:
        raise SunSpecError(f'{point.name} = {value:g} {point.units} does not fit {point.type} with '
                           f'scale factor {sf}')
    return q


class ModelValues:
    """The registers of one model (from its ID on) as read, with point access.

    ``regs`` may be shorter than the model: points beyond it are absent (SunSpecError).
    """

    __slots__ = ('model', 'regs')

    def __init__(self, model: ModelMap, regs) -> None:
        self.model = model
        self.regs = list(regs)

    def regs_of(self, name: str) -> list:
        p = self.model.point(name)
        if p.offset + p.size > len(self.regs):
            raise SunSpecError(f'point {name} of model {self.model.model_id} was not read')
        return self.regs[p.offset:p.offset + p.size]

    def raw(self, name: str):
        """Raw value of ``name`` (None: not implemented)."""
        return decode_raw(self.model.point(name), self.regs_of(name))

    def sf(self, name: str) -> int | None:
        """The scale factor of point ``name`` (None: the point has none; SunSpecError if its
        scale-factor point is not implemented or out of range)."""
        p = self.model.point(name)
        if p.sf is None:
            return None
        if isinstance(p.sf, int):
            return p.sf
        v = self.raw(p.sf)
        if v is None:
            raise SunSpecError(f'{p.sf} (scale factor of {name}) is not implemented')
        if not SF_MIN <= v <= SF_MAX:
            raise SunSpecError(f'{p.sf} = {v} (scale factor of {name}) is outside '
                               f'[{SF_MIN}, {SF_MAX}]')
        return int(v)

    def value(self, name: str) -> float | None:
        """The value of ``name`` in its units (raw * 10^sf); None if not implemented."""
        raw = self.raw(name)
        if raw is None:
            return None
        sf = self.sf(name)
        return float(raw) if sf is None else scaled(raw, sf)

    def required(self, name: str) -> float:
        """As :meth:`value`, SunSpecError naming the point if it is not implemented."""
        v = self.value(name)
        if v is None:
            raise SunSpecError(f'model {self.model.model_id} point {name} is not implemented')
        return v

"""Canonical byte encoding of signed fields (the bytes an Ed25519 signature covers).

One encoder, used by the signer and the verifier alike, so that both sides
compute the same bytes from the same fields. The layout of each signed
message is in ``docs/security.md``; the primitives are:

=========  ==========================================================================
``u8``     one byte (0..255); booleans are exactly 0x00 or 0x01
``u16``    ``struct`` ``'>H'``: unsigned 16-bit, big-endian
``u32``    ``'>I'``: unsigned 32-bit, big-endian
``u64``    ``'>Q'``: unsigned 64-bit, big-endian
``i64``    ``'>q'``: signed 64-bit two's complement, big-endian
``f64``    ``'>d'``: IEEE-754 binary64, big-endian, the exact bits (so -0.0 and 0.0
           differ, as they do on the wire); NaN is refused (it has many encodings)
``str``    ``u32`` byte length, then the UTF-8 bytes (no terminator)
``bytes``  ``u32`` length, then the bytes
``f64[]``  ``u32`` count, then each ``f64``
=========  ==========================================================================

A message starts with its domain tag (ASCII, ending in one NUL byte, no NUL
inside) and a ``u16`` layout version, so a signature over one kind of message
can never be taken for another kind, nor for another version.
"""

from __future__ import annotations

import math
import struct

__all__ = ['EncodingError', 'Encoder', 'as_bytes']

_U16 = struct.Struct('>H')
_U32 = struct.Struct('>I')
_U64 = struct.Struct('>Q')
_I64 = struct.Struct('>q')
_F64 = struct.Struct('>d')


class EncodingError(ValueError):
    """A field cannot be encoded (wrong type, out of range, NaN); the message names it."""


def as_bytes(value, name: str = 'value') -> bytes:
    """``bytes`` of a message's byte-array field (bytes, bytearray, memoryview,
    ``array.array('B')``, a list of ints 0..255 or of 1-byte ``bytes``: rclpy's forms).

    Raises
    ------
    EncodingError
        For anything else (a str, out-of-range ints...).
    """
    if isinstance(value, bytes):
        return value
    if isinstance(value, str) or value is None:
        raise EncodingError(f'{name} must be bytes, got {type(value).__name__}')
    try:
        return bytes(memoryview(value).cast('B'))
    except (TypeError, ValueError):
        pass
    try:
        items = list(value)
    except TypeError:
        raise EncodingError(f'{name} must be bytes, got {type(value).__name__}') from None
    if all(isinstance(v, bytes) and len(v) == 1 for v in items):
        return b''.join(items)
    try:
        return bytes(items)
    except (TypeError, ValueError):
        raise EncodingError(f'{name} must be bytes (ints 0..255), got {items[:4]!r}...') from None


def _int(name: str, value, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        # numpy integers are accepted through their __index__
        try:
            value = value.__index__()
        except (AttributeError, TypeError):
            raise EncodingError(f'{name} must be an integer, got {value!r}') from None
        if isinstance(value, bool):
            raise EncodingError(f'{name} must be an integer, got {value!r}')
    if not lo <= value <= hi:
        raise EncodingError(f'{name} = {value} is out of range [{lo}, {hi}]')
    return value


class Encoder:
    """Append-only builder of the canonical bytes of one message.

    Parameters
    ----------
    tag : bytes
        Domain tag, ASCII without NUL; a NUL is appended.
    version : int
        Layout version (u16).
    """

    __slots__ = ('_parts',)

    def __init__(self, tag: bytes, version: int) -> None:
        if not isinstance(tag, bytes) or b'\0' in tag or not tag:
            raise EncodingError(f'domain tag must be non-empty bytes without NUL, got {tag!r}')
        self._parts = [tag, b'\0', _U16.pack(_int('version', version, 0, 0xFFFF))]

    def bool(self, name: str, value) -> 'Encoder':
        if not isinstance(value, bool):
            try:                                   # numpy.bool_
                import numpy as np
                if isinstance(value, np.bool_):
                    value = bool(value)
            except ImportError:                    # pragma: no cover
                pass
        if not isinstance(value, bool):
            raise EncodingError(f'{name} must be a boolean, got {value!r}')
        self._parts.append(b'\x01' if value else b'\x00')
        return self

    def u8(self, name: str, value) -> 'Encoder':
        self._parts.append(bytes((_int(name, value, 0, 0xFF),)))
        return self

    def u32(self, name: str, value) -> 'Encoder':
        self._parts.append(_U32.pack(_int(name, value, 0, 2**32 - 1)))
        return self

    def u64(self, name: str, value) -> 'Encoder':
        self._parts.append(_U64.pack(_int(name, value, 0, 2**64 - 1)))
        return self

    def i64(self, name: str, value) -> 'Encoder':
        self._parts.append(_I64.pack(_int(name, value, -2**63, 2**63 - 1)))
        return self

    def f64(self, name: str, value) -> 'Encoder':
        if isinstance(value, (bool, str, bytes, bytearray)):
            raise EncodingError(f'{name} must be a number, got {value!r}')
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise EncodingError(f'{name} must be a number, got {value!r}') from None
        if math.isnan(v):
            raise EncodingError(f'{name} is NaN (refused: it has no single encoding)')
        self._parts.append(_F64.pack(v))
        return self

    def f64s(self, name: str, values) -> 'Encoder':
        try:
            vals = list(values)
        except TypeError:
            raise EncodingError(f'{name} must be a sequence of numbers, got {values!r}') from None
        self._parts.append(_U32.pack(_int(f'len({name})', len(vals), 0, 2**32 - 1)))
        for i, v in enumerate(vals):
            self.f64(f'{name}[{i}]', v)
        return self

    def str(self, name: str, value) -> 'Encoder':
        if not isinstance(value, str):
            raise EncodingError(f'{name} must be a string, got {type(value).__name__}')
        try:
            b = value.encode('utf-8')
        except UnicodeEncodeError:
            raise EncodingError(f'{name} is not valid Unicode text (lone surrogate)') from None
        self._parts.append(_U32.pack(_int(f'len({name})', len(b), 0, 2**32 - 1)))
        self._parts.append(b)
        return self

    def bytes(self, name: str, value) -> 'Encoder':
        b = as_bytes(value, name)
        self._parts.append(_U32.pack(_int(f'len({name})', len(b), 0, 2**32 - 1)))
        self._parts.append(b)
        return self

    def result(self) -> bytes:
        """The encoded message."""
        return b''.join(self._parts)

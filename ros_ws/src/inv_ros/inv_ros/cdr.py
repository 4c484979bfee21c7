"""Wire format (CDR, little endian) of the three per-step messages, with ``struct``.

At 10k+ steps/s rclpy's own (de)serialisation of a Python message costs more
than the whole control step, so the nodes publish and take these three types
as raw CDR bytes encoded here: ``inv_interfaces/msg/Measurement``,
``Command`` and ``VoltageTruth``, each ``std_msgs/Header`` then fixed fields
(then one trailing string). The layouts must follow the .msg files; the tests
check every codec against ``rclpy.serialization`` both ways (same length, each
decodes the other's bytes to the same message; rclpy leaves padding bytes
uninitialised, we write zeros), so a .msg change not mirrored here fails them. No ROS import here.

CDR rules used: a 4-byte encapsulation header (``00 01 00 00``: CDR, little
endian), then each primitive aligned to its size relative to the end of that
header; a string is a uint32 length counting the NUL, the bytes, the NUL.
"""

from __future__ import annotations

import struct

__all__ = ['MessageCodec', 'MEASUREMENT', 'COMMAND', 'VOLTAGE_TRUTH']

_ENCAPSULATION = b'\x00\x01\x00\x00'
_STAMP = struct.Struct('<iII')          # sec, nanosec, frame_id length
_U32 = struct.Struct('<I')


def _pad(offset: int, size: int) -> int:
    return (-offset) % size


class MessageCodec:
    """A header-stamped message with fixed fields and at most one trailing string.

    Parameters
    ----------
    fields : sequence of (name, struct code)
        The fields after ``header``, in .msg order (codes ``?``, ``I``, ``Q``, ``d``).
    trailing_string : str or None
        Name of a last string field, if any.
    """

    def __init__(self, type_name: str, fields, trailing_string: str | None = None) -> None:
        self.type_name = type_name
        self.names = tuple(n for n, _ in fields)
        self.trailing_string = trailing_string
        # body layouts for each possible start offset mod 8 (the frame_id length varies)
        self._bodies = {}
        for start in range(8):
            fmt, off = '<', start
            for _, code in fields:
                size = struct.calcsize(code)
                p = _pad(off, size)
                fmt += 'x' * p + code
                off += p + size
            self._bodies[start] = struct.Struct(fmt)

    def encode(self, stamp_ns: int, frame_id: bytes, values, trailing: str = '') -> bytes:
        """CDR bytes of the message; ``values`` in the order of ``fields``."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        head = _STAMP.pack(sec, nsec, len(frame_id) + 1) + frame_id + b'\x00'
        body = self._bodies[len(head) % 8].pack(*values)
        out = _ENCAPSULATION + head + body
        if self.trailing_string is not None:
            off = len(head) + len(body)
            raw = trailing.encode()
            out += b'\x00' * _pad(off, 4) + _U32.pack(len(raw) + 1) + raw + b'\x00'
        return out

    def decode(self, data: bytes):
        """``(stamp_ns, frame_id, values, trailing)`` from CDR bytes (ValueError if malformed)."""
        try:
            if data[1] != 1:
                raise ValueError('only little-endian CDR is decoded here')
            sec, nsec, flen = _STAMP.unpack_from(data, 4)
            off = 12 + flen                       # offset in the payload after the header
            frame_id = bytes(data[16:16 + flen - 1])
            body = self._bodies[off % 8]
            values = body.unpack_from(data, 4 + off)
            trailing = ''
            if self.trailing_string is not None:
                o = off + body.size
                o += _pad(o, 4)
                (n,) = _U32.unpack_from(data, 4 + o)
                trailing = bytes(data[8 + o:8 + o + n - 1]).decode()
        except (struct.error, IndexError, UnicodeDecodeError) as exc:
            raise ValueError(f'malformed {self.type_name} CDR: {exc}') from None
        return sec * 1_000_000_000 + nsec, frame_id, values, trailing


MEASUREMENT = MessageCodec('inv_interfaces/msg/Measurement', (
    ('step', 'Q'), ('run_id', 'I'), ('ts', 'd'), ('p', 'd'), ('q', 'd'), ('vg', 'd'),
    ('v_alpha', 'd'), ('v_beta', 'd'), ('theta', 'd')))

COMMAND = MessageCodec('inv_interfaces/msg/Command', (
    ('step', 'Q'), ('run_id', 'I'), ('u_p', 'd'), ('u_q', 'd'), ('u_alpha', 'd'),
    ('u_beta', 'd'), ('u_mag', 'd'), ('p_ref', 'd'), ('q_ref', 'd')),
    trailing_string='certificate_id')

VOLTAGE_TRUTH = MessageCodec('inv_interfaces/msg/VoltageTruth', (
    ('step', 'Q'), ('run_id', 'I'), ('vg', 'd'), ('u_mag', 'd'), ('u_min', 'd'),
    ('u_max', 'd'), ('violation', '?'), ('violation_count', 'Q')),
    trailing_string='certificate_id')

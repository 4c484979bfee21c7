"""Test helper: sign a Setpoint message as an admission node would (docs/security.md §5).

The fields are read from the message by the Setpoint table of :mod:`inv_auth.signed`
(the one converter the controller uses too) and signed with any key, not through the
admission's authorization, so a test can hand the controller setpoints that are
authentic but carry a bad certificate: the re-verification must refuse them.
"""

from __future__ import annotations

import time

from inv_auth.signed import SetpointFields, read_fields, sign, write_signature

_last = [0]


def next_sequence() -> int:
    """Strictly growing, above any admission's time-based sequence so far."""
    _last[0] = max(_last[0] + 1, time.time_ns())
    return _last[0]


def sign_setpoint_msg(msg, key, namespace: str = '/inverter', *, sequence=None, stamp_ns=None):
    """Sign ``msg`` (a Setpoint, filled) in place with the private ``key``; ``msg``."""
    f = read_fields(SetpointFields, msg, namespace=namespace,
                    sequence=next_sequence() if sequence is None else sequence,
                    stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns)
    return write_signature(msg, sign(key, f))

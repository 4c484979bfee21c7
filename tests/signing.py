"""Test helper: sign a Setpoint message as an admission node would (docs/security.md §5).

Built here from the message fields and :func:`inv_auth.setpoint_auth.sign_setpoint`
(not through the nodes' glue), so a test can hand the controller setpoints that
are authentic but carry a bad certificate: the re-verification must refuse them.
"""

from __future__ import annotations

import time

from inv_auth.keys import key_id
from inv_auth.setpoint_auth import SetpointFields, sign_setpoint

_last = [0]


def next_sequence() -> int:
    """Strictly growing, above any admission's time-based sequence so far."""
    _last[0] = max(_last[0] + 1, time.time_ns())
    return _last[0]


def sign_setpoint_msg(msg, key, namespace: str = '/inverter', *, sequence=None, stamp_ns=None):
    """Sign ``msg`` (a Setpoint, filled) in place with the private ``key``; ``msg``."""
    c = msg.certificate
    segs = tuple((int(s.start_step), float(s.p_ref), float(s.q_ref)) for s in msg.segments)
    f = SetpointFields(
        namespace=namespace, pairing_token=msg.pairing_token, certificate_id=c.id,
        admitted=c.admitted, run_id=msg.run_id, start_step=msg.start_step,
        segments=segs or ((0, float(c.x_ref[0]), float(c.x_ref[1])),), plan=bool(segs),
        gain=tuple(c.gain), ts=c.ts,
        params=(c.params.r, c.params.l, c.params.omega, c.params.vg_min, c.params.vg_max,
                c.params.u_min, c.params.u_max),
        request_key_id=msg.request_key_id, request_nonce=bytes(msg.request_nonce),
        sequence=next_sequence() if sequence is None else sequence,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns)
    s = sign_setpoint(key, f)
    msg.target_namespace = namespace
    msg.sequence = s.fields.sequence
    msg.stamp_ns = s.fields.stamp_ns
    msg.key_id = key_id(key)
    msg.signature = bytes(s.signature)
    return msg

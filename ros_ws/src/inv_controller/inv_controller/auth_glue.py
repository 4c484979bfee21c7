"""Setpoint signature check for the controller node (docs/security.md §9).

The controller applies only setpoints signed by the admission key it is
configured with (a path: :data:`AUTH_SPECS`), for its namespace and pairing
token, newer than the last one it accepted and not later than a maximum
lateness. The :class:`~inv_controller.controller.SetpointOrder` it then
re-verifies is built from the **verified** fields (:func:`order_from_fields`),
never from the message again.
"""

from __future__ import annotations

import math
import time

from inv_core import ParamSpec, PlantParams

from inv_auth.keys import KeyPaths
from inv_auth.node_auth import ControllerAuth
from inv_auth.request_auth import MALFORMED, Refusal
from inv_auth.setpoint_auth import PARAM_ORDER, SetpointFields

from inv_controller.controller import SetpointOrder

__all__ = ['AUTH_SPECS', 'make_auth', 'fields_from_msg', 'check_setpoint', 'order_from_fields']

AUTH_SPECS = (
    ParamSpec('keys_dir', '', 'key directory (a path, never key material; "" = $INV_KEYS_DIR, '
              'else ~/.config/inv-suite/keys)', read_only=True),
    ParamSpec('admission_public_key_file', '', 'the one admission public key whose signed '
              'setpoints are applied ("" = $INV_ADMISSION_PUB, else KEYS_DIR/admission.pub)',
              read_only=True),
    ParamSpec('setpoint_max_lateness', 1.0, 'a setpoint signed longer ago than this is refused '
              '(expired)', 's', 1e-3, 3600.0, read_only=True),
    ParamSpec('setpoint_state_file', '', 'file keeping the last accepted sequence across a '
              'restart ("" = none: setpoints signed before the start are refused anyway)',
              read_only=True),
)


def make_auth(v: dict, *, namespace: str, pairing_token: str) -> ControllerAuth:
    """The node's ControllerAuth from its declared parameter values ``v`` (raises KeyFileError
    with one line when the admission public key is missing)."""
    paths = KeyPaths.resolve(v['keys_dir'] or None,
                             admission_pub=v['admission_public_key_file'] or None)
    return ControllerAuth(paths, namespace=namespace, pairing_token=pairing_token,
                          max_lateness_s=float(v['setpoint_max_lateness']),
                          state_path=v['setpoint_state_file'] or None)


def fields_from_msg(msg) -> SetpointFields:
    """The signed fields of a Setpoint message (segments: ``msg.segments``, or ``(0, x_ref)``).

    Raises TypeError/ValueError/IndexError on a malformed message (refused by the caller).
    """
    c = msg.certificate
    segs = tuple((int(s.start_step), float(s.p_ref), float(s.q_ref)) for s in msg.segments)
    plan = bool(segs)
    if not segs:
        x = tuple(c.x_ref)
        segs = ((0, float(x[0]), float(x[1])),)
    params = tuple(float(getattr(c.params, n)) for n in PARAM_ORDER)
    return SetpointFields(namespace=str(msg.target_namespace), pairing_token=str(msg.pairing_token),
                          certificate_id=str(c.id), admitted=bool(c.admitted),
                          run_id=int(msg.run_id), start_step=int(msg.start_step), segments=segs,
                          gain=tuple(float(g) for g in c.gain), ts=float(c.ts), params=params,
                          plan=plan, request_key_id=str(msg.request_key_id),
                          request_nonce=bytes(msg.request_nonce), sequence=int(msg.sequence),
                          stamp_ns=int(msg.stamp_ns))


def check_setpoint(auth: ControllerAuth, msg) -> tuple:
    """``(fields, None)`` if ``msg`` is authentic, fresh and new, else ``(None, Refusal)``.

    Never raises.
    """
    try:
        f = fields_from_msg(msg)
    except (TypeError, ValueError, IndexError, OverflowError) as exc:
        return None, Refusal(MALFORMED, f'setpoint cannot be checked: {exc}')
    refusal = auth.check_setpoint(f, str(msg.key_id), bytes(msg.signature), time.time_ns())
    return (None, refusal) if refusal is not None else (f, None)


def order_from_fields(f: SetpointFields) -> SetpointOrder:
    """The order to re-verify, from verified fields: the reference in force at the end (the
    last segment's, which the certificate admits), a plan's segments, start step, run,
    certificate id, gain, ts, plant parameters and pairing token exactly as signed."""
    _step, p, q = f.segments[-1]
    vals = dict(zip(PARAM_ORDER, f.params))
    try:
        params = PlantParams(**vals) if all(math.isfinite(x) for x in f.params) else None
    except (TypeError, ValueError):
        params = None
    return SetpointOrder(p_ref=float(p), q_ref=float(q), start_step=int(f.start_step),
                         run_id=int(f.run_id), certificate_id=str(f.certificate_id),
                         admitted=bool(f.admitted), gain=tuple(f.gain), ts=float(f.ts),
                         params=params, pairing_token=str(f.pairing_token),
                         segments=(tuple((int(s), (float(sp), float(sq)))
                                         for s, sp, sq in f.segments) if f.plan else ()))

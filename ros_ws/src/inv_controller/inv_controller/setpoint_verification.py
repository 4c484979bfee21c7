"""The controller node's check of a setpoint's signature (docs/security.md §9).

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
from inv_auth.signed import PARAM_ORDER, SetpointFields, read_fields
from inv_auth.verifiers import MALFORMED, Refusal

from inv_controller.controller import SetpointOrder

__all__ = ['AUTH_SPECS', 'make_auth', 'check_setpoint', 'order_from_fields']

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


def check_setpoint(auth: ControllerAuth, msg) -> tuple:
    """``(fields, None)`` if ``msg`` is authentic, fresh and new, else ``(None, Refusal)``.

    The fields are read from the Setpoint by the table of :mod:`inv_auth.signed`
    (segments: ``msg.segments``, or one ``(0, x_ref)``). Never raises.
    """
    try:
        f = read_fields(SetpointFields, msg)
    except (TypeError, ValueError, IndexError, OverflowError, AttributeError) as exc:
        return None, Refusal(MALFORMED, f'setpoint cannot be checked: {exc}')
    refusal = auth.check_setpoint(f, str(msg.key_id), bytes(msg.signature), time.time_ns())
    return (None, refusal) if refusal is not None else (f, None)


def order_from_fields(f: SetpointFields) -> SetpointOrder:
    """The order to re-verify, from verified fields: the reference in force at the end (the
    last segment's, which the certificate admits), a plan's segments, start step, run,
    certificate id, gain, ts, plant parameters and pairing token exactly as signed."""
    _step, (p, q) = f.segments[-1]
    vals = dict(zip(PARAM_ORDER, f.params))
    try:
        params = PlantParams(**vals) if all(math.isfinite(x) for x in f.params) else None
    except (TypeError, ValueError):
        params = None
    return SetpointOrder(p_ref=float(p), q_ref=float(q), start_step=int(f.start_step),
                         run_id=int(f.run_id), certificate_id=str(f.certificate_id),
                         admitted=bool(f.admitted), gain=tuple(f.gain), ts=float(f.ts),
                         params=params, pairing_token=str(f.pairing_token),
                         segments=f.segments if f.plan else ())

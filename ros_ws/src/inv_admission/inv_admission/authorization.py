"""The admission node's authorization: who may ask, and its signature on what it publishes.

Between :class:`inv_auth.node_auth.AdmissionAuth` and the node's messages
(docs/security.md §9): the node's path/policy parameters (:data:`AUTH_SPECS`, all
read-only: they decide who is trusted), the check of a signed request or reservation
(its fields read from the message by the table of :mod:`inv_auth.signed`), the
Decision's copy of the signature and the verdict, and the Setpoint's signature.
"""

from __future__ import annotations

import math
import time

from inv_core import ParamSpec

from inv_auth.keys import KeyPaths
from inv_auth.node_auth import AdmissionAuth
from inv_auth.sequence import SequenceCounter
from inv_auth.signed import (RequestFields, ReservationFields, SetpointFields, param_values,
                             read_fields, write_signature)
from inv_auth.verifiers import MALFORMED, Refusal
from inv_auth.wire import EncodingError

__all__ = ['AUTH_SPECS', 'make_auth', 'check_request', 'record_request', 'sign_into',
           'check_reservation', 'record_reservation']

#: How far ahead the setpoint sequence file reserves (ns of clock): one fsync per hour.
SEQUENCE_RESERVE_NS = 3600 * 10**9

AUTH_SPECS = (
    ParamSpec('keys_dir', '', 'key directory (a path, never key material; "" = $INV_KEYS_DIR, '
              'else ~/.config/inv-suite/keys)', read_only=True),
    ParamSpec('trusted_keys_dir', '', 'directory of trusted requester public keys NAME.pub '
              '("" = $INV_TRUSTED_DIR, else KEYS_DIR/trusted)', read_only=True),
    ParamSpec('signing_key_file', '', 'admission private key that signs every setpoint '
              '("" = $INV_ADMISSION_KEY, else KEYS_DIR/admission.key)', read_only=True),
    ParamSpec('nonce_store_file', '', 'file of seen request nonces, survives a restart '
              '("" = KEYS_DIR/state/<namespace>.nonces)', read_only=True),
    ParamSpec('request_window', 10.0, 'a signed request older than this is refused (expired)',
              's', 0.1, 3600.0, read_only=True),
    ParamSpec('max_clock_skew', 2.0, 'a signed request stamped further in the future is '
              'refused', 's', 0.0, 60.0, read_only=True),
    ParamSpec('require_signed_dry_run', False, 'refuse unsigned dry runs too', read_only=True),
    ParamSpec('dispatchers_dir', '', 'directory of authorized fleet dispatcher public keys '
              'NAME.pub whose signed reservations (reserve_setpoint) are accepted ("" = '
              '$INV_DISPATCHERS_DIR, else KEYS_DIR/dispatchers); read only with '
              'fleet_reservations', read_only=True),
)


def make_auth(v: dict, *, namespace: str, pairing_token: str) -> AdmissionAuth:
    """The node's AdmissionAuth from its declared parameter values ``v``.

    Raises
    ------
    KeyFileError, ValueError
        One line naming the missing or bad key/state file (the node's start-up error).
    """
    paths = KeyPaths.resolve(v['keys_dir'] or None, admission_key=v['signing_key_file'] or None,
                             trusted_dir=v['trusted_keys_dir'] or None,
                             dispatchers_dir=v.get('dispatchers_dir') or None)
    # with fleet_reservations the authorized dispatchers are loaded too (missing: start-up
    # error); every PREPARE/COMMIT/ABORT must then be signed by one of them
    auth = AdmissionAuth(paths, namespace=namespace, pairing_token=pairing_token,
                         window_s=float(v['request_window']),
                         max_future_s=float(v['max_clock_skew']),
                         require_signed_dry_run=bool(v['require_signed_dry_run']),
                         nonce_store_path=v['nonce_store_file'] or None,
                         reservations=bool(v.get('fleet_reservations', False)))
    # the sequence file's high-water mark (written with fsync) reserved an hour ahead and
    # written once now: no fsync on the request path that could make a setpoint late
    auth.counter = SequenceCounter(auth.counter.path, reserve_ns=SEQUENCE_RESERVE_NS)
    auth.counter.next()
    return auth


def check_request(auth: AdmissionAuth, request) -> Refusal | None:
    """None if ``request`` (a RequestSetpoint request) may go on, else why not; never raises.

    A NaN target has no signed encoding: a request with one that would need a signature
    is refused here (``malformed``, "must be a finite number"), whatever it carries; an
    unsigned dry run with one goes on (open) and certification refuses it.
    """
    open_dry_run = bool(request.dry_run) and not bool(auth.verifier.require_signed_dry_run) \
        and len(request.signature) == 0 and not request.key_id
    for name, label in (('p_ref', 'P_ref'), ('q_ref', 'Q_ref')):
        v = getattr(request, name, None)
        if isinstance(v, float) and math.isnan(v) and not open_dry_run:
            return Refusal(MALFORMED, f'{label} must be a finite number, got nan (a NaN has no '
                           'signed encoding)')
    try:
        fields = read_fields(RequestFields, request)
    except (EncodingError, TypeError, ValueError, AttributeError) as exc:
        return Refusal(MALFORMED, f'request cannot be checked: {exc}')
    return auth.check_request(fields, request.key_id, bytes(request.signature), time.time_ns())


def check_reservation(auth: AdmissionAuth, request) -> Refusal | None:
    """None if the ReserveSetpoint ``request`` (PREPARE, COMMIT or ABORT) is signed by an
    authorized dispatcher, for this inverter, fresh and never seen; else why not.

    Checked before the op touches the reservation: a refused op changes nothing.
    Never raises.
    """
    try:
        fields = read_fields(ReservationFields, request)
    except (EncodingError, TypeError, ValueError, OverflowError, AttributeError) as exc:
        return Refusal(MALFORMED, f'reservation cannot be checked: {exc}')
    return auth.check_reservation(fields, request.key_id, bytes(request.signature),
                                  time.time_ns())


def record_reservation(decision, request, op_name: str, auth_code: str, signer: str) -> None:
    """Copy a reservation op's signed fields and the verdict into a Decision message
    (``reservation_op`` names the op; p/q/mode are the share's)."""
    decision.p_ref_requested = float(request.p_ref)
    decision.q_ref_requested = float(request.q_ref)
    decision.mode_requested = request.mode
    decision.dry_run = False
    decision.reservation_op = op_name
    decision.txn_id = request.txn_id
    decision.switch_time = float(request.switch_time)
    decision.deadline = float(request.deadline)
    decision.switch_step = int(request.switch_step)
    decision.plan_requested = bool(getattr(request, 'plan', False))
    record_request(decision, request, auth_code, signer)


def record_request(decision, request, auth_code: str, signer: str) -> None:
    """Copy the request's signature fields and the verdict into a Decision message."""
    decision.target_namespace = request.target_namespace
    decision.key_id = request.key_id
    decision.nonce = bytes(request.nonce)
    decision.stamp_ns = int(request.stamp_ns)
    decision.signature = bytes(request.signature)
    decision.auth_code = auth_code
    decision.signer = signer


def sign_into(auth: AdmissionAuth, sp, request, *, params) -> None:
    """Sign the Setpoint message ``sp`` (filled but for its signature) in place.

    Signs what the controller will verify and apply (the Setpoint table of
    :mod:`inv_auth.signed`: certificate id, admitted flag, run id, start step, the
    segments, none meaning one segment ``(0, x_ref)``, gain, ts), with the plant
    parameters ``params`` this admission certified with, and the request's key id and
    nonce; then writes the envelope and the signature into ``sp``. Raises EncodingError
    if a field cannot be encoded (the caller then publishes nothing).
    """
    f = read_fields(SetpointFields, sp, params=param_values(params),
                    request_key_id=str(request.key_id), request_nonce=bytes(request.nonce),
                    sequence=None, stamp_ns=None)
    write_signature(sp, auth.sign_setpoint(f))

"""Signed fleet messages: the two-phase commit's reservations and the operator's fleet request.

Two kinds, each with its own domain tag (so a signature over one is never valid
for another, nor for a setpoint request), built with :class:`inv_auth.wire.Encoder`
and checked by the common :class:`inv_auth.request_auth.SignedVerifier` (key,
signature, namespace, window, nonce store surviving a restart).

**Reservation** (``<ns>/reserve_setpoint``; the dispatcher signs, every
inverter's admission verifies, docs/security.md §4b), :func:`reservation_bytes`::

    "INV-SUITE/RESERVE-SETPOINT" NUL, u16 version = 2,
    str key_id, str namespace (the target inverter's suite), u8 op (1 PREPARE,
    2 COMMIT, 3 ABORT), str txn_id, f64 p_ref, f64 q_ref, str mode, u8 plan (0/1),
    f64 switch_time, f64 deadline, u64 switch_step, bytes nonce (16..64), i64 stamp_ns

(Version 1 had no ``plan``; it is not accepted any more: a reservation could then
not say whether its share may be planned.)

STATUS (op 4) is read-only and stays unsigned.

**Fleet request** (``/fleet/request_fleet``; an operator signs, the dispatcher
verifies), :func:`fleet_request_bytes`::

    "INV-SUITE/REQUEST-FLEET" NUL, u16 version = 1,
    str key_id, str namespace (the dispatcher's, '/fleet'), f64 p_total, f64 q_total,
    str mode, u8 plan, u8 dry_run, bytes nonce (16..64), i64 stamp_ns

Unsigned fleet dry runs stay open (they apply nothing); every other fleet
request must be signed by a trusted operator key, else the dispatcher would
sign and commit shares for anyone (a confused deputy).
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, replace

from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id as _key_id
from inv_auth.noncestore import NonceStore
from inv_auth.request_auth import (NONCE_MAX, NONCE_MIN, SignedVerifier, fill_signed_fields,
                                   normalise_namespace)
from inv_auth.wire import Encoder, EncodingError, as_bytes

__all__ = ['RESERVE_TAG', 'RESERVE_VERSION', 'FLEET_TAG', 'FLEET_VERSION', 'SIGNED_OPS',
           'ReservationFields', 'reservation_bytes', 'FleetRequestFields', 'fleet_request_bytes',
           'Signed', 'sign_reservation', 'sign_fleet_request', 'ReservationVerifier',
           'FleetRequestVerifier', 'sign_reservation_msg', 'sign_fleet_request_msg',
           'reservation_fields_from', 'fleet_request_fields_from']

RESERVE_TAG = b'INV-SUITE/RESERVE-SETPOINT'
RESERVE_VERSION = 2
FLEET_TAG = b'INV-SUITE/REQUEST-FLEET'
FLEET_VERSION = 1
#: The reservation ops that change state and must be signed (PREPARE, COMMIT, ABORT).
SIGNED_OPS = (1, 2, 3)


def _nonce(fields) -> bytes:
    if fields.nonce is None or fields.stamp_ns is None:
        raise EncodingError('message has no nonce or no stamp_ns (sign it first)')
    nonce = as_bytes(fields.nonce, 'nonce')
    if not NONCE_MIN <= len(nonce) <= NONCE_MAX:
        raise EncodingError(f'nonce must be {NONCE_MIN}-{NONCE_MAX} bytes, got {len(nonce)}')
    return nonce


@dataclass(frozen=True)
class ReservationFields:
    """The signed fields of a ReserveSetpoint request.

    Parameters
    ----------
    op : int
        1 PREPARE, 2 COMMIT, 3 ABORT (u8).
    txn_id : str
        Dispatcher transaction id.
    p_ref, q_ref : float
        The share, W and var.
    mode : str
        Certificate mode ('' = node default).
    plan : bool
        PREPARE may plan a share one step does not reach (u8 0/1; a COMMIT repeats it).
    switch_time, deadline : float
        Host clock, s since the epoch.
    switch_step : int
        Lockstep barrier step (0: map ``switch_time``), u64.
    namespace : str
        Fully qualified namespace of the target inverter's suite.
    nonce, stamp_ns :
        As for requests (filled by :func:`sign_reservation`).
    """

    op: int
    txn_id: str
    p_ref: float
    q_ref: float
    mode: str = ''
    plan: bool = False
    switch_time: float = 0.0
    deadline: float = 0.0
    switch_step: int = 0
    namespace: str = '/inverter'
    nonce: bytes | None = None
    stamp_ns: int | None = None


def reservation_bytes(f: ReservationFields, key_id: str) -> bytes:
    """The exact bytes a reservation signature covers (raises EncodingError if unencodable)."""
    nonce = _nonce(f)
    return (Encoder(RESERVE_TAG, RESERVE_VERSION)
            .str('key_id', key_id)
            .str('namespace', f.namespace)
            .u8('op', f.op)
            .str('txn_id', f.txn_id)
            .f64('p_ref', f.p_ref)
            .f64('q_ref', f.q_ref)
            .str('mode', f.mode)
            .bool('plan', f.plan)
            .f64('switch_time', f.switch_time)
            .f64('deadline', f.deadline)
            .u64('switch_step', f.switch_step)
            .bytes('nonce', nonce)
            .i64('stamp_ns', f.stamp_ns)
            .result())


@dataclass(frozen=True)
class FleetRequestFields:
    """The signed fields of a RequestFleet request (totals W and var; namespace: the
    dispatcher's, ``'/fleet'``)."""

    p_total: float
    q_total: float
    mode: str = ''
    plan: bool = False
    dry_run: bool = False
    namespace: str = '/fleet'
    nonce: bytes | None = None
    stamp_ns: int | None = None


def fleet_request_bytes(f: FleetRequestFields, key_id: str) -> bytes:
    """The exact bytes a fleet request signature covers (raises EncodingError if unencodable)."""
    nonce = _nonce(f)
    return (Encoder(FLEET_TAG, FLEET_VERSION)
            .str('key_id', key_id)
            .str('namespace', f.namespace)
            .f64('p_total', f.p_total)
            .f64('q_total', f.q_total)
            .str('mode', f.mode)
            .bool('plan', f.plan)
            .bool('dry_run', f.dry_run)
            .bytes('nonce', nonce)
            .i64('stamp_ns', f.stamp_ns)
            .result())


@dataclass(frozen=True)
class Signed:
    """Signed fields (with the nonce and stamp filled in), the key id and the signature."""

    fields: object
    key_id: str
    signature: bytes


def _sign(key, fields, to_bytes, now_ns) -> Signed:
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise TypeError(f'signing needs an Ed25519 private key, got {type(key).__name__}')
    f = replace(fields, namespace=normalise_namespace(fields.namespace),
                nonce=secrets.token_bytes(NONCE_MIN) if fields.nonce is None
                else as_bytes(fields.nonce, 'nonce'),
                stamp_ns=(time.time_ns() if now_ns is None else int(now_ns))
                if fields.stamp_ns is None else fields.stamp_ns)
    kid = _key_id(key)
    return Signed(f, kid, key.sign(to_bytes(f, kid)))


def sign_reservation(key, fields: ReservationFields, *, now_ns: int | None = None) -> Signed:
    """Sign a reservation op with the dispatcher's ``key`` (fresh nonce and stamp filled).

    Raises EncodingError if a field cannot be encoded (NaN, op out of range...)."""
    return _sign(key, fields, reservation_bytes, now_ns)


def sign_fleet_request(key, fields: FleetRequestFields, *, now_ns: int | None = None) -> Signed:
    """Sign a fleet request with an operator's ``key`` (fresh nonce and stamp filled)."""
    return _sign(key, fields, fleet_request_bytes, now_ns)


class ReservationVerifier(SignedVerifier):
    """An admission's check of the dispatcher's signed PREPARE/COMMIT/ABORT.

    Parameters
    ----------
    dispatcher_keys : mapping or iterable
        The authorized dispatchers (``DIR/dispatchers/*.pub``,
        :func:`inv_auth.keys.load_trusted_keys`); operators are *not* accepted here.
    window_s, nonce_store, max_future_s, namespace :
        As :class:`~inv_auth.request_auth.SignedVerifier`; ``namespace`` is the
        inverter's own (a reservation signed for another inverter is refused).
    """

    def __init__(self, dispatcher_keys, window_s: float = 10.0,
                 nonce_store: NonceStore | None = None, *, max_future_s: float = 2.0,
                 namespace: str | None = None) -> None:
        super().__init__(dispatcher_keys, window_s, nonce_store, to_bytes=reservation_bytes,
                         fields_type=ReservationFields, what='reservation',
                         max_future_s=max_future_s, namespace=namespace, is_open=None)


class FleetRequestVerifier(SignedVerifier):
    """The dispatcher's check of an operator-signed fleet request (unsigned dry runs open)."""

    def __init__(self, operator_keys, window_s: float = 10.0,
                 nonce_store: NonceStore | None = None, *, max_future_s: float = 2.0,
                 namespace: str | None = '/fleet', require_signed_dry_run: bool = False) -> None:
        self.require_signed_dry_run = bool(require_signed_dry_run)
        super().__init__(operator_keys, window_s, nonce_store, to_bytes=fleet_request_bytes,
                         fields_type=FleetRequestFields, what='fleet request',
                         max_future_s=max_future_s, namespace=namespace,
                         is_open=lambda f: f.dry_run is True and not self.require_signed_dry_run)


# ------------------------------------------------------------- message helpers
def reservation_fields_from(req, namespace=None) -> ReservationFields:
    """The signed fields of a ReserveSetpoint request (any object with its attribute
    names; ``namespace`` defaults to ``req.target_namespace``)."""
    return ReservationFields(
        op=int(req.op), txn_id=req.txn_id, p_ref=req.p_ref, q_ref=req.q_ref, mode=req.mode,
        plan=getattr(req, 'plan', False), switch_time=req.switch_time, deadline=req.deadline, switch_step=int(req.switch_step),
        namespace=req.target_namespace if namespace is None else namespace,
        nonce=as_bytes(getattr(req, 'nonce', b''), 'nonce'), stamp_ns=int(req.stamp_ns))


def fleet_request_fields_from(req) -> FleetRequestFields:
    """The signed fields of a RequestFleet request."""
    return FleetRequestFields(
        p_total=req.p_total, q_total=req.q_total, mode=req.mode, plan=bool(req.plan),
        dry_run=bool(req.dry_run), namespace=req.target_namespace,
        nonce=as_bytes(getattr(req, 'nonce', b''), 'nonce'), stamp_ns=int(req.stamp_ns))


def sign_reservation_msg(req, key, namespace: str):
    """Sign a ReserveSetpoint request in place with the dispatcher ``key`` for the
    inverter suite ``namespace``; returns ``req``. Sets ``target_namespace``,
    ``key_id``, ``nonce``, ``stamp_ns``, ``signature`` over every other field."""
    f = ReservationFields(op=int(req.op), txn_id=req.txn_id, p_ref=float(req.p_ref),
                          q_ref=float(req.q_ref), mode=req.mode, plan=bool(req.plan),
                          switch_time=float(req.switch_time), deadline=float(req.deadline),
                          switch_step=int(req.switch_step), namespace=namespace)
    return fill_signed_fields(req, sign_reservation(key, f))


def sign_fleet_request_msg(req, key, namespace: str = '/fleet'):
    """Sign a RequestFleet request in place with an operator ``key``; returns ``req``."""
    f = FleetRequestFields(p_total=float(req.p_total), q_total=float(req.q_total),
                           mode=req.mode, plan=bool(req.plan), dry_run=bool(req.dry_run),
                           namespace=namespace)
    return fill_signed_fields(req, sign_fleet_request(key, f))

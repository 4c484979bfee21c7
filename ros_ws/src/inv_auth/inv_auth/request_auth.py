"""Signed setpoint requests: the exact bytes, the signer and the admission's verifier.

A request that is to be applied carries the requester's Ed25519 signature over
:func:`request_bytes` (layout in ``docs/security.md``, primitives in
:mod:`inv_auth.wire`)::

    "INV-SUITE/REQUEST-SETPOINT" NUL, u16 version = 1,
    str key_id, str namespace, f64 p_ref, f64 q_ref, str mode, u8 plan, u8 dry_run,
    bytes nonce (16..64 bytes), i64 stamp_ns

:class:`RequestVerifier` refuses, with a :class:`Refusal` whose ``code`` is one of
:data:`REFUSAL_CODES`: an unsigned request, a key it does not trust, a bad
signature (forged or any signed field changed), a request for another suite
(namespace), one stamped outside the window (expired, or from the future
beyond the allowed clock skew), and a nonce already seen (replayed; the
:class:`~inv_auth.noncestore.NonceStore` survives a restart). Unsigned dry runs
pass unless the policy requires them signed.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id as _key_id
from inv_auth.noncestore import NonceStore
from inv_auth.wire import Encoder, EncodingError, as_bytes

__all__ = ['REQUEST_TAG', 'REQUEST_VERSION', 'NONCE_MIN', 'NONCE_MAX', 'SIGNATURE_LEN',
           'UNSIGNED', 'UNKNOWN_KEY', 'BAD_SIGNATURE', 'WRONG_NAMESPACE', 'WRONG_PAIRING',
           'EXPIRED', 'FUTURE', 'REPLAYED', 'MALFORMED', 'REFUSAL_CODES', 'Refusal',
           'normalise_namespace', 'RequestFields', 'request_bytes', 'SignedRequest',
           'fill_signed_fields',
           'sign_request', 'RequestVerifier', 'trusted_key_map', 'check_signature',
           'SignedVerifier']

REQUEST_TAG = b'INV-SUITE/REQUEST-SETPOINT'
REQUEST_VERSION = 1
NONCE_MIN, NONCE_MAX = 16, 64          # bytes
SIGNATURE_LEN = 64                     # Ed25519

# Refusal codes (stable strings: recorded in bags, matched by tests and the audit).
UNSIGNED = 'unsigned'
UNKNOWN_KEY = 'unknown_key'
BAD_SIGNATURE = 'bad_signature'        # forged, or a signed field changed (tampered)
WRONG_NAMESPACE = 'wrong_namespace'    # authentic, but for another suite
WRONG_PAIRING = 'wrong_pairing'        # setpoints: authentic, but for another pairing
EXPIRED = 'expired'                    # requests: older than the window; setpoints: too late
FUTURE = 'future'                      # stamped later than now + allowed clock skew
REPLAYED = 'replayed'                  # nonce already seen / sequence not newer
MALFORMED = 'malformed'                # fields cannot be encoded (NaN, sizes, types)
REFUSAL_CODES = (UNSIGNED, UNKNOWN_KEY, BAD_SIGNATURE, WRONG_NAMESPACE, WRONG_PAIRING, EXPIRED,
                 FUTURE, REPLAYED, MALFORMED)


@dataclass(frozen=True)
class Refusal:
    """Why a signed message is refused: ``code`` (one of :data:`REFUSAL_CODES`), ``message``."""

    code: str
    message: str

    def __str__(self) -> str:
        return f'{self.code}: {self.message}'


def fill_signed_fields(req, signed):
    """Write a signature's envelope into a request message in place and return it:
    ``target_namespace``, ``key_id``, ``nonce``, ``stamp_ns``, ``signature`` from
    ``signed`` (a SignedRequest, or the fleet's Signed: the same five fields)."""
    req.target_namespace = signed.fields.namespace
    req.key_id = signed.key_id
    req.nonce = bytes(signed.fields.nonce)
    req.stamp_ns = int(signed.fields.stamp_ns)
    req.signature = bytes(signed.signature)
    return req


def normalise_namespace(ns: str) -> str:
    """``'/a/b'`` for ``'a/b'``, ``'/a/b/'``...; ``'/'`` for the root."""
    if not isinstance(ns, str):
        raise EncodingError(f'namespace must be a string, got {type(ns).__name__}')
    return '/' + ns.strip('/')


@dataclass(frozen=True)
class RequestFields:
    """The signed fields of a RequestSetpoint request.

    Parameters
    ----------
    p_ref, q_ref : float
        Target, W and var (NaN refused).
    mode : str
        Certificate mode ('' = node default).
    plan : bool
        Ask for a transition plan.
    dry_run : bool
        Certify only, do not apply.
    namespace : str
        Fully qualified namespace of the target suite (e.g. ``'/inverter'``).
    nonce : bytes or None
        16-64 random bytes; :func:`sign_request` draws 16 when None.
    stamp_ns : int or None
        Signing time, ns since the Unix epoch (``time.time_ns()``); filled when None.
    """

    p_ref: float
    q_ref: float
    mode: str = ''
    plan: bool = False
    dry_run: bool = False
    namespace: str = '/inverter'
    nonce: bytes | None = None
    stamp_ns: int | None = None


def request_bytes(fields: RequestFields, key_id: str) -> bytes:
    """The exact bytes a request signature covers (raises EncodingError if unencodable)."""
    if fields.nonce is None or fields.stamp_ns is None:
        raise EncodingError('request has no nonce or no stamp_ns (sign it with sign_request)')
    nonce = as_bytes(fields.nonce, 'nonce')
    if not NONCE_MIN <= len(nonce) <= NONCE_MAX:
        raise EncodingError(f'nonce must be {NONCE_MIN}-{NONCE_MAX} bytes, got {len(nonce)}')
    return (Encoder(REQUEST_TAG, REQUEST_VERSION)
            .str('key_id', key_id)
            .str('namespace', fields.namespace)
            .f64('p_ref', fields.p_ref)
            .f64('q_ref', fields.q_ref)
            .str('mode', fields.mode)
            .bool('plan', fields.plan)
            .bool('dry_run', fields.dry_run)
            .bytes('nonce', nonce)
            .i64('stamp_ns', fields.stamp_ns)
            .result())


@dataclass(frozen=True)
class SignedRequest:
    """A request's fields with the signer's key id and the 64-byte signature."""

    fields: RequestFields
    key_id: str
    signature: bytes


def sign_request(key: ed25519.Ed25519PrivateKey, fields: RequestFields, *,
                 now_ns: int | None = None) -> SignedRequest:
    """Sign ``fields`` with ``key``; a missing nonce (16 random bytes) and stamp are filled.

    The namespace is normalised (``'/inverter'``) before signing.

    Raises
    ------
    EncodingError
        If a field cannot be encoded (NaN target, wrong type, nonce size).
    """
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise TypeError(f'sign_request needs an Ed25519 private key, got {type(key).__name__}')
    f = replace(fields,
                namespace=normalise_namespace(fields.namespace),
                nonce=secrets.token_bytes(NONCE_MIN) if fields.nonce is None
                else as_bytes(fields.nonce, 'nonce'),
                stamp_ns=(time.time_ns() if now_ns is None else int(now_ns))
                if fields.stamp_ns is None else fields.stamp_ns)
    kid = _key_id(key)
    return SignedRequest(f, kid, key.sign(request_bytes(f, kid)))


def trusted_key_map(trusted) -> dict:
    """``{key_id: (name, public_key)}`` from such a mapping, a list of public keys or of
    ``(name, public_key)`` pairs (the key id is always recomputed from the key)."""
    items = trusted.values() if isinstance(trusted, Mapping) else trusted
    out = {}
    for i, item in enumerate(items):
        if isinstance(item, ed25519.Ed25519PublicKey):
            name, pub = f'key{i}', item
        else:
            name, pub = item
        if isinstance(pub, ed25519.Ed25519PrivateKey):
            pub = pub.public_key()
        if not isinstance(pub, ed25519.Ed25519PublicKey):
            raise TypeError(f'trusted key {name!r} is not an Ed25519 public key')
        out[_key_id(pub)] = (str(name), pub)
    return out


def _blank(v) -> bool:
    if v is None:
        return True
    try:
        return len(v) == 0
    except TypeError:
        return False


def check_signature(pub, name: str, key_id: str, signature, data: bytes,
                    what: str = 'request') -> Refusal | None:
    """None if ``signature`` is a valid Ed25519 signature of ``data`` by ``pub``, else
    the ``bad_signature`` Refusal (wrong length, forged, or ``data`` changed).

    The one signature check of every verifier (requests, reservations, fleet
    requests, setpoints)."""
    sig = as_bytes(signature, 'signature')
    if len(sig) != SIGNATURE_LEN:
        return Refusal(BAD_SIGNATURE, f'signature is {len(sig)} bytes, an Ed25519 signature is '
                       f'{SIGNATURE_LEN}')
    try:
        pub.verify(sig, data)
    except InvalidSignature:
        return Refusal(BAD_SIGNATURE, f'signature does not verify with {name}\'s key '
                       f'{key_id} (forged, or the {what} was changed after signing)')
    return None


class SignedVerifier:
    """The common core of every nonce-based verifier: key, signature, suite, window, nonce.

    One instance checks one kind of signed message: ``to_bytes(fields, key_id)``
    gives its exact signed bytes (with its own domain tag, so a signature over one
    kind is never valid for another) and ``fields`` carries ``namespace``,
    ``nonce`` and ``stamp_ns``. Used by :class:`RequestVerifier` (setpoint
    requests), :class:`inv_auth.fleet_auth.ReservationVerifier` (the fleet's
    two-phase commit) and :class:`inv_auth.fleet_auth.FleetRequestVerifier`.

    Parameters
    ----------
    trusted_keys : mapping or iterable
        The principals whose signatures are accepted (:func:`trusted_key_map`).
    window_s : float
        A message stamped more than this before ``now`` is expired, s (> 0).
    nonce_store : NonceStore or None
        Nonces seen (None: in memory). Verifiers of different kinds may share one.
    to_bytes : callable
        ``(fields, key_id) -> bytes``; raises EncodingError for unencodable fields.
    fields_type : type
        The dataclass ``fields`` must be.
    what : str
        The message kind in refusal sentences ('request', 'reservation', ...).
    max_future_s : float
        Allowed clock skew for a message stamped after ``now``, s.
    namespace : str or None
        This receiver's namespace; a message signed for another is refused.
    is_open : callable or None
        ``fields -> bool``: an *unsigned* message for which this is true passes
        (unsigned dry runs); None: every message must be signed.
    """

    def __init__(self, trusted_keys, window_s: float = 10.0, nonce_store: NonceStore | None = None,
                 *, to_bytes, fields_type, what: str = 'request', max_future_s: float = 2.0,
                 namespace: str | None = None, is_open=None) -> None:
        for name, v in (('window_s', window_s), ('max_future_s', max_future_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (name == 'window_s' and v == 0):
                raise ValueError(f'{name} must be a finite number of seconds '
                                 f'{"> 0" if name == "window_s" else ">= 0"}, got {v!r}')
        self.trusted = trusted_key_map(trusted_keys)
        self.window_ns = int(window_s * 1e9)
        self.future_ns = int(max_future_s * 1e9)
        self.nonces = NonceStore() if nonce_store is None else nonce_store
        self.namespace = None if namespace is None else normalise_namespace(namespace)
        self._to_bytes = to_bytes
        self._fields_type = fields_type
        self.what = what
        self._is_open = is_open

    def principal(self, key_id: str) -> str | None:
        """Name of the trusted principal with ``key_id`` (None if not trusted)."""
        entry = self.trusted.get(key_id) if isinstance(key_id, str) else None
        return None if entry is None else entry[0]

    def verify(self, fields, key_id, signature, now_ns: int) -> Refusal | None:
        """None if the message may proceed, else the :class:`Refusal`.

        An accepted signed message's nonce is recorded (a second identical
        message is then ``replayed``). ``now_ns``: the verifier's clock, ns
        since the Unix epoch. Never raises for any field values.
        """
        try:
            return self._verify(fields, key_id, signature, int(now_ns))
        except EncodingError as exc:
            return Refusal(MALFORMED, str(exc))
        except (TypeError, ValueError, OverflowError) as exc:
            return Refusal(MALFORMED, f'{self.what} cannot be checked: {exc}')

    def _verify(self, fields, key_id, signature, now_ns):
        what = self.what
        if not isinstance(fields, self._fields_type):
            raise TypeError(f'expected {self._fields_type.__name__}, got {type(fields).__name__}')
        unsigned = _blank(signature) and _blank(key_id)
        if unsigned and self._is_open is not None and self._is_open(fields):
            return None
        if _blank(signature):
            return Refusal(UNSIGNED, f'the {what} is not signed (only signed {what}s are '
                           'applied; keys: ./run keys init)')
        if _blank(key_id) or not isinstance(key_id, str):
            return Refusal(UNSIGNED, f'the {what} carries a signature but no key id')
        entry = self.trusted.get(key_id)
        if entry is None:
            return Refusal(UNKNOWN_KEY, f'key {key_id[:64]!r} is not trusted for a {what} here')
        name, pub = entry
        why = check_signature(pub, name, key_id, signature, self._to_bytes(fields, key_id), what)
        if why is not None:
            return why
        if self.namespace is not None and normalise_namespace(fields.namespace) != self.namespace:
            return Refusal(WRONG_NAMESPACE, f'{what} was signed for {fields.namespace!r}, '
                           f'this is {self.namespace!r}')
        age = now_ns - fields.stamp_ns
        if age > self.window_ns:
            return Refusal(EXPIRED, f'{what} was signed {age * 1e-9:.3f} s ago, more than the '
                           f'{self.window_ns * 1e-9:g} s window')
        if -age > self.future_ns:
            return Refusal(FUTURE, f'{what} is stamped {-age * 1e-9:.3f} s in the future (allowed '
                           f'clock skew {self.future_ns * 1e-9:g} s)')
        nonce = as_bytes(fields.nonce, 'nonce')
        if not self.nonces.check_and_add(nonce, fields.stamp_ns,
                                         prune_before_ns=now_ns - self.window_ns):
            return Refusal(REPLAYED, f'nonce {nonce.hex()} was already used (a replayed {what})')
        return None


class RequestVerifier(SignedVerifier):
    """The admission's check of a request's signature, freshness and uniqueness.

    Parameters
    ----------
    trusted_keys : mapping or iterable
        Requesters (operators, the dispatcher): see :func:`trusted_key_map`
        (:func:`inv_auth.keys.load_trusted_keys` gives the right mapping).
    window_s : float
        A request stamped more than this before ``now`` is expired, s (> 0).
    nonce_store : NonceStore or None
        Nonces seen; None: an in-memory store (replays across a restart are then
        caught only by the window).
    max_future_s : float
        Allowed clock skew: a request stamped more than this after ``now`` is refused, s.
    namespace : str or None
        This suite's namespace; requests signed for another one are refused. None: not checked.
    require_signed_dry_run : bool
        Refuse unsigned dry runs too (default False: dry runs are open).
    """

    def __init__(self, trusted_keys, window_s: float = 10.0, nonce_store: NonceStore | None = None,
                 *, max_future_s: float = 2.0, namespace: str | None = None,
                 require_signed_dry_run: bool = False) -> None:
        self.require_signed_dry_run = bool(require_signed_dry_run)
        super().__init__(trusted_keys, window_s, nonce_store, to_bytes=request_bytes,
                         fields_type=RequestFields, what='request', max_future_s=max_future_s,
                         namespace=namespace, is_open=self._open)

    def _open(self, fields) -> bool:
        return fields.dry_run is True and not self.require_signed_dry_run

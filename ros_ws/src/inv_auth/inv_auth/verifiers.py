"""The verifiers of signed messages, and why a message is refused.

* :class:`NonceVerifier`: requests (the admission), reservations (the admission, from
  the fleet dispatcher) and fleet requests (the dispatcher): a trusted key, the
  signature over :func:`inv_auth.signed.signed_bytes`, the suite's namespace, a
  window around the stamp, and a nonce never seen (the
  :class:`~inv_auth.noncestore.NonceStore` survives a restart). Unsigned dry runs
  pass unless the policy requires them signed.
* :class:`SetpointVerifier` (the controller): signed by the configured admission
  key, for this namespace and pairing token, stamped no more than
  ``max_lateness_s`` ago (nor in the future beyond the clock skew), not before the
  verifier started (``not_before_ns``: a recorded setpoint republished after a
  controller restart), not later than ``max_late_steps`` after its start step (when
  the step is given), and with a sequence strictly greater than the last one it
  accepted. Persisting that last sequence across a controller restart is optional
  (``state_path``); without it, ``not_before_ns`` and the lateness bound refuse
  every setpoint signed before the restart.

Each refusal is a :class:`Refusal` whose ``code`` is one of :data:`REFUSAL_CODES`.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id as _key_id
from inv_auth.noncestore import NonceStore
from inv_auth.signed import SETPOINT, SetpointFields, normalise_namespace, signed_bytes
from inv_auth.wire import EncodingError, as_bytes

__all__ = ['SIGNATURE_LEN', 'UNSIGNED', 'UNKNOWN_KEY', 'BAD_SIGNATURE', 'WRONG_NAMESPACE',
           'WRONG_PAIRING', 'EXPIRED', 'FUTURE', 'REPLAYED', 'MALFORMED', 'REFUSAL_CODES',
           'Refusal', 'trusted_key_map', 'check_signature', 'stamp_refusal', 'NonceVerifier',
           'SetpointVerifier']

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


def stamp_refusal(what: str, age_ns: int, max_age_ns: int, future_ns: int,
                  limit: str) -> Refusal | None:
    """EXPIRED when the signature is older than ``max_age_ns`` (``limit`` says which limit, in
    words), FUTURE when it is stamped more than ``future_ns`` ahead; None when in time."""
    if age_ns > max_age_ns:
        return Refusal(EXPIRED, f'{what} was signed {age_ns * 1e-9:.3f} s ago, {limit}')
    if -age_ns > future_ns:
        return Refusal(FUTURE, f'{what} is stamped {-age_ns * 1e-9:.3f} s in the future (allowed '
                       f'clock skew {future_ns * 1e-9:g} s)')
    return None


class NonceVerifier:
    """The check of every nonce-based signed message: key, signature, suite, window, nonce.

    One instance checks one kind (``fields_type``: :class:`~inv_auth.signed.RequestFields`
    at the admission, :class:`~inv_auth.signed.ReservationFields` for the fleet's
    two-phase commit, :class:`~inv_auth.signed.FleetRequestFields` at the dispatcher);
    its table gives the signed bytes (with their own domain tag, so a signature over one
    kind is never valid for another) and names the message in refusals.

    Parameters
    ----------
    fields_type : type
        The fields dataclass ``verify`` takes (its ``layout`` has ``freshness='nonce'``).
    trusted_keys : mapping or iterable
        The principals whose signatures are accepted (:func:`trusted_key_map`).
    window_s : float
        A message stamped more than this before ``now`` is expired, s (> 0).
    nonce_store : NonceStore or None
        Nonces seen (None: in memory). Verifiers of different kinds may share one.
    max_future_s : float
        Allowed clock skew for a message stamped after ``now``, s.
    namespace : str or None
        This receiver's namespace; a message signed for another is refused.
    require_signed_dry_run : bool
        Refuse unsigned dry runs too. Default False: an unsigned message whose
        ``layout.open_when`` field is True (a dry run) passes; kinds without one
        (reservations) must always be signed.
    """

    def __init__(self, fields_type, trusted_keys, window_s: float = 10.0,
                 nonce_store: NonceStore | None = None, *, max_future_s: float = 2.0,
                 namespace: str | None = None, require_signed_dry_run: bool = False) -> None:
        if getattr(fields_type, 'layout', None) is None or fields_type.layout.freshness != 'nonce':
            raise TypeError(f'{fields_type!r} is not a nonce-based signed message')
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
        self._fields_type = fields_type
        self.layout = fields_type.layout
        self.what = self.layout.what
        self.require_signed_dry_run = bool(require_signed_dry_run)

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
        open_when = self.layout.open_when
        if unsigned and open_when and getattr(fields, open_when) is True \
                and not self.require_signed_dry_run:
            return None
        if _blank(signature):
            return Refusal(UNSIGNED, f'the {what} is not signed (only signed {what}s are '
                           'applied; keys: ./run keys init)')
        if _blank(key_id) or not isinstance(key_id, str):
            return Refusal(UNSIGNED, f'the {what} carries a signature but no key id')
        entry = self.trusted.get(key_id)
        if entry is None:
            return Refusal(UNKNOWN_KEY, f'key {key_id[:64]!r} is not trusted for a {what} here '
                           f'(to trust it: {self.layout.trust}, then restart this node)')
        name, pub = entry
        why = check_signature(pub, name, key_id, signature, signed_bytes(fields, key_id), what)
        if why is not None:
            return why
        if self.namespace is not None and normalise_namespace(fields.namespace) != self.namespace:
            return Refusal(WRONG_NAMESPACE, f'{what} was signed for {fields.namespace!r}, '
                           f'this is {self.namespace!r}')
        why = stamp_refusal(what, now_ns - fields.stamp_ns, self.window_ns, self.future_ns,
                            f'more than the {self.window_ns * 1e-9:g} s window')
        if why is not None:
            return why
        nonce = as_bytes(fields.nonce, 'nonce')
        if not self.nonces.check_and_add(nonce, fields.stamp_ns,
                                         prune_before_ns=now_ns - self.window_ns):
            return Refusal(REPLAYED, f'nonce {nonce.hex()} was already used (a replayed {what})')
        return None


class SetpointVerifier:
    """The controller's check of a setpoint's origin, freshness and order.

    Parameters
    ----------
    admission_public_key : Ed25519PublicKey
        The one admission key this controller accepts setpoints from.
    max_lateness_s : float
        A setpoint stamped more than this before ``now`` is refused (``expired``), s.
    max_future_s : float
        Allowed clock skew for a setpoint stamped after ``now``, s.
    namespace, pairing_token : str or None
        When given, the signed values must match (``wrong_namespace``/``wrong_pairing``).
    not_before_ns : int or None
        Refuse setpoints stamped before this (``replayed``): pass the controller's
        start time so that a setpoint recorded before a restart cannot be replayed.
    max_late_steps : int or None
        When :meth:`verify` is given the current ``step``, refuse a setpoint more
        than this many steps after its start step (``expired``).
    state_path : str or Path or None
        File persisting the last accepted sequence (written with ``os.replace``
        on every acceptance; ``fsync`` when ``fsync=True``).
    """

    def __init__(self, admission_public_key, max_lateness_s: float = 1.0, *,
                 max_future_s: float = 2.0, namespace: str | None = None,
                 pairing_token: str | None = None, not_before_ns: int | None = None,
                 max_late_steps: int | None = None, state_path=None, fsync: bool = False) -> None:
        if isinstance(admission_public_key, ed25519.Ed25519PrivateKey):
            admission_public_key = admission_public_key.public_key()
        if not isinstance(admission_public_key, ed25519.Ed25519PublicKey):
            raise TypeError('admission_public_key must be an Ed25519 public key, got '
                            f'{type(admission_public_key).__name__}')
        for name, v in (('max_lateness_s', max_lateness_s), ('max_future_s', max_future_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (name == 'max_lateness_s' and v == 0):
                raise ValueError(f'{name} must be a finite number of seconds, got {v!r}')
        if max_late_steps is not None and (isinstance(max_late_steps, bool)
                                           or not isinstance(max_late_steps, int)
                                           or max_late_steps < 0):
            raise ValueError(f'max_late_steps must be an integer >= 0, got {max_late_steps!r}')
        self.public_key = admission_public_key
        self.key_id = _key_id(admission_public_key)
        self.lateness_ns = int(max_lateness_s * 1e9)
        self.future_ns = int(max_future_s * 1e9)
        self.namespace = None if namespace is None else normalise_namespace(namespace)
        self.pairing_token = pairing_token
        self.not_before_ns = None if not_before_ns is None else int(not_before_ns)
        self.max_late_steps = max_late_steps
        self._lock = threading.Lock()
        self._fsync = bool(fsync)
        self.state_path = Path(state_path).expanduser() if state_path is not None else None
        self.last_sequence = 0
        if self.state_path is not None:
            try:
                text = self.state_path.read_text().strip()
            except FileNotFoundError:
                text = ''
            except OSError as exc:
                raise ValueError(f'setpoint state file {self.state_path} cannot be read: '
                                 f'{exc.strerror}') from None
            if text:
                try:
                    self.last_sequence = int(text)
                except ValueError:
                    raise ValueError(f'setpoint state file {self.state_path} does not hold an '
                                     f'integer ({text[:40]!r})') from None

    def verify(self, fields: SetpointFields, key_id, signature, now_ns: int, *,
               step: int | None = None, consume: bool = True) -> Refusal | None:
        """None if the setpoint may be applied (after re-verification), else the Refusal.

        With ``consume`` (default) an accepted setpoint's sequence becomes the
        floor: the same setpoint again, or any older one, is then ``replayed``
        (a sequence is used once, whether or not re-verification then applies it).
        Never raises for any field values.
        """
        try:
            with self._lock:
                return self._verify(fields, key_id, signature, int(now_ns), step, consume)
        except EncodingError as exc:
            return Refusal(MALFORMED, str(exc))
        except (TypeError, ValueError, OverflowError) as exc:
            return Refusal(MALFORMED, f'setpoint cannot be checked: {exc}')

    def _verify(self, f, key_id, signature, now_ns, step, consume):
        if not isinstance(f, SetpointFields):
            raise TypeError(f'expected SetpointFields, got {type(f).__name__}')
        if _blank(signature):
            return Refusal(UNSIGNED, 'the setpoint is not signed (only setpoints signed by the '
                           'paired admission node are applied)')
        if _blank(key_id) or not isinstance(key_id, str):
            return Refusal(UNSIGNED, 'the setpoint carries a signature but no key id')
        if key_id != self.key_id:
            return Refusal(UNKNOWN_KEY, f'setpoint is signed by key {key_id[:64]!r}, this '
                           f'controller accepts only the admission key {self.key_id} (to '
                           f'accept another: {SETPOINT.trust}, then restart the controller)')
        why = check_signature(self.public_key, 'the admission', key_id, signature,
                              signed_bytes(f, key_id), 'setpoint')
        if why is not None:
            return why
        if self.namespace is not None and normalise_namespace(f.namespace) != self.namespace:
            return Refusal(WRONG_NAMESPACE, f'setpoint was signed for suite {f.namespace!r}, this '
                           f'is {self.namespace!r}')
        if self.pairing_token is not None and f.pairing_token != self.pairing_token:
            return Refusal(WRONG_PAIRING, 'setpoint was signed for another controller pairing')
        if self.not_before_ns is not None and f.stamp_ns < self.not_before_ns:
            return Refusal(REPLAYED, 'setpoint was signed before this controller started '
                           f'({(self.not_before_ns - f.stamp_ns) * 1e-9:.3f} s earlier): a recorded '
                           'setpoint republished?')
        why = stamp_refusal('setpoint', now_ns - f.stamp_ns, self.lateness_ns, self.future_ns,
                            f'later than the maximum lateness {self.lateness_ns * 1e-9:g} s')
        if why is not None:
            return why
        if step is not None and self.max_late_steps is not None \
                and int(step) > f.start_step + self.max_late_steps:
            return Refusal(EXPIRED, f'setpoint for step {f.start_step} arrived at step {int(step)}, '
                           f'more than {self.max_late_steps} steps late')
        if f.sequence <= self.last_sequence:
            return Refusal(REPLAYED, f'sequence {f.sequence} is not newer than the last accepted '
                           f'{self.last_sequence} (a replayed or reordered setpoint)')
        if consume:
            self.last_sequence = f.sequence
            self._persist()
        return None

    def _persist(self) -> None:
        if self.state_path is None:
            return
        tmp = self.state_path.with_name(self.state_path.name + '.tmp')
        with open(tmp, 'w') as fh:
            fh.write(f'{self.last_sequence}\n')
            if self._fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, self.state_path)

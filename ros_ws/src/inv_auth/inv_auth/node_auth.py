"""What each node holds: the admission's and the controller's authorization, from paths.

ROS-free facades so that wiring a node is a few lines (docs/security.md §9):

* :class:`AdmissionAuth`: trusted requesters, the request verifier with its
  nonce store, the admission signing key and its sequence counter;
* :class:`ControllerAuth`: the setpoint verifier for the one admission key.

Constructors raise :class:`~inv_auth.keys.KeyFileError` (or ValueError for a
corrupt state file) with a one-line message: the node's start-up error.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from inv_auth.keys import KeyPaths, load_private_key, load_public_key, load_trusted_keys
from inv_auth.noncestore import NonceStore
from inv_auth.sequence import SequenceCounter
from inv_auth.signed import (RequestFields, ReservationFields, SetpointFields, Signed,
                             normalise_namespace, sign)
from inv_auth.verifiers import UNKNOWN_KEY, NonceVerifier, Refusal, SetpointVerifier

__all__ = ['state_dir', 'state_file', 'AdmissionAuth', 'ControllerAuth']


def state_dir(keys_dir) -> Path:
    """``DIR/state``: where the nodes keep nonce stores and sequence files (mode 0700)."""
    return Path(keys_dir).expanduser() / 'state'


def state_file(keys_dir, namespace: str, suffix: str) -> Path:
    """``DIR/state/<namespace, '/' -> '_'>.<suffix>`` (``root`` for the root namespace)."""
    ns = normalise_namespace(namespace).strip('/').replace('/', '_') or 'root'
    return state_dir(keys_dir) / f'{ns}.{suffix}'


class AdmissionAuth:
    """The admission node's authorization state.

    Parameters
    ----------
    paths : KeyPaths
        Where the keys are (:meth:`KeyPaths.resolve`).
    namespace : str
        The node's namespace (requests for another are refused; setpoints are signed for it).
    pairing_token : str
        Signed into every setpoint.
    window_s, max_future_s, require_signed_dry_run :
        See :class:`~inv_auth.verifiers.NonceVerifier`.
    nonce_store_path, sequence_path : path or None
        Defaults: :func:`state_file` ``(..., 'nonces')`` and ``(..., 'seq')`` in the key directory.
    fsync : bool
        ``fsync`` the nonce store per accepted request.
    reservations : bool
        Also verify the fleet's signed reservations (``reserve_setpoint``): loads the
        authorized dispatchers (``paths.dispatchers_dir``; missing: a start-up error)
        into :attr:`reservation_verifier` (same window, clock skew and nonce store).
    """

    def __init__(self, paths: KeyPaths, *, namespace: str, pairing_token: str = '',
                 window_s: float = 10.0, max_future_s: float = 2.0,
                 require_signed_dry_run: bool = False, nonce_store_path=None, sequence_path=None,
                 fsync: bool = False, reservations: bool = False) -> None:
        self.namespace = normalise_namespace(namespace)
        self.pairing_token = pairing_token
        self.trusted = load_trusted_keys(paths.trusted_dir)
        self.key = load_private_key(paths.admission_key, what='admission signing key')
        sd = state_dir(paths.keys_dir)
        if nonce_store_path is None or sequence_path is None:
            sd.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.nonces = NonceStore(nonce_store_path or state_file(paths.keys_dir, namespace, 'nonces'),
                                 fsync=fsync)
        self.counter = SequenceCounter(sequence_path or state_file(paths.keys_dir, namespace, 'seq'))
        self.verifier = NonceVerifier(RequestFields, self.trusted, window_s, self.nonces,
                                      max_future_s=max_future_s, namespace=self.namespace,
                                      require_signed_dry_run=require_signed_dry_run)
        self.dispatchers = {}
        self.reservation_verifier = None
        if reservations:
            self.dispatchers = load_trusted_keys(paths.dispatchers_dir or
                                                 Path(paths.keys_dir) / 'dispatchers',
                                                 what='authorized-dispatchers')
            # one nonce store for both kinds: a nonce is never accepted twice, whatever it signed
            self.reservation_verifier = NonceVerifier(
                ReservationFields, self.dispatchers, window_s, self.nonces,
                max_future_s=max_future_s, namespace=self.namespace)

    def check_reservation(self, fields, key_id, signature,
                          now_ns: int | None = None) -> Refusal | None:
        """None if the signed reservation op may proceed, else why not (never raises)."""
        if self.reservation_verifier is None:
            return Refusal(UNKNOWN_KEY, 'this admission serves no reservations')
        return self.reservation_verifier.verify(fields, key_id, signature,
                                                time.time_ns() if now_ns is None else now_ns)

    def dispatcher(self, key_id) -> str:
        """Name of the authorized dispatcher with ``key_id`` ('' if none)."""
        v = self.reservation_verifier
        return (v.principal(key_id) or '') if v is not None else ''

    def check_request(self, fields: RequestFields, key_id, signature,
                      now_ns: int | None = None) -> Refusal | None:
        """None if the request may proceed, else why not (never raises)."""
        return self.verifier.verify(fields, key_id, signature,
                                    time.time_ns() if now_ns is None else now_ns)

    def signer(self, key_id) -> str:
        """Name of the principal with ``key_id`` ('' if unknown or unsigned)."""
        return self.verifier.principal(key_id) or ''

    def sign_setpoint(self, fields: SetpointFields) -> Signed:
        """Sign with the admission key, the next sequence, now, this namespace and token.

        ``fields.namespace`` and ``fields.pairing_token`` are overwritten with the node's.
        """
        f = replace(fields, namespace=self.namespace, pairing_token=self.pairing_token,
                    sequence=None, stamp_ns=None)
        return sign(self.key, f, counter=self.counter)

    def close(self) -> None:
        self.nonces.close()


class ControllerAuth:
    """The controller node's setpoint verifier for the configured admission key.

    ``not_before_ns`` defaults to the construction time (setpoints signed before
    the controller started are refused); see :class:`SetpointVerifier`.
    """

    def __init__(self, paths: KeyPaths, *, namespace: str, pairing_token: str | None,
                 max_lateness_s: float = 1.0, max_future_s: float = 2.0,
                 max_late_steps: int | None = None, state_path=None,
                 not_before_ns: int | None = None) -> None:
        pub = load_public_key(paths.admission_pub, what='admission public key')
        self.verifier = SetpointVerifier(
            pub, max_lateness_s, max_future_s=max_future_s, namespace=namespace,
            pairing_token=pairing_token,
            not_before_ns=time.time_ns() if not_before_ns is None else not_before_ns,
            max_late_steps=max_late_steps, state_path=state_path)

    def check_setpoint(self, fields: SetpointFields, key_id, signature,
                       now_ns: int | None = None, *, step: int | None = None) -> Refusal | None:
        """None if the setpoint may go on to re-verification, else why not (never raises)."""
        return self.verifier.verify(fields, key_id, signature,
                                    time.time_ns() if now_ns is None else now_ns, step=step)

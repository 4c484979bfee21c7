"""Signature audit of a recorded run, with public keys given out of band.

Input: decoded records as plain mappings (or :class:`SetpointRecord` /
:class:`RequestRecord`), independent of any bag library; keys: the admission
public key(s) and the requesters' public keys, from files the auditor trusts,
never from the bag itself.

:func:`verify_bag_signatures` checks, over :func:`inv_auth.signed.signed_bytes` of
the fields each record holds (by field name, :func:`inv_auth.signed.read_fields`),

1. every setpoint: the signature verifies with an admission key; sequences of one key
   strictly increase in recording order (a repeat is a replay);
2. every recorded request that carries a signature: it verifies with a
   requester key; no nonce appears twice; when the record has the time it was
   received (``received_ns``), the stamp lies within the window of it;
3. when requests are given: every applied setpoint names (``request_key_id``,
   ``request_nonce``) a signed request that verified.

A request record with ``reservation_op`` (``prepare``/``commit``/``abort``: a fleet
reservation op the admission recorded, docs/security.md §4b) is checked as a
:class:`~inv_auth.signed.ReservationFields` instead (its fields ``txn_id``,
``switch_time``, ``deadline``, ``switch_step``; the requester keys then include the
dispatchers'): a share applied through the two-phase commit names its COMMIT.

The audit passes (``ok``) when every *applied* setpoint passes all of that.
Setpoints or requests that fail but were not applied are reported (they are
what an attacker sent, and the nodes refused them), and fail nothing.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from cryptography.exceptions import InvalidSignature

from inv_auth.signed import (RequestFields, ReservationFields, SetpointFields, read_fields,
                             signed_bytes)
from inv_auth.verifiers import (BAD_SIGNATURE, EXPIRED, FUTURE, MALFORMED, REPLAYED,
                             SIGNATURE_LEN, UNKNOWN_KEY, UNSIGNED, _blank, trusted_key_map)
from inv_auth.wire import EncodingError, as_bytes

__all__ = ['UNAUTHORISED', 'AuditItem', 'SignatureAudit', 'verify_bag_signatures']

#: An applied setpoint that answers no verified signed request.
UNAUTHORISED = 'unauthorised'


@dataclass(frozen=True)
class AuditItem:
    """The verdict on one recorded record.

    kind : 'setpoint' or 'request'; index : its position in the input;
    applied : whether the record was applied (setpoints) or led to a setpoint;
    verified : True if it passed; code, reason : why not ('' when verified);
    key_id, signer : the key that signed it and its name (when trusted).
    """

    kind: str
    index: int
    applied: bool
    verified: bool
    code: str = ''
    reason: str = ''
    key_id: str = ''
    signer: str = ''


@dataclass(frozen=True)
class SignatureAudit:
    """All verdicts; ``ok`` when every applied setpoint verified (and was authorised)."""

    items: tuple

    @property
    def ok(self) -> bool:
        return all(i.verified for i in self.items if i.kind == 'setpoint' and i.applied)

    @property
    def failures(self) -> tuple:
        """Applied setpoints that did not verify (what makes the audit fail)."""
        return tuple(i for i in self.items if i.kind == 'setpoint' and i.applied and not i.verified)

    def summary(self) -> str:
        sp = [i for i in self.items if i.kind == 'setpoint']
        rq = [i for i in self.items if i.kind == 'request']
        applied = [i for i in sp if i.applied]
        lines = [f'signatures: {sum(i.verified for i in applied)} of {len(applied)} applied '
                 f'setpoints verify; {sum(not i.verified for i in sp if not i.applied)} unapplied '
                 f'setpoints and {sum(not i.verified for i in rq)} of {len(rq)} requests do not '
                 f'verify: {"PASS" if self.ok else "FAIL"}']
        for i in self.failures:
            lines.append(f'  applied setpoint #{i.index}: {i.code}: {i.reason}')
        return '\n'.join(lines)


def _get(rec, name, default=None):
    if isinstance(rec, Mapping):
        return rec.get(name, default)
    return getattr(rec, name, default)


_RESERVATION_OPS = {'prepare': 1, 'commit': 2, 'abort': 3}


def _fields_of(cls, rec, **given):
    return rec if isinstance(rec, cls) and not given else read_fields(cls, rec, by='name', **given)


def _reservation_fields(rec, op):
    if op not in _RESERVATION_OPS:
        raise ValueError(f'reservation_op {op!r} is not prepare, commit or abort')
    return _fields_of(ReservationFields, rec, op=_RESERVATION_OPS[op])


def _check_sig(pub, sig, data):
    sig = as_bytes(sig, 'signature')
    if len(sig) != SIGNATURE_LEN:
        return f'signature is {len(sig)} bytes, not {SIGNATURE_LEN}'
    try:
        pub.verify(sig, data)
    except InvalidSignature:
        return 'signature does not verify (forged or changed after signing)'
    return None


def _signed_record(kind: str, idx: int, rec, keys: dict, not_among: str, fields_of):
    """The signature check one recorded request or setpoint starts with: ``(refusal or None,
    its signed fields, item(code, reason, signer) -> AuditItem, signer name)``. A refusal:
    unsigned, a key not in ``keys`` (``not_among`` says which keys), fields that do not
    read (``fields_of(rec)``) or a signature that does not verify."""
    applied = bool(_get(rec, 'applied', False))
    kid, sig = _get(rec, 'key_id', ''), _get(rec, 'signature', b'')

    def item(code='', reason='', signer=''):
        return AuditItem(kind, idx, applied, not code, code, reason,
                         kid if isinstance(kid, str) else '', signer)
    if _blank(sig) or _blank(kid) or not isinstance(kid, str):
        return item(UNSIGNED, f'{kind} is not signed'), None, item, ''
    entry = keys.get(kid)
    if entry is None:
        return item(UNKNOWN_KEY, f'key {kid[:64]!r} {not_among}'), None, item, ''
    try:
        f = fields_of(rec)
        why = _check_sig(entry[1], sig, signed_bytes(f, kid))
    except (EncodingError, TypeError, ValueError, KeyError, AttributeError) as exc:
        return item(MALFORMED, str(exc), entry[0]), None, item, entry[0]
    if why:
        return item(BAD_SIGNATURE, why, entry[0]), None, item, entry[0]
    return None, f, item, entry[0]


def verify_bag_signatures(setpoints, requests=(), *, admission_keys, requester_keys=(),
                          window_s: float | None = None) -> SignatureAudit:
    """Verify the signatures of recorded setpoints (and requests) with out-of-band keys.

    Parameters
    ----------
    setpoints : iterable of mapping
        In recording order. Each: the :class:`~inv_auth.signed.SetpointFields`
        names (``segments`` as ``((step, (p, q)), ...)``), ``key_id``,
        ``signature`` (bytes) and ``applied`` (bool: the controller accepted it).
    requests : iterable of mapping
        Each: the :class:`~inv_auth.signed.RequestFields` names, ``key_id``,
        ``signature``, optional ``received_ns`` (node clock at receipt, ns) and
        ``applied`` (it led to a setpoint). Empty: requests are not audited and
        setpoints are not tied to requests.
    admission_keys : public key or iterable/mapping of public keys
        Keys whose setpoint signatures are accepted.
    requester_keys : iterable/mapping of public keys
        Operators and the dispatcher.
    window_s : float or None
        Request window for the ``received_ns`` check (None: not checked).

    Returns
    -------
    SignatureAudit
    """
    if not isinstance(admission_keys, (list, tuple, set, Mapping)):
        admission_keys = [admission_keys]
    adm = trusted_key_map(admission_keys)
    req_keys = trusted_key_map(requester_keys)
    items = []
    verified_requests = set()
    seen_nonces = set()
    requests = list(requests)
    for idx, rec in enumerate(requests):
        op = _get(rec, 'reservation_op', '')
        refusal, f, item, signer = _signed_record(
            'request', idx, rec, req_keys, 'is not among the requester keys',
            lambda r, op=op: _reservation_fields(r, op) if op else _fields_of(RequestFields, r))
        if refusal is not None:
            items.append(refusal)
            continue
        kid = _get(rec, 'key_id', '')
        nonce = as_bytes(f.nonce, 'nonce')
        if nonce in seen_nonces:
            items.append(item(REPLAYED, f'nonce {nonce.hex()} appears again (a replayed request)',
                              signer))
            continue
        seen_nonces.add(nonce)
        received = _get(rec, 'received_ns')
        if window_s is not None and received is not None:
            age = int(received) - f.stamp_ns
            if age > window_s * 1e9:
                items.append(item(EXPIRED, f'received {age * 1e-9:.3f} s after signing', signer))
                continue
            if -age > window_s * 1e9:
                items.append(item(FUTURE, f'received {-age * 1e-9:.3f} s before its stamp',
                                  signer))
                continue
        verified_requests.add((kid, nonce))
        items.append(item(signer=signer))

    last_seq: dict[str, int] = {}
    for idx, rec in enumerate(setpoints):
        refusal, f, item, signer = _signed_record(
            'setpoint', idx, rec, adm, 'is not an admission key',
            lambda r: _fields_of(SetpointFields, r))
        if refusal is not None:
            items.append(refusal)
            continue
        kid = _get(rec, 'key_id', '')
        if f.sequence <= last_seq.get(kid, -1):
            items.append(item(REPLAYED, f'sequence {f.sequence} is not newer than '
                              f'{last_seq[kid]} (a replayed setpoint)', signer))
            continue
        last_seq[kid] = f.sequence
        if requests and (f.request_key_id, as_bytes(f.request_nonce)) not in verified_requests:
            items.append(item(UNAUTHORISED, 'no verified signed request with key '
                              f'{f.request_key_id!r} and nonce {as_bytes(f.request_nonce).hex()} '
                              'was recorded', signer))
            continue
        items.append(item(signer=signer))
    return SignatureAudit(tuple(items))

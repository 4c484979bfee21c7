"""Signature audit of a recording: every applied setpoint signed by the admission key.

Keys come from files the auditor names (out of band: ``--keys DIR`` or
``--admission-pub FILE`` / ``--operator-pub FILE``), never from the bag. The
records are the bag's ``setpoint``, ``setpoint_ack`` and ``decisions`` messages
(:func:`inv_bag.bagdata.load_run`); the check is
:func:`inv_auth.signature_audit.verify_bag_signatures` (docs/security.md §6).
"""

from __future__ import annotations

from pathlib import Path

from inv_auth.keys import key_id, load_public_key, load_trusted_keys
from inv_auth.signature_audit import verify_bag_signatures

__all__ = ['audit_keys', 'signature_records', 'audit_signatures']


def audit_keys(keys_dir=None, admission_pub=(), requester_pubs=()) -> tuple:
    """``(admission public keys, requester public keys)`` from files.

    ``keys_dir``: ``DIR/admission.pub`` and every ``DIR/trusted/*.pub``; the other
    arguments add files. Raises KeyFileError (one line) for an unreadable key.
    """
    adm, req = [], {}
    if keys_dir:
        d = Path(keys_dir).expanduser()
        adm.append(load_public_key(d / 'admission.pub', what='admission public key'))
        for kid, (name, pub) in load_trusted_keys(d / 'trusted').items():
            req[kid] = (name, pub)
        if (d / 'dispatchers').is_dir():      # fleet: signers of the reservation ops
            for kid, (name, pub) in load_trusted_keys(d / 'dispatchers').items():
                req.setdefault(kid, (name, pub))
    for f in admission_pub or ():
        adm.append(load_public_key(f, what='admission public key'))
    for f in requester_pubs or ():
        pub = load_public_key(f, what='requester public key')
        req[key_id(pub)] = (Path(f).stem, pub)
    if not adm:
        raise ValueError('the signature audit needs the admission public key: --keys DIR or '
                         '--admission-pub FILE')
    return adm, req


def signature_records(run) -> tuple:
    """``(setpoints, requests)`` records for verify_bag_signatures from a RunData.

    A setpoint is *applied* when the controller acknowledged its certificate id as
    accepted: the first recorded setpoint with that id (a republished copy is not
    the one it applied). A request is *applied* when its decision was scheduled and
    the setpoint was acknowledged as accepted.
    """
    accepted = {a['id'] for a in run.acks if a['accepted']}
    setpoints, taken = [], set()
    for sp in run.setpoints:
        a = sp.get('auth')
        if a is None:
            continue
        cid = sp['cert_id']
        applied = cid in accepted and cid not in taken
        if applied:
            taken.add(cid)
        setpoints.append({**a, 'applied': applied})
    requests = []
    for d in run.decisions:
        a = d.get('auth')
        if a is None:
            continue
        requests.append({**a, 'applied': bool(d['scheduled']) and d['cert_id'] in accepted})
    return setpoints, requests


def audit_signatures(run, admission_keys, requester_keys=(), *, window_s=None):
    """The SignatureAudit of ``run`` (fails when an applied setpoint does not verify)."""
    setpoints, requests = signature_records(run)
    return verify_bag_signatures(setpoints, requests, admission_keys=admission_keys,
                                 requester_keys=requester_keys, window_s=window_s)

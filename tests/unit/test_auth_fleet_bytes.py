"""Signed fleet messages: the reservation (two-phase commit) and fleet-request bytes against
an independent encoder written from docs/security.md §4b, and every refusal of their
verifiers (the one NonceVerifier)."""

from __future__ import annotations

import dataclasses
import hashlib
import struct

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.signed import (FleetRequestFields, RequestFields, ReservationFields, sign,
                             signed_bytes)
from inv_auth.noncestore import NonceStore
from inv_auth.verifiers import (BAD_SIGNATURE, EXPIRED, FUTURE, MALFORMED, REPLAYED, UNKNOWN_KEY,
                             UNSIGNED, WRONG_NAMESPACE, NonceVerifier)

NOW = 1_765_000_000_000_000_000          # ns
S = 1_000_000_000


def _kid(priv) -> str:
    raw = priv.public_key().public_bytes(serialization.Encoding.Raw,
                                         serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:32]


def _s(x: str) -> bytes:
    b = x.encode('utf-8')
    return struct.pack('>I', len(b)) + b


def _independent_reservation(kid, ns, op, txn, p, q, mode, plan, t_sw, dl, step, nonce,
                             stamp):
    """docs/security.md §4b, reservation layout v2, written out with struct only."""
    return (b'INV-SUITE/RESERVE-SETPOINT\x00' + struct.pack('>H', 2) + _s(kid) + _s(ns)
            + bytes([op]) + _s(txn) + struct.pack('>dd', p, q) + _s(mode) + bytes([plan])
            + struct.pack('>ddQ', t_sw, dl, step) + struct.pack('>I', len(nonce)) + nonce
            + struct.pack('>q', stamp))


def _independent_fleet(kid, ns, p, q, mode, plan, dry, nonce, stamp):
    return (b'INV-SUITE/REQUEST-FLEET\x00' + struct.pack('>H', 1) + _s(kid) + _s(ns)
            + struct.pack('>dd', p, q) + _s(mode) + bytes([plan, dry])
            + struct.pack('>I', len(nonce)) + nonce + struct.pack('>q', stamp))


@pytest.fixture(scope='module')
def disp():
    return ed25519.Ed25519PrivateKey.generate()


@pytest.fixture(scope='module')
def other():
    return ed25519.Ed25519PrivateKey.generate()


def _res(disp, now=NOW, **kw):
    base = dict(op=2, txn_id='txn-1', p_ref=500.0, q_ref=-20.0, mode='sampled',
                switch_time=1765000003.5, deadline=1765000003.0, switch_step=0,
                namespace='/inv1')
    base.update(kw)
    return sign(disp, ReservationFields(**base), now_ns=now)


def _rv(disp, **kw):
    return NonceVerifier(ReservationFields, {'d': ('dispatcher', disp.public_key())},
                         kw.pop('window_s', 10.0), kw.pop('nonce_store', None),
                         namespace=kw.pop('namespace', '/inv1'), **kw)


def test_reservation_bytes_match_the_documented_layout(disp):
    nonce = bytes(range(16))
    kid = _kid(disp)
    for plan in (False, True):
        f = ReservationFields(op=1, txn_id='txn-ä', p_ref=-0.0, q_ref=1e300, mode='',
                              plan=plan, switch_time=1.25, deadline=-3.5,
                              switch_step=2**64 - 1, namespace='/inv1', nonce=nonce,
                              stamp_ns=-7)
        assert signed_bytes(f, kid) == _independent_reservation(
            kid, '/inv1', 1, 'txn-ä', -0.0, 1e300, '', int(plan), 1.25, -3.5, 2**64 - 1,
            nonce, -7)
    s = _res(disp)
    # the signature verifies with the public key over the independently built bytes
    disp.public_key().verify(s.signature, _independent_reservation(
        _kid(disp), '/inv1', 2, 'txn-1', 500.0, -20.0, 'sampled', 0, 1765000003.5,
        1765000003.0, 0, s.fields.nonce, NOW))
    p = _res(disp, plan=True)
    disp.public_key().verify(p.signature, _independent_reservation(
        _kid(disp), '/inv1', 2, 'txn-1', 500.0, -20.0, 'sampled', 1, 1765000003.5,
        1765000003.0, 0, p.fields.nonce, NOW))


def test_fleet_request_bytes_match_the_documented_layout(disp):
    nonce = b'\xff' * 20
    f = FleetRequestFields(p_total=1600.0, q_total=-100.0, mode='sampled', plan=True,
                           dry_run=False, namespace='/fleet', nonce=nonce, stamp_ns=NOW)
    kid = _kid(disp)
    assert signed_bytes(f, kid) == _independent_fleet(
        kid, '/fleet', 1600.0, -100.0, 'sampled', 1, 0, nonce, NOW)


def test_genuine_reservation_is_accepted_once(disp):
    v = _rv(disp)
    s = _res(disp)
    assert v.verify(s.fields, s.key_id, s.signature, NOW + S) is None
    r = v.verify(s.fields, s.key_id, s.signature, NOW + S)
    assert r.code == REPLAYED


@pytest.mark.parametrize('field,value', [
    ('op', 3), ('txn_id', 'txn-2'), ('p_ref', 500.0000001), ('q_ref', 20.0), ('mode', ''),
    ('plan', True), ('switch_time', 1765000004.5), ('deadline', 1765000003.25), ('switch_step', 7),
    ('namespace', '/inv2'), ('nonce', bytes(16)), ('stamp_ns', NOW + 1)])
def test_every_signed_field_is_covered(disp, field, value):
    s = _res(disp)
    tampered = dataclasses.replace(s.fields, **{field: value})
    r = _rv(disp, namespace=None).verify(tampered, s.key_id, s.signature, NOW)
    assert r is not None and r.code == BAD_SIGNATURE


def test_reservation_refusals(disp, other):
    v = _rv(disp)
    s = _res(disp)
    f = s.fields
    assert v.verify(f, '', b'', NOW).code == UNSIGNED            # never open (no dry run)
    assert v.verify(f, s.key_id, b'', NOW).code == UNSIGNED
    assert v.verify(f, '', s.signature, NOW).code == UNSIGNED
    forged = _res(other)
    assert v.verify(forged.fields, forged.key_id, forged.signature, NOW).code == UNKNOWN_KEY
    # a signature by another key under the dispatcher's key id: forged
    assert v.verify(forged.fields, s.key_id, forged.signature, NOW).code == BAD_SIGNATURE
    assert v.verify(f, s.key_id, s.signature[:63], NOW).code == BAD_SIGNATURE
    assert v.verify(f, s.key_id, bytes(64), NOW).code == BAD_SIGNATURE
    w = _res(disp, namespace='/inv2')
    assert v.verify(w.fields, w.key_id, w.signature, NOW).code == WRONG_NAMESPACE
    old = _res(disp, now=NOW - 11 * S)
    assert v.verify(old.fields, old.key_id, old.signature, NOW).code == EXPIRED
    fut = _res(disp, now=NOW + 3 * S)
    assert v.verify(fut.fields, fut.key_id, fut.signature, NOW).code == FUTURE
    bad = dataclasses.replace(f, p_ref=float('nan'))
    assert v.verify(bad, s.key_id, s.signature, NOW).code == MALFORMED
    bad = dataclasses.replace(f, op=256)
    assert v.verify(bad, s.key_id, s.signature, NOW).code == MALFORMED
    bad = dataclasses.replace(f, plan=1)                # not a bool: no encoding
    assert v.verify(bad, s.key_id, s.signature, NOW).code == MALFORMED
    # none of the refusals burnt the genuine nonce
    assert v.verify(f, s.key_id, s.signature, NOW) is None


def test_signature_kinds_are_not_interchangeable(disp):
    """A dispatcher-signed request_setpoint is not a reservation and vice versa (tags)."""
    req = sign(disp, RequestFields(p_ref=500.0, q_ref=-20.0, namespace='/inv1'),
                       now_ns=NOW)
    res = _res(disp)
    rv = _rv(disp)
    spoof = dataclasses.replace(res.fields, nonce=req.fields.nonce, stamp_ns=NOW)
    assert rv.verify(spoof, req.key_id, req.signature, NOW).code == BAD_SIGNATURE
    qv = NonceVerifier(RequestFields, {'d': ('dispatcher', disp.public_key())}, namespace='/inv1')
    spoof = dataclasses.replace(req.fields, nonce=res.fields.nonce)
    assert qv.verify(spoof, res.key_id, res.signature, NOW).code == BAD_SIGNATURE


def test_nonce_store_shared_with_requests_survives_restart(tmp_path, disp):
    path = tmp_path / 'n'
    s = _res(disp)
    with NonceStore(path) as store:
        assert _rv(disp, nonce_store=store).verify(s.fields, s.key_id, s.signature, NOW) is None
    with NonceStore(path) as store:                 # the admission restarted
        assert _rv(disp, nonce_store=store).verify(
            s.fields, s.key_id, s.signature, NOW).code == REPLAYED
        # the same store also refuses the nonce under the request verifier
        req = sign(disp, RequestFields(p_ref=1.0, q_ref=0.0, namespace='/inv1',
                                               nonce=s.fields.nonce), now_ns=NOW)
        qv = NonceVerifier(RequestFields, {'d': ('dispatcher', disp.public_key())}, 10.0, store,
                             namespace='/inv1')
        assert qv.verify(req.fields, req.key_id, req.signature, NOW).code == REPLAYED


def test_fleet_request_verifier(disp, other):
    v = NonceVerifier(FleetRequestFields, {'o': ('operator', disp.public_key())},
                      namespace='/fleet')
    dry = FleetRequestFields(p_total=1.0, q_total=2.0, dry_run=True, nonce=None, stamp_ns=0)
    assert v.verify(dry, '', b'', NOW) is None                      # open dry run
    assert NonceVerifier(FleetRequestFields, {}, require_signed_dry_run=True).verify(
        dry, '', b'', NOW).code == UNSIGNED
    apply = dataclasses.replace(dry, dry_run=False)
    assert v.verify(apply, '', b'', NOW).code == UNSIGNED
    s = sign(disp, FleetRequestFields(p_total=1600.0, q_total=-100.0), now_ns=NOW)
    assert v.verify(s.fields, s.key_id, s.signature, NOW) is None
    assert v.verify(s.fields, s.key_id, s.signature, NOW).code == REPLAYED
    t = dataclasses.replace(s.fields, p_total=1e6)
    assert v.verify(t, s.key_id, s.signature, NOW).code == BAD_SIGNATURE
    o = sign(other, FleetRequestFields(p_total=1.0, q_total=0.0), now_ns=NOW)
    assert v.verify(o.fields, o.key_id, o.signature, NOW).code == UNKNOWN_KEY
    w = sign(disp, FleetRequestFields(p_total=1.0, q_total=0.0,
                                                    namespace='/other'), now_ns=NOW)
    assert v.verify(w.fields, w.key_id, w.signature, NOW).code == WRONG_NAMESPACE
    e = sign(disp, FleetRequestFields(p_total=1.0, q_total=0.0),
                           now_ns=NOW - 60 * S)
    assert v.verify(e.fields, e.key_id, e.signature, NOW).code == EXPIRED

"""Signed setpoint requests: the exact bytes (against an independent encoder written
from docs/security.md), and every refusal of the admission's verifier."""

from __future__ import annotations

import dataclasses
import hashlib
import struct
import threading

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.noncestore import NonceStore
from inv_auth.signed import (FleetRequestFields, RequestFields, ReservationFields, sign,
                             signed_bytes)
from inv_auth.verifiers import (BAD_SIGNATURE, EXPIRED, FUTURE, MALFORMED, REPLAYED, UNKNOWN_KEY,
                             UNSIGNED, WRONG_NAMESPACE, NonceVerifier)

NOW = 1_765_000_000_000_000_000          # ns, an arbitrary fixed "now"
S = 1_000_000_000


def _raw(pub) -> bytes:
    return pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def _independent_key_id(priv) -> str:
    return hashlib.sha256(_raw(priv.public_key())).hexdigest()[:32]


def _independent_bytes(kid, ns, p, q, mode, plan, dry, nonce, stamp) -> bytes:
    """docs/security.md, request layout v1, written out with struct only."""
    def s(x: str) -> bytes:
        b = x.encode('utf-8')
        return struct.pack('>I', len(b)) + b
    return (b'INV-SUITE/REQUEST-SETPOINT\x00' + struct.pack('>H', 1) + s(kid) + s(ns)
            + struct.pack('>d', p) + struct.pack('>d', q) + s(mode)
            + bytes([plan, dry]) + struct.pack('>I', len(nonce)) + nonce + struct.pack('>q', stamp))


@pytest.fixture(scope='module')
def op():
    return ed25519.Ed25519PrivateKey.generate()


@pytest.fixture(scope='module')
def other():
    return ed25519.Ed25519PrivateKey.generate()


def _verifier(op, **kw):
    kw.setdefault('namespace', '/inverter')
    return NonceVerifier(RequestFields, {'x': ('operator', op.public_key())},
                         kw.pop('window_s', 10.0), kw.pop('nonce_store', None), **kw)


def _signed(op, **kw):
    f = RequestFields(p_ref=kw.pop('p', 3000.0), q_ref=kw.pop('q', -600.0), **kw)
    return sign(op, f, now_ns=NOW)


# ------------------------------------------------------------------ the bytes

@pytest.mark.parametrize('p, q, mode, plan, dry, ns', [
    (3000.0, -600.0, 'sampled', False, False, '/inverter'),
    (-0.0, 1e-300, '', True, True, '/fleet/inv2'),
    (float('inf'), -1e308, 'continuous', False, True, '/ünï'),
])
def test_bytes_match_the_documented_layout(op, p, q, mode, plan, dry, ns):
    nonce = bytes(range(16, 40))
    f = RequestFields(p, q, mode, plan, dry, ns, nonce, NOW - 5)
    kid = _independent_key_id(op)
    want = _independent_bytes(kid, ns, p, q, mode, plan, dry, nonce, NOW - 5)
    assert signed_bytes(f, kid) == want
    sr = sign(op, f)
    assert sr.key_id == kid
    op.public_key().verify(sr.signature, want)          # raises if it does not verify


def test_sign_fills_a_fresh_nonce_and_the_stamp(op):
    a = sign(op, RequestFields(1.0, 2.0), now_ns=NOW)
    b = sign(op, RequestFields(1.0, 2.0), now_ns=NOW)
    assert len(a.fields.nonce) >= 16 and a.fields.nonce != b.fields.nonce
    assert a.fields.stamp_ns == NOW
    assert sign(op, RequestFields(1.0, 2.0)).fields.stamp_ns > NOW - 10 ** 18


@pytest.mark.parametrize('bad', [dict(p_ref=float('nan')), dict(q_ref=float('nan')),
                                 dict(p_ref='3000'), dict(nonce=b'short'), dict(nonce=b'x' * 65),
                                 dict(mode=3), dict(dry_run=1), dict(stamp_ns=2 ** 63)])
def test_unencodable_fields_are_refused_at_signing(op, bad):
    f = dataclasses.replace(RequestFields(1.0, 2.0, nonce=b'n' * 16, stamp_ns=NOW), **bad)
    with pytest.raises(ValueError):
        sign(op, f)


# ------------------------------------------------------------------ verdicts

def test_signed_request_is_accepted(op):
    sr = _signed(op)
    assert _verifier(op).verify(sr.fields, sr.key_id, sr.signature, NOW) is None


@pytest.mark.parametrize('name, value', [
    ('p_ref', 3000.0000000001), ('q_ref', -600.5), ('mode', 'paper'), ('plan', True),
    ('dry_run', True), ('namespace', '/inverter2'), ('nonce', b'\x00' * 16), ('stamp_ns', NOW + 1),
])
def test_every_field_changed_after_signing_is_a_bad_signature(op, name, value):
    sr = _signed(op, mode='sampled')
    forged = dataclasses.replace(sr.fields, **{name: value})
    v = _verifier(op, namespace=None)           # so that a namespace change reaches the signature
    r = v.verify(forged, sr.key_id, sr.signature, NOW)
    assert r is not None and r.code == BAD_SIGNATURE, r
    assert v.verify(sr.fields, sr.key_id, sr.signature, NOW) is None   # the original still passes


def test_every_bit_of_the_signature_matters(op):
    sr = _signed(op)
    v = _verifier(op)
    for i in range(0, 64 * 8, 7):
        sig = bytearray(sr.signature)
        sig[i // 8] ^= 1 << (i % 8)
        assert v.verify(sr.fields, sr.key_id, bytes(sig), NOW).code == BAD_SIGNATURE
    assert v.verify(sr.fields, sr.key_id, sr.signature[:63], NOW).code == BAD_SIGNATURE
    assert v.verify(sr.fields, sr.key_id, sr.signature + b'\0', NOW).code == BAD_SIGNATURE


def test_forged_by_another_key_under_the_operators_key_id(op, other):
    sr = _signed(op)
    forged = sign(other, sr.fields)
    r = _verifier(op).verify(sr.fields, sr.key_id, forged.signature, NOW)
    assert r.code == BAD_SIGNATURE


def test_unknown_key(op, other):
    sr = _signed(other)
    assert _verifier(op).verify(sr.fields, sr.key_id, sr.signature, NOW).code == UNKNOWN_KEY


@pytest.mark.parametrize('kid, sig', [('', b''), (None, None), ('abc', b''), ('', b'x' * 64)])
def test_unsigned(op, kid, sig):
    sr = _signed(op)
    assert _verifier(op).verify(sr.fields, kid, sig, NOW).code == UNSIGNED


def test_wrong_namespace_is_refused_even_when_authentic(op):
    sr = _signed(op, namespace='/inv2')
    assert _verifier(op, namespace='/inverter').verify(
        sr.fields, sr.key_id, sr.signature, NOW).code == WRONG_NAMESPACE
    assert _verifier(op, namespace='inv2/').verify(
        sr.fields, sr.key_id, sr.signature, NOW) is None


@pytest.mark.parametrize('age_ns, code', [
    (10 * S, None), (10 * S + 1, EXPIRED), (3600 * S, EXPIRED),
    (-2 * S, None), (-2 * S - 1, FUTURE), (-3600 * S, FUTURE),
])
def test_window_boundaries(op, age_ns, code):
    sr = _signed(op)
    r = _verifier(op, window_s=10.0, max_future_s=2.0).verify(
        sr.fields, sr.key_id, sr.signature, NOW + age_ns)
    assert (r.code if r else None) == code


def test_replayed_in_one_verifier(op):
    sr = _signed(op)
    v = _verifier(op)
    assert v.verify(sr.fields, sr.key_id, sr.signature, NOW) is None
    for later in (0, S, 9 * S):
        assert v.verify(sr.fields, sr.key_id, sr.signature, NOW + later).code == REPLAYED


def test_replayed_across_a_verifier_restart(op, tmp_path):
    path = tmp_path / 'nonces'
    sr = _signed(op)
    with NonceStore(path) as store:
        assert _verifier(op, nonce_store=store).verify(sr.fields, sr.key_id, sr.signature,
                                                       NOW) is None
    with NonceStore(path) as store:                         # the admission restarted
        v = _verifier(op, nonce_store=store)
        assert v.verify(sr.fields, sr.key_id, sr.signature, NOW + S).code == REPLAYED
        fresh = _signed(op)
        assert v.verify(fresh.fields, fresh.key_id, fresh.signature, NOW + S) is None


def test_refused_requests_do_not_consume_the_nonce(op):
    sr = _signed(op)
    v = _verifier(op)
    tampered = dataclasses.replace(sr.fields, p_ref=1.0)
    assert v.verify(tampered, sr.key_id, sr.signature, NOW).code == BAD_SIGNATURE
    assert v.verify(sr.fields, sr.key_id, sr.signature, NOW + 20 * S).code == EXPIRED
    assert v.verify(sr.fields, sr.key_id, sr.signature, NOW) is None


def test_concurrent_copies_of_one_request_are_accepted_once(op):
    sr = _signed(op)
    v = _verifier(op)
    results, barrier = [], threading.Barrier(8)

    def go():
        barrier.wait()
        for _ in range(20):
            results.append(v.verify(sr.fields, sr.key_id, sr.signature, NOW))
    threads = [threading.Thread(target=go) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(r is None for r in results) == 1
    assert all(r.code == REPLAYED for r in results if r is not None)


def test_dry_runs_are_open_unless_configured(op, other):
    f = RequestFields(1.0, 2.0, dry_run=True, nonce=b'n' * 16, stamp_ns=NOW)
    assert _verifier(op).verify(f, '', b'', NOW) is None
    assert _verifier(op).verify(f, '', b'', NOW + 3600 * S) is None     # no nonce, no window
    assert _verifier(op, require_signed_dry_run=True).verify(f, '', b'', NOW).code == UNSIGNED
    # a dry run that claims a signature is checked like any request
    sr = _signed(other, dry_run=True)
    assert _verifier(op).verify(sr.fields, sr.key_id, sr.signature, NOW).code == UNKNOWN_KEY
    # an unsigned request to apply is never open
    assert _verifier(op).verify(dataclasses.replace(f, dry_run=False), '', b'', NOW).code == UNSIGNED


@pytest.mark.parametrize('fields, kid, sig', [
    (RequestFields(float('nan'), 0.0, nonce=b'n' * 16, stamp_ns=NOW), 'x', b's' * 64),
    (RequestFields(1.0, 0.0, nonce=b'n' * 3, stamp_ns=NOW), 'x', b's' * 64),
    (RequestFields(1.0, 0.0, nonce=None, stamp_ns=None), 'x', b's' * 64),
    (RequestFields('1', 0.0, nonce=b'n' * 16, stamp_ns=NOW), 'x', b's' * 64),
    ('not fields', 'x', b's' * 64),
    (RequestFields(1.0, 0.0, nonce=b'n' * 16, stamp_ns=NOW), 'x', 'a string signature'),
    (RequestFields(1.0, 0.0, nonce=b'n' * 16, stamp_ns=NOW), 'x', [300] * 64),
    (RequestFields(1.0, 0.0, nonce=b'n' * 16, stamp_ns=NOW), 12, b's' * 64),
])
def test_malformed_inputs_are_refusals_never_exceptions(op, fields, kid, sig):
    v = _verifier(op)
    sr = _signed(op)
    r = v.verify(fields, sr.key_id if kid == 'x' else kid, sig, NOW)
    assert r is not None and r.code in (MALFORMED, UNSIGNED, BAD_SIGNATURE)


def test_byte_arrays_in_rclpy_forms_verify(op):
    import array
    sr = _signed(op)
    v = _verifier(op)
    f = dataclasses.replace(sr.fields, nonce=array.array('B', sr.fields.nonce))
    assert v.verify(f, sr.key_id, list(sr.signature), NOW) is None
    assert v.verify(sr.fields, sr.key_id, [bytes([b]) for b in sr.signature], NOW).code == REPLAYED


def test_attack_table_all_refused_signed_accepted(op, other):
    """The acceptance table: forged, replayed, tampered, expired, future, unknown, unsigned."""
    v = _verifier(op)
    good = [_signed(op, p=float(i)) for i in range(20)]
    attacks = []
    for sr in good:
        assert v.verify(sr.fields, sr.key_id, sr.signature, NOW) is None
        attacks += [
            (sr.fields, sr.key_id, sr.signature),                                   # replay
            (dataclasses.replace(sr.fields, p_ref=sr.fields.p_ref + 1), sr.key_id, sr.signature),
            (sr.fields, sr.key_id, sign(other, sr.fields).signature),       # forged
            (sr.fields, '', b''),                                                   # unsigned
        ]
        u = sign(other, dataclasses.replace(sr.fields, nonce=None))
        attacks.append((u.fields, u.key_id, u.signature))                           # unknown key
        old = sign(op, RequestFields(1.0, 1.0), now_ns=NOW - 60 * S)
        attacks.append((old.fields, old.key_id, old.signature))                     # expired
        fut = sign(op, RequestFields(1.0, 1.0), now_ns=NOW + 60 * S)
        attacks.append((fut.fields, fut.key_id, fut.signature))                     # future
    verdicts = [v.verify(*a, NOW) for a in attacks]
    assert all(r is not None for r in verdicts)
    codes = [r.code for r in verdicts]
    assert codes == [REPLAYED, BAD_SIGNATURE, BAD_SIGNATURE, UNSIGNED, UNKNOWN_KEY, EXPIRED,
                     FUTURE] * len(good)


def test_verifier_rejects_bad_configuration(op):
    for kw in (dict(window_s=0.0), dict(window_s=float('inf')), dict(window_s=-1.0),
               dict(max_future_s=-1.0), dict(window_s=True)):
        with pytest.raises(ValueError):
            _verifier(op, **kw)


def _random_fields(rng):
    import math
    import random as _r

    def num():
        k = rng.integers(5)
        if k == 0:
            return float(rng.choice([0.0, -0.0, 1e-308, -1e308, 5e-324, float('inf')]))
        v = float(rng.normal() * 10.0 ** int(rng.integers(-5, 300)))
        return v if math.isfinite(v) else 1.0
    alphabet = 'abcXYZ/_-ü€\u2603 ' + ''.join(chr(c) for c in range(0x20, 0x7f, 7))
    rnd = _r.Random(int(rng.integers(2 ** 31)))

    def text(n):
        return ''.join(rnd.choice(alphabet) for _ in range(n))
    return RequestFields(num(), num(), text(int(rng.integers(0, 12))), bool(rng.integers(2)),
                         bool(rng.integers(2)), '/' + text(int(rng.integers(1, 10))).strip('/'),
                         bytes(rng.integers(0, 256, int(rng.integers(16, 65)), dtype='u1')),
                         int(rng.integers(-2 ** 62, 2 ** 62)))


def test_random_requests_encode_as_documented_and_any_change_is_caught(op):
    import numpy as np
    rng = np.random.default_rng(14)
    v = NonceVerifier(RequestFields, [op.public_key()], 1e9, max_future_s=1e9)    # window wide open
    names = [f.name for f in dataclasses.fields(RequestFields)]
    for _ in range(300):
        f = _random_fields(rng)
        sr = sign(op, f)
        kid = sr.key_id
        g = sr.fields
        assert signed_bytes(g, kid) == _independent_bytes(
            kid, g.namespace, g.p_ref, g.q_ref, g.mode, g.plan, g.dry_run, g.nonce, g.stamp_ns)
        name = names[int(rng.integers(len(names)))]
        old = getattr(g, name)
        if isinstance(old, bool):
            new = not old
        elif isinstance(old, float):
            new = float(np.nextafter(old, np.inf)) if np.isfinite(old) else -old   # one ulp
        elif isinstance(old, int):
            new = old + 1
        elif isinstance(old, bytes):
            new = bytes([old[0] ^ 1]) + old[1:]
        else:
            new = old + 'x'
        assert v.verify(dataclasses.replace(g, **{name: new}), kid, sr.signature,
                        g.stamp_ns).code == BAD_SIGNATURE, name
        assert v.verify(g, kid, sr.signature, g.stamp_ns) is None


@pytest.mark.parametrize('fields_type, fields, how', [
    (RequestFields, RequestFields(1.0, 2.0), './run keys add-operator NAME PUB'),
    (FleetRequestFields, FleetRequestFields(1.0, 2.0), './run keys add-operator NAME PUB'),
    (ReservationFields, ReservationFields(1, 'txn', 1.0, 2.0), './run keys add-dispatcher NAME PUB'),
])
def test_an_unknown_key_refusal_says_how_to_trust_a_key(fields_type, fields, how):
    stranger = ed25519.Ed25519PrivateKey.generate()
    s = sign(stranger, fields, now_ns=NOW)
    r = NonceVerifier(fields_type, {}).verify(s.fields, s.key_id, s.signature, NOW)
    assert r.code == UNKNOWN_KEY and how in r.message and 'restart' in r.message, r

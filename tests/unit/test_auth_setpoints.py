"""Signed setpoints (bytes against an independent encoder, every refusal of the
controller's verifier), the sequence counter and the nonce store's file."""

from __future__ import annotations

import dataclasses
import hashlib
import struct

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.noncestore import NonceStore
from inv_auth.sequence import SequenceCounter
from inv_auth.signed import SetpointFields, sign, signed_bytes
from inv_auth.verifiers import (BAD_SIGNATURE, EXPIRED, FUTURE, MALFORMED, REPLAYED, UNKNOWN_KEY,
                             UNSIGNED, WRONG_NAMESPACE, WRONG_PAIRING, SetpointVerifier)
from inv_core import PlantParams

NOW = 1_765_000_000_000_000_000
S = 1_000_000_000
GAIN = (0.08, 0.06, -0.02, 0.16)


@pytest.fixture(scope='module')
def adm():
    return ed25519.Ed25519PrivateKey.generate()


@pytest.fixture(scope='module')
def other():
    return ed25519.Ed25519PrivateKey.generate()


def _fields(**kw):
    base = dict(namespace='/inverter', pairing_token='tok-1', certificate_id='abcd-7',
                admitted=True, run_id=3, start_step=1200, p_ref=3000.0, q_ref=-600.0,
                gain=GAIN, ts=1e-3, params=PlantParams(), request_key_id='k' * 32,
                request_nonce=b'r' * 16)
    base.update(kw)
    return SetpointFields.single(**base)


_seq = iter(range(10, 10 ** 9))


def _signed(key, **kw):
    kw.setdefault('sequence', next(_seq))
    return sign(key, _fields(**kw), now_ns=NOW)


def _verifier(adm, **kw):
    kw.setdefault('namespace', '/inverter')
    kw.setdefault('pairing_token', 'tok-1')
    return SetpointVerifier(adm.public_key(), kw.pop('max_lateness_s', 1.0), **kw)


def _independent_bytes(kid, f) -> bytes:
    def s(x):
        b = x.encode('utf-8')
        return struct.pack('>I', len(b)) + b
    out = (b'INV-SUITE/SETPOINT\x00' + struct.pack('>H', 1) + s(kid) + s(f['ns']) + s(f['tok'])
           + struct.pack('>Qq', f['seq'], f['stamp']) + s(f['cid'])
           + bytes([f['admitted']]) + struct.pack('>IQ', f['run'], f['start'])
           + bytes([f['plan']]) + struct.pack('>I', len(f['segs'])))
    for st, p, q in f['segs']:
        out += struct.pack('>Qdd', st, p, q)
    out += struct.pack('>I4d', 4, *f['gain']) + struct.pack('>d', f['ts'])
    out += struct.pack('>I7d', 7, *f['params'])
    return out + s(f['rk']) + struct.pack('>I', len(f['rn'])) + f['rn']


@pytest.mark.parametrize('plan, segs', [
    (False, [(0, 3000.0, -600.0)]),
    (True, [(0, 1000.0, -100.0), (7, 2000.0, -300.0), (19, 3000.0, -600.0)]),
])
def test_bytes_match_the_documented_layout(adm, plan, segs):
    params = (0.12, 0.004, 314.0, 105.6, 114.4, 104.5, 115.5)
    f = SetpointFields('/inv2', 'tok', 'cid', True, 4, 99,
                       tuple((st, (p, q)) for st, p, q in segs), GAIN, 1e-3, params,
                       plan=plan, request_key_id='rk', request_nonce=b'n' * 16, sequence=77,
                       stamp_ns=NOW)
    raw = adm.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    kid = hashlib.sha256(raw).hexdigest()[:32]
    want = _independent_bytes(kid, dict(ns='/inv2', tok='tok', seq=77, stamp=NOW, cid='cid',
                                         admitted=1, run=4, start=99, plan=int(plan), segs=segs,
                                         gain=GAIN, ts=1e-3, params=params, rk='rk',
                                         rn=b'n' * 16))
    assert signed_bytes(f, kid) == want
    ss = sign(adm, f)
    adm.public_key().verify(ss.signature, want)


def test_plant_params_are_signed_in_the_documented_order(adm):
    p = PlantParams(r=0.2, l=0.005, omega=300.0, vg_min=100.0, vg_max=120.0, u_min=99.0,
                    u_max=121.0)
    f = _fields(params=p, sequence=5, stamp_ns=NOW)
    g = _fields(params=(0.2, 0.005, 300.0, 100.0, 120.0, 99.0, 121.0), sequence=5, stamp_ns=NOW)
    assert signed_bytes(f, 'k') == signed_bytes(g, 'k')
    assert struct.pack('>I7d', 7, 0.2, 0.005, 300.0, 100.0, 120.0, 99.0, 121.0) \
        in signed_bytes(f, 'k')


def test_signed_setpoint_is_accepted(adm):
    ss = _signed(adm)
    assert _verifier(adm).verify(ss.fields, ss.key_id, ss.signature, NOW) is None


_CHANGES = [('namespace', '/x'), ('pairing_token', 'tok-2'), ('certificate_id', 'abcd-8'),
            ('admitted', False), ('run_id', 4), ('start_step', 1199), ('plan', True),
            ('segments', ((0, (3000.0, -600.25)),)), ('segments', ((1, (3000.0, -600.0)),)),
            ('segments', ((0, (3000.0, -600.0)), (5, (1.0, 1.0)))),
            ('gain', (0.08, 0.06, -0.02, 0.1600001)), ('ts', 1.0001e-3),
            ('params', (0.12, 0.004, 314.0, 105.6, 114.4, 104.5, 115.6)),
            ('request_key_id', 'j' * 32), ('request_nonce', b'q' * 16),
            ('sequence', None), ('stamp_ns', NOW - 1)]


@pytest.mark.parametrize('name, value', _CHANGES)
def test_every_field_changed_after_signing_is_a_bad_signature(adm, name, value):
    ss = _signed(adm)
    if value is None:
        value = ss.fields.sequence + 1
    forged = dataclasses.replace(ss.fields, **{name: value})
    v = _verifier(adm, namespace=None, pairing_token=None)
    assert v.verify(forged, ss.key_id, ss.signature, NOW).code == BAD_SIGNATURE
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW) is None


def test_forged_unknown_and_unsigned(adm, other):
    ss = _signed(adm)
    v = _verifier(adm)
    forged = sign(other, ss.fields)
    assert v.verify(ss.fields, ss.key_id, forged.signature, NOW).code == BAD_SIGNATURE
    unknown = v.verify(forged.fields, forged.key_id, forged.signature, NOW)
    assert unknown.code == UNKNOWN_KEY
    # the refusal says how another admission key would be accepted
    assert 'admission_public_key_file' in unknown.message and 'restart' in unknown.message
    assert v.verify(ss.fields, '', b'', NOW).code == UNSIGNED
    assert v.verify(ss.fields, ss.key_id, b'', NOW).code == UNSIGNED
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW) is None


def test_authentic_but_for_another_suite_or_pairing(adm):
    a = _signed(adm, namespace='/inv2')
    b = _signed(adm, pairing_token='tok-other')
    v = _verifier(adm)
    assert v.verify(a.fields, a.key_id, a.signature, NOW).code == WRONG_NAMESPACE
    assert v.verify(b.fields, b.key_id, b.signature, NOW).code == WRONG_PAIRING


def test_republished_setpoint_is_replayed(adm):
    ss = _signed(adm)
    v = _verifier(adm)
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW) is None
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW + 1).code == REPLAYED


def test_sequence_must_strictly_grow(adm):
    v = _verifier(adm)
    s5, s4, s6 = (sign(adm, _fields(sequence=n), now_ns=NOW) for n in (5, 4, 6))
    assert v.verify(s5.fields, s5.key_id, s5.signature, NOW) is None
    assert v.verify(s4.fields, s4.key_id, s4.signature, NOW).code == REPLAYED
    assert v.verify(s6.fields, s6.key_id, s6.signature, NOW) is None
    assert v.last_sequence == 6


def test_consume_false_checks_without_using_the_sequence(adm):
    ss = _signed(adm)
    v = _verifier(adm)
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW, consume=False) is None
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW) is None
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW).code == REPLAYED


@pytest.mark.parametrize('delta, code', [(S, None), (S + 1, EXPIRED), (-2 * S, None),
                                         (-2 * S - 1, FUTURE)])
def test_lateness_in_seconds(adm, delta, code):
    ss = _signed(adm)
    r = _verifier(adm, max_lateness_s=1.0, max_future_s=2.0).verify(
        ss.fields, ss.key_id, ss.signature, NOW + delta)
    assert (r.code if r else None) == code


@pytest.mark.parametrize('step, code', [(None, None), (1200, None), (1205, None),
                                        (1206, EXPIRED), (10 ** 6, EXPIRED)])
def test_lateness_in_steps(adm, step, code):
    ss = _signed(adm)
    r = _verifier(adm, max_late_steps=5).verify(ss.fields, ss.key_id, ss.signature, NOW, step=step)
    assert (r.code if r else None) == code


def test_setpoint_recorded_before_a_controller_restart_is_refused(adm):
    ss = _signed(adm)                                        # signed at NOW
    v1 = _verifier(adm)
    assert v1.verify(ss.fields, ss.key_id, ss.signature, NOW) is None
    v2 = _verifier(adm, not_before_ns=NOW + 1)               # restarted, no state file
    r = v2.verify(ss.fields, ss.key_id, ss.signature, NOW + 2)
    assert r.code == REPLAYED
    fresh = sign(adm, _fields(sequence=1), now_ns=NOW + 2)   # even a low sequence
    assert v2.verify(fresh.fields, fresh.key_id, fresh.signature, NOW + 3) is None


def test_last_sequence_persists_across_restart_with_a_state_file(adm, tmp_path):
    path = tmp_path / 'setpoint.seq'
    ss = _signed(adm)
    assert _verifier(adm, state_path=path).verify(ss.fields, ss.key_id, ss.signature, NOW) is None
    v = _verifier(adm, state_path=path, fsync=True)
    assert v.last_sequence == ss.fields.sequence
    assert v.verify(ss.fields, ss.key_id, ss.signature, NOW).code == REPLAYED
    path.write_text('garbage\n')
    with pytest.raises(ValueError, match='does not hold an integer'):
        _verifier(adm, state_path=path)


@pytest.mark.parametrize('change', [dict(segments=()), dict(segments=((0, (float('nan'), 0.0)),)),
                                    dict(segments=((-1, (1.0, 0.0)),)), dict(segments='abc'),
                                    dict(segments=((0, 1.0, 0.0),)),
                                    dict(gain=(1.0, 2.0)), dict(params=(1.0,)),
                                    dict(run_id=2 ** 32), dict(start_step=-1), dict(admitted=None),
                                    dict(certificate_id=None), dict(ts='1e-3')])
def test_malformed_setpoints_are_refusals(adm, change):
    ss = _signed(adm)
    bad = dataclasses.replace(ss.fields, **change)
    r = _verifier(adm).verify(bad, ss.key_id, ss.signature, NOW)
    assert r is not None and r.code == MALFORMED, r
    with pytest.raises(ValueError):
        sign(adm, bad)


def test_attack_table_all_refused_signed_accepted(adm, other):
    v = _verifier(adm)
    verdicts = []
    for i in range(20):
        ss = sign(adm, _fields(sequence=1000 + i, p_ref=float(i)), now_ns=NOW)
        assert v.verify(ss.fields, ss.key_id, ss.signature, NOW) is None
        tampered = dataclasses.replace(ss.fields, segments=((0, (float(i) + 1, -600.0)),))
        forged = sign(other, ss.fields)
        late = sign(adm, _fields(sequence=5000 + i), now_ns=NOW - 5 * S)
        ahead = sign(adm, _fields(sequence=6000 + i), now_ns=NOW + 5 * S)
        verdicts += [v.verify(ss.fields, ss.key_id, ss.signature, NOW),
                     v.verify(tampered, ss.key_id, ss.signature, NOW),
                     v.verify(ss.fields, ss.key_id, forged.signature, NOW),
                     v.verify(forged.fields, forged.key_id, forged.signature, NOW),
                     v.verify(ss.fields, '', b'', NOW),
                     v.verify(late.fields, late.key_id, late.signature, NOW),
                     v.verify(ahead.fields, ahead.key_id, ahead.signature, NOW)]
    assert [r.code for r in verdicts] == [REPLAYED, BAD_SIGNATURE, BAD_SIGNATURE, UNKNOWN_KEY,
                                          UNSIGNED, EXPIRED, FUTURE] * 20


def test_sign_setpoint_takes_the_counter(adm):
    c = SequenceCounter(clock=lambda: 7)
    a = sign(adm, _fields(), counter=c, now_ns=NOW)
    b = sign(adm, _fields(), counter=c, now_ns=NOW)
    assert (a.fields.sequence, b.fields.sequence) == (7, 8)
    with pytest.raises(ValueError, match='SequenceCounter'):
        sign(adm, _fields())


# ------------------------------------------------------------------ sequence counter

def test_counter_grows_when_the_clock_steps_back_and_across_restart(tmp_path):
    t = {'now': 1000}
    path = tmp_path / 'seq'
    c = SequenceCounter(path, reserve_ns=100, clock=lambda: t['now'])
    got = [c.next() for _ in range(3)]
    assert got == [1000, 1001, 1002]
    t['now'] = 10                                    # the clock stepped back
    assert c.next() == 1003
    c2 = SequenceCounter(path, reserve_ns=100, clock=lambda: t['now'])   # restart
    assert c2.next() > 1003
    t['now'] = 10 ** 6                               # the clock jumps ahead: follow it
    assert c2.next() == 10 ** 6
    c3 = SequenceCounter(path, reserve_ns=100, clock=lambda: 5)
    assert c3.next() > 10 ** 6


# ------------------------------------------------------------------ nonce store file

def test_nonce_store_prunes_and_stays_bounded(tmp_path):
    path = tmp_path / 'nonces'
    with NonceStore(path, compact_min=10) as st:
        for i in range(200):
            assert st.check_and_add(i.to_bytes(16, 'big'), 1000 + i, prune_before_ns=1000 + i - 20)
        assert len(st) <= 21
    lines = path.read_text().splitlines()
    assert len(lines) <= 2 * 21 + 10
    with NonceStore(path) as st:
        assert (199).to_bytes(16, 'big') in st and (0).to_bytes(16, 'big') not in st


def test_nonce_store_ignores_a_torn_last_line_and_keeps_appending(tmp_path):
    path = tmp_path / 'nonces'
    with NonceStore(path) as st:
        st.check_and_add(b'a' * 16, 5)
    with open(path, 'a') as fh:
        fh.write('6 6262')                             # crash mid-write
    with NonceStore(path) as st:
        assert b'a' * 16 in st and len(st) == 1
        assert st.check_and_add(b'c' * 16, 7)
    with NonceStore(path) as st:
        assert len(st) == 2 and not st.check_and_add(b'c' * 16, 8)


def test_nonce_store_refuses_a_corrupt_file(tmp_path):
    path = tmp_path / 'nonces'
    path.write_text('5 6161\nnot a record\n7 6262\n')
    with pytest.raises(ValueError, match='line 2 is corrupt'):
        NonceStore(path)


def test_an_accepted_nonce_is_on_disk_before_check_and_add_returns(tmp_path):
    """A crash (no close, no flush at exit) right after acceptance must not forget it."""
    path = tmp_path / 'nonces'
    st = NonceStore(path)
    assert st.check_and_add(b'z' * 16, 42)
    assert path.read_text() == f'42 {(b"z" * 16).hex()}\n'      # still open: not closed yet
    crashed_restart = NonceStore(path)                           # a new process, same file
    assert not crashed_restart.check_and_add(b'z' * 16, 43)
    st.close()
    crashed_restart.close()

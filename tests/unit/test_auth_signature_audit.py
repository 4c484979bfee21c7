"""Signature audit over decoded records, keys given out of band."""

from __future__ import annotations

import dataclasses

import pytest
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.signature_audit import UNAUTHORISED, verify_bag_signatures
from inv_auth.signed import RequestFields, SetpointFields, read_fields, sign
from inv_auth.verifiers import BAD_SIGNATURE, EXPIRED, MALFORMED, REPLAYED, UNKNOWN_KEY, UNSIGNED

NOW = 1_765_000_000_000_000_000
S = 1_000_000_000
PARAMS = (0.12, 0.004, 314.0, 105.6, 114.4, 104.5, 115.5)


@pytest.fixture(scope='module')
def keys():
    return {n: ed25519.Ed25519PrivateKey.generate() for n in ('op', 'adm', 'evil')}


def _req_record(sr, **extra):
    d = dataclasses.asdict(sr.fields)
    d.update(key_id=sr.key_id, signature=sr.signature, received_ns=sr.fields.stamp_ns + 1000)
    d.update(extra)
    return d


def _sp_record(ss, applied=True, **extra):
    f = ss.fields
    d = dict(namespace=f.namespace, pairing_token=f.pairing_token,
             certificate_id=f.certificate_id, admitted=f.admitted, run_id=f.run_id,
             start_step=f.start_step, segments=f.segments, plan=f.plan,
             gain=list(f.gain), ts=f.ts, params=list(f.params), request_key_id=f.request_key_id,
             request_nonce=f.request_nonce, sequence=f.sequence, stamp_ns=f.stamp_ns,
             key_id=ss.key_id, signature=ss.signature, applied=applied)
    d.update(extra)
    return d


def _session(keys, n=5):
    reqs, sps = [], []
    for i in range(n):
        sr = sign(keys['op'], RequestFields(1000.0 + i, -100.0, 'sampled'),
                          now_ns=NOW + i * S)
        reqs.append(_req_record(sr, applied=True))
        f = SetpointFields.single(namespace='/inverter', pairing_token='t', certificate_id=f'c{i}',
                                  admitted=True, run_id=1, start_step=100 * i + 20,
                                  p_ref=1000.0 + i, q_ref=-100.0, gain=(0.08, 0.06, -0.02, 0.16),
                                  ts=1e-3, params=PARAMS, request_key_id=sr.key_id,
                                  request_nonce=sr.fields.nonce, sequence=10 + i,
                                  stamp_ns=NOW + i * S + 5000)
        sps.append(_sp_record(sign(keys['adm'], f)))
    return reqs, sps


def _audit(keys, reqs, sps, **kw):
    return verify_bag_signatures(sps, reqs, admission_keys=keys['adm'].public_key(),
                                 requester_keys=[keys['op'].public_key()], **kw)


def test_clean_session_passes(keys):
    reqs, sps = _session(keys)
    a = _audit(keys, reqs, sps, window_s=10.0)
    assert a.ok and all(i.verified for i in a.items) and len(a.items) == 10
    assert 'PASS' in a.summary()


@pytest.mark.parametrize('field, value', [('segments', ((0, (1000.5, -100.0)),)),
                                          ('segments', ((0, (1000.0, 0.0)),)), ('run_id', 2),
                                          ('start_step', 21), ('gain', [0.0, 0.0, 0.0, 0.0]),
                                          ('params', [0.13] + list(PARAMS[1:])),
                                          ('certificate_id', 'forged'), ('sequence', 99)])
def test_a_tampered_applied_setpoint_fails_the_audit(keys, field, value):
    reqs, sps = _session(keys)
    sps[0] = {**sps[0], field: value}
    a = _audit(keys, reqs, sps)
    assert not a.ok
    assert [(i.index, i.code) for i in a.failures] == [(0, BAD_SIGNATURE)]
    assert 'FAIL' in a.summary() and 'applied setpoint #0' in a.summary()


def test_refused_attacks_in_the_bag_are_reported_not_failed(keys):
    reqs, sps = _session(keys)
    forged = {**sps[1], 'segments': ((0, (9000.0, -100.0)),), 'applied': False}
    replay = {**sps[2], 'applied': False}
    unsigned = {**sps[3], 'signature': b'', 'key_id': '', 'applied': False}
    other = sign(keys['evil'], read_fields(SetpointFields, sps[4], by='name'))
    by_evil = {**sps[4], 'key_id': other.key_id, 'signature': other.signature, 'applied': False}
    a = _audit(keys, reqs, sps + [forged, replay, unsigned, by_evil])
    assert a.ok
    codes = [i.code for i in a.items if i.kind == 'setpoint'][5:]
    assert codes == [BAD_SIGNATURE, REPLAYED, UNSIGNED, UNKNOWN_KEY]


@pytest.mark.parametrize('mutate, code', [
    (lambda r: {**r, 'signature': b'', 'key_id': ''}, UNSIGNED),
    (lambda r: {**r, 'signature': bytes(64)}, BAD_SIGNATURE),
    (lambda r: {**r, 'p_ref': 1.0}, BAD_SIGNATURE),
    (lambda r: {**r, 'key_id': 'f' * 32}, UNKNOWN_KEY),
])
def test_requests_that_do_not_verify(keys, mutate, code):
    reqs, sps = _session(keys, 1)
    a = _audit(keys, [mutate(reqs[0])], sps)
    rq = [i for i in a.items if i.kind == 'request'][0]
    assert not rq.verified and rq.code == code
    # and the setpoint it authorised is now unauthorised, so the audit fails
    assert not a.ok and a.failures[0].code == UNAUTHORISED


def test_replayed_and_late_requests(keys):
    reqs, sps = _session(keys, 2)
    late = {**reqs[1], 'received_ns': reqs[1]['stamp_ns'] + 60 * S}
    a = _audit(keys, [reqs[0], reqs[0], late], sps, window_s=10.0)
    assert [i.code for i in a.items if i.kind == 'request'] == ['', REPLAYED, EXPIRED]
    assert [i.code for i in a.failures] == [UNAUTHORISED]      # setpoint 1 answers no valid request


def test_keys_come_from_the_caller_not_the_bag(keys):
    """A bag whose setpoints are signed by a key of its own choosing does not pass."""
    reqs, sps = _session(keys)
    resigned = []
    for r in sps:
        moved = {**r, 'segments': ((0, (7000.0, -100.0)),)}
        ss = sign(keys['evil'], read_fields(SetpointFields, moved, by='name'))
        resigned.append({**moved, 'key_id': ss.key_id, 'signature': ss.signature})
    a = _audit(keys, reqs, resigned)
    assert not a.ok and {i.code for i in a.failures} == {UNKNOWN_KEY}


def test_malformed_records_are_reported(keys):
    reqs, sps = _session(keys, 1)
    a = _audit(keys, reqs, [{**sps[0], 'segments': ((0, (float('nan'), 0.0)),)},
                                     {**sps[0], 'params': [1.0]}])
    assert [i.code for i in a.failures] == [MALFORMED, MALFORMED]


def test_without_requests_setpoints_are_checked_alone(keys):
    _, sps = _session(keys)
    a = verify_bag_signatures(sps, admission_keys=[keys['adm'].public_key()])
    assert a.ok and len(a.items) == 5

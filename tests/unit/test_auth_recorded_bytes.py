"""The signed byte layouts do not change: bytes and signatures recorded from fixed keys.

``tests/data/auth_signed_vectors.json`` was generated once, with the code of commit
65b1b90 (before the signed-message tables), from fixed Ed25519 seeds and fixed fields
of every signed message (requests, setpoints and plans, reservations, fleet requests),
and from filled ROS messages through each message converter of that time. Ed25519
signatures are deterministic, so the same key over the same bytes gives the same
signature: the code of today must produce every recorded byte string and signature
exactly, and verify each signature.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id
from inv_auth.signed import (FleetRequestFields, RequestFields, ReservationFields,
                             SetpointFields, read_fields, sign, signed_bytes)

VECTORS = json.loads((Path(__file__).parents[1] / 'data' / 'auth_signed_vectors.json').read_text())
KEYS = {n: ed25519.Ed25519PrivateKey.from_private_bytes(bytes.fromhex(s))
        for n, s in VECTORS['seeds'].items()}
P = (0.05, 1e-3, 314.159, 108.0, 112.0, 104.0, 116.0)
G = (0.01, -0.002, 0.003, 0.04)


def _dec(v):
    if isinstance(v, dict):
        return bytes.fromhex(v['hex']) if 'hex' in v else float(v['float'])
    if isinstance(v, list):
        return tuple(_dec(x) for x in v)
    return v


def _fields(case):
    """The recorded fields; a setpoint's segments were recorded as ``(step, p, q)`` (their
    order in the bytes) and are given in the fields' shape ``(step, (p, q))``."""
    d = {k: _dec(v) for k, v in case['fields'].items()}
    if 'segments' in d:
        d['segments'] = tuple((s, (p, q)) for s, p, q in d['segments'])
    return d


KINDS = {
    'request': ('operator', RequestFields),
    'setpoint': ('admission', SetpointFields),
    'reservation': ('dispatcher', ReservationFields),
    'fleet_request': ('operator', FleetRequestFields),
}
CASES = [(kind, i) for kind in KINDS for i in range(len(VECTORS[kind]))]


def test_the_keys_are_the_recorded_ones():
    assert {n: key_id(k) for n, k in KEYS.items()} == VECTORS['key_ids']


@pytest.mark.parametrize('kind,i', CASES)
def test_signing_recorded_fields_gives_the_recorded_bytes_and_signature(kind, i):
    case = VECTORS[kind][i]
    signer, fields_type = KINDS[kind]
    s = sign(KEYS[signer], fields_type(**_fields(case)))
    assert s.fields.namespace == case['signed_namespace']
    assert signed_bytes(s.fields, s.key_id).hex() == case['bytes']
    assert s.signature.hex() == case['signature']
    KEYS[signer].public_key().verify(bytes.fromhex(case['signature']), bytes.fromhex(case['bytes']))


# ------------------------------------------------------------------ from messages
pytest.importorskip('rclpy')
from inv_interfaces.msg import PlanSegment, Setpoint  # noqa: E402
from inv_interfaces.srv import RequestFleet, RequestSetpoint, ReserveSetpoint  # noqa: E402

from inv_admission import authorization  # noqa: E402
import signing as test_signing  # noqa: E402

N1, N2, N3 = bytes(range(16)), bytes(range(100, 164)), b'\xff' * 16
SEGMENTS = ((0, 1000.0, -100.0), (40, 5000.0, -1500.0), (95, 8000.0, -3000.0))


def _setpoint_msg(plan: bool) -> Setpoint:
    m = Setpoint()
    m.start_step, m.run_id, m.pairing_token = 77, 5, 'pair-1'
    c = m.certificate
    c.id, c.admitted, c.x_ref, c.gain, c.ts = 'cid-9', True, [8000.0, -3000.0], list(G), 1e-4
    for n, v in zip(('r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max'), P):
        setattr(c.params, n, v)
    if plan:
        m.segments = [PlanSegment(start_step=s, p_ref=p, q_ref=q) for s, p, q in SEGMENTS]
    m.request_key_id, m.request_nonce = VECTORS['key_ids']['operator'], list(N2)
    return m


def _recorded(converter, plan=None):
    return next(m for m in VECTORS['messages']
                if m['converter'].startswith(converter) and m.get('plan') == plan)


def _controller_bytes(m) -> bytes:
    """What the controller verifies: the signed bytes of the fields it reads from ``m``."""
    return signed_bytes(read_fields(SetpointFields, m), m.key_id)


@pytest.mark.parametrize('plan', [False, True])
def test_a_setpoint_signed_by_the_test_helper_reads_back_to_the_recorded_bytes(plan):
    rec = _recorded('tests/signing.py', plan)
    m = test_signing.sign_setpoint_msg(_setpoint_msg(plan), KEYS['admission'], '/inverter',
                                       sequence=1000 + plan, stamp_ns=2000 + plan)
    assert bytes(m.signature).hex() == rec['signature']
    assert _controller_bytes(m).hex() == rec['bytes']


class _FixedAdmission:
    """An admission's signing with a fixed sequence and stamp (the recorded ones)."""

    namespace, pairing_token = '/inv7', 'pair-1'

    def __init__(self, plan):
        self.plan = plan

    def sign_setpoint(self, fields):
        import dataclasses
        return sign(KEYS['admission'], dataclasses.replace(
            fields, namespace=self.namespace, pairing_token=self.pairing_token,
            sequence=3000 + self.plan, stamp_ns=4000 + self.plan))


class _Request:
    key_id, nonce = VECTORS['key_ids']['operator'], list(N2)


@pytest.mark.parametrize('plan', [False, True])
def test_a_setpoint_signed_by_the_admission_carries_the_recorded_envelope_and_bytes(plan):
    rec = _recorded('inv_admission sign_into', plan)
    m = _setpoint_msg(plan)
    authorization.sign_into(_FixedAdmission(plan), m, _Request(), params=P)
    assert bytes(m.signature).hex() == rec['signature']
    env = dict(rec['envelope'], request_nonce=bytes.fromhex(rec['envelope']['request_nonce']))
    got = {k: getattr(m, k) for k in env}
    got['request_nonce'] = bytes(got['request_nonce'])
    assert got == env
    assert _controller_bytes(m).hex() == rec['bytes']


def _request_msg():
    return RequestSetpoint.Request(p_ref=3000.0, q_ref=-1000.0, mode='paper', dry_run=False,
                                   plan=True, target_namespace='/inverter',
                                   key_id=VECTORS['key_ids']['operator'], nonce=list(N1),
                                   stamp_ns=99)


def _reservation_msg():
    return ReserveSetpoint.Request(op=2, txn_id='tx', p_ref=1.0, q_ref=2.0, mode='', plan=True,
                                   switch_time=5.0, deadline=6.0, switch_step=7,
                                   target_namespace='/inv1',
                                   key_id=VECTORS['key_ids']['dispatcher'], nonce=list(N3),
                                   stamp_ns=8)


def _fleet_msg():
    return RequestFleet.Request(p_total=9.0, q_total=-9.0, mode='steady', dry_run=True,
                                plan=False, target_namespace='/fleet',
                                key_id=VECTORS['key_ids']['operator'], nonce=list(N2), stamp_ns=11)


@pytest.mark.parametrize('converter,message,fields_type', [
    ('request message', _request_msg, RequestFields),
    ('reservation message', _reservation_msg, ReservationFields),
    ('fleet request message', _fleet_msg, FleetRequestFields),
])
def test_a_request_message_reads_to_the_recorded_bytes(converter, message, fields_type):
    r = message()
    assert signed_bytes(read_fields(fields_type, r), r.key_id).hex() == \
        _recorded(converter)['bytes']


@pytest.mark.parametrize('plan', [False, True])
def test_the_controller_accepts_a_signed_setpoint_and_orders_its_plan_in_one_shape(plan):
    """Through the controller's own check: accepted, and the order it re-verifies carries
    the plan as ``((step, (p, q)), ...)``, the shape of the fields and the certificate."""
    import time
    from inv_auth.verifiers import SetpointVerifier
    from inv_control import reverification

    class _Auth:
        verifier = SetpointVerifier(KEYS['admission'].public_key(), 5.0, namespace='/inverter',
                                    pairing_token='pair-1')

        def check_setpoint(self, fields, key_id, signature, now_ns):
            return self.verifier.verify(fields, key_id, signature, now_ns)

    m = test_signing.sign_setpoint_msg(_setpoint_msg(plan), KEYS['admission'], '/inverter',
                                       stamp_ns=time.time_ns())
    fields, refusal = reverification.check_setpoint(_Auth(), m)
    assert refusal is None, refusal
    order = reverification.order_from_fields(fields)
    assert (order.p_ref, order.q_ref) == (8000.0, -3000.0)
    assert order.segments == (tuple((s, (p, q)) for s, p, q in SEGMENTS) if plan else ())
    # a message the table cannot read (no certificate) is a refusal, not an exception
    from types import SimpleNamespace
    broken = SimpleNamespace(**{n: getattr(m, n) for n in m.get_fields_and_field_types()
                                if n != 'certificate'})
    assert reverification.check_setpoint(_Auth(), broken)[1].code == 'malformed'

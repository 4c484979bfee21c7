"""The signature audit names the requests that do not verify (it said "2 of 14 requests do
not verify" and no more)."""

from types import SimpleNamespace as NS

from inv_auth.signature_audit import AuditItem, SignatureAudit
from inv_bag.replay import unverified_requests


def _decision(seq, p, q, cid, signed=True, op=''):
    auth = {'reservation_op': op, 'txn_id': 'txn-1' if op else ''} if signed else None
    return {'seq': seq, 'p': p, 'q': q, 'cert_id': cid, 'auth': auth}


def test_each_unverified_request_is_named_with_its_reason():
    run = NS(decisions=[_decision(1, 500.0, 0.0, 'c-1'), _decision(2, 300.0, 0.0, 'c-2'),
                        _decision(3, 1.0, 1.0, '', signed=False),   # not in the audit's list
                        _decision(4, 900.0, 100.0, 'c-4', op='prepare')])
    sa = SignatureAudit(items=(
        AuditItem('setpoint', 0, True, True),
        AuditItem('request', 0, True, True),
        AuditItem('request', 1, False, False, 'unsigned', 'the request carries no signature'),
        AuditItem('request', 2, False, False, 'unknown_key', 'key k-9 is not trusted')))
    lines = unverified_requests(run, sa)
    assert lines == [
        '  request #2 [300, 0] (c-2): unsigned: the request carries no signature',
        '  prepare of txn-1 #4 [900, 100] (c-4): unknown_key: key k-9 is not trusted'], lines

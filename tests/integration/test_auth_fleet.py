"""Issue 14 for the fleet, through the nodes in process: the two-phase commit's
``reserve_setpoint`` applies only dispatcher-signed ops, and the dispatcher applies only
operator-signed fleet requests.

Every attack here is otherwise valid (a certifiable share, a reservation that a genuine
COMMIT then applies), so disabling the check it targets (signature, key, nonce, window,
namespace, binding to the preparing key) lets it through and fails the test. Refusals
carry a reason and an ``auth_code`` and are recorded in ``<ns>/decisions``; the fleet bag's
signature audit (keys out of band) ties the applied share to its signed COMMIT.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_auth.signed import (FleetRequestFields, ReservationFields, sign,  # noqa: E402
                             sign_message)
from inv_auth.keys import (add_trusted, ephemeral_keyset, generate_key, key_id,  # noqa: E402
                           load_private_key, write_key_pair)
from inv_interfaces.msg import Decision, Setpoint, SetpointAck  # noqa: E402
from inv_interfaces.srv import RequestFleet, ReserveSetpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
HOLD = 20                 # every simulator held at this step while the attacks run
SWITCH = 40               # the lockstep switch step of the reservation under attack
SHARE = (800.0, -50.0)    # inv1's share (certified from its state: asserted below)
PREPARE, COMMIT, ABORT, STATUS = 1, 2, 3, 4
LATENESS = 600.0          # the controllers' setpoint window here, s (the test's bound)


@pytest.fixture
def keyset(tmp_path):
    """A throw-away key set with a second authorized dispatcher ``disp2``."""
    ks = ephemeral_keyset(tmp_path / 'keys')
    _, pub = write_key_pair(tmp_path / 'other', 'disp2')
    add_trusted(ks.paths.dispatchers_dir, 'disp2', pub)
    return ks, load_private_key(tmp_path / 'other' / 'disp2.key')


def _collect(node, msg_type, topic):
    got = []
    node.create_subscription(msg_type, topic, got.append, RELIABLE)
    return got


def _call(client, req, timeout=30.0):
    assert client.wait_for_service(timeout_sec=timeout)
    done = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(timeout), 'no answer: is the node alive?'
    return fut.result()


def _op(op, txn, *, p=SHARE[0], q=SHARE[1], deadline=None):
    now = time.time()
    return ReserveSetpoint.Request(op=op, txn_id=txn, p_ref=float(p), q_ref=float(q),
                                   mode='sampled', switch_time=now + 30.0,
                                   deadline=now + 20.0 if deadline is None else deadline,
                                   switch_step=SWITCH)


def _same_op(req, **changes):
    """An unsigned copy of ``req`` (same fields) with ``changes``."""
    r = ReserveSetpoint.Request(op=req.op, txn_id=req.txn_id, p_ref=req.p_ref, q_ref=req.q_ref,
                                mode=req.mode, plan=req.plan, switch_time=req.switch_time,
                                deadline=req.deadline, switch_step=req.switch_step)
    for k, v in changes.items():
        setattr(r, k, v)
    return r


def _all_recorded(fs):
    """Before the bag is closed: the recorder has every message the suites published (on a
    loaded machine it lags; closing at once lost the tail of the run)."""
    published = fs.quiesce(timeout=60.0)
    rec = fs.recorder.counts()
    short = {t: (rec.get(t, 0), n) for t, n in published.items() if rec.get(t, 0) < n}
    assert not short, f'recorded (got, published) short on {short}'


def _signed_at(key, req, namespace, stamp_ns):
    """``req`` signed with an explicit stamp (sign_message stamps now)."""
    s = sign(key, ReservationFields(
        op=int(req.op), txn_id=req.txn_id, p_ref=req.p_ref, q_ref=req.q_ref, mode=req.mode,
        plan=bool(req.plan), switch_time=req.switch_time, deadline=req.deadline, switch_step=int(req.switch_step),
        namespace=namespace), now_ns=stamp_ns)
    req.target_namespace, req.key_id = s.fields.namespace, s.key_id
    req.nonce, req.stamp_ns, req.signature = bytes(s.fields.nonce), s.fields.stamp_ns, \
        bytes(s.signature)
    return req


def test_only_dispatcher_signed_reservations_apply(ros_context, keyset, tmp_path):
    from inv_bringup.fleet_suite import FleetSuite
    ks, disp2 = keyset
    disp, operator, stranger = ks.dispatcher, ks.operator, generate_key()
    bag = tmp_path / 'fleet.mcap'
    # the genuine COMMIT's setpoint is signed while the attacks run: on a loaded machine
    # more than the controllers' default 1 s passes before it arrives (their window is not
    # what this test checks; the admissions' signature windows are, with explicit stamps)
    with FleetSuite(FLEET, context=ros_context, auth=ks, record=bag,
                    setpoint_max_lateness=LATENESS) as fs:
        node = fs.operator
        sps = _collect(node, Setpoint, '/inv1/setpoint')
        acks = _collect(node, SetpointAck, '/inv1/setpoint_ack')
        decisions = _collect(node, Decision, '/inv1/decisions')
        cli = node.create_client(ReserveSetpoint, '/inv1/reserve_setpoint',
                                 qos_profile=RELIABLE)
        adm = fs.suites['inv1'][2]
        fs.run_to(HOLD)
        # the dispatcher's start-up recovery ABORTs (signed) every reservation it does not
        # know: let it finish first, or it would abort this test's own txn-a
        assert wait_until(lambda: fs.dispatcher.recovery['done'], timeout=30.0), \
            fs.dispatcher.recovery
        before = list(adm.core.schedule.entries)

        # ---- PREPARE: unsigned / forged / wrong-namespace ones reserve nothing
        for req, code in [
                (_op(PREPARE, 'evil-0'), 'unsigned'),
                (sign_message(_op(PREPARE, 'evil-1'), stranger, ReservationFields,
                              '/inv1'), 'unknown_key'),
                (sign_message(_op(PREPARE, 'evil-2'), operator, ReservationFields,
                              '/inv1'), 'unknown_key'),
                (sign_message(_op(PREPARE, 'evil-3'), disp, ReservationFields, '/inv2'),
                 'wrong_namespace')]:
            r = _call(cli, req)
            assert not r.ok and r.auth_code == code, (code, r.reason)
            assert r.reason.startswith('not authorized: ' + code)
        assert adm.reservations.held is None

        # ---- the genuine PREPARE (dispatcher key) reserves the share
        prep = sign_message(_op(PREPARE, 'txn-a'), disp, ReservationFields, '/inv1')
        r = _call(cli, prep)
        assert r.ok and r.auth_code == '' and r.state == 'reserved', r.reason
        assert r.certificate.admitted and int(r.switch_step) == SWITCH
        assert adm.reservations.held.signer == key_id(disp)

        # ---- every attack on the COMMIT is refused and changes nothing
        genuine = sign_message(_op(COMMIT, 'txn-a'), disp, ReservationFields, '/inv1')
        genuine.switch_time, genuine.deadline = prep.switch_time, prep.deadline
        genuine = sign_message(genuine, disp, ReservationFields,
                               '/inv1')     # same fields as PREPARE
        tampered = sign_message(_same_op(genuine), disp, ReservationFields, '/inv1')
        tampered.p_ref = 700.0                                     # certifiable, not signed
        flipped = sign_message(_same_op(genuine), disp, ReservationFields, '/inv1')
        flipped.plan = True                                        # the plan flag, not signed
        forged = sign_message(_same_op(genuine), stranger, ReservationFields, '/inv1')
        forged.key_id = key_id(disp)                               # claims to be the dispatcher
        now_ns = time.time_ns()
        attacks = [
            (_same_op(genuine), 'unsigned'),
            (sign_message(_same_op(genuine), stranger, ReservationFields, '/inv1'), 'unknown_key'),
            (sign_message(_same_op(genuine), operator, ReservationFields, '/inv1'), 'unknown_key'),
            (forged, 'bad_signature'),
            (tampered, 'bad_signature'),
            (flipped, 'bad_signature'),
            (_signed_at(disp, _same_op(genuine), '/inv1', now_ns - 60 * 10**9), 'expired'),
            (_signed_at(disp, _same_op(genuine), '/inv1', now_ns + 60 * 10**9), 'future'),
            (sign_message(_same_op(genuine), disp, ReservationFields, '/inv2'), 'wrong_namespace'),
            (prep, 'replayed'),                      # the genuine PREPARE again
            # authentic, but by another authorized dispatcher than the one that prepared
            (sign_message(_same_op(genuine), disp2, ReservationFields, '/inv1'), ''),
            # authentic, same dispatcher, but not the prepared share
            (sign_message(_same_op(genuine, p_ref=700.0), disp, ReservationFields, '/inv1'), ''),
            # authentic, same dispatcher and share, but a plan the PREPARE did not ask for
            (sign_message(_same_op(genuine, plan=True), disp, ReservationFields, '/inv1'), ''),
            # an unsigned / foreign ABORT must not release the reservation either
            (_same_op(genuine, op=ABORT), 'unsigned'),
            (sign_message(_same_op(genuine, op=ABORT), disp2, ReservationFields, '/inv1'), ''),
        ]
        for i, (req, code) in enumerate(attacks):
            r = _call(cli, req)
            assert not r.ok, (i, code, r.reason)
            assert r.auth_code == code, (i, code, r.auth_code, r.reason)
            assert r.reason, i
            assert adm.reservations.held.state == 'reserved', (i, adm.reservations.held.state)
        assert adm.core.schedule.entries == before
        assert sps == []                              # nothing was published to apply

        # ---- the genuine COMMIT applies; its replay is refused
        r = _call(cli, genuine)
        assert r.ok and r.state == 'committed', r.reason
        cid = r.certificate.id
        r2 = _call(cli, genuine)
        assert not r2.ok and r2.auth_code == 'replayed'
        assert _call(cli, ReserveSetpoint.Request(op=STATUS)).state == 'committed'   # alive
        fs.run_to(SWITCH + 10)
        assert wait_until(lambda: any(a.certificate_id == cid for a in acks), timeout=30.0)
        applied = [a for a in acks if a.accepted]
        assert [a.certificate_id for a in applied] == [cid], \
            [(a.certificate_id, a.accepted, a.reason) for a in acks]   # one applied: genuine
        assert len(sps) == 1 and sps[0].request_key_id == key_id(disp)
        assert bytes(sps[0].request_nonce) == bytes(genuine.nonce)

        # ---- recorded: every PREPARE/COMMIT/ABORT with its op, verdict and reason
        assert wait_until(lambda: len(decisions) >= 4 + 1 + len(attacks) + 2, timeout=30.0)
        codes = [(d.reservation_op, d.auth_code, d.refused) for d in decisions]
        assert codes[:4] == [('prepare', c, True) for c in
                             ('unsigned', 'unknown_key', 'unknown_key', 'wrong_namespace')]
        assert codes[4] == ('prepare', '', False)
        assert [c[1] for c in codes[5:5 + len(attacks)]] == [c for _, c in attacks]
        assert all(c[2] for c in codes[5:5 + len(attacks)])
        assert codes[5 + len(attacks)] == ('commit', '', False)
        assert decisions[5 + len(attacks)].scheduled
        assert decisions[4].signer == 'dispatcher'
        _all_recorded(fs)
    # ---- the fleet bag's signature audit (keys out of band) ties the share to its COMMIT
    from inv_bag.bagdata import load_run
    from inv_bag.signatures import audit_keys, audit_signatures
    run = load_run(bag, namespace='/inv1')
    adm_keys, req_keys = audit_keys(ks.paths.keys_dir)
    audit = audit_signatures(run, adm_keys, req_keys)
    assert audit.ok, audit.summary()
    sp_items = [i for i in audit.items if i.kind == 'setpoint' and i.applied]
    assert len(sp_items) == 1 and sp_items[0].verified
    # without the dispatcher's key the applied share answers no verified request: FAIL
    no_disp = {k: v for k, v in req_keys.items() if v[0] != 'dispatcher'}
    assert not audit_signatures(run, adm_keys, no_disp).ok


def test_fleet_request_to_apply_needs_an_operator_signature(ros_context, keyset):
    from inv_bringup.fleet_suite import FleetSuite
    ks, _disp2 = keyset
    with FleetSuite(FLEET, context=ros_context, auth=ks) as fs:
        fs.run_to(HOLD)
        before = {n: list(a.core.schedule.entries) for n, (_s, _c, a) in fs.suites.items()}
        stranger = generate_key()

        def req(dry_run=False):
            return RequestFleet.Request(p_total=2400.0, q_total=-150.0, mode='',
                                        dry_run=dry_run)
        tampered = sign_message(req(), ks.operator, FleetRequestFields, '/fleet')
        tampered.p_total = 2000.0
        replay = sign_message(req(dry_run=True), ks.operator, FleetRequestFields, '/fleet')
        assert not _call(fs.client, replay).refused                 # accepted once
        for r_msg, code in [(req(), 'unsigned'),
                            (sign_message(req(), stranger, FleetRequestFields,
                                          '/fleet'), 'unknown_key'),
                            # the dispatcher's own key is no operator
                            (sign_message(req(), ks.dispatcher, FleetRequestFields,
                                          '/fleet'), 'unknown_key'),
                            (tampered, 'bad_signature'),
                            (sign_message(req(), ks.operator, FleetRequestFields, '/inv1'),
                             'wrong_namespace'),
                            (replay, 'replayed')]:
            r = _call(fs.client, r_msg)
            assert r.refused and r.auth_code == code, (code, r.error)
            assert not r.applied and r.error.startswith('not authorized: ' + code)
        assert {n: list(a.core.schedule.entries) for n, (_s, _c, a) in fs.suites.items()} \
            == before
        # an unsigned dry run stays open; the operator-signed request applies
        r = _call(fs.client, req(dry_run=True))
        assert not r.refused and r.achievable, r.error or r.reason
        r = _call(fs.client, sign_message(req(), ks.operator, FleetRequestFields,
                                          '/fleet'), timeout=60.0)
        assert not r.refused and r.auth_code == '', r.error
        assert r.applied and 'committed' in r.reason, r.reason
        assert all(len(a.core.schedule.entries) == len(before[n]) + 1
                   for n, (_s, _c, a) in fs.suites.items())


def test_dispatcher_not_authorized_at_the_admissions_applies_nothing(ros_context, tmp_path):
    """A key set whose dispatchers/ does not hold the dispatcher's key: every PREPARE is
    refused (unknown_key), the transaction aborts, nothing is applied."""
    from inv_bringup.fleet_suite import FleetSuite
    ks = ephemeral_keyset(tmp_path / 'keys')
    (ks.paths.dispatchers_dir / 'dispatcher.pub').unlink()
    with FleetSuite(FLEET, context=ros_context, auth=ks) as fs:
        fs.run_to(HOLD)
        before = {n: list(a.core.schedule.entries) for n, (_s, _c, a) in fs.suites.items()}
        r = fs.request(2400.0, -150.0)
        assert not r.applied and 'aborted' in r.reason, r.reason
        assert 'unknown_key' in r.reason
        assert {n: list(a.core.schedule.entries) for n, (_s, _c, a) in fs.suites.items()} \
            == before


def test_fleet_commit_with_plans_is_recorded_audited_and_verified_from_the_bag(
        ros_context, keyset, tmp_path):
    """A commit of planned shares (reservations signed with plan = 1): the fleet bag's
    signature audit verifies every PREPARE/COMMIT over the v2 bytes (the plan flag from the
    record), each planned share's execution is verified from the bag, and the audit fails
    when the recorded plan flag is dropped (it is part of the signed bytes)."""
    import dataclasses

    import numpy as np
    from inv_bag.bagdata import load_run
    from inv_bag.signatures import audit_keys, audit_signatures
    from inv_bringup.fleet_suite import FleetSuite
    from inv_bringup.verify import verify_plans
    from inv_fleet.dispatch import dispatch
    ks, _disp2 = keyset
    bag = tmp_path / 'plans.mcap'
    with FleetSuite(FLEET, context=ros_context, auth=ks, record=bag) as fs:
        fs.run_to(HOLD)
        assert wait_until(lambda: fs.dispatcher.recovery['done'], timeout=30.0)
        x0s = np.array([fs.suites[n][2].core.latest.x for n in fs.fleet.names])
        total = None
        for p in np.arange(3000.0, 12000.0, 250.0):
            if dispatch(fs.dispatcher.model, x0s, [p, 0.0], bound=False).achievable:
                continue
            d = dispatch(fs.dispatcher.model, x0s, [p, 0.0], bound=False, plan=True)
            if d.achievable and 'planned' in d.plan_status:
                total = float(p)
                break
        assert total is not None, 'no total that needs plans found in the scan'
        r = fs.request(total, 0.0, plan=True)
        assert r.applied, r.reason
        planned = {s.name for s in r.shares if s.plan_status == 'planned'}
        assert planned
        fs.run_to(HOLD + 30 + max(s.plan_duration_steps for s in r.shares) + 60)
        _all_recorded(fs)
    adm_keys, req_keys = audit_keys(ks.paths.keys_dir)
    for s in fs.fleet.inverters:
        run = load_run(bag, namespace=s.namespace)
        ops = [d['auth'] for d in run.decisions
               if (d.get('auth') or {}).get('reservation_op') in ('prepare', 'commit')]
        assert len(ops) == 2 and all(o['plan'] is True for o in ops), (s.name, ops)
        audit = audit_signatures(run, adm_keys, req_keys)
        assert audit.ok, (s.name, audit.summary())
        lines = []
        assert verify_plans(run, log=lines.append), (s.name, lines)
        if s.name in planned:
            assert len(lines) == 1 and 'completed' in lines[0], (s.name, lines)
        # the plan flag is signed: the same records with it dropped fail the audit
        forged = dataclasses.replace(run, decisions=[
            {**d, 'auth': {**d['auth'], 'plan': False}}
            if (d.get('auth') or {}).get('reservation_op') else d for d in run.decisions])
        bad = audit_signatures(forged, adm_keys, req_keys)
        assert not bad.ok, s.name

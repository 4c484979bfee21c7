"""Issue 14 through the nodes (in process): only operator-signed requests lead to applied
setpoints; only admission-signed, fresh, new setpoints are applied; every refusal carries
its reason and ``auth_code``; everything is recorded and the signature audit verifies it.

Each attack targets one check (signature, key, nonce, window, sequence, lateness,
namespace): disabling that check lets the attack through and fails the test, since every
attack here is otherwise valid (a genuine certificate, a plant that could apply it).
"""

from __future__ import annotations

import copy
import time

import pytest
from signing import next_sequence, sign_setpoint_msg
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_auth.keys import generate_key, key_id  # noqa: E402
from inv_auth.signed import RequestFields, sign, sign_message  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_interfaces.msg import Decision, Setpoint, SetpointAck  # noqa: E402
from inv_interfaces.srv import RequestSetpoint  # noqa: E402

K = (0.08, 0.06, -0.02, 0.16)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _collect(node, msg_type, topic):
    got = []
    node.create_subscription(msg_type, topic, got.append, RELIABLE)
    return got


def _suite(ctx, auth=None, **kw):
    cfg = SuiteConfig(gain=K, stop_at_step=0, max_measurement_age=3600.0,
                      grid={'kind': 'constant', 'vg': 110.0}, **kw)
    return Suite(cfg, context=ctx, auth=auth)


def _req(p, q, *, dry_run=False):
    return RequestSetpoint.Request(p_ref=float(p), q_ref=float(q), mode='', dry_run=dry_run)


def _signed_at(key, p, q, stamp_ns, namespace='/inverter'):
    """A request signed with an explicit stamp (sign_message stamps now)."""
    s = sign(key, RequestFields(p, q, '', False, False, namespace, None, stamp_ns))
    r = _req(p, q)
    r.target_namespace, r.key_id = s.fields.namespace, s.key_id
    r.nonce, r.stamp_ns, r.signature = bytes(s.fields.nonce), s.fields.stamp_ns, bytes(s.signature)
    return r


# ----------------------------------------------------------------------------- requests

def test_only_operator_signed_requests_are_applied(ros_context):
    s = _suite(ros_context)
    decisions = _collect(s.operator, Decision, '/inverter/decisions')
    try:
        s.run_to(20)
        op = s.keys.operator
        stranger = generate_key()
        tampered = sign_message(_req(500.0, 0.0), op, RequestFields, '/inverter')
        tampered.p_ref = 400.0                                  # admissible, but not signed
        forged_id = sign_message(_req(500.0, 0.0), stranger, RequestFields, '/inverter')
        forged_id.key_id = key_id(op)                           # claims to be the operator
        replay = sign_message(_req(300.0, 0.0), op, RequestFields, '/inverter')
        attacks = [
            (_req(500.0, 0.0), 'unsigned'),
            (sign_message(_req(500.0, 0.0), stranger, RequestFields, '/inverter'), 'unknown_key'),
            (forged_id, 'bad_signature'),
            (tampered, 'bad_signature'),
            (_signed_at(op, 500.0, 0.0, time.time_ns() - 60 * 10**9), 'expired'),
            (_signed_at(op, 500.0, 0.0, time.time_ns() + 60 * 10**9), 'future'),
            (sign_message(_req(500.0, 0.0), op, RequestFields, '/other'), 'wrong_namespace'),
        ]
        published0 = s.admission.published['/inverter/setpoint']
        for req, code in attacks:
            r = s.request(0, 0, req=req)
            assert r.refused and not r.scheduled and not r.admitted, (code, r.error)
            assert r.auth_code == code and r.error.startswith(f'not authorized: {code}: '), \
                (code, r.auth_code, r.error)
        assert s.admission.published['/inverter/setpoint'] == published0    # none published
        # the genuine one is applied; the same bytes again are a replay
        first = s.request(0, 0, req=replay)
        assert first.scheduled and first.auth_code == '', first.error
        again = s.request(0, 0, req=copy.deepcopy(replay))
        assert again.refused and again.auth_code == 'replayed' and not again.scheduled
        s.run_to(first.certificate.start_step + 2)
        assert wait_until(lambda: s.controller.core.active[:2] == (300.0, 0.0))
        # dry runs stay open unsigned; the dispatcher is a trusted principal too
        assert s.request(500.0, 0.0, dry_run=True, sign=False).admitted
        by_dispatcher = s.request(0, 0, req=sign_message(_req(500.0, 0.0), s.keys.dispatcher,
                                                         RequestFields, '/inverter'))
        assert by_dispatcher.scheduled, by_dispatcher.error
        s.run_to(by_dispatcher.certificate.start_step + 2)
        assert wait_until(lambda: s.controller.core.active[:2] == (500.0, 0.0))
        # every request recorded with its signature fields, verdict and signer
        n = len(attacks) + 4
        assert wait_until(lambda: len(decisions) >= n)
        assert [d.auth_code for d in decisions[:len(attacks)]] == [c for _, c in attacks]
        d_ok, d_replay = decisions[len(attacks)], decisions[len(attacks) + 1]
        assert d_ok.signer == 'operator' and d_ok.key_id == key_id(op)
        assert bytes(d_ok.nonce) == bytes(replay.nonce) and bytes(d_ok.signature) == \
            bytes(replay.signature) and d_ok.stamp_ns == replay.stamp_ns
        assert d_ok.target_namespace == '/inverter'
        assert d_replay.auth_code == 'replayed' and d_replay.refused
        assert decisions[len(attacks) + 3].signer == 'dispatcher'
        assert decisions[0].signer == '' and decisions[1].signer == ''   # unsigned, unknown
        assert s.sim.sim.violation_count == 0 and s.spin.error is None
    finally:
        s.close()


def test_nonce_store_refuses_a_replay_across_an_admission_restart(ros_context, test_keys):
    """A request verified by one admission node is a replay for its successor."""
    from inv_admission.admission_node import AdmissionNode
    from rclpy.executors import SingleThreadedExecutor

    from inv_ros.spin import SpinThread
    req = sign_message(_req(500.0, 0.0), test_keys.operator, RequestFields, '/restarting')
    answers = []
    for _ in range(2):
        node = AdmissionNode(context=ros_context, namespace='/restarting')
        asker = rclpy.create_node('asker', context=ros_context)
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        ex.add_node(asker)
        spin = SpinThread(ex).start()
        try:
            cli = asker.create_client(RequestSetpoint, '/restarting/request_setpoint')
            assert cli.wait_for_service(timeout_sec=10.0)
            fut = cli.call_async(copy.deepcopy(req))
            assert wait_until(fut.done, timeout=10.0)
            answers.append(fut.result())
        finally:
            spin.stop()
            node.destroy_node()
            asker.destroy_node()
    first, second = answers
    # authorised (it then has no measurement to certify from), then a replay
    assert first.auth_code == '' and 'no measurement received yet' in first.error
    assert second.refused and second.auth_code == 'replayed', second.error


def test_require_signed_dry_run_closes_dry_runs(ros_context, test_keys):
    from inv_admission.admission_node import AdmissionNode
    from rclpy.executors import SingleThreadedExecutor

    from inv_ros.spin import SpinThread
    node = AdmissionNode(context=ros_context, namespace='/closed', parameter_overrides=[
        Parameter('require_signed_dry_run', value=True)])
    asker = rclpy.create_node('asker', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(asker)
    spin = SpinThread(ex).start()
    try:
        cli = asker.create_client(RequestSetpoint, '/closed/request_setpoint')
        assert cli.wait_for_service(timeout_sec=10.0)
        out = []
        for req in (_req(500.0, 0.0, dry_run=True),
                    sign_message(_req(500.0, 0.0, dry_run=True), test_keys.operator, RequestFields,
                                     '/closed')):
            fut = cli.call_async(req)
            assert wait_until(fut.done, timeout=10.0)
            out.append(fut.result())
        assert out[0].refused and out[0].auth_code == 'unsigned'
        assert out[1].auth_code == '' and 'no measurement received yet' in out[1].error
        # the policy is read-only at run time
        r = node.set_parameters([Parameter('require_signed_dry_run', value=False)])[0]
        assert not r.successful
    finally:
        spin.stop()
        node.destroy_node()
        asker.destroy_node()


def test_missing_keys_are_a_one_line_start_up_error(ros_context, tmp_path):
    from inv_admission.admission_node import AdmissionNode
    from inv_auth.keys import KeyFileError
    from inv_controller.controller_node import ControllerNode
    empty = str(tmp_path / 'nokeys')
    for cls in (AdmissionNode, ControllerNode):
        with pytest.raises(KeyFileError) as exc:
            cls(context=ros_context, namespace='/nokeys',
                parameter_overrides=[Parameter('keys_dir', value=empty)])
        assert empty in str(exc.value) and '\n' not in str(exc.value)


# ----------------------------------------------------------------------------- setpoints

def test_only_fresh_admission_signed_setpoints_are_applied(ros_context):
    s = _suite(ros_context)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    sps = _collect(s.operator, Setpoint, '/inverter/setpoint')
    pub = s.operator.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
    try:
        s.run_to(20)
        r = s.request(500.0, 0.0)
        assert r.scheduled, r.error
        assert wait_until(lambda: len(sps) == 1)
        genuine = sps[0]
        s.run_to(r.certificate.start_step + 2)
        assert wait_until(lambda: any(a.accepted for a in acks))
        assert s.controller.core.active[:2] == (500.0, 0.0)
        assert genuine.key_id == key_id(s.keys.admission) and len(genuine.signature) == 64
        assert genuine.target_namespace == '/inverter' and genuine.request_key_id == \
            key_id(s.keys.operator)

        start = s.sim.sim.step + 30
        adm, stranger = s.keys.admission, generate_key()
        # a setpoint signed after the controller started, but longer ago than the maximum
        # lateness (1 s): wait until there is such a time
        started = s.controller.auth.verifier.not_before_ns
        assert wait_until(lambda: time.time_ns() - started > 1.5e9)
        late_stamp = started + 2 * 10**8

        def variant(cid, *, sign_with=None, **kw):
            m = copy.deepcopy(genuine)
            m.start_step = start
            m.certificate.id = cid
            if sign_with is not None:
                sign_setpoint_msg(m, sign_with, kw.pop('namespace', '/inverter'), **kw)
            return m
        tampered = variant('tampered', sign_with=adm)
        tampered.start_step = start + 1                   # changed after signing
        forged_id = variant('forged-id', sign_with=stranger)
        forged_id.key_id = key_id(adm)                    # claims the admission key
        unsigned = variant('unsigned')
        unsigned.key_id, unsigned.signature = '', []
        attacks = [
            (unsigned, 'unsigned'),
            (variant('unknown', sign_with=stranger), 'unknown_key'),
            (forged_id, 'bad_signature'),
            (tampered, 'bad_signature'),
            (variant('older', sign_with=adm, sequence=genuine.sequence - 1), 'replayed'),
            (variant('late', sign_with=adm, stamp_ns=late_stamp), 'expired'),
            (variant('elsewhere', sign_with=adm, namespace='/other'), 'wrong_namespace'),
        ]
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        for m, _ in attacks:
            pub.publish(m)
        pub.publish(genuine)                              # a recorded setpoint republished
        by_id = lambda cid: [a for a in acks if a.certificate_id == cid]   # noqa: E731
        assert wait_until(lambda: all(by_id(m.certificate.id) for m, _ in attacks)
                          and len(by_id(genuine.certificate.id)) >= 2)
        for m, code in attacks:
            (a,) = by_id(m.certificate.id)
            assert not a.accepted and a.auth_code == code, (code, a.auth_code, a.reason)
            assert a.reason.startswith(f'not authorized: {code}: ')
        rep = by_id(genuine.certificate.id)[1]
        assert not rep.accepted and rep.auth_code in ('replayed', 'expired'), rep.reason
        assert s.controller.core.pending == []           # nothing waits for its step
        # the same content, signed now by the admission key, is applied (so each attack
        # above was refused by its check alone)
        good = variant('good', sign_with=adm)
        pub.publish(good)
        s.run_to(start + 2)
        assert wait_until(lambda: by_id('good'))
        assert by_id('good')[0].accepted, by_id('good')[0].reason
        accepted = [a.certificate_id for a in acks if a.accepted]
        assert accepted == [genuine.certificate.id, 'good']
        assert s.sim.sim.violation_count == 0 and s.spin.error is None
    finally:
        s.close()


def test_setpoint_signed_before_the_controller_started_is_refused(ros_context, test_keys):
    """A recorded setpoint replayed to a restarted controller (fresh sequence floor)."""
    from inv_controller.controller_node import ControllerNode
    from rclpy.executors import SingleThreadedExecutor

    from inv_ros.spin import SpinThread
    from inv_interfaces.msg import Certificate
    m = Setpoint(start_step=10, run_id=1, certificate=Certificate(id='old', x_ref=[0.0, 0.0]))
    sign_setpoint_msg(m, test_keys.admission, '/fresh', sequence=next_sequence())
    time.sleep(0.01)
    node = ControllerNode(context=ros_context, namespace='/fresh')
    op = rclpy.create_node('op', context=ros_context)
    acks = _collect(op, SetpointAck, '/fresh/setpoint_ack')
    pub = op.create_publisher(Setpoint, '/fresh/setpoint', RELIABLE)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(op)
    spin = SpinThread(ex).start()
    try:
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        pub.publish(m)
        assert wait_until(lambda: len(acks) >= 1)
        assert not acks[0].accepted and acks[0].auth_code == 'replayed'
        assert 'before this controller started' in acks[0].reason
    finally:
        spin.stop()
        node.destroy_node()
        op.destroy_node()


# ----------------------------------------------------------------------------- parameters

def test_safety_parameters_and_restart_are_closed_by_default(ros_context):
    s = _suite(ros_context, allow_restart=False)
    try:
        s.run_to(5)
        r = s.controller.set_parameters([Parameter('gain', value=[0.04, 0.03, -0.01, 0.08])])[0]
        assert not r.successful and 'read-only at run time' in r.reason
        assert list(s.controller.core.gain.ravel()) == list(K)
        for node, name, value in ((s.controller, 'allow_gain_parameter', True),
                                  (s.controller, 'keys_dir', '/tmp'),
                                  (s.controller, 'admission_public_key_file', '/tmp/x.pub'),
                                  (s.controller, 'setpoint_max_lateness', 100.0),
                                  (s.admission, 'keys_dir', '/tmp'),
                                  (s.admission, 'request_window', 1000.0),
                                  (s.controller, 'use_sim_time', True),
                                  (s.admission, 'use_sim_time', True),
                                  (s.sim, 'allow_restart', True)):
            res = node.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful, name
        run_id = s.sim.sim.run_id
        with pytest.raises(Exception):
            s.restart_sim(timeout=5.0)
        assert s.sim.sim.run_id == run_id
        # no parameter holds key material: the values are paths or empty
        for node in (s.controller, s.admission):
            for name in node._parameters:
                v = node.get_parameter(name).value
                assert not (isinstance(v, str) and 'PRIVATE KEY' in v), name
    finally:
        s.close()


# ----------------------------------------------------------------------------- audit

def test_recording_has_every_signature_and_the_audit_verifies_them(ros_context, tmp_path):
    from inv_bag.bagdata import load_run
    from inv_bag.replay import main as replay_main
    from inv_bag.signatures import audit_keys, audit_signatures
    bag = tmp_path / 'auth.mcap'
    from inv_auth.keys import ephemeral_keyset
    s = _suite(ros_context, auth=ephemeral_keyset(tmp_path / 'keys'), record=str(bag))
    pub = s.operator.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
    sps = _collect(s.operator, Setpoint, '/inverter/setpoint')
    try:
        s.run_to(20)
        r = s.request(500.0, 0.0)
        assert r.scheduled
        assert s.request(300.0, 0.0, sign=False).auth_code == 'unsigned'
        assert wait_until(lambda: len(sps) == 1)
        s.run_to(r.certificate.start_step + 2)
        forged = copy.deepcopy(sps[0])
        forged.certificate.id = 'forged'
        sign_setpoint_msg(forged, generate_key())
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        pub.publish(forged)
        pub.publish(sps[0])                                 # replayed
        s.run_to(r.certificate.start_step + 40)
        published = s.published()
        assert wait_until(lambda: all(s.recorder.counts().get(t, 0) >= n
                                      for t, n in published.items()))
        keys_dir = s.keys.paths.keys_dir
    finally:
        s.close()
    run = load_run(bag)
    assert [d['auth']['auth_code'] for d in run.decisions] == ['', 'unsigned']
    assert len(run.setpoints) == 3
    adm, req = audit_keys(keys_dir)
    sa = audit_signatures(run, adm, req)
    assert sa.ok, sa.summary()
    sp_items = [i for i in sa.items if i.kind == 'setpoint']
    assert [(i.applied, i.verified) for i in sp_items] == [(True, True), (False, False),
                                                           (False, False)]
    assert sp_items[1].code == 'unknown_key' and sp_items[2].code == 'replayed'
    # another admission key (not the one that signed): the applied setpoint fails
    other = audit_signatures(run, [generate_key().public_key()], req)
    assert not other.ok and other.failures[0].code == 'unknown_key'
    # the CLI: ./run replay BAG --audit --keys DIR
    assert replay_main([str(bag), '--audit', '--keys', str(keys_dir)]) == 0
    wrong = tmp_path / 'wrong'
    from inv_auth.keys import init_keys
    init_keys(wrong)
    assert replay_main([str(bag), '--audit', '--keys', str(wrong)]) != 0

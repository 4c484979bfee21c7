"""Issue 14 over DDS: the nodes as separate processes (as ``./run up`` starts them), an
attacker on the same domain sending unsigned, forged, tampered, replayed and expired
requests and setpoints: none applied, the nodes alive; the operator's signed request
through ``./run admit`` is applied."""

from __future__ import annotations

import copy
import os
import re
import subprocess
import sys
import time

import pytest
from signing import sign_setpoint_msg
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_auth.keys import generate_key, key_id  # noqa: E402
from inv_auth.signed import RequestFields, sign, sign_message  # noqa: E402
from inv_bringup.up import node_commands, start, stop  # noqa: E402
from inv_interfaces.msg import Setpoint, SetpointAck  # noqa: E402
from inv_interfaces.srv import RequestSetpoint  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402

GAIN = (0.08, 0.06, -0.02, 0.16)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _admit(*args, timeout=30.0):
    return subprocess.run([sys.executable, '-m', 'inv_bringup.admit', *args], capture_output=True,
                          text=True, timeout=timeout)


def _req(p, q, dry_run=False):
    return RequestSetpoint.Request(p_ref=float(p), q_ref=float(q), dry_run=dry_run)


def test_attacks_over_dds_are_refused_and_the_operator_is_applied(tmp_path, test_keys):
    procs = start(node_commands(gain=GAIN, ts=1e-3, mode='realtime',
                                grid={'kind': 'constant', 'vg': 110.0}))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    node = rclpy.create_node('attacker', context=ctx)
    acks = []
    sps = []
    ack_sub = node.create_subscription(SetpointAck, '/inverter/setpoint_ack', acks.append,
                                       RELIABLE)
    sp_sub = node.create_subscription(Setpoint, '/inverter/setpoint', sps.append, RELIABLE)
    pub = node.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
    cli = node.create_client(RequestSetpoint, '/inverter/request_setpoint',
                             qos_profile=QoSProfile(depth=100,
                                                    reliability=ReliabilityPolicy.RELIABLE))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spin = SpinThread(ex).start()

    def call(req):
        fut = cli.call_async(req)
        assert wait_until(fut.done, timeout=20.0), 'no answer'
        return fut.result()
    try:
        assert cli.wait_for_service(timeout_sec=30.0)
        # the setpoint is published once: this node's subscriptions must have matched the
        # admission's and the controller's writers before it is (a service that answers
        # says nothing of the topics; on a loaded machine discovery takes seconds)
        assert wait_until(lambda: sp_sub.get_publisher_count() >= 2      # admission + own
                          and ack_sub.get_publisher_count() >= 1, timeout=60.0), \
            ('not matched', sp_sub.get_publisher_count(), ack_sub.get_publisher_count())
        # the admission has measurements once an open dry run is certified
        assert wait_until(lambda: call(_req(500.0, 0.0, dry_run=True)).admitted, timeout=30.0)
        op, stranger = test_keys.operator, generate_key()
        tampered = sign_message(_req(500.0, 0.0), op, RequestFields, '/inverter')
        tampered.q_ref = 50.0
        old = sign(op, RequestFields(500.0, 0.0, '', False, False, '/inverter', None,
                                             time.time_ns() - 120 * 10**9))
        expired = _req(500.0, 0.0)
        expired.target_namespace, expired.key_id = old.fields.namespace, old.key_id
        expired.nonce, expired.stamp_ns = bytes(old.fields.nonce), old.fields.stamp_ns
        expired.signature = bytes(old.signature)
        for req, code in [(_req(500.0, 0.0), 'unsigned'),
                          (sign_message(_req(500.0, 0.0), stranger, RequestFields, '/inverter'),
                           'unknown_key'),
                          (tampered, 'bad_signature'), (expired, 'expired'),
                          (sign_message(_req(500.0, 0.0), op, RequestFields, '/inverter2'),
                           'wrong_namespace')]:
            r = call(req)
            assert r.refused and not r.scheduled and r.auth_code == code, (code, r.error)
        assert sps == []                                       # nothing was published
        # the operator, through the CLI (signs with $INV_KEYS_DIR/operator.key)
        r = _admit('--p', '500', '--q', '0', '--ack-timeout', '15')
        assert r.returncode == 0, r.stdout + r.stderr
        assert re.search(r'outcome: APPLIED by the controller at step \d+', r.stdout), r.stdout
        assert wait_until(lambda: len(sps) == 1 and any(a.accepted for a in acks)), \
            (len(sps), [(a.certificate_id, a.accepted, a.reason) for a in acks])
        genuine = sps[0]
        # setpoints from the attacker: unsigned, foreign key, tampered, replayed
        base = copy.deepcopy(genuine)
        unsigned = copy.deepcopy(base)
        unsigned.certificate.id, unsigned.key_id, unsigned.signature = 'x-unsigned', '', []
        foreign = copy.deepcopy(base)
        foreign.certificate.id = 'x-foreign'
        sign_setpoint_msg(foreign, stranger)
        tampered_sp = copy.deepcopy(base)
        tampered_sp.start_step += 100
        attacks = [(unsigned, 'x-unsigned', ('unsigned',)),
                   (foreign, 'x-foreign', ('unknown_key',)),
                   (tampered_sp, genuine.certificate.id, ('bad_signature',)),
                   (copy.deepcopy(base), genuine.certificate.id, ('replayed', 'expired'))]
        n_acks = len(acks)
        for m, _, _ in attacks:
            pub.publish(m)
        assert wait_until(lambda: len(acks) >= n_acks + len(attacks), timeout=20.0)
        new = acks[n_acks:]
        for m, cid, codes in attacks:
            got = [a for a in new if a.certificate_id == cid and a.auth_code in codes]
            assert got and not got[0].accepted, (cid, codes, [(a.certificate_id, a.auth_code)
                                                              for a in new])
        assert not any(a.accepted for a in new)
        assert [a.certificate_id for a in acks if a.accepted] == [genuine.certificate.id]
        assert genuine.key_id == key_id(test_keys.admission)
        assert all(p.poll() is None for p in procs.values()), 'a node process died'
        # still serving: a second signed request is applied too
        r = _admit('--p', '300', '--q', '0', '--ack-timeout', '15')
        assert r.returncode == 0 and 'APPLIED' in r.stdout, r.stdout + r.stderr
    finally:
        spin.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        codes = stop(procs)
    assert codes == {'sim': 0, 'controller': 0, 'admission': 0}


def test_admit_without_an_operator_key_says_how_to_get_one(tmp_path):
    r = _admit('--p', '500', '--q', '0', '--keys', str(tmp_path / 'none'), '--timeout', '1')
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'no operator key at' in lines[0] and './run keys init' in lines[0]

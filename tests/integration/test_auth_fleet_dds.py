"""Signed reservations over DDS: one inverter's suite as separate processes
(``./run up --fleet``'s commands, real time), attacked from this test process.

Unsigned, unknown-key, forged, tampered, expired, wrong-inverter and replayed
PREPARE/COMMIT ops to ``/inv1/reserve_setpoint``: every one refused with its
``auth_code``, nothing applied (no setpoint on ``/inv1/setpoint``), every process alive;
then the genuine dispatcher-signed PREPARE and COMMIT (the test process's key set, the one
the processes read through ``$INV_KEYS_DIR``) apply, acknowledged by the controller.
"""

from __future__ import annotations

import os
import threading
import time

import pytest
import yaml
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

from inv_auth.signed import ReservationFields, sign, sign_message  # noqa: E402
from inv_auth.keys import generate_key, key_id  # noqa: E402
from inv_bringup.fleet_up import fleet_commands, start_fleet, stop_fleet  # noqa: E402
from inv_fleet import load_fleet  # noqa: E402


def _call(client, req, timeout=30.0):
    assert client.wait_for_service(timeout_sec=timeout), 'no reserve_setpoint service'
    done = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(timeout), 'no answer: is the admission alive?'
    return fut.result()


def test_forged_reservations_over_dds_are_refused(tmp_path, ros_context):
    from inv_interfaces.msg import Setpoint, SetpointAck
    from inv_interfaces.srv import ReserveSetpoint
    from inv_bringup.suite import _keyset
    from inv_ros.spin import SpinThread
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    ks = _keyset(os.environ['INV_KEYS_DIR'])[0]          # what the processes trust
    ffile = tmp_path / 'one.yaml'
    ffile.write_text(yaml.safe_dump({'fleet': {'name': 'one', 'ts': 0.005, 'inverters': [
        {'name': 'inv1', 'grid': {'kind': 'constant', 'vg': 110.0}}]}}))
    fleet = load_fleet(ffile)
    cmds = fleet_commands(fleet, ffile)
    procs = start_fleet(fleet, cmds, timeout=180.0)
    node = rclpy.create_node('auth_fleet_dds_test', context=ros_context)
    rel = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    sps, acks = [], []
    node.create_subscription(Setpoint, '/inv1/setpoint', sps.append, rel)
    node.create_subscription(SetpointAck, '/inv1/setpoint_ack', acks.append, rel)
    cli = node.create_client(ReserveSetpoint, '/inv1/reserve_setpoint', qos_profile=rel)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    try:
        def op(o, txn, p=300.0, q=0.0):
            now = time.time()
            return ReserveSetpoint.Request(op=o, txn_id=txn, p_ref=p, q_ref=q, mode='sampled',
                                           switch_time=now + 4.0, deadline=now + 3.0,
                                           switch_step=0)
        stranger = generate_key()
        disp = ks.dispatcher
        forged = sign_message(op(1, 'x'), stranger, ReservationFields, '/inv1')
        forged.key_id = key_id(disp)
        tampered = sign_message(op(1, 'y'), disp, ReservationFields, '/inv1')
        tampered.p_ref = 200.0
        old = op(1, 'z')
        s = sign(disp, ReservationFields(
            op=1, txn_id='z', p_ref=old.p_ref, q_ref=old.q_ref, mode='sampled',
            switch_time=old.switch_time, deadline=old.deadline, switch_step=0,
            namespace='/inv1'), now_ns=time.time_ns() - 120 * 10**9)
        old.target_namespace, old.key_id, old.nonce = s.fields.namespace, s.key_id, \
            bytes(s.fields.nonce)
        old.stamp_ns, old.signature = s.fields.stamp_ns, bytes(s.signature)
        attacks = [(op(1, 'a'), 'unsigned'), (op(2, 'a'), 'unsigned'), (op(3, 'a'), 'unsigned'),
                   (sign_message(op(1, 'b'), stranger, ReservationFields, '/inv1'), 'unknown_key'),
                   (sign_message(op(1, 'c'), ks.operator, ReservationFields,
                                 '/inv1'), 'unknown_key'),
                   (forged, 'bad_signature'), (tampered, 'bad_signature'), (old, 'expired'),
                   (sign_message(op(1, 'd'), disp, ReservationFields, '/inv2'), 'wrong_namespace')]
        for req, code in attacks:
            r = _call(cli, req)
            assert not r.ok and r.auth_code == code, (code, r.auth_code, r.reason)
        assert _call(cli, ReserveSetpoint.Request(op=4)).state == 'idle'     # nothing held
        # the genuine transaction (once the admission has a measurement to certify from: an
        # unsigned dry run says so; on a loaded machine the first one may come late); its
        # PREPARE replayed is refused
        from inv_interfaces.srv import RequestSetpoint
        dry = node.create_client(RequestSetpoint, '/inv1/request_setpoint', qos_profile=rel)
        assert dry.wait_for_service(timeout_sec=60.0), 'no request_setpoint service'

        def measured():
            d = _call(dry, RequestSetpoint.Request(p_ref=300.0, q_ref=0.0, dry_run=True))
            return 'no measurement received yet' not in d.error
        assert wait_until(measured, timeout=120.0, period=0.2), 'the admission got no measurement'
        prep = sign_message(op(1, 'txn-dds'), disp, ReservationFields, '/inv1')
        r = _call(cli, prep)
        assert r.ok and r.state == 'reserved', r.reason
        r = _call(cli, prep)
        assert not r.ok and r.auth_code == 'replayed'
        com = ReserveSetpoint.Request(op=2, txn_id='txn-dds', p_ref=prep.p_ref,
                                      q_ref=prep.q_ref, mode='sampled',
                                      switch_time=prep.switch_time, deadline=prep.deadline,
                                      switch_step=0)
        r = _call(cli, sign_message(com, disp, ReservationFields, '/inv1'))
        assert r.ok and r.state == 'committed', r.reason
        cid = r.certificate.id
        assert wait_until(lambda: any(a.certificate_id == cid and a.accepted for a in acks),
                          timeout=60.0), [(a.certificate_id, a.reason) for a in acks]
        assert [sp.certificate.id for sp in sps] == [cid]          # the only setpoint sent
        assert all(p.poll() is None for p in procs.values()), 'a process died'
    finally:
        spin.stop()
        node.destroy_node()
        codes = stop_fleet(procs)
    bad = {k: c for k, c in codes.items() if c not in (0, -2, 130)}
    assert not bad, (f'{len(bad)} of {len(codes)} processes ended badly (exit status; -9: '
                     f'killed after the grace period): {bad}')

"""Certified transition plans through the nodes (in-process Suite, lockstep): a request
rejected as one step is planned, executed by the controller under an adversarial grid
(V_G at every step the value in bounds that brings U closest to a limit, fed to the
simulator through its ``grid.hold`` profile mechanism), with 0 violations in the truth;
cancellation by a new request and by a simulator restart; a forged plan is refused."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_core import PlantParams, control_input, discretise, plant_step  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402
from inv_interfaces.msg import PlanSegment, Setpoint, SetpointAck, VoltageTruth  # noqa: E402
from signing import sign_setpoint_msg  # noqa: E402

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
DISC = discretise(P, DEFAULT_TS)
VGS = np.linspace(P.vg_min, P.vg_max, 201)
LONG = (8000.0, -3000.0)           # one step rejected from the origin; a plan of ~13 steps
LONGER = (6000.0, -1675.0)         # a plan of ~44 steps: still running after the lead
RELIABLE = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)


def _collect(node, msg_type, topic):
    got = []
    node.create_subscription(msg_type, topic, got.append, RELIABLE)
    return got


def _request(s, p, q, plan=True, timeout=30.0):
    assert s.client.wait_for_service(timeout_sec=timeout)
    fut = s.client.call_async(s.signed_request(float(p), float(q), plan=plan))
    done = threading.Event()
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(timeout), 'no answer from the admission node'
    return fut.result()


def _adversary(segments, start, x_start, steps):
    """Independent of the certificate code: the schedule simulated with inv_core, V_G at
    every step the worst of 201 values (the state does not depend on V_G, so the choice
    made on the predicted command is the choice on the executed one). Returns the hold
    text for the simulator and the worst U predicted (V)."""
    starts = [s0 for s0, _ in segments]
    x = np.array(x_start, dtype=float)
    hold, extremes = [], []
    for k in range(steps):
        v = np.array(segments[int(np.searchsorted(starts, k, side='right')) - 1][1])
        w = control_input(P, x, v, 0.0, K)
        u = np.hypot(w[0] + VGS ** 2, w[1]) / VGS
        i = int(np.argmin(np.minimum(u - P.u_min, P.u_max - u)))
        hold.append(f'{start + k}:{float(VGS[i])!r}')
        extremes.append(u[i])
        x = plant_step(DISC, x, w + [VGS[i] ** 2, 0.0], VGS[i] ** 2)
    return ', '.join(hold), np.array(extremes)


def _suite(ros_context, record=None):
    from inv_certificate.plan import warm_up
    warm_up(P)
    return Suite(SuiteConfig(stop_at_step=0, max_measurement_age=3600.0, record=record,
                             grid={'kind': 'constant', 'vg': 110.0}), context=ros_context)


def _plan_ack_phases(acks, cid):
    return [(a.plan_phase, a.accepted) for a in acks if a.certificate_id == cid]


def test_plan_executed_under_an_adversarial_grid_and_forged_plan_refused(ros_context, tmp_path):
    bag = tmp_path / 'plan.mcap'
    s = _suite(ros_context, record=str(bag))
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    truth = _collect(s.operator, VoltageTruth, '/inverter/truth')
    sent = _collect(s.operator, Setpoint, '/inverter/setpoint')
    try:
        s.run_to(5)
        one = _request(s, *LONG, plan=False)
        assert not one.admitted and one.plan_status == ''
        r = _request(s, *LONG)
        assert r.plan_status == 'planned' and r.admitted and r.scheduled, r.error
        assert r.plan_holds_admitted
        segs = tuple((int(g.start_step), (g.p_ref, g.q_ref)) for g in r.segments)
        assert segs[0][0] == 0 and segs[-1][1] == LONG and len(segs) > 2
        assert r.plan_duration_steps == segs[-1][0]
        start, cid = int(r.certificate.start_step), r.certificate.id
        np.testing.assert_allclose(r.certificate.x0, (0.0, 0.0), atol=1e-9)   # at rest there
        text, extremes = _adversary(segs, start, (0.0, 0.0), segs[-1][0] + 300)
        assert extremes.max() > P.u_max - 0.5        # the adversary comes close to the limit
        res = s.sim.set_parameters([Parameter('grid.hold', value=text)])[0]
        assert res.successful, res.reason
        end = start + segs[-1][0] + 300
        s.run_to(end)
        assert wait_until(lambda: len(_plan_ack_phases(acks, cid)) == 2)
        assert _plan_ack_phases(acks, cid) == [('started', True), ('completed', True)]
        assert wait_until(lambda: any(t.step == end for t in truth))
        assert s.sim.sim.violation_count == 0
        run = [t for t in truth if start <= t.step < end]
        assert len(run) == end - start and not any(t.violation for t in run)
        np.testing.assert_allclose([t.u_mag for t in run], extremes[:len(run)], atol=1e-6)
        (sp,) = [m for m in sent if m.certificate.id == cid]
        assert [(g.start_step, g.p_ref, g.q_ref) for g in sp.segments] == \
            [(g.start_step, g.p_ref, g.q_ref) for g in r.segments]
        # a forged plan: fine up to its last switch, but the tail from there violates
        forged = Setpoint()
        forged.start_step = end + 3
        forged.run_id = sp.run_id
        forged.certificate = sp.certificate
        forged.certificate.id = 'forged-plan'
        forged.certificate.x_ref = [5000.0, -1200.0]
        forged.pairing_token = s.pairing_token
        forged.segments = [PlanSegment(start_step=0, p_ref=LONG[0], q_ref=LONG[1]),
                           PlanSegment(start_step=1, p_ref=5000.0, q_ref=-1200.0)]
        # authentic (signed with the admission key, as tests/signing.py does): the
        # controller's plan re-verification, not the signature check, must refuse it
        sign_setpoint_msg(forged, s.keys.admission, '/inverter')
        pub = s.operator.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        pub.publish(forged)
        s.run_to(end + 50)
        assert wait_until(lambda: _plan_ack_phases(acks, 'forged-plan'))
        (bad,) = [a for a in acks if a.certificate_id == 'forged-plan']
        assert not bad.accepted and 'does not verify' in bad.reason
        assert tuple(s.controller.core.active[:2]) == LONG
    finally:
        s.close()
    # recorded, re-certified (the plan as a plan) and audited like single setpoints
    from inv_bag.audit import audit
    from inv_bag.recertify import recertify
    from inv_bag.bagdata import load_run
    run = load_run(bag)
    (d,) = [d for d in run.decisions if d['plan_status'] == 'planned']
    assert d['segments'] == segs
    rc = recertify(run.decisions)
    assert rc.ok, rc.lines()
    rep = audit(run)
    assert rep.ok, rep.lines()
    # a tampered plan in the record is caught: one switch earlier breaks the proof
    bad = dict(d, segments=((0, segs[0][1]), (1, segs[-1][1])))
    assert not recertify([bad]).ok


def test_plan_cancelled_by_a_new_request_and_by_a_restart(ros_context):
    s = _suite(ros_context)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    try:
        s.run_to(5)
        r = _request(s, *LONGER)
        assert r.scheduled and r.plan_status == 'planned', r.error
        start, cid = int(r.certificate.start_step), r.certificate.id
        s.run_to(start + 1)
        new = _request(s, 3350.0, -650.0)
        assert new.scheduled and new.plan_status == 'direct', new.error
        assert new.certificate.start_step < start + r.plan_duration_steps
        s.run_to(int(new.certificate.start_step) + 200)
        assert wait_until(lambda: len(_plan_ack_phases(acks, cid)) == 2)
        assert _plan_ack_phases(acks, cid) == [('started', True), ('stopped', False)]
        stop = [a for a in acks if a.certificate_id == cid][-1]
        assert 'cancelled' in stop.reason and stop.applied_step == new.certificate.start_step
        assert wait_until(lambda: any(a.certificate_id == new.certificate.id and a.accepted
                                      for a in acks))
        assert tuple(s.controller.core.active[:2]) == (3350.0, -650.0)
        # a second plan, stopped by a simulator restart
        r2 = _request(s, *LONGER)
        assert r2.scheduled and r2.plan_status == 'planned', r2.error
        s.run_to(int(r2.certificate.start_step) + 3)
        s.restart_sim(hold_at=100)
        assert wait_until(lambda: len(_plan_ack_phases(acks, r2.certificate.id)) == 2)
        assert _plan_ack_phases(acks, r2.certificate.id) == [('started', True), ('stopped', False)]
        assert 'restarted' in [a for a in acks if a.certificate_id == r2.certificate.id][-1].reason
        assert wait_until(lambda: s.sim.paused and s.sim.sim.step == 101)
        assert s.controller.core.plan is None
        assert tuple(s.controller.core.active[:2]) == (0.0, 0.0)
        assert s.sim.sim.violation_count == 0
    finally:
        s.close()

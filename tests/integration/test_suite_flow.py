"""The whole flow in one process (no launch): simulator, controller, admission,
operator client, on one executor thread, in a fresh Context per test."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

from inv_certificate.certificate import certify  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from signing import sign_setpoint_msg  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_interfaces.msg import Decision, Setpoint, SetpointAck, VoltageTruth  # noqa: E402

K = (0.08, 0.06, -0.02, 0.16)
P = PlantParams()


def _collect(node, msg_type, topic):
    got, lock = [], threading.Lock()

    def cb(m):
        with lock:
            got.append(m)
    node.create_subscription(msg_type, topic, cb, 1000)
    return got



@pytest.fixture(params=['events', 'single'])
def suite(request, ros_context):
    cfg = SuiteConfig(gain=K, stop_at_step=0, executor=request.param, allow_gain_parameter=True,
                      grid={'kind': 'random_walk', 'sigma': 0.5, 'seed': 11},
                      max_measurement_age=3600.0)
    s = Suite(cfg, context=ros_context)
    try:
        yield s
    finally:
        s.close()


def test_admitted_setpoint_switches_exactly_and_never_violates(suite):
    truths = _collect(suite.operator, VoltageTruth, '/inverter/truth')
    acks = _collect(suite.operator, SetpointAck, '/inverter/setpoint_ack')
    decisions = _collect(suite.operator, Decision, '/inverter/decisions')
    suite.run_to(50)
    r = suite.request(500.0, 0.0)
    assert not r.refused and r.admitted and r.scheduled, r.error or r.certificate.reason
    start = r.certificate.start_step
    assert start == 50 + suite.cfg.lead_steps
    states = {}
    orig = suite.controller.core.on_measurement

    def spy(step, run_id, p, q, vg):
        states[step] = (p, q)
        return orig(step, run_id, p, q, vg)
    suite.controller.core.on_measurement = spy
    suite.run_to(400)
    # the certificate started from the exact state at the switch (prediction is exact)
    np.testing.assert_allclose(r.certificate.x0, states[start], rtol=1e-9, atol=1e-6)
    assert wait_until(lambda: len(acks) >= 1 and len(decisions) >= 1)
    assert acks[0].accepted and acks[0].applied_step == start
    assert acks[0].certificate_id == r.certificate.id
    assert decisions[0].admitted and decisions[0].scheduled
    assert suite.controller.core.active[:2] == (500.0, 0.0)
    assert wait_until(lambda: len(truths) >= 400)
    assert suite.sim.sim.violation_count == 0
    assert all(not t.violation for t in truths)
    # the worst case the certificate promised bounds what the simulator saw after the switch
    u = np.array([t.u_mag for t in truths if t.step >= start])
    assert u.min() >= r.certificate.u_min_worst - 1e-9
    assert u.max() <= r.certificate.u_max_worst + 1e-9


def test_rejection_has_witness_and_the_node_stays_up(suite):
    suite.run_to(10)
    r = suite.request(900.0, 100.0)
    assert not r.refused and not r.admitted and not r.scheduled
    c = r.certificate
    assert c.has_witness and c.witness_limit == 'upper' and c.witness_u > P.u_max
    assert c.margin_upper < 0 and 'rejected' in c.reason
    assert r.has_suggestion and 'itself is inadmissible' in r.error    # [900, 100]: steady too
    assert certify(P, (r.suggested_p, r.suggested_q), tuple(c.x0), np.reshape(K, (2, 2)),
                   mode='steady').admitted
    for p, q, mode, needle in [(math.nan, 0.0, '', 'finite'), (math.inf, 1.0, '', 'finite'),
                               (1e12, 0.0, '', 'outside'), (1.0, 1.0, 'bogus', 'unknown')]:
        bad = suite.request(p, q, mode)
        assert bad.refused and needle in bad.error
    suite.run_to(60)                       # still stepping, still answering
    assert suite.request(500.0, 0.0, dry_run=True).admitted
    assert suite.controller.core.active[:2] == (0.0, 0.0)   # rejected / dry runs not scheduled


def test_setpoint_without_valid_certificate_is_refused_by_controller(suite):
    acks = _collect(suite.operator, SetpointAck, '/inverter/setpoint_ack')
    pub = suite.operator.create_publisher(Setpoint, '/inverter/setpoint', 10)
    suite.run_to(20)
    # a genuine certificate, tampered to a setpoint it does not cover
    r = suite.request(500.0, 0.0, dry_run=True)
    r.certificate.x_ref = [900.0, 100.0]
    forged = Setpoint(start_step=40, run_id=suite.sim.sim.run_id, certificate=r.certificate,
                      pairing_token=suite.pairing_token)   # its own token: the certificate is wrong
    sign_setpoint_msg(forged, suite.keys.admission)       # and authentic: a faulty admission
    assert wait_until(lambda: pub.get_subscription_count() >= 1)
    pub.publish(forged)
    assert wait_until(lambda: suite.controller.core.pending != [])
    suite.run_to(60)
    assert wait_until(lambda: len(acks) >= 1)
    assert not acks[0].accepted and 'does not hold from the controller' in acks[0].reason
    assert suite.controller.core.active[:2] == (0.0, 0.0)
    assert suite.sim.sim.violation_count == 0


def test_simulator_restart_is_noticed(suite):
    suite.run_to(30)
    assert suite.request(500.0, 0.0).scheduled
    suite.run_to(100)
    assert suite.controller.core.active[:2] == (500.0, 0.0)
    old = suite.sim.sim.run_id
    # the restarted run is held at its first step, so the test decides when it goes on
    assert suite.restart_sim(hold_at=0) != old
    suite.run_to(20)
    assert suite.controller.core.active == (0.0, 0.0, '')     # back to the hold setpoint
    assert suite.admission.core.latest.run_id == suite.sim.sim.run_id
    r = suite.request(500.0, 0.0)
    assert r.scheduled and r.certificate.start_step == 20 + suite.cfg.lead_steps


def test_gain_change_is_followed_by_the_admission_node(suite):
    from rclpy.parameter import Parameter
    new = [0.04, 0.03, -0.01, 0.08]
    suite.run_to(10)
    bad = suite.controller.set_parameters([Parameter('gain', value=[-0.08, -0.06, 0.02, -0.16])])
    assert not bad[0].successful and 'spectral radius' in bad[0].reason
    assert suite.controller.set_parameters([Parameter('gain', value=new)])[0].successful
    # pending until its switch step (10 + gain_lead_steps): requests are refused meanwhile
    assert wait_until(lambda: suite.admission.core.gain_pending is not None)
    r = suite.request(500.0, 0.0)
    assert r.refused and 'gain change' in r.error and 'pending' in r.error
    switch = 10 + suite.controller.core.gain_lead_steps
    suite.run_to(switch + 1)
    assert wait_until(lambda: np.allclose(suite.admission.core.gain.ravel(), new))
    assert suite.admission.core.gain_from_step == switch
    r = suite.request(500.0, 0.0)
    assert r.scheduled and list(r.certificate.gain) == pytest.approx(new)
    suite.run_to(200)
    assert suite.controller.core.active[:2] == (500.0, 0.0)
    assert suite.sim.sim.violation_count == 0

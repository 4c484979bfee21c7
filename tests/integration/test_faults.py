"""Bad input and faults against the in-process suite: refusals that name the problem,
nodes that stay up, nothing recorded lost; stale / missing measurements, V_G outside its
bounds, a simulator restart mid-run, foreign and tampered setpoints."""

from __future__ import annotations

import math
import threading
import time

import pytest
from signing import sign_setpoint_msg
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.parameter import Parameter  # noqa: E402

from inv_admission.admission import AdmissionConfig, validate_config  # noqa: E402
from inv_bag.audit import audit  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_interfaces.msg import Setpoint, SetpointAck  # noqa: E402

K = (0.08, 0.06, -0.02, 0.16)
NAN, INF = math.nan, math.inf
UNSTABLE = [-0.08, -0.06, 0.02, -0.16]     # the paper's K under u = -K e



def _collect(node, msg_type, topic):
    got = []
    node.create_subscription(msg_type, topic, got.append, 1000)
    return got


def _suite(ros_context, tmp_path=None, **kw):
    kw.setdefault('max_measurement_age', 3600.0)
    cfg = SuiteConfig(gain=K, stop_at_step=0, record=str(tmp_path / 'run.mcap') if tmp_path else None,
                      grid=kw.pop('grid', {'kind': 'random_walk', 'sigma': 0.3, 'seed': 2}), **kw)
    return Suite(cfg, context=ros_context)


def _all_recorded(s) -> bool:
    pub = s.published()
    return wait_until(lambda: all(s.recorder.counts().get(t, 0) >= n for t, n in pub.items())) \
        and all(s.recorder.counts().get(t, 0) == n for t, n in pub.items())


# node, parameter, value, words the refusal must contain
BAD_PARAMETERS = [
    ('sim', 'plant.vg_min', 200.0, 'read-only'),          # inverted bounds
    ('sim', 'plant.u_min', -1.0, 'read-only'),            # negative limit
    ('sim', 'x0', [1.0, 2.0, 3.0], 'read-only'),          # wrong array size
    ('sim', 'grid.vg', NAN, 'finite'),
    ('sim', 'grid.vg', INF, 'finite'),
    ('sim', 'grid.vg2', -INF, 'finite'),
    ('sim', 'grid.vg', 1e12, 'implausible'),
    # below the band the controller commands (a lockstep loop stalled on it: the fuzz test)
    ('sim', 'grid.vg', 1e-308, 'implausible'),
    ('sim', 'grid.vg2', 300.0, 'implausible'),
    ('sim', 'grid.vg', -5.0, 'positive'),
    ('sim', 'grid.amplitude', -1.0, '>= 0'),
    ('sim', 'grid.frequency', -3.0, '>= 0'),
    ('sim', 'grid.kind', 'bogus', 'unknown'),
    ('sim', 'grid.hold', '3:-1', 'hold'),
    ('sim', 'grid.hold', '3:1e12', 'implausible'),
    ('sim', 'grid.vg', 'abc', 'type'),
    ('sim', 'resend_period', NAN, 'range'),
    ('controller', 'gain', [1.0, 2.0, 3.0], 'shape'),
    ('controller', 'gain', [NAN, 0.0, 0.0, 0.0], 'finite'),
    ('controller', 'gain', [INF, 0.0, 0.0, 0.0], 'finite'),
    ('controller', 'gain', UNSTABLE, 'does not stabilise'),
    ('controller', 'gain', [1e12, 0.0, 0.0, 1e12], 'does not stabilise'),
    ('controller', 'plant.u_max', 1.0, 'read-only'),
    ('controller', 'hold_ref', [1.0], 'read-only'),
    ('admission', 'max_measurement_age', NAN, 'range'),
    ('admission', 'max_measurement_age', -1.0, 'range'),
    ('admission', 'max_measurement_age', 1e12, 'range'),
    ('admission', 'gain', [1.0, 2.0, 3.0], 'read-only'),
    ('admission', 'plant.vg_max', 100.0, 'read-only'),
    ('admission', 'default_mode', 'bogus', 'read-only'),
]

BAD_REQUESTS = [(NAN, 0.0, '', 'finite'), (0.0, NAN, '', 'finite'), (INF, 0.0, '', 'finite'),
                (0.0, -INF, '', 'finite'), (1e12, 0.0, '', 'outside the range'),
                (-1e12, 0.0, '', 'outside the range'), (500.0, 0.0, 'bogus', 'unknown')]


def test_bad_parameters_and_requests_are_refused_and_nothing_is_lost(ros_context, tmp_path):
    s = _suite(ros_context, tmp_path, allow_gain_parameter=True)   # bad gains refused by value
    try:
        s.run_to(10)
        before = {n: {p: n.get_parameter(p).value for p in ('plant.vg_min', 'plant.u_max')}
                  for n in (s.sim, s.controller, s.admission)}
        nodes = {'sim': s.sim, 'controller': s.controller, 'admission': s.admission}
        wrong = []
        for node, name, value, needle in BAD_PARAMETERS:
            r = nodes[node].set_parameters([Parameter(name, value=value)])[0]
            if r.successful or needle.lower() not in r.reason.lower():
                wrong.append((node, name, value, r.successful, r.reason))
        assert not wrong
        for p, q, mode, needle in BAD_REQUESTS:
            r = s.request(p, q, mode)
            assert r.refused and not r.scheduled and needle in r.error, (p, q, mode, r.error)
        # nothing changed, every node still works
        assert before == {n: {p: n.get_parameter(p).value for p in ('plant.vg_min', 'plant.u_max')}
                          for n in (s.sim, s.controller, s.admission)}
        assert list(s.controller.core.gain.ravel()) == list(K)
        s.run_to(40)
        r = s.request(500.0, 0.0)
        assert r.scheduled, r.certificate.reason
        s.run_to(120)
        assert s.controller.core.active[:2] == (500.0, 0.0)
        assert s.sim.sim.violation_count == 0
        assert _all_recorded(s)
    finally:
        s.close()


def test_bad_parameters_over_the_parameter_service(ros_context):
    from rclpy.parameter_client import AsyncParameterClient
    s = _suite(ros_context, allow_gain_parameter=True)   # bad gains refused by value
    try:
        s.run_to(5)
        for node, name, value, needle in [('/inverter/sim', 'grid.vg', NAN, 'finite'),
                                          ('/inverter/controller', 'gain', [1.0, 2.0, 3.0], 'shape'),
                                          ('/inverter/controller', 'gain', UNSTABLE, 'stabilise'),
                                          ('/inverter/sim', 'plant.vg_min', 120.0, 'read-only')]:
            cli = AsyncParameterClient(s.operator, node)
            assert cli.wait_for_services(timeout_sec=10.0)
            done = threading.Event()
            fut = cli.set_parameters([Parameter(name, value=value)])
            fut.add_done_callback(lambda _f: done.set())
            assert done.wait(10.0)
            res = fut.result().results[0]
            assert not res.successful and needle in res.reason, res.reason
        s.run_to(20)
    finally:
        s.close()


def test_bad_start_up_configuration_is_refused_with_the_reason(ros_context):
    from inv_admission.admission_node import AdmissionNode
    from inv_controller.controller_node import ControllerNode
    from inv_sim.sim_node import SimNode
    P = PlantParams()
    assert any('does not stabilise' in e for e in
               validate_config(AdmissionConfig(params=P, gain=tuple(UNSTABLE))))
    assert any('lead_steps' in e for e in
               validate_config(AdmissionConfig(params=P, gain=K, lead_steps=0)))
    assert any('hold_ref' in e for e in
               validate_config(AdmissionConfig(params=P, gain=K, hold_ref=(NAN, 0.0))))
    assert validate_config(AdmissionConfig(params=P, gain=K)) == []
    for cls, overrides, needle in [
            (SimNode, [Parameter('plant.vg_min', value=120.0)], 'must be below'),
            (SimNode, [Parameter('plant.u_min', value=-1.0)], 'positive'),
            (SimNode, [Parameter('x0', value=[1.0, 2.0, 3.0])], 'x0'),
            (ControllerNode, [Parameter('gain', value=UNSTABLE)], 'does not stabilise'),
            (ControllerNode, [Parameter('gain', value=[1.0, 2.0, 3.0])], 'shape'),
            (AdmissionNode, [Parameter('gain', value=UNSTABLE)], 'does not stabilise'),
            # the plant model proved (plant.uncertainty.*, control.delay), both nodes
            *[(cls_, ov, nd) for cls_ in (ControllerNode, AdmissionNode) for ov, nd in [
                ([Parameter('plant.uncertainty.l_lo', value=0.005)],
                 'plant.uncertainty.l_lo = 0.005 H exceeds plant.uncertainty.l_hi'),
                ([Parameter('plant.uncertainty.r_hi', value=-1.0)], 'plant.uncertainty.r_hi'),
                ([Parameter('control.delay', value=2)], 'control.delay'),
                ([Parameter('control.delay', value=1)], 'needs a finite grid.rate')]]]:
        with pytest.raises(ValueError, match=needle):
            cls(context=ros_context, parameter_overrides=overrides)


def test_no_measurement_then_stale_then_fresh(ros_context, test_keys):
    from inv_admission.admission_node import AdmissionNode
    from inv_interfaces.srv import RequestSetpoint
    from rclpy.executors import SingleThreadedExecutor

    from inv_ros.spin import SpinThread
    alone = AdmissionNode(context=ros_context, namespace='/alone')
    node = rclpy.create_node('asker', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(alone)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    try:
        # no simulator running: the service answers, and says why it cannot certify
        cli = node.create_client(RequestSetpoint, '/alone/request_setpoint')
        assert cli.wait_for_service(timeout_sec=10.0)
        done = threading.Event()
        from inv_auth.signed import RequestFields, sign_message
        fut = cli.call_async(sign_message(RequestSetpoint.Request(p_ref=500.0, q_ref=0.0),
                                              test_keys.operator, RequestFields, '/alone'))
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(10.0)
        r = fut.result()
        assert r.refused and 'no measurement received yet' in r.error, r.error
    finally:
        spin.stop()
        alone.destroy_node()
        node.destroy_node()
    s = _suite(ros_context, max_measurement_age=0.2)
    try:
        s.run_to(10)                                   # held: the measurement ages
        time.sleep(0.3)
        r = s.request(500.0, 0.0)
        assert r.refused and 'old' in r.error and 'stalled' in r.error, r.error
        s.run_to(20)                                   # fresh again: answered
        assert s.request(500.0, 0.0).scheduled
    finally:
        s.close()


def test_vg_outside_its_bounds_refuses_then_recovers(ros_context):
    s = _suite(ros_context, grid={'kind': 'constant', 'vg': 110.0})
    try:
        s.run_to(10)
        assert s.sim.set_parameters([Parameter('grid.vg', value=120.0)])[0].successful
        s.run_to(20)
        r = s.request(500.0, 0.0)
        assert r.refused and 'outside the certified bounds' in r.error, r.error
        assert s.sim.set_parameters([Parameter('grid.vg', value=110.0)])[0].successful
        s.run_to(30)
        assert s.request(500.0, 0.0).scheduled
    finally:
        s.close()


def test_restart_mid_run_drops_the_pending_setpoint_and_the_audit_passes(ros_context, tmp_path):
    s = _suite(ros_context, tmp_path)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    try:
        s.run_to(30)
        r = s.request(500.0, 0.0)                      # planned for step 50: still pending
        assert r.scheduled and r.certificate.start_step == 50
        assert wait_until(lambda: s.controller.core.pending != [])
        old = s.sim.sim.run_id
        s.restart_sim(hold_at=0)
        s.run_to(60)
        assert s.sim.sim.run_id != old
        assert wait_until(lambda: len(acks) >= 1)
        assert not acks[0].accepted and 'restarted' in acks[0].reason
        assert s.controller.core.active == (0.0, 0.0, '')
        assert s.admission.core.schedule.entries == []
        r2 = s.request(400.0, 0.0)
        assert r2.scheduled and r2.certificate.start_step == 80
        s.run_to(150)
        assert s.controller.core.active[:2] == (400.0, 0.0)
        assert _all_recorded(s)
    finally:
        s.close()
    rep = audit(load_run(tmp_path / 'run.mcap'))
    assert rep.ok, str(rep)
    assert any('refused by the controller' in n and 'restarted' in n for n in rep.notes)


def _forgeries(genuine_ok, genuine_rejected, run_id, token=''):
    """(setpoint, words the controller's refusal must contain)."""
    def sp(p, q, cert, start, **edit):
        cert = copy.deepcopy(cert)
        cert.x_ref = [p, q]                 # the setpoint is the certificate's x_ref
        m = Setpoint(start_step=start, run_id=run_id, certificate=cert, pairing_token=token)
        for k, v in edit.items():
            setattr(m, k, v)
        return m
    import copy
    no_id = copy.deepcopy(genuine_ok)
    no_id.id = ''
    flipped = copy.deepcopy(genuine_rejected)
    flipped.admitted = True
    bad_gain = copy.deepcopy(genuine_ok)
    bad_gain.gain = [0.08, 0.06, NAN, 0.16]     # float64[4] on the wire: sizes are fixed
    other_gain = copy.deepcopy(genuine_ok)
    other_gain.gain = [0.04, 0.03, -0.01, 0.08]
    x_ref = tuple(genuine_ok.x_ref)
    return [
        (sp(*x_ref, no_id, 40), 'no certificate id'),
        (sp(*tuple(genuine_rejected.x_ref), flipped, 42), 'does not hold from the controller'),
        (sp(*x_ref, bad_gain, 44), 'gain is not finite'),
        (sp(*x_ref, other_gain, 46), 'computed for gain'),
        (sp(*x_ref, genuine_ok, 48, run_id=run_id + 7), 'simulator run'),
        (sp(900.0, 100.0, genuine_ok, 50), 'does not hold from the controller'),   # tampered
        (sp(NAN, 0.0, genuine_ok, 52), 'not finite'),
    ]


def test_foreign_and_tampered_setpoints_are_refused_and_reported(ros_context):
    s = _suite(ros_context)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    pub = s.operator.create_publisher(Setpoint, '/inverter/setpoint', 100)
    try:
        s.run_to(20)
        ok = s.request(500.0, 0.0, dry_run=True)
        rej = s.request(900.0, 100.0, dry_run=True)
        assert ok.admitted and not rej.admitted
        forged = _forgeries(ok.certificate, rej.certificate, s.sim.sim.run_id, s.pairing_token)
        # signed with the suite's own admission key (a faulty admission): the controller's
        # re-verification must refuse them; a NaN has no signed encoding, so those stay
        # unsigned and are refused before (their refusals come first, at applied_step 0)
        signed, unsigned = [], []
        for m, needle in forged:
            try:
                signed.append((sign_setpoint_msg(m, s.keys.admission), needle))
            except ValueError:
                unsigned.append((m, 'not authorized: unsigned'))
        assert len(unsigned) == 2
        forged = unsigned + signed
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        for m, _ in forged:
            pub.publish(m)
        s.run_to(70)
        assert wait_until(lambda: len(acks) >= len(forged))
        assert len(acks) == len(forged)
        for ack, (m, needle) in zip(sorted(acks, key=lambda a: a.applied_step), forged):
            assert not ack.accepted and needle in ack.reason, (needle, ack.reason)
        assert s.controller.core.active == (0.0, 0.0, '')
        assert s.sim.sim.violation_count == 0
        s.run_to(80)                                   # the controller is still running
        assert s.request(500.0, 0.0).scheduled
    finally:
        s.close()

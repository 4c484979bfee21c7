"""The nodes through ROS: a gain change mid-transient (issue 9's example), pairing of a
controller with its admission, two suites side by side, and a fuzz of every input of every
node."""

from __future__ import annotations

import math
import random
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN  # noqa: E402
from inv_interfaces.msg import Command, Measurement, Setpoint, SetpointAck  # noqa: E402
from inv_interfaces.srv import RequestSetpoint  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402
from inv_auth.signed import RequestFields, sign_message  # noqa: E402
from signing import sign_setpoint_msg  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'unit'))
from test_gain_change import K1, TARGET, TOL, _worst_excursion  # noqa: E402

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _collect(node, msg_type, topic):
    got = []
    node.create_subscription(msg_type, topic, got.append, RELIABLE)
    return got


def _call(node, srv_type, name, request, timeout=10.0):
    cli = node.create_client(srv_type, name)
    try:
        assert cli.wait_for_service(timeout_sec=timeout), name
        done = threading.Event()
        fut = cli.call_async(request)
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(timeout), f'no answer from {name}'
        return fut.result()
    finally:
        node.destroy_client(cli)


# --------------------------------------------------------------------------- gain example

def test_gain_change_mid_transient_through_the_nodes(ros_context):
    """Issue 9 item 1: [3350, -650] from the origin, K1 set 15 steps into the transient,
    V_G constant at 114.4 V: no violation, and the controller's decision at the switch
    agrees with an independent simulation from the state it measured there."""
    s = Suite(SuiteConfig(gain=DEFAULT_GAIN, stop_at_step=0, max_measurement_age=3600.0,
                          grid={'kind': 'constant', 'vg': 114.4}, allow_gain_parameter=True),
              context=ros_context)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    try:
        r = s.request(*TARGET)
        assert r.scheduled, r.error or r.certificate.reason
        start = r.certificate.start_step
        s.run_to(start + 15)
        res = s.controller.set_parameters([Parameter('gain', value=K1.ravel().tolist())])[0]
        if not res.successful:                  # refused already at scheduling: say why
            assert 'not certified under the new gain' in res.reason, res.reason
        switch = start + 15 + s.controller.core.gain_lead_steps
        s.run_to(switch + 300)
        assert s.sim.sim.violation_count == 0
        gain_acks = [a for a in acks if a.certificate_id.startswith('gain-change-')]
        if res.successful:
            assert wait_until(lambda: any(a.certificate_id.startswith('gain-change-')
                                          for a in acks))
            gain_acks = [a for a in acks if a.certificate_id.startswith('gain-change-')]
            (ack,) = gain_acks
            assert ack.applied_step == switch
            x_sw = tuple(ack.certificate.x0)          # the state it measured at the switch
            must_refuse = _worst_excursion(x_sw, TARGET, K1) > TOL
            assert ack.accepted != must_refuse, (ack.reason, x_sw)
            want = K1 if ack.accepted else np.array(DEFAULT_GAIN).reshape(2, 2)
            assert np.allclose(s.controller.core.gain, want)
            assert np.allclose(s.controller.get_parameter('gain').value, want.ravel())
            assert wait_until(lambda: s.admission.core.gain_pending is None)
            assert np.allclose(s.admission.core.gain, want)
        else:
            assert gain_acks == []
    finally:
        s.close()


# --------------------------------------------------------------------------- pairing

def test_setpoint_from_another_admission_is_refused_with_the_reason(ros_context):
    s = Suite(SuiteConfig(stop_at_step=0, max_measurement_age=3600.0), context=ros_context)
    acks = _collect(s.operator, SetpointAck, '/inverter/setpoint_ack')
    pub = s.operator.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
    try:
        s.run_to(10)
        mine = s.controller.core.pairing_token
        r = s.request(500.0, 0.0, dry_run=True)
        assert r.admitted and not r.scheduled
        sp = Setpoint(start_step=40, run_id=s.sim.sim.run_id, certificate=r.certificate,
                      pairing_token=mine + 'other')
        sign_setpoint_msg(sp, s.keys.admission)    # authentic, but for another pairing
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        pub.publish(sp)
        assert wait_until(lambda: len(acks) >= 1)
        assert not acks[0].accepted and acks[0].auth_code == 'wrong_pairing' \
            and 'another controller pairing' in acks[0].reason
        s.run_to(60)
        assert s.controller.core.active[:2] == (0.0, 0.0)
        r = s.request(500.0, 0.0)                 # the paired one is applied
        assert r.scheduled
        s.run_to(r.certificate.start_step + 1)
        assert wait_until(lambda: any(a.accepted for a in acks))
        assert s.controller.core.active[:2] == (500.0, 0.0)
    finally:
        s.close()


# --------------------------------------------------------------------------- namespaces

class _MiniSuite:
    """sim, controller, admission in namespace ``ns`` with ``token`` (lockstep)."""

    def __init__(self, context, ns: str, token: str, grid_vg: float) -> None:
        from inv_admission.admission_node import AdmissionNode
        from inv_controller.controller_node import ControllerNode
        from inv_sim.sim_node import SimNode
        args = ['--ros-args', '-r', f'__ns:={ns}']
        tok = [Parameter('pairing_token', value=token)]
        self.controller = ControllerNode(context=context, cli_args=args, parameter_overrides=tok)
        self.admission = AdmissionNode(context=context, cli_args=args, parameter_overrides=tok + [
            Parameter('max_measurement_age', value=3600.0)])
        self.sim = SimNode(context=context, cli_args=args, parameter_overrides=[
            Parameter('stop_at_step', value=50), Parameter('grid.vg', value=grid_vg)])
        self.nodes = [self.controller, self.admission, self.sim]


def test_two_suites_side_by_side_do_not_see_each_other(ros_context, test_keys):
    from rclpy.experimental import EventsExecutor
    a = _MiniSuite(ros_context, '/inv_a', 'aaaa', 110.0)
    b = _MiniSuite(ros_context, '/inv_b', 'bbbb', 108.0)
    op = rclpy.create_node('operator', context=ros_context)
    acks_b = _collect(op, SetpointAck, '/inv_b/setpoint_ack')
    ex = EventsExecutor(context=ros_context)
    for n in a.nodes + b.nodes + [op]:
        ex.add_node(n)
    spin = SpinThread(ex).start()
    try:
        for m in (a, b):
            assert wait_until(lambda m=m: m.sim.paused and m.admission.core.latest is not None
                              and m.admission.core.latest.step == 50)
        assert set(a.sim.published) == {'/inv_a/measurement', '/inv_a/truth',
                                        '/diagnostics'}   # its plant status
        assert set(a.controller.published) == {'/inv_a/command', '/inv_a/setpoint_ack'}
        assert set(a.admission.published) == {'/inv_a/decisions', '/inv_a/setpoint',
                                              '/diagnostics'}   # shared by ROS convention
        # each admission node saw its own simulator only (V_G tells them apart)
        assert a.admission.core.latest.vg == pytest.approx(110.0)
        assert b.admission.core.latest.vg == pytest.approx(108.0)
        r = _call(op, RequestSetpoint, '/inv_a/request_setpoint',
                  sign_message(RequestSetpoint.Request(p_ref=500.0, q_ref=0.0),
                                   test_keys.operator, RequestFields, '/inv_a'))
        assert r.scheduled, r.error
        a.sim.set_parameters([Parameter('stop_at_step', value=200)])
        b.sim.set_parameters([Parameter('stop_at_step', value=200)])
        assert wait_until(lambda: a.controller.core.active[:2] == (500.0, 0.0))
        assert wait_until(lambda: b.sim.paused and b.sim.sim.step == 201)
        assert b.controller.core.active[:2] == (0.0, 0.0) and b.controller.core.pending == []
        assert acks_b == [] and b.admission.published['/inv_b/decisions'] == 0
        assert a.sim.sim.violation_count == 0 and b.sim.sim.violation_count == 0
    finally:
        spin.stop()
        for n in a.nodes + b.nodes + [op]:
            n.destroy_node()


# --------------------------------------------------------------------------- fuzz

EXTREME = [0.0, -0.0, 1e308, -1e308, 1e-308, -1e-308, 1e200, -1e200, math.nan, math.inf,
           -math.inf, 5e-324, 1e154, 3350.0, -650.0]
U64 = [0, 1, 2 ** 63, 2 ** 64 - 1, 123456789012345]
U32 = [0, 1, 2 ** 31, 2 ** 32 - 1]


def _x(rng):
    return rng.choice(EXTREME) if rng.random() < 0.8 else rng.uniform(-1e6, 1e6)


def _fuzz_setpoint(rng, genuine, token, run_id):
    import copy
    m = Setpoint(certificate=copy.deepcopy(genuine), pairing_token=token)
    m.start_step = rng.choice(U64 + [35, 40, 45, 50])     # some are verified at their switch
    m.run_id = rng.choice(U32 + [run_id] * 4)
    c = m.certificate
    c.x_ref = [_x(rng), _x(rng)]
    if rng.random() < 0.5:
        c.gain = [_x(rng) for _ in range(4)]
    if rng.random() < 0.3:
        c.ts = _x(rng)
    if rng.random() < 0.3:
        c.params.l, c.params.vg_min = _x(rng), _x(rng)
    c.admitted = rng.random() < 0.8
    c.id = rng.choice(['', 'x', 'gain-change-1', 'y' * 5000])
    if rng.random() < 0.2:
        m.pairing_token = 'z' * rng.choice([0, 1, 10000])
    return m


def _fuzz_ack(rng, genuine):
    import copy
    m = SetpointAck(certificate=copy.deepcopy(genuine))
    m.certificate_id = rng.choice(['gain-change-7', 'x', '', 'gain-change-'])
    m.accepted = rng.random() < 0.5
    m.applied_step = rng.choice(U64)
    m.run_id = rng.choice(U32)
    m.certificate.gain = [_x(rng) for _ in range(4)]
    m.certificate.solver_status = ['a'] * rng.choice([0, 3, 1000])
    m.certificate.multipliers = [_x(rng) for _ in range(rng.choice([0, 2, 5000]))]
    return m


def _fuzz_measurement(rng, now_step, run_id):
    m = Measurement()
    m.step = rng.choice(U64)
    if abs(int(m.step) - now_step) < 1000:            # a plausible sensor reading at the
        m.step = 2 ** 63                               # current step is indistinguishable
    m.run_id = rng.choice(U32 + [run_id])
    m.ts, m.p, m.q, m.vg, m.v_alpha, m.v_beta, m.theta = (_x(rng) for _ in range(7))
    return m


def _fuzz_command(rng, now_step, run_id):
    m = Command()
    m.step = rng.choice(U64 + [now_step])
    m.run_id = rng.choice(U32)                        # a foreign run: must be ignored
    if m.run_id == run_id:
        m.run_id = run_id + 1
    m.u_p, m.u_q, m.u_alpha, m.u_beta, m.u_mag = (_x(rng) for _ in range(5))
    m.certificate_id = rng.choice(['', 'q' * 3000])
    return m


PARAM_VALUES = [0, -1, 2 ** 62, 1e308, -1e308, math.nan, math.inf, 1e-308, True, 'x', '',
                [1.0], [], [1.0, 2.0, 3.0, 4.0], [1e308, 1e308, 1e308, 1e308],
                [math.nan] * 4, [0.0, 0.0], [1, 2], ['a', 'b'], [True, False], 'gian']


def test_fuzz_every_input_of_every_node(ros_context):
    rng = random.Random(912)
    s = Suite(SuiteConfig(stop_at_step=0, max_measurement_age=3600.0), context=ros_context)
    op = s.operator
    pubs = {t: op.create_publisher(ty, f'/inverter/{t}', RELIABLE) for t, ty in
            (('setpoint', Setpoint), ('setpoint_ack', SetpointAck),
             ('measurement', Measurement), ('command', Command))}
    acks = _collect(op, SetpointAck, '/inverter/setpoint_ack')
    try:
        s.run_to(30)
        r = s.request(900.0, 100.0)
        assert not r.admitted
        genuine = s.request(500.0, 0.0, dry_run=True).certificate
        assert wait_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()))
        run_id = s.sim.sim.run_id
        n_sp = 0
        for i in range(300):
            pubs['setpoint'].publish(_fuzz_setpoint(rng, genuine, s.controller.core.pairing_token,
                                                    run_id))
            n_sp += 1
            pubs['setpoint_ack'].publish(_fuzz_ack(rng, genuine))
            pubs['measurement'].publish(_fuzz_measurement(rng, 30, run_id))
            pubs['command'].publish(_fuzz_command(rng, 31, run_id))
        # service fields
        scheduled = set()
        for i in range(200):
            req = RequestSetpoint.Request(p_ref=_x(rng), q_ref=_x(rng), dry_run=rng.random() < .5,
                                          mode=rng.choice(['', 'sampled', 'steady', 'bogus',
                                                           'continuous', 'paper', 'x' * 10000]))
            resp = _call(op, RequestSetpoint, '/inverter/request_setpoint', req, timeout=120.0)
            if resp.refused:
                assert resp.error and not resp.scheduled and not resp.admitted, resp
                assert 'internal error' not in resp.error, (req, resp.error)
                if 'failed (' in resp.error:
                    print('solver failure:', req.p_ref, req.q_ref, req.mode, resp.error)
            elif resp.scheduled:
                assert resp.admitted and resp.certificate.mode == 'sampled' and not req.dry_run
                scheduled.add(resp.certificate.id)
        # every parameter of every node, wrong types and extreme values, in process and
        # through the parameter services (the set-parameters path of `ros2 param set`)
        from rcl_interfaces.srv import SetParameters
        for node in (s.sim, s.controller, s.admission):
            for name in list(node._parameters):
                if name == 'use_sim_time':
                    continue
                for v in rng.sample(PARAM_VALUES, 8):
                    try:
                        res = node.set_parameters([Parameter(name, value=v)])[0]
                    except Exception as exc:  # noqa: BLE001  rclpy refuses some types itself
                        assert type(exc).__name__.endswith('Exception') or \
                            isinstance(exc, (TypeError, ValueError)), repr(exc)
                        continue
                    assert res.successful or res.reason, (name, v)
                    if res.successful and name not in ('stop_at_step',):
                        pass
            res = _call(op, SetParameters, node.get_fully_qualified_name() + '/set_parameters',
                        SetParameters.Request(parameters=[
                            Parameter('gain', value=[1e308] * 4).to_parameter_msg(),
                            Parameter('gian', value=1.0).to_parameter_msg()]))
            assert all(not x.successful and x.reason for x in res.results)
        # every node is alive and still does its job
        assert s.sim.set_parameters([Parameter('grid.vg', value=110.0)])[0].successful
        assert s.sim.set_parameters([Parameter('stop_at_step', value=s.sim.sim.step)])[0].successful
        s.run_to(s.sim.sim.step + 30)
        r = s.request(500.0, 0.0)
        assert r.scheduled, r.error
        s.run_to(r.certificate.start_step + 50)
        assert s.controller.core.active[:2] == (500.0, 0.0)
        assert s.sim.sim.violation_count == 0
        assert s.spin.error is None
        mine = [a for a in acks if a.header.stamp.sec > 0]     # the controller's (stamped)
        assert len(mine) == s.controller.published['/inverter/setpoint_ack']
        refused = [a for a in mine if not a.accepted]
        assert len(refused) >= 100 and all(a.reason for a in refused)
        # only what the paired admission node scheduled was ever applied
        accepted = {a.certificate_id for a in mine if a.accepted}
        assert r.certificate.id in accepted and accepted <= scheduled | {r.certificate.id}
    finally:
        s.close()

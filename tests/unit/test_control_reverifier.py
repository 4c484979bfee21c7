"""The ROS-free re-verification API of inv_control (what a device driver node calls).

``Reverifier(model).check(order, state) -> Verdict``: the same decision and the same words
as the controller's ack at the order's start step (checked against the Controller, and the
certificate against a direct ``certify`` from the measured state); bad arguments refused
with the documented exceptions; every order, however malformed, answered.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.verifiers import SetpointVerifier
from inv_certificate import SensorNoise, certify, plan_transition
from inv_control import (Controller, LoopModel, MeasuredState, PlanRunner, Reverifier,
                         SetpointOrder, Verdict)
from inv_control.reverification import certificate_mismatch
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
GOOD = (1000.0, -100.0)               # admitted from the origin (one step)
FAR = (3000.0, -2000.0)               # holding [0, 0] from here crosses u_min


def _order(ref=GOOD, start=5, **kw):
    base = dict(p_ref=float(ref[0]), q_ref=float(ref[1]), start_step=start, run_id=1,
                certificate_id='c-1', admitted=True, gain=tuple(np.ravel(K)), ts=TS, params=P,
                pairing_token='pair')
    base.update(kw)
    return SetpointOrder(**base)


def _rv(**kw):
    return Reverifier(LoopModel.build(P, K, TS, **kw), pairing_token='pair')


def test_an_order_that_holds_from_the_measured_state_is_applied_with_its_certificate():
    v = _rv().check(_order(), MeasuredState(5, 0.0, 0.0, 110.0, 1))
    assert isinstance(v, Verdict)
    assert v.ok and v.reason == '' and v.phase == '' and v.code == ''
    ref = certify(P, GOOD, (0.0, 0.0), K, ts=TS, mode='sampled')
    assert v.certificate.admitted and v.certificate.x0 == (0.0, 0.0)
    assert v.certificate.margin == pytest.approx(ref.margin, abs=1e-12)


def test_the_state_decides_a_setpoint_certified_elsewhere_is_refused_from_here():
    """[0, 0] is admitted from the origin and not from FAR: the verdict follows the state."""
    rv = _rv()
    assert rv.check(_order((0.0, 0.0)), MeasuredState(5, 0.0, 0.0, 110.0, 1)).ok
    v = rv.check(_order((0.0, 0.0)), MeasuredState(5, *FAR, 110.0, 1))
    assert not v.ok
    assert "does not hold from the controller's state at step 5" in v.reason
    assert v.certificate is not None and not v.certificate.admitted
    assert v.certificate.x0 == FAR


def test_late_application_says_so():
    v = _rv().check(_order(start=5), MeasuredState(9, 0.0, 0.0, 110.0, 1))
    assert v.ok and v.reason == '(late: planned for step 5, re-verified from step 9)'


@pytest.mark.parametrize('change, words', [
    (dict(certificate_id=''), 'no certificate id'),
    (dict(admitted=False), 'does not admit'),
    (dict(run_id=2), 'certificate is for simulator run 2, the running one is 1'),
    (dict(gain=(0.1, 0.0, 0.0, 0.1)), 'certificate was computed for gain'),
    (dict(ts=2e-3), "certificate period 0.002 s differs from the controller's 0.001 s"),
    (dict(params=dataclasses.replace(P, r=P.r * 1.1)), 'other plant parameters'),
    (dict(pairing_token='other'), 'not from the paired admission node'),
    (dict(start_step=6), 'not due: its start step is 6'),
    (dict(p_ref=math.nan), 'setpoint is not finite'),
    (dict(gain=(1.0, 2.0)), 'certificate gain has 2 entries'),
    (dict(ts=-1.0), 'certificate period ts must be a positive number'),
    (dict(start_step=-3), 'start_step must be an integer >= 0'),
    (dict(segments=((0, (1.0, 2.0)), (0, GOOD))), 'start steps must be integers increasing'),
    (dict(segments=((0, (1.0, 2.0)),)), 'is not the certificate\'s setpoint'),
    (dict(segments=[(0, GOOD)]), 'segments must be a tuple'),
    (dict(params='plant'), 'params must be a PlantParams or None'),
])
def test_a_refusal_names_its_cause_and_nothing_raises(change, words):
    v = _rv().check(_order(**change), MeasuredState(5, 0.0, 0.0, 110.0, 1))
    assert not v.ok, change
    assert words in v.reason, v.reason
    assert v.order is not None and v.code == ''


def test_the_reverifier_decides_like_the_controller_at_the_start_step():
    """The controller's ack and the Reverifier's verdict: one function, the same words."""
    orders = [_order(), _order((0.0, 0.0)), _order(admitted=False), _order(ts=2e-3),
              _order(gain=(0.1, 0.0, 0.0, 0.1)), _order((1e6, 0.0))]
    for x in ((0.0, 0.0), FAR):
        for o in orders:
            ctl = Controller(P, K, TS, pairing_token='pair')
            ctl.on_measurement(0, 1, 0.0, 0.0, 110.0)
            assert ctl.offer(o) is None
            *_, acks = ctl.on_measurement(5, 1, *x, 110.0)
            (ack,) = acks
            v = _rv().check(o, MeasuredState(5, *x, 110.0, 1))
            assert (v.ok, v.reason) == (ack.accepted, ack.reason), (o, x)


def test_the_declared_assumptions_are_the_model_s():
    """A measurement-noise box makes the re-verification start from a box: a setpoint whose
    margin is smaller than what the box costs is refused under the noisy model only."""
    target = (0.0, 0.0)
    x = (1000.0, -500.0)
    quiet = _rv().check(_order(target), MeasuredState(5, *x, 110.0, 1))
    noisy = _rv(noise=(400.0, 400.0, 0.0)).check(_order(target), MeasuredState(5, *x, 110.0, 1))
    assert quiet.ok, quiet.reason
    box = certify(P, target, x, K, ts=TS, mode='sampled', x0_box=(400.0, 400.0),
                  noise=SensorNoise(400.0, 400.0, 0.0))
    assert not box.admitted, 'the premise: the box of +-400 W/var does not certify'
    assert not noisy.ok and noisy.certificate.x0_box == (400.0, 400.0), noisy.reason


def test_a_plan_is_reproved_whole_from_the_measured_state():
    target = (2050.0, -500.0)
    pl = plan_transition(P, target, (0.0, 0.0), K, ts=TS, suggest=False)
    assert pl.status == 'planned'
    order = _order(target, segments=tuple(pl.segments))
    v = _rv().check(order, MeasuredState(5, 0.0, 0.0, 110.0, 1))
    assert v.ok and v.phase == 'started' and v.path == 'exact', v.reason
    assert v.reason.startswith(f'plan started: {len(pl.segments)} segments')
    bad = _rv().check(order, MeasuredState(5, -3000.0, 2500.0, 110.0, 1))
    assert not bad.ok and bad.reason.startswith('plan refused: it does not verify'), bad.reason


def test_no_run_id_in_the_state_takes_the_order_s():
    assert _rv().check(_order(run_id=7), MeasuredState(5, 0.0, 0.0, 110.0)).ok


@pytest.mark.parametrize('order, state', [
    (None, MeasuredState(5, 0.0, 0.0)),
    ({'p_ref': 1.0}, MeasuredState(5, 0.0, 0.0)),
    (_order(), (5, 0.0, 0.0, 110.0)),
    (_order(), None),
])
def test_arguments_of_another_type_are_a_type_error(order, state):
    with pytest.raises(TypeError, match='must be a'):
        _rv().check(order, state)


@pytest.mark.parametrize('args, words', [
    (dict(step=-1, p=0.0, q=0.0), 'step must be in'),
    (dict(step=2.5, p=0.0, q=0.0), 'step must be an integer'),
    (dict(step=True, p=0.0, q=0.0), 'step must be an integer'),
    (dict(step=1, p=math.inf, q=0.0), 'P must be finite'),
    (dict(step=1, p=0.0, q='1'), 'Q must be a real number'),
    (dict(step=1, p=0.0, q=0.0, vg=None), 'V_G must be a real number'),
    (dict(step=1, p=0.0, q=0.0, vg=math.inf), 'V_G must be finite'),
    (dict(step=1, p=0.0, q=0.0, run_id=1.5), 'run_id must be an integer'),
])
def test_a_bad_measured_state_is_a_value_error(args, words):
    with pytest.raises(ValueError, match=words):
        MeasuredState(**args)


def test_a_measured_state_without_v_g_is_the_box():
    s = MeasuredState(3.0, 1, 2)
    assert (s.step, s.x, math.isnan(s.vg), s.run_id) == (3, (1.0, 2.0), True, None)
    assert isinstance(s.step, int) and isinstance(s.p, float)


@pytest.mark.parametrize('kw, exc, words', [
    (dict(gain=np.eye(2) * -50.0), ValueError, 'stabil'),
    (dict(ts=0.0), ValueError, 'ts'),
    (dict(mode='steady'), ValueError, 'does not prove the running loop'),
    (dict(mode=['sampled']), ValueError, 'does not prove the running loop'),
    (dict(noise=(-1.0, 0.0, 0.0)), ValueError, 'grid envelope / noise'),
    (dict(grid_rate=-5.0), ValueError, 'grid envelope / noise'),
    (dict(params='plant'), TypeError, 'PlantParams'),
])
def test_a_bad_model_is_refused_with_the_reason(kw, exc, words):
    args = dict(params=P, gain=K, ts=TS)
    args.update(kw)
    with pytest.raises(exc, match=words):
        LoopModel.build(**args)


@pytest.mark.parametrize('kw', [dict(model=None), dict(model=LoopModel.build(P, K, TS),
                                                         pairing_token=None),
                                dict(model=LoopModel.build(P, K, TS), auth=object())])
def test_a_reverifier_of_bad_parts_is_a_type_error(kw):
    with pytest.raises(TypeError):
        Reverifier(**kw)


def _signed_setpoint(key, ref=GOOD, start=5):
    """A Setpoint message for ``ref`` signed by ``key`` for /inverter, token 'pair'."""
    import signing                       # here: it and the message need the built interfaces
    from inv_interfaces.msg import Setpoint
    m = Setpoint()
    m.start_step, m.run_id, m.pairing_token = start, 1, 'pair'
    c = m.certificate
    c.id, c.admitted, c.x_ref, c.gain, c.ts = 'c-9', True, list(ref), list(np.ravel(K)), TS
    for n in ('r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max'):
        setattr(c.params, n, getattr(P, n))
    return signing.sign_setpoint_msg(m, key, '/inverter')


class _Auth:
    """The controller's verifier of one admission key (a ControllerAuth without key files)."""

    def __init__(self, public):
        self.verifier = SetpointVerifier(public, 5.0, namespace='/inverter',
                                         pairing_token='pair')

    def check_setpoint(self, fields, key_id, signature, now_ns):
        return self.verifier.verify(fields, key_id, signature, now_ns)


def test_check_message_applies_a_signed_setpoint_and_refuses_a_forged_one_with_its_code():
    pytest.importorskip('inv_interfaces')
    admission, intruder = (ed25519.Ed25519PrivateKey.generate() for _ in range(2))
    rv = Reverifier(LoopModel.build(P, K, TS), pairing_token='pair',
                    auth=_Auth(admission.public_key()))
    v = rv.check_message(_signed_setpoint(admission), MeasuredState(5, 0.0, 0.0, 110.0, 1))
    assert v.ok, v.reason
    assert (v.order.p_ref, v.order.q_ref, v.order.certificate_id) == (*GOOD, 'c-9')
    forged = rv.check_message(_signed_setpoint(intruder), MeasuredState(5, 0.0, 0.0, 110.0, 1))
    assert not forged.ok and forged.code and forged.order is None
    assert forged.reason.startswith('not authorized: '), forged.reason
    broken = rv.check_message(object(), MeasuredState(5, 0.0, 0.0))
    assert not broken.ok and broken.code == 'malformed'
    with pytest.raises(ValueError, match='auth'):
        _rv().check_message(object(), MeasuredState(5, 0.0, 0.0))
    with pytest.raises(TypeError, match='state'):
        rv.check_message(object(), (5, 0.0, 0.0))


def test_certificate_mismatch_is_none_for_the_model_in_force():
    m = LoopModel.build(P, K, TS)
    assert certificate_mismatch(m, _order(), step=5, run_id=1) is None
    assert 'gain in force at step 5' in certificate_mismatch(
        m.with_gain(np.eye(2) * 0.2), _order(), step=5, run_id=1)


@pytest.mark.parametrize('kw, words', [
    (dict(hold_ref=(math.nan, 0.0)), 'hold_ref'),
    (dict(hold_ref=(1.0,)), 'hold_ref'),
    (dict(hold_ref=(0.0, 0.0), switch_tolerance=(-1.0, 0.0)), 'switch_tolerance'),
    (dict(hold_ref=(0.0, 0.0), anchor_ahead_steps=0), 'anchor_ahead_steps'),
    (dict(hold_ref=(0.0, 0.0), max_start_delay_steps=1.5), 'max_start_delay_steps'),
    (dict(hold_ref=(0.0, 0.0), pairing_token=3), 'pairing_token'),
])
def test_a_plan_runner_of_bad_parameters_is_a_value_error(kw, words):
    with pytest.raises(ValueError, match=words):
        PlanRunner(**kw)


def test_the_plan_runner_owns_the_reference_in_force_and_the_controller_reads_it():
    ctl = Controller(P, K, TS, hold_ref=(10.0, 0.0))
    assert ctl.active == ctl.runner.active == (10.0, 0.0, '')
    ctl.on_measurement(0, 1, 0.0, 0.0, 110.0)
    assert ctl.offer(_order(pairing_token='', start=1)) is None
    *_, acks = ctl.on_measurement(1, 1, 0.0, 0.0, 110.0)
    assert acks[0].accepted, acks[0].reason
    assert ctl.runner.active == (GOOD[0], GOOD[1], 'c-1') and ctl.active_order is acks[0].order
    with pytest.raises(AttributeError):
        ctl.active = (0.0, 0.0, '')          # the runner's state, not the controller's
    acks = ctl.runner.restart(2, 'simulator restarted (run 2)')
    assert acks == [] and ctl.active == (10.0, 0.0, '') and ctl.active_order is None

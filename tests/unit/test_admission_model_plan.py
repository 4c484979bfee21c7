"""Plan requests under a plant box or a computation delay (ROS-free): the admission plans
from the set the state at the start can be in, under the model, and schedules the plan; the
controller core re-proves it under its model and runs it on a true plant at a corner of the
box, under an adversarial grid (V_G among 201 values in the bounds chosen at every step as
the one that brings U closest to a limit, from the command the controller computes).

The truth is independent of the certificate code: the true plant is stepped with inv_core's
discretisation of its own parameters and U = ||u|| / V_G is measured at every step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from inv_admission import planning
from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate import GridEnvelope, PlantUncertainty, certify, plan_certificate
from inv_certificate.plan import warm_up
from inv_control import Controller, SetpointOrder
from inv_core import PlantParams, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
VGS = np.linspace(P.vg_min, P.vg_max, 201)
BOX = ((P.r * 0.7, P.r * 1.3), (P.l * 0.9, P.l * 1.1), None)     # R +- 30 %, L +- 10 %
TARGET = (2450.0, -375.0)     # not admitted in one step under the box from the origin


@pytest.fixture(scope='module', autouse=True)
def _graph():
    warm_up(P)


def _worst_vg(w) -> float:
    u = np.hypot(w[0] + VGS ** 2, w[1]) / VGS
    return float(VGS[int(np.argmin(np.minimum(u - P.u_min, P.u_max - u)))])


class Loop:
    """Admission + controller (both under the box) + a true plant, stepped together."""

    def __init__(self, true_plant: PlantParams, hold=(0.0, 0.0)):
        self.adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS,
                                             uncertainty=BOX, hold_ref=hold,
                                             max_age_s=3600.0), id_prefix='m')
        self.ctl = Controller(P, K, TS, uncertainty=BOX, hold_ref=hold)
        self.disc = discretise(true_plant, TS)
        self.x = np.array(hold, dtype=float)
        self.k, self.run = 0, 1
        self.acks, self.violations = [], 0
        self.u_max = -np.inf
        self.step()

    def step(self, n: int = 1):
        for _ in range(n):
            p, q = (float(v) for v in self.x)
            self.adm.on_measurement(self.k, self.run, p, q, 110.0, 0.0)
            up, uq, acks = self.ctl.on_measurement(self.k, self.run, p, q, 110.0)
            self.acks += acks
            w = np.array([up - 110.0 ** 2, uq])
            vg = _worst_vg(w)
            u = w + [vg ** 2, 0.0]
            big_u = float(np.hypot(*u)) / vg
            self.u_max = max(self.u_max, big_u)
            self.violations += int(not (P.u_min <= big_u <= P.u_max))
            self.x = plant_step(self.disc, self.x, u, vg ** 2)
            self.k += 1

    def deliver(self, out):
        """The scheduled outcome as the node hands it to the controller (the model fields
        are the certificate's, as the Setpoint message carries them)."""
        assert out.scheduled, out.error
        c = out.certificate
        segs = tuple(out.plan.segments) if out.plan_status == 'planned' else ()
        order = SetpointOrder(c.x_ref[0], c.x_ref[1], out.start_step, out.run_id,
                              out.certificate_id, c.admitted, tuple(np.ravel(c.gain)), c.ts,
                              c.params, segments=segs, uncertainty=c.uncertainty,
                              delay=c.delay)
        assert self.ctl.offer(order) is None
        return order


def _corner():
    return dataclasses.replace(P, r=P.r * 0.7, l=P.l * 0.9)


def test_a_plan_under_the_box_is_proved_from_the_set_scheduled_and_run_on_a_corner_plant():
    lp = Loop(_corner())
    one = lp.adm.request(*TARGET, now_s=0.0, plan=False)
    assert not one.admitted and one.certificate.uncertainty == BOX, one
    out = lp.adm.request(*TARGET, now_s=0.0, plan=True)
    assert out.plan_status == 'planned' and out.admitted and out.scheduled, out.error
    c = out.certificate
    assert c.verified and c.uncertainty == BOX and len(c.segments) > 1, c.reason
    assert out.start_step >= lp.k + lp.adm.cfg.lead_steps
    # the schedule holds every switch under the plan's id, the next request predicts through
    mine = [e for e in lp.adm.schedule.entries if e[2] == out.certificate_id]
    assert [(s - out.start_step, v) for s, v, _ in mine] == list(c.segments)
    assert lp.adm.plans[out.certificate_id] == out.start_step
    lp.deliver(out)
    lp.step(out.start_step + c.segments[-1][0] + 300 - lp.k)
    acks = [a for a in lp.acks if getattr(a, 'order', None) is not None
            and a.order.certificate_id == out.certificate_id]
    assert [(a.phase, a.accepted) for a in acks] == [('started', True), ('completed', True)], \
        [a.reason for a in acks]
    assert lp.violations == 0, lp.u_max
    assert lp.u_max > P.u_max - 1.0, f'the adversary never came near the limit ({lp.u_max})'


def test_from_a_state_set_the_plan_starts_from_the_set_the_box_gives():
    """Held at a reference whose steady state depends on the plant, the state at the start is
    a set: the plan's certificate records that box (Admission.start_state) and is proved
    from it (re-proved from that box: the same decision and bounds)."""
    hold = (1400.0, -200.0)
    adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS, uncertainty=BOX,
                                    hold_ref=hold, max_age_s=3600.0))
    adm.on_measurement(0, 1, *hold, 110.0, 0.0)
    out = adm.request(6000.0, -2000.0, now_s=0.0, plan=True)
    assert out.plan_status == 'planned' and out.admitted, out.error
    c = out.certificate
    centre, box = adm.start_state(out.start_step)
    assert c.x0_box == box and box[0] > 1.0 and box[1] > 1.0, (c.x0_box, box)
    assert np.allclose(c.x0, centre)
    again = plan_certificate(P, c.segments, centre, K, TS, uncertainty=PlantUncertainty(*BOX),
                             x0_box=box)
    assert again.verified and again.u_max_worst == c.u_max_worst


def test_a_plan_request_under_a_delay_is_planned_under_the_delay():
    cfg = AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS, delay=1, grid_rate=100.0,
                          max_age_s=3600.0)
    adm = Admission(cfg)
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    env = GridEnvelope(110.0, 100.0, cfg.lead_steps, 0.0)
    tgt = next(t for t in ((4000.0, -1000.0), (5000.0, -1200.0), (3000.0, -600.0))
               if not certify(P, t, (0.0, 0.0), K, envelope=env, delay=1).admitted)
    out = adm.request(*tgt, now_s=0.0, plan=True)
    assert out.plan_status in ('planned', 'not_found'), out.error
    assert out.certificate.delay == 1 and out.certificate.envelope is not None
    if out.plan_status == 'planned':
        assert out.scheduled and out.certificate.verified and out.start_step in adm.plans.values()


def test_a_nominal_plan_request_is_the_plan_it_was():
    """Without a model the path is the nominal one: same plan, no model keywords."""
    adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS))
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    found = planning.plan_in_time(P, K, TS, (5000.0, -1200.0), 20, latest_step=0,
                                  lead_steps=20, predict=adm.predict, ref_at=adm.ref_at)
    ref = planning.plan_from(P, K, TS, (5000.0, -1200.0), adm.predict(found.start),
                             adm.ref_at(found.start - 1))
    assert found.model == {} and found.plan.segments == ref.segments


def test_under_the_box_a_proof_ahead_of_time_covers_its_own_switch_only():
    """The controller's proofs ahead of time under the box are proved from the box around the
    predicted switch state (plan_certificate with x0_box under the box) and cover that switch
    only: a later switch of the same proof would map the measured state back through the
    nominal closed loop, which is not the true plant's (on the nominal loop it may)."""
    from inv_certificate import plan_transition
    unc = PlantUncertainty(*BOX)
    pl = plan_transition(P, TARGET, (0.0, 0.0), K, ts=TS, uncertainty=unc)
    assert pl.status == 'planned', pl.reason
    start = 30
    for box, nominal in ((BOX, False), (None, True)):
        ctl = Controller(P, K, TS, uncertainty=box, switch_tolerance=(5.0, 5.0))
        ctl.on_measurement(0, 1, 0.0, 0.0, 110.0)
        order = SetpointOrder(*TARGET, start, 1, 'plan-1', True, tuple(np.ravel(K)), TS, P,
                              segments=tuple(pl.segments), uncertainty=box)
        assert ctl.offer(order) is None
        assert ctl.compute_anchors() == 1, ctl.runner.stats['anchor_why']
        (an,) = ctl.anchors[id(order)]
        assert an.cert.verified and an.cert.uncertainty == box and an.cert.x0_box == an.box
        assert ctl.runner.find_anchor(ctl.model, order, 0, start, an.switch_pred[0]) is an
        later = ctl.runner.find_anchor(ctl.model, order, 1, start + an.starts[1],
                                       an.switch_pred[1])
        assert (later is an) == nominal, f'box {box}: a later switch of the anchor taken'


class DelayLoop:
    """Admission + controller under one period of delay + the delayed plant: the command
    computed from the measurement of step k acts over step k + 1 (over step 0 the command
    holding the initial state); V_G ramps within the envelope's rate (0.1 V per period). The
    declared measurement error of V_G (3 V) widens the band enough that targets need plans."""

    def __init__(self):
        kw = dict(params=P, gain=tuple(np.ravel(K)), ts=TS, delay=1, grid_rate=100.0,
                  grid_measurement_error=3.0)
        self.adm = Admission(AdmissionConfig(**kw, max_age_s=3600.0), id_prefix='d')
        self.ctl = Controller(P, K, TS, delay=1, grid_rate=100.0, grid_measurement_error=3.0)
        self.disc = discretise(P, TS)
        self.x = np.zeros(2)
        self.vg = 110.0
        self.u_prev = np.array([self.vg ** 2, 0.0])          # holding the origin
        self.k, self.run = 0, 1
        self.acks, self.violations, self.u_max = [], 0, -np.inf
        self.step()

    def step(self, n: int = 1):
        for _ in range(n):
            p, q = (float(v) for v in self.x)
            self.adm.on_measurement(self.k, self.run, p, q, self.vg, 0.0)
            up, uq, acks = self.ctl.on_measurement(self.k, self.run, p, q, self.vg)
            self.acks += acks
            big_u = float(np.hypot(*self.u_prev)) / self.vg        # over step k: u_{k-1}
            self.u_max = max(self.u_max, big_u)
            self.violations += int(not (P.u_min <= big_u <= P.u_max))
            self.x = plant_step(self.disc, self.x, self.u_prev, self.vg ** 2)
            self.u_prev = np.array([up, uq])
            self.vg = min(P.vg_max, self.vg + 0.1) if (self.k // 40) % 2 else \
                max(P.vg_min, self.vg - 0.1)
            self.k += 1


def test_a_plan_under_a_delay_is_run_by_the_controller_on_the_delayed_plant():
    """The admission plans under the delay; the controller re-proves the plan at its start and
    at every switch from its measured state and the state its command in force holds
    (LoopModel.held_state), and runs it on the delayed plant (or stops it at a switch) with 0
    violations."""
    for tgt in ((1600.0, -200.0), (3450.0, -700.0), (2200.0, -350.0), (4950.0, -1525.0)):
        lp = DelayLoop()
        out = lp.adm.request(*tgt, now_s=0.0, plan=True)
        if out.plan_status == 'planned':
            break
    assert out.plan_status == 'planned' and out.scheduled, out.error
    c = out.certificate
    assert c.delay == 1 and c.verified and c.envelope is not None, c.reason
    segs = tuple(out.plan.segments)
    order = SetpointOrder(c.x_ref[0], c.x_ref[1], out.start_step, out.run_id,
                          out.certificate_id, c.admitted, tuple(np.ravel(c.gain)), c.ts,
                          c.params, segments=segs, uncertainty=c.uncertainty, delay=c.delay)
    assert lp.ctl.offer(order) is None
    lp.step(out.start_step + segs[-1][0] + 300 - lp.k)
    acks = [a for a in lp.acks if getattr(a, 'order', None) is order]
    phases = [(a.phase, a.accepted) for a in acks]
    # the start is re-proved from the measured state with the command in force holding it;
    # at a switch the state that command holds enters the re-proof as a box around the
    # measured state (true and held state anywhere in it: sound, conservative), so the plan
    # may be stopped there, keeping its reference: either way no limit is crossed
    assert phases[0] == ('started', True), [a.reason for a in acks]
    assert phases[1:] in ([('completed', True)], [('stopped', False)]), [a.reason for a in acks]
    if phases[1] == ('stopped', False):
        assert 'does not verify from the measured state' in acks[1].reason, acks[1].reason
    sw = acks[1].certificate                 # the switch's re-proof: from the held state too
    assert sw is not None and sw.delay == 1 and sw.x0_box is not None, acks[1].reason
    assert lp.violations == 0, lp.u_max


def test_under_a_delay_the_re_proof_starts_from_the_state_the_command_in_force_holds():
    """With a delay the re-verification's box around the measured state covers the state the
    command in force holds; without a delay the held state changes nothing."""
    from inv_control import LoopModel
    from inv_control.reverification import verify_plan
    m = LoopModel.build(P, K, TS, delay=1, grid_rate=100.0)
    x, held = (1000.0, -100.0), (1200.0, -130.0)
    kw = m.assumptions(110.0, x, held)
    assert kw['x0_box'][0] >= 200.0 and kw['x0_box'][1] >= 30.0, kw
    assert 'x0_box' not in m.assumptions(110.0, x, x)
    w = m.held_state(np.array([[0.0], [0.0]]).ravel())
    assert w == (0.0, 0.0)
    nominal = LoopModel.build(P, K, TS, grid_rate=100.0)
    assert nominal.assumptions(110.0, x, held) == nominal.assumptions(110.0)
    segs = ((0, (2000.0, -300.0)), (5, (3000.0, -600.0)))
    ok0, c0, _ = verify_plan(m, segs, x, 0, 110.0, x)
    ok1, c1, _ = verify_plan(m, segs, x, 0, 110.0, held)
    assert c1.x0_box is not None and c0.x0_box is None
    assert c1.u_max_worst >= c0.u_max_worst


def test_a_plan_request_under_sensor_noise_is_proved_with_the_noise():
    """With declared sensor noise (nominal plant, no delay) a plan request is searched and
    proved from the state set under the noise, as a single setpoint is: the scheduled plan's
    certificate says the noise and the box around the start."""
    noise = (2.0, 2.0, 0.05)
    adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS, noise=noise,
                                    max_age_s=3600.0), id_prefix='n')
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    target = (6500.0, -2000.0)                      # not admitted in one step from the origin
    out = adm.request(*target, now_s=0.0, plan=True)
    assert out.plan_status == 'planned' and out.scheduled, (out.plan_status, out.error)
    c = out.certificate
    assert c.noise == noise and c.x0_box is not None, (c.noise, c.x0_box, c.reason)
    want = plan_certificate(P, out.plan.segments, c.x0, K, TS, noise=adm.noise,
                            x0_box=c.x0_box, holds=False)
    assert want.admitted, want.reason

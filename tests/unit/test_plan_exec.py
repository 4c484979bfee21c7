"""Plan requests and plan execution in the node cores (ROS-free): admission plans, the
controller executes segment by segment and re-verifies at every switch, under an
adversarial grid (V_G chosen at every step, among 201 values in the bounds, as the one that
brings U closest to a limit, from the command the controller computes).

The truth here is independent of the certificate code: the plant is stepped with
inv_core's discretisation and U = ||u|| / V_G is measured at every step."""

from __future__ import annotations

import numpy as np
import pytest

from inv_core import PlantParams, control_input, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN
from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate.plan import warm_up
from inv_control import Controller, SetpointOrder

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
DISC = discretise(P, TS)
VGS = np.linspace(P.vg_min, P.vg_max, 201)
TARGET = (5000.0, -1200.0)          # rejected as one step from the origin (transient), planned


@pytest.fixture(scope='module', autouse=True)
def _graph():
    warm_up(P)


def worst_vg(w) -> float:
    """The V_G in bounds whose U = ||w + [V_G^2, 0]|| / V_G is closest to a limit."""
    u = np.hypot(w[0] + VGS ** 2, w[1]) / VGS
    margin = np.minimum(u - P.u_min, P.u_max - u)
    return float(VGS[int(np.argmin(margin))])


class Loop:
    """Admission + controller + plant, stepped together, V_G adversarial at every step.

    The controller's decisions depend on the measured state only (V_G enters its command
    as ``+ [V_G^2, 0]``), so the command for the adversary's V_G is the command for a
    nominal one plus the difference of the squares: the adversary sees the reference the
    controller applies at this step before it picks V_G.
    """

    def __init__(self, controller=None, x0=(0.0, 0.0), lead=20):
        self.adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS,
                                             lead_steps=lead), id_prefix='t')
        self.ctl = controller or Controller(P, K, TS)
        self.x = np.array(x0, dtype=float)
        self.k = 0
        self.run = 1
        self.acks = []
        self.refs = []                    # (step, reference in force)
        self.u_min, self.u_max = np.inf, -np.inf
        self.violations = 0
        self.step()

    def step(self, n: int = 1, *, adversarial: bool = True):
        for _ in range(n):
            p, q = (float(v) for v in self.x)
            self.adm.on_measurement(self.k, self.run, p, q, 110.0, 0.0)
            up, uq, acks = self.ctl.on_measurement(self.k, self.run, p, q, 110.0)
            self.acks += acks
            for a in acks:
                if not a.accepted and hasattr(a, 'order'):
                    self.adm.on_refused(a.order.certificate_id, a.applied_step)
            w = np.array([up - 110.0 ** 2, uq])
            vg = worst_vg(w) if adversarial else 110.0
            u = w + [vg ** 2, 0.0]
            big_u = float(np.hypot(*u)) / vg
            self.u_min, self.u_max = min(self.u_min, big_u), max(self.u_max, big_u)
            self.violations += int(not (P.u_min <= big_u <= P.u_max))
            self.refs.append((self.k, tuple(self.ctl.active[:2])))
            self.x = plant_step(DISC, self.x, u, vg ** 2)
            self.k += 1

    def deliver(self, out):
        """Hand a scheduled outcome to the controller as the node would."""
        assert out.scheduled, out.error
        c = out.certificate
        segs = tuple(out.plan.segments) if out.plan_status == 'planned' else ()
        order = SetpointOrder(c.x_ref[0], c.x_ref[1], out.start_step, out.run_id,
                              out.certificate_id, c.admitted, tuple(np.ravel(c.gain)), c.ts,
                              c.params, segments=segs)
        assert self.ctl.offer(order) is None
        return order

    def request(self, p, q, plan=True):
        return self.adm.request(p, q, now_s=0.0, plan=plan)


def _acks(loop, cid):
    return [a for a in loop.acks if hasattr(a, 'order') and a.order.certificate_id == cid]


def test_plan_request_answers_with_a_plan_and_the_controller_executes_it():
    lp = Loop()
    one = lp.request(*TARGET, plan=False)
    assert not one.admitted and one.plan_status == ''
    out = lp.request(*TARGET)
    assert out.plan_status == 'planned' and out.admitted and out.scheduled
    segs = out.plan.segments
    assert len(segs) > 1 and segs[0][0] == 0 and tuple(segs[-1][1]) == TARGET
    assert out.certificate.verified and out.certificate.x0 == tuple(out.plan.x0)
    lp.deliver(out)
    lp.step(out.start_step + segs[-1][0] + 400 - lp.k)
    assert lp.violations == 0, (lp.u_min, lp.u_max)
    acks = _acks(lp, out.certificate_id)
    assert [(a.phase, a.accepted) for a in acks] == [('started', True), ('completed', True)]
    assert acks[0].applied_step == out.start_step
    assert acks[1].applied_step == out.start_step + segs[-1][0]
    # the references in force are exactly the plan's, switch by switch
    executed = {k: r for k, r in lp.refs if k >= out.start_step}
    for j, (s, v) in enumerate(segs):
        end = segs[j + 1][0] if j + 1 < len(segs) else s + 400
        for k in range(out.start_step + s, min(out.start_step + end, lp.k)):
            assert executed[k] == tuple(v), (k, j)
    np.testing.assert_allclose(lp.x, TARGET, atol=1.0)
    # the adversary bites: U came within 0.5 V of the upper limit (one step would exceed it)
    assert lp.u_max > P.u_max - 0.5


def test_direct_and_unreachable_plan_requests():
    lp = Loop()
    d = lp.request(3350.0, -650.0)
    assert d.plan_status == 'direct' and d.admitted and d.scheduled
    lp2 = Loop()
    u = lp2.request(20000.0, 0.0)
    assert u.plan_status == 'unreachable' and not u.admitted and not u.scheduled
    assert u.certificate.witness is not None and u.certificate.mode == 'steady'
    assert u.suggestion is not None and u.plan.suggestion.admitted
    assert lp2.adm.schedule.entries == []


LONG = (6000.0, -1675.0)            # a plan of ~44 steps from the origin (longer than the lead)


def _running_plan(lp, target=TARGET):
    out = lp.request(*target)
    lp.deliver(out)
    lp.step(out.start_step - lp.k + 1)
    assert lp.ctl.plan is not None
    return out


def _brute_violates(segments, x0, steps=600) -> bool:
    """Independent: does the schedule from x0 leave the limits for some V_G sequence?"""
    x = np.array(x0, dtype=float)
    starts = [s for s, _ in segments]
    for k in range(steps):
        v = np.array(segments[int(np.searchsorted(starts, k, side='right')) - 1][1])
        w = control_input(P, x, v, 0.0, K)
        vg = worst_vg(w)
        u = w + [vg ** 2, 0.0]
        big_u = float(np.hypot(*u)) / vg
        if not (P.u_min <= big_u <= P.u_max):
            return True
        x = plant_step(DISC, x, u, vg ** 2)
    return False


def test_switch_with_moved_state_is_refused_and_the_fallback_is_certified():
    """The state is moved just before a switch so that the rest of the plan would violate:
    the controller must refuse at the switch and stop safely (a controller that skips the
    re-verification at switches continues and violates)."""
    lp = Loop()
    out = _running_plan(lp)
    segs = out.plan.segments
    j = next(i for i in range(1, len(segs)) if segs[i][0] >= 3)
    sw = out.start_step + segs[j][0]
    lp.step(sw - lp.k)                    # the state at the switch, before its command
    rest = tuple((s - segs[j][0], v) for s, v in segs[j:])
    for dx in ([-900.0, 300.0], [-1500.0, 500.0], [-2500.0, 800.0], [-4000.0, 1200.0]):
        if _brute_violates(rest, lp.x + dx):
            break
    else:
        pytest.fail('no perturbation makes the rest of the plan violate')
    lp.x = lp.x + dx
    lp.step(400)
    acks = _acks(lp, out.certificate_id)
    assert [(a.phase, a.accepted) for a in acks] == [('started', True), ('stopped', False)]
    stop = acks[-1]
    assert stop.applied_step == sw and 'does not verify' in stop.reason
    assert stop.segment == j
    assert lp.violations == 0, (lp.u_min, lp.u_max)
    # the admission no longer predicts the refused switches
    assert all(s < sw for s, _, cid in lp.adm.schedule.entries if cid == out.certificate_id)


def test_cancelled_by_a_new_request_and_by_a_restart():
    lp = Loop()
    out = _running_plan(lp, LONG)
    new = lp.request(3350.0, -650.0)
    assert new.scheduled and new.start_step < out.start_step + out.plan.segments[-1][0]
    assert all(s < new.start_step for s, _, cid in lp.adm.schedule.entries
               if cid == out.certificate_id)
    lp.deliver(new)
    lp.step(500)
    acks = _acks(lp, out.certificate_id)
    assert [(a.phase, a.accepted) for a in acks] == [('started', True), ('stopped', False)]
    assert 'cancelled' in acks[-1].reason and acks[-1].applied_step == new.start_step
    assert [a.accepted for a in _acks(lp, new.certificate_id)] == [True]
    assert lp.ctl.active[:2] == (3350.0, -650.0) and lp.violations == 0
    # restart mid-plan: the plan stops, the hold is certified from the new state
    lp2 = Loop()
    out2 = _running_plan(lp2)
    lp2.step(4)
    lp2.run, lp2.k, lp2.x = 2, 0, np.zeros(2)
    lp2.step(300)
    acks = _acks(lp2, out2.certificate_id)
    assert [(a.phase, a.accepted) for a in acks] == [('started', True), ('stopped', False)]
    assert 'restarted' in acks[-1].reason
    assert lp2.ctl.plan is None and lp2.ctl.active[:2] == (0.0, 0.0) and lp2.violations == 0


def test_restart_in_a_state_where_the_hold_is_not_certified_runs_the_fallback():
    lp = Loop()
    lp.step(5)
    lp.run, lp.k, lp.x = 2, 0, np.array([9000.0, -4000.0])     # the plant restarts elsewhere
    lp.step(1500)
    fb = [a for a in lp.acks if a.order.certificate_id == 'hold/fallback']
    assert fb and fb[0].accepted and fb[0].certificate.verified
    assert lp.violations == 0, (lp.u_min, lp.u_max)


def _forged(segments, target, start, cert_from):
    c = cert_from
    return SetpointOrder(target[0], target[1], start, 1, 'forged', True, tuple(np.ravel(K)), TS,
                         P, segments=tuple(segments))


def test_forged_plans_are_refused():
    """Segments fine up to the last switch but whose tail violates (a controller that
    checks only up to the last switch accepts it); a hold that is not certified; malformed."""
    lp = Loop()
    tail_bad = ((0, (0.0, 0.0)), (1, TARGET))
    assert _brute_violates(tail_bad, lp.x)
    lp.ctl.offer(_forged(tail_bad, TARGET, lp.k + 2, None))
    lp.step(300)
    (ack,) = [a for a in lp.acks if a.order.certificate_id == 'forged']
    assert not ack.accepted and ack.phase == 'started' and 'does not verify' in ack.reason
    assert lp.ctl.active[:2] == (0.0, 0.0) and lp.violations == 0
    for segs, needle in ((((1, TARGET),), 'step 0'), (((0, (0.0, 0.0)), (0, TARGET)), 'increasing'),
                         (((0, (0.0, 0.0)), (5, (1.0, 1.0))), 'is not the certificate'),
                         (((0, (float('nan'), 0.0)), (5, TARGET)), 'not finite'),
                         (((0, (0.0, 0.0)), (6000, TARGET)), 'beyond'),
                         (tuple((i, (float(i), 0.0)) for i in range(2000)) + ((2000, TARGET),),
                          'more than')):
        ack = lp.ctl.offer(_forged(segs, TARGET, lp.k + 2, None))
        assert ack is not None and not ack.accepted and needle in ack.reason, (segs, ack)


def test_a_plan_whose_holds_fail_is_refused():
    """Trajectory fine, but an intermediate reference whose hold from its switch state is
    not certified: the plan could not be stopped there. The first segment is held only one
    step, then back to the origin: the trajectory is proved, yet the hold of (-1500, 0)
    from the origin fails (an independent brute force says so)."""
    lp = Loop()
    segs = ((0, (-1500.0, 0.0)), (1, (0.0, 0.0)))
    assert not _brute_violates(segs, lp.x)                 # the trajectory itself is fine
    assert _brute_violates(((0, (-1500.0, 0.0)),), lp.x)   # stopping after step 0 is not
    lp.ctl.offer(_forged(segs, (0.0, 0.0), lp.k + 2, None))
    lp.step(5)
    (ack,) = [a for a in lp.acks if a.order.certificate_id == 'forged']
    assert not ack.accepted and 'hold' in ack.reason


def test_gain_change_refused_during_a_plan():
    lp = Loop()
    _running_plan(lp)
    with pytest.raises(ValueError, match='plan'):
        lp.ctl.schedule_gain(K * 0.9)


def test_late_switch_is_reverified_from_the_step_it_is_seen():
    lp = Loop()
    out = _running_plan(lp)
    segs = out.plan.segments
    # skip two measurements around the first switch (lost in real time)
    sw = out.start_step + segs[1][0]
    lp.step(sw - lp.k - 1)
    lp.k += 2                 # the plant still moved: step it without the controller
    lp.step(400)
    assert lp.violations == 0
    acks = _acks(lp, out.certificate_id)
    assert acks[-1].phase in ('completed', 'stopped')


def test_slow_planning_moves_the_start_and_plans_from_there(monkeypatch):
    """Planning longer than half the lead (wall time): the start moves later and the plan
    is made again from the state predicted there; a planner that keeps getting slower is
    refused (never a plan that starts before it is ready)."""
    import types

    import inv_admission.planning as planning
    lp = Loop()
    lp.step(9)
    k = lp.k - 1
    clock = iter(np.arange(0.0, 10.0, 0.05))            # every reading 50 ms later
    monkeypatch.setattr(planning, 'time', types.SimpleNamespace(perf_counter=lambda: next(clock)))
    out = lp.request(*TARGET)
    assert out.scheduled and out.plan_status == 'planned', out.error
    assert out.start_step == k + 20 + 4 * 50               # lead + 4 x the 50 ms spent
    np.testing.assert_allclose(out.certificate.x0, lp.adm.predict(out.start_step), atol=1e-9)
    grow = iter(0.05 * 10.0 ** np.arange(0, 12))            # each reading 10x later
    monkeypatch.setattr(planning, 'time', types.SimpleNamespace(perf_counter=lambda: next(grow)))
    late = Loop().request(*TARGET)
    assert late.refused and 'longer than the lead' in late.error

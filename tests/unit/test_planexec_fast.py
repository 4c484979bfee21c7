"""Plan switches proved ahead of time (inv_control.anchors, run by the PlanRunner), in the controller
core with a plant stepped by inv_core's discretisation and V_G chosen adversarially at every
step (independent truth: U = ||u|| / V_G from the command the controller computed).

* inside the anchor's box: every switch takes the O(1) fast path, the plan completes;
* no precomputation: every switch takes the exact path (as before), the plan completes;
* outside the box: that switch falls back to the exact re-verification;
* a measured state outside the box whose exact re-verification refuses: the plan stops
  (a fast path that skipped the box test would accept it: mutation check);
* a plan whose start proof is not ready waits for one from a later predicted start;
* a worker thread computing the proofs while the loop runs (no timing asserted).
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from inv_core import PlantParams, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN
from inv_certificate.plan import plan_certificate, plan_transition
from inv_control import Controller, SetpointOrder, anchors

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
DISC = discretise(P, TS)
VGS = np.linspace(P.vg_min, P.vg_max, 201)
TARGET = (2050.0, -500.0)             # one step refused from the origin; a plan of ~20 segments (under the 0.02 V tightening below)
START = 30


@pytest.fixture(scope='module')
def plan():
    # planned under limits tightened by 0.02 V, as the admission node does, so that a state
    # a little off the prediction still verifies
    import dataclasses
    tight = dataclasses.replace(P, u_min=P.u_min + 0.02, u_max=P.u_max - 0.02)
    pl = plan_transition(tight, TARGET, (0.0, 0.0), K, ts=TS, suggest=False)
    assert pl.status == 'planned' and len(pl.segments) > 10
    assert plan_certificate(P, pl.segments, (0.0, 0.0), K, TS).verified
    return pl


def _order(pl, start=START, cid='plan-1'):
    c = pl.certificate
    return SetpointOrder(TARGET[0], TARGET[1], start, 1, cid, True, tuple(np.ravel(K)), TS, P,
                         segments=tuple(pl.segments))


def worst_vg(w) -> float:
    u = np.hypot(w[0] + VGS ** 2, w[1]) / VGS
    return float(VGS[int(np.argmin(np.minimum(u - P.u_min, P.u_max - u)))])


class Rig:
    """Controller core + plant; ``nudge(k, x) -> x`` alters the state measured at step k."""

    def __init__(self, ctl=None, precompute=True, nudge=None):
        self.ctl = ctl or Controller(P, K, TS)
        self.precompute = precompute
        self.nudge = nudge
        self.x = np.zeros(2)
        self.acks = []
        self.violations = 0
        self.k = 0

    def run(self, n, offer_at=None, order=None):
        for _ in range(n):
            k = self.k
            if offer_at == k:
                assert self.ctl.offer(order) is None
            if self.nudge is not None:
                self.x = np.asarray(self.nudge(k, self.x), dtype=float)
            up, uq, acks = self.ctl.on_measurement(k, 1, float(self.x[0]), float(self.x[1]),
                                                   110.0)
            self.acks += acks
            if self.precompute:
                self.ctl.compute_anchors()
            w = np.array([up - 110.0 ** 2, uq])
            vg = worst_vg(w)
            u = w + [vg ** 2, 0.0]
            big_u = float(np.hypot(*u)) / vg
            self.violations += int(not (P.u_min <= big_u <= P.u_max))
            self.x = plant_step(DISC, self.x, u, vg ** 2)
            self.k += 1
        return self

    def phases(self):
        return [(a.phase, a.accepted) for a in self.acks if getattr(a, 'phase', '')]


def test_inside_the_box_every_switch_is_fast_and_the_plan_completes(plan):
    r = Rig().run(START + 120, offer_at=5, order=_order(plan))
    assert r.phases() == [('started', True), ('completed', True)], [a.reason for a in r.acks]
    n = len(plan.segments)
    assert r.ctl.stats['fast'] == n and r.ctl.stats['exact'] == 0, r.ctl.stats
    assert r.acks[0].applied_step == START and r.acks[1].applied_step == START + \
        plan.segments[-1][0]
    assert 'pre-verified ahead of time' in r.acks[0].reason
    assert r.violations == 0


def test_without_precomputation_every_switch_is_exact_and_the_plan_completes(plan):
    r = Rig(precompute=False).run(START + 120, offer_at=5, order=_order(plan))
    assert r.phases() == [('started', True), ('completed', True)]
    assert r.ctl.stats['fast'] == 0 and r.ctl.stats['exact'] == len(plan.segments)
    assert r.violations == 0


def _switch_step(pl, j):
    return START + pl.segments[j][0]


def test_outside_the_box_but_verified_falls_back_to_the_exact_path(plan):
    at = _switch_step(plan, 3)
    tol = 0.01
    r = Rig(ctl=Controller(P, K, TS, switch_tolerance=(tol, tol)),
            nudge=lambda k, x: x + [5 * tol, 0.0] if k == at else x)
    r.run(START + 120, offer_at=5, order=_order(plan))
    assert r.phases() == [('started', True), ('completed', True)], [a.reason for a in r.acks]
    # the nudged switch was exact; the exact path then asks for a fresh proof ahead of time
    assert r.ctl.stats['exact'] >= 1 and r.ctl.stats['fast'] >= len(plan.segments) - 12
    assert r.violations == 0


def _anchor(ctl, pl):
    """The anchor of ``pl``'s start at START, computed from the predicted start state."""
    ctl.on_measurement(0, 1, 0.0, 0.0, 110.0)
    order = _order(pl)
    assert ctl.offer(order) is None
    assert ctl.compute_anchors() == 1
    (an,) = ctl.anchors[id(order)]
    return order, an


def test_box_test_refuses_a_state_whose_exact_proof_refuses(plan):
    """Mutation check: a state outside the box whose exact re-verification refuses must not
    be accepted by the fast path."""
    ctl = Controller(P, K, TS)
    order, an = _anchor(ctl, plan)
    j = 1
    x_pred = an.switch_pred[j]
    bad = x_pred + [-400.0, 300.0]
    rest = anchors.rebase(order.segments, j)
    assert not plan_certificate(P, rest, bad, K, TS).verified     # the premise
    ok, used = anchors.anchor_accepts(an, j, bad)
    assert not ok and used > 1.0
    assert anchors.anchor_accepts(an, j, x_pred)[0]
    # through the loop: that state measured at switch 1 stops the plan (exact path refuses)
    at = _switch_step(plan, j)
    r = Rig(nudge=lambda k, x: x + [-400.0, 300.0] if k == at else x)
    r.run(START + 60, offer_at=5, order=_order(plan))
    assert r.phases()[0] == ('started', True)
    assert r.phases()[1] == ('stopped', False), [a.reason for a in r.acks]
    assert 'does not verify from the measured state' in r.acks[1].reason
    assert r.ctl.stats['fast'] == 1 and r.ctl.stats['exact'] == 1


def test_states_the_box_test_accepts_verify_exactly(plan):
    """Random states accepted by the O(1) test at random switches: the exact proof of the
    remaining plan from each verifies (the anchor's claim, checked by the reference path)."""
    ctl = Controller(P, K, TS, switch_tolerance=(5.0, 5.0))
    order, an = _anchor(ctl, plan)
    rng = np.random.default_rng(4)
    n = 0
    for _ in range(40):
        j = int(rng.integers(0, len(an.starts)))
        # a start inside the box, carried to switch j by the closed loop (inverse of the test)
        m = np.linalg.inv(an.inv_pow[j])
        x = an.switch_pred[j] + m @ (rng.uniform(-1, 1, 2) * np.array(an.box) * 0.999)
        ok, _ = anchors.anchor_accepts(an, j, x)
        assert ok
        n += 1
        if n <= 8:
            rest = anchors.rebase(order.segments, j)
            assert plan_certificate(P, rest, x, K, TS).verified


def test_key_mismatch_or_other_order_takes_the_exact_path(plan):
    ctl = Controller(P, K, TS)
    order, an = _anchor(ctl, plan)
    x0 = an.switch_pred[0]
    assert ctl.runner.find_anchor(ctl.model, order, 0, START, x0) is an
    assert ctl.runner.find_anchor(ctl.model, order, 0, START + 1, x0) is None       # other timing
    other = _order(plan, cid='plan-2')
    assert ctl.runner.find_anchor(ctl.model, other, 0, START, x0) is None           # other order
    ctl.model = dataclasses.replace(ctl.model, noise=type(ctl.noise)(0.5, 0.5, 0.0))  # other
    #                                                                       assumptions
    assert ctl.runner.find_anchor(ctl.model, order, 0, START, x0) is None


def test_a_start_whose_proof_is_not_ready_waits_for_a_later_one(plan):
    ctl = Controller(P, K, TS)
    ctl.on_job = lambda: None                       # proofs are computed "by a worker"
    r = Rig(ctl=ctl, precompute=False)
    r.run(START + 3, offer_at=5, order=_order(plan))   # the start proof was never computed
    assert r.phases() == [] and ctl.pending, 'the plan waits, the reference in force holds'
    assert tuple(ctl.active[:2]) == (0.0, 0.0)
    r.precompute = True
    r.run(200)
    assert r.phases() == [('started', True), ('completed', True)], [a.reason for a in r.acks]
    started = r.acks[0]
    assert started.applied_step > START and 'late' in started.reason
    assert r.ctl.stats['exact'] == 0
    assert r.violations == 0


def test_a_worker_thread_computes_the_proofs_while_the_loop_runs(plan):
    """Real-time-like: the proofs are computed concurrently (the node's AnchorWorker); the
    loop never waits for them. Outcomes only, no durations."""
    from inv_control import AnchorWorker

    class Log:
        def error(self, *a, **k):
            raise AssertionError(a)

    ctl = Controller(P, K, TS)
    worker = AnchorWorker(ctl, Log())
    ctl.on_job = worker.wake
    try:
        r = Rig(ctl=ctl, precompute=False)
        r.run(6, offer_at=5, order=_order(plan))
        done = threading.Event()
        for _ in range(200_000):
            r.run(1)
            if len(r.phases()) >= 2:
                done.set()
                break
        assert done.is_set(), r.phases()
    finally:
        worker.close()
    assert r.phases() == [('started', True), ('completed', True)], [a.reason for a in r.acks]
    assert r.violations == 0


def test_the_noise_box_around_the_measurement_must_fit_too(plan):
    """With measurement noise every true state within the noise of the measured one must map
    back into the box: a measured state whose centre fits but whose noise box does not is
    refused."""
    ctl = Controller(P, K, TS, switch_tolerance=(0.01, 0.01))
    order, an = _anchor(ctl, plan)
    j = 4
    m = np.linalg.inv(an.inv_pow[j])
    # centre mapped back to 90 % of the box in P: inside without noise
    x = an.switch_pred[j] + m @ np.array([0.9 * an.box[0], 0.0])
    assert anchors.anchor_accepts(an, j, x, (0.0, 0.0))[0]
    # a noise bound that (mapped back) adds more than the remaining 10 % in P
    n = np.abs(an.inv_pow[j]).sum(axis=1)          # |M^-s| [1, 1]: growth of a unit box
    grow = 0.2 * an.box[0] / n[0]
    assert not anchors.anchor_accepts(an, j, x, (grow, grow))[0]


def test_a_plan_whose_proof_ahead_is_refused_is_refused_at_its_start_by_the_exact_path(plan):
    """A plan that does not verify from the predicted start: no anchor is kept (a fast path
    that kept refused proofs would start it), and the exact path refuses it with the reason."""
    segs = ((0, plan.segments[-1][1]),)                    # the target in one step: refused
    assert not plan_certificate(P, segs, (0.0, 0.0), K, TS).verified
    bad = SetpointOrder(TARGET[0], TARGET[1], START, 1, 'bad', True, tuple(np.ravel(K)), TS, P,
                        segments=((0, plan.segments[0][1]), (1, plan.segments[-1][1])))
    assert not plan_certificate(P, bad.segments, (0.0, 0.0), K, TS).verified
    ctl = Controller(P, K, TS)
    ctl.on_job = lambda: None
    r = Rig(ctl=ctl)
    r.run(START + 5, offer_at=5, order=bad)
    assert ctl.stats['anchors'] == 0 and ctl.stats['anchors_failed'] >= 1
    assert r.phases() == [('started', False)]
    assert r.acks[0].applied_step == START and 'does not verify' in r.acks[0].reason


def test_no_proof_is_computed_for_a_start_already_taken(plan):
    """Jobs left in the queue when a plan starts are dropped, not computed (a worker that
    computed them would take the GIL from the measurement callback during the plan)."""
    ctl = Controller(P, K, TS)
    r = Rig(ctl=ctl, precompute=False)
    r.run(6, offer_at=5, order=_order(plan))
    order = ctl.pending[0]
    first = list(ctl.runner._jobs)
    assert len(first) == 1 and first[0].index == 0
    assert ctl.compute_anchors() == 1                     # the start proof: computed
    # a second start proof for the same order queued (as a deferral would), then the start
    ctl.runner.submit_anchor(dataclasses.replace(first[0], step=START + 50))
    ctl.runner._start_target[id(order)] = START + 50
    r.run(START - 6 + 1)                                   # the plan starts at START (fast)
    assert r.phases() == [('started', True)] and ctl.plan is not None
    assert ctl.compute_anchors() == 0                      # the stale start job: dropped
    r.precompute = True
    r.run(100)
    assert r.phases() == [('started', True), ('completed', True)]

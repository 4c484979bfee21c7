"""The admission side of the fleet's two-phase commit (inv_admission.reservation).

References are independent of the code under test: the state at the switch step
is simulated step by step with the plant and the law (inv_core.fast, random
V_G), and every certificate is compared with ``certify`` from that state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_admission.reservation import (ABORT, COMMIT, PREPARE, STATUS, Reservations)
from inv_certificate.certificate import certify
from inv_core import ControlLaw, PlantParams, SampledPlant
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
T0 = 1_000_000.0          # host time of the latest measurement, s


def core(x=(0.0, 0.0), step=100, run=7, stamp=T0):
    c = Admission(AdmissionConfig(params=P, gain=tuple(DEFAULT_GAIN), ts=TS,
                                  max_age_s=3600.0))
    c.on_measurement(step, run, x[0], x[1], 110.0, stamp)
    return c


def simulate(x, ref_schedule, k0, k1, seed=0):
    """State at step k1 from x at k0 under the setpoints [(start, (p, q))], random V_G."""
    rng = np.random.default_rng(seed)
    plant, law = SampledPlant(P, TS), ControlLaw(P, K)
    p, q = x
    for k in range(k0, k1):
        r = (0.0, 0.0)
        for s, v in ref_schedule:
            if s <= k:
                r = v
        vg = rng.uniform(P.vg_min, P.vg_max)
        u = law(p, q, r[0], r[1], vg * vg)
        p, q = plant.step(p, q, *u, vg * vg)
    return np.array([p, q])


def prepare(res, txn='t1', share=(500.0, -100.0), switch_time=T0 + 0.0505,
            deadline=T0 + 0.03, switch_step=0, now=T0 + 0.001):
    return res.handle(PREPARE, txn, share[0], share[1], 'sampled', switch_time, deadline,
                      switch_step, now)


def test_prepare_maps_the_switch_time_and_certifies_from_the_predicted_state():
    x = (1500.0, -200.0)
    c = core(x)
    res = Reservations(c)
    r = prepare(res)
    assert r.ok, r.reason
    # first step whose stamp (T0 + (k - 100) ts) is >= T0 + 0.0505: step 151
    assert r.switch_step == 151 and r.state == 'reserved' and r.run_id == 7
    assert r.previous == (0.0, 0.0)
    want = certify(P, (500.0, -100.0), simulate(x, [], 100, 151), K, ts=TS, mode='sampled')
    assert r.certificate.admitted and want.admitted
    assert math.isclose(r.certificate.margin_lower, want.margin_lower, abs_tol=1e-6)
    assert math.isclose(r.certificate.margin_upper, want.margin_upper, abs_tol=1e-6)
    assert not c.schedule.entries                 # nothing applied at PREPARE
    assert res.handle(STATUS, '', 0, 0, '', 0, 0, 0, T0).state == 'reserved'


def test_common_lockstep_step_is_used_as_given():
    res = Reservations(core())
    r = prepare(res, switch_step=140, switch_time=0.0)
    assert r.ok and r.switch_step == 140
    assert not prepare(Reservations(core()), switch_step=101, switch_time=0.0).ok   # < lead


def test_commit_schedules_the_share_for_the_switch_step():
    x = (800.0, 100.0)
    c = core(x)
    res = Reservations(c)
    assert prepare(res).ok
    c.on_measurement(110, 7, *simulate(x, [], 100, 110, seed=3), 111.0, T0 + 0.01)
    r = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.02)
    assert r.ok and r.schedule and r.state == 'committed', r.reason
    assert c.schedule.entries[-1][0] == 151 and c.schedule.entries[-1][1] == (500.0, -100.0)
    assert c.ref_at(151) == (500.0, -100.0) and c.ref_at(150) == (0.0, 0.0)
    # the re-certified certificate is the one from the exact state at the switch
    want = certify(P, (500.0, -100.0), simulate(x, [], 100, 151), K, ts=TS)
    assert math.isclose(r.certificate.margin_upper, want.margin_upper, abs_tol=1e-6)
    # a repeated COMMIT schedules nothing more; ABORT is refused once committed
    again = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.021)
    assert again.ok and not again.schedule and len(c.schedule.entries) == 1
    assert not res.handle(ABORT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.022).ok
    st = res.handle(STATUS, '', 0, 0, '', 0, 0, 0, T0 + 0.03)
    assert st.state == 'committed' and st.txn_id == 't1' and st.previous == (0.0, 0.0)


def test_an_uncertified_share_is_refused_and_nothing_is_held():
    res = Reservations(core())
    r = prepare(res, share=(0.0, 40000.0))            # far beyond the voltage limits
    assert not r.ok and 'not certified' in r.reason
    assert not certify(P, (0.0, 40000.0), (0.0, 0.0), K, ts=TS).admitted
    assert res.held is None
    assert not res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.01).ok


def test_the_reservation_expires_at_its_deadline():
    c = core()
    res = Reservations(c)
    assert prepare(res, deadline=T0 + 0.02).ok
    assert not res.tick(T0 + 0.02)                   # at the deadline: still held
    assert res.tick(T0 + 0.0201)
    r = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.0202)
    assert not r.ok and 'expired' in r.reason and not c.schedule.entries
    assert prepare(res, txn='t2', now=T0 + 0.0203, deadline=T0 + 0.04).ok   # free again


@pytest.mark.parametrize('change, needle', [
    ('run', 'run changed'),
    ('gain', 'gain changed'),
    ('pending', 'gain changed'),
    ('moved', 'state moved'),
    ('late', 'too late'),
    ('measurement', 'state moved'),
])
def test_commit_is_refused_when_the_world_changed(change, needle):
    x = (500.0, 0.0)
    c = core(x)
    res = Reservations(c)
    assert prepare(res).ok
    if change == 'run':
        c.on_measurement(0, 8, 0.0, 0.0, 110.0, T0 + 0.01)        # simulator restarted
    elif change == 'gain':
        c.set_gain([0.02, 0.09, 0.09, 0.3], from_step=100)
    elif change == 'pending':
        c.on_gain_requested([0.02, 0.09, 0.09, 0.3])
    elif change == 'moved':                  # another setpoint admitted before the switch
        assert c.request(300.0, 0.0, 'sampled', False, T0 + 0.002).scheduled
    elif change == 'late':
        c.on_measurement(150, 7, *simulate(x, [], 100, 150), 110.0, T0 + 0.05)
    elif change == 'measurement':            # a measurement off the prediction by 5 W
        p, q = simulate(x, [], 100, 120)
        c.on_measurement(120, 7, p + 5.0, q, 110.0, T0 + 0.02)
    r = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.021)
    assert not r.ok and needle in r.reason, r.reason
    assert all(e[1] != (500.0, -100.0) for e in c.schedule.entries)


def test_abort_releases_and_is_idempotent_and_other_transactions_wait():
    c = core()
    res = Reservations(c)
    assert prepare(res).ok
    busy = prepare(res, txn='t2')
    assert not busy.ok and 'busy' in busy.reason
    assert res.handle(ABORT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.002).state == 'aborted'
    assert res.handle(ABORT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.003).ok
    assert res.handle(ABORT, 'unknown', 0, 0, '', 0, 0, 0, T0 + 0.003).ok
    assert not res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.004).ok
    assert not c.schedule.entries
    assert prepare(res, txn='t2').ok


@pytest.mark.parametrize('kw, needle', [
    (dict(txn=''), 'txn_id'),
    (dict(share=(math.nan, 0.0)), 'finite'),
    (dict(share=(1e9, 0.0)), 'range'),
    (dict(deadline=T0 - 1.0), 'deadline'),
    (dict(deadline=T0 + 1000.0, switch_time=T0 + 1001.0), 'at most'),
    (dict(deadline=T0 + 0.06), 'after the switch'),
    (dict(switch_time=math.inf), 'finite'),
    (dict(switch_time=T0 + 0.0008, deadline=T0 + 0.0005, now=T0 + 0.0001), 'too late'),
    (dict(switch_time=T0 + 1e4, deadline=T0 + 0.03), 'steps ahead'),
])
def test_bad_prepares_are_refused_with_a_reason(kw, needle):
    res = Reservations(core())
    r = prepare(res, **kw)
    assert not r.ok and needle in r.reason, r.reason
    assert res.held is None


def test_unknown_op_and_forged_txn_ids():
    res = Reservations(core())
    assert not res.handle(9, 't', 0, 0, '', 0, 0, 0, T0).ok
    assert not res.handle(STATUS, 'x' * 500, 0, 0, '', 0, 0, 0, T0).ok
    assert not res.handle(STATUS, 'a\nb', 0, 0, '', 0, 0, 0, T0).ok
    assert not Reservations(Admission(AdmissionConfig(params=P, gain=tuple(DEFAULT_GAIN)))) \
        .handle(PREPARE, 't', 0, 0, '', T0 + 1, T0 + 0.5, 0, T0).ok      # no measurement


def test_a_refused_committed_setpoint_is_no_longer_reported_committed():
    c = core()
    res = Reservations(c)
    assert prepare(res).ok
    r = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, T0 + 0.01)
    res.on_refused(r.certificate_id)
    assert res.held.state == 'aborted'


# ------------------------------------------------------------------ plans (issue 13)
PLANNED = (1000.0, 0.0)      # from rest at the origin: not one step, planned (Table I)


def prepare_plan(res, plan=True, txn='tp', **kw):
    base = dict(switch_time=T0 + 0.0505, deadline=T0 + 0.03, switch_step=0, now=T0 + 0.001)
    base.update(kw)
    return res.handle(PREPARE, txn, PLANNED[0], PLANNED[1], 'sampled', base['switch_time'],
                      base['deadline'], base['switch_step'], base['now'], plan=plan,
                      signer='d', check_match=True)


def test_a_share_one_step_does_not_reach_is_reserved_as_a_plan_and_committed():
    from inv_certificate.plan import plan_certificate
    c = core()
    res = Reservations(c)
    switch = 151
    x_sw = simulate((0.0, 0.0), [], 100, switch)      # the held origin, step by step
    # independent: one step from the switch state is not certified (why a plan is needed)
    assert not certify(P, PLANNED, x_sw, K, ts=TS, mode='sampled').admitted
    refused = prepare_plan(res, plan=False, txn='no-plan')
    assert not refused.ok and 'not certified' in refused.reason and res.held is None
    r = prepare_plan(res)
    assert r.ok, r.reason
    assert r.plan_status == 'planned' and r.switch_step == switch
    segs = r.segments
    assert segs[0][0] == 0 and len(segs) >= 2 and tuple(segs[-1][1]) == PLANNED
    assert r.duration_steps == segs[-1][0] > 0
    # the held proof is the plan's, and the plan verifies from the independently
    # simulated switch state (plan_certificate: the proof the controller re-runs)
    assert r.certificate.segments == segs
    ind = plan_certificate(P, segs, x_sw, K, TS)
    assert ind.verified, ind.reason
    st = res.handle(STATUS, '', 0, 0, '', 0, 0, 0, T0 + 0.002)
    assert st.state == 'reserved' and st.plan_status == 'planned' and st.segments == segs
    com = res.handle(COMMIT, 'tp', PLANNED[0], PLANNED[1], 'sampled', T0 + 0.0505,
                     T0 + 0.03, 0, T0 + 0.01, plan=True, signer='d', check_match=True)
    assert com.ok and com.schedule, com.reason
    assert com.segments == segs and com.plan_status == 'planned'
    # every switch of the plan is scheduled from the switch step under one id
    assert c.schedule.entries[-len(segs):] == [(switch + s, tuple(v), com.certificate_id)
                                              for s, v in segs]
    assert c.plans[com.certificate_id] == switch
    assert c.ref_at(switch + segs[-1][0]) == PLANNED and c.ref_at(switch - 1) == (0.0, 0.0)


def test_commit_must_repeat_the_plan_flag_of_its_prepare():
    c = core()
    res = Reservations(c)
    assert prepare_plan(res).ok
    bad = res.handle(COMMIT, 'tp', PLANNED[0], PLANNED[1], 'sampled', T0 + 0.0505,
                     T0 + 0.03, 0, T0 + 0.01, plan=False, signer='d', check_match=True)
    assert not bad.ok and 'does not repeat' in bad.reason and not bad.schedule
    assert res.held.state == 'reserved' and not c.schedule.entries
    # a direct share prepared without plan: a COMMIT that adds plan is refused too
    c2 = core()
    res2 = Reservations(c2)
    assert res2.handle(PREPARE, 'td', 500.0, -100.0, 'sampled', T0 + 0.0505, T0 + 0.03, 0,
                       T0 + 0.001, signer='d', check_match=True).ok
    bad = res2.handle(COMMIT, 'td', 500.0, -100.0, 'sampled', T0 + 0.0505, T0 + 0.03, 0,
                      T0 + 0.01, plan=True, signer='d', check_match=True)
    assert not bad.ok and 'does not repeat' in bad.reason and not c2.schedule.entries
    ok = res.handle(COMMIT, 'tp', PLANNED[0], PLANNED[1], 'sampled', T0 + 0.0505, T0 + 0.03,
                    0, T0 + 0.01, plan=True, signer='d', check_match=True)
    assert ok.ok and ok.schedule


def test_a_plan_that_no_longer_verifies_at_commit_is_refused():
    c = core()
    res = Reservations(c)
    assert prepare_plan(res).ok
    # the state moved off the prediction (a measurement that disagrees): refused
    c.on_measurement(110, 7, 300.0, 50.0, 110.0, T0 + 0.005)
    bad = res.handle(COMMIT, 'tp', PLANNED[0], PLANNED[1], 'sampled', T0 + 0.0505, T0 + 0.03,
                     0, T0 + 0.01, plan=True, signer='d', check_match=True)
    assert not bad.ok and not bad.schedule and 'moved' in bad.reason
    assert not c.schedule.entries and not c.plans


def test_unreachable_share_with_plan_is_refused_with_the_planners_verdict():
    c = core()
    res = Reservations(c)
    r = res.handle(PREPARE, 'tu', 1500.0, 0.0, 'sampled', T0 + 0.0505, T0 + 0.03, 0,
                   T0 + 0.001, plan=True)
    assert not r.ok and r.plan_status == 'unreachable' and res.held is None
    bad = res.handle(PREPARE, 'tx', 500.0, 0.0, 'sampled', T0 + 0.0505, T0 + 0.03, 0,
                     T0 + 0.001, plan=1)
    assert not bad.ok and 'plan must be a bool' in bad.reason


def test_a_share_committed_during_a_plan_cancels_its_later_switches():
    c = core()
    res = Reservations(c)
    assert prepare_plan(res).ok
    com = res.handle(COMMIT, 'tp', PLANNED[0], PLANNED[1], 'sampled', T0 + 0.0505, T0 + 0.03,
                     0, T0 + 0.01, plan=True, signer='d', check_match=True)
    assert com.ok
    segs, switch = com.segments, com.switch_step
    mid = switch + segs[1][0]                       # the plan's second switch
    # the next reservation may switch before the plan's last switch (not blocked by it)
    r = res.handle(PREPARE, 't2', 0.0, 0.0, 'sampled', 0.0, T0 + 0.03, mid, T0 + 0.011,
                   plan=True, signer='d', check_match=True)
    assert r.ok, r.reason
    # predicted through the plan's switches before it (independent simulation)
    x_mid = simulate((0.0, 0.0), [(switch + s, v) for s, v in segs], 100, mid)
    np.testing.assert_allclose(res.held.x_pred, x_mid, atol=1e-6)
    ok = res.handle(COMMIT, 't2', 0.0, 0.0, 'sampled', 0.0, T0 + 0.03, mid, T0 + 0.012,
                    plan=True, signer='d', check_match=True)
    assert ok.ok, ok.reason
    # the first plan's switches from ``mid`` on are gone; the new share holds from there
    assert [e for e in c.schedule.entries if e[2] == com.certificate_id and e[0] >= mid] == []
    assert c.ref_at(mid) == (0.0, 0.0) and c.ref_at(switch + segs[-1][0] + 5) == (0.0, 0.0)


def _model_core(**kw):
    c = Admission(AdmissionConfig(params=P, gain=tuple(DEFAULT_GAIN), ts=TS, max_age_s=3600.0,
                                  **kw))
    c.on_measurement(100, 7, 1500.0, -200.0, 110.0, T0)
    return c


@pytest.mark.parametrize('kw', [
    dict(noise=(2.0, 2.0, 0.05)),
    dict(grid_rate=100.0, grid_measurement_error=0.1),
    dict(grid_rate=100.0, delay=1),
    dict(uncertainty=((0.7 * P.r, 1.3 * P.r), (0.9 * P.l, 1.1 * P.l), None)),
])
def test_a_share_is_proved_under_everything_a_request_is(kw):
    """PREPARE and COMMIT prove a share exactly as ``request_setpoint`` proves a setpoint
    switching at that step: the same envelope, sensor noise, state set and plant model (a
    share proved without the declared noise would be a proof of another loop)."""
    share = (900.0, -150.0)
    c = _model_core(**kw)
    res = Reservations(c)
    r = res.handle(PREPARE, 't1', *share, 'sampled', 0.0, T0 + 10.0, 140, T0)
    x0, box = c.start_state(140)
    want = c.assumptions(140)
    if box is not None:
        want = {**want, 'x0_box': box}
    ref = certify(P, share, x0, K, ts=TS, mode='sampled', **want)
    assert r.certificate is not None, r.reason
    got = r.certificate
    assert (got.admitted, got.noise, got.envelope, got.x0_box, got.uncertainty, got.delay) == \
        (ref.admitted, ref.noise, ref.envelope, ref.x0_box, ref.uncertainty, ref.delay), \
        (got.reason, ref.reason)
    assert got.margin_lower == ref.margin_lower and got.margin_upper == ref.margin_upper
    assert ref.admitted and r.ok, (r.reason, ref.reason)      # a share the model admits
    if ref.admitted:
        r = res.handle(COMMIT, 't1', *share, 'sampled', 0.0, T0 + 10.0, 140, T0)
        assert r.ok and r.certificate.noise == ref.noise and r.certificate.delay == ref.delay, \
            r.reason

"""Certified transition plans against an independent brute force of the whole trajectory.

The brute force is a plain loop over steps with inv_core's law (``control_input``) and
plant (``plant_step``): at every step the reference in force is looked up in the plan's
segments, the command is computed for V_G at both bounds and at the interior minimiser of
U (``d* = clamp(||w||, d_min, d_max)``), U is checked against the limits for each of them,
and the plant is advanced with the V_G that is worst at that step. It shares no code with
``inv_certificate`` (no walk, no closed form, no loop data).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from inv_core import PlantParams, control_input, discretise, inverter_voltage, is_stabilising, plant_step
from inv_core.defaults import DEFAULT_GAIN
from inv_certificate import plan_certificate, plan_transition, fallback_plan
from inv_certificate.certificate import CertificateError, certify
from inv_certificate.domain import paper_domain
from inv_certificate.plan import ADMIT_MARGIN, steady_margin

P = PlantParams()
K_SHIP = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
TS = 1e-3
TAIL = 2500        # steps simulated after the last switch


def _brute(params, segments, x0, k, ts=TS, tail=TAIL):
    """(u_min over all, u_max over all, states at the switches, per-step (U_lo, U_hi)).

    Plain loop, inv_core's law and plant, V_G in {vg_min, vg_max, interior minimiser}.
    """
    disc = discretise(params, ts)
    starts = [s for s, _ in segments]
    refs = [np.array(v, dtype=float) for _, v in segments]
    n = starts[-1] + tail
    x = np.array(x0, dtype=float)
    j = 0
    lo_all, hi_all = math.inf, -math.inf
    switch_states = []
    per_step = []
    for step in range(n):
        while j + 1 < len(starts) and step >= starts[j + 1]:
            j += 1
        if step in starts:
            switch_states.append(x.copy())
        v = refs[j]
        w = control_input(params, x, v, 0.0, k)          # the offset (d = 0)
        d_star = min(max(math.hypot(w[0], w[1]), params.d_min), params.d_max)
        ds = (params.d_min, params.d_max, d_star)
        us = [float(inverter_voltage(control_input(params, x, v, d, k), math.sqrt(d))) for d in ds]
        lo, hi = min(us), max(us)
        per_step.append((lo, hi))
        lo_all, hi_all = min(lo_all, lo), max(hi_all, hi)
        # the grid is adversarial: advance with the V_G closest to a limit at this step
        m_up = [params.u_max - u for u in us]
        m_dn = [u - params.u_min for u in us]
        worst = int(np.argmin([min(a, b) for a, b in zip(m_up, m_dn)]))
        d = ds[worst]
        x = plant_step(disc, x, control_input(params, x, v, d, k), d)
    return lo_all, hi_all, switch_states, per_step


def _stable_gains(n, seed):
    rng = np.random.default_rng(seed)
    out = [K_SHIP, np.zeros((2, 2))]
    while len(out) < n:
        k = K_SHIP + rng.normal(0.0, 0.08, (2, 2))
        if is_stabilising(P, k, TS):
            out.append(k)
    return out


def _steady_points(seed, n):
    """Targets: steady-admissible points of the domain and of the band beyond it."""
    rng = np.random.default_rng(seed)
    dom = paper_domain()
    dom = dom[steady_margin(P, dom) >= ADMIT_MARGIN]
    box = rng.uniform([-16000, -17000], [13500, 300], (40000, 2))
    band = box[steady_margin(P, box) >= 1e-3]
    pick = [dom[i] for i in rng.choice(len(dom), n // 2, replace=False)]
    pick += [band[i] for i in rng.choice(len(band), n - n // 2, replace=False)]
    return pick


def _cases(n=24, seed=11):
    rng = np.random.default_rng(seed)
    gains = _stable_gains(5, seed)
    targets = _steady_points(seed, n)
    starts = _steady_points(seed + 1, n)
    out = []
    for i in range(n):
        k = gains[i % len(gains)]
        kind = ('origin', 'rest', 'moving')[i % 3]
        if kind == 'origin':
            x0, ref = np.zeros(2), None
        elif kind == 'rest':
            x0, ref = starts[i], None
        else:                       # still settling towards starts[i]
            ref = starts[i]
            x0 = ref + rng.normal(0.0, 20.0, 2)
            if not certify(P, ref, x0, k, ts=TS).admitted:
                x0 = ref
        out.append((k, targets[i], x0, ref))
    return out


@pytest.mark.parametrize('k,target,x0,ref', _cases())
def test_plan_against_brute_force(k, target, x0, ref):
    plan = plan_transition(P, target, x0, k, ts=TS, reference=ref)
    # every steady-admissible target is planned (coverage): never unreachable
    assert plan.status in ('direct', 'planned'), plan.reason
    assert plan.admitted
    segs = plan.segments
    assert segs[0][0] == 0
    assert np.allclose(segs[-1][1], target, rtol=0, atol=1e-9)
    assert plan.duration_steps == segs[-1][0]
    assert (plan.status == 'direct') == (len(segs) == 1)
    # intermediate references stay steady-admissible with margin
    assert np.all(steady_margin(P, np.array([v for _, v in segs])) >= ADMIT_MARGIN)
    lo, hi, sw, _ = _brute(P, segs, x0, k)
    assert lo >= P.u_min + ADMIT_MARGIN and hi <= P.u_max - ADMIT_MARGIN   # 0 violations
    c = plan.certificate
    assert hi <= c.u_max_worst + 1e-9 and lo >= c.u_min_worst - 1e-9
    assert abs(c.u_max_worst - hi) < 1e-6 and abs(c.u_min_worst - lo) < 1e-6
    # the predicted switch states are the brute force's
    assert np.allclose(np.array(c.switch_states), np.array(sw), rtol=0, atol=1e-6)
    # each hold is certified from its switch state, by the one-setpoint certificate
    assert len(plan.holds) == len(segs)
    for (s, v), h, xs in zip(segs, plan.holds, sw):
        assert h.admitted and min(h.margin_lower, h.margin_upper) >= ADMIT_MARGIN
        assert np.allclose(h.x0, xs, atol=1e-6) and np.allclose(h.x_ref, v, atol=0)


def test_a_hold_of_a_plan_against_brute_force():
    """Stopping at a switch: the reference in force held forever never violates."""
    plan = plan_transition(P, (6000.0, -1700.0), (0.0, 0.0), K_SHIP, ts=TS)
    assert plan.status == 'planned' and len(plan.segments) >= 3
    for j in (1, len(plan.segments) // 2):
        s, v = plan.segments[j]
        stopped = plan.segments[:j + 1]
        lo, hi, _, _ = _brute(P, stopped, (0.0, 0.0), K_SHIP)
        assert lo >= P.u_min and hi <= P.u_max


def test_direct_iff_one_step_certificate():
    rng = np.random.default_rng(5)
    dom = paper_domain()
    dom = dom[steady_margin(P, dom) >= 1e-3]
    for x in dom[rng.choice(len(dom), 30, replace=False)]:
        one = certify(P, x, (0.0, 0.0), K_SHIP, ts=TS)
        ok = one.admitted and min(one.margin_lower, one.margin_upper) >= ADMIT_MARGIN
        plan = plan_transition(P, x, (0.0, 0.0), K_SHIP, ts=TS)
        assert (plan.status == 'direct') == ok, (x, plan.reason)


# --------------------------------------------------------------------------- statuses

@pytest.mark.parametrize('target', [(900.0, 100.0), (8000.0, -2500.0), (8000.0, 200.0),
                                    (3000.0, 500.0)])
def test_unreachable_has_steady_witness_and_suggestion(target):
    plan = plan_transition(P, target, (0.0, 0.0), K_SHIP, ts=TS)
    assert plan.status == 'unreachable' and not plan.admitted and plan.segments == ()
    w = plan.certificate.witness
    assert w is not None and w.step is None
    # independent: the steady command at that V_G (x = target, so e = 0)
    u = float(inverter_voltage(control_input(P, np.array(target), np.array(target), w.vg ** 2,
                                             K_SHIP), w.vg))
    assert u == pytest.approx(w.u, abs=1e-9)
    assert (u > P.u_max - ADMIT_MARGIN) if w.limit == 'upper' else (u < P.u_min + ADMIT_MARGIN)
    sug = plan.suggestion
    assert sug is not None and sug.status in ('direct', 'planned') and sug.admitted
    assert steady_margin(P, np.array([sug.target]))[0] >= 0.05 - 1e-6
    lo, hi, _, _ = _brute(P, sug.segments, (0.0, 0.0), K_SHIP)
    assert lo >= P.u_min and hi <= P.u_max


def test_not_found_never_unreachable():
    # a steady-admissible target that needs a plan, with no room to plan: not_found
    x = (6000.0, -1700.0)
    assert steady_margin(P, np.array([x]))[0] > 0.01
    assert not certify(P, x, (0.0, 0.0), K_SHIP, ts=TS).admitted
    plan = plan_transition(P, x, (0.0, 0.0), K_SHIP, ts=TS, max_steps=0)
    assert plan.status == 'not_found' and not plan.admitted
    assert plan.certificate.witness is not None          # the one-step rejection's witness


def test_steady_margin_rule_at_the_boundary():
    """A target with a steady margin below ADMIT_MARGIN is unreachable, with its witness."""
    # bisect from an admissible point outwards to the upper boundary
    a, b = np.array([3000.0, -611.0]), np.array([3000.0, 400.0])
    for _ in range(200):
        mid = 0.5 * (a + b)
        if steady_margin(P, mid[None])[0] > 0:
            a = mid
        else:
            b = mid
    m = steady_margin(P, a[None])[0]
    assert 0 < m < ADMIT_MARGIN
    plan = plan_transition(P, a, (0.0, 0.0), K_SHIP, ts=TS, suggest=False)
    assert plan.status == 'unreachable' and plan.certificate.witness is not None


# --------------------------------------------------------------------------- plan_certificate

def test_plan_certificate_sees_the_tail():
    """A violation after the last switch: a walk that skips the tail would admit."""
    target = (5000.0, -1200.0)                            # one step from rest: rejected
    segs = ((0, (0.0, 0.0)), (3, target))
    lo, hi, _, per = _brute(P, segs, (0.0, 0.0), K_SHIP)
    assert hi > P.u_max                                   # the brute force sees it
    bad = [i for i, (_, h) in enumerate(per) if h > P.u_max]
    assert min(bad) > 3                                   # strictly after the last switch
    c = plan_certificate(P, segs, (0.0, 0.0), K_SHIP, TS)
    assert not c.admitted and not c.verified
    assert c.witness.limit == 'upper' and c.witness.step == int(np.argmax([h for _, h in per]))
    assert c.u_max_worst == pytest.approx(hi, abs=1e-9)
    # the witness reproduces: U at that step with V_G held at witness.vg
    assert per[c.witness.step][1] == pytest.approx(c.witness.u, abs=1e-9)


def test_plan_certificate_sees_the_steps_before_the_last_switch():
    """A violation inside an early segment, hidden by a benign last segment."""
    segs = ((0, (5000.0, -1200.0)), (40, (5000.0, -1199.5)))
    lo, hi, _, per = _brute(P, segs, (0.0, 0.0), K_SHIP)
    bad = [i for i, (lo_k, hi_k) in enumerate(per) if hi_k > P.u_max or lo_k < P.u_min]
    assert bad and max(bad) < 40
    c = plan_certificate(P, segs, (0.0, 0.0), K_SHIP, TS)
    assert not c.admitted and 0 <= c.witness.step < 40
    assert c.u_max_worst == pytest.approx(hi, abs=1e-9)
    # the hold of the first reference is rejected too; the last one is fine
    assert not c.holds[0].admitted and c.holds[1].admitted


def test_plan_certificate_worst_in_tail_of_admitted_plan():
    """Admitted plan whose binding extreme is after the last switch: exact extremes."""
    plan = plan_transition(P, (5000.0, -1200.0), (0.0, 0.0), K_SHIP, ts=TS)
    assert plan.status == 'planned'
    lo, hi, _, per = _brute(P, plan.segments, (0.0, 0.0), K_SHIP)
    c = plan.certificate
    assert c.u_max_worst == pytest.approx(hi, abs=1e-9)
    assert c.u_min_worst == pytest.approx(lo, abs=1e-9)
    if c.binding.step is not None:
        u = per[c.binding.step][0 if c.binding.limit == 'lower' else 1]
        assert u == pytest.approx(c.u_min_worst if c.binding.limit == 'lower' else c.u_max_worst,
                                  abs=1e-9)


def test_plan_certificate_rejects_bad_input():
    with pytest.raises(CertificateError, match='step 0'):
        plan_certificate(P, ((1, (0.0, 0.0)),), (0.0, 0.0), K_SHIP, TS)
    with pytest.raises(CertificateError, match='increase'):
        plan_certificate(P, ((0, (0.0, 0.0)), (0, (1.0, 0.0))), (0.0, 0.0), K_SHIP, TS)
    with pytest.raises(CertificateError, match='stabilise'):
        plan_certificate(P, ((0, (0.0, 0.0)),), (0.0, 0.0), -K_SHIP * 50, TS)
    with pytest.raises(CertificateError):
        plan_transition(P, (np.nan, 0.0), (0.0, 0.0), K_SHIP, ts=TS)


def test_plan_to_dict_is_json():
    plan = plan_transition(P, (6000.0, -1700.0), (0.0, 0.0), K_SHIP, ts=TS)
    d = json.loads(json.dumps(plan.to_dict()))
    assert d['status'] == 'planned' and d['admitted'] is True
    assert d['segments'][0][0] == 0 and len(d['certificate']['holds']) == len(plan.segments)


# --------------------------------------------------------------------------- fallback

def test_fallback_zero_offset_steps_give_u_equal_vg():
    x0 = np.array([3000.0, 2500.0])                        # far outside the steady band
    k = K_SHIP
    # nothing verifies here: not x0 held, not the origin held
    assert not certify(P, (0.0, 0.0), x0, k, ts=TS).admitted
    fb = fallback_plan(P, x0, k, ts=TS)
    assert fb.status == 'planned' and fb.admitted, fb.reason
    n = fb.duration_steps
    assert n >= 1 and fb.certificate.fallback_steps == n
    lo, hi, _, per = _brute(P, fb.segments, x0, k)
    assert lo >= P.u_min and hi <= P.u_max
    disc = discretise(P, TS)
    x = x0.copy()
    for step in range(n):
        v = np.array(fb.segments[step][1])
        for vg in (P.vg_min, 110.0, P.vg_max):
            u = control_input(P, x, v, vg * vg, k)
            assert float(inverter_voltage(u, vg)) == pytest.approx(vg, abs=1e-7)
        x = plant_step(disc, x, control_input(P, x, v, P.d_max, k), P.d_max)
    assert np.allclose(x, fb.certificate.switch_states[-1], atol=1e-6)


def test_plan_transition_uses_the_fallback_when_nothing_verifies():
    x0 = np.array([-3000.0, 5000.0])
    assert not certify(P, (3000.0, -611.0), x0, K_SHIP, ts=TS).admitted
    plan = plan_transition(P, (3000.0, -611.0), x0, K_SHIP, ts=TS)
    assert plan.status == 'planned' and plan.certificate.fallback_steps > 0
    lo, hi, _, _ = _brute(P, plan.segments, x0, K_SHIP)
    assert lo >= P.u_min and hi <= P.u_max


def test_no_fallback_when_the_grid_band_is_outside_the_limits():
    p = PlantParams(u_min=106.0)                          # V_G = 105.6 V gives U < u_min
    fb = fallback_plan(p, (3000.0, 2500.0), K_SHIP, ts=TS)
    assert fb.status == 'not_found' and not fb.admitted


def test_plan_ready_before_its_start_step():
    """Plan from the state predicted `lead` steps ahead; the whole executed schedule is safe."""
    from inv_certificate.plan import predict_states
    v_now = np.array([3000.0, -611.0])
    disc = discretise(P, TS)
    x = np.zeros(2)
    for _ in range(5):                                    # mid-transient towards v_now
        x = plant_step(disc, x, control_input(P, x, v_now, P.d_min, K_SHIP), P.d_min)
    lead = 20
    pred = predict_states(P, ((0, tuple(v_now)),), x, K_SHIP, ts=TS, steps=lead)
    xb = x.copy()
    for j in range(lead):                                 # plain loop, V_G varying
        d = (P.d_min, P.d_max)[j % 2]
        xb = plant_step(disc, xb, control_input(P, xb, v_now, d, K_SHIP), d)
    assert np.allclose(pred[-1], xb, atol=1e-6)
    plan = plan_transition(P, (6000.0, -1700.0), pred[-1], K_SHIP, ts=TS, reference=v_now)
    assert plan.status == 'planned'
    executed = ((0, tuple(v_now)),) + tuple((lead + s, v) for s, v in plan.segments)
    lo, hi, _, _ = _brute(P, executed, x, K_SHIP)
    assert lo >= P.u_min and hi <= P.u_max
    assert plan_certificate(P, executed, x, K_SHIP, TS).verified


def test_verified_needs_every_hold():
    """A safe trajectory whose first reference could not be held forever is not verified:
    stopping the plan at that switch would violate (the governor's invariant)."""
    segs = ((0, (5000.0, -1200.0)), (5, (3500.0, -750.0)))
    lo, hi, _, _ = _brute(P, segs, (0.0, 0.0), K_SHIP)
    assert lo >= P.u_min and hi <= P.u_max                 # the trajectory itself is safe
    held = _brute(P, segs[:1], (0.0, 0.0), K_SHIP)         # stopped at step 0: held forever
    assert held[1] > P.u_max
    c = plan_certificate(P, segs, (0.0, 0.0), K_SHIP, TS)
    assert c.admitted and not c.holds[0].admitted and c.holds[1].admitted
    assert not c.verified and not c.holds_admitted

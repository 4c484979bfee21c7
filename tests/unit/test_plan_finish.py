"""The governor's finish look-ahead (plan.py ``_govern``, ``_finish_ok``).

Plans found with it are checked against the independent brute force of test_plan (a
plain loop over inv_core's law and plant, V_G at both bounds and at the interior
minimiser, the worst one advancing the plant): the whole trajectory, and every prefix
stopped at a switch with its reference held forever (the reference governor's
invariant). A search that claims finishes it has not proved must not produce a returned
plan that violates: the exact proof (plan_certificate) is the judge.
"""

from __future__ import annotations

import numpy as np
import pytest

import inv_certificate.plan as plan_mod
from inv_certificate import plan_certificate, plan_transition
from inv_certificate.certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan import ADMIT_MARGIN, steady_margin

from test_plan import K_SHIP, P, TS, _brute, _stable_gains


def _needs_plan(k, n, seed):
    """n domain targets, steady-admissible with margin, refused in one step from the origin."""
    dom = paper_domain()
    st = dom[steady_margin(P, dom) >= ADMIT_MARGIN]
    one = achievable_mask(P, st, np.zeros(2), k, ts=TS)
    tg = st[~one]
    rng = np.random.default_rng(seed)
    return [tg[i] for i in rng.choice(len(tg), min(n, len(tg)), replace=False)]


_GAINS = _stable_gains(3, 5)
_CASES = [(K_SHIP, t) for t in _needs_plan(K_SHIP, 6, 1)] + \
    [(g, t) for g in _GAINS[2:] for t in _needs_plan(g, 3, 2)]


@pytest.mark.parametrize('k,target', _CASES)
def test_every_stop_of_a_plan_is_safe_by_brute_force(k, target):
    plan = plan_transition(P, target, (0.0, 0.0), k, ts=TS, suggest=False)
    assert plan.status == 'planned' and plan.admitted, plan.reason
    segs = plan.segments
    lo, hi, _, _ = _brute(P, segs, (0.0, 0.0), k)
    assert lo >= P.u_min + ADMIT_MARGIN and hi <= P.u_max - ADMIT_MARGIN
    for j in range(len(segs) - 1):         # stopped at switch j: reference j held forever
        lo, hi, _, _ = _brute(P, segs[:j + 1], (0.0, 0.0), k, tail=1500)
        assert lo >= P.u_min and hi <= P.u_max, (j, segs[j])


def test_finish_lookahead_shortens_plans(monkeypatch):
    """The look-ahead is what makes plans short: without it (``_FINISH = 0``) the same
    targets take more steps in total, never fewer each (on this sample)."""
    targets = _needs_plan(K_SHIP, 16, 3)
    with_la = [plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False) for t in targets]
    monkeypatch.setattr(plan_mod, '_FINISH', 0)
    without = [plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False) for t in targets]
    assert all(p.admitted for p in with_la + without)
    d1 = np.array([p.duration_steps for p in with_la])
    d0 = np.array([p.duration_steps for p in without])
    assert d1.sum() < d0.sum()
    # fewer segments, so fewer hold certificates to prove and re-verify
    assert sum(len(p.segments) for p in with_la) < sum(len(p.segments) for p in without)


def test_a_search_claiming_unproved_finishes_is_refused_by_the_proof(monkeypatch):
    """A broken finish search (every finish 'certified') must not yield an unsafe plan:
    whatever plan_transition returns as planned is safe by brute force, and a plan that
    the brute force refuses is refused by plan_certificate."""
    monkeypatch.setattr(plan_mod, '_finish_ok',
                        lambda ctx, xs, target, step: np.ones(xs.shape[:2], dtype=bool))
    seen_refused = 0
    for t in _needs_plan(K_SHIP, 8, 4):
        plan = plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False)
        if plan.status == 'planned':
            lo, hi, _, _ = _brute(P, plan.segments, (0.0, 0.0), K_SHIP)
            assert lo >= P.u_min and hi <= P.u_max
        else:
            assert plan.status == 'not_found' and not plan.admitted
            seen_refused += 1
    assert seen_refused > 0           # the broken search did propose unproved plans


def test_a_false_finish_violates_by_brute_force_and_is_not_verified():
    """The finish the look-ahead must prove: the target held from a state it does not
    certify from. Built by switching to the target one step after the first reference of
    a real plan whose finish is later: the brute force sees a violation, the proof refuses."""
    t = (6000.0, -1700.0)
    plan = plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False)
    assert plan.status == 'planned' and plan.duration_steps >= 3
    early = (plan.segments[0], (1, plan.segments[-1][1]))
    lo, hi, _, _ = _brute(P, early, (0.0, 0.0), K_SHIP)
    assert hi > P.u_max or lo < P.u_min
    assert not plan_certificate(P, early, (0.0, 0.0), K_SHIP, TS).verified


@pytest.mark.parametrize('cap', [2, 4, 6])
def test_the_look_ahead_keeps_the_last_switch_within_max_steps(cap):
    """A finish found by the look-ahead beyond ``max_steps`` is not taken: every plan
    returned ends by ``max_steps`` (else not_found, never unreachable)."""
    longer = 0
    for t in _needs_plan(K_SHIP, 10, 6):
        free = plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False)
        longer += free.duration_steps > cap
        capped = plan_transition(P, t, (0.0, 0.0), K_SHIP, ts=TS, suggest=False, max_steps=cap)
        if capped.status == 'planned':
            assert capped.duration_steps <= cap and capped.admitted
        else:
            assert capped.status == 'not_found' and not capped.admitted
    assert longer > 0               # the cap binds on this sample

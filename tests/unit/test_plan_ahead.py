"""The governor's walk one step ahead (plan.py ``_Ctx.finish_and_holds``).

When a finish is already known, the governor walks the finish rows of step k together with
the candidates of step k + 1 as they are if the reference in force is kept, and uses those
decisions only if step k + 1's state and candidates are exactly the ones walked. That must
change nothing: each row's decision of the one walk does not depend on the rows walked with
it. Checked here directly (the fused walk against the two separate walks, row by row) and on
whole plans (the governor with the fused walk against the governor with the two separate
walks, same segments; every plan still proved by ``plan_certificate``).
"""

from __future__ import annotations

import numpy as np
import pytest

import inv_certificate.plan as plan_mod
from inv_certificate import plan_certificate, plan_transition
from inv_certificate.inputs import _gain

from test_plan import K_SHIP, P, TS
from test_plan_finish import _needs_plan


def _separate(self, xs, target, x, cands):
    """The two walks the fused one replaces."""
    return plan_mod._finish_ok(self, xs, target, 0), self.holds_ok(x, cands)


@pytest.mark.parametrize('seed', range(6))
def test_fused_walk_decides_every_row_as_the_separate_walks(seed):
    rng = np.random.default_rng(seed)
    k, key = _gain(K_SHIP)
    ctx = plan_mod._Ctx(P, k, key, TS)
    target = _needs_plan(K_SHIP, 1, seed)[0]
    n, lf = int(rng.integers(1, 17)), int(rng.integers(1, 13))
    xs = target + rng.normal(size=(n, lf, 2)) * rng.choice([100.0, 600.0, 2000.0])
    x = target * rng.uniform(0.0, 1.0) + rng.normal(size=2) * 300.0
    cands = target * rng.uniform(0.2, 1.2, size=(int(rng.integers(1, 250)), 1)) \
        + rng.normal(size=(1, 2)) * 200.0
    fin, ok = ctx.finish_and_holds(xs, target, x, cands)
    fin_s, ok_s = _separate(ctx, xs, target, x, cands)
    assert fin.shape == (n, lf) and ok.shape == (len(cands),)
    assert np.array_equal(fin, fin_s), f'finish rows differ at {np.argwhere(fin != fin_s)[:5]}'
    assert np.array_equal(ok, ok_s), f'candidate rows differ at {np.flatnonzero(ok != ok_s)[:5]}'


def test_plans_are_the_same_with_the_fused_walk_and_with_separate_walks(monkeypatch):
    targets = _needs_plan(K_SHIP, 12, 7)
    fused = [plan_transition(P, t, np.zeros(2), K_SHIP, ts=TS, suggest=False) for t in targets]
    calls = []

    def count(self, xs, target, x, cands):
        calls.append(1)
        return _separate(self, xs, target, x, cands)

    monkeypatch.setattr(plan_mod._Ctx, 'finish_and_holds', count)
    apart = [plan_transition(P, t, np.zeros(2), K_SHIP, ts=TS, suggest=False) for t in targets]
    assert calls, 'the walk ahead was never tried on these targets: the test checks nothing'
    for t, a, b in zip(targets, fused, apart):
        assert (a.status, a.segments) == (b.status, b.segments), \
            f'target {t}: {a.status} {a.segments} fused, {b.status} {b.segments} separate'
        assert a.status == 'planned', f'target {t} needs a plan, got {a.status}: {a.reason}'
        cert = plan_certificate(P, a.segments, np.zeros(2), K_SHIP, TS)
        assert cert.verified, f'target {t}: the returned plan does not verify: {cert.reason}'


def test_cached_powers_are_those_of_each_loop_and_change_no_plan(monkeypatch):
    k0, key0 = _gain(K_SHIP)
    k1, key1 = _gain(np.asarray(K_SHIP, dtype=float) * 0.5)
    m0 = plan_mod._Ctx(P, k0, key0, TS).m
    m1 = plan_mod._Ctx(P, k1, key1, TS).m
    m2 = plan_mod._Ctx(P, k0, key0, 2 * TS).m
    for m in (m0, m1, m2, m0):
        look, fin_t = plan_mod._powers(m)
        assert np.array_equal(look, np.linalg.matrix_power(m, plan_mod._LOOK)), 'M^3 of another loop'
        assert all(np.array_equal(fin_t[j - 1], np.linalg.matrix_power(m, j).T)
                   for j in range(1, plan_mod._FINISH + 1)), 'M^j of another loop'
    t = _needs_plan(K_SHIP, 1, 11)[0]
    warm = plan_transition(P, t, np.zeros(2), K_SHIP, ts=TS, suggest=False)
    monkeypatch.setattr(plan_mod, '_POWERS', {})
    cold = plan_transition(P, t, np.zeros(2), K_SHIP, ts=TS, suggest=False)
    assert warm.segments == cold.segments, f'{warm.segments} cached, {cold.segments} not'

"""One decision rule (EPS, the decision margin): certify and achievable_mask agree at exact boundaries.

Boundaries are bisected with ``certify`` along random rays (several gains, initial states and
modes) down to adjacent floats; the bracketing points and their float neighbours must get the
same decision from ``achievable_mask``. The reported margins, reasons and witnesses must obey
the rule: admitted iff both margins >= EPS (walk decisions), a rejection with a margin within
EPS says "no margin" and has no witness, every witness exceeds its limit by more than EPS.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from inv_certificate import EPS, achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams

P = PlantParams()
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])
K_FIXED = np.array([[0.08, 0.06], [-0.02, 0.16]])
GAINS = {'shipped': SHIPPED, 'fixed': K_FIXED, 'zero': np.zeros((2, 2)),
         'other': np.array([[0.05, 0.02], [0.01, 0.25]])}


def _bisect(f, a, b, iters=64):
    """a admitted, b rejected: the last bracket [a, b] (adjacent or nearly)."""
    for _ in range(iters):
        m = 0.5 * (a + b)
        if np.array_equal(m, a) or np.array_equal(m, b):
            break
        if f(m):
            a = m
        else:
            b = m
    return a, b


def _boundary_points(gain, x0, mode, n_rays, seed):
    rng = np.random.default_rng(seed)
    dom = paper_domain()
    ok = achievable_mask(P, dom, x0, gain, mode=mode)
    base = dom[ok][rng.choice(ok.sum(), n_rays)]
    pts = []
    for xa in base:
        ang = rng.uniform(0, 2 * np.pi)
        xb = xa + rng.uniform(300.0, 4000.0) * np.array([np.cos(ang), np.sin(ang)])
        if certify(P, xb, x0, gain, mode=mode).admitted:
            continue
        a, b = _bisect(lambda x: certify(P, x, x0, gain, mode=mode).admitted, xa, xb)
        pts += [a, b]
        for p in (a, b):
            for d in (np.inf, -np.inf):
                pts.append(np.array([np.nextafter(p[0], d), p[1]]))
                pts.append(np.array([p[0], np.nextafter(p[1], d)]))
    return np.array(pts)


@pytest.mark.parametrize('mode', ['sampled', 'steady', 'continuous'])
@pytest.mark.parametrize('name', list(GAINS))
def test_certify_and_mask_agree_on_bisected_boundaries(name, mode):
    gain = GAINS[name]
    n_rays = 4 if mode == 'continuous' else 12
    for x0 in (np.zeros(2), np.array([1500.0, -300.0])):
        pts = _boundary_points(gain, x0, mode, n_rays, seed=zlib.crc32(f'{name}/{mode}'.encode()) % 1000)
        assert len(pts) >= 6 * n_rays // 2
        mask = achievable_mask(P, pts, x0, gain, mode=mode)
        one = np.array([certify(P, p, x0, gain, mode=mode).admitted for p in pts])
        np.testing.assert_array_equal(mask, one)
        assert 0 < one.sum() < len(one)           # both sides of every boundary are present
        for p in pts:
            _check_rule(certify(P, p, x0, gain, mode=mode))


def _check_rule(c):
    m = min(c.margin_lower, c.margin_upper)
    if c.admitted:
        assert m >= EPS and c.witness is None
        return
    w = c.witness
    if w is not None:
        ex = w.u - P.u_max if w.limit == 'upper' else P.u_min - w.u
        assert ex > EPS, (c.reason, ex)
        assert 'no margin' not in c.reason
    if abs(m) <= EPS:
        assert w is None and 'no margin' in c.reason, c.reason


def test_rule_at_margins_within_eps_of_the_limit():
    """Points placed at margins -2 EPS .. +2 EPS of the steady upper limit (mode steady, K = 0,
    where the margin is a closed form the test recomputes independently by a V_G grid)."""
    vg = np.linspace(P.vg_min, P.vg_max, 2001)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])

    def u_max_of(x):
        w = -(P.l / 1.5) * a @ x
        return np.max(np.hypot(w[0] + vg ** 2, w[1]) / vg)
    # bisect P at fixed Q to the place where U_max = u_max - target
    seen = set()
    for target in (-2 * EPS, -0.5 * EPS, 0.0, 0.5 * EPS, 0.99 * EPS, 1.01 * EPS, 2 * EPS):
        lo, hi = 0.0, 6000.0                         # admitted at lo, rejected at hi (Q = 150)
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if P.u_max - u_max_of(np.array([mid, 150.0])) >= target:
                lo = mid
            else:
                hi = mid
        c = certify(P, [lo, 150.0], [0.0, 0.0], np.zeros((2, 2)), mode='steady')
        _check_rule(c)
        assert c.admitted is (c.margin_upper >= EPS)
        assert bool(achievable_mask(P, [[lo, 150.0]], [0, 0], np.zeros((2, 2)),
                                    mode='steady')[0]) is c.admitted
        seen.add((c.admitted, c.witness is None))
    assert (True, True) in seen and (False, True) in seen and (False, False) in seen


def _limit_at(value, margin, side):
    """The float limit L closest to ``value`` with a margin (L - value for 'upper', value - L
    for 'lower') >= ``margin``; one float closer, the margin is < ``margin``. (A margin of
    exactly 1e-9 V is not representable near 115 V: differences are multiples of the ulp.)"""
    toward = -np.inf if side == 'upper' else np.inf

    def gap(lim):
        return lim - value if side == 'upper' else value - lim
    lim = value + margin if side == 'upper' else value - margin
    while gap(lim) < margin:
        lim = np.nextafter(lim, -toward)
    while gap(np.nextafter(lim, toward)) >= margin:
        lim = np.nextafter(lim, toward)
    return lim


@pytest.mark.parametrize('mode', ['sampled', 'steady'])
@pytest.mark.parametrize('side', ['upper', 'lower'])
def test_margin_exactly_eps_is_admitted_and_one_ulp_less_is_not(mode, side):
    """The rule is 'margin >= EPS': move the limit to the closest float with margin >= EPS
    (the walk does not depend on the limits): admitted; one float closer: rejected."""
    cases = {'upper': ([3000.0, -611.0], [0.0, 0.0], K_FIXED),
             'lower': ([7000.0, -2460.0], [6000.0, -2000.0], SHIPPED)}
    x_ref, x0, gain = cases[side]
    wide = PlantParams(u_min=90.0, u_max=130.0)
    c0 = certify(wide, x_ref, x0, gain, mode=mode)
    assert c0.admitted
    worst = c0.u_max_worst if side == 'upper' else c0.u_min_worst
    lim = _limit_at(worst, EPS, side)
    for at, expect in ((lim, True), (np.nextafter(lim, -np.inf if side == 'upper' else np.inf),
                                     False)):
        params = (PlantParams(u_min=90.0, u_max=float(at)) if side == 'upper'
                  else PlantParams(u_min=float(at), u_max=130.0))
        c = certify(params, x_ref, x0, gain, mode=mode)
        assert c.admitted is expect, (side, mode, c.reason)
        assert bool(achievable_mask(params, [x_ref], x0, gain, mode=mode)[0]) is expect
        m = c.margin_upper if side == 'upper' else c.margin_lower
        assert (m >= EPS) if expect else (m < EPS)
        if not expect:
            assert c.witness is None and 'no margin' in c.reason

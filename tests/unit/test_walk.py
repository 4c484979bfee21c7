"""The one walk (inv_certificate._walk.walk) against an independent brute-force simulation.

The reference is a plain loop over steps with inv_core's law (``control_input``) and plant
(``discretise`` + ``plant_step``): the reference in force at each step from the schedule, the
state advanced with some V_G inside the step's interval (the law cancels d, so any choice
gives the same states), and at every step U evaluated for every candidate V_G of that step's
interval: both end points, the interior minimiser ``sqrt(clamp(||w||, d_lo, d_hi))`` and a
grid. The additive term: ``(||u|| + r) / V_G`` is the largest U over ``||n|| <= r`` at one V_G,
``max(||u|| - r, 0) / V_G`` the smallest. Nothing of inv_certificate is used by the reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from inv_certificate import _walk
from inv_core import PlantParams, control_input, discretise, is_stabilising, plant_step

P = PlantParams()
TS = 1e-3
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])


def _brute(k, x0, refs, starts, n_steps, vg_lo=None, vg_hi=None, radius=None, seed=0):
    """Per-step (upper, lower) worst cases over V_G (and ||n|| <= r) for steps 0..n_steps-1."""
    rng = np.random.default_rng(seed)
    disc = discretise(P, TS)
    x = np.array(x0, dtype=float)
    hi = np.empty(n_steps)
    lo = np.empty(n_steps)
    j = 0
    for step in range(n_steps):
        while j + 1 < len(starts) and starts[j + 1] <= step:
            j += 1
        v = refs[j]
        if vg_lo is not None and step < len(vg_lo):
            a, b = max(vg_lo[step], P.vg_min), min(vg_hi[step], P.vg_max)
        else:
            a, b = P.vg_min, P.vg_max
        if radius is None:
            r = 0.0
        else:
            r = radius[min(step, len(radius) - 1)]
        w = control_input(P, x, v, 0.0, k)                      # u at d = 0: the offset
        d_star = min(max(float(np.hypot(*w)), a * a), b * b)
        cands = np.concatenate([[a, b, np.sqrt(d_star)], np.linspace(a, b, 41)])
        u = control_input(P, np.broadcast_to(x, (cands.size, 2)), v, cands ** 2, k)
        norm = np.hypot(u[:, 0], u[:, 1])
        hi[step] = np.max((norm + r) / cands)
        lo[step] = np.min(np.maximum(norm - r, 0.0) / cands)
        vg_k = rng.uniform(a, b)                                 # any V_G in the interval
        x = plant_step(disc, x, control_input(P, x, v, vg_k ** 2, k), vg_k ** 2)
    return hi, lo


def _gain(rng):
    while True:
        k = SHIPPED + rng.normal(0.0, 0.05, (2, 2))
        if is_stabilising(P, k, TS):
            return k


def _steady_margin(v):
    """Steady-state margin (V) of a reference over a dense V_G grid (independent)."""
    vg = np.linspace(P.vg_min, P.vg_max, 401)
    u = control_input(P, np.broadcast_to(v, (vg.size, 2)), v, vg ** 2, np.zeros((2, 2)))
    uu = np.hypot(u[:, 0], u[:, 1]) / vg
    return min(P.u_max - uu.max(), uu.min() - P.u_min)


def _ref(rng, near=None):
    while True:
        if near is None:
            v = np.array([rng.uniform(0, 4000), rng.uniform(-1200, 200)])
        else:
            v = near + rng.normal(0.0, 300.0, 2)
        if _steady_margin(v) > 0.2:
            return v


def _case(seed):
    rng = np.random.default_rng(seed)
    k = _gain(rng)
    n_ref = int(rng.integers(1, 4))
    refs = [_ref(rng)]
    for _ in range(n_ref - 1):
        refs.append(_ref(rng, refs[-1]))
    refs = np.array(refs)
    starts = [0] + sorted(rng.choice(np.arange(1, 60), n_ref - 1, replace=False).tolist())
    x0 = refs[0] + rng.normal(0.0, float(rng.choice([0.0, 50.0, 300.0, 1500.0])), 2)
    m = int(rng.integers(1, 80))
    vg_lo = vg_hi = None
    if rng.random() < 0.7:
        c = rng.uniform(P.vg_min - 2, P.vg_max + 2, m)
        half = rng.uniform(0.0, 3.0, m)
        vg_lo, vg_hi = c - half, c + half
        vg_lo = np.minimum(vg_lo, P.vg_max)
        vg_hi = np.maximum(vg_hi, P.vg_min)
        vg_lo = np.minimum(vg_lo, vg_hi)
    radius = None
    if rng.random() < 0.5:
        radius = rng.uniform(0.0, 20.0, int(rng.integers(1, 50)))
    return k, x0, refs, starts, vg_lo, vg_hi, radius


@pytest.mark.parametrize('seed', range(40))
def test_walk_matches_brute_force_schedules_envelopes_radii(seed):
    k, x0, refs, starts, vg_lo, vg_hi, radius = _case(seed)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    res = _walk.walk(ld, x0[None], refs, starts, vg_lo=vg_lo, vg_hi=vg_hi, radius=radius,
                     extremes=True)
    n = int(res.steps[0])
    assert n >= starts[-1] and not res.capped[0]
    hi, lo = _brute(k, x0, refs, starts, n, vg_lo, vg_hi, radius, seed)
    # upper: exact at every walked step; lower: exact without radius, sound with one
    assert res.hi[0] == pytest.approx(hi.max(), abs=1e-9)
    assert int(res.hi_step[0]) == int(np.argmax(hi)) or hi[int(res.hi_step[0])] == \
        pytest.approx(hi.max(), abs=1e-9)
    if radius is None:
        assert res.lo[0] == pytest.approx(lo.min(), abs=1e-9)
    else:
        assert res.lo[0] <= lo.min() + 1e-9
    # the decision is sound: an admitted walk has margin >= EPS at every brute-force step,
    # far past the walk (4x its length, at least 600 steps)
    long_hi, long_lo = _brute(k, x0, refs, starts, max(4 * n, 600), vg_lo, vg_hi, radius, seed)
    if res.admitted[0]:
        assert long_hi.max() <= P.u_max - _walk.EPS + 1e-12
        assert long_lo.min() >= P.u_min + _walk.EPS - 1e-12
    elif res.why[0] == _walk.WHY_STEP:
        # rejected at a walked step: the brute force finds the step without margin
        assert (hi.max() > P.u_max - _walk.EPS - 1e-9) or (lo.min() < P.u_min + _walk.EPS + 1e-9)


def test_walk_cases_cover_both_decisions_and_all_features():
    got = []
    for seed in range(40):
        k, x0, refs, starts, vg_lo, vg_hi, radius = _case(seed)
        ld = _walk.loop_data(P, k, 'sampled', TS)
        res = _walk.walk(ld, x0[None], refs, starts, vg_lo=vg_lo, vg_hi=vg_hi, radius=radius)
        got.append((bool(res.admitted[0]), len(starts) > 1, vg_lo is not None, radius is not None))
    got = np.array(got)
    assert 5 <= got[:, 0].sum() <= 35, got[:, 0].sum()
    assert got[:, 1].sum() >= 10 and got[:, 2].sum() >= 10 and got[:, 3].sum() >= 10


def test_switch_moves_only_the_reference():
    """At a switch x is continuous: a schedule equals walking the second reference from the
    state the first one reaches (independent plant simulation of that state)."""
    k = SHIPPED
    a, b, s = np.array([1000.0, -100.0]), np.array([2500.0, -500.0]), 37
    disc = discretise(P, TS)
    x = np.zeros(2)
    for _ in range(s):
        x = plant_step(disc, x, control_input(P, x, a, 110.0 ** 2, k), 110.0 ** 2)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    two = _walk.walk(ld, np.zeros((1, 2)), np.array([a, b]), (0, s), extremes=True)
    first = _walk.walk(ld, np.zeros((1, 2)), a[None], extremes=True, max_steps=s)
    rest = _walk.walk(ld, x[None], b[None], extremes=True)
    hi1, _ = _brute(k, np.zeros(2), [a], [0], s)
    assert max(hi1.max(), rest.hi[0]) == pytest.approx(two.hi[0], abs=1e-9)
    assert first.steps[0] >= s or (first.why[0] != _walk.WHY_CAP and not first.capped[0])


def test_envelope_never_looser_than_the_box_and_box_equals_no_envelope():
    rng = np.random.default_rng(4)
    ld = _walk.loop_data(P, SHIPPED, 'sampled', TS)
    x_refs = np.column_stack([rng.uniform(0, 6000, 400), rng.uniform(-2000, 200, 400)])
    x0 = np.zeros_like(x_refs)
    box = _walk.walk(ld, x0, x_refs[:, None, :])
    full = _walk.walk(ld, x0, x_refs[:, None, :], vg_lo=np.full(30, P.vg_min),
                      vg_hi=np.full(30, P.vg_max))
    np.testing.assert_array_equal(box.admitted, full.admitted)
    band = _walk.walk(ld, x0, x_refs[:, None, :], vg_lo=np.full(60, 109.0),
                      vg_hi=np.full(60, 111.0))
    assert np.all(band.admitted >= box.admitted) and band.admitted.sum() > box.admitted.sum()
    noisy = _walk.walk(ld, x0, x_refs[:, None, :], radius=[30.0])
    assert np.all(noisy.admitted <= box.admitted) and noisy.admitted.sum() < box.admitted.sum()


@pytest.mark.parametrize('seed', range(6))
def test_fast_path_is_bit_identical_to_the_vector_walk(seed):
    rng = np.random.default_rng(100 + seed)
    k = _gain(rng)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    x_refs = np.column_stack([rng.uniform(0, 8000, 300), rng.uniform(-2500, 200, 300)])
    x0 = x_refs + rng.normal(0, 800, x_refs.shape) * rng.integers(0, 2, (300, 1))
    for extremes in (False, True):
        many = _walk.walk(ld, x0, x_refs[:, None, :], extremes=extremes)
        for i in range(0, 300, 7):
            one = _walk.walk_one(ld, *x0[i], *x_refs[i], extremes=extremes)
            assert one.admitted[0] == many.admitted[i] and one.why[0] == many.why[i]
            if extremes:
                assert one.hi[0] == many.hi[i] and one.lo[0] == many.lo[i]
                assert one.steps[0] == many.steps[i] and one.tail[0] == many.tail[i]


def test_walk_refuses_bad_arguments():
    ld = _walk.loop_data(P, SHIPPED, 'sampled', TS)
    x0 = np.zeros((1, 2))
    with pytest.raises(ValueError, match='starts'):
        _walk.walk(ld, x0, np.zeros((2, 2)), (0, 0))
    with pytest.raises(ValueError, match='starts'):
        _walk.walk(ld, x0, np.zeros((2, 2)), (1, 5))
    with pytest.raises(ValueError, match='both'):
        _walk.walk(ld, x0, np.zeros((1, 2)), vg_lo=[106.0])
    with pytest.raises(ValueError, match='<= vg_hi'):
        _walk.walk(ld, x0, np.zeros((1, 2)), vg_lo=[112.0], vg_hi=[108.0])
    with pytest.raises(ValueError, match='radius'):
        _walk.walk(ld, x0, np.zeros((1, 2)), radius=[-1.0])
    cont = _walk.loop_data(P, SHIPPED, 'continuous', TS)
    with pytest.raises(ValueError, match='continuous'):
        _walk.walk(cont, x0, np.zeros((1, 2)), radius=[1.0])


def test_closed_form_with_intervals_and_radius_against_a_dense_grid():
    """The one formula on per-step intervals and radii: upper exact, lower sound (and exact
    without a radius), against a dense V_G grid with the end points."""
    from inv_certificate._voltage import extremes, extremes_sq
    rng = np.random.default_rng(12)
    n = 300
    w = rng.uniform(-30000, 30000, (n, 2)) * rng.choice([0.01, 0.3, 1.0], (n, 1))
    a = rng.uniform(P.vg_min, P.vg_max, n)
    b = np.minimum(a + rng.uniform(0, 6, n), P.vg_max)
    r = rng.uniform(0, 200, n) * rng.integers(0, 2, n)
    vg = a[:, None] + (b - a)[:, None] * np.linspace(0, 1, 2001)[None, :]
    norm = np.hypot(w[:, 0, None] + vg ** 2, w[:, 1, None])
    ref_hi = ((norm + r[:, None]) / vg).max(axis=1)
    ref_lo = (np.maximum(norm - r[:, None], 0.0) / vg).min(axis=1)
    hi, at_hi, lo, _ = extremes(w[:, 0], w[:, 1], a ** 2, b ** 2, r)
    np.testing.assert_allclose(hi, ref_hi, atol=1e-9)
    assert np.all(lo <= ref_lo + 1e-9)
    at_lo_end = ~at_hi
    assert at_lo_end.sum() >= 20 and at_hi.sum() >= 20           # both end points occur
    h2, at2, l2, _ = extremes_sq(w[:, 0], w[:, 1], a ** 2, b ** 2)
    ref_lo0 = (norm / vg).min(axis=1)
    np.testing.assert_allclose(np.sqrt(h2), (norm / vg).max(axis=1), atol=1e-9)
    np.testing.assert_allclose(np.sqrt(l2), ref_lo0, atol=1e-6)
    assert np.all(np.sqrt(l2) <= ref_lo0 + 1e-9)

"""The dispatch against independent references: ``certify`` share by share, and an
exhaustive grid search of splits for small fleets (2 and 3 inverters)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from inv_certificate import certify
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet.dispatch import dispatch, split_total
from inv_fleet.fleet_model import TRANSFER_DIRECTIONS, DispatchError, FleetModel, Unit
from inv_fleet.margin_bound import margin_upper_bound

TS = DEFAULT_TS
GAINS = (DEFAULT_GAIN, (0.0, 0.0, 0.0, 0.0), (0.08, 0.06, -0.02, 0.16))


def _units(seed, n):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = PlantParams(r=float(rng.uniform(0.08, 0.25)), l=float(rng.uniform(0.003, 0.006)),
                        vg_min=float(rng.uniform(105.0, 106.5)),
                        vg_max=float(rng.uniform(113.5, 114.5)),
                        u_min=float(rng.uniform(103.5, 104.8)),
                        u_max=float(rng.uniform(115.2, 116.5)))
        k = GAINS[int(rng.integers(len(GAINS)))]
        if not is_stabilising(p, k, TS):
            k = DEFAULT_GAIN
        out.append(Unit(p, tuple(k), TS))
    return out


def _margin(u, x_ref, x0):
    c = certify(u.params, x_ref, x0, u.gain, ts=u.ts, mode='sampled')
    return min(c.margin_lower, c.margin_upper), c.admitted


@pytest.mark.parametrize('seed', range(6))
def test_search_objective_is_a_tight_lower_bound_of_certify(seed):
    rng = np.random.default_rng(100 + seed)
    units = _units(seed, 4)
    model = FleetModel(units)
    m = 60
    idx = rng.integers(0, 4, m)
    x_ref = np.column_stack([rng.uniform(-500, 3500, m), rng.uniform(-900, 400, m)])
    x0 = np.column_stack([rng.uniform(-200, 3000, m), rng.uniform(-600, 300, m)])
    lb = model.margins(idx, x_ref, x0)
    ref = np.array([_margin(units[i], x_ref[j], x0[j])[0] for j, i in enumerate(idx)])
    assert np.all(lb <= ref + 1e-9), np.max(lb - ref)
    assert np.all(lb >= ref - 2e-3), np.min(lb - ref)
    # a positive bound means certify admits (the search never proposes an uncertified share)
    for j, i in enumerate(idx):
        if lb[j] > 1e-6:
            assert _margin(units[i], x_ref[j], x0[j])[1]


@pytest.mark.parametrize('seed, n', [(0, 1), (1, 2), (2, 3), (3, 5), (4, 8)])
def test_every_share_is_certified_from_its_own_state(seed, n):
    rng = np.random.default_rng(seed)
    units = _units(10 + seed, n)
    model = FleetModel(units)
    x0s = np.column_stack([rng.uniform(0, 1500, n), rng.uniform(-200, 100, n)])
    total = np.array([900.0 * n, -80.0 * n])
    d = dispatch(model, x0s, total, bound=True)
    assert d.achievable, d.reason
    np.testing.assert_allclose(d.shares.sum(axis=0), total, atol=1e-6)
    margins = []
    for u, s, x0, c in zip(units, d.shares, x0s, d.certificates):
        m, ok = _margin(u, s, x0)
        assert ok
        assert c.admitted and np.allclose(c.x0, x0) and np.allclose(c.x_ref, s)
        margins.append(m)
    assert math.isclose(d.min_margin, min(margins), abs_tol=1e-12)
    assert d.bound is not None and d.bound >= d.min_margin - 1e-6
    assert d.gap == pytest.approx(d.bound - d.min_margin)


def _grid_best_2(units, x0s, total, half=(1600.0, 900.0), n=41):
    """Exhaustive grid over inverter 0's share; inverter 1 takes the rest."""
    ps = np.linspace(total[0] / 2 - half[0], total[0] / 2 + half[0], n)
    qs = np.linspace(total[1] / 2 - half[1], total[1] / 2 + half[1], n)
    best = -np.inf
    for p, q in itertools.product(ps, qs):
        a = np.array([p, q])
        m0, _ = _margin(units[0], a, x0s[0])
        if m0 <= best:
            continue
        m1, _ = _margin(units[1], total - a, x0s[1])
        best = max(best, min(m0, m1))
    return best


@pytest.mark.parametrize('seed, total', [(20, (2000.0, -100.0)), (21, (3500.0, 0.0)),
                                         (22, (1200.0, -500.0)), (23, (4000.0, 150.0))])
def test_two_inverters_against_an_exhaustive_grid(seed, total):
    rng = np.random.default_rng(seed)
    units = _units(seed, 2)
    model = FleetModel(units)
    x0s = np.column_stack([rng.uniform(0, 1500, 2), rng.uniform(-200, 100, 2)])
    total = np.array(total)
    grid = _grid_best_2(units, x0s, total)
    sp = split_total(model, x0s, total)
    found = min(_margin(u, s, x0)[0] for u, s, x0 in zip(units, sp.shares, x0s))
    bound, status = margin_upper_bound(model, x0s, total)
    assert status == 'optimal'
    # the grid never beats the bound, and the search is at least as good as the grid
    assert grid <= bound + 1e-6
    assert found >= grid - 1e-3, (found, grid)
    assert found <= bound + 1e-6


def test_three_inverters_against_an_exhaustive_grid():
    rng = np.random.default_rng(7)
    units = _units(7, 3)
    model = FleetModel(units)
    x0s = np.column_stack([rng.uniform(0, 1000, 3), rng.uniform(-100, 100, 3)])
    total = np.array([3000.0, -200.0])
    ax_p = np.linspace(0.0, 2000.0, 9)
    ax_q = np.linspace(-600.0, 300.0, 9)
    pts = np.array(list(itertools.product(ax_p, ax_q)))
    m0 = np.array([_margin(units[0], a, x0s[0])[0] for a in pts])
    m1 = np.array([_margin(units[1], a, x0s[1])[0] for a in pts])
    best = -np.inf
    for i, a in enumerate(pts):
        for j, b in enumerate(pts):
            lo = min(m0[i], m1[j])
            if lo <= best:
                continue
            best = max(best, min(lo, _margin(units[2], total - a - b, x0s[2])[0]))
    sp = split_total(model, x0s, total)
    found = min(_margin(u, s, x0)[0] for u, s, x0 in zip(units, sp.shares, x0s))
    bound, _ = margin_upper_bound(model, x0s, total)
    assert best <= bound + 1e-6
    assert found >= best - 1e-3, (found, best)


@pytest.mark.parametrize('seed, total', [(30, (25000.0, 0.0)), (31, (0.0, -6000.0)),
                                         (32, (9000.0, 1500.0))])
def test_unachievable_total_is_the_largest_certified_on_the_segment(seed, total):
    rng = np.random.default_rng(seed)
    units = _units(seed, 2)
    model = FleetModel(units)
    x0s = np.column_stack([rng.uniform(0, 800, 2), rng.uniform(-100, 50, 2)])
    total = np.array(total)
    d = dispatch(model, x0s, total, bisect_steps=10)
    assert not d.achievable and 0.0 <= d.alpha < 1.0
    cur = x0s.sum(axis=0)
    np.testing.assert_allclose(d.current, cur)
    np.testing.assert_allclose(d.total, cur + d.alpha * (total - cur), atol=1e-6)
    for u, s, x0 in zip(units, d.shares, x0s):
        assert _margin(u, s, x0)[1]
    # independent: the exhaustive grid finds no certified split of the request itself
    assert _grid_best_2(units, x0s, total, half=(6000.0, 3000.0), n=31) <= 0.0
    # and a little further on the segment than reported, neither does it (to the grid)
    beyond = cur + min(1.0, d.alpha + 0.05) * (total - cur)
    assert _grid_best_2(units, x0s, beyond, half=(3000.0, 1500.0), n=31) <= d.min_margin + 0.05
    assert d.binding and all(0 <= i < 2 for i in d.binding)
    assert 'not achievable' in d.reason


def test_request_bound_proves_a_far_total_infeasible():
    units = _units(40, 3)
    model = FleetModel(units)
    d = dispatch(model, np.zeros((3, 2)), [60000.0, 0.0])
    assert not d.achievable
    assert d.request_bound is not None and d.request_bound < 0
    assert 'proves' in d.reason


@pytest.mark.parametrize('x0s, total', [
    (np.zeros((2, 2)), [float('nan'), 0.0]),
    (np.zeros((3, 2)), [0.0, 0.0]),
    (np.full((2, 2), np.inf), [0.0, 0.0]),
    (np.zeros((2, 2)), [1.0, 2.0, 3.0]),
])
def test_bad_input_is_a_dispatch_error(x0s, total):
    model = FleetModel(_units(50, 2))
    with pytest.raises(DispatchError):
        dispatch(model, x0s, total)


def test_unstable_gain_is_refused():
    with pytest.raises(DispatchError, match='stabilise'):
        FleetModel([Unit(PlantParams(), (-1.0, 0.0, 0.0, -1.0), TS)])


@pytest.mark.parametrize('seed', range(4))
def test_transfer_margins_are_tight_lower_bounds_of_certify(seed):
    """The search's fast evaluation of pairwise transfers (the per-fleet direction
    response) against ``certify`` of every moved share, receiver and givers."""
    rng = np.random.default_rng(200 + seed)
    n = 4
    units = _units(60 + seed, n)
    model = FleetModel(units)
    x = np.column_stack([rng.uniform(0, 2500, n), rng.uniform(-500, 300, n)])
    x0s = np.column_stack([rng.uniform(0, 2500, n), rng.uniform(-500, 300, n)])
    i = int(rng.integers(n))
    rho = float(rng.uniform(20.0, 900.0))
    mi, mg = model.transfer_margins(x, x0s, i, rho)
    assert mi.shape == (len(TRANSFER_DIRECTIONS),) and mg.shape == (n, len(TRANSFER_DIRECTIONS))
    for d, direction in enumerate(TRANSFER_DIRECTIONS):
        rows = [(i, x[i] + rho * direction, mi[d])]
        rows += [(j, x[j] - rho * direction, mg[j, d]) for j in range(n) if j != i]
        for j, share, lb in rows:
            ref, ok = _margin(units[j], share, x0s[j])
            assert lb <= ref + 1e-9, (j, d, lb, ref)
            assert lb >= ref - 2e-3, (j, d, lb, ref)
            if lb > 1e-6:
                assert ok


def test_with_bound_is_the_bound_of_the_split_found():
    units = _units(70, 3)
    model = FleetModel(units)
    x0s = np.array([[300.0, 0.0], [800.0, -50.0], [100.0, 20.0]])
    d = dispatch(model, x0s, [2400.0, -90.0], bound=False)
    assert d.bound is None and d.bound_status == 'not computed'
    b = dispatch(model, x0s, [2400.0, -90.0], bound=True)
    bnd, status = margin_upper_bound(model, x0s, d.total)
    from inv_fleet.dispatch import with_bound
    w = with_bound(model, x0s, d)
    assert w.bound == pytest.approx(bnd) and w.bound_status == status == 'optimal'
    assert w.bound == pytest.approx(b.bound) and w.reason == b.reason
    assert 'gap' in w.reason and w.bound_time_s > 0.0


def _walk_plan(unit, segments, x0, steps_after=300):
    """Worst-case U (V) at every step of a plan, walked here step by step: the sampled
    loop x_{k+1} = v + M (x_k - v) (inv_core's matrix) and the closed form over V_G."""
    from inv_core import as_gain, closed_loop_matrix, feedforward_offset
    from inv_certificate._voltage import extremes
    p = unit.params
    k = as_gain(unit.gain)
    m = closed_loop_matrix(p, k, unit.ts)
    ff = feedforward_offset(p, np.eye(2))
    x = np.asarray(x0, dtype=float)
    lo, hi = np.inf, -np.inf
    end = segments[-1][0] + steps_after
    seg = 0
    for step in range(end):
        while seg + 1 < len(segments) and segments[seg + 1][0] <= step:
            seg += 1
        v = np.asarray(segments[seg][1], dtype=float)
        w = v @ ff - k @ (x - v)
        u_hi, _, u_lo, _ = extremes(w[0], w[1], p.d_min, p.d_max)
        lo, hi = min(lo, float(u_lo)), max(hi, float(u_hi))
        x = v + m @ (x - v)
    return lo, hi


def test_plans_for_shares_one_step_cannot_reach():
    units = _units(40, 3)
    model = FleetModel(units)
    x0s = np.zeros((3, 2))
    total = np.array([5600.0, 0.0])
    assert not dispatch(model, x0s, total, bound=False).achievable
    d = dispatch(model, x0s, total, bound=False, plan=True)
    assert d.achievable, d.reason
    np.testing.assert_allclose(d.shares.sum(axis=0), total, atol=1e-6)
    assert len(d.plan_status) == 3 and 'planned' in d.plan_status
    for u, s, x0, st, pl in zip(units, d.shares, x0s, d.plan_status, d.plans):
        one, ok = _margin(u, s, x0)
        assert certify(u.params, s, s, u.gain, ts=u.ts, mode='sampled').admitted
        if st == 'direct':
            assert ok and pl is None
            continue
        assert not ok and pl.status == 'planned' and pl.admitted
        assert tuple(pl.segments[-1][1]) == pytest.approx(tuple(s))
        assert pl.duration_steps == pl.segments[-1][0] > 0
        # the plan walked here keeps U within the limits at every step (and the tail:
        # the last reference is held, certified above)
        lo, hi = _walk_plan(u, pl.segments, x0)
        assert lo >= u.params.u_min - 1e-9 and hi <= u.params.u_max + 1e-9, (lo, hi)


def test_plans_do_not_reach_a_total_no_share_can_hold():
    units = _units(40, 3)
    model = FleetModel(units)
    d = dispatch(model, np.zeros((3, 2)), [9000.0, 0.0], bound=False, plan=True)
    assert not d.achievable and d.alpha < 1.0
    assert 'with plans: no split found' in d.reason
    for u, s in zip(units, d.shares):        # the fallback: the one-step answer
        assert _margin(u, s, np.zeros(2))[1]

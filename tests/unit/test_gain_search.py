"""Gain search (S(K), Monte Carlo, DE, Pareto front) and the MPC baseline."""

import math

import numpy as np
import pytest

from inv_core import PlantParams, damping_ratio, discretise, plant_step
from inv_certificate.certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_analysis.gain_search import (loop_performance, make_score, monte_carlo, optimise,
                                       pareto_front, settling_time)
from inv_analysis.mpc_baseline import (MpcAchievability, mpc_region, ring_bounds,
                                        simulate_mpc, steady_ring_mask)

PARAMS = PlantParams()
PAPER_K_NEGATED = np.array([[0.08, 0.06], [-0.02, 0.16]])


@pytest.fixture(scope='module')
def coarse_domain():
    dom = paper_domain()
    keep = np.isclose(np.mod(dom[:, 0], 400.0), 0.0) & np.isclose(np.mod(dom[:, 1] + 2500, 200), 0)
    return dom[keep]


@pytest.mark.parametrize('gain', [np.zeros((2, 2)), PAPER_K_NEGATED, [[0.0288, 0.0937],
                                                                      [0.0978, 0.3207]]])
def test_score_agrees_with_achievable_mask(coarse_domain, gain):
    score = make_score(PARAMS, coarse_domain, (0.0, 0.0))
    mask = achievable_mask(PARAMS, coarse_domain, np.zeros(2), np.asarray(gain, float))
    assert score(gain) == pytest.approx(mask.mean(), abs=1e-15)


def test_score_of_non_stabilising_gain_is_zero(coarse_domain):
    score = make_score(PARAMS, coarse_domain)
    assert score(-PAPER_K_NEGATED) == 0.0        # the paper's K as printed


def test_feedforward_only_equals_steady_fraction():
    # K = 0: the offset never moves, so the sampled test is the steady test (cases.json).
    score = make_score(PARAMS, paper_domain())
    assert score(np.zeros((2, 2))) == pytest.approx(0.185751, abs=1e-6)


def test_settling_time_of_k0_is_analytic():
    # K = 0: M = e^{A ts} = e^{-R/L ts} * rotation, normal, ||M^k|| = e^{-R/L k ts}.
    a = PARAMS.r / PARAMS.l
    expected = math.ceil(math.log(50.0) / (a * 1e-3)) * 1e-3
    assert settling_time(PARAMS, np.zeros((2, 2))) == pytest.approx(expected, abs=1e-12)
    perf = loop_performance(PARAMS, np.zeros((2, 2)))
    assert perf.stable
    assert perf.damping_ratio == pytest.approx(damping_ratio(PARAMS, np.zeros((2, 2))), rel=1e-9)


def test_unstable_gain_performance():
    perf = loop_performance(PARAMS, -PAPER_K_NEGATED)
    assert not perf.stable and math.isinf(perf.settling_time_s)


def test_monte_carlo_is_seeded_and_includes_zero(coarse_domain):
    score = make_score(PARAMS, coarse_domain)
    a = monte_carlo(score, PARAMS, n_samples=15, radius=0.2, seed=3, progress=False)
    b = monte_carlo(score, PARAMS, n_samples=15, radius=0.2, seed=3, progress=False)
    np.testing.assert_array_equal(a.gains, b.gains)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert np.all(a.gains[0] == 0.0)
    assert np.all(np.abs(a.gains) <= 0.2)
    assert a.best_score == pytest.approx(score(np.zeros((2, 2))))


def test_seeded_short_de_run_is_at_least_as_good_as_given_gain(coarse_domain):
    score = make_score(PARAMS, coarse_domain)
    given = PAPER_K_NEGATED                     # settles in 54 ms
    cap = 0.06
    assert loop_performance(PARAMS, given).settling_time_s <= cap
    run = optimise(score, PARAMS, settling_max=cap, x0=given, seed=1, maxiter=3, popsize=4,
                   progress=False)
    assert run.best_score >= score(given)
    assert loop_performance(PARAMS, run.best_gain).settling_time_s <= cap
    again = optimise(score, PARAMS, settling_max=cap, x0=given, seed=1, maxiter=3, popsize=4,
                     progress=False)
    np.testing.assert_array_equal(run.best_gain, again.best_gain)


@pytest.mark.parametrize('scores,times,front', [
    ([0.1, 0.2, 0.15, 0.2], [0.05, 0.1, 0.2, 0.08], [0, 3]),
    ([0.3, 0.1], [0.01, 0.02], [0]),
    ([0.1, 0.2, 0.3], [0.01, 0.02, float('inf')], [0, 1]),
])
def test_pareto_front_table(scores, times, front):
    assert pareto_front(scores, times).tolist() == front


# --------------------------------------------------------------------------- MPC baseline

def test_ring_bounds_are_the_papers():
    r_in, r_out = ring_bounds(PARAMS)
    assert r_in == pytest.approx(104.5 * 114.4)
    assert r_out == pytest.approx(115.5 * 105.6)


@pytest.mark.parametrize('x_ref,vg,expected', [
    ((0.0, 0.0), 110.0, True),        # |u_ss| = 12100 V^2, inside [11954.8, 12196.8]
    ((0.0, 0.0), 105.6, False),       # 11151.36 < 11954.8
    ((0.0, 0.0), 114.4, False),       # 13087.36 > 12196.8
    ((0.0, 0.0), None, False),        # not for every V_G
    ((900.0, 100.0), 110.0, False),   # |u_ss| = 12278 V^2
])
def test_steady_ring_table(x_ref, vg, expected):
    assert bool(steady_ring_mask(PARAMS, [x_ref], vg)[0]) is expected


def test_ring_for_every_vg_is_empty_on_the_paper_domain():
    assert not steady_ring_mask(PARAMS, paper_domain(), None).any()


@pytest.fixture(scope='module')
def mpc():
    return MpcAchievability(PARAMS, horizon=20)


@pytest.mark.parametrize('x_ref,achievable,word', [
    ((0.0, 0.0), True, 'feasible'),
    ((3000.0, -611.0), True, 'feasible'),
    ((900.0, 100.0), False, 'above'),
    ((2000.0, -600.0), False, 'below'),
])
def test_mpc_test_cases(mpc, x_ref, achievable, word):
    res = mpc.test(x_ref, (0.0, 0.0), 110.0)
    assert res.achievable is achievable
    assert word in res.reason
    if achievable:
        r_in, r_out = ring_bounds(PARAMS)
        n = np.hypot(res.u[:, 0], res.u[:, 1])
        assert np.all(n >= r_in * (1 - 1e-6)) and np.all(n <= r_out * (1 + 1e-6))
        # The plan obeys the exact ZOH plant and ends at x_ref.
        disc = discretise(PARAMS, 1e-3)
        x = np.zeros(2)
        for u in res.u:
            x = plant_step(disc, x, u, 110.0 ** 2)
        np.testing.assert_allclose(x, x_ref, atol=1e-3)


def test_mpc_empty_ring_rejects():
    p = PlantParams(u_min=110.0, u_max=111.0)   # 110 * 114.4 > 111 * 105.6
    res = MpcAchievability(p, horizon=5).test((0.0, 0.0), (0.0, 0.0), 110.0)
    assert not res.achievable and 'empty' in res.reason


def test_mpc_region_matches_single_tests(mpc):
    pts = np.array([[0.0, 0.0], [3000.0, -611.0], [900.0, 100.0], [2000.0, -600.0]])
    reg = mpc_region(PARAMS, pts, (0.0, 0.0), vg=110.0, horizon=20)
    assert reg.mask.tolist() == [True, True, False, False]
    full = mpc_region(PARAMS, pts, (0.0, 0.0), vg=110.0, horizon=20, prefilter=False)
    assert full.mask.tolist() == reg.mask.tolist() and full.n_solved == 4


def test_closed_loop_mpc_tracks_within_ring():
    x, u, feasible, _ = simulate_mpc(PARAMS, (3000.0, -611.0), (0.0, 0.0), np.full(40, 110.0))
    assert feasible
    np.testing.assert_allclose(x[-1], [3000.0, -611.0], atol=1e-2)
    r_in, r_out = ring_bounds(PARAMS)
    n = np.hypot(u[:, 0], u[:, 1])
    assert np.all(n >= r_in * (1 - 1e-6)) and np.all(n <= r_out * (1 + 1e-6))

"""The certificate against simulation with inv_core's plant (admitted => no violation)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from inv_certificate.certificate import certify
from inv_core import (PlantParams, closed_loop_matrix, control_input, discretise,
                      inverter_voltage, is_stabilising, plant_step)

P = PlantParams()
TOL = 1e-9


def _random_cases(rng, n, want_admitted):
    """(x_ref, x0, K, certificate) for random stabilising gains and setpoints."""
    out = []
    while len(out) < n:
        k = rng.uniform(-0.05, 0.2, (2, 2))
        if not is_stabilising(P, k, ts=1e-3):
            continue
        x_ref = np.array([rng.uniform(0, 8000), rng.uniform(-2500, 200)])
        x0 = x_ref + rng.normal(0, rng.choice([50.0, 400.0, 2000.0]), 2)
        c = certify(P, x_ref, x0, k)
        if c.admitted is want_admitted and (want_admitted or c.witness.u != 0.0):
            if not want_admitted and not (c.witness.u > P.u_max or c.witness.u < P.u_min):
                continue
            out.append((x_ref, x0, k, c))
    return out


def _simulate(x_ref, x0, k, vg_policy, steps, rng):
    """U at every step of the ZOH loop, V_G chosen per step by the policy."""
    disc = discretise(P, 1e-3)
    x = np.array(x0, dtype=float)
    us = np.empty(steps)
    for j in range(steps):
        vg = vg_policy(j, x, rng)
        u = control_input(P, x, x_ref, vg ** 2, k)
        us[j] = inverter_voltage(u, vg)
        x = plant_step(disc, x, u, vg ** 2)
    return us


def _worst_policy(x_ref, k, side):
    """The per-step worst V_G: argmax (side='hi') / argmin over a dense V_G grid."""
    grid = np.linspace(P.vg_min, P.vg_max, 401)

    def policy(j, x, rng):
        u = control_input(P, np.broadcast_to(x, (grid.size, 2)), x_ref, grid ** 2, k)
        v = inverter_voltage(u, grid)
        return grid[np.argmax(v) if side == 'hi' else np.argmin(v)]
    return policy


POLICIES = {
    'random': lambda j, x, rng: rng.uniform(P.vg_min, P.vg_max),
    'bang_bang': lambda j, x, rng: P.vg_max if (j // 3) % 2 == 0 else P.vg_min,
    'random_bang': lambda j, x, rng: P.vg_max if rng.random() < 0.5 else P.vg_min,
}


def test_admitted_cases_never_violate_under_adversarial_grid_voltage():
    rng = np.random.default_rng(2024)
    cases = _random_cases(rng, 6, True)
    for x_ref, x0, k, c in cases:
        steps = min(c.horizon_steps, 400) + 20
        runs = [_simulate(x_ref, x0, k, pol, steps, rng) for pol in POLICIES.values()]
        runs.append(_simulate(x_ref, x0, k, _worst_policy(x_ref, k, 'hi'), steps, rng))
        runs.append(_simulate(x_ref, x0, k, _worst_policy(x_ref, k, 'lo'), steps, rng))
        allu = np.concatenate(runs)
        assert allu.max() <= P.u_max + TOL and allu.min() >= P.u_min - TOL
        # and the certificate's extremes bound every simulated value (tight for the worst case)
        assert allu.max() <= c.u_max_worst + 1e-6 and allu.min() >= c.u_min_worst - 1e-6
        assert runs[-2].max() == pytest.approx(c.u_max_worst, abs=1e-3) or c.binding.step is None


def test_rejected_cases_reproduce_the_witness():
    rng = np.random.default_rng(77)
    for x_ref, x0, k, c in _random_cases(rng, 8, False):
        w = c.witness
        us = _simulate(x_ref, x0, k, lambda j, x, r: w.vg, w.step + 1, rng)
        assert us[w.step] == pytest.approx(w.u, abs=1e-8)
        if w.limit == 'upper':
            assert us[w.step] > P.u_max
        else:
            assert us[w.step] < P.u_min


def test_slow_gain_needs_long_horizon_and_matches_brute_force():
    # B K cancels the rotation and nearly all the damping: A - B K = -1.0 I (1/s), so the
    # sampled loop decays by ~0.999 per step and the extreme comes late (step ~1800)
    k = np.array([[-0.0773, -P.omega / 375.0], [P.omega / 375.0, -0.0773]])
    disc = discretise(P, 1e-3)
    assert 0.998 < np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(P, k, 1e-3)))) < 1.0
    x_ref, x0 = np.array([500.0, 0.0]), np.array([0.0, 0.0])
    c = certify(P, x_ref, x0, k)
    assert c.horizon_steps > 2000 and c.binding.step > 1000
    # brute force: 50 000 steps of inv_core's plant, worst V_G per step (closed form in d
    # is checked separately; here the dense grid of end points and d* is enumerated)
    n = 50_000
    x = x0.copy()
    hi, lo = -np.inf, np.inf
    grid = np.linspace(P.vg_min, P.vg_max, 9)
    for _ in range(n):
        u0 = control_input(P, x, x_ref, 0.0, k)          # offset w = u - [d, 0]
        d_star = np.clip(np.hypot(*u0), P.d_min, P.d_max)
        vgs = np.concatenate([grid, [np.sqrt(d_star)]])
        v = inverter_voltage(u0 + np.column_stack([vgs ** 2, np.zeros_like(vgs)]), vgs)
        hi, lo = max(hi, v.max()), min(lo, v.min())
        x = plant_step(disc, x, u0 + [P.d_max, 0.0], P.d_max)
    assert c.u_max_worst == pytest.approx(hi, abs=1e-6)
    assert c.u_min_worst == pytest.approx(lo, abs=1e-6)
    assert c.admitted is bool(P.u_min <= lo and hi <= P.u_max)


def test_continuous_bounds_contain_fine_simulation():
    rng = np.random.default_rng(9)
    k = np.array([[0.08, 0.06], [-0.02, 0.16]])
    acl = closed_loop_matrix(P, k)
    dt = 2e-6
    step = expm(acl * dt)
    for x_ref, x0 in [([500.0, 0.0], [0.0, 0.0]), ([3000.0, -611.0], [2940.0, -598.78]),
                      ([2500.0, -500.0], [2000.0, 0.0])]:
        c = certify(P, x_ref, x0, k, mode='continuous')
        x_ref = np.asarray(x_ref)
        e = np.asarray(x0) - x_ref
        es = np.empty((20000, 2))
        for j in range(es.shape[0]):             # 40 ms of the continuous loop
            es[j] = e
            e = step @ e
        for vg in (P.vg_min, P.vg_max, rng.uniform(P.vg_min, P.vg_max)):
            u = control_input(P, es + x_ref, x_ref, vg ** 2, k)
            v = inverter_voltage(u, vg)
            assert v.max() <= c.u_max_worst + 1e-9 and v.min() >= c.u_min_worst - 1e-9
        if c.admitted:
            assert c.witness is None
        # sampled and continuous extremes are close but not equal (ZOH vs continuous)
        s = certify(P, x_ref, x0, k)
        assert abs(s.u_max_worst - c.u_max_worst) < 0.5

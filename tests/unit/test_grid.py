"""Simulator grid profiles honour their rate bound; adversarial, fault and sensor noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_core import PlantParams
from inv_sim.grid import (PROFILES, GridProfile, GridProfileConfig, MeasurementNoise,
                          validate_profile, worst_grid_voltage)
from inv_sim.simulator import Simulator

P = PlantParams()
TS = 1e-3


def _series(cfg, n=5000):
    g = GridProfile(cfg, P.vg_min, P.vg_max, TS)
    return np.array([g(k) for k in range(n)])


def test_the_default_random_walk_breaks_100_v_per_s_without_a_rate_and_honours_it_with_one():
    free = _series(GridProfileConfig(kind='random_walk', sigma=0.05, seed=3))
    broke = np.mean(np.abs(np.diff(free)) > 100.0 * TS)
    assert 0.02 < broke < 0.08                      # ~5 % of steps (issue 12)
    bound = _series(GridProfileConfig(kind='random_walk', sigma=0.05, seed=3, rate=100.0))
    assert np.max(np.abs(np.diff(bound))) <= 100.0 * TS + 1e-12
    assert np.all((bound >= P.vg_min) & (bound <= P.vg_max))
    # the demo's sigma (0.4 V per step) too, at a slow rate
    slow = _series(GridProfileConfig(kind='random_walk', sigma=0.4, seed=7, rate=10.0))
    assert np.max(np.abs(np.diff(slow))) <= 10.0 * TS + 1e-12
    assert np.ptp(slow) > 1.0                       # it still moves


@pytest.mark.parametrize('kind', [k for k in PROFILES if k not in ('fault', 'adversarial')])
@pytest.mark.parametrize('rate', [1.0, 50.0, 200.0])
def test_every_profile_honours_its_rate(kind, rate):
    cfg = GridProfileConfig(kind=kind, vg=108.0, vg2=113.0, at_step=100, end_step=130,
                            amplitude=4.0, frequency=50.0, sigma=0.3, period=20, rate=rate)
    v = _series(cfg, 2000)
    assert np.max(np.abs(np.diff(v))) <= rate * TS + 1e-12   # V_G rounding
    assert v[0] == (P.vg_max if kind == 'bang_bang' else 108.0)


def test_rate_limited_profile_still_reaches_its_target():
    v = _series(GridProfileConfig(kind='step', vg=108.0, vg2=113.0, at_step=10, rate=100.0), 200)
    assert v[9] == 108.0 and abs(v[10] - 108.1) < 1e-12
    assert v[-1] == 113.0


def test_fault_is_a_step_that_breaks_any_finite_rate():
    v = _series(GridProfileConfig(kind='fault', vg=110.0, vg2=114.0, at_step=50, rate=1.0), 100)
    assert v[49] == 110.0 and v[50] == 114.0 and v[99] == 114.0


def _brute_worst(w, u_min=P.u_min, u_max=P.u_max):
    vgs = np.linspace(P.vg_min, P.vg_max, 20001)
    u = np.hypot(w[0] + vgs ** 2, w[1]) / vgs
    m = np.minimum(u_max - u, u - u_min)
    return vgs[np.argmin(m)], float(np.min(m))


@pytest.mark.parametrize('seed', range(20))
def test_worst_grid_voltage_has_the_smallest_margin(seed):
    rng = np.random.default_rng(seed)
    w = np.array([rng.uniform(-800, 800), rng.uniform(-2500, 2500)])
    vg = worst_grid_voltage(w, P.vg_min, P.vg_max, P.u_min, P.u_max)
    u = math.hypot(w[0] + vg * vg, w[1]) / vg
    _, m_ref = _brute_worst(w)
    assert min(P.u_max - u, u - P.u_min) <= m_ref + 1e-9


def test_adversarial_moves_at_the_full_rate_toward_the_worst_voltage():
    cfg = GridProfileConfig(kind='adversarial', vg=110.0, rate=100.0)
    g = GridProfile(cfg, P.vg_min, P.vg_max, TS)
    g.limits = (P.u_min, P.u_max)
    w = (300.0, 0.0)                     # U ~ V_G + w1 / V_G: the top end is worst (upper)
    target = worst_grid_voltage(w, P.vg_min, P.vg_max, P.u_min, P.u_max)
    assert target == P.vg_max == _brute_worst(np.array(w))[0]
    vals = [g(0)]
    for k in range(1, 60):
        g.observe_offset(*w)
        vals.append(g(k))
    d = np.diff(vals)
    assert np.allclose(d[:40], 0.1, atol=1e-12)  # 100 V/s up, every step
    assert vals[-1] == P.vg_max
    # a huge offset: U's minimum is inside, the bottom end is worst for the lower limit
    w2 = (-14000.0, 0.0)
    t2 = worst_grid_voltage(w2, P.vg_min, P.vg_max, P.u_min, P.u_max)
    ref, _ = _brute_worst(np.array(w2))
    assert abs(t2 - ref) < 1e-3 or t2 in (P.vg_min, P.vg_max)
    for k in range(60, 200):
        g.observe_offset(*w2)
        vals.append(g(k))
    assert np.max(np.abs(np.diff(vals))) <= 0.1 + 1e-12
    assert abs(vals[-1] - t2) < 1e-9


def test_repeated_step_returns_the_same_value():
    g = GridProfile(GridProfileConfig(kind='sine', amplitude=4.0, frequency=50.0, rate=10.0),
                    P.vg_min, P.vg_max, TS)
    a = [g(k) for k in range(5)]
    assert g(4) == a[4]


def test_rate_is_validated():
    assert any('grid.rate' in e for e in validate_profile(GridProfileConfig(rate=-1.0), P.vg_min,
                                                          P.vg_max))
    assert any('grid.rate' in e for e in validate_profile(GridProfileConfig(rate=float('nan')),
                                                          P.vg_min, P.vg_max))
    assert validate_profile(GridProfileConfig(rate=math.inf), P.vg_min, P.vg_max) == []


def test_measurement_noise_is_bounded_seeded_and_per_step():
    n = MeasurementNoise(5.0, 3.0, 0.2, seed=4)
    vals = np.array([n(k) for k in range(2000)])
    assert np.all(np.abs(vals) <= [5.0, 3.0, 0.2])
    assert np.max(np.abs(vals), axis=0).tolist() > [4.5, 2.7, 0.18]
    assert n(17) == n(17) == MeasurementNoise(5.0, 3.0, 0.2, seed=4)(17)
    assert n(17) != MeasurementNoise(5.0, 3.0, 0.2, seed=5)(17)
    adv = MeasurementNoise(5.0, 3.0, 0.2, adversarial=True)
    assert adv(0) == (5.0, -3.0, 0.2) and adv(1) == (-5.0, 3.0, 0.2)
    assert MeasurementNoise()(3) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match='noise.vg'):
        MeasurementNoise(0.0, 0.0, -1.0)


def test_simulator_noise_is_in_the_measurement_not_in_the_plant():
    cfg = GridProfileConfig(kind='constant', vg=110.0)
    clean = Simulator(P, TS, (100.0, 0.0), cfg)
    noisy = Simulator(P, TS, (100.0, 0.0), cfg, noise=MeasurementNoise(5.0, 5.0, 0.1, seed=1))
    for _ in range(20):
        mc, mn = clean.measurement(), noisy.measurement()
        assert abs(mn.p - mc.p) <= 5.0 and abs(mn.q - mc.q) <= 5.0 and abs(mn.vg - 110.0) <= 0.1
        assert (mn.p, mn.q, mn.vg) != (mc.p, mc.q, mc.vg)
        assert math.isclose(math.hypot(mn.v_alpha, mn.v_beta), mn.vg)
        clean.apply(12000.0, 50.0)
        noisy.apply(12000.0, 50.0)
        assert (noisy.p, noisy.q) == (clean.p, clean.q)


def test_adversarial_grid_inside_the_envelope_never_breaks_an_admitted_certificate():
    """The simulator's adversarial profile (V_G at the full rate toward the worst V_G for the
    applied command) cannot make an envelope certificate wrong; the box-rejected points it
    admits are the envelope's gain, and the adversary does push U to within 0.1 V of the
    worst case (it is a real adversary)."""
    from inv_certificate import GridEnvelope, achievable_mask, certify
    from inv_certificate.domain import paper_domain
    from inv_core import ControlLaw
    k = (0.0288, 0.0937, 0.0978, 0.3207)
    env = GridEnvelope(110.0, 100.0, 0)
    pts = paper_domain()
    adm = achievable_mask(P, pts, (0.0, 0.0), k, envelope=env)
    box = achievable_mask(P, pts, (0.0, 0.0), k)
    rng = np.random.default_rng(1)
    gained = np.flatnonzero(adm & ~box)
    assert gained.size > 100
    law = ControlLaw(P, k)
    closest = np.inf
    for i in rng.choice(gained, 25, replace=False):
        cert = certify(P, pts[i], (0.0, 0.0), k, envelope=env)
        sim = Simulator(P, TS, (0.0, 0.0), GridProfileConfig(kind='adversarial', vg=110.0,
                                                              rate=100.0))
        for _ in range(200):
            m = sim.measurement()
            u_p, u_q = law(m.p, m.q, pts[i][0], pts[i][1], m.vg * m.vg)
            t = sim.apply(u_p, u_q)
            assert not t.violation
            assert cert.u_min_worst - 1e-9 <= t.u_mag <= cert.u_max_worst + 1e-9
            closest = min(closest, cert.u_max_worst - t.u_mag, t.u_mag - cert.u_min_worst)
    assert closest < 0.1

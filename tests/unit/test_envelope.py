"""Grid envelopes and sensor noise (inv_certificate.envelope) against independent references.

References use only inv_core's law (``control_input``) and plant (``discretise`` +
``plant_step``), in plain loops:

* decisions with an envelope (zero noise): the trajectory of the noise-free loop for a long
  horizon, and at every step U at every candidate V_G of that step's band (both ends, the
  interior minimiser, a grid), the band computed here from its definition; after the
  horizon the steady state over the whole box (the horizon is long enough that the
  remaining error is below 1e-7 V of U). Equal decisions except where the margin is small.
* soundness with noise: the controller measures ``x + n`` and ``V_G + m`` (noise chosen
  adversarially within the bounds: aligned with the direction that raises or lowers U at a
  target step through the loop, corners at random, greedy per step), V_G moves inside the
  envelope (ramps at the full rate, bang to the band's ends, random); every U seen must lie
  in the certificate's [u_min_worst, u_max_worst] and an admitted setpoint never violates.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_certificate import (Certificate, CertificateError, GridEnvelope, SensorNoise,
                             achievable_mask, certify)
from inv_certificate.domain import paper_domain
from inv_core import PlantParams, control_input, discretise, is_stabilising, plant_step

P = PlantParams()
TS = 1e-3
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])


def _gain(rng, spread=0.05):
    while True:
        k = SHIPPED + rng.normal(0.0, spread, (2, 2))
        if is_stabilising(P, k, TS):
            return k


def _band(vm, rate, j, e, k):
    """The band's definition (issue 12), intersected with the bounds."""
    hw = e + rate * (j + k) * TS
    return max(vm - hw, P.vg_min), min(vm + hw, P.vg_max)


def _reference_decisions(x_refs, x0, k, vm, rate, j, e, horizon=1500):
    """Independent decision and smallest margin (V) per setpoint (vectorised over setpoints)."""
    disc = discretise(P, TS)
    n = x_refs.shape[0]
    x = np.broadcast_to(np.asarray(x0, float), (n, 2)).copy()
    hi = np.full(n, -np.inf)
    lo = np.full(n, np.inf)
    grid = np.linspace(0.0, 1.0, 17)
    for step in range(horizon):
        a, b = _band(vm, rate, j, e, step)
        w = control_input(P, x, x_refs, 0.0, k)
        nw = np.hypot(w[:, 0], w[:, 1])
        d_star = np.clip(nw, a * a, b * b)
        cands = np.concatenate([np.full((n, 1), a), np.full((n, 1), b), np.sqrt(d_star)[:, None],
                                a + (b - a) * np.broadcast_to(grid, (n, grid.size))], axis=1)
        u = w[:, None, :] + np.zeros((1, cands.shape[1], 2))
        u[..., 0] += cands ** 2                         # the law at each candidate d
        uu = np.hypot(u[..., 0], u[..., 1]) / cands
        hi = np.maximum(hi, uu.max(axis=1))
        lo = np.minimum(lo, uu.min(axis=1))
        x = plant_step(disc, x, control_input(P, x, x_refs, a * a, k), a * a)
    # steady state over the whole box (the remaining transient is negligible: asserted)
    w = control_input(P, x_refs, x_refs, 0.0, k)
    cands = np.concatenate([[P.vg_min, P.vg_max], np.linspace(P.vg_min, P.vg_max, 33)])
    d_star = np.clip(np.hypot(w[:, 0], w[:, 1]), P.d_min, P.d_max)
    allc = np.concatenate([np.broadcast_to(cands, (n, cands.size)), np.sqrt(d_star)[:, None]], 1)
    u = w[:, None, :] + np.zeros((1, allc.shape[1], 2))
    u[..., 0] += allc ** 2
    uu = np.hypot(u[..., 0], u[..., 1]) / allc
    hi = np.maximum(hi, uu.max(axis=1))
    lo = np.minimum(lo, uu.min(axis=1))
    resid = np.abs(k) @ np.abs(x - x_refs).T
    assert float(np.max(resid)) / P.vg_min < 1e-7, 'horizon too short for the reference'
    margin = np.minimum(P.u_max - hi, lo - P.u_min)
    return margin >= 1e-9, margin


CASES = [  # (seed, vm, rate, j, e)
    (0, 110.0, 100.0, 20, 0.0),
    (1, 106.0, 50.0, 20, 0.0),
    (2, 114.0, 10.0, 5, 0.3),
    (3, 110.0, 1.0, 0, 0.0),
    (4, 107.5, 200.0, 40, 0.5),
    (5, 112.0, 25.0, 100, 1.0),
    (6, 105.0, 30.0, 10, 0.7),        # measured outside the bounds: the band is clipped
    (7, 110.0, 0.0, 7, 0.1),          # a constant grid: the band never widens
]


@pytest.mark.parametrize('seed,vm,rate,j,e', CASES)
def test_mask_with_envelope_equals_independent_decisions(seed, vm, rate, j, e):
    rng = np.random.default_rng(seed)
    k = SHIPPED if seed == 0 else _gain(rng)
    pts = paper_domain()[rng.choice(9755, 500, replace=False)]
    x0 = [0.0, 0.0] if seed % 2 == 0 else [float(rng.uniform(0, 3000)),
                                            float(rng.uniform(-800, 100))]
    env = GridEnvelope(vm, rate, j, e)
    got = achievable_mask(P, pts, x0, k, envelope=env)
    ref, margin = _reference_decisions(pts, x0, k, vm, rate, j, e)
    clear = np.abs(margin) > 1e-6
    assert clear.mean() > 0.95
    assert np.array_equal(got[clear], ref[clear])
    # certify agrees with the mask, point by point
    for i in rng.choice(pts.shape[0], 12, replace=False):
        assert certify(P, pts[i], x0, k, envelope=env).admitted == bool(got[i])


def test_envelope_admits_more_than_the_box_and_cases_cover_both_decisions():
    pts = paper_domain()
    box = achievable_mask(P, pts, [0, 0], SHIPPED)
    env = achievable_mask(P, pts, [0, 0], SHIPPED, envelope=GridEnvelope(110.0, 100.0, 20))
    assert np.all(env[box])                   # a narrower grid admits every box-admitted point
    assert env.sum() > box.sum() + 300        # about 0.18 against 0.13 (DESIGN.md section 7)


@pytest.mark.parametrize('seed', range(4))
def test_box_and_zero_noise_are_bit_identical_to_the_plain_certificate(seed):
    rng = np.random.default_rng(100 + seed)
    k = _gain(rng)
    pts = paper_domain()[rng.choice(9755, 400, replace=False)]
    plain = achievable_mask(P, pts, [0, 0], k)
    for kw in (dict(envelope=GridEnvelope(110.0)), dict(noise=SensorNoise()),
               dict(envelope=GridEnvelope(float(rng.uniform(106, 114)), math.inf, 20, 0.5),
                    noise=SensorNoise(0.0, 0.0, 0.0), x0_box=(0.0, 0.0))):
        assert np.array_equal(achievable_mask(P, pts, [0, 0], k, **kw), plain)
        for i in range(0, 400, 67):
            a = certify(P, pts[i], [0, 0], k).to_dict()
            b = certify(P, pts[i], [0, 0], k, **kw).to_dict()
            a.pop('compute_time_s')
            b.pop('compute_time_s')
            assert a == b
    # a band that covers the box from step 0 is the box too (same decisions)
    wide = GridEnvelope(110.0, 100.0, 10_000)
    assert np.array_equal(achievable_mask(P, pts, [0, 0], k, envelope=wide), plain)


def _adversarial_run(k, x0, x_ref, env, noise, x0_true, vg_seq, kind, target, rng, sign):
    """Plain loop: the plant with the true V_G, the controller on noisy measurements.

    Returns the U (V) at every step. ``kind``: 'aligned' (noise pushes U at ``target`` in the
    direction ``sign``), 'corner' (random corners), 'greedy' (per step, the corner that pushes
    this step's U in the direction ``sign``).
    """
    disc = discretise(P, TS)
    n_steps = vg_seq.size
    box = x0_true is not None
    if not box:
        x0_true = x0
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float) * [noise.p, noise.q]
    # noise-free trajectory: the direction of u at the target step
    plan = None
    if kind == 'aligned':
        mcl = disc.phi - disc.gamma_b @ k
        x = np.array(x0_true, float)
        for s in range(target):
            x = plant_step(disc, x, control_input(P, x, x_ref, vg_seq[s] ** 2, k), vg_seq[s] ** 2)
        u_t = control_input(P, x, x_ref, vg_seq[target] ** 2, k)
        dirn = sign * u_t / np.hypot(*u_t)
        plan = []
        for s in range(n_steps):
            if s < target:   # effect on the offset at target: -K M^(target-1-s) Gamma B z_s
                g = -k @ np.linalg.matrix_power(mcl, target - 1 - s) @ disc.gamma_b
            elif s == target:
                g = np.eye(2)
            else:
                g = np.zeros((2, 2))
            c = dirn @ g                             # objective c . z_s, z_s = -K n + [delta, 0]
            n_best = corners[np.argmax(corners @ (-(k.T @ c)))]
            plan.append((n_best, noise.vg if c[0] >= 0 else -noise.vg))
    x = np.array(x0_true, float)
    us = np.empty(n_steps)
    for s in range(n_steps):
        vg = vg_seq[s]
        if kind == 'aligned':
            n, m = plan[s]
        elif kind == 'corner':
            n = corners[rng.integers(4)]
            m = noise.vg * rng.choice([-1.0, 1.0])
        else:
            best = None
            for n_c in corners:
                for m_c in (-noise.vg, noise.vg):
                    u_c = control_input(P, x + n_c, x_ref, (vg + m_c) ** 2, k)
                    val = sign * np.hypot(*u_c)
                    if best is None or val > best[0]:
                        best = (val, n_c, m_c)
            _, n, m = best
        if s == 0 and box:
            n = np.asarray(x0, float) - x            # the first measurement is x0 itself
        u = control_input(P, x + n, x_ref, (vg + m) ** 2, k)
        us[s] = np.hypot(*u) / vg
        x = plant_step(disc, x, u, vg * vg)
    return us


def _vg_sequences(env, n_steps, rng):
    los, his = zip(*(_band(env.vg_measured, env.rate, env.steps_since_measurement,
                           env.measurement_error, s) for s in range(n_steps)))
    los, his = np.array(los), np.array(his)
    r = env.rate * TS
    seqs = [his, los, np.where(np.arange(n_steps) % 2 == 0, his, los),
            rng.uniform(los, his)]
    # a ramp at the full rate from a point inside the first band (honours the rate itself)
    v0 = float(rng.uniform(los[0], his[0]))
    up = np.minimum(v0 + r * np.arange(n_steps), his)
    seqs += [up, np.maximum(v0 - r * np.arange(n_steps), los)]
    return seqs


@pytest.mark.parametrize('seed', range(10))
def test_noise_and_envelope_bounds_are_sound_against_adversaries(seed):
    rng = np.random.default_rng(200 + seed)
    k = SHIPPED if seed < 3 else _gain(rng, 0.04)
    vm = float(rng.uniform(106.0, 114.0))
    env = GridEnvelope(vm, float(rng.choice([10.0, 50.0, 100.0, 400.0])),
                       int(rng.integers(0, 40)), float(rng.uniform(0.0, 0.5)))
    noise = SensorNoise(float(rng.uniform(0, 20)), float(rng.uniform(0, 20)),
                        float(rng.uniform(0, 0.2)))
    x_ref = paper_domain()[rng.integers(9755)]
    x0 = np.array([rng.uniform(0, 2000), rng.uniform(-500, 100)])
    box = (noise.p, noise.q) if seed % 2 else None
    cert = certify(P, x_ref, x0, k, envelope=env, noise=noise, x0_box=box)
    assert isinstance(cert, Certificate) and cert.envelope == env.as_tuple()
    assert cert.noise == noise.as_tuple()
    n_steps = 120
    worst_hi, worst_lo = -np.inf, np.inf
    for vg_seq in _vg_sequences(env, n_steps, rng):
        for target in (1, 3, 8, 20):
            for sign in (1.0, -1.0):
                x0_true = x0 + (rng.choice([-1, 1], 2) * [noise.p, noise.q] if box else 0.0)
                for kind in ('aligned', 'corner', 'greedy'):
                    if kind != 'aligned' and target != 3:
                        continue
                    us = _adversarial_run(k, x0, x_ref, env, noise,
                                          x0_true if box else None, vg_seq, kind, target, rng,
                                          sign)
                    worst_hi, worst_lo = max(worst_hi, us.max()), min(worst_lo, us.min())
    assert worst_hi <= cert.u_max_worst + 1e-9
    assert worst_lo >= cert.u_min_worst - 1e-9
    if cert.admitted:
        assert P.u_min <= worst_lo and worst_hi <= P.u_max


def test_vg_noise_costs_at_least_twice_its_size():
    c0 = certify(P, [500.0, 0.0], [500.0, 0.0], SHIPPED)
    c1 = certify(P, [500.0, 0.0], [500.0, 0.0], SHIPPED, noise=SensorNoise(0.0, 0.0, 0.1))
    cost = c1.u_max_worst - c0.u_max_worst
    # the direct term alone: (2 V_G 0.1 + 0.01) / V_G >= 0.2 V; the loop adds to it
    assert cost >= 0.2
    assert c1.noise == (0.0, 0.0, 0.1)
    # in steady state (x0 = x_ref) a constant V_G error of 0.1 V is really reached by the
    # plain loop: U rises by about 0.2 V plus the loop's response; the bound covers it
    disc = discretise(P, TS)
    x = np.array([500.0, 0.0])
    us = []
    for _ in range(400):
        u = control_input(P, x, [500.0, 0.0], (P.vg_max + 0.1) ** 2, SHIPPED)
        us.append(np.hypot(*u) / P.vg_max)
        x = plant_step(disc, x, u, P.vg_max ** 2)
    assert max(us) - c0.u_max_worst > 0.19
    assert max(us) <= c1.u_max_worst


def _radius_reference(k, noise, vg_hi, n):
    """r_k = sum_{i<=k} max over noise of ||h_i z||, h_0 = I, h_i = -K M^(i-1) Gamma B."""
    disc = discretise(P, TS)
    mcl = disc.phi - disc.gamma_b @ k
    corners = [np.array([noise.p, noise.q]), np.array([noise.p, -noise.q])]
    h = [np.eye(2)]
    mp = np.eye(2)
    for _ in range(1, n):
        h.append(-k @ mp @ disc.gamma_b)
        mp = mcl @ mp
    gx = np.array([max(np.linalg.norm(hi @ k @ c) for c in corners) for hi in h])
    gv = np.array([np.linalg.norm(hi[:, 0]) for hi in h])
    tops = np.array([vg_hi[j] if j < len(vg_hi) else P.vg_max for j in range(n)])
    dmax = 2 * tops * noise.vg + noise.vg ** 2
    out = np.zeros(n)
    for kk in range(n):      # r_k = sum_{i<=k} gx_i + gv_i dmax_{k-i}
        out[kk] = sum(gx[i] + gv[i] * dmax[kk - i] for i in range(kk + 1))
    return out


def _radius_sup_reference(k, noise, n):
    """The same sum with V_G at the top at every step, for k = n - 1 (grows with k)."""
    disc = discretise(P, TS)
    mcl = disc.phi - disc.gamma_b @ k
    corners = [np.array([noise.p, noise.q]), np.array([noise.p, -noise.q])]
    dmax = 2 * P.vg_max * noise.vg + noise.vg ** 2
    tot = max(np.linalg.norm(k @ c) for c in corners) + dmax
    mp = np.eye(2)
    for _ in range(1, n):
        hi = -k @ mp @ disc.gamma_b
        tot += max(np.linalg.norm(hi @ k @ c) for c in corners) + dmax * np.linalg.norm(hi[:, 0])
        mp = mcl @ mp
    return tot


@pytest.mark.parametrize('seed', range(3))
def test_noise_radius_equals_an_independent_sum(seed):
    from inv_certificate import _walk
    from inv_certificate.envelope import NOISE_STEPS, noise_radius
    rng = np.random.default_rng(300 + seed)
    k = _gain(rng)
    noise = SensorNoise(float(rng.uniform(0, 20)), float(rng.uniform(0, 20)),
                        float(rng.uniform(0, 0.3)))
    vg_hi = np.minimum(110.0 + 0.1 * np.arange(30), P.vg_max)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    rad = noise_radius(ld, noise, vg_hi)
    ref = _radius_reference(k, noise, vg_hi, 60)
    assert np.allclose(rad[:60], ref, rtol=1e-8, atol=0)
    assert np.all(rad[:60] >= ref)
    # the last entry bounds every later step: the sum to 3000 terms with V_G at the top
    long = _radius_sup_reference(k, noise, 3000)
    assert rad[NOISE_STEPS] >= long
    assert rad[NOISE_STEPS] <= long * 1.01 + 1e-9


def test_the_loop_term_is_real_the_adversary_beats_the_direct_term():
    """Noise aligned through the loop moves U more than noise at the target step alone."""
    k = SHIPPED
    env = GridEnvelope(110.0, 50.0, 20)
    noise = SensorNoise(30.0, 30.0, 0.1)
    x_ref, x0 = np.array([3000.0, -500.0]), np.array([0.0, 0.0])
    rng = np.random.default_rng(0)
    vg_seq = np.full(80, 110.0)
    disc = discretise(P, TS)
    x = x0.copy()
    u0 = []
    for s in range(80):
        u = control_input(P, x, x_ref, 110.0 ** 2, k)
        u0.append(np.hypot(*u) / 110.0)
        x = plant_step(disc, x, u, 110.0 ** 2)
    gain_loop, gain_direct = 0.0, 0.0
    for target in range(2, 40):
        us = _adversarial_run(k, x0, x_ref, env, noise, None, vg_seq, 'aligned', target, rng,
                              1.0)
        gain_loop = max(gain_loop, us[target] - u0[target])
        direct = max(
            np.hypot(*control_input(P, xt + c, x_ref, (110.0 + m) ** 2, k)) / 110.0
            for xt in [_state_at(k, x0, x_ref, target)]
            for c in ([30, 30], [30, -30], [-30, 30], [-30, -30]) for m in (-0.1, 0.1))
        gain_direct = max(gain_direct, direct - u0[target])
    assert gain_loop > gain_direct * 1.05
    cert = certify(P, x_ref, x0, k, envelope=env, noise=noise)
    plain = certify(P, x_ref, x0, k, envelope=env)
    assert cert.u_max_worst >= plain.u_max_worst + gain_loop - 1e-9


def _state_at(k, x0, x_ref, target):
    disc = discretise(P, TS)
    x = np.array(x0, float)
    for _ in range(target):
        x = plant_step(disc, x, control_input(P, x, x_ref, 110.0 ** 2, k), 110.0 ** 2)
    return x


@pytest.mark.parametrize('mode', ['steady', 'continuous', 'paper'])
def test_modes_that_cannot_use_an_envelope_refuse_with_a_reason(mode):
    with pytest.raises(CertificateError, match='only the sampled walk'):
        certify(P, [500, 0], [0, 0], SHIPPED, mode=mode, envelope=GridEnvelope(110.0, 100.0, 2))
    with pytest.raises(CertificateError, match='sensor noise'):
        achievable_mask(P, np.array([[500.0, 0.0]]), [0, 0], SHIPPED, mode=mode,
                        noise=SensorNoise(1.0, 0.0, 0.0))
    # the box is the plain certificate in every mode
    if mode != 'paper':
        assert certify(P, [500, 0], [0, 0], SHIPPED, mode=mode,
                       envelope=GridEnvelope(110.0)).admitted == certify(
            P, [500, 0], [0, 0], SHIPPED, mode=mode).admitted


@pytest.mark.parametrize('args,match', [
    ((float('nan'),), 'vg_measured'), ((-1.0,), 'vg_measured'), ((110.0, -1.0), 'rate'),
    ((110.0, float('nan')), 'rate'), ((110.0, 10.0, -1), 'steps_since_measurement'),
    ((110.0, 10.0, 1.5), 'steps_since_measurement'), ((110.0, 10.0, True), 'steps'),
    ((110.0, 10.0, 0, -0.1), 'measurement_error'), ((110.0, 10.0, 0, float('inf')), 'error'),
    (('110',), 'vg_measured'),
])
def test_bad_envelopes_refused_with_reason(args, match):
    with pytest.raises(CertificateError, match=match):
        GridEnvelope(*args)


@pytest.mark.parametrize('args,match', [((-1.0,), 'p'), ((0.0, float('nan')), 'q'),
                                        ((0.0, 0.0, float('inf')), 'vg'), ((True,), 'p')])
def test_bad_noise_refused_with_reason(args, match):
    with pytest.raises(CertificateError, match=match):
        SensorNoise(*args)


def test_a_measurement_outside_the_bounds_beyond_its_error_is_refused():
    with pytest.raises(CertificateError, match='outside the grid bounds'):
        certify(P, [500, 0], [0, 0], SHIPPED, envelope=GridEnvelope(104.0, 30.0, 10, 0.2))
    with pytest.raises(CertificateError, match='outside the grid bounds'):
        achievable_mask(P, np.array([[500.0, 0.0]]), [0, 0], SHIPPED,
                        envelope=GridEnvelope(115.0, 1.0, 0, 0.5))


def test_wrong_types_refused():
    with pytest.raises(CertificateError, match='GridEnvelope'):
        certify(P, [500, 0], [0, 0], SHIPPED, envelope=(110.0, 10.0, 0, 0.0))
    with pytest.raises(CertificateError, match='SensorNoise'):
        certify(P, [500, 0], [0, 0], SHIPPED, noise=0.1)
    with pytest.raises(CertificateError, match='x0_box'):
        certify(P, [500, 0], [0, 0], SHIPPED, x0_box=(-1.0, 0.0))


def test_envelope_witness_is_reproduced_by_a_ramp_inside_the_envelope():
    """A rejection's witness (step, V_G) happens in a plain simulation whose V_G ramps inside
    the envelope to the witness's V_G at the witness's step and holds it."""
    env = GridEnvelope(112.0, 100.0, 20)
    rng = np.random.default_rng(5)
    pts = paper_domain()
    mask = achievable_mask(P, pts, [0, 0], SHIPPED, envelope=env)
    found = 0
    disc = discretise(P, TS)
    for i in rng.permutation(np.flatnonzero(~mask))[:40]:
        cert = certify(P, pts[i], [0, 0], SHIPPED, envelope=env)
        w = cert.witness
        if w is None or w.step is None:
            continue
        lo, hi = _band(112.0, 100.0, 20, 0.0, w.step)
        assert lo - 1e-9 <= w.vg <= hi + 1e-9
        # ramp from the measured value at the full rate, reaching w.vg at (or before) w.step
        s = np.arange(w.step + 1)
        r = 100.0 * TS
        vg = np.clip(w.vg + np.sign(112.0 - w.vg) * r * np.maximum(w.step - s, 0), min(112.0, w.vg),
                     max(112.0, w.vg))
        for t in range(w.step + 1):
            a, b = _band(112.0, 100.0, 20, 0.0, t)
            assert a - 1e-9 <= vg[t] <= b + 1e-9
        x = np.zeros(2)
        for t in range(w.step + 1):
            u = control_input(P, x, pts[i], vg[t] ** 2, SHIPPED)
            if t == w.step:
                assert abs(np.hypot(*u) / vg[t] - w.u) < 1e-6
                assert (w.u > P.u_max) if w.limit == 'upper' else (w.u < P.u_min)
            x = plant_step(disc, x, u, vg[t] ** 2)
        found += 1
    assert found >= 10


@pytest.mark.parametrize('seed', range(3))
def test_plans_accept_the_same_grid_model(seed):
    from inv_certificate import plan_certificate, plan_transition
    rng = np.random.default_rng(400 + seed)
    env = GridEnvelope(float(rng.uniform(107, 113)), float(rng.choice([20.0, 100.0])), 20)
    noise = SensorNoise(2.0, 2.0, 0.02) if seed == 2 else None
    x_ref = paper_domain()[rng.integers(9755)]
    # a one-segment plan is the certificate of its reference
    one = plan_certificate(P, [(0, tuple(x_ref))], [0.0, 0.0], SHIPPED, envelope=env,
                           noise=noise)
    c = certify(P, x_ref, [0.0, 0.0], SHIPPED, envelope=env, noise=noise)
    assert one.admitted == c.admitted and one.u_max_worst == c.u_max_worst
    assert one.envelope == env.as_tuple()
    # two segments: the walk under the envelope equals a walk with the band per step
    segs = [(0, (1000.0, -200.0)), (15, tuple(x_ref))]
    pc = plan_certificate(P, segs, [0.0, 0.0], SHIPPED, envelope=env)
    box = plan_certificate(P, segs, [0.0, 0.0], SHIPPED)
    assert pc.u_max_worst <= box.u_max_worst + 1e-12 and pc.u_min_worst >= box.u_min_worst - 1e-12
    assert pc.admitted or not box.admitted
    # each hold under the envelope seen from its switch
    assert pc.holds[1].envelope == (env.vg_measured, env.rate, 35, 0.0)
    plan = plan_transition(P, (3000.0, -500.0), [0.0, 0.0], SHIPPED, envelope=env)
    if plan.status in ('direct', 'planned'):
        assert plan.certificate.envelope == env.as_tuple() and plan.certificate.verified
    with pytest.raises(CertificateError, match='vg_measured|outside'):
        plan_transition(P, (3000.0, -500.0), [0.0, 0.0], SHIPPED,
                        envelope=GridEnvelope(120.0, 1.0, 0))

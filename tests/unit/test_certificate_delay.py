"""``certify`` / ``achievable_mask`` with ``delay=1`` (one period of computation delay) under a
V_G envelope, against an independent brute force.

Reference: the delayed loop simulated here with ``tests/robust_reference.py``'s own matrices
(expm of the block matrix, the full ``Phi x + Gamma (B u + E d)``, the whole command applied one
period late, the command in force before step 0 the one holding ``x0``), under adversarial V_G
sequences that keep the envelope (band per step, ``|V_k - V_{k-1}| <= rate ts``): ramps at the
full rate, bang-bang at the full rate, random. It finds counterexamples only. With sensor noise and a box around x0:
``robust_reference.delayed_margins`` (the law on the measured values, noise sequences at the
corners of the bounds, constant, bang-bang and random, the true initial state and the state the
command in force holds at the corners of the box).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import (CertificateError, GridEnvelope, SensorNoise, achievable_mask,
                             certify)
from inv_certificate import delay as dl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from delay_cases import DOMAIN, ENV, K0, NOM, P, TS, random_gain  # noqa: E402
from robust_reference import (delayed_margins, discretised, envelope_sequences,  # noqa: E402
                              noise_sequences)

STEPS = 300


SEQS = envelope_sequences(NOM, ENV.as_tuple(), TS, 24, STEPS, 0)


def _worst_margin(x_ref, x0, seqs=SEQS):
    """min over the sequences and steps of the margin (V) of the delayed loop; < 0 a violation."""
    phi, gb, ge = discretised(P.r, P.l, P.omega, TS)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ x_ref)     # the law's feedforward
    w_x0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ x0)
    d = seqs * seqs
    n = seqs.shape[0]
    x = np.tile(x0, (n, 1))
    u_app = w_x0[None, :] + np.column_stack([d[:, 0], np.zeros(n)])
    best = np.inf
    for i in range(1, seqs.shape[1]):
        u_new = w0[None, :] - (x - x_ref) @ K0.T + np.column_stack([d[:, i], np.zeros(n)])
        u = np.hypot(u_app[:, 0], u_app[:, 1]) / seqs[:, i]
        best = min(best, float(np.min(P.u_max - u)), float(np.min(u - P.u_min)))
        x = x @ phi.T + u_app @ gb.T + np.outer(d[:, i], ge)
        u_app = u_new
    return best


def test_no_delayed_admission_violates_under_adversarial_sequences():
    mask = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    pts = DOMAIN[mask]
    assert pts.shape[0] > 500, f'only {pts.shape[0]} admitted: a vacuous test'
    rng = np.random.default_rng(1)
    for x in pts[rng.choice(pts.shape[0], 80, replace=False)]:
        m = _worst_margin(x, np.zeros(2))
        assert m >= 0.0, f'delay-admitted {x} crosses a limit by {-m:.3g} V'


def test_ignoring_the_delay_admits_setpoints_that_cross():
    """The brute force has teeth: the envelope certificate without the delay (the mutant that
    drops it everywhere) admits setpoints the delayed loop drives across a limit."""
    with_delay = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    without = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV)
    assert not np.any(with_delay & ~without)
    extra = DOMAIN[without & ~with_delay]
    assert any(_worst_margin(x, np.zeros(2)) < 0.0 for x in extra)


def test_dropping_the_v_g_change_from_the_walk_is_caught(monkeypatch):
    """A mutant walk without the V_G change ``delta_k`` between samples admits a setpoint the
    adversarial sequences break."""
    real = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    monkeypatch.setattr(dl, '_changes', lambda lo, hi, rts: np.zeros(len(lo) - 1))
    mutant = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    extra = DOMAIN[mutant & ~real]
    assert extra.shape[0] > 0
    assert any(_worst_margin(x, np.zeros(2)) < 0.0 for x in extra), \
        'the mutant admitted nothing the brute force breaks'


def test_certify_and_the_mask_decide_alike_and_record_the_model():
    pts = DOMAIN[::61]
    mask = achievable_mask(P, pts, (0.0, 0.0), K0, envelope=ENV, delay=1)
    certs = [certify(P, x, (0.0, 0.0), K0, envelope=ENV, delay=1) for x in pts]
    np.testing.assert_array_equal(mask, [c.admitted for c in certs])
    assert mask.any() and not mask.all()
    c = certs[int(np.argmax(mask))]
    assert c.delay == 1 and c.envelope == ENV.as_tuple() and c.to_dict()['delay'] == 1
    assert 'delay' in c.reason


def test_a_rejection_witness_is_a_held_v_g_the_reference_reproduces():
    """With a measurement error as wide as the box, V_G held at a bound is in the envelope:
    a setpoint whose transient crosses there gets that witness, reproduced independently."""
    wide = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20,
                        measurement_error=5.0)
    res = dl.delayed_walk(P, K0, TS, wide, DOMAIN, np.zeros_like(DOMAIN), eps=1e-6)
    found = np.flatnonzero(~np.isnan(res.witness_vg))
    assert found.size > 0, 'no held-V_G witness on the whole domain'
    x_ref = DOMAIN[found[0]]
    c = certify(P, x_ref, (0.0, 0.0), K0, envelope=wide, delay=1)
    assert not c.admitted and c.witness is not None, c.reason
    assert c.witness.vg in (P.vg_min, P.vg_max) or P.vg_min < c.witness.vg < P.vg_max
    seq = np.full((1, STEPS + 1), c.witness.vg)
    assert _worst_margin(x_ref, np.zeros(2), seq) < 0.0, c.reason
    assert 'held at' in c.reason


def test_a_delay_from_a_state_at_rest_holds_it():
    c = certify(P, (2000.0, -300.0), (2000.0, -300.0), K0, envelope=ENV, delay=1)
    assert c.admitted, c.reason
    assert _worst_margin(np.array([2000.0, -300.0]), np.array([2000.0, -300.0])) >= 0.0


def test_an_unbounded_rate_is_refused_with_the_reason():
    for env in (None, GridEnvelope(vg_measured=110.0)):
        with pytest.raises(CertificateError, match=r'123\.9 V at rest'):
            certify(P, (1000.0, 0.0), (0.0, 0.0), K0, envelope=env, delay=1)


# ------------------------------------------------------------------ sensor noise, a box around x0

NOISE = SensorNoise(p=2.0, q=2.0, vg=0.05)
X0 = np.array([500.0, -100.0])
BOX = (20.0, 20.0)
REF_SEQS = envelope_sequences(NOM, ENV.as_tuple(), TS, 16, STEPS, 0)


def _delayed_gain(seed):
    """The shipped gain (None) or a random one that stabilises the delayed loop."""
    def accepts(k):
        dl._Loop(P, k, TS)
        certify(P, (0.0, 0.0), (0.0, 0.0), k)
    return random_gain(seed, accepts, 0.05)


def _corner_margins(k, pts, x0, box, noise, n_seq=16):
    """Worst brute-force margin (V) of each setpoint over the box corners of the true initial
    state and of the state the command in force holds, the V_G sequences and noise sequences
    (tests/robust_reference.py, nominal plant)."""
    b = np.asarray(box if box is not None else (0.0, 0.0))
    corners = [b * s for s in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    nseq = None if noise is None else noise_sequences(noise.as_tuple(), n_seq, STEPS, 1)
    worst = np.full(len(pts), np.inf)
    for a in corners:
        for h in corners:
            worst = np.minimum(worst, delayed_margins(NOM, (P.r, P.l), k, TS, pts, x0 + a,
                                                      x0 + h, REF_SEQS[:n_seq], nseq))
    return worst


def test_zero_noise_and_a_zero_box_are_the_delayed_walk_without_them():
    pts = DOMAIN[::7]
    base = achievable_mask(P, pts, X0, K0, envelope=ENV, delay=1)
    for kw in (dict(noise=SensorNoise()), dict(x0_box=(0.0, 0.0)),
               dict(noise=SensorNoise(), x0_box=(0.0, 0.0))):
        np.testing.assert_array_equal(achievable_mask(P, pts, X0, K0, envelope=ENV, delay=1,
                                                      **kw), base, err_msg=str(kw))
    for x in ((1000.0, -100.0), (4000.0, -1200.0), (9000.0, 3000.0)):
        a = certify(P, x, X0, K0, envelope=ENV, delay=1).to_dict()
        b = certify(P, x, X0, K0, envelope=ENV, delay=1, noise=SensorNoise(),
                    x0_box=(0.0, 0.0)).to_dict()
        a.pop('compute_time_s')
        b.pop('compute_time_s')
        assert a == b, f'{x}: zero noise / box changed the certificate'


@pytest.mark.parametrize('gain_seed', [None, 3, 8])
def test_no_delayed_admission_with_noise_and_a_box_violates(gain_seed):
    k = _delayed_gain(gain_seed)
    mask = achievable_mask(P, DOMAIN, X0, k, envelope=ENV, delay=1, noise=NOISE, x0_box=BOX)
    pts = DOMAIN[mask]
    assert pts.shape[0] > 200, f'only {pts.shape[0]} admitted: a vacuous test'
    rng = np.random.default_rng(2)
    pts = pts[rng.choice(pts.shape[0], 30, replace=False)]
    worst = _corner_margins(k, pts, X0, BOX, NOISE)
    assert worst.min() >= 0.0, (f'admitted {pts[np.argmin(worst)]} crosses a limit by '
                                f'{-worst.min():.3g} V under noise and the box')
    # and the certificate decides as the mask, recording what it assumed
    c = certify(P, pts[0], X0, k, envelope=ENV, delay=1, noise=NOISE, x0_box=BOX)
    assert c.admitted and c.delay == 1, c.reason
    assert c.noise == NOISE.as_tuple() and c.x0_box == BOX, (c.noise, c.x0_box)
    assert 'sensor noise' in c.reason and '+-(20 W, 20 var)' in c.reason


@pytest.mark.parametrize('noise, box', [(SensorNoise(p=0.0, q=0.0, vg=0.2), None),
                                        (None, (0.0, 600.0))])
def test_the_walk_without_the_noise_and_box_terms_admits_what_they_break(monkeypatch, noise,
                                                                          box):
    """The brute force has teeth, and dropping the noise's or the box's radius (a mutant) is
    caught: the mutant admits setpoints the brute force with noise (or from the box's
    corners) drives across a limit."""
    real = achievable_mask(P, DOMAIN, X0, K0, envelope=ENV, delay=1, noise=noise, x0_box=box)
    n = dl.MAX_STEPS
    monkeypatch.setattr(dl, '_noise_and_box',
                        lambda *a: (np.zeros(n), 0.0, np.zeros(n + 1)))
    mutant = achievable_mask(P, DOMAIN, X0, K0, envelope=ENV, delay=1, noise=noise, x0_box=box)
    extra = DOMAIN[mutant & ~real]
    assert extra.shape[0] > 0, 'the mutant admits nothing more: the term is not used'
    worst = _corner_margins(K0, extra if box is None else extra[::10], X0, box, noise)
    assert (worst < 0.0).any(), 'the mutant admitted nothing the brute force breaks'


def test_a_noisy_rejection_witness_is_reproduced_without_noise():
    """A witness claimed under noise and a box is a point of the model (no noise, x0 itself,
    V_G held), reproduced by the reference."""
    wide = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20,
                        measurement_error=5.0)
    res = dl.delayed_walk(P, K0, TS, wide, DOMAIN, np.zeros_like(DOMAIN), eps=1e-6,
                          noise=NOISE, x0_box=BOX)
    found = np.flatnonzero(~np.isnan(res.witness_vg))
    assert found.size > 0, 'no held-V_G witness on the whole domain under noise and the box'
    x_ref = DOMAIN[found[0]]
    c = certify(P, x_ref, (0.0, 0.0), K0, envelope=wide, delay=1, noise=NOISE, x0_box=BOX)
    assert not c.admitted and c.witness is not None, c.reason
    assert 'exact measurements, from x0 itself' in c.reason
    seq = np.full((1, STEPS + 1), c.witness.vg)
    assert _worst_margin(x_ref, np.zeros(2), seq) < 0.0, c.reason


def test_a_delayed_plan_with_noise_is_proved_with_it():
    """A delayed plan with sensor noise carries the walk's noise disc (the brute force of
    tests/unit/test_robust_plan_models.py checks it) and records the noise."""
    from inv_certificate import plan_certificate
    segs = ((0, (1000.0, -100.0)), (5, (2000.0, -200.0)))
    noisy = plan_certificate(P, segs, (0.0, 0.0), K0, envelope=ENV, delay=1, noise=NOISE)
    exact = plan_certificate(P, segs, (0.0, 0.0), K0, envelope=ENV, delay=1)
    assert noisy.delay == 1 and noisy.noise == NOISE.as_tuple(), noisy.reason
    assert noisy.u_max_worst > exact.u_max_worst and noisy.u_min_worst < exact.u_min_worst


def _reference_f(k):
    """The delayed loop's F = [[Phi, Gamma B], [-K, 0]] from the reference's own expm."""
    phi, gb, _ = discretised(P.r, P.l, P.omega, TS)
    f = np.zeros((4, 4))
    f[:2, :2], f[:2, 2:], f[2:, :2] = phi, gb, -k
    return f


def test_the_box_and_noise_radii_bound_their_responses():
    """Per step and in the tail (every later step), the radii bound the response of the
    command in force to the box (true x0 and the held state at every pair of corners) and to
    noise sequences at the corners of the bounds (the reference's F, summed here)."""
    box = (300.0, 200.0)
    loop = dl._Loop(P, K0, TS)
    _, hi_b = dl._bands(P, ENV, TS, dl.MAX_STEPS)
    per, _, tail = dl._noise_and_box(loop, P, K0, None, box, hi_b, dl.MAX_STEPS)
    f = _reference_f(K0)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w = -np.linalg.solve((1.5 / P.l) * np.eye(2), a)                # w_inf(x) = w x
    corners = [np.array(box) * s for s in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    m_steps = 400
    resp = np.zeros(m_steps)
    for c1 in corners:
        for c2 in corners:
            v = np.concatenate([c1, w @ c2])
            for m in range(m_steps):
                resp[m] = max(resp[m], float(np.hypot(v[2], v[3])))
                v = f @ v
    assert np.all(per[:m_steps] >= resp), 'a step of the box response is outside its radius'
    later = np.maximum.accumulate(resp[::-1])[::-1]               # max over every m >= j
    assert np.all(tail[:m_steps - 100] >= later[:m_steps - 100]), 'the box tail is too small'
    assert resp[0] > 100.0, 'a vacuous box'
    # noise: every sequence of corner errors stays in the per-step disc and under sup
    per_n, sup, _ = dl._noise_and_box(loop, P, K0, NOISE, None, hi_b, dl.MAX_STEPS)
    n_steps = STEPS
    seqs = noise_sequences(NOISE.as_tuple(), 16, n_steps, 4)
    vg = REF_SEQS[:16]
    for s in range(seqs.shape[0]):
        xi = np.zeros(4)
        for i in range(n_steps):
            n_p, n_q, n_v = seqs[s, i]
            z = -K0 @ np.array([n_p, n_q]) + np.array([(vg[s, i] + n_v) ** 2 - vg[s, i] ** 2, 0])
            xi = xi + np.concatenate([np.zeros(2), z])             # z_{i-1} enters om_i
            r = float(np.hypot(xi[2], xi[3]))
            assert r <= per_n[i] and r <= sup, f'noise response {r:.4g} V^2 at step {i} outside'
            xi = f @ xi
    assert per_n[0] > 1.0, f'a vacuous noise radius {per_n[0]:.3g} V^2 at step 0'


def _disc_extremes(w1, w2, d_lo, d_hi, half_p, half_q, rad):
    """The V_G changes' response as one disc around the box (its half widths summed)."""
    from inv_certificate._voltage import extremes
    r = rad + half_p + half_q
    return extremes(w1, w2, d_lo, d_hi, r)[0], extremes(w1, w2, d_lo, d_hi, r)[2]


def test_what_the_per_component_bound_admits_beyond_a_disc_keeps_the_limits(monkeypatch):
    """The V_G changes move the command mostly along Q: bounded per component (a box, judged
    at its corners), the walk admits more than with one disc; every such setpoint keeps the
    limits under the adversarial sequences."""
    box = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    monkeypatch.setattr(dl, '_box_extremes', _disc_extremes)
    disc = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    monkeypatch.undo()
    assert not np.any(disc & ~box), 'the box lost an admission of the disc that holds it'
    extra = DOMAIN[box & ~disc]
    assert extra.shape[0] >= 50, f'only {extra.shape[0]} more admitted: the test shows nothing'
    for x in extra:
        m = _worst_margin(x, np.zeros(2))
        assert m >= 0.0, f'{x} admitted with the per-component bound crosses by {-m:.3g} V'



def test_the_box_the_walk_judges_holds_the_v_g_changes_response(monkeypatch):
    """The half widths the walk judges each step with (P and Q) hold the response of the
    offset to V_G sequences of the envelope chosen to push each component to its extreme at
    that step, and those sequences reach 90 % of them (the delayed loop simulated here, with
    and without the changes). The Q half width matters little to U near the limits (the
    brute force does not break a walk without it), so it is checked here, as a set."""
    seen = []
    real = dl._box_extremes

    def spy(w1, w2, d_lo, d_hi, hp, hq, rad):
        if np.ndim(hp) == 2 and not seen:                 # the first block's steps
            seen.append((np.array(hp[:, 0]), np.array(hq[:, 0])))
        return real(w1, w2, d_lo, d_hi, hp, hq, rad)

    monkeypatch.setattr(dl, '_box_extremes', spy)
    x_ref = np.array([2000.0, -300.0])
    dl.delayed_walk(P, K0, TS, ENV, x_ref[None], np.zeros((1, 2)), eps=1e-6)
    half_p, half_q = seen[0]
    phi, gb, ge = discretised(P.r, P.l, P.omega, TS)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ x_ref)
    f = np.zeros((4, 4))
    f[:2, :2], f[:2, 2:], f[2:, :2] = phi, gb, -K0
    h = np.concatenate([gb[:, 0], np.zeros(2)])
    rts = ENV.rate * TS

    def offsets(vs):
        """Offsets judged at each step (applied command minus [d_k, 0]), from the origin."""
        x, u_app = np.zeros(2), w0 + np.array([vs[0] ** 2, 0.0])
        out = []
        for v in vs[1:]:
            d = v * v
            out.append(u_app - np.array([d, 0.0]))
            u_new = w0 - K0 @ (x - x_ref) + np.array([d, 0.0])
            x = phi @ x + gb @ u_app + ge * d
            u_app = u_new
        return np.array(out)

    base = offsets(np.full(17, ENV.vg_measured))
    for k in range(1, half_p.shape[0]):
        resp = [np.linalg.matrix_power(f, m) @ h for m in range(k)]
        for comp, half in ((0, half_p), (1, half_q)):
            for sgn in (1.0, -1.0):
                # delta_i = d_{i-1} - d_i signed along the response of step k's component
                s = [sgn * np.sign(resp[k - 1 - i][2 + comp]) for i in range(k)]
                s.append(sgn if comp == 0 else 0.0)            # delta_k moves P only
                vs = [ENV.vg_measured]
                for i in range(k + 1):
                    vs.append(vs[-1] - rts * (s[i] if s[i] else 1.0))
                vs += [vs[-1]] * (16 - k)
                moved = offsets(np.array(vs))[k] - base[k]
                assert abs(moved[comp]) <= half[k] * (1 + 1e-9) + 1e-9, \
                    (f'step {k}: the V_G changes move the offset\'s {"PQ"[comp]} component by '
                     f'{abs(moved[comp]):.6g} V^2, beyond the walk\'s {half[k]:.6g}')
                # and they reach it (the bound is of this response, not loose)
                assert abs(moved[comp]) >= 0.9 * half[k], \
                    (f'step {k}: the {"PQ"[comp]} half width {half[k]:.6g} V^2 is far above '
                     f'the response reached, {abs(moved[comp]):.6g}')

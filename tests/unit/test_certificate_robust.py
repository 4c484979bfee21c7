"""``certify`` / ``achievable_mask`` with ``uncertainty=`` and ``delay=`` (the public model API).

References: ``tests/robust_reference.py`` (an independent brute force over plants: expm of each
grid plant's block matrix, the law written out, U at candidate V_G; it only finds
counterexamples) and the nominal certificate itself for ``uncertainty=None``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import (CertificateError, GridEnvelope, PlantUncertainty, SensorNoise,
                             achievable_mask, certify)
from inv_certificate import robust as rb
from inv_certificate import robust_walk as rw
from inv_certificate.domain import paper_domain
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import (discretised, grid_margins, noise_sequences,  # noqa: E402
                              plant_grid)

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
DOMAIN = paper_domain()
BOX = PlantUncertainty.relative(P, r=0.3, l=0.1)


def _sample(k, n, seed):
    """``n`` setpoints of the paper domain the exact model admits from the origin."""
    pts = DOMAIN[achievable_mask(P, DOMAIN, [0.0, 0.0], k, ts=TS)]
    rng = np.random.default_rng(seed)
    return pts[rng.choice(pts.shape[0], min(n, pts.shape[0]), replace=False)]


def _random_gain(rng):
    while True:
        k = K0 + rng.normal(0.0, 0.05, (2, 2))
        if is_stabilising(P, k, TS):
            try:
                rw.robust_loop(P, k, TS, BOX)
            except ValueError:
                continue
            return k


def _without_time(d):
    return {key: v for key, v in d.items() if key != 'compute_time_s'}


@pytest.mark.parametrize('x_ref, x0', [((1000.0, -100.0), (0.0, 0.0)),
                                       ((6000.0, -2000.0), (0.0, 0.0)),
                                       ((4000.0, -1200.0), (500.0, 100.0))])
def test_the_nominal_model_is_the_certificate_without_the_arguments(x_ref, x0):
    plain = certify(P, x_ref, x0, K0)
    nominal = certify(P, x_ref, x0, K0, uncertainty=None, delay=0)
    assert _without_time(plain.to_dict()) == _without_time(nominal.to_dict())
    assert nominal.uncertainty is None and nominal.delay == 0
    assert 'uncertainty' not in plain.to_dict() and 'delay' not in plain.to_dict(), \
        'a nominal certificate\'s dict must be the one recorded before the model fields'
    pts = DOMAIN[::37]
    np.testing.assert_array_equal(achievable_mask(P, pts, x0, K0),
                                  achievable_mask(P, pts, x0, K0, uncertainty=None, delay=0))


@pytest.mark.parametrize('gain_seed', [None, 3, 11])
def test_no_robust_admission_violates_for_a_grid_of_plants(gain_seed):
    """Brute force over a 5 x 5 grid of the box (its corners included) with the worst V_G of
    every step: no setpoint admitted by the public mask crosses a limit on any grid plant."""
    k = K0 if gain_seed is None else _random_gain(np.random.default_rng(gain_seed))
    pts = _sample(k, 300, 1)
    robust = achievable_mask(P, pts, [0.0, 0.0], k, ts=TS, uncertainty=BOX)
    assert robust.sum() > 20, f'only {robust.sum()} of {pts.shape[0]} admitted: a vacuous test'
    plants = plant_grid(*BOX.r, *BOX.l, 5, 5)
    margin, where = grid_margins(NOM, plants, k, TS, pts[robust], [0.0, 0.0], steps=300, n_vg=3)
    bad = np.flatnonzero(margin < 0.0)
    assert bad.size == 0, (f'{bad.size} robust admissions cross a limit, e.g. {pts[robust][bad[0]]}'
                           f' on plant {plants[int(where[bad[0], 0])]} by {-margin[bad[0]]:.3g} V')


def test_certify_and_the_mask_decide_alike():
    pts = DOMAIN[::97]
    mask = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX)
    one = np.array([certify(P, x, (0.0, 0.0), K0, uncertainty=BOX).admitted for x in pts])
    np.testing.assert_array_equal(mask, one)
    assert mask.any() and not mask.all()


def test_a_robust_certificate_records_the_model_and_is_no_stronger_than_the_exact_one():
    c = certify(P, (1000.0, -100.0), (0.0, 0.0), K0, uncertainty=BOX)
    assert c.admitted and c.uncertainty == BOX.as_tuple() and c.delay == 0
    assert c.to_dict()['uncertainty'] == [list(BOX.r), list(BOX.l), None]
    assert 'every plant' in c.reason and 'mH' in c.reason
    exact = certify(P, (1000.0, -100.0), (0.0, 0.0), K0)
    assert c.u_max_worst >= exact.u_max_worst - 1e-9 and c.u_min_worst <= exact.u_min_worst + 1e-9
    pts = DOMAIN[::13]
    robust = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX)
    exact_m = achievable_mask(P, pts, [0.0, 0.0], K0)
    assert not np.any(robust & ~exact_m), 'the nominal plant is in the box: robust => exact'


def test_a_rejection_names_a_plant_that_the_reference_reproduces():
    pts = _sample(K0, 400, 2)
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    margin, _ = grid_margins(NOM, plants, K0, TS, pts, [0.0, 0.0], steps=150, n_vg=2)
    x_ref = pts[int(np.argmin(margin))]
    assert margin.min() < 0.0
    c = certify(P, x_ref, (0.0, 0.0), K0, uncertainty=BOX)
    assert not c.admitted and c.witness is not None and c.witness.plant is not None, c.reason
    r, l, om = c.witness.plant
    assert BOX.contains(r, l, om, P)
    m, where = grid_margins(NOM, np.array([[r, l, om]]), K0, TS, x_ref[None], [0.0, 0.0],
                            steps=(c.witness.step or 0) + 2, n_vg=2)
    assert m[0] < 0.0, f'the witness plant {c.witness.plant} does not cross a limit: {c.reason}'
    assert f'{l * 1e3:.4g} mH' in c.reason and 'rejected' in c.reason


def test_dropping_the_uncertainty_from_the_walk_is_caught(monkeypatch):
    """The brute force above has teeth through the public mask: with the box's zero-order
    radii and sensitivities removed from every step, some admission crosses a limit."""
    real = rw.cell_linearisation

    def mutated(cells, ts):
        lin = real(cells, ts)
        enc = dataclasses.replace(lin.enc, rho_phi=0.0 * lin.enc.rho_phi,
                                  rho_gb=0.0 * lin.enc.rho_gb)
        return dataclasses.replace(lin, enc=enc, dphi=0.0 * lin.dphi, dgb=0.0 * lin.dgb,
                                   nu_phi=0.0 * lin.nu_phi, nu_gb=0.0 * lin.nu_gb)
    monkeypatch.setattr(rw, 'cell_linearisation', mutated)
    monkeypatch.setattr(rw, '_CACHE', type(rw._CACHE)())
    pts = _sample(K0, 400, 2)
    robust = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX)
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    margin, _ = grid_margins(NOM, plants, K0, TS, pts[robust], [0.0, 0.0], steps=150, n_vg=2)
    assert (margin < 0.0).any(), 'the mutant walk admitted nothing a grid plant breaks'


@pytest.mark.parametrize('kw, match', [
    (dict(uncertainty=(0.1, 0.2)), 'PlantUncertainty'),
    (dict(uncertainty=BOX, mode='steady'), 'only the sampled walk'),
    (dict(uncertainty=BOX, mode='continuous'), 'only the sampled walk'),
    (dict(delay=2), r'delay .* must be in \[0, 1\]'),
    (dict(delay=True), r'delay .* must be an integer'),
    (dict(delay=0.5), r'delay .* must be an integer'),
    (dict(delay=1), r'123\.9 V at rest'),
    (dict(delay=1, envelope=GridEnvelope(vg_measured=110.0, rate=float('inf'))), r'123\.9 V'),
])
def test_models_it_cannot_prove_are_refused_with_the_reason(kw, match):
    with pytest.raises(CertificateError, match=match):
        certify(P, (1000.0, -100.0), (0.0, 0.0), K0, **kw)
    with pytest.raises(CertificateError, match=match):
        achievable_mask(P, DOMAIN[:5], (0.0, 0.0), K0, **kw)


def test_a_gain_that_destabilises_a_plant_of_the_box_is_an_error():
    with pytest.raises(CertificateError, match='does not stabilise'):
        certify(P, (1000.0, -100.0), (0.0, 0.0), -4.0 * K0, uncertainty=BOX)
    with pytest.raises(CertificateError, match='does not stabilise'):
        achievable_mask(P, DOMAIN[:5], (0.0, 0.0), -4.0 * K0, uncertainty=BOX)


def test_plans_under_a_plant_model():
    """A one-segment plan under the box is its own hold and decides as certify; a plan of more
    segments is proved under the model (tests/unit/test_robust_plan.py); plan_transition tries
    the one-step plan first."""
    from inv_certificate import plan_certificate, plan_transition
    x_ref = (1000.0, -100.0)
    pc = plan_certificate(P, ((0, x_ref),), (0.0, 0.0), K0, TS, uncertainty=BOX)
    c = certify(P, x_ref, (0.0, 0.0), K0, uncertainty=BOX)
    assert pc.verified and pc.admitted == c.admitted and pc.uncertainty == BOX.as_tuple()
    assert pc.holds and pc.holds[0].uncertainty == BOX.as_tuple()
    two = plan_certificate(P, ((0, x_ref), (5, (2000.0, -200.0))), (0.0, 0.0), K0, TS,
                           uncertainty=BOX)
    assert len(two.segments) == 2 and two.uncertainty == BOX.as_tuple() and len(two.holds) == 2
    plan = plan_transition(P, x_ref, (0.0, 0.0), K0, ts=TS, uncertainty=BOX)
    assert plan.status == 'direct' and plan.admitted, plan.reason
    bad = (6000.0, -2000.0)
    one = certify(P, bad, (0.0, 0.0), K0, uncertainty=BOX)
    assert not one.admitted and 'R = ' in one.reason, one.reason
    plan = plan_transition(P, bad, (0.0, 0.0), K0, ts=TS, uncertainty=BOX)
    assert plan.status == 'planned' and plan.certificate.verified, plan.reason
    assert plan.certificate.uncertainty == BOX.as_tuple() and len(plan.segments) > 1
    env = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
    plan = plan_transition(P, x_ref, (0.0, 0.0), K0, ts=TS, envelope=env, delay=1)
    assert plan.status == 'direct' and plan.certificate.delay == 1, plan.reason
    with pytest.raises(CertificateError, match='reference in force must be x0'):
        plan_transition(P, x_ref, (0.0, 0.0), K0, ts=TS, envelope=env, delay=1,
                        reference=(500.0, 0.0))
    nominal = plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, ts=TS)
    same = plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, ts=TS, uncertainty=None,
                           delay=0)
    assert nominal.segments == same.segments and nominal.status == same.status


def _band_margin(k, x_ref, plants, env, steps=300):
    """Worst margin (V) over the plants and steps, V_G at candidates of each step's band
    (its ends, the interior minimiser of U and a grid), independently of the package."""
    j = env.steps_since_measurement
    width = env.rate * TS * (np.arange(steps) + j) + env.measurement_error
    lo = np.maximum(P.vg_min, env.vg_measured - width)
    hi = np.minimum(P.vg_max, env.vg_measured + width)
    a0 = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a0 @ x_ref)
    best = np.inf
    for r, l in plants:
        phi, gb, _ = discretised(r, l, P.omega, TS)
        x = np.zeros(2)
        for s in range(steps):
            w = w0 - k @ (x - x_ref)
            vs = np.concatenate([np.linspace(lo[s], hi[s], 7),
                                 [np.sqrt(np.clip(np.hypot(*w), lo[s] ** 2, hi[s] ** 2))]])
            u = np.hypot(w[0] + vs * vs, w[1]) / vs
            best = min(best, float(np.min(P.u_max - u)), float(np.min(u - P.u_min)))
            x = phi @ x + gb @ w
    return best


def test_a_robust_admission_under_an_envelope_keeps_the_limits_on_grid_plants():
    env = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
    pts = DOMAIN[achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=env)]
    with_env = achievable_mask(P, pts, (0.0, 0.0), K0, uncertainty=BOX, envelope=env)
    box_only = achievable_mask(P, pts, (0.0, 0.0), K0, uncertainty=BOX)
    assert not np.any(box_only & ~with_env), 'a narrower V_G model cannot admit less'
    gained = pts[with_env & ~box_only]
    assert gained.shape[0] > 10, f'the envelope gains only {gained.shape[0]} setpoints'
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    rng = np.random.default_rng(4)
    for x in gained[rng.choice(gained.shape[0], min(25, gained.shape[0]), replace=False)]:
        m = _band_margin(K0, x, plants, env)
        assert m >= 0.0, f'{x} admitted under the box and the envelope crosses by {-m:.3g} V'
    c = certify(P, gained[0], (0.0, 0.0), K0, uncertainty=BOX, envelope=env)
    assert c.admitted and c.envelope == env.as_tuple() and 'envelope' in c.reason


# ------------------------------------------------------------------ sensor noise, a box around x0

NOISE = SensorNoise(p=2.0, q=2.0, vg=0.05)
X0_BOX = (20.0, 20.0)


def _noisy_margins(k, pts, plants, box, noise, steps=200, n_seq=4):
    """Worst brute-force margin (V) per setpoint over the plants, the corners of the box of
    initial states around the origin and noise sequences at the corners of the bounds."""
    b = np.asarray(box if box is not None else (0.0, 0.0))
    seqs = (np.zeros((1, steps, 3)) if noise is None
            else noise_sequences(noise.as_tuple(), n_seq, steps, 3)[:, :steps])
    worst = np.full(len(pts), np.inf)
    for sgn in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        for seq in seqs:
            m, _ = grid_margins(NOM, plants, k, TS, pts, b * sgn, steps=steps, n_vg=3,
                                noise_seq=seq)
            worst = np.minimum(worst, m)
    return worst


def test_zero_noise_and_a_zero_box_are_the_robust_walk_without_them():
    pts = DOMAIN[::29]
    base = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX)
    got = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX, noise=SensorNoise(),
                          x0_box=(0.0, 0.0))
    np.testing.assert_array_equal(got, base)
    for x in ((1000.0, -100.0), (6000.0, -2000.0)):
        a = certify(P, x, (0.0, 0.0), K0, uncertainty=BOX)
        b = certify(P, x, (0.0, 0.0), K0, uncertainty=BOX, noise=SensorNoise(), x0_box=(0.0, 0.0))
        assert _without_time(a.to_dict()) == _without_time(b.to_dict()), x


@pytest.mark.parametrize('gain_seed', [None, 3])
def test_no_robust_admission_with_noise_and_a_box_violates(gain_seed):
    k = K0 if gain_seed is None else _random_gain(np.random.default_rng(gain_seed))
    pts = _sample(k, 300, 5)
    mask = achievable_mask(P, pts, [0.0, 0.0], k, uncertainty=BOX, noise=NOISE, x0_box=X0_BOX)
    assert mask.sum() > 20, f'only {mask.sum()} admitted: a vacuous test'
    adm = pts[mask][:40]
    worst = _noisy_margins(k, adm, plant_grid(*BOX.r, *BOX.l, 3, 3), X0_BOX, NOISE)
    assert worst.min() >= 0.0, (f'admitted {adm[np.argmin(worst)]} crosses a limit by '
                                f'{-worst.min():.3g} V on a plant of the box under noise')
    plain = achievable_mask(P, pts, [0.0, 0.0], k, uncertainty=BOX)
    assert not np.any(mask & ~plain), 'noise and a box can only take admissions away'
    c = certify(P, adm[0], (0.0, 0.0), k, uncertainty=BOX, noise=NOISE, x0_box=X0_BOX)
    assert c.admitted and c.noise == NOISE.as_tuple() and c.x0_box == X0_BOX, c.reason
    assert 'sensor noise' in c.reason and '+-(20 W, 20 var)' in c.reason


def test_dropping_the_noise_from_the_robust_walk_is_caught(monkeypatch):
    noise = SensorNoise(p=0.0, q=0.0, vg=0.2)
    pts = _sample(K0, 300, 6)
    real = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX, noise=noise)
    monkeypatch.setattr(rw, '_noise_block',
                        lambda rl, col, o, s, rad, t_rad, z, za: (rad, t_rad, col.nz))
    mutant = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX, noise=noise)
    extra = pts[mutant & ~real]
    assert extra.shape[0] > 0, 'the mutant admits nothing more: the noise term is not used'
    worst = _noisy_margins(K0, extra[:30], plant_grid(*BOX.r, *BOX.l, 2, 2), None, noise)
    assert (worst < 0.0).any(), 'the mutant admitted nothing the noisy brute force breaks'


def test_dropping_the_box_around_x0_from_the_robust_walk_is_caught(monkeypatch):
    box = (0.0, 600.0)
    pts = _sample(K0, 300, 7)
    real = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX, x0_box=box)
    monkeypatch.setattr(rb, '_box_radius', lambda b: 0.0)
    mutant = achievable_mask(P, pts, [0.0, 0.0], K0, uncertainty=BOX, x0_box=box)
    extra = pts[mutant & ~real]
    assert extra.shape[0] > 0, 'the mutant admits nothing more: the box term is not used'
    worst = _noisy_margins(K0, extra[:20], plant_grid(*BOX.r, *BOX.l, 2, 2), box, None)
    assert (worst < 0.0).any(), 'the mutant admitted nothing the box corners break'


def test_a_robust_plan_with_noise_is_proved_under_it():
    """A plan under the box with sensor noise is proved with it and says so (the brute force
    of tests/unit/test_robust_plan_models.py checks it); without noise it is at least as
    strong: the noise only adds to the sets."""
    from inv_certificate import plan_certificate
    segs = ((0, (1000.0, -100.0)), (5, (2000.0, -200.0)))
    noisy = plan_certificate(P, segs, (0.0, 0.0), K0, uncertainty=BOX, noise=NOISE)
    exact = plan_certificate(P, segs, (0.0, 0.0), K0, uncertainty=BOX)
    assert noisy.noise == NOISE.as_tuple() and 'sensor noise' in noisy.reason, noisy.reason
    assert exact.admitted or not noisy.admitted

"""Plans under a plant box from a set of initial states, with sensor noise
(``plan_certificate`` / ``plan_transition`` with ``uncertainty=`` and ``x0_box=`` / ``noise=``).

The reference is ``tests/robust_reference.py`` (``plan_margins``: each plant's matrices by
expm of its block matrix, the law written out with the nominal model on the *measured*
values, U at candidate V_G of every step), independent of the package: it only finds
counterexamples.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import (GridEnvelope, PlantUncertainty, SensorNoise, achievable_mask,
                             certify, plan_certificate, plan_transition)
from inv_certificate import robust as rb
from inv_certificate import robust_plan as rp
from inv_certificate import robust_walk as rw
from inv_certificate.domain import paper_domain
from inv_certificate.envelope import band_sq
from inv_certificate.robust_noise import noise_bounds
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import (box_corners, discretised, noise_sequences,  # noqa: E402
                              plan_margins, plant_grid)

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
BOX = PlantUncertainty.relative(P, r=0.3, l=0.1)
ENV = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
NOISE = SensorNoise(p=2.0, q=2.0, vg=0.05)
X0_BOX = (20.0, 20.0)
DOMAIN = paper_domain()
SEGS = ((0, (1000.0, -100.0)), (5, (2000.0, -300.0)), (12, (3000.0, -600.0)))


def _random_gain(seed):
    rng = np.random.default_rng(seed)
    while True:
        k = K0 + rng.normal(0.0, 0.05, (2, 2))
        if is_stabilising(P, k, TS):
            try:
                rw.robust_loop(P, k, TS, BOX)
            except ValueError:
                continue
            return k


def _ramps(k, n, seed):
    """``n`` plans of 2-4 segments ramping from the origin toward steady-admissible targets."""
    rng = np.random.default_rng(seed)
    steady = DOMAIN[achievable_mask(P, DOMAIN, (0.0, 0.0), k, mode='steady')]
    out = []
    for _ in range(n):
        tgt = steady[rng.integers(steady.shape[0])]
        j = int(rng.integers(2, 5))
        fr = np.sort(rng.uniform(0.2, 1.0, j - 1))
        refs = [tgt * f for f in fr] + [tgt]
        starts = [0] + sorted(rng.choice(np.arange(2, 25), j - 1, replace=False).tolist())
        out.append(tuple((int(s), (float(v[0]), float(v[1]))) for s, v in zip(starts, refs)))
    return out


def _worst(k, segs, plants, x0=(0.0, 0.0), box=None, noise=None, steps=300, n_noise=6,
           nominal=NOM, bands=None):
    """The reference's least margin over the plants, the box's corners (and x0) as true
    initial states, and noise sequences at the corners of the bounds (each start with each)."""
    refs = np.array([v for _, v in segs])
    starts = [s for s, _ in segs]
    x0s = box_corners(x0, box) if box is not None else np.atleast_2d(np.asarray(x0, float))
    seqs = None
    if noise is not None:
        ns = noise_sequences((noise.p, noise.q, noise.vg), n_noise, steps, 1)[:, 1:]
        seqs = np.repeat(ns, x0s.shape[0], axis=0)
        x0s = np.tile(x0s, (n_noise, 1))
    return min(plan_margins(nominal, pl, k, TS, refs, starts, x0s, steps, noise_seqs=seqs,
                            **(bands or {})) for pl in plants)


MODELS = [dict(x0_box=X0_BOX), dict(noise=NOISE), dict(noise=NOISE, x0_box=X0_BOX)]


@pytest.mark.parametrize('gain_seed', [None, 5])
@pytest.mark.parametrize('model', MODELS, ids=['box', 'noise', 'noise+box'])
def test_no_plan_proved_from_a_set_violates_on_a_grid_of_plants(gain_seed, model):
    """Plans of 2-4 segments proved under the box from a box around x0 and/or with sensor
    noise keep every limit on every plant of a 3 x 3 grid (corners included), from every
    corner of the box around x0, under noise sequences at the corners of the bounds, worst
    V_G per step; every U reached lies in the bounds the proof states."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    admitted = 0
    for segs in _ramps(k, 30, 3):
        pc = plan_certificate(P, segs, (0.0, 0.0), k, TS, uncertainty=BOX, holds=False,
                              **model)
        assert pc.uncertainty == BOX.as_tuple()
        assert pc.x0_box == model.get('x0_box')
        assert pc.noise == (None if 'noise' not in model else NOISE.as_tuple())
        if not pc.admitted:
            continue
        admitted += 1
        m = _worst(k, segs, plants, box=model.get('x0_box'), noise=model.get('noise'))
        assert m >= 0.0, f'plan {segs} proved under {model} crosses a limit by {-m:.3g} V'
        inside = _worst(k, segs, plants[::4], box=model.get('x0_box'), noise=model.get('noise'),
                        nominal=dict(NOM, u_min=pc.u_min_worst, u_max=pc.u_max_worst))
        assert inside >= -1e-9, (f'plan {segs}: U leaves the proved [{pc.u_min_worst}, '
                                 f'{pc.u_max_worst}] V by {-inside:.3g} V')
    assert admitted >= 5, f'only {admitted} of 30 plans admitted: a vacuous test'


def test_under_an_envelope_the_proof_from_a_set_holds_too():
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    lo, hi = band_sq(ENV, P, TS)
    bands = dict(d_lo=lo, d_hi=hi)
    admitted = 0
    for segs in _ramps(K0, 12, 8):
        pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False,
                              envelope=ENV, noise=NOISE, x0_box=X0_BOX)
        if pc.admitted:
            admitted += 1
            m = _worst(K0, segs, plants, box=X0_BOX, noise=NOISE, bands=bands)
            assert m >= 0.0, f'plan {segs} crosses a limit by {-m:.3g} V'
    assert admitted >= 3, f'only {admitted} of 12 plans admitted under the envelope'


def test_a_box_around_x0_that_holds_a_crossing_start_is_rejected():
    """The plan is proved from x0; widened until the reference finds a corner of the box
    from which some grid plant crosses a limit, the box is rejected (a walk that ignored
    the box around x0 would admit it: the test has teeth)."""
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    assert plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False).admitted
    for a in (50.0, 100.0, 200.0, 400.0, 800.0, 1600.0):
        if _worst(K0, SEGS, plants, box=(a, a)) < 0.0:
            break
    else:
        pytest.fail('no box around x0 holds a crossing start: pick another plan')
    pc = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False,
                          x0_box=(a, a))
    assert not pc.admitted, f'a corner of +-{a:g} crosses, yet the plan was admitted'


def test_noise_that_breaks_a_plan_is_rejected():
    """As above with sensor noise: the noise bound at which the reference finds a crossing
    is rejected, the plan without it admitted."""
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    assert plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False).admitted
    for n in (0.005, 0.01, 0.02, 0.05, 0.1, 0.2):
        noise = SensorNoise(p=100.0 * n, q=100.0 * n, vg=n)
        if _worst(K0, SEGS, plants, noise=noise, n_noise=12) < 0.0:
            break
    else:
        pytest.fail('no noise bound breaks the plan: pick another plan')
    pc = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False,
                          noise=noise)
    assert not pc.admitted, f'noise {noise} breaks the plan, yet it was admitted'


def _noisy_states(plant, k, x_ref, x0, seq, steps):
    """State after ``steps`` on ``plant`` with measurement errors ``seq`` (steps, 3), the law
    written out (nominal feedforward), V_G held at 110 V (the error dynamics of the state
    under V_G noise depend on it only through 2 V m + m^2, bounded at vg_max by the proof)."""
    phi, gb, ge = discretised(plant[0], plant[1], P.omega, TS)
    a0 = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    b0 = (1.5 / P.l) * np.eye(2)
    w0 = -np.linalg.solve(b0, a0 @ x_ref)
    fd = np.array([1.0, 0.0])
    x = np.asarray(x0, dtype=float).copy()
    vg = 110.0
    for i in range(steps):
        meas = x + seq[i, :2]
        u = k @ x_ref + w0 - k @ meas + fd * (vg + seq[i, 2]) ** 2
        x = phi @ x + gb @ u + ge * vg * vg
    return x


def _noisy_containment(noise, tiny=True):
    """Worst ratio distance / radius of noisy sampled plants' switch states to their cell's
    set (a narrow box, so that the noise's share dominates the set)."""
    unc = PlantUncertainty.relative(P, r=0.01, l=0.005) if tiny else BOX
    rl = rb._loop(P, K0, TS, unc)
    x_ref = np.array([3000.0, -600.0])
    nc = rl.cells.shape[0]
    x0 = np.tile([500.0, -200.0], (nc, 1))
    zr = noise_bounds(P, TS, K0, None, noise)
    seqs = noise_sequences((noise.p, noise.q, noise.vg), 10, 30, 4)[:, 1:]
    worst = 0.0
    for step in (1, 4, 12, 30):
        centres, radii = rp.switch_sets(rl, x_ref, x0, None, step, zr)
        for c in (0, nc - 1):
            cell = rl.cells[c]
            for r, l in ((cell[0][0], cell[1][1]), (cell[0][1], cell[1][0])):
                for seq in seqs:
                    xs = _noisy_states((r, l), K0, x_ref, x0[c], seq, step)
                    worst = max(worst, float(np.hypot(*(xs - centres[c]))) / radii[c])
    return worst


def test_every_noisy_plant_ends_in_its_switch_set():
    """Plants of a cell (two corners) under noise sequences at the corners of the bounds are
    within the cell's switch set with the noise's share; the set is not needlessly wide."""
    worst = _noisy_containment(SensorNoise(p=20.0, q=20.0, vg=0.0))
    assert worst <= 1.0, f'a noisy plant left its switch set: distance / radius = {worst:.4f}'
    assert worst > 0.05, f'switch sets {1 / worst:.0f}x too wide: the test has no teeth'


def test_the_search_plans_from_a_set_and_the_one_step_decides_as_certify():
    """``plan_transition`` under the box from a box around x0 with noise: a direct answer is
    certify's decision; a planned one is proved from the set and keeps the limits."""
    kw = dict(uncertainty=BOX, x0_box=X0_BOX, noise=NOISE)
    c = certify(P, (1000.0, -100.0), (0.0, 0.0), K0, **kw)
    d = plan_transition(P, (1000.0, -100.0), (0.0, 0.0), K0, ts=TS, **kw)
    assert c.admitted and d.status == 'direct' and d.certificate.x0_box == X0_BOX, d.reason
    x = (2450.0, -375.0)
    assert not certify(P, x, (0.0, 0.0), K0, **kw).admitted
    plan = plan_transition(P, x, (0.0, 0.0), K0, ts=TS, **kw)
    assert plan.status == 'planned' and plan.certificate.verified, plan.reason
    cert = plan.certificate
    assert cert.x0_box == X0_BOX and cert.noise == NOISE.as_tuple()
    assert all(h.noise == NOISE.as_tuple() for h in cert.holds)
    m = _worst(K0, plan.segments, plant_grid(*BOX.r, *BOX.l, 3, 3), box=X0_BOX, noise=NOISE)
    assert m >= 0.0, f'the plan found crosses a limit by {-m:.3g} V'


def test_zero_noise_and_a_zero_box_are_the_plan_without_them():
    a = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX)
    b = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, uncertainty=BOX, x0_box=(0.0, 0.0),
                         noise=SensorNoise())
    assert (a.admitted, a.u_min_worst, a.u_max_worst, a.switch_states) == \
        (b.admitted, b.u_min_worst, b.u_max_worst, b.switch_states)
    assert b.x0_box is None and b.noise is None


# --------------------------------------------------------------------------- delay
from robust_reference import delayed_plan_margins, envelope_sequences  # noqa: E402

SEQS = envelope_sequences(NOM, (ENV.vg_measured, ENV.rate, ENV.steps_since_measurement,
                                ENV.measurement_error), TS, 16, 250, 0)


def _delayed_worst(k, segs, plant=(P.r, P.l), box=None, noise=None, nominal=NOM):
    """The delayed reference's least margin: the true initial state and the state the command
    in force before step 0 holds at pairs of the box's corners (and x0), 16 V_G sequences of
    the envelope, each with a noise sequence at the corners of the bounds."""
    refs = np.array([v for _, v in segs])
    starts = [s for s, _ in segs]
    pts = box_corners((0.0, 0.0), box) if box is not None else np.zeros((1, 2))
    pairs = [(a, b) for a in range(len(pts)) for b in range(len(pts)) if a == b or a * b == 0
             or (a + b) % 3 == 0]
    x0s = pts[[a for a, _ in pairs]]
    holds = pts[[b for _, b in pairs]]
    ns = None
    if noise is not None:
        ns = noise_sequences((noise.p, noise.q, noise.vg), SEQS.shape[0], SEQS.shape[1] - 1, 2)
    return delayed_plan_margins(nominal, plant, k, TS, refs, starts, x0s, holds, SEQS, ns)


@pytest.mark.parametrize('gain_seed', [None, 5])
@pytest.mark.parametrize('model', MODELS, ids=['box', 'noise', 'noise+box'])
def test_no_delayed_plan_proved_from_a_set_violates(gain_seed, model):
    """Delayed plans of 2-4 segments proved with a box around x0 and/or sensor noise keep
    the limits from the box's corners (true state and held state), under 16 V_G sequences of
    the envelope with noise sequences at the corners of the bounds; U stays in the proved
    bounds."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    admitted = 0
    for segs in _ramps(k, 30, 5):
        pc = plan_certificate(P, segs, (0.0, 0.0), k, TS, envelope=ENV, delay=1, holds=False,
                              **model)
        assert pc.delay == 1 and pc.x0_box == model.get('x0_box')
        assert pc.noise == (None if 'noise' not in model else NOISE.as_tuple())
        if not pc.admitted:
            continue
        admitted += 1
        m = _delayed_worst(k, segs, box=model.get('x0_box'), noise=model.get('noise'))
        assert m >= 0.0, f'delayed plan {segs} proved under {model} crosses by {-m:.3g} V'
        inside = _delayed_worst(k, segs, box=model.get('x0_box'), noise=model.get('noise'),
                                nominal=dict(NOM, u_min=pc.u_min_worst, u_max=pc.u_max_worst))
        assert inside >= -1e-9, f'{segs}: U leaves the proved bounds by {-inside:.3g} V'
    assert admitted >= 5, f'only {admitted} of 30 delayed plans admitted: a vacuous test'


def test_noise_or_a_box_that_breaks_a_delayed_plan_is_rejected():
    """The delayed plan proved with exact measurements from x0; the noise bound (and the
    box) at which the delayed reference finds a crossing is rejected (a walk that ignored
    them would admit it)."""
    segs = SEGS
    assert plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1,
                            holds=False).admitted
    for n in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6):
        noise = SensorNoise(p=100.0 * n, q=100.0 * n, vg=n)
        if _delayed_worst(K0, segs, noise=noise) < 0.0:
            break
    else:
        pytest.fail('no noise bound breaks the delayed plan: pick another plan')
    pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1, holds=False,
                          noise=noise)
    assert not pc.admitted, f'noise {noise} breaks the delayed plan, yet it was admitted'
    for a in (100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0):
        if _delayed_worst(K0, segs, box=(a, a)) < 0.0:
            break
    else:
        pytest.fail('no box breaks the delayed plan: pick another plan')
    pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1, holds=False,
                          x0_box=(a, a))
    assert not pc.admitted, f'a box of +-{a:g} breaks the delayed plan, yet it was admitted'


def test_a_delayed_plan_from_a_set_is_searched_and_its_holds_carry_the_noise():
    kw = dict(envelope=ENV, delay=1, noise=NOISE, x0_box=X0_BOX)
    pc = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, **kw)
    assert len(pc.holds) == 3 and all(h.noise == NOISE.as_tuple() and h.delay == 1
                                      for h in pc.holds)
    one = plan_certificate(P, ((0, (2000.0, -300.0)),), (0.0, 0.0), K0, TS, **kw)
    c = certify(P, (2000.0, -300.0), (0.0, 0.0), K0, **kw)
    assert one.admitted == c.admitted and one.u_max_worst == c.u_max_worst
    for tgt in ((3000.0, -600.0), (4000.0, -1000.0), (2450.0, -375.0)):
        plan = plan_transition(P, tgt, (0.0, 0.0), K0, ts=TS, **kw)
        assert plan.certificate.delay == 1 and plan.certificate.noise == NOISE.as_tuple()
        if plan.status in ('planned', 'direct'):
            assert plan.certificate.verified
            m = _delayed_worst(K0, plan.segments, box=X0_BOX, noise=NOISE)
            assert m >= 0.0, f'the delayed plan found crosses a limit by {-m:.3g} V'


# --------------------------------------------------------------------------- box and delay
L5 = PlantUncertainty.relative(P, r=0.0, l=0.05)


@pytest.mark.parametrize('gain_seed, unc, model', [
    (None, L5, {}), (5, L5, {}), (None, BOX, {}),
    (None, L5, dict(noise=SensorNoise(p=1.0, q=1.0, vg=0.02), x0_box=(10.0, 10.0))),
    (5, L5, dict(x0_box=X0_BOX))],
    ids=['shipped-L5', 'random-L5', 'shipped-box', 'shipped-L5-noise+box', 'random-L5-box'])
def test_no_plan_proved_under_the_box_and_the_delay_violates(gain_seed, unc, model):
    """Plans of 2-4 segments proved for every plant of the box with one period of delay (and
    sensor noise / a box around x0) keep the limits on a 3 x 3 grid of plants (corners
    included) under 16 V_G sequences of the envelope (the delayed reference, the true plant's
    own expm; the box's corners as true and held states, noise at the corners of the
    bounds); U stays in the proved bounds on them."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    plants = plant_grid(*unc.r, *unc.l, 3, 3)
    admitted = 0
    grid = dict(box=model.get('x0_box'), noise=model.get('noise'))
    for segs in _ramps(k, 24 if model else 16, 5):
        pc = plan_certificate(P, segs, (0.0, 0.0), k, TS, envelope=ENV, delay=1, holds=False,
                              uncertainty=unc, **model)
        assert pc.delay == 1 and pc.uncertainty == unc.as_tuple()
        assert pc.x0_box == model.get('x0_box')
        if not pc.admitted:
            continue
        admitted += 1
        for pl in plants:
            m = _delayed_worst(k, segs, plant=pl, **grid)
            assert m >= 0.0, f'plan {segs} proved crosses by {-m:.3g} V on the plant {pl}'
            inside = _delayed_worst(k, segs, plant=pl, **grid,
                                    nominal=dict(NOM, u_min=pc.u_min_worst, u_max=pc.u_max_worst))
            assert inside >= -1e-9, f'{segs}: U leaves the proved bounds on {pl}'
    assert admitted >= 3, f'only {admitted} plans admitted under both: a vacuous test'


def test_under_both_a_switch_re_expresses_every_plant_s_deviation():
    """The same reference in two segments is the reference held: proved alike (the switch's
    re-expression around the plants' equilibria only adds to the disc), and a plan whose
    switch the walk forgot to re-express would be judged around the wrong equilibrium: the
    plan to a far reference after a near one is bounded by what the plants reach."""
    segs = ((0, (2000.0, -300.0)), (7, (2000.0, -300.0)))
    dup = plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1,
                           uncertainty=L5, holds=False)
    one = certify(P, (2000.0, -300.0), (0.0, 0.0), K0, envelope=ENV, delay=1, uncertainty=L5)
    assert dup.admitted == one.admitted
    assert dup.u_max_worst >= one.u_max_worst - 1e-9 and dup.u_min_worst <= one.u_min_worst + 1e-9
    far = ((0, (500.0, -50.0)), (4, (3500.0, -800.0)))
    pc = plan_certificate(P, far, (0.0, 0.0), K0, TS, envelope=ENV, delay=1, uncertainty=L5,
                          holds=False)
    worst = min(_delayed_worst(K0, far, plant=pl, nominal=dict(NOM, u_min=pc.u_min_worst,
                                                                u_max=pc.u_max_worst))
                for pl in plant_grid(*L5.r, *L5.l, 3, 3))
    assert worst >= -1e-9, f'U leaves the proved bounds by {-worst:.3g} V'


def test_a_plan_under_both_is_searched_with_holds_under_both():
    kw = dict(envelope=ENV, delay=1, uncertainty=L5)
    pc = plan_certificate(P, SEGS, (0.0, 0.0), K0, TS, **kw)
    assert pc.verified and len(pc.holds) == 3, pc.reason
    assert all(h.delay == 1 and h.uncertainty == L5.as_tuple() for h in pc.holds)
    h0 = certify(P, SEGS[0][1], (0.0, 0.0), K0, **kw)
    assert pc.holds[0].admitted == h0.admitted and pc.holds[0].u_max_worst == h0.u_max_worst
    for tgt in ((4000.0, -1000.0), (2450.0, -375.0), (5000.0, -1200.0)):
        plan = plan_transition(P, tgt, (0.0, 0.0), K0, ts=TS, **kw)
        assert plan.certificate.delay == 1 and plan.certificate.uncertainty == L5.as_tuple()
        if plan.status == 'planned':
            assert plan.certificate.verified
            for pl in plant_grid(*L5.r, *L5.l, 3, 3):
                assert _delayed_worst(K0, plan.segments, plant=pl) >= 0.0


def test_under_both_every_plant_of_a_cell_stays_in_its_set_across_the_switches(monkeypatch):
    """V_G held: every exact plant of a cell (corners and centre) has its offset at each step
    of a plan within the disc around the first-order point of the walk's set for that plant,
    less the V_G changes' share, before and after each switch (the re-expression of the centre
    transient, of its sensitivities and of the remainder around the new equilibria)."""
    from inv_certificate import robust_delay as rd
    from robust_reference import delayed_plan_offsets
    dl = rd.robust_delay_loop(P, K0, TS, L5, (8, 8, 1))
    refs = np.array([[500.0, -50.0], [2500.0, -500.0], [1500.0, -200.0]])
    starts = [0, 6, 19]
    seen = []
    real = rw._zono_extremes

    def spy(w1, w2, gens, rad, d_min, d_max):
        if np.ndim(w1) == 2 and np.shape(w1)[1] == dl.f.shape[0] and np.shape(w1)[0] > 1:
            seen.append((np.stack([w1, w2], -1),
                         [np.stack(np.broadcast_arrays(a, b), -1) for a, b in gens],
                         np.array(rad)))
        return real(w1, w2, gens, rad, d_min, d_max)
    monkeypatch.setattr(rw, '_zono_extremes', spy)
    tr = {}
    rd.robust_delayed_walk(dl, P, TS, ENV, refs[None], np.zeros((1, 2)), eps=1e-6, trace=tr,
                           starts=starts)
    monkeypatch.setattr(rw, '_zono_extremes', real)
    centre = np.concatenate([b[0] for b in seen])
    gens = [np.concatenate([b[1][i] for b in seen]) for i in range(len(seen[0][1]))]
    rad = np.concatenate([b[2] for b in seen])
    steps = centre.shape[0]
    assert steps > starts[-1] + 4, f'only {steps} steps walked with every cell'
    enc = dl.rl.lin.enc
    worst = 0.0
    for c in range(0, dl.f.shape[0], 7):
        cell = dl.rl.cells[c]
        own = rad[:, c] - tr['d_step'][c, :steps] * (1.0 + 1e-10)
        for r, l in [(r, l) for r in cell[0] for l in cell[1]] + [tuple(cell[:2].mean(axis=1))]:
            t = [(r / l - enc.a[c]) / dl.rl.rho[c, 0], (1.0 / l - enc.m[c]) / dl.rl.rho[c, 1]]
            point = centre[:, c] + sum(ti * g[:, c] for ti, g in zip(t, gens))
            off = delayed_plan_offsets(NOM, (r, l), K0, TS, refs, starts, np.zeros(2),
                                       np.zeros(2), np.full(steps + 1, 110.0))
            dist = np.hypot(*(off - point).T)
            assert np.all(dist <= own + 1e-6), (f'cell {c} plant {(r, l)}: offset '
                                                 f'{(dist - own).max():.4g} V^2 outside its set '
                                                 f'at step {int(np.argmax(dist - own))}')
            worst = max(worst, float(np.max(dist / own)))
    assert worst > 0.02, f'the disc is {1 / worst:.0f}x the remainder: no teeth'


# --------------------------------------------------------------------------- certify: all
from robust_reference import delayed_margins  # noqa: E402


def _all_worst(k, x_refs, unc, box=None, noise=None, plants=None):
    """The delayed reference's least margin per setpoint over a grid of plants, pairs of the
    box's corners (true state, held state) and 16 V_G sequences with noise at the corners."""
    plants = plant_grid(*unc.r, *unc.l, 3, 3) if plants is None else plants
    pts = box_corners((0.0, 0.0), box) if box is not None else np.zeros((1, 2))
    pairs = [(a, b) for a in range(len(pts)) for b in range(len(pts)) if a * b == 0 or a == b]
    ns = None
    if noise is not None:
        ns = noise_sequences((noise.p, noise.q, noise.vg), SEQS.shape[0], SEQS.shape[1] - 1, 2)
    best = np.full(len(x_refs), np.inf)
    for pl in plants:
        for a, b in pairs:
            best = np.minimum(best, delayed_margins(NOM, pl, k, TS, x_refs, pts[a], pts[b],
                                                    SEQS, ns))
    return best


@pytest.mark.parametrize('gain_seed', [None, 5])
@pytest.mark.parametrize('model', MODELS, ids=['box', 'noise', 'noise+box'])
def test_certify_under_the_box_the_delay_and_noise_or_a_box_around_x0(gain_seed, model):
    """certify and achievable_mask with a plant box, one period of delay and sensor noise
    and/or a box around x0: the same decision, and no admission crosses a limit on a 3 x 3
    grid of plants from the corners of the box under noisy V_G sequences of the envelope."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    kw = dict(envelope=ENV, delay=1, uncertainty=L5, **model)
    rng = np.random.default_rng(9)
    pts = DOMAIN[rng.choice(DOMAIN.shape[0], 400, replace=False)]
    mask = achievable_mask(P, pts, (0.0, 0.0), k, **kw)
    adm = pts[mask]
    assert adm.shape[0] >= 5, f'only {adm.shape[0]} of 400 admitted: a vacuous test'
    for x in adm[:6]:
        c = certify(P, x, (0.0, 0.0), k, **kw)
        assert c.admitted and c.uncertainty == L5.as_tuple() and c.delay == 1, c.reason
    for x in pts[~mask][:6]:
        assert not certify(P, x, (0.0, 0.0), k, **kw).admitted
    worst = _all_worst(k, adm[:30], L5, model.get('x0_box'), model.get('noise'))
    assert np.all(worst >= 0.0), f'{int(np.sum(worst < 0))} admissions cross a limit'
    less = achievable_mask(P, pts, (0.0, 0.0), k, envelope=ENV, delay=1, uncertainty=L5)
    assert not np.any(mask & ~less), 'noise or a box admitted what exact measurements did not'


def test_the_walk_under_both_without_the_noise_and_box_discs_admits_what_they_break(
        monkeypatch):
    """A box that does not hold the nominal plant (no nominal filter): without its noise and
    box discs the walk admits setpoints that the brute force breaks; with them, none."""
    from inv_certificate import robust_delay as rd
    off = PlantUncertainty(r=(P.r, P.r), l=(P.l * 1.01, P.l * 1.06))
    noise, box = SensorNoise(p=20.0, q=20.0, vg=0.3), (300.0, 300.0)
    kw = dict(envelope=ENV, delay=1, uncertainty=off, noise=noise, x0_box=box)
    rng = np.random.default_rng(2)
    pts = DOMAIN[rng.choice(DOMAIN.shape[0], 600, replace=False)]
    real = achievable_mask(P, pts, (0.0, 0.0), K0, **kw)
    real_nd = rd._noise_and_box
    monkeypatch.setattr(rd, '_noise_and_box', lambda *a: (None, None, None))
    mutant = achievable_mask(P, pts, (0.0, 0.0), K0, **kw)
    monkeypatch.setattr(rd, '_noise_and_box', real_nd)
    extra = pts[mutant & ~real]
    assert extra.shape[0] > 0, 'the mutant admits nothing more: the discs are not used'
    worst = _all_worst(K0, extra[:20], off, box, noise, plants=plant_grid(*off.r, *off.l, 1, 2))
    assert (worst < 0.0).any(), 'the mutant admitted nothing the brute force breaks'
    if real.any():                    # and what the walk with them admits holds
        ok = _all_worst(K0, pts[real][:20], off, box, noise,
                        plants=plant_grid(*off.r, *off.l, 1, 3))
        assert np.all(ok >= 0.0), f'{int(np.sum(ok < 0))} admissions off the nominal cross'


def test_under_both_a_box_around_x0_moves_every_plant_within_its_share():
    """The true initial state ``x0 + a`` and the command in force holding ``x0 + b`` (corners
    of the box): on exact plants of a cell (corners and centre) the offsets move from those of
    ``a = b = 0`` by at most the share the walk adds for the box at each step."""
    from inv_certificate import robust_delay as rd
    from robust_reference import delayed_offsets
    dl = rd.robust_delay_loop(P, K0, TS, L5, (8, 8, 1))
    box = (50.0, 50.0)
    per, _tail, _sup = rd._noise_and_box(dl, P, TS, ENV, None, box)
    steps = 150
    x_ref = np.array([3000.0, -600.0])
    vg = np.full(steps + 1, 110.0)
    corners = box_corners((0.0, 0.0), box, centre=False)
    worst = 0.0
    for c in range(0, dl.f.shape[0], 9):
        cell = dl.rl.cells[c]
        for plant in [(r, l) for r in cell[0] for l in cell[1]] + [tuple(cell[:2].mean(axis=1))]:
            base = delayed_offsets(NOM, plant, K0, TS, x_ref, np.zeros(2), np.zeros(2), vg)
            for a in corners:
                for b in corners:
                    off = delayed_offsets(NOM, plant, K0, TS, x_ref, a, b, vg)
                    ratio = np.hypot(*(off - base).T) / per[c, :steps]
                    assert np.all(ratio <= 1.0), (f'cell {c} plant {plant}: the box moves the '
                                                  f'offset {ratio.max():.3g} x its share')
                    worst = max(worst, float(ratio.max()))
    assert worst > 0.2, f'the share is {1 / worst:.0f}x the motion: no teeth'

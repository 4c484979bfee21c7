"""Plans of several segments under ``uncertainty=`` and ``delay=1`` (inv_certificate.robust_plan).

References, independent of the package: ``tests/robust_reference.py`` (each plant's matrices by
expm of its block matrix, the law written out with the nominal model, U at candidate V_G of
every step) for the box; for the delay the delayed loop simulated here with the same
matrices under adversarial V_G sequences that keep the envelope. They only find
counterexamples.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import (GridEnvelope, PlantUncertainty, achievable_mask, certify,
                             plan_certificate, plan_transition)
from inv_certificate import robust as rb
from inv_certificate import robust_plan as rp
from inv_certificate import robust_walk as rw
from inv_certificate.domain import paper_domain
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import (discretised, offset_margin, plant_grid,  # noqa: E402
                              schedule_states)

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
BOX = PlantUncertainty.relative(P, r=0.3, l=0.1)
ENV = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
DOMAIN = paper_domain()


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


def _ramps(k, n, seed, unc=BOX):
    """``n`` plans of 2-4 segments ramping from the origin toward steady-admissible targets
    (references on the segment to the target, switch steps random)."""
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


def _plan_margin(k, segs, plants, x0=(0.0, 0.0), steps=400, d_lo=None, d_hi=None):
    refs = np.array([v for _, v in segs])
    starts = [s for s, _ in segs]
    return min(offset_margin(NOM, schedule_states(NOM, pl, k, TS, refs, starts, x0, steps)[1],
                             d_lo=d_lo, d_hi=d_hi) for pl in plants)


@pytest.mark.parametrize('gain_seed, envelope', [(None, None), (5, None), (None, ENV)])
def test_no_robust_plan_admission_violates_on_a_grid_of_plants(gain_seed, envelope):
    """Plans of 2-4 segments proved under the box (and under a V_G envelope) keep every limit
    on every plant of a 5 x 5 grid of it (corners included), worst V_G of every step (in its
    band); and the bounds the proof states hold every U the reference reaches."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    plants = plant_grid(*BOX.r, *BOX.l, 5, 5)
    bands = {}
    if envelope is not None:
        from inv_certificate.envelope import band_sq
        lo, hi = band_sq(envelope, P, TS)
        bands = dict(d_lo=np.concatenate([lo, np.full(400, P.d_min)]),
                     d_hi=np.concatenate([hi, np.full(400, P.d_max)]))
    admitted = 0
    for segs in _ramps(k, 40, 3):
        pc = plan_certificate(P, segs, (0.0, 0.0), k, TS, uncertainty=BOX, holds=False,
                              envelope=envelope)
        assert pc.uncertainty == BOX.as_tuple() and len(pc.segments) == len(segs)
        if not pc.admitted:
            continue
        admitted += 1
        m = _plan_margin(k, segs, plants, **bands)
        assert m >= 0.0, f'robustly admitted plan {segs} crosses a limit by {-m:.3g} V'
        refs = np.array([v for _, v in segs])
        for pl in plants[::6]:
            ws = schedule_states(NOM, pl, k, TS, refs, [s for s, _ in segs], (0.0, 0.0), 300)[1]
            lo = offset_margin(dict(NOM, u_min=pc.u_min_worst, u_max=pc.u_max_worst), ws,
                               **bands)
            assert lo >= -1e-9, f'plan {segs}: U leaves the proved [{pc.u_min_worst}, ' \
                                f'{pc.u_max_worst}] V by {-lo:.3g} V on plant {pl}'
    assert admitted >= 5, f'only {admitted} of 40 plans admitted: a vacuous test'


def _containment(monkey=None):
    """Worst ratio distance / radius of sampled plants' switch states to their cell's set."""
    rl = rb._loop(P, K0, TS, BOX)
    rng = np.random.default_rng(7)
    x_ref = np.array([3000.0, -600.0])
    nc = rl.cells.shape[0]
    x0 = np.tile([500.0, -200.0], (nc, 1)) + rng.normal(0.0, 50.0, (nc, 2))
    r0 = np.full(nc, 40.0)
    worst = 0.0
    for step in (1, 3, 9, 20):
        centres, radii = rp.switch_sets(rl, x_ref, x0, r0, step)
        for c in range(nc):
            cell = rl.cells[c]
            for _ in range(6):
                r = rng.uniform(*cell[0])
                l = rng.uniform(*cell[1])
                if _ == 0:
                    r, l = cell[0][0], cell[1][1]
                ang = rng.uniform(0, 2 * np.pi)
                start = x0[c] + r0[c] * np.array([np.cos(ang), np.sin(ang)])
                xs, _ws = schedule_states(NOM, (r, l), K0, TS, x_ref[None], [0], start, step)
                worst = max(worst, float(np.hypot(*(xs[step] - centres[c]))) / radii[c])
    return worst


def test_every_plant_of_a_cell_ends_in_its_switch_set():
    """From every point of a cell's disc (its boundary sampled), every sampled plant of the
    cell (a corner included) is within the cell's switch set at the switch."""
    worst = _containment()
    assert worst <= 1.0, f'a plant left its switch set: distance / radius = {worst:.4f}'
    assert worst > 0.05, f'switch sets {1 / worst:.0f}x too wide: the test has no teeth'


def test_dropping_the_initial_set_or_the_spread_breaks_a_switch_set(monkeypatch):
    real = rw._rows

    def no_x0_set(rl, x_refs, x0, x0_rad=None):
        return real(rl, x_refs, x0, None)
    monkeypatch.setattr(rw, '_rows', no_x0_set)
    assert _containment() > 1.0, 'ignoring the disc of initial states went unnoticed'
    monkeypatch.setattr(rw, '_rows', real)
    real_sets = rp.switch_sets
    monkeypatch.setattr(rp, 'switch_sets',
                        lambda *a: (real_sets(*a)[0], 0.5 * real_sets(*a)[1]))
    assert _containment() > 1.0, 'halving the switch sets went unnoticed'


def test_the_walk_from_a_disc_is_no_stronger_than_from_a_point_of_it(monkeypatch):
    """A setpoint admitted from x0 but rejected (with a witness plant) from a state x1: the
    walk from the disc around x0 through x1 rejects it (a mutant ignoring the disc admits)."""
    rl = rb._loop(P, K0, TS, BOX)
    x_ref = np.array([2000.0, -300.0])
    assert certify(P, x_ref, (0.0, 0.0), K0, uncertainty=BOX).admitted
    x1 = None
    for a in np.linspace(200.0, 4000.0, 20):
        c = certify(P, x_ref, (-a, a), K0, uncertainty=BOX)
        if not c.admitted and c.witness is not None:
            x1 = np.array([-a, a])
            break
    assert x1 is not None, 'no rejected start found: pick another setpoint'
    res = rw.robust_walk(rl, x_ref[None], np.zeros(2), x0_rad=np.array([np.hypot(*x1)]))
    assert not res.admitted[0], 'the disc holds a start that crosses, yet it was admitted'
    monkeypatch.setattr(rw, '_rows', lambda rl_, xr, x0, x0_rad=None: _plain_rows(rl_, xr, x0))
    mutant = rw.robust_walk(rl, x_ref[None], np.zeros(2), x0_rad=np.array([np.hypot(*x1)]))
    assert mutant.admitted[0], 'the mutant (disc ignored) should admit: the test has no teeth'


_plain_rows = rw._rows


def test_a_finite_segment_is_decided_on_its_steps_only():
    """A segment's horizon walk does not need the steady set: references whose steady state
    crosses a limit can be held for a few steps, not forever; the reference agrees on those
    steps for every grid plant."""
    rl = rb._loop(P, K0, TS, BOX)
    rng = np.random.default_rng(2)
    refs = DOMAIN[~achievable_mask(P, DOMAIN, (0.0, 0.0), K0, mode='steady')]
    x0 = 1.3 * refs                         # the feedback pulls the offset back inside
    full = rw.robust_walk(rl, refs, x0)
    short = rw.robust_walk(rl, refs, x0, horizon=3)
    only_short = np.flatnonzero(short.admitted & (full.why == rw.WHY_STEADY))
    assert only_short.size > 0, 'no reference admitted for 3 steps only: pick another start'
    assert not np.any(full.admitted & ~short.admitted), 'a horizon walk is stronger than full'
    plants = plant_grid(*BOX.r, *BOX.l, 3, 3)
    for i in rng.choice(only_short, min(10, only_short.size), replace=False):
        m = _plan_margin(K0, ((0, tuple(refs[i])),), plants, x0=x0[i], steps=3)
        assert m >= 0.0, f'{refs[i]} admitted for 3 steps from {x0[i]} crosses by {-m:.3g} V'


def test_a_plan_rejection_names_a_plant_the_reference_reproduces():
    for segs in _ramps(K0, 60, 11):
        pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, uncertainty=BOX, holds=False)
        if pc.admitted or pc.witness is None or pc.witness.step is None:
            continue
        w = pc.witness
        r, l, _om = w.plant
        assert BOX.contains(r, l, P.omega, P)
        refs = np.array([v for _, v in segs])
        ws = schedule_states(NOM, (r, l), K0, TS, refs, [s for s, _ in segs], (0.0, 0.0),
                             w.step + 1)[1]
        u = np.hypot(ws[w.step, 0] + w.vg ** 2, ws[w.step, 1]) / w.vg
        assert abs(u - w.u) < 1e-6 and (u > P.u_max or u < P.u_min), (segs, w, u)
        assert 'R = ' in pc.reason
        return
    pytest.fail('no plan rejection with a witness among 60 ramps')


def test_holds_and_the_controller_view_under_the_box():
    """Each hold is its reference held forever from the plan's switch sets under the box; a
    proved plan's holds are proved; the search finds plans that need several segments."""
    segs = ((0, (1000.0, -100.0)), (5, (2000.0, -300.0)), (12, (3000.0, -600.0)))
    pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, uncertainty=BOX)
    assert pc.admitted and pc.verified, pc.reason
    assert len(pc.holds) == 3 and all(h.uncertainty == BOX.as_tuple() for h in pc.holds)
    assert len(pc.switch_states) == 3 and pc.switch_states[0] == (0.0, 0.0)
    m = _plan_margin(K0, segs, plant_grid(*BOX.r, *BOX.l, 5, 5))
    assert m >= 0.0
    x = (2450.0, -375.0)
    assert not certify(P, x, (0.0, 0.0), K0, uncertainty=BOX).admitted
    plan = plan_transition(P, x, (0.0, 0.0), K0, ts=TS, uncertainty=BOX)
    assert plan.status == 'planned' and plan.certificate.verified, plan.reason
    assert _plan_margin(K0, plan.segments, plant_grid(*BOX.r, *BOX.l, 5, 5)) >= 0.0


# --------------------------------------------------------------------------- delay


def _delay_sequences(n, steps, seed):
    rng = np.random.default_rng(seed)
    j = ENV.steps_since_measurement
    width = ENV.measurement_error + ENV.rate * TS * np.abs(np.arange(-1, steps) + j)
    lo = np.maximum(P.vg_min, ENV.vg_measured - width)
    hi = np.minimum(P.vg_max, ENV.vg_measured + width)
    rts = ENV.rate * TS
    out = np.empty((n, steps + 1))
    for s in range(n):
        v = (lo[0], hi[0], ENV.vg_measured, lo[0])[s] if s < 4 else rng.uniform(lo[0], hi[0])
        period = int(rng.integers(1, 8))
        out[s, 0] = v
        for i in range(1, steps + 1):
            step = (-rts, rts, rts if (i // period) % 2 else -rts, rng.uniform(-rts, rts))[s % 4]
            out[s, i] = v = min(max(v + step, lo[i], v - rts), hi[i], v + rts)
    return out


SEQS = _delay_sequences(16, 300, 0)


def _delayed_plan_u(segs, x0=(0.0, 0.0), seqs=SEQS):
    """(n, steps) U of the delayed loop on the nominal plant for a plan (command of step k
    computed with the reference in force at k, applied over k + 1; before step 0 the command
    holding x0), written out independently."""
    phi, gb, ge = discretised(P.r, P.l, P.omega, TS)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    ff = lambda v: -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ np.asarray(v))  # noqa: E731
    refs = np.array([v for _, v in segs])
    starts = [s for s, _ in segs]
    d = seqs * seqs
    n = seqs.shape[0]
    x = np.tile(np.asarray(x0, dtype=float), (n, 1))
    u_app = ff(x0)[None, :] + np.column_stack([d[:, 0], np.zeros(n)])
    us = []
    for i in range(1, seqs.shape[1]):
        j = int(np.searchsorted(starts, i - 1, side='right')) - 1
        u_new = ff(refs[j])[None, :] - (x - refs[j]) @ K0.T + np.column_stack([d[:, i],
                                                                                np.zeros(n)])
        us.append(np.hypot(u_app[:, 0], u_app[:, 1]) / seqs[:, i])
        x = x @ phi.T + u_app @ gb.T + np.outer(d[:, i], ge)
        u_app = u_new
    return np.array(us).T


def test_no_delayed_plan_admission_violates_under_adversarial_sequences():
    """Delayed plans of 2-4 segments proved keep the limits under every sequence tried, and
    every U reached lies in the bounds the proof states (a walk that missed the switches'
    re-expression would not bound them)."""
    admitted = 0
    for segs in _ramps(K0, 40, 5):
        pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1, holds=False)
        assert pc.delay == 1
        if not pc.admitted:
            continue
        admitted += 1
        u = _delayed_plan_u(segs)
        assert u.max() <= P.u_max and u.min() >= P.u_min, f'delay-admitted {segs} crosses'
        assert u.max() <= pc.u_max_worst + 1e-9 and u.min() >= pc.u_min_worst - 1e-9, \
            (f'{segs}: U in [{u.min()}, {u.max()}] V outside the proved '
             f'[{pc.u_min_worst}, {pc.u_max_worst}] V')
    assert admitted >= 5, f'only {admitted} of 40 delayed plans admitted: a vacuous test'


def test_delayed_holds_and_one_segment_decide_as_certify():
    segs = ((0, (1000.0, -100.0)), (5, (2000.0, -300.0)), (12, (3000.0, -600.0)))
    pc = plan_certificate(P, segs, (0.0, 0.0), K0, TS, envelope=ENV, delay=1)
    assert pc.admitted and pc.verified and len(pc.holds) == 3, pc.reason
    assert all(h.delay == 1 for h in pc.holds)
    one = plan_certificate(P, ((0, (2000.0, -300.0)),), (0.0, 0.0), K0, TS, envelope=ENV,
                           delay=1)
    c = certify(P, (2000.0, -300.0), (0.0, 0.0), K0, envelope=ENV, delay=1)
    assert one.admitted == c.admitted and one.u_max_worst == c.u_max_worst
    from inv_certificate import delay as dl
    res = dl.delayed_walk(P, K0, TS, ENV, np.array([[[2000.0, -300.0]]]), np.zeros((1, 2)),
                          eps=1e-6, starts=[0])
    assert res.hi[0] == c.u_max_worst and res.lo[0] == c.u_min_worst


def test_the_fallback_is_proved_under_the_model_or_refused():
    """The nominal fallback's schedule proved under the box (every plant from its switch
    sets) and under the delay; whatever verifies keeps the limits on the grid plants."""
    from inv_certificate import fallback_plan
    x0 = (6000.0, -2500.0)
    nominal = fallback_plan(P, x0, K0, ts=TS)
    same = fallback_plan(P, x0, K0, ts=TS, uncertainty=None, delay=0)
    assert nominal.segments == same.segments and nominal.status == same.status
    fb = fallback_plan(P, x0, K0, ts=TS, uncertainty=BOX)
    assert fb.certificate.uncertainty == BOX.as_tuple()
    assert fb.certificate.fallback_steps == nominal.certificate.fallback_steps
    if fb.status != 'not_found':
        assert fb.certificate.verified
        assert _plan_margin(K0, fb.segments, plant_grid(*BOX.r, *BOX.l, 5, 5), x0=x0) >= 0.0
    else:
        assert not fb.certificate.verified and fb.segments == ()
    fd = fallback_plan(P, x0, K0, ts=TS, envelope=ENV, delay=1)
    assert fd.certificate.delay == 1
    assert fd.status == 'not_found' or fd.certificate.verified


@pytest.mark.parametrize('steps', [1, 7, 20])
def test_the_state_set_holds_every_plant_of_the_box(steps):
    """``state_set``: the box of the state ``steps`` periods after an exact state, under a
    schedule with a switch at step 7, holds the state of every plant of a 9 x 9 grid of the
    box (corners included), simulated independently (``schedule_states``); it is not
    needlessly wide (a grid plant is within 30 % of its half widths of an edge)."""
    x = np.array([300.0, -50.0])
    segs = ((0, (300.0, -50.0)), (7, (1400.0, -200.0)))
    centre, half = rp.state_set(P, K0, TS, BOX, x, segs, steps)
    refs = np.array([r for _s, r in segs])
    lo, hi = np.asarray(centre) - half, np.asarray(centre) + half
    edge = np.inf
    for r, l in plant_grid(*BOX.r, *BOX.l):
        xs, _ws = schedule_states(NOM, (r, l), K0, TS, refs, [0, 7], x, steps)
        s = xs[steps]
        assert np.all(lo <= s) and np.all(s <= hi), \
            f'plant R={r:.4g} L={l:.4g}: state {s} at step {steps} outside [{lo}, {hi}]'
        edge = min(edge, float(np.min(np.minimum(s - lo, hi - s) / np.maximum(half, 1e-9))))
    assert edge < 0.3, f'no grid plant near the box edge ({edge:.2f} of the half widths in)'
    c0, h0 = rp.state_set(P, K0, TS, BOX, x, segs, 0)
    assert np.array_equal(c0, x) and not np.any(h0), 'zero steps is the state itself'


def test_switch_sets_over_every_step_are_the_per_step_switch_sets():
    """A column of ``switch_sets_over`` (every step in one pass) does not depend on the steps
    after it: the 60-step pass gives, bit for bit, the discs of a pass to that step
    (``switch_sets``), with and without a disc of initial states (their soundness is
    ``test_every_plant_of_a_cell_ends_in_its_switch_set``)."""
    rl = rb._loop(P, K0, TS, BOX)
    nc = rl.cells.shape[0]
    rng = np.random.default_rng(3)
    x0 = np.tile([500.0, -200.0], (nc, 1)) + rng.normal(0.0, 50.0, (nc, 2))
    for r0 in (np.full(nc, 40.0), None):
        cs, rs = rp.switch_sets_over(rl, [3000.0, -600.0], x0, r0, 60)
        for j in (1, 2, 17, 60):
            c, r = rp.switch_sets(rl, [3000.0, -600.0], x0, r0, j)
            assert np.array_equal(c, cs[:, j - 1]) and np.array_equal(r, rs[:, j - 1]), \
                f'step {j} (disc {r0 is not None}): the one-pass sets differ from switch_sets'


@pytest.mark.parametrize('steps, words', [(2.7, 'not truncated'), (float('inf'), 'finite'),
                                          (float('nan'), 'finite'), (10 ** 400, 'must be in'),
                                          (-1, 'must be in'), (True, 'integer')])
def test_the_state_set_refuses_a_step_count_that_is_not_a_whole_number(steps, words):
    with pytest.raises(ValueError, match=words):
        rp.state_set(P, K0, TS, BOX, (0.0, 0.0), ((0, (0.0, 0.0)),), steps)
    with pytest.raises(ValueError, match='segment start'):
        rp.state_set(P, K0, TS, BOX, (0.0, 0.0), ((0, (0.0, 0.0)), (2.7, (1.0, 0.0))), 5)

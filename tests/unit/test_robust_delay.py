"""``certify`` / ``achievable_mask`` with ``uncertainty=`` and ``delay=1`` together: one period
of computation delay for every plant of a box (:mod:`inv_certificate.robust_delay`), against
the independent brute force of ``tests/robust_reference.py`` (each plant's own expm, the law
on the nominal model applied one period late, adversarial V_G sequences within the envelope)
over a grid of plants of the box, corners included. The brute force only finds
counterexamples; the containment test checks the walk's sets against exact plants of a cell.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import (CertificateError, GridEnvelope, PlantUncertainty, achievable_mask,
                             certify, plan_certificate)
from inv_certificate import robust_delay as rd
from inv_certificate import robust_walk as rw

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from delay_cases import DOMAIN, ENV, K0, NOM, P, TS, random_gain  # noqa: E402
from robust_reference import (delayed_margins, delayed_offsets,  # noqa: E402
                              envelope_sequences, plant_grid, steady_offset)

L5 = PlantUncertainty.relative(P, r=0.0, l=0.05)
RL = PlantUncertainty.relative(P, r=0.3, l=0.1)
SEQS = envelope_sequences(NOM, ENV.as_tuple(), TS, 16, 300, 0)


def _gain(seed):
    return random_gain(seed, lambda k: certify(P, (0.0, 0.0), (0.0, 0.0), k, envelope=ENV,
                                               delay=1, uncertainty=L5), 0.03)


@pytest.mark.parametrize('box, gain_seed', [(L5, None), (RL, None), (L5, 5)])
def test_no_admission_violates_on_a_grid_of_plants(box, gain_seed):
    k = _gain(gain_seed)
    mask = achievable_mask(P, DOMAIN, (0.0, 0.0), k, envelope=ENV, delay=1, uncertainty=box)
    assert mask.sum() > 30, f'only {mask.sum()} admitted: a vacuous test'
    nominal = achievable_mask(P, DOMAIN, (0.0, 0.0), k, envelope=ENV, delay=1)
    assert not np.any(mask & ~nominal), 'the nominal plant is in the box: robust => nominal'
    rng = np.random.default_rng(1)
    pts = DOMAIN[mask][rng.choice(int(mask.sum()), 30, replace=False)]
    worst = np.full(len(pts), np.inf)
    for plant in plant_grid(*box.r, *box.l, 3, 3):
        worst = np.minimum(worst, delayed_margins(NOM, plant, k, TS, pts, np.zeros(2),
                                                  np.zeros(2), SEQS))
    assert worst.min() >= 0.0, (f'admitted {pts[np.argmin(worst)]} crosses a limit by '
                                f'{-worst.min():.3g} V on a plant of the box')


def _spied_sets(monkeypatch, dl, x_ref, x0):
    """The sets the walk judged while every cell was walked: centres (steps, C, 2), the
    generators (a list of (steps, C, 2)), the discs (steps, C), and the trace."""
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
    rd.robust_delayed_walk(dl, P, TS, ENV, x_ref[None], x0[None], eps=1e-6, trace=tr)
    monkeypatch.setattr(rw, '_zono_extremes', real)
    assert seen, 'the walk judged no step with every cell'
    centre = np.concatenate([b[0] for b in seen])
    gens = [np.concatenate([b[1][i] for b in seen]) for i in range(len(seen[0][1]))]
    return centre, gens, np.concatenate([b[2] for b in seen]), tr


@pytest.mark.parametrize('x_ref, x0', [((3000.0, -600.0), (0.0, 0.0)),
                                       ((0.0, 0.0), (3000.0, -600.0))])
def test_every_plant_of_a_cell_deviates_from_its_centre_transient_within_the_bound(
        monkeypatch, x_ref, x0):
    """V_G held (no change between samples): every exact plant of a cell (its corners and
    centre) has its offset at each step within the disc around the first-order point of the
    walk's set for that plant (``t_i = dtheta_i / rho_i``, ``theta = (R/L, 1/L)``), less the
    V_G changes' share: the centre transient, its sensitivities, the remainder recursion
    (forcing by ``F_p - F_c`` alone at x_ref = 0, where every plant's steady state is 0) and
    the initial spread all bound real plants."""
    x_ref, x0 = np.array(x_ref), np.array(x0)
    dl = rd.robust_delay_loop(P, K0, TS, RL, (8, 8, 1))
    centre, gens, rad, tr = _spied_sets(monkeypatch, dl, x_ref, x0)
    steps = centre.shape[0]
    assert steps >= 16, f'only {steps} steps walked with every cell'
    enc = dl.rl.lin.enc
    worst = 0.0
    for c in range(0, dl.f.shape[0], 5):
        cell = dl.rl.cells[c]
        own = rad[:, c] - tr['d_step'][c, :steps] * (1.0 + 1e-10)
        for plant in [(r, l) for r in cell[0] for l in cell[1]] + [tuple(cell[:2].mean(axis=1))]:
            r, l = plant
            t = [(r / l - enc.a[c]) / dl.rl.rho[c, 0], (1.0 / l - enc.m[c]) / dl.rl.rho[c, 1]]
            assert all(abs(v) <= 1.0 + 1e-9 for v in t), f'plant {plant} outside cell {c}'
            point = centre[:, c] + sum(ti * g[:, c] for ti, g in zip(t, gens))
            off = delayed_offsets(NOM, plant, K0, TS, x_ref, x0, x0, np.full(steps + 1, 110.0))
            dist = np.hypot(*(off - point).T)
            assert np.all(dist <= own + 1e-6), (f'cell {c} plant {plant}: offset '
                                                 f'{(dist - own).max():.4g} V^2 outside its set '
                                                 f'at step {int(np.argmax(dist - own))}')
            worst = max(worst, float(np.max(dist / own)))
    assert worst > 0.02, f'the disc is {1 / worst:.0f}x the remainder: no teeth'


def test_the_v_g_changes_move_every_plant_of_a_cell_within_the_bound():
    """The response of the command in force to the V_G changes, on exact plants of a cell
    (the same plant with the sequence minus with V_G held at its first sample), is within
    the radius the walk adds for them (less ``Delta_k``, the change of the step itself): the
    centre's response and every plant's deviation from it."""
    x_ref = np.array([3000.0, -600.0])
    dl = rd.robust_delay_loop(P, K0, TS, RL, (8, 8, 1))
    tr = {}
    rd.robust_delayed_walk(dl, P, TS, ENV, x_ref[None], np.zeros((1, 2)), eps=1e-6, trace=tr)
    steps = 200
    worst = 0.0
    for c in range(0, dl.f.shape[0], 9):
        bound = tr['d_step'][c, :steps] - tr['dd'][:steps]
        cell = dl.rl.cells[c]
        for plant in [(r, l) for r in cell[0] for l in cell[1]]:
            for seq in SEQS[:4]:
                seq = seq[:steps + 1]
                got = delayed_offsets(NOM, plant, K0, TS, x_ref, np.zeros(2), np.zeros(2), seq)
                held = delayed_offsets(NOM, plant, K0, TS, x_ref, np.zeros(2), np.zeros(2),
                                       np.full(steps + 1, seq[0]))
                d = seq * seq
                dev = got - held + np.column_stack([d[1:] - d[:-1], np.zeros(steps)])
                ratio = np.hypot(dev[:, 0], dev[:, 1])[1:] / bound[1:]
                assert np.all(ratio <= 1.0), (f'cell {c} plant {plant}: response '
                                              f'{ratio.max():.3g} x its bound')
                worst = max(worst, float(ratio.max()))
    assert worst > 0.05, f'the bound is {1 / worst:.0f}x the response: no teeth'


def test_certify_and_the_mask_decide_alike_and_record_the_model():
    pts = DOMAIN[::53]
    mask = achievable_mask(P, pts, (0.0, 0.0), K0, envelope=ENV, delay=1, uncertainty=L5)
    certs = [certify(P, x, (0.0, 0.0), K0, envelope=ENV, delay=1, uncertainty=L5) for x in pts]
    np.testing.assert_array_equal(mask, [c.admitted for c in certs])
    assert mask.any() and not mask.all(), f'{mask.sum()} of {mask.size} admitted: no contrast'
    c = certs[int(np.argmax(mask))]
    assert c.delay == 1 and c.uncertainty == L5.as_tuple() and c.envelope == ENV.as_tuple()
    assert 'every plant' in c.reason and 'delay' in c.reason


def test_a_rejection_on_the_nominal_plant_names_it_and_is_reproduced():
    wide = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20,
                        measurement_error=5.0)
    for x in DOMAIN[::11]:
        c = certify(P, x, (0.0, 0.0), K0, envelope=wide, delay=1, uncertainty=L5)
        if c.witness is not None:
            break
    else:
        pytest.fail('no rejection with a witness on the domain')
    assert c.witness.plant == (P.r, P.l, P.omega) and 'nominal plant' in c.reason
    seq = np.full((1, 301), c.witness.vg)
    m = delayed_margins(NOM, (P.r, P.l), K0, TS, x[None], np.zeros(2), np.zeros(2), seq)
    assert m[0] < 0.0, c.reason


def test_a_plan_under_both_and_a_box_around_x0_with_both_are_proved():
    """The refusals are lifted (tests/unit/test_robust_plan_models.py checks them against the
    delayed brute force): a plan under both verifies, a box around x0 records itself and
    costs margin."""
    pc = plan_certificate(P, ((0, (1000.0, -100.0)), (5, (2000.0, -300.0)),
                              (12, (3000.0, -600.0))), (0.0, 0.0), K0, envelope=ENV, delay=1,
                          uncertainty=L5)
    assert pc.delay == 1 and pc.uncertainty == L5.as_tuple() and pc.verified, pc.reason
    kw = dict(envelope=ENV, delay=1, uncertainty=L5)
    boxed = certify(P, (1000.0, -100.0), (0.0, 0.0), K0, x0_box=(1.0, 1.0), **kw)
    exact = certify(P, (1000.0, -100.0), (0.0, 0.0), K0, **kw)
    assert boxed.x0_box == (1.0, 1.0) and boxed.admitted == exact.admitted, boxed.reason
    assert boxed.u_max_worst >= exact.u_max_worst

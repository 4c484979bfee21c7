"""inv_certificate.robust_walk against an independent brute force over plants.

Reference: ``tests/robust_reference.py`` (expm of the block matrix of each grid plant, the
law written out, the full ``Phi x + Gamma (B u + E d)`` under a random V_G per step, U at
candidate V_G). It finds counterexamples only; the robust admission must never have one.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import achievable_mask
from inv_certificate import robust_walk as rw
from inv_certificate import robust_witness as rwit
from inv_certificate.domain import paper_domain
from inv_certificate.uncertainty import PlantUncertainty
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import grid_margins, plant_grid  # noqa: E402

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
DOMAIN = paper_domain()


def _exact_admitted(k, n, seed):
    """``n`` random setpoints of the paper domain the exact model admits from the origin."""
    m = achievable_mask(P, DOMAIN, [0.0, 0.0], k, ts=TS)
    pts = DOMAIN[m]
    rng = np.random.default_rng(seed)
    return pts[rng.choice(pts.shape[0], min(n, pts.shape[0]), replace=False)]


def _random_gain(rng):
    while True:
        k = K0 + rng.normal(0.0, 0.06, (2, 2))
        if is_stabilising(P, k, TS) and np.max(np.abs(np.linalg.eigvals(
                _closed(k)))) < 0.97:
            return k


def _closed(k):
    from inv_core import closed_loop_matrix
    return closed_loop_matrix(P, k, TS)


def _check(k, unc, pts, cells, n_grid=5, steps=200):
    rl = rw.robust_loop(P, k, TS, unc, cells=cells)
    res = rw.robust_walk(rl, pts, [0.0, 0.0])
    plants = plant_grid(*unc.r, *unc.l, n_grid, n_grid)
    margin, where = grid_margins(NOM, plants, k, TS, pts, [0.0, 0.0], steps=steps, n_vg=2)
    return res, margin, where


@pytest.mark.parametrize('rel_r, rel_l, cells', [
    (0.3, 0.1, (4, 4, 1)), (0.1, 0.05, (4, 4, 1)), (0.3, 0.1, (8, 8, 1)), (0.3, 0.0, (6, 1, 1)),
    (0.0, 0.1, (1, 6, 1)),
])
def test_no_robust_admission_violates_on_a_grid_of_plants_shipped_gain(rel_r, rel_l, cells):
    unc = PlantUncertainty.relative(P, r=rel_r, l=rel_l)
    # points near the exact boundary (where plants differ) and some from the whole domain
    pts = np.vstack([_exact_admitted(K0, 120, 1), DOMAIN[::97]])
    res, margin, _ = _check(K0, unc, pts, cells)
    assert res.admitted.sum() >= 10                 # the test has something to check
    bad = res.admitted & (margin < 0.0)
    assert not bad.any(), pts[bad]
    # and the robust bounds of U are bounds of what the grid plants do (admitted rows: the
    # walked steps and the tail's steady disc)
    ok = res.admitted
    bound = np.minimum(NOM['u_max'] - np.maximum(res.hi, res.steady_hi),
                       np.minimum(res.lo, res.steady_lo) - NOM['u_min'])
    assert np.all(margin[ok] >= bound[ok] - 1e-9)


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_no_robust_admission_violates_for_random_gains(seed):
    rng = np.random.default_rng(seed)
    k = _random_gain(rng)
    unc = PlantUncertainty.relative(P, r=0.2, l=0.05)
    pts = np.vstack([_exact_admitted(k, 80, seed), DOMAIN[seed::151]])
    res, margin, _ = _check(k, unc, pts, (4, 4, 1), n_grid=4, steps=300)
    bad = res.admitted & (margin < 0.0)
    assert not bad.any(), pts[bad]


def test_a_degenerate_box_decides_as_the_exact_certificate():
    rng = np.random.default_rng(5)
    unc = PlantUncertainty(r=(P.r, P.r), l=(P.l, P.l))
    for k in (K0, _random_gain(rng), _random_gain(rng)):
        pts = DOMAIN[rng.choice(DOMAIN.shape[0], 1500, replace=False)]
        x0 = rng.uniform(-500.0, 500.0, (pts.shape[0], 2))
        exact = achievable_mask(P, pts, x0, k, ts=TS)
        res = rw.robust_walk(rw.robust_loop(P, k, TS, unc, cells=(3, 3, 1)), pts, x0)
        assert exact.sum() > 10
        np.testing.assert_array_equal(res.admitted, exact)


def _drop(rl, part):
    """A mutation of the propagation: the cell's uncertainty removed from one term."""
    if part == 'all':
        return dataclasses.replace(rl, rho=0.0 * rl.rho, c_s=0.0 * rl.c_s, c_ks=0.0 * rl.c_ks,
                                   c_y=0.0 * rl.c_y, c_w=0.0 * rl.c_w, q=rl.q_c, mu=0 * rl.mu,
                                   cells=np.repeat(rl.cells.mean(axis=2, keepdims=True), 2,
                                                   axis=2))
    raise ValueError(part)


@pytest.mark.parametrize('part', ['all'])
def test_a_mutation_that_drops_the_uncertainty_is_caught(part):
    """The soundness check above has teeth: without the uncertainty in the propagation the
    walk admits setpoints that a grid plant drives across a limit."""
    unc = PlantUncertainty.relative(P, r=0.3, l=0.1)
    pts = _exact_admitted(K0, 400, 2)
    rl = rw.robust_loop(P, K0, TS, unc, cells=(2, 2, 1))
    res = rw.robust_walk(_drop(rl, part), pts, [0.0, 0.0])
    plants = plant_grid(*unc.r, *unc.l, 3, 3)
    margin, _ = grid_margins(NOM, plants, K0, TS, pts, [0.0, 0.0], steps=150, n_vg=2)
    assert (res.admitted & (margin < 0.0)).any()


def test_a_rejection_names_a_plant_of_the_box_that_crosses():
    unc = PlantUncertainty.relative(P, r=0.3, l=0.1)
    pts = _exact_admitted(K0, 400, 2)
    plants = plant_grid(*unc.r, *unc.l, 3, 3)
    margin, _ = grid_margins(NOM, plants, K0, TS, pts, [0.0, 0.0], steps=150, n_vg=2)
    x_ref = pts[int(np.argmin(margin))]
    rl = rw.robust_loop(P, K0, TS, unc, cells=(4, 4, 1))
    res = rw.robust_walk(rl, x_ref[None], [0.0, 0.0])
    assert not res.admitted[0]
    wit = rwit.find_witness(rl, x_ref, [0.0, 0.0])
    assert wit is not None and unc.contains(wit.r, wit.l, wit.omega, P)
    # the independent reference reproduces it with that plant at that step and V_G
    m, where = grid_margins(NOM, np.array([[wit.r, wit.l, wit.omega]]), K0, TS, x_ref[None],
                            [0.0, 0.0], steps=(wit.step or 0) + 2, n_vg=2)
    assert m[0] < 0.0
    u_lim = NOM['u_max'] if wit.limit == 'upper' else NOM['u_min']
    assert (wit.u - u_lim) * (1 if wit.limit == 'upper' else -1) > 0.0


def test_a_gain_that_destabilises_a_plant_of_the_box_is_an_error():
    unc = PlantUncertainty.relative(P, r=0.3, l=0.1)
    with pytest.raises(ValueError, match='does not stabilise'):
        rw.robust_loop(P, -K0 * 4.0, TS, unc)


def _cell_plants(rl, rng, n):
    """Corners and random plants of every cell: rows [cell, R, L, omega]."""
    out = []
    for c, cell in enumerate(rl.cells):
        pts = [[a, b, w] for a in cell[0] for b in cell[1] for w in cell[2]]
        pts += list(cell[:, 0] + (cell[:, 1] - cell[:, 0]) * rng.random((n, 3)))
        out += [[c, *p] for p in pts]
    return np.array(out)


def _discs_hold(rl, pts, steps=120, n=6, seed=0):
    """True if every sampled plant's offsets lie in the walk's discs (step, tail, steady)."""
    from robust_reference import discretised
    centre, rad, tail, s_c, s_r = rw.offset_discs(rl, pts, [0.0, 0.0], steps)
    from inv_core import feedforward_offset
    c = feedforward_offset(P, pts) + pts @ rl.k.T
    for cell, r, l, om in _cell_plants(rl, np.random.default_rng(seed), n):
        cell = int(cell)
        phi, gb, _ = discretised(r, l, om, TS)
        m = phi - gb @ rl.k
        x = np.zeros_like(pts)
        w = np.empty((steps, pts.shape[0], 2))
        for j in range(steps):
            w[j] = c - x @ rl.k.T
            x = x @ m.T + c @ gb.T
        x_inf = np.linalg.solve(np.eye(2) - m, (c @ gb.T).T).T
        w_inf = c - x_inf @ rl.k.T
        dev = np.hypot(*(w - centre[cell].transpose(1, 0, 2)).transpose(2, 0, 1))   # (S, N)
        if np.any(dev > rad[cell].T):
            return False
        # tail: every later step (the walked ones and the steady state) within tail[k]
        dt = np.hypot(*(w - s_c[cell][None]).transpose(2, 0, 1))
        later = np.maximum.accumulate(dt[::-1], axis=0)[::-1]
        later = np.maximum(later, np.hypot(*(w_inf - s_c[cell]).T)[None])
        if np.any(later > tail[cell].T) or np.any(np.hypot(*(w_inf - s_c[cell]).T) > s_r[cell]):
            return False
    return True


@pytest.mark.parametrize('rel_r, rel_l, rel_w, cells', [
    (0.3, 0.1, None, (2, 2, 1)), (0.3, 0.1, None, (4, 4, 1)), (0.5, 0.2, 0.01, (2, 2, 2)),
])
def test_every_sampled_plant_stays_in_the_discs_the_walk_judges(rel_r, rel_l, rel_w, cells):
    unc = PlantUncertainty.relative(P, r=rel_r, l=rel_l, omega=rel_w)
    rl = rw.robust_loop(P, K0, TS, unc, cells=cells)
    pts = DOMAIN[::301]
    assert _discs_hold(rl, pts)


@pytest.mark.parametrize('term', ['first_order', 'zero_order'])
def test_dropping_the_uncertainty_from_one_term_breaks_a_disc(monkeypatch, term):
    """Mutations of the propagation: each term that carries the uncertainty is needed.

    (Dropping the second-order remainder alone is not detected by sampled plants: the
    zero-order term ``(M_p - M) L_k`` is of the same order and covers it on these cells; the
    remainder's own test is test_uncertainty's, where sampled plants reach it.)"""
    unc = PlantUncertainty.relative(P, r=0.3, l=0.1)
    pts = DOMAIN[::301]
    real = rw.cell_linearisation

    def mutated(cells, ts):
        lin = real(cells, ts)
        if term == 'first_order':       # the sensitivities s^i dropped
            return dataclasses.replace(lin, dphi=0.0 * lin.dphi, dgb=0.0 * lin.dgb)
        enc = dataclasses.replace(lin.enc, rho_phi=0.0 * lin.enc.rho_phi,
                                  rho_gb=0.0 * lin.enc.rho_gb)
        return dataclasses.replace(lin, enc=enc)
    monkeypatch.setattr(rw, 'cell_linearisation', mutated)
    rl = rw._build(P, K0, TS, unc, (1, 1, 1), rw.MAX_STEPS)
    assert not _discs_hold(rl, pts)


def test_robust_decision_says_why_in_words():
    unc = PlantUncertainty.relative(P, r=0.3, l=0.1)
    rl = rw.robust_loop(P, K0, TS, unc, cells=(4, 4, 1))
    ok = rwit.robust_decision(rl, [6000.0, -1900.0], [0.0, 0.0])
    assert ok.admitted and 'every plant' in ok.reason and ok.witness is None
    assert P.u_min < ok.u_min_bound <= ok.u_max_bound < P.u_max
    pts = _exact_admitted(K0, 400, 2)
    plants = plant_grid(*unc.r, *unc.l, 3, 3)
    margin, _ = grid_margins(NOM, plants, K0, TS, pts, [0.0, 0.0], steps=150, n_vg=2)
    bad = rwit.robust_decision(rl, pts[int(np.argmin(margin))], [0.0, 0.0])
    assert not bad.admitted and bad.witness is not None and 'the plant R =' in bad.reason
    far = rwit.robust_decision(rl, [8000.0, 200.0], [0.0, 0.0])
    assert not far.admitted and far.reason.startswith(('rejected', 'not proved'))


@pytest.mark.parametrize('rel_r, rel_l, rel_w', [(0.3, 0.1, None), (0.2, 0.05, 0.01)])
def test_no_robust_admission_violates_from_random_initial_states(rel_r, rel_l, rel_w):
    rng = np.random.default_rng(21)
    unc = PlantUncertainty.relative(P, r=rel_r, l=rel_l, omega=rel_w)
    pts = np.vstack([_exact_admitted(K0, 150, 3), DOMAIN[::131]])
    x0 = pts + rng.uniform(-1500.0, 1500.0, pts.shape)
    rl = rw.robust_loop(P, K0, TS, unc, cells=(4, 4, 2 if rel_w else 1))
    res = rw.robust_walk(rl, pts, x0)
    w = unc.omega_band(P)
    plants = np.array([[r, l, o] for r, l in plant_grid(*unc.r, *unc.l, 4, 4)
                       for o in np.unique(w)])
    margin, _ = grid_margins(NOM, plants, K0, TS, pts, x0, steps=200, n_vg=2)
    assert res.admitted.sum() >= 10
    bad = res.admitted & (margin < 0.0)
    assert not bad.any(), pts[bad]

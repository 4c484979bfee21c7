"""The fast paths of the split search decide exactly what the plain search decides.

:class:`PlainModel` is the search's objective written directly (the form the fleet's
dispatch was first measured with, ``./run bench feeder``): every candidate's offsets as one
``(rows, steps, directions, 2)`` array, the closed form elementwise
(:func:`inv_certificate._voltage.extremes_sq`) and the reductions over a middle axis.
:class:`inv_fleet.fleet_model.FleetModel` lays the steps first and reduces in place
(:func:`inv_certificate._voltage.row_extremes_sq`); the two must give bit-identical margins.
:func:`plain_split_total` runs every start, also one equal to an earlier start (from rest
the equal and the state-anchored split are the same), which ``split_total`` skips. The
dispatch with both fast paths must equal the plain one (shares, totals, reasons) on
requests that are achievable, not achievable (the bisection) and from states away from rest.
"""

from __future__ import annotations

import numpy as np
import pytest

from inv_certificate._voltage import extremes as _extremes
from inv_certificate._voltage import extremes_sq as _extremes_sq
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet import dispatch as dispatch_module
from inv_fleet.dispatch import (_TAU0, Split, _initial, _local, _softmin, _states_and_total,
                                dispatch)
from inv_fleet.fleet_model import _STAGE_TOL, TRANSFER_DIRECTIONS, FleetModel, Unit


class PlainModel(FleetModel):
    """The objective without the fast paths (module docstring)."""

    @staticmethod
    def _traj(w, dmin, dmax, umin, umax, axis=1):
        hi2, _, lo2, _ = _extremes_sq(w[..., 0], w[..., 1], dmin, dmax)
        return np.minimum(np.sqrt(lo2.min(axis=axis)) - umin,
                          umax - np.sqrt(hi2.max(axis=axis)))

    def transfer_margins(self, x, x0s, i, rho):
        x = np.asarray(x, dtype=float)
        x0s = np.asarray(x0s, dtype=float)
        n, nd = self.n, TRANSFER_DIRECTIONS.shape[0]
        self.evaluations += n * nd
        e = x0s - x
        w_inf = np.einsum('nj,njk->nk', x, self.ff)
        rows = np.append(np.arange(n), i)
        sgn = np.ones((n + 1, 1, 1))
        sgn[-1] = -1.0
        rs = rho * sgn
        d_lo, d_hi = self.d_min[rows][:, None], self.d_max[rows][:, None]
        u_lo, u_hi = self.u_min[rows][:, None], self.u_max[rows][:, None]
        g = self.g_tail[rows][:, None]
        sw = w_inf[rows][:, None, :] - rs * self.dir_ff[rows]
        s_hi, _, s_lo, _ = _extremes(sw[..., 0], sw[..., 1], d_lo, d_hi)
        steady = np.minimum(s_lo - u_lo, u_hi - s_hi)
        h1 = self.ht
        base = w_inf[:, None, :] - np.einsum('nhij,nj->nhi', self.km[:, :h1 + 1], e)
        w = base[rows][:, :, None, :] - rs[:, :, :, None] * self.dir_w[rows, :h1 + 1]
        traj = self._traj(w, d_lo[:, None], d_hi[:, None], u_lo, u_hi)
        re = np.einsum('nij,nj->ni', self.rmt, e)[rows][:, None, :] + rs * self.dir_tail_t[rows]
        out = np.minimum(traj, steady - self._tail(re, g))
        redo = np.flatnonzero(np.any(out < np.minimum(traj, steady) - _STAGE_TOL, axis=1))
        if redo.size and self.horizon > h1:
            r = rows[redo]
            e_r = e[r]
            base2 = (w_inf[r][:, None, :]
                     - np.einsum('nhij,nj->nhi', self.km[r, h1 + 1:], e_r))
            w2 = base2[:, :, None, :] - rs[redo][:, :, :, None] * self.dir_w[r, h1 + 1:]
            traj2 = self._traj(w2, d_lo[redo][:, None], d_hi[redo][:, None], u_lo[redo],
                               u_hi[redo])
            re2 = (np.einsum('nij,nj->ni', self.rmh[r], e_r)[:, None, :]
                   + rs[redo] * self.dir_tail[r])
            out[redo] = np.minimum(np.minimum(traj[redo], traj2),
                                   steady[redo] - self._tail(re2, g[redo]))
        return out[-1], out[:-1]


def plain_split_total(model, x0s, total, *, max_iter=60, n_random=150, starts=2,
                      min_step=0.5, seed=0, budget_s=None, stop_above=None):
    """``split_total`` running every start (no budget: the tests use none)."""
    assert budget_s is None, 'the plain search is the deterministic one'
    x0s, total = _states_and_total(model, x0s, total)
    n = model.n
    ev0 = model.evaluations
    cands = _initial(model, x0s, total, np.random.default_rng(seed), n_random)
    c = cands.shape[0]
    m = model.margins(np.tile(np.arange(n), c), cands.reshape(-1, 2), np.tile(x0s, (c, 1)),
                      refine=False, long_first=True).reshape(c, n)
    order = np.argsort(-_softmin(m, _TAU0))[:max(1, starts)]
    for k in order:
        m[k] = model.margins(np.arange(n), cands[k], x0s)
    best_x, best_m, iters = None, None, 0
    for k in order:
        if stop_above is not None and best_m is not None and best_m.min() > stop_above:
            break
        x, mx, it = _local(model, x0s, total, cands[k].copy(), m[k].copy(), max_iter,
                           min_step, None, stop_above)
        iters += it
        if best_m is None or mx.min() > best_m.min():
            best_x, best_m = x, mx
    x, mx = best_x.copy(), best_m.copy()
    x[-1] = total - x[:-1].sum(axis=0)
    mx[-1] = model.margins([n - 1], x[-1:], x0s[-1:])[0]
    return Split(x, mx, float(mx.min()), iters, model.evaluations - ev0)


def _units(n, seed=3):
    """Feeder-like V_G bounds (each inverter its own interval inside 105-116 V)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lo = float(rng.uniform(106.0, 110.5))
        hi = float(rng.uniform(max(lo + 2.0, 111.0), 116.5))
        out.append(Unit(PlantParams(vg_min=lo, vg_max=hi), DEFAULT_GAIN, DEFAULT_TS))
    return out


def test_transfer_margins_are_bit_identical():
    units = _units(10)
    fast, plain = FleetModel(units), PlainModel(units)
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(80):
        x = np.column_stack([rng.uniform(-500, 8000, 10), rng.uniform(-2500, 200, 10)])
        x0s = np.column_stack([rng.uniform(0, 8000, 10), rng.uniform(-2500, 200, 10)])
        if rng.uniform() < 0.3:
            x0s = np.zeros((10, 2))
        i = int(rng.integers(10))
        rho = float(rng.choice([0.5, 3.0, 40.0, 700.0]))
        mi_f, mg_f = fast.transfer_margins(x, x0s, i, rho)
        mi_p, mg_p = plain.transfer_margins(x, x0s, i, rho)
        keep = np.arange(10) != i                 # row i of the givers is meaningless
        assert np.array_equal(mi_f, mi_p), f'receiver margins differ at i={i}, rho={rho}'
        assert np.array_equal(mg_f[keep], mg_p[keep]), f'giver margins differ at i={i}'
        checked += 1
    assert checked == 80


def test_margins_are_bit_identical():
    units = _units(6)
    fast, plain = FleetModel(units), PlainModel(units)
    rng = np.random.default_rng(11)
    idx = rng.integers(0, 6, 400)
    x_ref = np.column_stack([rng.uniform(-500, 8000, 400), rng.uniform(-2500, 200, 400)])
    x0 = np.column_stack([rng.uniform(0, 8000, 400), rng.uniform(-2500, 200, 400)])
    for kw in ({}, {'refine': False, 'long_first': True}):
        a, b = fast.margins(idx, x_ref, x0, **kw), plain.margins(idx, x_ref, x0, **kw)
        assert np.array_equal(a, b), f'margins differ ({kw}): {np.max(np.abs(a - b))} V'


REQUESTS = [               # (inverters, states: 'rest' or a seed, total W, var)
    (8, 'rest', (2000.0, 0.0)),          # achievable
    (8, 'rest', (64000.0, 0.0)),         # full capacity: the bisection
    (8, 'rest', (9000.0, -1500.0)),
    (8, 5, (20000.0, -4000.0)),          # from states away from rest
    (24, 'rest', (192000.0, 0.0)),       # the bench's case: 24 inverters, full capacity
]


@pytest.mark.parametrize('n, states, total', REQUESTS)
def test_dispatch_decides_as_the_plain_search(n, states, total, monkeypatch):
    units = _units(n)
    x0s = (np.zeros((n, 2)) if states == 'rest' else np.column_stack(
        [np.random.default_rng(states).uniform(0, 4000, n),
         np.random.default_rng(states + 1).uniform(-800, 100, n)]))
    names = [f'inv{i + 1}' for i in range(n)]
    a = dispatch(FleetModel(units), x0s, total, bound=False, names=names)
    monkeypatch.setattr(dispatch_module, 'split_total', plain_split_total)
    b = dispatch(PlainModel(units), x0s, total, bound=False, names=names)
    assert a.achievable == b.achievable and a.total == b.total and a.alpha == b.alpha, (
        f'{a.total} ({a.alpha}) != {b.total} ({b.alpha})')
    assert (a.shares is None) == (b.shares is None)
    if a.shares is not None:
        assert np.array_equal(a.shares, b.shares), f'shares differ: {a.shares - b.shares}'
    assert a.reason == b.reason, f'{a.reason!r} != {b.reason!r}'
    assert a.min_margin == b.min_margin or (np.isnan(a.min_margin) and np.isnan(b.min_margin))
    # the skipped starts are work not done twice (from rest), never work added
    assert a.iterations <= b.iterations, (a.iterations, b.iterations)
    if total[0] >= 8000.0 * n:
        assert not b.achievable and 0.0 < b.alpha < 1.0, 'the full capacity took no bisection'
    if states == 'rest' and not b.achievable:
        assert a.iterations < b.iterations, 'a repeated start from rest was not skipped'

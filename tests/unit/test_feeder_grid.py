"""The grid node's logic: solves every M steps, V_G rate-limited in between, inside the
feeder bounds, one inverter's P moving another's V_G."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from inv_feeder.bounds import inverter_bounds
from inv_feeder.feeder import FeederError, load_feeder
from inv_feeder.feeder_grid import FeederGrid
from inv_feeder.network import build

FEEDER = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'


@pytest.fixture(scope='module')
def fn():
    return build(load_feeder(FEEDER))


def _run(fn, grid, steps, rng):
    """Random P, Q in the boxes, changed at random steps; returns (steps, N) V_G."""
    n = fn.inv_bus.size
    pq = np.zeros((n, 2))
    out = []
    for k in range(steps):
        if rng.uniform() < 0.05:
            i = rng.integers(n)
            pq[i] = [rng.uniform(*fn.p_box[i]), rng.uniform(*fn.q_box[i])]
        out.append(grid.step(k, pq))
    return np.array(out)


@pytest.mark.parametrize('rate', [20.0, 200.0])
def test_vg_honours_the_rate_and_the_bounds(fn, rate):
    grid = FeederGrid(fn, period_steps=100, ts=1e-3, rate=rate)
    vg = _run(fn, grid, 3000, np.random.default_rng(4))
    jumps = np.abs(np.diff(vg, axis=0)).max()
    assert jumps <= rate * 1e-3 + 1e-12, f'V_G moved {jumps} V in a step > {rate * 1e-3}'
    b = inverter_bounds(fn)
    assert np.all(vg >= b.vg_min) and np.all(vg <= b.vg_max)
    assert grid.solves == 30, grid.solves


def test_without_a_rate_vg_jumps_to_each_solve_and_is_deterministic(fn):
    a = _run(fn, FeederGrid(fn, 10, 1e-3), 400, np.random.default_rng(9))
    b = _run(fn, FeederGrid(fn, 10, 1e-3), 400, np.random.default_rng(9))
    assert np.array_equal(a, b)
    # constant between solves
    assert np.all(a[1:10] == a[0]) and np.all(a[11:20] == a[10])


def test_one_inverters_power_moves_anothers_vg(fn):
    grid = FeederGrid(fn, 1, 1e-3)
    pq = np.zeros((fn.inv_bus.size, 2))
    before = grid.step(0, pq)
    pq[0] = [8000.0, 200.0]
    after = grid.step(1, pq)
    assert after[0] - before[0] > 0.2 and after[1] - before[1] > 0.05, (before, after)


def test_diagnostics_report_the_solve_cost(fn):
    grid = FeederGrid(fn, 5, 1e-3)
    _run(fn, grid, 50, np.random.default_rng(1))
    d = grid.diagnostics()
    assert d['solves'] == 10 and 0.0 < d['solve_mean_s'] <= d['solve_max_s'] < 1.0, d


@pytest.mark.parametrize('kw, needle', [({'period_steps': 0}, 'grid period'),
                                        ({'ts': -1.0}, 'ts'),
                                        ({'rate': float('nan')}, 'rate')])
def test_bad_arguments_are_refused(fn, kw, needle):
    args = {'period_steps': 10, 'ts': 1e-3, 'rate': 100.0, **kw}
    with pytest.raises(FeederError, match=needle):
        FeederGrid(fn, **args)

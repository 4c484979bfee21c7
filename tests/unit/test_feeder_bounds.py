"""The feeder's power flow against pandapower, and the V_G bounds against sampled power
flows over the capability boxes and the load range (vertices included)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from inv_feeder.bounds import BoundError, inverter_bounds
from inv_feeder.feeder import load_feeder, parse_feeder
from inv_feeder.network import build, load_factors, pandapower_flow

FEEDERS = Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'inv_feeder' / 'feeders'
NAMES = ['cigre_lv.yaml', 'kerber_landnetz_kabel_1.yaml']


@pytest.fixture(scope='module', params=NAMES)
def net(request):
    return build(load_feeder(FEEDERS / request.param))


def _samples(fn, rng, count):
    """(count, N, 2) inverter powers and (count, loads) factors: half at box vertices."""
    n, m = fn.inv_bus.size, fn.load_bus.size
    lo, hi = fn.feeder.loads.factor
    u = rng.uniform(size=(count, n, 2))
    u[: count // 2] = rng.integers(0, 2, size=(count // 2, n, 2))
    p = fn.p_box[:, 0] + u[..., 0] * (fn.p_box[:, 1] - fn.p_box[:, 0])
    q = fn.q_box[:, 0] + u[..., 1] * (fn.q_box[:, 1] - fn.q_box[:, 0])
    f = rng.uniform(lo, hi, size=(count, m))
    f[: count // 2] = rng.choice([lo, hi], size=(count // 2, m))
    return np.stack([p, q], axis=2), f


def test_power_flow_matches_pandapower(net):
    rng = np.random.default_rng(5)
    pq, f = _samples(net, rng, 3)
    mine = net.solve(net.injections(pq, f))
    for b in range(3):
        ref = pandapower_flow(net, pq[b], f[b])
        vg = net.inverter_vg(mine)[b]
        assert np.max(np.abs(vg - ref['inverter_vg'])) < 1e-6, (vg, ref['inverter_vg'])
        assert np.max(np.abs(mine.line_loading[b] - ref['line_loading'])) < 1e-4
        assert np.max(np.abs(mine.trafo_loading[b] - ref['trafo_loading'])) < 1e-4


def test_bounds_contain_every_sampled_power_flow(net):
    b = inverter_bounds(net)
    assert b.enclosure.contraction < 1.0
    pq, f = _samples(net, np.random.default_rng(11), 4000)
    vg = net.inverter_vg(net.solve(net.injections(pq, f)))
    lo_gap = vg.min(axis=0) - b.vg_min
    hi_gap = b.vg_max - vg.max(axis=0)
    assert np.all(lo_gap >= 0.0) and np.all(hi_gap >= 0.0), (lo_gap, hi_gap)
    # and they are not vacuous: within 1 V of what the samples reach
    assert np.all(lo_gap < 1.0) and np.all(hi_gap < 1.0), (lo_gap, hi_gap)
    vm = net.solve(net.injections(pq, f)).vm
    assert np.all(vm.min(axis=0) >= b.enclosure.vm_lo) and np.all(vm.max(axis=0) <= b.enclosure.vm_hi)


def test_bounds_hold_for_pandapower_too():
    """The operating point pandapower finds (Newton from a flat start) is the one enclosed."""
    fn = build(load_feeder(FEEDERS / 'cigre_lv.yaml'))
    b = inverter_bounds(fn)
    n = fn.inv_bus.size
    for pq, f in (((fn.p_box[:, 1], fn.q_box[:, 1]), fn.feeder.loads.factor[0]),
                  ((fn.p_box[:, 0], fn.q_box[:, 0]), fn.feeder.loads.factor[1])):
        vg = pandapower_flow(fn, np.stack(pq, axis=1).reshape(n, 2), f)['inverter_vg']
        assert np.all(vg >= b.vg_min) and np.all(vg <= b.vg_max), (vg, b.vg_min, b.vg_max)


def test_cigre_bounds_are_inside_the_box():
    """CIGRE LV's loaded base case is within the inverters' V_G box, and so is every point
    of the fleet's capability boxes: each bound is narrower than 105.6-114.4 V."""
    fn = build(load_feeder(FEEDERS / 'cigre_lv.yaml'))
    b = inverter_bounds(fn)
    assert np.all(b.vg_min > 105.6) and np.all(b.vg_max < 114.4), (b.vg_min, b.vg_max)
    base = fn.inverter_vg(fn.solve(fn.injections(np.zeros((fn.inv_bus.size, 2)),
                                                 fn.feeder.loads.start)))[0]
    assert np.all((base > 105.6) & (base < 114.4)), base


def test_one_inverters_setpoint_moves_anothers_vg():
    fn = build(load_feeder(FEEDERS / 'cigre_lv.yaml'))
    n = fn.inv_bus.size
    zero = np.zeros((n, 2))
    moved = zero.copy()
    moved[1] = [8000.0, 200.0]        # inv2 (Bus R15) to full power
    a = pandapower_flow(fn, zero, 0.4)['inverter_vg']
    b = pandapower_flow(fn, moved, 0.4)['inverter_vg']
    # inv2 and its neighbours on the residential feeder rise; the commercial feeder barely
    assert b[1] - a[1] > 0.5 and b[3] - a[3] > 0.2, (a, b)
    assert abs(b[4] - a[4]) < 0.05, (a, b)


def test_too_wide_a_box_is_refused():
    d = yaml.safe_load((FEEDERS / 'cigre_lv.yaml').read_text())
    d = copy.deepcopy(d)
    for inv in d['feeder']['inverters']:
        inv['units'] = 60
    fn_wide = parse_feeder(d)
    with pytest.raises(BoundError, match='split'):
        inverter_bounds(build(fn_wide))


def test_load_profile_is_seeded_and_in_range():
    f = load_feeder(FEEDERS / 'cigre_lv.yaml')
    a, b = load_factors(f, 500, 15), load_factors(f, 500, 15)
    lo, hi = f.loads.factor
    assert np.array_equal(a, b) and a.min() >= lo and a.max() <= hi
    assert np.all(a[0] == f.loads.start) and np.ptp(a) > 0.01

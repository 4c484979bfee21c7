"""The network check of a dispatch (sound over the load range, refusals name the element),
the feeder-aware dispatch and the OPF anchor."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from inv_feeder.check import check_dispatch, feeder_dispatch, opf_max_total
from inv_feeder.feeder import FeederError, parse_feeder
from inv_feeder.network import build, pandapower_flow

FEEDERS = Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'inv_feeder' / 'feeders'
CIGRE = yaml.safe_load((FEEDERS / 'cigre_lv.yaml').read_text())
FULL = np.array([[8000.0, 200.0]] * 6)


def _feeder(**limits):
    d = copy.deepcopy(CIGRE)
    d['feeder']['limits'].update(limits)
    return build(parse_feeder(d))


@pytest.fixture(scope='module')
def cigre():
    return build(parse_feeder(CIGRE))


def test_check_is_sound_over_the_load_range(cigre):
    c = check_dispatch(cigre, FULL)
    rng = np.random.default_rng(3)
    m = cigre.load_bus.size
    lo, hi = cigre.feeder.loads.factor
    f = rng.uniform(lo, hi, size=(2000, m))
    f[:1000] = rng.choice([lo, hi], size=(1000, m))
    fl = cigre.solve(cigre.injections(np.broadcast_to(FULL, (2000, 6, 2)), f))
    assert np.all(fl.vm.min(axis=0) >= c.vm_lo) and np.all(fl.vm.max(axis=0) <= c.vm_hi)
    assert np.all(fl.line_loading.max(axis=0) <= c.line_max), (fl.line_loading.max(0), c.line_max)
    assert np.all(fl.trafo_loading.max(axis=0) <= c.trafo_max)
    assert c.ok, c.reason


@pytest.mark.parametrize('limits, shares, needle', [
    ({'vm_pu': [0.94, 1.035]}, FULL, 'bus Bus C1'),
    ({'vm_pu': [0.99, 1.06]}, 0.0 * FULL, '< 0.99'),
    ({'line_max_i_ka': {**CIGRE['feeder']['limits']['line_max_i_ka'], 'UG3': 0.05}}, FULL,
     'line Line R'),
    ({'trafo_loading_percent': 30.0}, 0.0 * FULL, 'transformer Trafo'),
])
def test_refusal_names_the_binding_element(limits, shares, needle):
    fn = _feeder(**limits)
    c = check_dispatch(fn, shares)
    assert not c.ok and needle in c.reason and c.margin < 0.0, c.reason


def test_check_refuses_bad_shares(cigre):
    with pytest.raises(FeederError, match='finite'):
        check_dispatch(cigre, np.full((6, 2), np.nan))
    with pytest.raises(FeederError, match='shape'):
        check_dispatch(cigre, np.zeros((5, 2)))


def _equal(n, cap=None):
    """A stand-in certified split: equal shares, refused above ``cap`` W per inverter."""
    def split(total):
        total = np.asarray(total, float)
        if cap is not None and total[0] / n > cap:
            reached = total * (cap * n / total[0])
            return np.tile(reached / n, (n, 1)), reached, f'inv1 (upper limit) at {total[0] / n:.0f} W'
        return np.tile(total / n, (n, 1)), total, 'ok'
    return split


def test_feeder_dispatch_stops_at_the_network_and_names_it():
    fn = _feeder(vm_pu=[0.94, 1.035])
    d = feeder_dispatch(fn, _equal(6), (48000.0, 0.0), (0.0, 0.0), bisect_steps=10)
    assert not d.achievable and 0.0 < d.alpha < 1.0 and 'bus Bus C1' in d.reason, d.reason
    assert check_dispatch(fn, d.shares).ok
    above = np.tile([d.total[0] / 6 + 48000.0 / 6 / 2 ** 9, 0.0], (6, 1))
    assert not check_dispatch(fn, above).ok, 'the bisection stopped below the limit'


def test_feeder_dispatch_names_the_certificate_when_it_binds(cigre):
    d = feeder_dispatch(cigre, _equal(6, cap=5000.0), (48000.0, 0.0), (0.0, 0.0))
    assert not d.achievable and 'certificate: inv1' in d.reason, d.reason
    assert abs(d.total[0] - 30000.0) < 1e-6 and d.check.ok, (d.total, d.reason)
    ok = feeder_dispatch(cigre, _equal(6), (24000.0, 0.0), (0.0, 0.0))
    assert ok.achievable and ok.alpha == 1.0, ok.reason


def test_opf_anchor_respects_every_limit_and_bounds_the_dispatch():
    fn = _feeder(vm_pu=[0.94, 1.035])
    o = opf_max_total(fn, fn.feeder.loads.factor[0])
    assert o['converged'], o
    ref = pandapower_flow(fn, np.stack([o['p'], o['q']], axis=1), fn.feeder.loads.factor[0])
    vm = np.array([v for k, v in ref['vm_pu'].items()])
    assert vm.max() <= 1.035 + 1e-4, vm.max()
    d = feeder_dispatch(fn, _equal(6), (48000.0, 0.0), (0.0, 0.0), bisect_steps=10)
    # the OPF places power and reactive power freely: it delivers at least the equal split
    assert o['total_p'] >= d.total[0] - 1.0, (o['total_p'], d.total)

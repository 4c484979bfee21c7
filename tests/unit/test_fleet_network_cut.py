"""The fleet's dispatch cut by the feeder's network (inv_fleet.network_cut)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import yaml

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_feeder.bounds import inverter_bounds
from inv_feeder.check import check_dispatch
from inv_feeder.feeder import parse_feeder
from inv_feeder.network import build
from inv_fleet.dispatch import dispatch
from inv_fleet.fleet_model import FleetModel, Unit
from inv_fleet.network_cut import network_cut

FEEDER = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'


def _setup(vm_hi):
    d = yaml.safe_load(FEEDER.read_text())
    d = copy.deepcopy(d)
    d['feeder']['limits']['vm_pu'] = [0.94, vm_hi]
    fn = build(parse_feeder(d))
    b = inverter_bounds(fn)
    model = FleetModel([Unit(PlantParams(vg_min=float(lo), vg_max=float(hi)), DEFAULT_GAIN,
                             DEFAULT_TS) for lo, hi in zip(b.vg_min, b.vg_max)])
    return fn, model


def test_a_split_the_network_allows_is_kept():
    fn, model = _setup(1.06)
    x0 = np.zeros((6, 2))
    d = dispatch(model, x0, (3000.0, 0.0), bound=False)
    cut = network_cut(fn, model, x0, d)
    assert cut.achievable and np.array_equal(cut.shares, d.shares) and 'network ok' in cut.reason


def test_a_split_the_network_refuses_is_cut_and_names_the_bus():
    # a band whose top lies between the fleet at rest and the fleet at 6 kW
    fn, model = _setup(1.06)
    x0 = np.zeros((6, 2))
    d6 = dispatch(model, x0, (6000.0, 0.0), bound=False)
    assert d6.achievable, d6.reason
    rest = float(check_dispatch(fn, np.zeros((6, 2))).vm_hi[fn.others].max())
    full = float(check_dispatch(fn, d6.shares).vm_hi[fn.others].max())
    assert full > rest + 1e-4, (rest, full)
    fn, model = _setup(0.5 * (rest + full))
    cut = network_cut(fn, model, x0, dispatch(model, x0, (6000.0, 0.0), bound=False))
    assert not cut.achievable and 0.0 < cut.alpha < 1.0, cut.reason
    assert 'network refuses' in cut.reason and 'bus Bus' in cut.reason, cut.reason
    assert check_dispatch(fn, cut.shares).ok and all(c.admitted for c in cut.certificates)
    assert abs(cut.shares.sum(axis=0)[0] - cut.total[0]) < 1e-6 and 0.0 < cut.total[0] < 6000.0

"""Benchmark of the feeder (issue 24, item 6), ROS-free.

Run: ``./run bench feeder [--n 6 12 24] [--grid 41] [--repeat 3]`` (``./run exec python bench/bench_feeder.py``).

1. Power flows per second on CIGRE LV: this package's Z-bus fixed point
   (:meth:`inv_feeder.network.FeederNetwork.solve`, one scenario and a batch of 1000) and
   pandapower's ``runpp`` (Newton-Raphson, numba absent) for reference.
2. Dispatch time against N (6, 12, 24 inverters on CIGRE LV's 0.4 kV buses, round robin,
   Table I plants, shipped gain, from rest): the feeder bounds (once, at start-up), and the
   feeder-aware dispatch (:func:`inv_feeder.check.feeder_dispatch` around
   :func:`inv_fleet.dispatch.dispatch` under the feeder bounds) of an achievable total
   (2 % of the fleet's P capacity) and of the full capacity (bisection).
3. Admitted fraction per inverter (``achievable_mask``, mode sampled, from rest, over the
   paper's domain) with its feeder bounds against the box 105.6-114.4 V, on CIGRE LV and
   on Kerber's rural cable network 1.
4. The largest deliverable P total of the six-inverter feeder at the lightest load
   (Q total 0): pandapower's OPF (no transient limit, Q free), the feeder-aware dispatch
   (feeder bounds + network check), the box-bounded certificates of today (no network).
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from pathlib import Path

import numpy as np
import yaml

from inv_certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_feeder import _pandapower as ppw
from inv_feeder.bounds import inverter_bounds
from inv_feeder.check import feeder_dispatch, opf_max_total
from inv_feeder.feeder import parse_feeder
from inv_feeder.network import build
from inv_fleet.dispatch import dispatch
from inv_fleet.fleet_model import FleetModel, Unit

ROOT = Path(__file__).resolve().parents[1]
CIGRE = ROOT / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'
KERBER = ROOT / 'ros_ws/src/inv_feeder/feeders/kerber_landnetz_kabel_1.yaml'
BOX = PlantParams()


def _feeder(n: int):
    d = yaml.safe_load(CIGRE.read_text())
    if n == len(d['feeder']['inverters']):
        return build(parse_feeder(d))
    base = build(parse_feeder(d))
    net = base.net
    lv = [str(net.bus.at[b, 'name']) for b in net.bus.index
          if net.bus.at[b, 'vn_kv'] < 1.0 and b not in set(net.trafo.lv_bus)]
    d = copy.deepcopy(d)
    d['feeder']['inverters'] = [{'name': f'inv{i + 1}', 'bus': lv[(7 * i) % len(lv)]}
                                for i in range(n)]
    return build(parse_feeder(d))


def _model(fn, bounds=None):
    units = []
    for i in range(fn.inv_bus.size):
        p = BOX if bounds is None else PlantParams(vg_min=float(bounds.vg_min[i]),
                                                   vg_max=float(bounds.vg_max[i]))
        units.append(Unit(p, DEFAULT_GAIN, DEFAULT_TS))
    return FleetModel(units)


def _certified(model, n, names):
    x0s = np.zeros((n, 2))

    def split(total):
        d = dispatch(model, x0s, total, bound=False, names=names)
        return d.shares, d.total, d.reason
    return split


def solves(fn):
    print('1. power flows per second, CIGRE LV (44 buses, 41 in the case)')
    s = fn.injections(np.zeros((fn.inv_bus.size, 2)), 0.4)
    reps = 2000
    t0 = time.perf_counter()
    for _ in range(reps):
        fn.solve(s)
    one = (time.perf_counter() - t0) / reps
    batch = np.tile(s, (1000, 1))
    t0 = time.perf_counter()
    fn.solve(batch)
    bt = time.perf_counter() - t0
    net = copy.deepcopy(fn.net)
    t0 = time.perf_counter()
    for _ in range(10):
        ppw.run_pf(net)
    pp_t = (time.perf_counter() - t0) / 10
    print('| solver | time per solve | solves/s |\n|---|---|---|')
    print(f'| Z-bus fixed point, one scenario | {one * 1e3:.3f} ms | {1 / one:,.0f} |')
    print(f'| Z-bus fixed point, batch of 1000 | {bt:.3f} s per batch | {1000 / bt:,.0f} |')
    print(f'| pandapower runpp (Newton-Raphson) | {pp_t * 1e3:.1f} ms | {1 / pp_t:.1f} |')


def _load() -> str:
    return 'load average ' + ', '.join(f'{x:.2f}' for x in os.getloadavg())


def _timed(repeat, fn):
    """(the last answer, median and range of its compute_time_s over ``repeat`` runs);
    every run must decide the same."""
    runs = [fn() for _ in range(max(1, repeat))]
    assert all(r.total == runs[0].total and r.reason == runs[0].reason for r in runs), \
        'a repeated dispatch decided differently'
    t = sorted(r.compute_time_s for r in runs)
    return runs[-1], t[len(t) // 2], (t[0], t[-1])


def dispatch_time(ns, repeat=3):
    print(f'\n2. dispatch time against N (CIGRE LV, from rest; wall s, median of {repeat} runs '
          f'[min-max]; {_load()})')
    print('| N | bounds | feeder dispatch of 2 % capacity | achievable | full capacity '
          '(bisection) | reached | binding at the request |\n|---|---|---|---|---|---|---|')
    for n in ns:
        fn = _feeder(n)
        t0 = time.perf_counter()
        b = inverter_bounds(fn)
        tb = time.perf_counter() - t0
        cert = _certified(_model(fn, b), n, list(fn.feeder.names))
        cap = float(fn.p_box[:, 1].sum())
        d1, t1, r1 = _timed(repeat, lambda: feeder_dispatch(fn, cert, (0.02 * cap, 0.0),
                                                            (0.0, 0.0)))
        d2, t2, r2 = _timed(repeat, lambda: feeder_dispatch(fn, cert, (cap, 0.0), (0.0, 0.0),
                                                            bisect_steps=8))
        why = d2.reason.split('binding: ')[-1]
        why = why[:80] + ('...' if len(why) > 80 else '')
        print(f'| {n} | {tb * 1e3:.1f} ms | {t1:.3f} s [{r1[0]:.3f}-{r1[1]:.3f}] | '
              f'{d1.achievable} | {t2:.3f} s [{r2[0]:.3f}-{r2[1]:.3f}] | {d2.total[0]:.0f} W '
              f'({100 * d2.alpha:.0f} %) | {why} |')
    print(f'({_load()} after the table)')


def admitted(fn, grid_n):
    print(f'\n3. admitted fraction per inverter, {fn.feeder.name} (mode sampled, from rest, '
          f'paper domain {grid_n} x {grid_n})')
    dom = paper_domain(p_range=(0.0, 8000.0, grid_n), q_range=(-2500.0, 200.0, grid_n))
    b = inverter_bounds(fn)
    box = achievable_mask(BOX, dom, (0.0, 0.0), DEFAULT_GAIN, ts=DEFAULT_TS).mean()
    print(f'| inverter | bus | feeder V_G bounds (V) | admitted, feeder | admitted, box '
          f'105.6-114.4 V |\n|---|---|---|---|---|')
    for i, name in enumerate(fn.feeder.names):
        p = PlantParams(vg_min=float(b.vg_min[i]), vg_max=float(b.vg_max[i]))
        fr = achievable_mask(p, dom, (0.0, 0.0), DEFAULT_GAIN, ts=DEFAULT_TS).mean()
        print(f'| {name} | {fn.bus_name[int(fn.inv_bus[i])]} | {b.vg_min[i]:.2f} - '
              f'{b.vg_max[i]:.2f} | {100 * fr:.1f} % | {100 * box:.1f} % |')


def deliverable(fn):
    f = fn.feeder.loads.factor[0]
    print(f'\n4. largest deliverable P total, six inverters, loads x {f:g} (Q total 0 for the '
          f'dispatches)')
    n = fn.inv_bus.size
    cap = float(fn.p_box[:, 1].sum())
    t0 = time.perf_counter()
    o = opf_max_total(fn, f)
    topf = time.perf_counter() - t0
    b = inverter_bounds(fn)
    names = list(fn.feeder.names)
    lf = fn.feeder.loads.factor
    dfeed = feeder_dispatch(fn, _certified(_model(fn, b), n, names), (cap, 0.0), (0.0, 0.0),
                            bisect_steps=10, factor_box=(f, f))
    dbox = dispatch(_model(fn), np.zeros((n, 2)), (cap, 0.0), bound=False, names=names)
    print('| method | total P (W) | of capacity | time |\n|---|---|---|---|')
    print(f'| OPF (pandapower runopp; no transient limit, Q free) | {o["total_p"]:.0f} | '
          f'{100 * o["total_p"] / cap:.1f} % | {topf:.2f} s |')
    print(f'| feeder bounds + network check (this package) | {dfeed.total[0]:.0f} | '
          f'{100 * dfeed.total[0] / cap:.1f} % | {dfeed.compute_time_s:.2f} s |')
    print(f'| box 105.6-114.4 V certificates, no network (today) | {dbox.total[0]:.0f} | '
          f'{100 * dbox.total[0] / cap:.1f} % | {dbox.compute_time_s:.2f} s |')
    print(f'\nfeeder dispatch: {dfeed.reason}\nbox dispatch: {dbox.reason}')
    print(f'(load range of the bounds: {lf[0]:g}-{lf[1]:g}; the network check of this table '
          f'at loads x {f:g})')


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, nargs='+', default=[6, 12, 24])
    ap.add_argument('--grid', type=int, default=41, help='points per axis of the domain')
    ap.add_argument('--repeat', type=int, default=3, help='runs of each timed dispatch')
    args = ap.parse_args(argv)
    print(time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()), _load())
    fn = _feeder(6)
    solves(fn)
    dispatch_time(args.n, args.repeat)
    admitted(fn, args.grid)
    admitted(build(parse_feeder(yaml.safe_load(KERBER.read_text()))), args.grid)
    deliverable(fn)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

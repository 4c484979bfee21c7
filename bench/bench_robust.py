"""Robust certificate (prototype, issue 22): S on the paper domain from the origin, the upper
bound from a grid of plants, and the cost against the exact certificate in the same run.

    ./run bench robust [--cells 4 8] [--grid 9] [--r 0.3] [--l 0.1]

S exact: ``achievable_mask`` (mode sampled). S robust: ``robust_walk`` for every plant of the
box R (1 +- r), L (1 +- l). Upper bound: the fraction of the domain that no plant of an
``n x n`` grid over the box (corners and the nominal plant included) drives across a limit,
with the worst V_G at every step (tests/robust_reference.py, independent matrices), 300
steps and the steady state; evaluated on the exactly admitted points (the nominal plant is a
grid plant, so the others fail for it). Fewer checked steps only enlarge that set: it bounds
from above what any sound robust certificate admits. Costs are ratios to the exact
certificate timed in the same run (the machine is shared); the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tests'))

from robust_reference import grid_margins, plant_grid  # noqa: E402

from inv_certificate import achievable_mask, certify  # noqa: E402
from inv_certificate import robust_walk as rw  # noqa: E402
from inv_certificate.domain import paper_domain  # noqa: E402
from inv_certificate.uncertainty import PlantUncertainty  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402


def _best(fn, n=3):
    out, best = None, float('inf')
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--cells', type=int, nargs='+', default=[4, 8])
    ap.add_argument('--grid', type=int, default=9)
    ap.add_argument('--r', type=float, default=0.3)
    ap.add_argument('--l', type=float, default=0.1)
    ap.add_argument('--points', type=int, default=20, help='setpoints timed one by one')
    a = ap.parse_args(argv)
    print(f'load average at start: {os.getloadavg()}')
    p = PlantParams()
    k = np.array(DEFAULT_GAIN).reshape(2, 2)
    ts = DEFAULT_TS
    dom = paper_domain()
    x0 = np.zeros(2)
    exact, t_mask = _best(lambda: achievable_mask(p, dom, x0, k, ts=ts))
    print(f'paper domain {dom.shape[0]} points, shipped K, ts {ts * 1e3:g} ms, from the origin')
    print(f'S exact = {exact.mean():.4f} ({exact.sum()} points), mask {t_mask * 1e3:.1f} ms')
    unc = PlantUncertainty.relative(p, r=a.r, l=a.l)
    rng = np.random.default_rng(0)
    sample = dom[rng.choice(dom.shape[0], a.points, replace=False)]
    _, t_cert = _best(lambda: [certify(p, x, x0, k, ts=ts) for x in sample])
    t_cert /= a.points
    print(f'certify one point: {t_cert * 1e6:.0f} us (mean of {a.points})')
    print(f'box: R {a.r * 100:g} %, L {a.l * 100:g} % '
          f'(R in [{unc.r[0]:.4g}, {unc.r[1]:.4g}] ohm, L in [{unc.l[0] * 1e3:.4g}, '
          f'{unc.l[1] * 1e3:.4g}] mH)')
    pts = dom[exact]
    plants = plant_grid(*unc.r, *unc.l, a.grid, a.grid)
    t = time.perf_counter()
    margin, _ = grid_margins(p.as_dict(), plants, k, ts, pts, x0, steps=300, n_vg=2)
    t_grid = time.perf_counter() - t
    ub = int(np.sum(margin >= 1e-9))
    margin_all = np.full(dom.shape[0], np.nan)          # checked on the exactly admitted
    margin_all[exact] = margin
    print(f'upper bound (every plant of a {a.grid}x{a.grid} grid, 300 steps + steady): '
          f'S <= {ub / dom.shape[0]:.4f} ({ub} points; {int(np.sum(margin < 0))} exactly '
          f'admitted points cross a limit on some grid plant, worst by '
          f'{-min(0.0, float(margin.min())) * 1e3:.0f} mV) [{t_grid:.0f} s]')
    for n in a.cells:
        t = time.perf_counter()
        rl = rw.robust_loop(p, k, ts, unc, cells=(n, n, 1))
        t_build = time.perf_counter() - t
        res, t_walk = _best(lambda: rw.robust_walk(rl, dom, x0), n=2)
        _, t_one = _best(lambda: [rw.robust_walk(rl, x[None], x0) for x in sample], n=2)
        t_one /= a.points
        bad = int(np.sum(res.admitted & ~exact))
        why = np.bincount(res.why, minlength=5)
        print(f'  cells {n}x{n}: S robust = {res.admitted.mean():.4f} ({res.admitted.sum()}), '
              f'rejections step/steady/cap/contraction {why[1]}/{why[2]}/{why[3]}/{why[4]}, '
              f'admitted but not exactly admitted {bad}, admitted but crossing on a grid '
              f'plant {int(np.sum(res.admitted & (margin_all < 0.0)))}')
        print(f'    mask {t_walk * 1e3:.0f} ms = {t_walk / t_mask:.1f} x the exact mask '
              f'(+ {t_build * 1e3:.0f} ms once per gain and box); one point '
              f'{t_one * 1e3:.2f} ms = {t_one / t_cert:.1f} x certify')
    print(f'load average at end: {os.getloadavg()}')


if __name__ == '__main__':
    main()

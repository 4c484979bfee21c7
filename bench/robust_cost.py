"""Cost of the robust mask against the exact one in the same run (issue 22, item 6).

``./run exec python bench/robust_cost.py [--profile] [--repeat N]``: the paper domain from the
origin, shipped gain, box R +- 30 %, L +- 10 %; the cells built once first (cached, as in a
running node), then ``N`` interleaved pairs (exact mask, robust mask), CPU time per call; prints
the medians, their ratio and the load average. ``--profile``: cProfile of one robust mask, the
top functions by cumulative time.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

import numpy as np

from inv_certificate import PlantUncertainty, achievable_mask
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--repeat', type=int, default=5)
    ap.add_argument('--profile', action='store_true')
    a = ap.parse_args()
    p = PlantParams()
    k = np.array(DEFAULT_GAIN).reshape(2, 2)
    box = PlantUncertainty.relative(p, r=0.3, l=0.1)
    dom = paper_domain()
    z = np.zeros(2)
    t = time.process_time()
    robust = achievable_mask(p, dom, z, k, ts=DEFAULT_TS, uncertainty=box)
    first = time.process_time() - t
    exact = achievable_mask(p, dom, z, k, ts=DEFAULT_TS)
    te, tr = [], []
    for _ in range(a.repeat):
        t = time.process_time()
        achievable_mask(p, dom, z, k, ts=DEFAULT_TS)
        te.append(time.process_time() - t)
        t = time.process_time()
        achievable_mask(p, dom, z, k, ts=DEFAULT_TS, uncertainty=box)
        tr.append(time.process_time() - t)
    me, mr = float(np.median(te)), float(np.median(tr))
    print(f'admitted: exact {int(exact.sum())}, robust {int(robust.sum())} of {dom.shape[0]}')
    print(f'robust mask first call (cells built) {first:.3f} s; cached: exact {me * 1e3:.2f} ms, '
          f'robust {mr * 1e3:.1f} ms, ratio {mr / me:.0f}x (median of {a.repeat} pairs, CPU time); '
          f'load average {os.getloadavg()[0]:.2f}')
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        achievable_mask(p, dom, z, k, ts=DEFAULT_TS, uncertainty=box)
        pr.disable()
        pstats.Stats(pr).sort_stats('cumulative').print_stats(18)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

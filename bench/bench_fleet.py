"""Benchmark of the fleet dispatch core (issue 13, item 5, the core part). Not a test.

Run: ``./run exec python bench/bench_fleet.py [--requests R]``. For N = 1, 2, 4, 8,
16 inverters (seeded heterogeneous plants, random states), R dry-run dispatches of
random totals: latency p50 / p99 over the achievable ones of :func:`inv_fleet.dispatch.dispatch`
(split search + ``certify`` of every share + the SOCP bound), without a time
budget (deterministic) and with the dispatcher node's default budget, plus the
achieved smallest margin and the gap to the bound. Also the latency of an
unachievable request (bisection on the segment). Target: dry-run p99 <= 50 ms.
The real-time multi-process fleet (``./run up --fleet``) is the next wave.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet.dispatch import FleetModel, Unit, dispatch

TARGET_P99 = 0.050
BUDGET = 0.03


def _fleet(n, rng):
    units = []
    for _ in range(n):
        p = PlantParams(r=float(rng.uniform(0.08, 0.22)), l=float(rng.uniform(0.0035, 0.0055)))
        units.append(Unit(p, DEFAULT_GAIN if is_stabilising(p, DEFAULT_GAIN, DEFAULT_TS)
                          else (0.0, 0.0, 0.0, 0.0), DEFAULT_TS))
    return units


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--requests', type=int, default=30, help='dispatches per N (default 30)')
    args = ap.parse_args()
    print(f'{"N":>3} {"budget":>7} {"p50 ms":>8} {"p99 ms":>8} {"margin V":>9} {"gap V":>7} '
          f'{"unach. p50 ms":>14} {"cases":>6}  target p99 <= {TARGET_P99 * 1e3:.0f} ms')
    ok = True
    for n in (1, 2, 4, 8, 16):
        rng = np.random.default_rng(n)
        model = FleetModel(_fleet(n, rng))
        dispatch(model, np.zeros((n, 2)), [500.0 * n, 0.0])           # warm caches, compile
        cases = []
        for _ in range(args.requests):
            x0s = np.column_stack([rng.uniform(0, 1500, n), rng.uniform(-200, 100, n)])
            tot = np.array([rng.uniform(300, 1500) * n, rng.uniform(-150, 50) * n])
            cases.append((x0s, tot))
        for budget in (None, BUDGET):
            times, margins, gaps = [], [], []
            for x0s, tot in cases:
                t = time.perf_counter()
                d = dispatch(model, x0s, tot, budget_s=budget)
                dt = time.perf_counter() - t
                if d.achievable:              # the dry-run target is about achievable totals
                    times.append(dt)
                    margins.append(d.min_margin)
                    if d.gap is not None:
                        gaps.append(d.gap)
            un = []
            for x0s, _tot in cases[:5]:
                t = time.perf_counter()
                dispatch(model, x0s, [30000.0 * n, 0.0], budget_s=budget)
                un.append(time.perf_counter() - t)
            if not times:
                print(f'{n:>3}: no achievable case drawn')
                continue
            p99 = _pct(times, 99)
            if budget is not None:
                ok &= p99 <= TARGET_P99
            print(f'{n:>3} {"none" if budget is None else f"{budget * 1e3:.0f} ms":>7} '
                  f'{_pct(times, 50) * 1e3:8.1f} {p99 * 1e3:8.1f} '
                  f'{np.median(margins) if margins else float("nan"):9.3f} '
                  f'{np.median(gaps) if gaps else float("nan"):7.3f} {_pct(un, 50) * 1e3:14.1f} '
                  f'{len(times):>3}/{len(cases)}')
    print('dispatch p99 target (with the node\'s budget):', 'met' if ok else 'NOT met')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

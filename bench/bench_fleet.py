"""Benchmark of the fleet (issue 13, item 5): the dispatch core and the real-time fleet.

Run: ``./run bench fleet [--seconds S] [--n 1 2 4 8 16] [--requests R] [--core-only |
--realtime-only] [--no-lockstep]`` (``./run exec python bench/bench_fleet.py ...``).

1. The dispatch core (:func:`inv_fleet.dispatch.dispatch`, no ROS) for N = 1, 2, 4, 8,
   16 (seeded heterogeneous plants, random states), R dry-run dispatches of random
   totals: CPU time (``time.process_time``) of each part -- the split search, ``certify``
   of every share, the SOCP bound (cvxpy, computed by the node off the search's path)
   -- and the wall-time p50 / p99 of search + certify with the node's default budget,
   over the achievable totals; the achieved margin and the gap to the bound; the wall time
   of an unachievable request (bisection on the segment).
2. The real-time fleet over DDS (``bench/bench_fleet_realtime.py``): for every N a fleet
   at 1 kHz as ``./run up --fleet --record`` starts it, S seconds (default 60) per N:
   late/missed commands per inverter, CPU of every process, discovery time, dispatch
   latency (service round trip, and the dispatcher's own compute within it), the skew
   of a commit, recorded == published; each against its target, and the largest N that
   meets every target in the run. Then the lockstep throughput (one process).

Targets: < 0.1 % late over 60 s; dispatch dry-run p99 <= 50 ms; skew <= 2 periods.
The machine is shared: the load average is printed; wall-clock figures are "loaded".
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet.dispatch import _certify_all, dispatch, split_total
from inv_fleet.fleet_model import FleetModel, Unit
from inv_fleet.margin_bound import margin_upper_bound

TARGET_P99 = 0.050
#: Issue 25's core targets: p99 <= 50 ms up to N = 16, <= 250 ms above (N = 100).
TARGET_P99_LARGE = 0.250


def target_p99(n: int) -> float:
    """The dispatch core's p99 target (s) for a fleet of ``n``."""
    return TARGET_P99 if n <= 16 else TARGET_P99_LARGE
BUDGET = 0.03


def _fleet(n, rng):
    units = []
    for _ in range(n):
        p = PlantParams(r=float(rng.uniform(0.08, 0.22)), l=float(rng.uniform(0.0035, 0.0055)))
        units.append(Unit(p, DEFAULT_GAIN if is_stabilising(p, DEFAULT_GAIN, DEFAULT_TS)
                          else (0.0, 0.0, 0.0, 0.0), DEFAULT_TS))
    return units


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else float('nan')


def core(requests: int, ns=(1, 2, 4, 8, 16)) -> bool:
    """The dispatch-core table; True when the p99 target is met at every N."""
    print('dispatch core (no ROS): CPU ms per part (median / max), wall ms of search + certify '
          f'with the node\'s {BUDGET * 1e3:.0f} ms budget (p50 / p99, achievable totals)')
    print(f'{"N":>3} {"search CPU":>13} {"certify CPU":>12} {"bound CPU":>12} '
          f'{"wall p50/p99":>14} {"margin V":>9} {"gap V":>7} {"unach. wall p50":>15} '
          f'{"cases":>6}  target p99 <= {TARGET_P99 * 1e3:.0f} ms (N <= 16), '
          f'{TARGET_P99_LARGE * 1e3:.0f} ms (N > 16)')
    ok = True
    for n in ns:
        rng = np.random.default_rng(n)
        model = FleetModel(_fleet(n, rng))
        dispatch(model, np.zeros((n, 2)), [500.0 * n, 0.0])           # warm caches, compile
        cases = []
        for _ in range(requests):
            x0s = np.column_stack([rng.uniform(0, 1500, n), rng.uniform(-200, 100, n)])
            tot = np.array([rng.uniform(300, 1500) * n, rng.uniform(-150, 50) * n])
            cases.append((x0s, tot))
        c_search, c_cert, c_bound, wall, margins, gaps = [], [], [], [], [], []
        for x0s, tot in cases:
            c = time.process_time()
            sp = split_total(model, x0s, tot)
            c1 = time.process_time()
            _certify_all(model, sp.shares, x0s)
            c2 = time.process_time()
            bnd, _st = margin_upper_bound(model, x0s, tot)
            c3 = time.process_time()
            c_search.append(c1 - c)
            c_cert.append(c2 - c1)
            c_bound.append(c3 - c2)
            t = time.perf_counter()
            d = dispatch(model, x0s, tot, budget_s=BUDGET, bound=False)
            dt = time.perf_counter() - t
            if d.achievable:              # the dry-run target is about achievable totals
                wall.append(dt)
                margins.append(d.min_margin)
                if bnd is not None:
                    gaps.append(bnd - d.min_margin)
        un = []
        for x0s, _tot in cases[:5]:
            t = time.perf_counter()
            dispatch(model, x0s, [30000.0 * n, 0.0], budget_s=BUDGET)
            un.append(time.perf_counter() - t)
        p99 = _pct(wall, 99)
        ok &= bool(wall) and p99 <= target_p99(n)
        f = lambda xs: f'{np.median(xs) * 1e3:5.1f}/{max(xs) * 1e3:<6.1f}'   # noqa: E731
        print(f'{n:>3} {f(c_search):>13} {f(c_cert):>12} {f(c_bound):>12} '
              f'{_pct(wall, 50) * 1e3:6.1f}/{p99 * 1e3:<7.1f} '
              f'{np.median(margins) if margins else float("nan"):9.3f} '
              f'{np.median(gaps) if gaps else float("nan"):7.3f} {_pct(un, 50) * 1e3:15.1f} '
              f'{len(wall):>3}/{len(cases)}  {"ok" if wall and p99 <= target_p99(n) else "MISSED"}')
    print('dispatch core p99 target (search + certify, with the node\'s budget):',
          'met' if ok else 'NOT met', '(the bound is computed while the admissions answer)')
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench fleet', description=__doc__.splitlines()[0])
    ap.add_argument('--requests', type=int, default=None,
                    help='dispatches per N (default 30 for the core, 10 in real time)')
    ap.add_argument('--seconds', type=float, default=60.0, help='real-time window per N')
    ap.add_argument('--n', type=int, nargs='+', default=[1, 2, 4, 8, 16])
    ap.add_argument('--ts', type=float, default=0.001, help='control period, s')
    g = ap.add_mutually_exclusive_group()
    g.add_argument('--core-only', action='store_true')
    g.add_argument('--realtime-only', action='store_true')
    ap.add_argument('--no-lockstep', action='store_true')
    ap.add_argument('--processes', choices=('inverter', 'node'), default='inverter',
                    help='one process per inverter, its nodes composed (default), or one per node')
    args = ap.parse_args(argv)
    if not args.realtime_only:
        core(args.requests or 30, args.n)
    if not args.core_only:
        import bench_fleet_realtime as rt
        rt.run(args.n, args.seconds, args.requests or 10, args.ts,
               do_lockstep=not args.no_lockstep, processes=args.processes)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

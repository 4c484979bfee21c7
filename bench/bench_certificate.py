"""Benchmark of the achievability certificate (issue 3, item 4). Not a test.

Run: ``python bench/bench_certificate.py`` inside the project environment
(``./run bench certificate``). Prints each figure against its target (``ok``, or
``MISSED`` with the figure and the target); the baseline of the map is a per-setpoint
loop of ``certify`` in the same run. The request-path figures (issue 25: one ``certify``
from the origin over random points of the paper domain, ``achievable_mask`` on a 101 x 97
grid) are CPU time (``time.process_time``, best of several repeats) printed beside the same
figure of the certificate as it was at commit be58b58 (``bench/frozen_be58b58``, a frozen
copy for this bench only), measured in the same run, and as a ratio to it.

Exit status, as the other benches: 0 when it ran (targets met or MISSED: a speed figure
depends on the machine and its load), 1 on an error of the code measured (the map and the
loop disagree on a decision), 2 on a usage error.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from inv_certificate.certificate import achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

sys.path.insert(0, str(Path(__file__).resolve().parent))
from frozen_be58b58 import certify_frozen as _frozen  # noqa: E402

#: The shipped gain (inv_core/controller.yaml): the speed targets are stated for it.
K = np.array(DEFAULT_GAIN, dtype=float)
#: The gain of the earlier benchmark, kept for comparison.
K_FIXED = np.array([[0.08, 0.06], [-0.02, 0.16]])
ORIGIN = np.zeros(2)

#: Targets: one certify (s), the map's speed-up over the loop (x), mode paper per setpoint (s).
CERTIFY_TARGET_S = 100e-6
MAP_RATIO_TARGET = 100.0
PAPER_TARGET_S = 4e-3
#: Setpoints of the paper domain (seeded sample) timed in mode paper.
PAPER_POINTS = 200
#: Request path (issue 25): one certify from the origin (s), the 101 x 97 mask (s).
REQUEST_TARGET_S = 20e-6
MASK_TARGET_S = 1e-3
#: Random points of the paper domain the request-path figure is taken over.
REQUEST_POINTS = 391
GRID_SHAPE = (101, 97)


def _cpu_best(fn, repeats=7):
    """Best CPU time (s) of ``fn()`` over ``repeats`` runs."""
    best = float('inf')
    for _ in range(repeats):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def request_path(params, dom, gain=None):
    """``(now_s, frozen_s, n_differ, n)``: CPU time of one certify from the origin over
    :data:`REQUEST_POINTS` seeded random points of the paper domain, today's code and the
    frozen be58b58 copy, and how many decisions differ between them."""
    gain = K if gain is None else gain
    rng = np.random.default_rng(25)
    pts = [dom[i].copy() for i in rng.choice(len(dom), REQUEST_POINTS, replace=False)]
    origin = np.zeros(2)
    now = [certify(params, x, origin, gain).admitted for x in pts]          # warm
    old = [_frozen.certify(params, x, origin, gain).admitted for x in pts]
    t_now = _cpu_best(lambda: [certify(params, x, origin, gain) for x in pts])
    t_old = _cpu_best(lambda: [_frozen.certify(params, x, origin, gain) for x in pts])
    n = len(pts)
    return t_now / n, t_old / n, sum(a != b for a, b in zip(now, old)), n


def request_breakdown(params, dom, gain=None):
    """Where one request-path ``certify`` spends its CPU time (s per call, over the same
    :data:`REQUEST_POINTS` points as :func:`request_path`): the input checks (``_gain`` and
    two ``_vector``), the steady state (``steady_one``), the walk (``walk_one``), the whole
    call, and what one numpy elementwise operation on a block of the walk's shape (5 x 16)
    costs here: the floor of a walk made of such operations."""
    from inv_certificate import _walk, inputs
    from inv_certificate.certificate import _loop
    gain = K if gain is None else gain
    rng = np.random.default_rng(25)
    pts = [dom[i].copy() for i in rng.choice(len(dom), REQUEST_POINTS, replace=False)]
    origin = np.zeros(2)
    k, key = inputs._gain(gain)
    ld = _loop(params, k, 'sampled', 1e-3, key)
    steady = [_walk.steady_one(ld, float(x[0]), float(x[1])) for x in pts]
    n = len(pts)

    def checks():
        for x in pts:
            inputs._gain(gain)
            inputs._vector('x_ref', x)
            inputs._vector('x0', origin)

    t_checks = _cpu_best(checks) / n
    t_steady = _cpu_best(lambda: [_walk.steady_one(ld, float(x[0]), float(x[1]))
                                  for x in pts]) / n
    t_walk = _cpu_best(lambda: [_walk.walk_one(ld, 0.0, 0.0, float(x[0]), float(x[1]),
                                               extremes=True, steady=s)
                                for x, s in zip(pts, steady)]) / n
    t_all = _cpu_best(lambda: [certify(params, x, origin, gain) for x in pts]) / n
    a, b = np.ones((5, 16)), np.full((5, 16), 2.0)
    t_op = _cpu_best(lambda: [a * b for _ in range(2000)]) / 2000
    return t_checks, t_steady, t_walk, t_all, t_op


def grid_mask(params, dom, gain=None):
    """``(now_s, frozen_s, n_differ, n)``: CPU time of ``achievable_mask`` from the origin on
    a :data:`GRID_SHAPE` grid over the paper domain's bounding box, today's and frozen."""
    gain = K if gain is None else gain
    lo, hi = dom.min(axis=0), dom.max(axis=0)
    pp, qq = np.meshgrid(np.linspace(lo[0], hi[0], GRID_SHAPE[0]),
                         np.linspace(lo[1], hi[1], GRID_SHAPE[1]), indexing='ij')
    grid = np.column_stack([pp.ravel(), qq.ravel()])
    origin = np.zeros(2)
    now = achievable_mask(params, grid, origin, gain)
    old = _frozen.achievable_mask(params, grid, origin, gain)
    t_now = _cpu_best(lambda: achievable_mask(params, grid, origin, gain))
    t_old = _cpu_best(lambda: _frozen.achievable_mask(params, grid, origin, gain))
    return t_now, t_old, int(np.count_nonzero(now != old)), grid.shape[0]


def _median_certify(params, gain=K, n=2000):
    certify(params, [500.0, 0.0], ORIGIN, gain)                    # warm the cache
    times = []
    for _ in range(n):
        t = time.perf_counter()
        certify(params, [500.0, 0.0], ORIGIN, gain)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def verdict(name: str, figure: float, target: float, unit: str, *, at_most: bool,
            scale: float = 1.0) -> tuple[bool, str]:
    """``(met, words)``: ``ok`` or ``MISSED (NAME: FIGURE UNIT, target <= / >= TARGET UNIT)``."""
    met = figure <= target if at_most else figure >= target
    if met:
        return True, 'ok'
    op = '<=' if at_most else '>='
    return False, (f'MISSED ({name}: {figure * scale:.3g} {unit}, target {op} '
                   f'{target * scale:.3g} {unit})')


def main(argv=None, *, out=None) -> int:
    out = out or sys.stdout
    ap = argparse.ArgumentParser(prog='./run bench certificate',
                                 description='certificate benchmarks (ratios against a '
                                             'baseline in the same run)')
    ap.parse_args(argv)
    params = PlantParams()
    dom = paper_domain()
    missed = []

    def say(line):
        print(line, file=out, flush=True)

    def judge(name, figure, target, unit, *, at_most, scale=1.0):
        met, words = verdict(name, figure, target, unit, at_most=at_most, scale=scale)
        if not met:
            missed.append(words[len('MISSED ('):-1])
        return words

    t_req, t_req_old, n_diff, n = request_path(params, dom)
    say(f'request path: one certify (sampled, shipped K, from the origin, {n} random points of '
        f'the paper domain): {t_req * 1e6:.1f} us CPU; be58b58 code in this run '
        f'{t_req_old * 1e6:.1f} us; ratio {t_req / t_req_old:.2f} (target <= '
        f'{REQUEST_TARGET_S * 1e6:g} us) '
        + judge('request certify', t_req, REQUEST_TARGET_S, 'us', at_most=True, scale=1e6)
        + f'; decisions differing from be58b58: {n_diff} of {n}')
    t_chk, t_st, t_wk, t_all, t_op = request_breakdown(params, dom)
    say(f'  where it goes (us per call): input checks {t_chk * 1e6:.1f}, steady state '
        f'{t_st * 1e6:.1f}, the walk {t_wk * 1e6:.1f}, the rest (model checks, loop cache, '
        f'the certificate and its words) {(t_all - t_chk - t_st - t_wk) * 1e6:.1f}, of '
        f'{t_all * 1e6:.1f}; one numpy operation on a 5 x 16 block costs {t_op * 1e6:.2f} us '
        f'here, so the walk is about {t_wk / t_op:.0f} such operations')
    t_grid, t_grid_old, g_diff, g_n = grid_mask(params, dom)
    say(f'achievable_mask, {GRID_SHAPE[0]} x {GRID_SHAPE[1]} grid ({g_n} points, from the '
        f'origin): {t_grid * 1e3:.2f} ms CPU; be58b58 code in this run {t_grid_old * 1e3:.2f} ms; '
        f'ratio {t_grid / t_grid_old:.2f} (target <= {MASK_TARGET_S * 1e3:g} ms) '
        + judge('mask 101x97', t_grid, MASK_TARGET_S, 'ms', at_most=True, scale=1e3)
        + f'; decisions differing from be58b58: {g_diff} of {g_n}')

    t_one = _median_certify(params)
    say(f'certify (sampled, K={K.tolist()}, from the origin): median {t_one * 1e6:.1f} us '
        f'(target <= {CERTIFY_TARGET_S * 1e6:g} us) '
        + judge('certify median', t_one, CERTIFY_TARGET_S, 'us', at_most=True, scale=1e6))
    t_fixed = _median_certify(params, K_FIXED)
    say(f'certify (sampled, K={K_FIXED.tolist()}, from the origin): median '
        f'{t_fixed * 1e6:.1f} us (for comparison)')

    achievable_mask(params, dom[:10], ORIGIN, K)                    # warm
    t_map = min(_timed(lambda: achievable_mask(params, dom, ORIGIN, K)) for _ in range(5))
    t0 = time.perf_counter()
    loop = np.array([certify(params, x, ORIGIN, K).admitted for x in dom])
    t_loop = time.perf_counter() - t0
    mask = achievable_mask(params, dom, ORIGIN, K)
    same = bool(np.array_equal(mask, loop))
    ratio = t_loop / t_map
    say(f'achievable_mask on the paper domain ({len(dom)} points, sampled): {t_map * 1e3:.2f} ms; '
        f'per-setpoint certify loop: {t_loop * 1e3:.0f} ms; ratio {ratio:.0f}x '
        f'(target >= {MAP_RATIO_TARGET:g}x) '
        + judge('map speed-up', ratio, MAP_RATIO_TARGET, 'x', at_most=False)
        + f'; same decisions: {same}; admitted {mask.sum()} ({mask.mean():.4f})')

    rng = np.random.default_rng(0)
    pts = dom[rng.choice(len(dom), PAPER_POINTS, replace=False)]
    certify(params, pts[0], ORIGIN, np.zeros((2, 2)), mode='paper')          # compile
    for name, gain in (('K = 0', np.zeros((2, 2))), ('K = K_shipped', K)):
        t0 = time.perf_counter()
        certs = [certify(params, x, ORIGIN, gain, mode='paper') for x in pts]
        per = (time.perf_counter() - t0) / len(pts)
        say(f'mode paper (P1 + P2), {name}: {per * 1e3:.2f} ms per setpoint '
            f'(target <= {PAPER_TARGET_S * 1e3:g} ms) '
            + judge(f'mode paper, {name}', per, PAPER_TARGET_S, 'ms', at_most=True, scale=1e3))
        solvers = Counter(c.solver for c in certs)
        answered = ', '.join(f'{s} {n}' for s, n in sorted(solvers.items()))
        say(f'  answered by: {answered} of {len(pts)} setpoints'
            + ('' if len(solvers) == 1 else
               ' (Clarabel failed on the others: the reason is in each certificate)'))

    if not same:
        diff = np.flatnonzero(mask != loop)
        say(f'ERROR: achievable_mask and the certify loop disagree on {diff.size} setpoints, '
            f'e.g. {dom[diff[0]].tolist()} (mask {bool(mask[diff[0]])}, certify '
            f'{bool(loop[diff[0]])})')
        return 1
    say('all targets met' if not missed else
        f'{len(missed)} target(s) MISSED: ' + '; '.join(missed))
    return 0


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == '__main__':
    sys.exit(main())

"""Benchmark of the achievability certificate (issue 3, item 4). Not a test.

Run: ``python bench/bench_certificate.py`` inside the project environment
(``./run bench certificate``). Prints each figure against its target; the
baseline of the map is a per-setpoint loop of ``certify`` in the same run.
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from inv_certificate.certificate import achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

#: The shipped gain (inv_core/controller.yaml): the speed targets are stated for it.
K = np.array(DEFAULT_GAIN, dtype=float)
#: The gain of the earlier benchmark, kept for comparison.
K_FIXED = np.array([[0.08, 0.06], [-0.02, 0.16]])
ORIGIN = np.zeros(2)


def _median_certify(params, gain=K, n=2000):
    certify(params, [500.0, 0.0], ORIGIN, gain)                    # warm the cache
    times = []
    for _ in range(n):
        t = time.perf_counter()
        certify(params, [500.0, 0.0], ORIGIN, gain)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='./run bench certificate',
                                 description=__doc__.splitlines()[0])
    ap.parse_args(argv)              # no options: an unknown flag is an error, not ignored
    params = PlantParams()
    dom = paper_domain()
    ok = True

    t_one = _median_certify(params)
    ok &= t_one <= 100e-6
    print(f'certify (sampled, K={K.tolist()}, from the origin): median {t_one * 1e6:.1f} us '
          f'(target <= 100 us) {"PASS" if t_one <= 100e-6 else "FAIL"}')
    t_fixed = _median_certify(params, K_FIXED)
    print(f'certify (sampled, K={K_FIXED.tolist()}, from the origin): median '
          f'{t_fixed * 1e6:.1f} us (for comparison)')

    achievable_mask(params, dom[:10], ORIGIN, K)                    # warm
    t_map = min(_timed(lambda: achievable_mask(params, dom, ORIGIN, K)) for _ in range(5))
    t0 = time.perf_counter()
    loop = np.array([certify(params, x, ORIGIN, K).admitted for x in dom])
    t_loop = time.perf_counter() - t0
    mask = achievable_mask(params, dom, ORIGIN, K)
    same = bool(np.array_equal(mask, loop))
    ratio = t_loop / t_map
    ok &= ratio >= 100 and same
    print(f'achievable_mask on the paper domain ({len(dom)} points, sampled): {t_map * 1e3:.2f} ms; '
          f'per-setpoint certify loop: {t_loop * 1e3:.0f} ms; ratio {ratio:.0f}x '
          f'(target >= 100x) {"PASS" if ratio >= 100 else "FAIL"}; same decisions: {same}; '
          f'admitted {mask.sum()} ({mask.mean():.4f})')

    rng = np.random.default_rng(0)
    pts = dom[rng.choice(len(dom), 200, replace=False)]
    certify(params, pts[0], ORIGIN, np.zeros((2, 2)), mode='paper')          # compile
    for name, gain in (('K = 0', np.zeros((2, 2))), ('K = K_shipped', K)):
        t0 = time.perf_counter()
        for x in pts:
            certify(params, x, ORIGIN, gain, mode='paper')
        per = (time.perf_counter() - t0) / len(pts)
        ok &= per <= 4e-3
        print(f'mode paper (P1 + P2, Clarabel), {name}: {per * 1e3:.2f} ms per setpoint '
              f'(target <= 4 ms) {"PASS" if per <= 4e-3 else "FAIL"}')
    return 0 if ok else 1


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == '__main__':
    sys.exit(main())

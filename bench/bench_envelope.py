"""Grid envelope (issue 12): the admitted fraction S and the cost of the envelope. Not a test.

Run: ``./run bench envelope [--png PATH] [--quick]``. Prints

* S, the admitted fraction of the paper domain (161 x 109 grid, power factor >= 0.95,
  9755 points) from the origin with the shipped gain, for rates inf, 200, 50, 10, 1 V/s
  and measured V_G 106, 110, 114 V, 20 steps between measurement and switch (the table of
  docs/certificate.md, "Grid envelope"); the same with plans: over a seeded sample of 300
  steady-admissible targets (``--plans N``), the fractions admitted directly and planned by
  ``plan_transition`` (searched and proved under the envelope) and the median / p90
  duration of the plans;
* the cost: ``achievable_mask`` and ``certify`` with an envelope (110 V, 100 V/s) against
  the box in the same run (target <= 1.2x);

and writes the figure (S against rate, one line per measured V_G) to ``--png``
(default ``docs/figures/envelope_S.png``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from inv_certificate import GridEnvelope, achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import load_controller_config

RATES = (math.inf, 200.0, 50.0, 10.0, 1.0)
VGS = (106.0, 110.0, 114.0)
J = 20


def s_table(params, pts, k, ts):
    return {(vm, r): float(achievable_mask(params, pts, (0.0, 0.0), k, ts=ts,
                                           envelope=GridEnvelope(vm, r, J)).mean())
            for vm in VGS for r in RATES}


def plan_table(params, pts, k, ts, n):
    """Plans under each envelope: per (measured V_G, rate), over a fixed seeded sample of
    ``n`` steady-admissible domain targets (margin >= 1e-9 V; the steady set does not
    depend on the envelope: the tail needs the whole box), from the origin:
    ``(fraction direct, fraction planned, median and p90 duration of the planned ones (ms),
    fraction not found, S_steady)``. Every plan is searched and proved under the envelope."""
    from inv_certificate import plan_transition
    from inv_certificate.plan import ADMIT_MARGIN, steady_margin
    steady = pts[steady_margin(params, pts) >= ADMIT_MARGIN]
    s_steady = steady.shape[0] / pts.shape[0]
    rng = np.random.default_rng(0)
    sample = steady[rng.choice(steady.shape[0], min(n, steady.shape[0]), replace=False)]
    out = {}
    for vm in VGS:
        for r in RATES:
            env = GridEnvelope(vm, r, J)
            st, dur = [], []
            for x in sample:
                p = plan_transition(params, x, (0.0, 0.0), k, ts=ts, envelope=env, suggest=False)
                st.append(p.status)
                if p.status == 'planned':
                    dur.append(p.duration_steps * ts * 1e3)
            m = len(sample)
            d = np.array(dur) if dur else np.zeros(1)
            out[(vm, r)] = (st.count('direct') / m, st.count('planned') / m,
                            float(np.median(d)), float(np.percentile(d, 90)),
                            st.count('not_found') / m, s_steady)
    return out


def _time(fn, reps):
    ts_ = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts_.append(time.perf_counter() - t)
    return statistics.median(ts_)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench envelope', description=__doc__.splitlines()[0])
    ap.add_argument('--png', default='docs/figures/envelope_S.png', help='figure path')
    ap.add_argument('--quick', action='store_true', help='fewer repetitions and plan targets')
    ap.add_argument('--plans', type=int, default=None,
                    help='steady-admissible plan targets sampled (default 300, --quick 60; 0: skip)')
    a = ap.parse_args(argv)
    params = PlantParams()
    k, ts = load_controller_config()
    pts = paper_domain()
    table = s_table(params, pts, k, ts)
    head = 'V_G measured \\ rate | ' + ' | '.join('inf (box)' if math.isinf(r) else f'{r:g} V/s'
                                                  for r in RATES)
    print(f'S (admitted fraction of the {pts.shape[0]} paper-domain points from the origin, '
          f'shipped gain, {J} steps from measurement to switch):')
    print('| ' + head + ' |')
    print('|' + '---|' * (len(RATES) + 1))
    for vm in VGS:
        print(f'| {vm:g} V | ' + ' | '.join(f'{table[(vm, r)]:.4f}' for r in RATES) + ' |')
    n_plans = a.plans if a.plans is not None else (60 if a.quick else 300)
    ptab = None
    if n_plans > 0:
        ptab = plan_table(params, pts, k, ts, n_plans)
        print(f'\nwith plans, over a seeded sample of {n_plans} steady-admissible domain targets '
              f'(S_steady = {next(iter(ptab.values()))[5]:.4f}), from the origin, searched and '
              f'proved under the envelope; each cell: direct / planned (fractions of the '
              f'sample), median / p90 duration of the planned ones (ms):')
        print('| ' + head + ' |')
        print('|' + '---|' * (len(RATES) + 1))
        def cell(c):
            dur = f'{c[2]:.0f} / {c[3]:.0f} ms' if c[1] > 0 else '- (none planned)'
            return (f'{c[0]:.3f} / {c[1]:.3f}, {dur}'
                    + (f' ({c[4]:.3f} not found)' if c[4] else ''))
        for vm in VGS:
            print(f'| {vm:g} V | ' + ' | '.join(cell(ptab[(vm, r)]) for r in RATES) + ' |')

    reps = 5 if a.quick else 15
    env = GridEnvelope(110.0, 100.0, J)
    achievable_mask(params, pts, (0.0, 0.0), k, ts=ts)
    achievable_mask(params, pts, (0.0, 0.0), k, ts=ts, envelope=env)
    t_box = _time(lambda: achievable_mask(params, pts, (0.0, 0.0), k, ts=ts), reps)
    t_env = _time(lambda: achievable_mask(params, pts, (0.0, 0.0), k, ts=ts, envelope=env), reps)
    sample = pts[::25]

    def cert(**kw):
        for x in sample:
            certify(params, x, (0.0, 0.0), k, ts=ts, **kw)
    cert()
    cert(envelope=env)
    c_box = _time(cert, reps) / sample.shape[0]
    c_env = _time(lambda: cert(envelope=env), reps) / sample.shape[0]
    print(f'\ncost of the envelope (110 V, 100 V/s, j = {J}), median of {reps}:')
    print(f'  achievable_mask ({pts.shape[0]} points): box {t_box * 1e3:.1f} ms, envelope '
          f'{t_env * 1e3:.1f} ms: {t_env / t_box:.2f}x (target <= 1.2x)')
    print(f'  certify (per point, {sample.shape[0]} points): box {c_box * 1e6:.0f} us, '
          f'envelope {c_env * 1e6:.0f} us: {c_env / c_box:.2f}x (target <= 1.2x)')

    try:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        print('matplotlib not available: no figure', file=sys.stderr)
        return 0
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    xs = [1e4 if math.isinf(r) else r for r in RATES]
    for vm in VGS:
        ax.plot(xs, [table[(vm, r)] for r in RATES], 'o-', label=f'certify, V_G = {vm:g} V')
        if ptab is not None:
            ax.plot(xs, [(ptab[(vm, r)][0] + ptab[(vm, r)][1]) * ptab[(vm, r)][5] for r in RATES],
                    's--', alpha=0.6, label=f'plans, V_G = {vm:g} V')
    ax.set_xscale('log')
    ax.set_xticks(xs)
    ax.set_xticklabels(['box' if math.isinf(r) else f'{r:g}' for r in RATES])
    ax.set_xlabel('declared rate bound |dV_G/dt| (V/s)')
    ax.set_ylabel('admitted fraction S of the paper domain')
    ax.set_title(f'From the origin, shipped gain, {J} steps from measurement to switch')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    out = Path(a.png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f'\nfigure: {out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

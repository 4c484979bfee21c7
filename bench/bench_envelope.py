"""Grid envelope (issue 12): the admitted fraction S and the cost of the envelope. Not a test.

Run: ``./run bench envelope [--png PATH] [--quick] [--plans N] [--cost-only]``. Prints

* S, the admitted fraction of the paper domain (161 x 109 grid, power factor >= 0.95,
  9755 points) from the origin with the shipped gain, for rates inf, 200, 50, 10, 1 V/s
  and measured V_G 106, 110, 114 V, 20 steps between measurement and switch (the table of
  docs/certificate.md, "Grid envelope"); the same with plans: over a seeded sample of 300
  steady-admissible targets (``--plans N``), the fractions admitted directly and planned by
  ``plan_transition`` (searched and proved under the envelope) and the median / p90
  duration of the plans;
* the cost: ``achievable_mask`` (the whole domain) and ``certify`` (every 25th point, per
  point) with an envelope (110 V, 100 V/s, j = 20) against the box, in the same process:
  interleaved pairs (41, ``--quick`` 11), CPU time per call (``time.thread_time``, robust to
  other processes), the median of the per-pair ratios against the target (<= 1.2x) with
  PASS/FAIL (also the ratio of the medians and of the best; wall clock is loaded when the
  printed load average is above about 1); ``--cost-only`` prints only this;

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


TARGET = 1.2


def _paired(box, env, reps):
    """Interleaved timing of ``box()`` and ``env()`` in this process: ``reps`` pairs, the
    order alternating, each call's CPU time (time.thread_time: robust to other processes)
    and wall time. Returns dict of medians (s) and the median of the per-pair ratios."""
    cpu = {'box': [], 'env': []}
    wall = {'box': [], 'env': []}
    for i in range(reps):
        for name in (('box', 'env') if i % 2 == 0 else ('env', 'box')):
            fn = box if name == 'box' else env
            w, c = time.perf_counter(), time.thread_time()
            fn()
            cpu[name].append(time.thread_time() - c)
            wall[name].append(time.perf_counter() - w)
    out = {f'{k}_cpu': statistics.median(v) for k, v in cpu.items()}
    out.update({f'{k}_wall': statistics.median(v) for k, v in wall.items()})
    out['ratio'] = statistics.median(e / b for b, e in zip(cpu['box'], cpu['env']))
    out['ratio_of_medians'] = out['env_cpu'] / out['box_cpu']
    out['ratio_of_best'] = min(cpu['env']) / min(cpu['box'])
    return out


def cost(params, pts, k, ts, reps, sample_every=25):
    """The cost of the envelope (110 V, 100 V/s, j = J) in ``achievable_mask`` (the whole
    domain) and ``certify`` (every ``sample_every``-th point, per point), against the box."""
    env = GridEnvelope(110.0, 100.0, J)
    x0 = (0.0, 0.0)
    sample = [(float(x[0]), float(x[1])) for x in pts[::sample_every]]

    def mask_box():
        achievable_mask(params, pts, x0, k, ts=ts)

    def mask_env():
        achievable_mask(params, pts, x0, k, ts=ts, envelope=env)

    def cert_box():
        for x in sample:
            certify(params, x, x0, k, ts=ts)

    def cert_env():
        for x in sample:
            certify(params, x, x0, k, ts=ts, envelope=env)
    for f in (mask_box, mask_env, cert_box, cert_env):     # warm the caches
        f()
    mask = _paired(mask_box, mask_env, reps)
    cert = _paired(cert_box, cert_env, reps)
    for key in ('box_cpu', 'env_cpu', 'box_wall', 'env_wall'):
        cert[key] /= len(sample)
    return mask, cert, len(sample)


def _load() -> str:
    try:
        with open('/proc/loadavg') as f:
            return f.read().split()[0]
    except OSError:
        return 'unknown'


def _cost_report(params, pts, k, ts, reps) -> int:
    """Print the cost of the envelope against its target; 0 (the figures are the report)."""
    load = _load()
    mask, cert, n_cert = cost(params, pts, k, ts, reps)
    print(f'\ncost of the envelope (110 V, 100 V/s, j = {J}) against the box, same process, '
          f'{reps} interleaved pairs, CPU time per call (thread_time), median; ratio = median '
          f'of the per-pair ratios (load average {load}: wall-clock figures are loaded if it '
          f'is above ~1)')
    ok = True
    for name, r, unit, scale in ((f'achievable_mask ({pts.shape[0]} points)', mask, 'ms', 1e3),
                                 (f'certify (per point, {n_cert} points)', cert, 'us', 1e6)):
        verdict = 'PASS' if r['ratio'] <= TARGET else 'FAIL'
        ok &= verdict == 'PASS'
        print(f'  {name}: box {r["box_cpu"] * scale:.3g} {unit}, envelope '
              f'{r["env_cpu"] * scale:.3g} {unit} (wall {r["box_wall"] * scale:.3g} / '
              f'{r["env_wall"] * scale:.3g} {unit}): {r["ratio"]:.3f}x (ratio of the medians '
              f'{r["ratio_of_medians"]:.3f}x, of the best {r["ratio_of_best"]:.3f}x), '
              f'target <= {TARGET}x: {verdict}')
    print(f'  cost target: {"PASS" if ok else "FAIL"}')
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench envelope', description=__doc__.splitlines()[0])
    ap.add_argument('--png', default='docs/figures/envelope_S.png', help='figure path')
    ap.add_argument('--quick', action='store_true', help='fewer repetitions and plan targets')
    ap.add_argument('--plans', type=int, default=None,
                    help='steady-admissible plan targets sampled (default 300, --quick 60; 0: skip)')
    ap.add_argument('--cost-only', action='store_true',
                    help='only the cost of the envelope (no S tables, no figure)')
    a = ap.parse_args(argv)
    params = PlantParams()
    k, ts = load_controller_config()
    pts = paper_domain()
    if a.cost_only:
        return _cost_report(params, pts, k, ts, 11 if a.quick else 41)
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

    _cost_report(params, pts, k, ts, 11 if a.quick else 41)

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

"""Robust certificate (issue 22): the violation table, the S table, the upper bound from a
grid of plants, and the cost against the exact certificate in the same run.

    ./run bench robust [--cells 4 8] [--grid 9] [--r 0.3] [--l 0.1] [--tables-only]

Violation table: the exactly admitted setpoints of the paper domain (from the origin) that
cross a limit on a true plant off nominal (independent walk, worst V_G per step), or, last
row, with the whole command delayed one period under the V_G envelope (110 V, 100 V/s, 20
steps; :func:`delayed_margins`), and beside each what the robust certificate with the
matching box (or ``delay=1``) admits and how many of those cross. S table: S robust for the
exact model, R +-30 % with L +-5, 10, 20 %, and delay 1, beside the grid upper bound. The
robust keywords of ``certify`` are used when present; otherwise the box rows use the
prototype ``robust_walk`` and the delay rows say the certificate with delay is not there.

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

from robust_reference import discretised, grid_margins, plant_grid  # noqa: E402

from inv_certificate import GridEnvelope, achievable_mask, certify  # noqa: E402
from inv_certificate import robust_walk as rw  # noqa: E402
from inv_certificate.domain import paper_domain  # noqa: E402
from inv_certificate.uncertainty import PlantUncertainty  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402


#: The issue's table: (row, true plant as factors (R, L) or None for the delay row, the box
#: of the matching robust certificate as relative half widths (r, l)).
TABLE = [('L 5 % below nominal', (1.0, 0.95), (0.0, 0.05)),
         ('L 10 % below nominal', (1.0, 0.90), (0.0, 0.10)),
         ('R 30 % below nominal', (0.70, 1.0), (0.30, 0.0)),
         ('R -30 %, L -10 %', (0.70, 0.90), (0.30, 0.10)),
         ('one period of delay (whole command)', None, None)]
#: The S table's boxes (r, l) as relative half widths; None: the exact model.
S_BOXES = [None, (0.30, 0.05), (0.30, 0.10), (0.30, 0.20)]
#: The V_G envelope of the delay rows: measured 110 V, 100 V/s, 20 steps since.
DELAY_ENVELOPE = (110.0, 100.0, 20)


def envelope_sequences(envelope, ts, steps, vg_min, vg_max):
    """``(sequences (S, steps), band_lo, band_hi)``: the V_G sequences of
    :func:`delayed_margins` and the envelope's band per step (V)."""
    vm, rate, since = envelope
    dv = rate * ts
    kk = np.arange(steps)
    band_lo = np.maximum(vm - dv * (since + kk), vg_min)
    band_hi = np.minimum(vm + dv * (since + kk), vg_max)
    v0_lo, v0_hi = band_lo[0], band_hi[0]
    seqs = [np.full(steps, vm), np.full(steps, v0_lo), np.full(steps, v0_hi)]
    for start in (vm, v0_lo, v0_hi):
        seqs.append(np.minimum(start + dv * kk, band_hi))
        seqs.append(np.maximum(start - dv * kk, band_lo))
    seqs.append(vm + dv * (kk % 2))
    return np.array(seqs), band_lo, band_hi


def delayed_margins(nominal, plant, k, ts, x_refs, x0, envelope, *, steps=400, turns=True,
                    steady=True):
    """Worst margin (V) per setpoint of the loop with the whole command delayed one period.

    Independent of inv_certificate (matrices from ``robust_reference.discretised``, the law
    written out with the nominal feedforward): over period k the plant gets the command of
    step k - 1 (over period 0 the one holding the origin at rest, ``[V_0^2, 0]``); V_G follows
    each of a family of sequences of the envelope (constant at the measured value and at
    the band's ends, ramps at the full rate up and down from the centre and the ends, a
    zigzag of the full step) and at every step U is judged at every V_G the sequence could
    have taken instead (the previous value +- rate ts, within the band and the bounds: the
    state and the command in force do not depend on it). The steady state is judged over
    the whole box (``steady=False``: not). A search for counterexamples: it proves nothing.
    ``turns=False``: U is judged at the sequence's own V_G only (as
    ``robust_reference.delayed_reference`` gives it).
    """
    dv = envelope[1] * ts
    lo_b, hi_b = nominal['vg_min'], nominal['vg_max']
    r0, l0, om = nominal['r'], nominal['l'], nominal['omega']
    a0 = np.array([[-r0 / l0, -om], [om, -r0 / l0]])
    w0 = -x_refs @ (np.linalg.inv((1.5 / l0) * np.eye(2)) @ a0).T
    c = x_refs @ k.T + w0                                   # u = c - K x + [d, 0]
    phi, gb, ge = discretised(plant[0], plant[1], om, ts)
    n = x_refs.shape[0]
    seqs, band_lo, band_hi = envelope_sequences(envelope, ts, steps, lo_b, hi_b)
    best = np.full(n, np.inf)

    def judge(u_app, vg_cands):
        for vg in vg_cands:
            uu = np.hypot(u_app[:, 0], u_app[:, 1]) / vg
            np.minimum(best, np.minimum(nominal['u_max'] - uu, uu - nominal['u_min']), out=best)

    for seq in seqs:
        x = np.broadcast_to(np.asarray(x0, dtype=float), (n, 2)).copy()
        u_app = np.zeros((n, 2))
        u_app[:, 0] = seq[0] ** 2
        for i in range(steps):
            v = seq[i]
            cands = {v}
            if i and turns:
                cands |= {min(max(seq[i - 1] + s * dv, band_lo[i]), band_hi[i])
                          for s in (-1.0, 0.0, 1.0)}
            judge(u_app, sorted(cands))
            d = v * v
            u_new = c - x @ k.T
            u_new[:, 0] += d
            x = x @ phi.T + u_app @ gb.T + d * ge[None, :]
            u_app = u_new
    if not steady:
        return best
    # steady state (the delay does not move it): x = Phi x + Gamma B (c - K x) (d cancels)
    x_inf = np.linalg.solve(np.eye(2) - phi + gb @ k, (c @ gb.T).T).T
    w_inf = c - x_inf @ k.T
    for vg in np.linspace(lo_b, hi_b, 9):
        u = w_inf.copy()
        u[:, 0] += vg * vg
        judge(u, [vg])
    return best


def violation_table(p, dom, x0, k, ts, exact):
    """The issue's table: exactly admitted setpoints that cross a limit on the true plant or
    loop, and what the matching robust certificate admits and whether those cross."""
    nd = p.as_dict()
    env = GridEnvelope(*DELAY_ENVELOPE)
    print('\nviolation table (independent walk: tests/robust_reference.py, worst V_G per step;')
    print('  delay row: the whole command delayed, V_G sequences of the envelope measured '
          f'{DELAY_ENVELOPE[0]:g} V, {DELAY_ENVELOPE[1]:g} V/s, {DELAY_ENVELOPE[2]} steps)')
    print('| true plant / loop | exact: admitted that cross | worst excess | '
          'robust (matching box / delay): admitted | of them crossing |')
    print('|---|---|---|---|---|')
    for name, factors, box in TABLE:
        t = time.perf_counter()
        if factors is not None:
            plant = np.array([[p.r * factors[0], p.l * factors[1]]])
            base = exact
            margin, _ = grid_margins(nd, plant, k, ts, dom[base], x0, steps=400, n_vg=9)
            unc = PlantUncertainty.relative(p, r=box[0], l=box[1])
            rob = achievable_mask(p, dom, x0, k, ts=ts, uncertainty=unc)
            how = 'certify(uncertainty=)'
            rmargin, _ = grid_margins(nd, plant, k, ts, dom[rob], x0, steps=400, n_vg=9)
        else:
            base = achievable_mask(p, dom, x0, k, ts=ts, envelope=env)
            margin = delayed_margins(nd, (p.r, p.l), k, ts, dom[base], x0, DELAY_ENVELOPE)
            rob = achievable_mask(p, dom, x0, k, ts=ts, envelope=env, delay=1)
            rmargin = delayed_margins(nd, (p.r, p.l), k, ts, dom[rob], x0, DELAY_ENVELOPE)
            how = 'certify(delay=1, envelope)'
        bad = int(np.sum(margin < 0.0))
        worst = max(0.0, -float(margin.min())) * 1e3 if margin.size else 0.0
        rbad = int(np.sum(rmargin < 0.0))
        print(f'| {name} | {bad} / {int(base.sum())} | {worst:.0f} mV | {int(rob.sum())} '
              f'({how}) | {rbad} / {int(rob.sum())} |')
        print(f'    [{time.perf_counter() - t:.0f} s]', file=sys.stderr)


def s_table(p, dom, x0, k, ts, exact, t_mask, grid, sample=None, t_cert=None):
    """S for the exact model, the boxes of S_BOXES and delay 1, beside the upper bound (for
    delay 1: the fraction of the whole domain on which :func:`delayed_margins` finds no
    crossing; a delay-0 certificate is no plant of that loop, so not only its admitted)."""
    nd = p.as_dict()
    n = dom.shape[0]
    print(f'\nS table (paper domain, {n} points, from the origin; bound: admitted for every '
          f'plant of a {grid}x{grid} grid over the box, 400 steps + steady, worst V_G per step)')
    print('| model | S robust | upper bound | robust / bound | robust mask cost | '
          'robust certify, one point |')
    print('|---|---|---|---|---|---|')
    one = f'{t_cert * 1e6:.0f} us' if t_cert else '-'
    print(f'| exact | {exact.mean():.4f} | {exact.mean():.4f} | 1.000 | {t_mask * 1e3:.0f} ms | '
          f'{one} |')

    def per_point(**kw):
        if sample is None or not t_cert:
            return '-'
        _, t = _best(lambda: [certify(p, x, x0, k, ts=ts, **kw) for x in sample], n=2)
        t /= sample.shape[0]
        return f'{t * 1e3:.2f} ms = {t / t_cert:.1f} x'
    for box in S_BOXES[1:]:
        unc = PlantUncertainty.relative(p, r=box[0], l=box[1])
        plants = plant_grid(*unc.r, *unc.l, grid, grid)
        margin, _ = grid_margins(nd, plants, k, ts, dom[exact], x0, steps=400, n_vg=2)
        ub = int(np.sum(margin >= 0.0))
        t = time.perf_counter()
        rob = achievable_mask(p, dom, x0, k, ts=ts, uncertainty=unc)
        t_rob = time.perf_counter() - t
        cost_one = per_point(uncertainty=unc)
        ratio = rob.sum() / ub if ub else float('nan')
        print(f'| R +-{box[0] * 100:g} %, L +-{box[1] * 100:g} % | {rob.mean():.4f} | '
              f'{ub / n:.4f} | {ratio:.3f} | {t_rob * 1e3:.0f} ms = {t_rob / t_mask:.1f} x | '
              f'{cost_one} |')
    env = GridEnvelope(*DELAY_ENVELOPE)
    t = time.perf_counter()
    exact_env = achievable_mask(p, dom, x0, k, ts=ts, envelope=env)
    t_env = time.perf_counter() - t
    print(f'| exact, envelope {DELAY_ENVELOPE} (delay 0) | {exact_env.mean():.4f} | '
          f'{exact_env.mean():.4f} | 1.000 | {t_env * 1e3:.0f} ms | - |')
    margin = delayed_margins(nd, (p.r, p.l), k, ts, dom, x0, DELAY_ENVELOPE)
    ub = int(np.sum(margin >= 0.0))
    t = time.perf_counter()
    rob = achievable_mask(p, dom, x0, k, ts=ts, envelope=env, delay=1)
    t_rob = time.perf_counter() - t
    print(f'| delay 1, envelope {DELAY_ENVELOPE} | {rob.mean():.4f} | {ub / n:.4f} | '
          f'{rob.sum() / ub if ub else float("nan"):.3f} | {t_rob * 1e3:.0f} ms = '
          f'{t_rob / t_env:.1f} x the delay-0 envelope mask | '
          f'{per_point(envelope=env, delay=1)} (vs the box model without delay) |')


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
    ap.add_argument('--tables-only', action='store_true',
                    help="only the issue's violation table and the S table")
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
    violation_table(p, dom, x0, k, ts, exact)
    s_table(p, dom, x0, k, ts, exact, t_mask, a.grid, sample, t_cert)
    if a.tables_only:
        print(f'load average at end: {os.getloadavg()}')
        return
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

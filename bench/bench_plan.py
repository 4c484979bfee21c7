"""Benchmark of certified transition plans (issue 11, item 5). Not a test.

Run: ``./run bench plan [--quick]`` (``python bench/bench_plan.py`` inside the project
environment). Prints, each against its target:

1. coverage on the paper domain (targets steady-admissible with margin >= 1e-9 V) from
   the origin with the shipped gain, from rest at a sample of those targets, and from the
   origin with other stabilising gains;
2. plan compute time (median, p99) and plan duration (last switch);
3. duration against a convex relaxation's lower bound (:class:`_Relaxation`: per-step
   references, the upper voltage limit of the trajectory, of every reference's steady state
   and of every reference held forever from every step (hold horizon 60 steps, tail 200),
   all second-order cones at the two V_G end points; the lower limit, not convex, is
   dropped); minimum last switch N by bisection over SOCP feasibility (cvxpy + Clarabel).
   Every plan compared is checked to satisfy the relaxation (a bound above a real plan's
   duration would be a bug: the bench stops);
4. the full plan map of the domain (seconds);
5. S_plan(K) against the one-step S(K) for the gains of the gain search's Pareto front
   (``inv_analysis.gain_search.pareto_sweep``, short DE runs: see --help).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from inv_core import PlantParams, discretise, feedforward_offset, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_certificate.certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan import ADMIT_MARGIN, plan_transition, steady_margin, warm_up

ORIGIN = np.zeros(2)


def _plan_all(params, targets, x0, k, ts, reference=None):
    """Rows (status, wall time s, duration steps, plan, CPU time s of this thread)."""
    rows = []
    for t in targets:
        c0 = time.thread_time()
        pl = plan_transition(params, t, x0, k, ts=ts, reference=reference, suggest=False)
        rows.append((pl.status, pl.compute_time_s, pl.duration_steps, pl, time.thread_time() - c0))
    return rows


def _summary(rows):
    st = {s: sum(r[0] == s for r in rows) for s in ('direct', 'planned', 'unreachable', 'not_found')}
    ok = st['direct'] + st['planned']
    return st, ok / max(len(rows), 1)


# --------------------------------------------------------------------------- relaxation

class _Relaxation:
    """Lower bound on the last switch N of any plan the planner may return (SOCP feasibility).

    A plan (issue 11) is a schedule of references, each steady-admissible with margin and
    each certified *held forever* from the state at its switch, for every V_G in
    [vg_min, vg_max] held per step, both voltage limits. With one reference variable
    ``v_k`` per step (``v_k = target`` for k >= N) the states are affine in
    ``z = (v_0..v_{N-1})``: ``x_{k+1} = (I - M) v_k + M x_k``. The constraints kept, all
    convex (second-order cones), at both end points ``d in {d_min, d_max}`` of ``d = V_G^2``:

    * steady upper limit of every ``v_k``: ``|w_inf(v_k) + [d, 0]| <= u_max sqrt(d)``;
    * hold of ``v_k`` from ``x_k``, upper limit, for ``i = 0..hold-1`` steps:
      ``|w_inf(v_k) - K M^i (x_k - v_k) + [d, 0]| <= u_max sqrt(d)`` (affine in (x_k, v_k),
      so in z). Per-step variables make this exact: the state one step after a switch on
      the same reference lies on the same hold trajectory, so a real plan satisfies the
      hold constraint at *every* step, not only at its switches; ``i = 0`` is the plan's
      own trajectory;
    * after the last switch (the target held from x_N) the same for ``tail`` steps.

    Why the end points suffice: ``|w + [d, 0]|^2 - u_max^2 d`` is a convex quadratic in d,
    so its maximum over [d_min, d_max] is at an end point: the two cones are exactly the
    worst case over V_G of the upper limit.

    What is relaxed (so every plan the issue allows, in particular every plan found, is
    feasible, and the smallest feasible N is a lower bound on its duration): the lower
    voltage limit (``|u| >= u_min sqrt(d)`` for all d: not convex) everywhere, the
    steady-state lower limit of the references, the 1e-9 V decision margin, and the hold
    and tail horizons (truncated: fewer constraints). The bench checks this on every
    target: the plan found, as per-step references, satisfies every constraint
    (:meth:`violation` <= 0 up to rounding), and the solver finds N = its duration feasible;
    either failing is a bug and stops the bench.

    Measured: on 15 targets the hold constraints did not move the bound at all (the
    relaxation without them gave the same N): what the plans pay for is the lower limit,
    which only a non-convex (e.g. mixed-integer) formulation could add.
    """

    def __init__(self, params, k, ts, tail=200, hold=60):
        self.p = params
        self.k = np.asarray(k, dtype=float).reshape(2, 2)
        d = discretise(params, ts)
        self.m = d.phi - d.gamma_b @ self.k
        self.f = feedforward_offset(params, np.eye(2)).T          # w_inf = F v
        self.tail, self.hold = tail, hold
        self.ds = (params.d_min, params.d_max)
        kmp = [self.k]
        for _ in range(max(tail, hold)):
            kmp.append(kmp[-1] @ self.m)
        self.kmp = np.array(kmp)                                   # K M^i

    def _rows(self, n, x0, target):
        """Offsets of every constraint as ``A z + b`` (rows of 2), z = vec(v_0..v_{n-1})."""
        eye = np.eye(2)
        nz = 2 * n
        t = np.asarray(target, dtype=float)
        g = np.zeros((2, nz))                  # x_k = g z + h
        h = np.asarray(x0, dtype=float).copy()
        rows_a, rows_b = [], []
        for j in range(n + 1):
            sel = np.zeros((2, nz))
            if j < n:
                sel[:, 2 * j:2 * j + 2] = eye      # v_j = sel z + s
                s = np.zeros(2)
            else:
                s = t
            e_a, e_b = g - sel, h - s          # x_j - v_j
            km = self.kmp[:self.tail if j == n else self.hold]
            rows_a.append((self.f @ sel)[None] - km @ e_a[None])
            rows_b.append((self.f @ s)[None] - km @ e_b)
            if j < n:                          # steady upper limit of v_j
                rows_a.append((self.f @ sel)[None])
                rows_b.append((self.f @ s)[None])
                g = (eye - self.m) @ sel + self.m @ g
                h = (eye - self.m) @ s + self.m @ h
        a = np.concatenate(rows_a)
        return a.reshape(2 * a.shape[0], nz), np.concatenate(rows_b).reshape(-1)

    def violation(self, n, x0, target, z):
        """Largest ``|w + [d, 0]| - u_max sqrt(d)`` (V^2) of the per-step references z."""
        a, b = self._rows(n, x0, target)
        w = (a @ np.asarray(z, dtype=float) + b).reshape(-1, 2)
        return max(float(np.max(np.hypot(w[:, 0] + d, w[:, 1]) - self.p.u_max * np.sqrt(d)))
                   for d in self.ds)

    def feasible(self, n, x0, target):
        import cvxpy as cp
        a, b = self._rows(n, x0, target)
        if n == 0:
            w = b.reshape(-1, 2)
            return all(np.all(np.hypot(w[:, 0] + d, w[:, 1]) <= self.p.u_max * np.sqrt(d))
                       for d in self.ds)
        z = cp.Variable(2 * n)
        w = cp.reshape(a @ z + b, (a.shape[0] // 2, 2), order='C')
        cons = [cp.norm(w + np.array([d, 0.0])[None, :], 2, axis=1) <= self.p.u_max * np.sqrt(d)
                for d in self.ds]
        prob = cp.Problem(cp.Minimize(0), cons)
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            return None
        if prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return True
        if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return False
        return None

    def bound(self, x0, target, hi):
        """Smallest n in [0, hi] feasible; ``hi`` (a real plan's duration) must be feasible."""
        if self.feasible(0, x0, target):
            return 0
        if hi > 0 and self.feasible(hi, x0, target) is False:
            raise AssertionError(f'relaxation bug: the duration {hi} of a real plan to '
                                 f'{tuple(target)} is infeasible for the relaxation')
        lo = 0                      # infeasible
        while hi - lo > 1:
            mid = (lo + hi) // 2
            f = self.feasible(mid, x0, target)
            if f is None:
                return None
            if f:
                hi = mid
            else:
                lo = mid
        return hi


def _per_step(plan):
    """The plan's references per step 0..N-1, flattened (the relaxation's z)."""
    from inv_certificate.plan import _split, _step_refs
    starts, refs = _split(plan.segments)
    return _step_refs(starts, refs, int(starts[-1])).ravel()


# --------------------------------------------------------------------------- main

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench plan', description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='sub-samples and a shorter gain search')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--front-sample', type=int, default=4,
                    help='plan every N-th target needing a plan for the front gains (1: all)')
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    params = PlantParams()
    k_ship = np.array(DEFAULT_GAIN).reshape(2, 2)
    ts = DEFAULT_TS
    dom = paper_domain()
    margin = steady_margin(params, dom)
    steady = dom[margin >= ADMIT_MARGIN]
    print(f'paper domain: {len(dom)} setpoints, {len(steady)} steady-admissible with margin '
          f'>= {ADMIT_MARGIN:g} V (S_steady = {len(steady) / len(dom):.4f})')
    t0 = time.perf_counter()
    warm_up(params)
    t_graph = time.perf_counter() - t0
    print(f'route graph (once per plant parameters): {t_graph:.2f} s')
    ok_all = True

    # 1-2. coverage, compute, duration from the origin, shipped gain ----------------------
    rows = _plan_all(params, steady, ORIGIN, k_ship, ts)
    st, cov = _summary(rows)
    ct = np.array([r[1] for r in rows])
    need = np.array([r[0] == 'planned' for r in rows])
    dur = np.array([r[2] for r in rows if r[0] in ('direct', 'planned')])
    dur_p = np.array([r[2] for r in rows if r[0] == 'planned'])
    med, p99 = np.median(ct) * 1e3, np.percentile(ct, 99) * 1e3
    print(f'\nfrom the origin, shipped K = {k_ship.tolist()}: {st}')
    print(f'  coverage {cov:.4f} (target 1.0) {"PASS" if cov == 1.0 else "FAIL"}')
    print(f'  compute per plan, all targets: median {med:.2f} ms (target <= 5) p99 {p99:.2f} ms '
          f'(target <= 20) {"PASS" if med <= 5 and p99 <= 20 else "FAIL"}')
    cpu = np.array([r[4] for r in rows])
    print(f'  CPU time per plan (thread_time; wall time above suffers from other jobs on the '
          f'2 shared cores): median {np.median(cpu) * 1e3:.2f} ms, p99 '
          f'{np.percentile(cpu, 99) * 1e3:.2f} ms; planned only: median '
          f'{np.median(cpu[need]) * 1e3:.2f} ms, p99 {np.percentile(cpu[need], 99) * 1e3:.2f} ms')
    cpu_p99 = np.percentile(cpu[need], 99) * 1e3
    print(f'  CPU per plan, targets that need a plan: p99 {cpu_p99:.2f} ms (target <= 20) '
          f'{"PASS" if cpu_p99 <= 20 else "FAIL"}')
    ok_all &= bool(cpu_p99 <= 20)
    # the request path: 120 of the targets that need a plan, evenly spaced in domain order
    req = cpu[np.flatnonzero(need)[np.linspace(0, need.sum() - 1, 120).round().astype(int)]] * 1e3
    met = np.median(req) <= 2.0 and np.percentile(req, 99) <= 10.0
    print(f'  request path, 120 targets that need a plan: CPU median {np.median(req):.2f} ms '
          f'(goal <= 2), p99 {np.percentile(req, 99):.2f} ms (goal <= 10) '
          f'{"met" if met else "missed"}; load average {os.getloadavg()[0]:.1f}')
    ctp = ct[need]
    print(f'  compute, targets that need a plan ({need.sum()}): median {np.median(ctp) * 1e3:.2f} '
          f'ms, p99 {np.percentile(ctp, 99) * 1e3:.2f} ms, max {ctp.max() * 1e3:.2f} ms')
    print(f'  duration (last switch): median {np.median(dur) * ts * 1e3:.1f} ms over all, '
          f'{np.median(dur_p) * ts * 1e3:.1f} ms over planned (target <= 10 ms); '
          f'p90 {np.percentile(dur_p, 90) * ts * 1e3:.1f} ms, max {dur_p.max() * ts * 1e3:.1f} ms')
    ok_all &= cov == 1.0 and med <= 5 and p99 <= 20
    ok_all &= bool(np.median(dur) * ts <= 0.010)

    # from rest at a sample of steady points ------------------------------------------------
    n_start = 8 if args.quick else 20
    n_tgt = 40 if args.quick else 100
    starts = steady[rng.choice(len(steady), n_start, replace=False)]
    rest_rows = []
    for s in starts:
        tg = steady[rng.choice(len(steady), n_tgt, replace=False)]
        rest_rows += _plan_all(params, tg, s, k_ship, ts)
    st_r, cov_r = _summary(rest_rows)
    ct_r = np.array([r[1] for r in rest_rows])
    dur_r = np.array([r[2] for r in rest_rows if r[0] == 'planned'])
    print(f'\nfrom rest at {n_start} steady points x {n_tgt} targets, shipped K: {st_r}')
    print(f'  coverage {cov_r:.4f} {"PASS" if cov_r == 1.0 else "FAIL"}; compute median '
          f'{np.median(ct_r) * 1e3:.2f} ms p99 {np.percentile(ct_r, 99) * 1e3:.2f} ms; '
          f'duration over planned median {np.median(dur_r) * ts * 1e3:.1f} ms')
    ok_all &= cov_r == 1.0

    # 3. against the relaxation ---------------------------------------------------------------
    relax = _Relaxation(params, k_ship, ts)
    planned = [r for r in rows if r[0] == 'planned']
    n_rel = 40 if args.quick else 80
    planned = [r for r in planned if r[3].certificate.fallback_steps == 0]   # holds at every step
    pick = [planned[i] for i in rng.choice(len(planned), min(n_rel, len(planned)), replace=False)]
    ratios, zero, unknown = [], 0, 0
    t0 = time.perf_counter()
    worst_v = -np.inf
    for r in pick:
        pl = r[3]
        viol = relax.violation(pl.duration_steps, ORIGIN, pl.target, _per_step(pl))
        worst_v = max(worst_v, viol)
        assert viol <= 1e-6, (f'relaxation bug: the plan to {pl.target} violates a relaxed '
                              f'constraint by {viol:g} V^2')
        b = relax.bound(ORIGIN, pl.target, pl.duration_steps)
        assert b is None or b <= pl.duration_steps
        if b is None:
            unknown += 1
        elif b == 0:
            zero += 1
        else:
            ratios.append(pl.duration_steps / b)
    t_rel = time.perf_counter() - t0
    ratios = np.array(ratios)
    print(f'\nrelaxation (upper limit, steady and hold constraints, hold {relax.hold} steps, tail '
          f'{relax.tail}): every plan checked feasible (largest constraint value of a real plan '
          f'{worst_v:.3g} V^2 <= 0), every bound <= its plan\'s duration')
    print(f'duration / relaxation lower bound ({len(pick)} planned targets from the origin, '
          f'{t_rel:.1f} s of SOCPs): bound 0 for {zero}, solver undecided for {unknown}; over the '
          f'{len(ratios)} with bound >= 1 step: median {np.median(ratios):.2f}x (target <= 1.5) '
          f'worst {ratios.max():.2f}x {"PASS" if np.median(ratios) <= 1.5 else "FAIL"}'
          if len(ratios) else '\nrelaxation: no target with a bound >= 1 step')
    if len(ratios):
        ok_all &= bool(np.median(ratios) <= 1.5)

    # 4. full plan map of the domain ------------------------------------------------------------
    t0 = time.perf_counter()
    full = _plan_all(params, dom, ORIGIN, k_ship, ts)
    t_map = time.perf_counter() - t0
    st_f, _ = _summary(full)
    print(f'\nfull plan map of the domain ({len(dom)} points, from the origin, suggestions off): '
          f'{t_map:.1f} s {st_f}')

    # 5. S_plan(K) beside S(K) for the gains of the gain search -----------------------------------
    from inv_analysis.gain_search import loop_performance, make_score, pareto_sweep
    score = make_score(params, dom, ORIGIN, ts=ts)
    caps = [0.02, 0.04, 0.08] if args.quick else [0.015, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08,
                                                  0.1, 0.12]
    t0 = time.perf_counter()
    _, front = pareto_sweep(score, params, caps, bounds=1.0, seed=args.seed,
                            maxiter=3 if args.quick else 8, popsize=5, ts=ts, progress=False)
    t_front = time.perf_counter() - t0
    gains = [('shipped', k_ship), ('K = 0', np.zeros((2, 2)))]
    gains += [(f'front {i}', g) for i, g in enumerate(front['gains'])]
    print(f'\nS_plan(K) and S(K) from the origin ({len(dom)} points; front of a short DE sweep, '
          f'{len(front["gains"])} gains, {t_front:.0f} s)')
    print('| gain | K (row-major) | settling (ms) | S(K) one step | S_plan(K) | plans needed '
          '| plan duration median / max (ms) | CPU per plan median / p99 (ms) |')
    print('|---|---|---|---|---|---|---|---|')
    for name, g in gains:
        if not is_stabilising(params, g, ts):
            continue
        s1 = achievable_mask(params, dom, ORIGIN, g, ts=ts)
        perf = loop_performance(params, g, ts=ts)
        tg = dom[(margin >= ADMIT_MARGIN) & ~s1]
        step = 1 if name == 'shipped' else max(1, args.front_sample)
        rr = _plan_all(params, tg[::step], ORIGIN, g, ts)
        okp = sum(r[0] in ('direct', 'planned') for r in rr)
        s_plan = (s1.sum() + okp * len(tg) / max(len(rr), 1)) / len(dom)
        d = np.array([r[2] for r in rr if r[0] == 'planned'] or [0])
        c = np.array([r[4] for r in rr] or [0.0])
        print(f'| {name} | {np.round(g.ravel(), 4).tolist()} | {perf.settling_time_s * 1e3:.0f} | '
              f'{s1.mean():.4f} | {s_plan:.4f} | '
              f'{len(tg)} ({okp}/{len(rr)} planned) | '
              f'{np.median(d) * ts * 1e3:.0f} / {d.max() * ts * 1e3:.0f} | '
              f'{np.median(c) * 1e3:.1f} / {np.percentile(c, 99) * 1e3:.1f} |')
        if okp != len(rr):
            ok_all = False
    print(f'\n{"ALL TARGETS MET" if ok_all else "SOME TARGETS MISSED"}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

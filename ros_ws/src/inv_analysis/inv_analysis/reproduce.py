"""Reproduce Ma and Zhang's figures, claims and timings (``./run reproduce [--quick]``).

Writes into ``--out`` (default ``out/reproduce``):

* ``fig1_input_constraint.png``  the input constraint in the u-plane for V_G = vg_min, vg_max
* ``fig4_s_vs_k11.png``          the Monte Carlo: S(K) against k11
* ``fig_pareto.png``             S against settling time (the front), K = 0, paper K, shipped K
* ``fig5_regions.png``           achievable regions: feedforward only, feedback, MPC
* ``fig6_step_response.png``     P, Q for an admitted setpoint (shipped gain)
* ``fig7_control_limits.png``    U = ||u|| / V_G (V) against u_min, u_max, admitted and rejected
* ``timing.md``                  computation times (ours and MPC) beside the paper's 26 s / 21712 s
* ``results.json``               every measured figure quoted in docs/REPRODUCTION.md

``--quick`` (CI) uses a sub-grid of the paper's domain and short searches.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from inv_analysis.gain_search import (loop_performance, make_score, monte_carlo, pareto_front,
                                      pareto_sweep)
from inv_analysis.mpc_baseline import mpc_region, ring_bounds, simulate_mpc, steady_ring_mask
from inv_certificate.certificate import CertificateError, achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_certificate.paper_sdp import solve_p1_p2
from inv_core import (PlantParams, closed_loop_matrix, control_input, discretise, inverter_voltage,
                      plant_step)
from inv_core.defaults import CONFIG_FILE, load_controller_config

__all__ = ['main', 'load_default_gain', 'simulate_law', 'PAPER_GAIN']

#: The optimum the paper prints (unstable under u = -K e; see DESIGN section 3).
PAPER_GAIN = np.array([[-0.08, -0.06], [0.02, -0.16]])


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def load_default_gain():
    """The shipped controller gain (2x2), period and file (``inv_core.defaults``)."""
    gain, ts = load_controller_config(CONFIG_FILE)
    return np.reshape(gain, (2, 2)), ts, CONFIG_FILE


def simulate_law(params, gain, x_ref, x0, vg, *, ts=1e-3):
    """Closed loop of the ZOH plant and the paper's law (inv_core), V_G per step.

    Parameters
    ----------
    vg : array_like, shape (T,)
        Grid voltage (V) held over each period; the controller uses it.

    Returns
    -------
    t : (T,) s;  x : (T + 1, 2) W/var;  u : (T, 2) V^2;  U : (T,) V
    """
    disc = discretise(params, ts)
    vg = np.asarray(vg, dtype=float)
    x = np.empty((len(vg) + 1, 2))
    u = np.empty((len(vg), 2))
    x[0] = x0
    for k, v in enumerate(vg):
        u[k] = control_input(params, x[k], x_ref, v * v, gain)
        x[k + 1] = plant_step(disc, x[k], u[k], v * v)
    return np.arange(len(vg)) * ts, x, u, inverter_voltage(u, vg)


def _vg_walk(params, n, seed, hold=10):
    """Seeded piecewise-constant grid voltage in [vg_min, vg_max], new value every ``hold`` steps."""
    rng = np.random.default_rng(seed)
    levels = rng.uniform(params.vg_min, params.vg_max, size=n // hold + 1)
    return np.repeat(levels, hold)[:n]


def _subgrid(dom, quick):
    if not quick:
        return dom
    keep = np.isclose(np.mod(dom[:, 0], 200.0), 0.0) & np.isclose(np.mod(dom[:, 1] + 2500.0,
                                                                          100.0), 0.0)
    return dom[keep]


def _region_ax(ax, dom, mask, title, marks=True):
    ax.scatter(dom[~mask, 0], dom[~mask, 1], s=2, c='0.85', lw=0)
    ax.scatter(dom[mask, 0], dom[mask, 1], s=3, c='tab:blue', lw=0)
    if marks:
        ax.plot([900], [100], 'g^', ms=6, label='[900, 100]')
        ax.plot([1200], [300], 'rv', ms=6, label='[1200, 300]')
    ax.set_title(f'{title}\nS = {mask.mean():.4f}', fontsize=8)
    ax.set_xlabel('P_ref (W)', fontsize=8)
    ax.tick_params(labelsize=7)


def _fig_input_constraint(out, params, plt):
    r_in, r_out = ring_bounds(params)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
    th = np.linspace(-0.6, 0.6, 400)
    for ax, vg, tag in zip(axes, (params.vg_min, params.vg_max), ('(a)', '(b)')):
        lo, hi = params.u_min * vg, params.u_max * vg
        for r0, r1, col, lab in ((lo, hi, 'tab:blue', f'u_min V_G <= |u| <= u_max V_G'),
                                 (r_in, r_out, 'tab:orange', 'MPC ring u_min vg_max .. u_max vg_min')):
            xs = np.concatenate([r0 * np.cos(th), r1 * np.cos(th[::-1])])
            ys = np.concatenate([r0 * np.sin(th), r1 * np.sin(th[::-1])])
            ax.fill(xs, ys, color=col, alpha=0.45 if col == 'tab:blue' else 0.7, label=lab)
        ax.plot([vg * vg], [0], 'k+', ms=8, label='u at x = 0: [V_G^2, 0]')
        ax.set_title(f'{tag} V_G = {vg} V: {lo:.0f} <= |u| <= {hi:.0f} V^2', fontsize=9)
        ax.set_xlabel('u_P (V^2)')
        ax.set_ylabel('u_Q (V^2)')
        ax.set_aspect('equal')
        ax.legend(fontsize=6, loc='lower left')
    fig.suptitle('Input constraint (non-convex, V_G-dependent), sector |angle| <= 0.6 rad',
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / 'fig1_input_constraint.png', dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='reproduce', description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true',
                    help='sub-grid of the domain and short searches (CI, < 1 min)')
    ap.add_argument('--out', default='out/reproduce', help='output directory')
    ap.add_argument('--seed', type=int, default=0, help='seed of every random choice')
    args = ap.parse_args(argv)

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt


    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    quick = args.quick
    seed = args.seed
    params = PlantParams()
    origin = np.zeros(2)
    k_zero = np.zeros((2, 2))
    k_ship, ts, gain_path = load_default_gain()
    k_corr = -PAPER_GAIN
    full_dom = paper_domain()
    dom = _subgrid(full_dom, quick)
    res: dict = {'quick': quick, 'seed': seed, 'ts': ts, 'params': params.as_dict(),
                 'domain_points': int(len(dom)), 'full_domain_points': int(len(full_dom)),
                 'shipped_gain': k_ship.tolist(), 'shipped_gain_file': str(gain_path)}
    _log(f'reproduce: {"quick" if quick else "full"} run, {len(dom)} setpoints, out={out}')

    # --- sign of the reported gain --------------------------------------------------
    res['eig_A_minus_BK_paper_as_printed'] = [str(np.round(z, 2)) for z in
                                              np.linalg.eigvals(closed_loop_matrix(params, PAPER_GAIN))]
    res['eig_A_minus_BK_paper_negated'] = [str(np.round(z, 2)) for z in
                                           np.linalg.eigvals(closed_loop_matrix(params, k_corr))]
    try:
        achievable_mask(params, dom[:5], origin, PAPER_GAIN, ts=ts)
        res['paper_gain_as_printed_certificate'] = 'accepted'
    except CertificateError as exc:
        res['paper_gain_as_printed_certificate'] = f'CertificateError: {exc}'

    # --- figure 1 ---------------------------------------------------------------------
    _fig_input_constraint(out, params, plt)

    # --- S(K) of the reference gains, every mode --------------------------------------
    s_table = {}
    for name, k in (('K=0', k_zero), ('paper K negated', k_corr), ('shipped K', k_ship)):
        row = {}
        for mode in ('steady', 'sampled', 'continuous'):
            t0 = time.perf_counter()
            m = achievable_mask(params, dom, origin, k, ts=ts, mode=mode)
            row[mode] = {'S': float(m.mean()), 'time_s': time.perf_counter() - t0}
        perf = loop_performance(params, k, ts=ts)
        row['damping'] = perf.damping_ratio
        row['settling_s'] = perf.settling_time_s
        s_table[name] = row
    res['S'] = s_table
    s0 = s_table['K=0']['sampled']['S']
    res['improvement_paper_K_over_K0_sampled'] = s_table['paper K negated']['sampled']['S'] / s0 - 1
    _log('S(K): ' + ', '.join(f'{n} {r["sampled"]["S"]:.4f}' for n, r in s_table.items()))

    # --- the paper's Monte Carlo -------------------------------------------------------
    score = make_score(params, dom, origin, ts=ts, mode='sampled')
    n_mc = 60 if quick else 2000
    mc = monte_carlo(score, params, n_samples=n_mc, radius=0.2, seed=seed, ts=ts)
    stable = np.isfinite(mc.settling_s)
    best_nonzero = 1 + int(np.argmax(mc.scores[1:])) if len(mc.scores) > 1 else 0
    res['monte_carlo'] = {**mc.to_dict(), 'n_stable': int(stable.sum()),
                          'best_nonzero_gain': mc.gains[best_nonzero].tolist(),
                          'best_nonzero_score': float(mc.scores[best_nonzero])}
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    k11 = mc.gains[:, 0, 0]
    ax.scatter(k11[stable], mc.scores[stable], s=6, alpha=0.6, label='stabilising samples')
    ax.scatter(k11[~stable], mc.scores[~stable], s=6, c='r', marker='x',
               label='not stabilising (S = 0)')
    ax.axhline(s0, color='k', ls='--', lw=0.8, label=f'K = 0: S = {s0:.4f}')
    ax.set_xlabel('k11')
    ax.set_ylabel('S(K), sampled mode')
    ax.set_title(f'Monte Carlo over K, {n_mc} samples, entries U(-0.2, 0.2), seed {seed}',
                 fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'fig4_s_vs_k11.png', dpi=110)
    plt.close(fig)

    # --- constrained optimiser and the Pareto front ------------------------------------
    caps = [0.03, 0.06] if quick else [0.015, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.12]
    runs, front = pareto_sweep(score, params, caps, bounds=1.0, seed=seed,
                               maxiter=4 if quick else 30, popsize=5 if quick else 10, ts=ts)
    pool_g = np.concatenate([front['gains'], mc.gains[stable]])
    pool_s = np.concatenate([front['scores'], mc.scores[stable]])
    pool_t = np.concatenate([front['settling_s'], mc.settling_s[stable]])
    pool_z = np.concatenate([front['damping'], mc.damping[stable]])
    f = pareto_front(pool_s, pool_t)
    res['optimiser'] = [r.to_dict() for r in runs]
    res['pareto_front'] = [{'settling_s': float(pool_t[i]), 'S': float(pool_s[i]),
                            'damping': float(pool_z[i]), 'gain': pool_g[i].tolist()} for i in f]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.scatter(mc.settling_s[stable] * 1e3, mc.scores[stable], s=5, c='0.7',
               label='Monte Carlo samples')
    ax.plot(pool_t[f] * 1e3, pool_s[f], 'b.-', label='Pareto front (DE + MC)')
    for name, mk in (('K=0', 'ks'), ('paper K negated', 'r^'), ('shipped K', 'g*')):
        r = s_table[name]
        ax.plot([r['settling_s'] * 1e3], [r['sampled']['S']], mk, ms=9,
                label=f'{name}: zeta {r["damping"]:.2f}')
    ax.set_xlabel('2 % settling time of the sampled loop (ms)')
    ax.set_ylabel('S(K) from the origin')
    ax.set_title('Achievability rate against closed-loop speed', fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'fig_pareto.png', dpi=110)
    plt.close(fig)

    # --- achievable regions (figure 5) ---------------------------------------------------
    masks = {name: achievable_mask(params, dom, origin, k, ts=ts, mode='sampled')
             for name, k in (('feedforward only (K = 0)', k_zero),
                             ('feedback, shipped K', k_ship),
                             ('feedback, paper K negated', k_corr))}
    vg_nom = 0.5 * (params.vg_min + params.vg_max)
    mpc_dom = _subgrid(full_dom, True) if quick else full_dom
    mpc = mpc_region(params, mpc_dom, origin, vg=vg_nom, ts=ts, horizon=20, progress=not quick)
    res['mpc'] = {'vg': vg_nom, 'points': int(len(mpc_dom)), 'S': float(mpc.mask.mean()),
                  'n_socp': mpc.n_solved, 'time_s': mpc.compute_time_s,
                  'statuses': mpc.statuses,
                  'S_steady_ring_all_vg': float(steady_ring_mask(params, full_dom, None).mean()),
                  'S_steady_ring_vg_min': float(steady_ring_mask(params, full_dom,
                                                                 params.vg_min).mean()),
                  'S_steady_ring_vg_max': float(steady_ring_mask(params, full_dom,
                                                                 params.vg_max).mean())}
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6), sharey=True)
    for ax, (name, m) in zip(axes, masks.items()):
        _region_ax(ax, dom, m, name)
    _region_ax(axes[3], mpc_dom, mpc.mask, f'MPC (ring bounds, V_G = {vg_nom} V)')
    axes[0].set_ylabel('Q_ref (var)', fontsize=8)
    axes[0].legend(fontsize=6, loc='lower left')
    fig.suptitle('Achievable setpoints from the origin (sampled loop, ts = 1 ms, every V_G)',
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / 'fig5_regions.png', dpi=110)
    plt.close(fig)

    # --- named setpoints -------------------------------------------------------------------
    cases = {}
    for xr in ((900.0, 100.0), (1200.0, 300.0)):
        for name, k in (('K=0', k_zero), ('paper K negated', k_corr), ('shipped K', k_ship)):
            c = certify(params, xr, origin, k, ts=ts, mode='sampled')
            cases[f'{list(xr)} {name}'] = {'admitted': c.admitted, 'u_min_worst': c.u_min_worst,
                                           'u_max_worst': c.u_max_worst, 'reason': c.reason}
    res['cases'] = cases

    # Admitted and rejected setpoints of the shipped gain for figures 6-7 (and the demo):
    steady = achievable_mask(params, dom, origin, k_ship, ts=ts, mode='steady')
    adm = masks['feedback, shipped K']
    cand = dom[adm]
    x_adm = cand[np.argmax(cand[:, 0])]                     # largest admitted P
    trans = dom[steady & ~adm]
    x_rej = trans[np.argmin(np.hypot(*(trans - x_adm).T))]  # steady ok, transient not
    c_adm = certify(params, x_adm, origin, k_ship, ts=ts)
    c_rej = certify(params, x_rej, origin, k_ship, ts=ts)
    res['figure_setpoints'] = {'admitted': c_adm.to_dict(), 'rejected_transient': c_rej.to_dict()}
    res['figure_setpoints']['admitted'].pop('params', None)
    res['figure_setpoints']['rejected_transient'].pop('params', None)

    n_steps = 200
    vg_prof = _vg_walk(params, n_steps, seed)
    t, x, u, U = simulate_law(params, k_ship, x_adm, origin, vg_prof, ts=ts)
    t0_, x0_, u0_, U0_ = simulate_law(params, k_zero, x_adm, origin, vg_prof, ts=ts)
    fig, axes = plt.subplots(2, 1, figsize=(6, 4.5), sharex=True)
    for ax, j, lab in zip(axes, (0, 1), ('P (W)', 'Q (var)')):
        ax.plot(np.append(t, t[-1] + ts) * 1e3, x[:, j], label='shipped K')
        ax.plot(np.append(t, t[-1] + ts) * 1e3, x0_[:, j], '--', lw=0.8, label='K = 0')
        ax.axhline(x_adm[j], color='k', ls=':', lw=0.8)
        ax.set_ylabel(lab)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel('t (ms)')
    axes[0].set_title(f'Step from the origin to admitted x_ref = {x_adm.tolist()}, '
                      f'V_G random in range', fontsize=8)
    fig.tight_layout()
    fig.savefig(out / 'fig6_step_response.png', dpi=110)
    plt.close(fig)
    res['step_response'] = {'x_ref': x_adm.tolist(), 'U_min': float(U.min()),
                            'U_max': float(U.max())}

    # Figure 7: U = ||u|| / V_G (V) against the limits u_min, u_max (the paper's constraint
    # u_min V_G <= ||u|| <= u_max V_G divided by V_G), legend outside the traces.
    vg_rej = np.full(n_steps, c_rej.witness.vg) if c_rej.witness else vg_prof
    tr, xr_, ur, Ur = simulate_law(params, k_ship, x_rej, origin, vg_rej, ts=ts)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4), sharey=True)
    for ax, tt, UU, lab in ((axes[0], t, U, f'(a) admitted {x_adm.tolist()}, V_G random'),
                            (axes[1], tr, Ur, f'(b) rejected {x_rej.tolist()}, '
                             f'V_G held at witness {vg_rej[0]:.1f} V')):
        ok = (UU >= params.u_min - 1e-9) & (UU <= params.u_max + 1e-9)
        ax.axhline(params.u_max, color='k', ls=':', lw=1, label='limits u_min, u_max')
        ax.axhline(params.u_min, color='k', ls=':', lw=1)
        ax.plot(tt * 1e3, UU, color='tab:blue' if ok.all() else 'tab:red', lw=1,
                label='U = ||u|| / V_G' + ('' if ok.all() else f' ({(~ok).sum()} steps outside)'))
        if not ok.all():
            ax.plot(tt[~ok] * 1e3, UU[~ok], 'rx', ms=3, label='outside the limits')
        ax.set_title(lab, fontsize=8)
        ax.set_xlabel('t (ms)')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc='upper center', bbox_to_anchor=(0.5, -0.16), ncol=3,
                  frameon=False)
    axes[0].set_ylabel('U (V)')
    lo = min(params.u_min, float(U.min()), float(Ur.min()))
    hi = max(params.u_max, float(U.max()), float(Ur.max()))
    axes[0].set_ylim(lo - 0.5, hi + 0.5)
    fig.tight_layout()
    fig.savefig(out / 'fig7_control_limits.png', dpi=110)
    plt.close(fig)
    n_r = np.hypot(ur[:, 0], ur[:, 1])
    res['rejected_simulation'] = {
        'x_ref': x_rej.tolist(), 'vg_held': float(vg_rej[0]),
        'steps_outside': int(np.count_nonzero((n_r < params.u_min * vg_rej - 1e-9)
                                              | (n_r > params.u_max * vg_rej + 1e-9))),
        'U_min': float(Ur.min()), 'U_max': float(Ur.max())}

    # --- paper mode (P1/P2) and the solver statuses ---------------------------------------
    import cvxpy as cp
    rng = np.random.default_rng(seed)
    paper = {}
    for solver in ('CLARABEL', 'SCS'):
        # SCS takes ~1 s per SDP here (it runs to its iteration limit): fewer points.
        n_paper = (12 if solver == 'CLARABEL' else 2) if quick else (200 if solver == 'CLARABEL'
                                                                     else 20)
        sub = full_dom[rng.choice(len(full_dom), size=n_paper, replace=False)]
        gains = (('K=0', k_zero), ('paper K negated', k_corr), ('K=0.001 I', 0.001 * np.eye(2)),
                 ('K=0.01 I', 0.01 * np.eye(2)))
        for name, k in (gains[:2] if quick and solver == 'SCS' else gains):
            t0 = time.perf_counter()
            st1, st2, agree = {}, {}, 0
            # one solver's statuses: no second solver after a failure
            sols = [solve_p1_p2(params, xr, k, solver=solver, fallback=False) for xr in sub]
            el = time.perf_counter() - t0
            steady_sub = achievable_mask(params, sub, origin, k_zero, ts=ts, mode='steady')
            for s_, st in zip(sols, steady_sub):
                st1[s_.status[0]] = st1.get(s_.status[0], 0) + 1
                st2[s_.status[1]] = st2.get(s_.status[1], 0) + 1
                agree += int(s_.admitted == st)
            ok_or_inacc = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
            paper[f'{solver} {name}'] = {
                'points': n_paper, 'admitted': int(sum(s_.admitted for s_ in sols)),
                'admitted_if_inaccurate_counted': int(sum(
                    s_.status[0] in ok_or_inacc and s_.status[1] in ok_or_inacc for s_ in sols)),
                'steady_admits': int(steady_sub.sum()),
                'multipliers_first': sols[0].multipliers,
                'P1_status': st1, 'P2_status': st2, 'agree_with_steady': agree,
                'time_s': el, 'time_per_point_s': el / n_paper}
    res['paper_mode'] = paper

    # --- timing table --------------------------------------------------------------------
    n_full = len(full_dom)
    timing = []
    for mode in ('steady', 'sampled', 'continuous'):
        t0 = time.perf_counter()
        achievable_mask(params, full_dom, origin, k_ship, ts=ts, mode=mode)
        timing.append((f'ours, mode {mode}, shipped K (vectorised)', n_full,
                       time.perf_counter() - t0, 'measured'))
    t0 = time.perf_counter()
    mc_full = make_score(params, full_dom, origin, ts=ts)
    for k in mc.gains[:50]:
        if np.isfinite(loop_performance(params, k, ts=ts).settling_time_s):
            mc_full(k)
    per_k = (time.perf_counter() - t0) / 50
    timing.append(('ours, Monte Carlo per K (sampled, full grid)', n_full, per_k, 'measured'))
    pc = paper['CLARABEL paper K negated']['time_per_point_s']
    timing.append(("ours, mode paper (P1+P2 SDPs, Clarabel)", n_full, pc * n_full,
                   f'extrapolated from {paper["CLARABEL paper K negated"]["points"]} points'))
    psc = paper['SCS paper K negated']
    timing.append(("ours, mode paper (P1+P2 SDPs, SCS)", n_full,
                   psc['time_per_point_s'] * n_full, f'extrapolated from {psc["points"]} points'))
    mpc_per = mpc.compute_time_s / max(len(mpc_dom), 1)
    timing.append(('MPC achievability test (1 SOCP per admitted-steady point)', n_full,
                   mpc_per * n_full,
                   'measured' if not quick else f'extrapolated from {len(mpc_dom)} points'))
    n_cl = 3 if quick else 10
    cl_steps = 100
    t0 = time.perf_counter()
    for xr in full_dom[rng.choice(len(full_dom), size=n_cl, replace=False)]:
        simulate_mpc(params, xr, origin, np.full(cl_steps, vg_nom), ts=ts, horizon=20)
    cl_per = (time.perf_counter() - t0) / n_cl
    timing.append((f'MPC closed-loop simulation, {cl_steps} steps per setpoint', n_full,
                   cl_per * n_full, f'extrapolated from {n_cl} setpoints'))
    timing.append(('paper: proposed method (MATLAB)', None, 26.0, 'reported'))
    timing.append(('paper: MPC (MATLAB)', None, 21712.0, 'reported'))
    res['timing'] = [{'what': w, 'points': p_, 'time_s': s_, 'how': h} for w, p_, s_, h in timing]
    import platform
    lines = ['# Achievable-set computation time', '',
             f'Machine: {platform.processor() or platform.machine()}, '
             f'{__import__("os").cpu_count()} CPUs, Python {platform.python_version()}. '
             f'Grid: the paper domain, {n_full} setpoints, from the origin.', '',
             '| computation | setpoints | time (s) | how |', '|---|---:|---:|---|']
    for w, p_, s_, h in timing:
        lines.append(f'| {w} | {p_ if p_ else "?"} | {s_:.4g} | {h} |')
    table = '\n'.join(lines) + '\n'
    (out / 'timing.md').write_text(table)
    print(table)

    res['total_time_s'] = time.perf_counter() - t_start
    (out / 'results.json').write_text(json.dumps(res, indent=1, default=_json_default))
    _log(f'reproduce: done in {res["total_time_s"]:.1f} s; wrote {out}')
    return 0


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    return str(o)


if __name__ == '__main__':
    sys.exit(main())

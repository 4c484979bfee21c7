"""Split a fleet total (P, Q) into certified shares (ROS-free).

Problem. Inverter ``i`` (plant ``params_i``, gain ``K_i``, period ``ts``) is at
state ``x0_i``. Find shares ``x_i`` with ``sum_i x_i = T`` such that every
share is certified in mode ``sampled`` from that inverter's own state, and the
smallest margin ``min_i m_i(x_i)`` is as large as possible, where ``m_i`` is the
certificate's margin ``min(margin_lower, margin_upper)`` (V) of share ``x_i``
from ``x0_i``.

Objective used by the search (a sound lower bound of ``m_i``). With the
sampled loop ``e_{k+1} = M e_k``, ``w_k = w_inf(x) - K M^k (x0 - x)`` and the
closed-form worst case over V_G at every step ``k <= H``; after ``H`` the
Lyapunov tail ``||K e_j|| <= ||K R^-1|| ||R M^(H+1) e_0||`` for ``j > H``
(``P = R^T R`` solves ``M^T P M - P = -I``), so::

    m_lb = min(min_{k<=H} (U_lo(w_k) - u_min), min_{k<=H} (u_max - U_hi(w_k)),
               U_lo(w_inf) - u_min - tail, u_max - U_hi(w_inf) - tail)  <=  m

The worst case is :func:`inv_certificate._voltage.extremes` (the one closed
form), broadcast over inverters. Every share reported is re-certified
by :func:`inv_certificate.certify` under its inverter's model (``Unit.model_kw``: the plant
box, the computation delay and the grid envelope from the inverter's measured V_G); the
reported margins are those certificates'. The search itself walks the nominal loop in the
box model: it only proposes, the certificate decides (under a delay or a box it costs margin
the search does not see: a proposal it refuses moves the bisection, it is never answered).

Search (non-convex: ``U_lo`` is not concave). (1) A batch of full splits
(equal, each inverter moving by the same amount from its state, and zero-sum
random perturbations of mixtures of those at three scales, so that far basins
are sampled) evaluated in one vectorised call; (2) from the two best, a
pattern search by pairwise transfers: move ``delta`` (12 directions) from the
worst inverter to every other one, all ``N x 12`` candidates in one call,
accept the best improvement of a soft-min (so ties at the minimum do not
stall; smooth first, sharp at the end), expand the step on success, halve it
on failure.

Bound. Dropping the lower voltage limit, the upper one is a second-order cone
in the shares at every step ``k`` and V_G end point (``U_hi`` is convex in
``w``, ``w_k`` is affine in ``x``), so ``max t s.t. u_max_i - U_hi(w_k,i) >= t``
over a subset of steps plus the steady state, ``sum x_i = T``, is an upper
bound on the achievable max-min margin (cvxpy + Clarabel). It is loose when
the lower limit binds; the gap says so.

Not achievable. Bisection over ``alpha`` in [0, 1] on the segment
``T0 + alpha (T - T0)`` from the fleet's current total ``T0 = sum x0_i``, with
the split search at every trial point; the largest certified ``alpha`` and the
inverters whose margins are closest to zero there (the binding ones).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from inv_certificate import CertificateError, certify
from inv_fleet.fleet_model import (MARGIN_EPS, TRANSFER_DIRECTIONS, DispatchError, FleetModel,
                                   grid_of, model_words, unit_model_kw)
from inv_fleet.margin_bound import margin_upper_bound
from inv_certificate.plan import plan_transition

__all__ = ['Split', 'Dispatch', 'split_total', 'split_steady', 'dispatch', 'with_bound']

_SOFT_TAU = 1e-3             # V, final sharpness of the soft-min
_TAU0 = 0.05                 # V, its start (continuation)
_FEASIBLE = 0.01             # V: a bisection trial stops at a split this certified


@dataclass(frozen=True)
class Split:
    """A split of a total found by the search.

    shares : ndarray (N, 2), W, var (sums to the total to rounding)
    margins : ndarray (N,), the search's margin lower bounds (V)
    min_margin : float, V
    iterations, evaluations : int
    """

    shares: np.ndarray
    margins: np.ndarray
    min_margin: float
    iterations: int
    evaluations: int


def _softmin(m, tau=_SOFT_TAU, axis=-1):
    """``-tau log sum exp(-m / tau)`` (V): within ``tau log N`` below ``min m``."""
    lo = np.min(m, axis=axis, keepdims=True)
    return (lo - tau * np.log(np.sum(np.exp(-(m - lo) / tau), axis=axis,
                                     keepdims=True))).squeeze(axis)


def _initial(model, x0s, total, rng, n_random):
    """Candidate splits (C, N, 2): equal, state-anchored, and zero-sum perturbations of
    mixtures of the two at three scales (so far-away basins are sampled too)."""
    n = model.n
    eq = np.broadcast_to(total / n, (n, 2))
    anchored = x0s + (total - x0s.sum(axis=0)) / n
    cands = [eq, anchored]
    unit = float(np.hypot(*total)) / n + 500.0
    scales = (0.25, 0.75, 1.5)
    for r in range(n_random):
        a = rng.uniform()
        base = a * eq + (1.0 - a) * anchored
        pert = rng.normal(size=(n, 2)) * (scales[r % 3] * unit)
        pert -= pert.mean(axis=0)
        cands.append(base + pert)
    return np.stack(cands)


def _local(model, x0s, total, x, mx, max_iter, min_step, stop_at=None, stop_above=None,
           evaluate=None):
    """Pairwise-transfer pattern search from split ``x`` (margins ``mx``); stops at
    ``max_iter``, a step below ``min_step``, the perf_counter time ``stop_at`` or
    (feasibility search) once the smallest margin exceeds ``stop_above`` (V)."""
    n = model.n
    scale = max(float(np.hypot(*total)) / n, 50.0)
    rho = 0.25 * scale
    deltas_unit = TRANSFER_DIRECTIONS                                          # (D, 2)
    nd = deltas_unit.shape[0]
    others_all = np.arange(n)
    tau = _TAU0
    best_x, best_m = x.copy(), mx.copy()
    it = 0
    for it in range(1, max_iter + 1):
        if rho < min_step or (stop_at is not None and time.perf_counter() > stop_at):
            break
        if stop_above is not None and best_m.min() > stop_above:
            break
        i = int(np.argmin(mx))
        others = others_all[others_all != i]
        deltas = deltas_unit * rho
        # inverter i gets +delta, inverter j gives delta
        xi = x[i] + deltas                                            # (D, 2)
        xj = x[others][:, None, :] - deltas[None, :, :]               # (N-1, D, 2)
        mi, mg = (model.transfer_margins(x, x0s, i, rho) if evaluate is None
                  else evaluate(x, i, rho))                            # (D,), (N, D)
        mj = mg[others]                                                # (N-1, D)
        # candidate margin vectors: base mx with i and j replaced
        cand = np.broadcast_to(mx, (n - 1, nd, n)).copy()
        cand[:, :, i] = mi[None, :]
        cand[np.arange(n - 1)[:, None], np.arange(nd)[None, :], others[:, None]] = mj
        score = _softmin(cand, tau)                                    # (N-1, D)
        jbest, dbest = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[jbest, dbest] > _softmin(mx, tau) + 1e-12:
            j = others[jbest]
            x = x.copy()
            x[i] = xi[dbest]
            x[j] = xj[jbest, dbest]
            mx = cand[jbest, dbest]
            if mx.min() > best_m.min():
                best_x, best_m = x.copy(), mx.copy()
            rho = min(2.0 * scale, 1.5 * rho)    # expand on success
        else:
            rho *= 0.5
            tau = max(_SOFT_TAU, 0.5 * tau)      # continuation: smooth first, then sharp
    return best_x, best_m, it


def _states_and_total(model, x0s, total):
    """``(x0s (N, 2), total (2,))`` as float arrays; DispatchError for a bad shape or a value
    that is not a finite number."""
    x0s = np.asarray(x0s, dtype=float)
    total = np.asarray(total, dtype=float)
    n = model.n
    if x0s.shape != (n, 2) or total.shape != (2,):
        raise DispatchError(f'states must have shape ({n}, 2) and the total (2,), got '
                            f'{x0s.shape} and {total.shape}')
    if not (np.all(np.isfinite(x0s)) and np.all(np.isfinite(total))):
        raise DispatchError('the total and every state must be finite numbers')
    return x0s, total


def split_total(model: FleetModel, x0s, total, *, max_iter: int = 60, n_random: int = 150,
                starts: int = 2, min_step: float = 0.5, seed: int = 0,
                budget_s: float | None = None, stop_above: float | None = None) -> Split:
    """Search a split of ``total`` maximising the smallest margin lower bound.

    Parameters
    ----------
    model : FleetModel
    x0s : array_like, shape (N, 2)
        Each inverter's current state [P, Q] (W, var).
    total : array_like, shape (2,)
        [P_total, Q_total] (W, var).
    max_iter : int
        Local-search iterations (pairwise-transfer rounds) per start.
    n_random : int
        Random initial splits besides the equal and the state-anchored one.
    starts : int
        Local searches, from the best initial splits (a start equal to an earlier one is
        not searched again: the search is deterministic).
    min_step : float
        Stop when the transfer step is below this (W / var).
    seed : int
        Seed of the random initial splits (deterministic).
    budget_s : float, optional
        Wall-time budget of the local searches, counted after the initial batch
        (s); None: none (deterministic).
        With a budget the result depends on the machine's speed: the best found
        so far is returned, and the bound's gap says how far it may be.
    stop_above : float, optional
        Feasibility search: stop as soon as the smallest margin bound exceeds this
        (V); the split is then certified but not the best found (bisection trials).
    """
    x0s, total = _states_and_total(model, x0s, total)
    n = model.n
    ev0 = model.evaluations
    rng = np.random.default_rng(seed)
    cands = _initial(model, x0s, total, rng, n_random)            # (C, N, 2)
    c = cands.shape[0]
    idx = np.tile(np.arange(n), c)
    if n == 1:
        x = cands[0].copy()
        mx = model.margins([0], x, x0s)
        return Split(x, mx, float(mx.min()), 0, model.evaluations - ev0)
    # rank the batch with the cheap 48-step bound, then the full bound for the starts
    m = model.margins(idx, cands.reshape(-1, 2), np.tile(x0s, (c, 1)), refine=False,
                      long_first=True).reshape(c, n)
    order = np.argsort(-_softmin(m, _TAU0))[:max(1, starts)]
    for k in order:
        m[k] = model.margins(np.arange(n), cands[k], x0s)
    stop_at = None if budget_s is None else time.perf_counter() + float(budget_s)
    best_x, best_m, iters = None, None, 0
    for j, k in enumerate(order):
        if stop_above is not None and best_m is not None and best_m.min() > stop_above:
            break
        if any(np.array_equal(cands[k], cands[q]) for q in order[:j]):
            # the same start (from rest the equal and the state-anchored split are one):
            # the search is deterministic, its result is one already found
            continue
        x, mx, it = _local(model, x0s, total, cands[k].copy(), m[k].copy(), max_iter,
                           min_step, stop_at, stop_above)
        iters += it
        if best_m is None or mx.min() > best_m.min():
            best_x, best_m = x, mx
    x, mx = best_x.copy(), best_m.copy()
    # re-close the sum exactly (transfers conserve it up to rounding)
    x[-1] = total - x[:-1].sum(axis=0)
    mx[-1] = model.margins([n - 1], x[-1:], x0s[-1:])[0]
    return Split(x, mx, float(mx.min()), iters, model.evaluations - ev0)


def split_steady(model: FleetModel, x0s, total, *, max_iter: int = 60, n_random: int = 150,
                 seed: int = 0, min_step: float = 0.5) -> Split:
    """Split ``total`` maximising the smallest *steady-state* margin (V): the split of a
    fleet whose shares are reached by plans (each share held forever must be admissible;
    the transient is the plan's business). Same search as :func:`split_total` with the
    steady margins as the objective (``x0s`` only anchors the initial candidates)."""
    x0s, total = _states_and_total(model, x0s, total)
    n = model.n
    ev0 = model.evaluations
    cands = _initial(model, x0s, total, np.random.default_rng(seed), n_random)
    c = cands.shape[0]
    m = model.steady_margins(np.tile(np.arange(n), c), cands.reshape(-1, 2)).reshape(c, n)
    k = int(np.argmax(_softmin(m, _TAU0)))
    if n == 1:
        return Split(cands[0].copy(), m[0].copy(), float(m[0].min()), 0,
                     model.evaluations - ev0)
    x, mx, it = _local(model, x0s, total, cands[k].copy(), m[k].copy(), max_iter, min_step,
                       evaluate=lambda xx, i, rho: model.steady_transfer_margins(xx, i, rho))
    x = x.copy()
    x[-1] = total - x[:-1].sum(axis=0)
    mx = model.steady_margins(np.arange(n), x)
    return Split(x, mx, float(mx.min()), it, model.evaluations - ev0)


@dataclass(frozen=True)
class Dispatch:
    """Answer of :func:`dispatch`.

    Attributes
    ----------
    achievable : bool
        Every share of the requested total is certified.
    total : tuple
        The total the shares sum to (requested one, or the largest achievable
        one on the segment when not achievable), W, var.
    requested, current : tuple
        Requested total and the fleet's current total ``sum x0_i`` (W, var).
    alpha : float
        Fraction of the segment current -> requested that ``total`` reaches.
    shares : ndarray (N, 2) or None
        Certified shares of ``total`` (None if even the current total has none).
    certificates : tuple of Certificate or ()
        ``certify`` of every share from its inverter's state (mode sampled).
    min_margin : float
        Smallest certified margin (V); nan without shares.
    bound : float or None
        Upper bound on the max-min margin at ``total`` (V), None if not computed.
    bound_status : str
    binding : tuple of int
        Inverters whose margin is within ``tol`` of the smallest (when not
        achievable: what stops the fleet going further).
    reason : str
    compute_time_s : float
    iterations, evaluations : int
        Search effort (pairwise-transfer rounds, margin evaluations).
    request_bound : float or None
        When not achievable: the bound at the requested total itself (< 0
        proves that no split of it is certified).
    bound_time_s : float
        Time spent on the bounds (s; part of ``compute_time_s``).
    plans : tuple
        With ``plan=True`` and a split that needs plans: per share the
        :class:`inv_certificate.plan.Plan` from its inverter's state, None for a share
        certified in one step (empty when no plan was needed).
    plan_status : tuple of str
        Per share ``direct`` | ``planned`` (empty when no plan was needed).
    """

    achievable: bool
    total: tuple
    requested: tuple
    current: tuple
    alpha: float
    shares: np.ndarray | None
    certificates: tuple
    min_margin: float
    bound: float | None
    bound_status: str
    binding: tuple
    reason: str
    compute_time_s: float
    iterations: int = 0
    evaluations: int = 0
    request_bound: float | None = None
    bound_time_s: float = 0.0
    plans: tuple = ()
    plan_status: tuple = ()

    @property
    def gap(self) -> float | None:
        """``bound - min_margin`` (V): how far the found split may be from the optimum."""
        if self.bound is None or self.shares is None:
            return None
        return self.bound - self.min_margin


def _certify_all(model, shares, x0s, grid, names):
    """``certify`` of every share from its inverter's state under its model (mode
    sampled); a share the certificate cannot decide (CertificateError) is a DispatchError
    naming the inverter."""
    certs = []
    for i, (u, s, x0) in enumerate(zip(model.units, shares, x0s)):
        try:
            certs.append(certify(u.params, s, x0, u.gain, ts=u.ts, mode='sampled',
                                 **unit_model_kw(model, grid, i)))
        except CertificateError as exc:
            raise DispatchError(f'inverter {names[i]}: cannot certify its share: {exc}') \
                from None
    return tuple(certs)


def _cert_margin(c) -> float:
    return min(c.margin_lower, c.margin_upper)


def dispatch(model: FleetModel, x0s, total, *, bound: bool = True, max_iter: int = 60,
             bisect_steps: int = 10, binding_tol: float = 0.05, seed: int = 0,
             names=None, budget_s: float | None = None, plan: bool = False,
             plan_budget_s: float | None = None, vg=None, steps=None) -> Dispatch:
    """Certified split of ``total`` (or the largest achievable total toward it).

    ``vg`` (N,): every inverter's latest measured V_G (V) and ``steps`` (N,): the steps
    from that measurement to the switch step: the grid envelope of every certificate of
    an inverter with a finite ``Unit.grid_rate`` (required then; ignored by units without).
    Every certificate (and plan) is decided under its unit's model (``Unit.model_kw``:
    box, delay, envelope); the split search only proposes (nominal walk, box model).

    With ``plan``: when no one-step split of ``total`` is found, the split that maximises
    the smallest steady-state margin (:func:`split_steady`), every share certified in one
    step where it can be and planned (:func:`inv_certificate.plan.plan_transition` from
    its inverter's state) where it cannot; if a share has no plan, the one-step answer
    (the largest one-step total on the segment) with the reason. See :func:`_dispatch`
    for the other parameters.
    """
    grid = grid_of(model, vg, steps)
    d = _dispatch(model, x0s, total, bound=bound, max_iter=max_iter,
                  bisect_steps=bisect_steps, binding_tol=binding_tol, seed=seed, names=names,
                  budget_s=budget_s, grid=grid)
    if not plan or d.achievable:
        if plan and d.shares is not None:
            d = replace(d, plan_status=tuple('direct' for _ in range(model.n)))
        return d
    return _with_plans(model, np.asarray(x0s, dtype=float), np.asarray(total, dtype=float), d,
                       names=list(names) if names is not None else
                       [f'#{i}' for i in range(model.n)], binding_tol=binding_tol,
                       seed=seed, plan_budget_s=plan_budget_s, grid=grid)


def _with_plans(model, x0s, total, d, *, names, binding_tol, seed, plan_budget_s, grid):
    """The plan answer of :func:`dispatch` (``d``: the one-step answer, the fallback)."""
    t0 = time.perf_counter()
    sp = split_steady(model, x0s, total, seed=seed)
    if sp.min_margin <= MARGIN_EPS:
        return replace(d, reason=d.reason + f'; with plans: no split found whose every share is '
                       f'admissible held forever (smallest steady margin '
                       f'{sp.min_margin:.3f} V)', compute_time_s=d.compute_time_s
                       + time.perf_counter() - t0)
    certs = _certify_all(model, sp.shares, x0s, grid, names)
    plans, status, margins, failed = [], [], [], []
    for i, (u, share, x0, c) in enumerate(zip(model.units, sp.shares, x0s, certs)):
        if c.admitted:
            plans.append(None)
            status.append('direct')
            margins.append(_cert_margin(c))
            continue
        if plan_budget_s is not None and time.perf_counter() - t0 > plan_budget_s:
            failed.append(f'{names[i]}: not planned (plan budget {plan_budget_s:g} s spent)')
            plans.append(None)
            status.append('')
            continue
        try:
            # from the measured state at rest (reference in force = x0, plan_transition's
            # default; what delay=1 requires: the command before step 0 holds x0)
            pl = plan_transition(u.params, share, x0, u.gain, ts=u.ts, suggest=False,
                                 **unit_model_kw(model, grid, i))
        except CertificateError as exc:
            failed.append(f'{names[i]}: cannot plan: {exc}')
            plans.append(None)
            status.append('')
            continue
        plans.append(pl)
        status.append(pl.status)
        if pl.status in ('direct', 'planned') and pl.admitted:
            margins.append(_cert_margin(pl.certificate))
        else:
            failed.append(f'{names[i]}: {pl.status} ({pl.reason})')
    dt = time.perf_counter() - t0
    if failed:
        return replace(d, reason=d.reason + '; with plans: the steady split has shares '
                       'without a plan: ' + '; '.join(failed),
                       compute_time_s=d.compute_time_s + dt)
    margins = np.array(margins)
    mmin = float(margins.min())
    binding = tuple(int(i) for i in np.flatnonzero(margins <= mmin + binding_tol))
    planned = [f'{names[i]} ({p.duration_steps} steps)' for i, p in enumerate(plans)
               if p is not None and p.status == 'planned']
    reason = (f'achievable with plans: no one-step split was found; every share is certified '
              f'in one step or by a plan from its inverter\'s state (planned: '
              f'{", ".join(planned) or "none"}); smallest margin {mmin:.3f} V at '
              f'{", ".join(names[i] for i in binding)}' + model_words(model, names))
    tot = (float(sp.shares[:, 0].sum()), float(sp.shares[:, 1].sum()))
    return Dispatch(True, tot, d.requested, d.current, 1.0, sp.shares, certs, mmin, None,
                    'not computed: the bound is for one-step shares', binding, reason,
                    d.compute_time_s + dt, d.iterations + sp.iterations,
                    d.evaluations + sp.evaluations, None, 0.0, tuple(plans), tuple(status))


def _dispatch(model: FleetModel, x0s, total, *, bound: bool = True, max_iter: int = 60,
              bisect_steps: int = 10, binding_tol: float = 0.05, seed: int = 0,
              names=None, budget_s: float | None = None, grid=None) -> Dispatch:
    """The one-step answer of :func:`dispatch` (certified split or the largest toward it).

    Parameters
    ----------
    model : FleetModel
    x0s : array_like (N, 2)
        Current states (W, var), e.g. the latest measurements.
    total : array_like (2,)
        [P_total, Q_total] requested (W, var).
    bound : bool
        Also compute :func:`margin_upper_bound` (cvxpy; about 10-100 ms).
    max_iter, seed
        Passed to :func:`split_total`.
    bisect_steps : int
        Bisection steps on the segment when the total is not achievable
        (the achievable fraction is known to ``2**-bisect_steps``).
    binding_tol : float
        Inverters with a margin within this (V) of the smallest are binding.
    names : sequence of str, optional
        Inverter names for the reason text.
    budget_s : float, optional
        Wall-time budget of each split search (s), see :func:`split_total`.

    Raises
    ------
    DispatchError
        Bad shapes or non-finite input.
    """
    t0 = time.perf_counter()
    x0s, total = _states_and_total(model, x0s, total)
    n = model.n
    names = list(names) if names is not None else [f'#{i}' for i in range(n)]
    if grid is None:
        grid = grid_of(model, None, None)
    current = x0s.sum(axis=0)
    ev0 = model.evaluations
    iters = 0

    # a feasibility trial stops at the first split the search's (nominal) bound puts above
    # _FEASIBLE; under a box or a delay the certificate costs margin the nominal walk does
    # not see, so the trials search the max-min split there
    early = all(u.uncertainty is None and not u.delay for u in model.units)

    def attempt(tot, feasibility=False):
        nonlocal iters
        sp = split_total(model, x0s, tot, max_iter=max_iter, seed=seed, budget_s=budget_s,
                         stop_above=(_FEASIBLE if feasibility and early else None))
        iters += sp.iterations
        if sp.min_margin <= MARGIN_EPS:
            return sp, None
        certs = _certify_all(model, sp.shares, x0s, grid, names)
        if all(c.admitted for c in certs):
            return sp, certs
        return sp, None

    sp, certs = attempt(total)
    alpha = 1.0
    if certs is None:
        # bisection on the segment current -> requested
        lo, lo_sp, lo_certs = 0.0, None, None
        sp0, c0 = attempt(current, True)
        if c0 is not None:
            lo_sp, lo_certs = sp0, c0
            hi = 1.0
            for _ in range(bisect_steps):
                mid = 0.5 * (lo + hi)
                s_mid, c_mid = attempt(current + mid * (total - current), True)
                if c_mid is not None:
                    lo, lo_sp, lo_certs = mid, s_mid, c_mid
                else:
                    hi = mid
        alpha = lo if lo_certs is not None else 0.0
        sp, certs = lo_sp, lo_certs
        if certs is not None:
            # the trials were feasibility searches: the max-min split at the total found
            s_fin, c_fin = attempt(current + lo * (total - current))
            if c_fin is not None and s_fin.min_margin > sp.min_margin:
                sp, certs = s_fin, c_fin
    req = (float(total[0]), float(total[1]))
    cur = (float(current[0]), float(current[1]))
    dt = time.perf_counter() - t0
    if certs is None:
        d = Dispatch(False, cur, req, cur, 0.0, None, (), math.nan, None, 'not computed',
                        (), 'not achievable: no certified split found even for the fleet\'s '
                        f'current total [{cur[0]:.1f} W, {cur[1]:.1f} var]', dt, iters,
                        model.evaluations - ev0)
        return with_bound(model, x0s, d) if bound else d
    margins = np.array([_cert_margin(c) for c in certs])
    mmin = float(margins.min())
    binding = tuple(int(i) for i in np.flatnonzero(margins <= mmin + binding_tol))
    tot = (float(sp.shares[:, 0].sum()), float(sp.shares[:, 1].sum()))
    if alpha == 1.0:
        reason = (f'achievable: every share certified from its inverter\'s state; smallest '
                  f'margin {mmin:.3f} V at {", ".join(names[i] for i in binding)}')
    else:
        sides = []
        for i in binding:
            c = certs[i]
            sides.append(f'{names[i]} ({c.binding.limit} limit)')
        reason = (f'not achievable: the largest certified total on the segment from the '
                  f'current total [{cur[0]:.1f}, {cur[1]:.1f}] toward the request '
                  f'[{req[0]:.1f}, {req[1]:.1f}] is [{tot[0]:.1f} W, {tot[1]:.1f} var] '
                  f'({100 * alpha:.1f} %); binding: {", ".join(sides)}')
    reason += model_words(model, names)
    d = Dispatch(alpha == 1.0, tot, req, cur, alpha, sp.shares, certs, mmin, None,
                 'not computed', binding, reason, time.perf_counter() - t0, iters,
                 model.evaluations - ev0)
    return with_bound(model, x0s, d) if bound else d


def with_bound(model: FleetModel, x0s, d: Dispatch) -> Dispatch:
    """``d`` with the upper bound of the max-min margin at its total (and, when not
    achievable, at the request) and the reason sentence that states them.

    Separate from the search so that a caller can compute it off the latency path
    (the dispatcher node computes it while the admissions' answers are on the way).
    Its cost is in ``bound_time_s`` (and added to ``compute_time_s``).
    """
    if any(p is not None for p in d.plans):
        return d                   # the bound is of one-step shares; not of planned ones
    if any(u.has_envelope for u in model.units):
        # the bound is of the box model: under an envelope a certificate may have more
        # margin than it, so it bounds nothing there (and proves no refusal)
        return replace(d, bound=None, request_bound=None, bound_status='not computed: the '
                       'bound is of the box model, the certificates use a grid envelope')
    t0 = time.perf_counter()
    bnd, status, req_bound = None, 'not computed', None
    reason = d.reason
    if d.shares is not None:
        bnd, status = margin_upper_bound(model, x0s, d.total)
        if bnd is not None and d.achievable:
            reason += f' (bound {bnd:.3f} V, gap {bnd - d.min_margin:.3f} V)'
    if d.alpha < 1.0 or d.shares is None:
        req_bound, _ = margin_upper_bound(model, x0s, d.requested)
        if req_bound is not None and req_bound < 0.0 and d.shares is not None:
            reason += (f' (the bound at the request, {req_bound:.3f} V < 0, proves that no '
                       f'split of it is certified)')
    dt = time.perf_counter() - t0
    return replace(d, bound=bnd, bound_status=status, request_bound=req_bound, reason=reason,
                   bound_time_s=dt, compute_time_s=d.compute_time_s + dt)

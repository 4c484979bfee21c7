"""An upper bound on the fleet's achievable max-min margin (SOCP relaxation, cvxpy + Clarabel).

Dropping the lower voltage limit, the upper one is a second-order cone in the shares at every
step and V_G end point (``U_hi`` is convex in ``w``, ``w_k`` is affine in the shares): see
:mod:`inv_fleet.dispatch` ("Bound"). cvxpy is imported on demand (it is heavy and only the
bound needs it).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from inv_fleet.fleet_model import FleetModel

__all__ = ['margin_upper_bound']

_BOUND_STEPS = (0, 1, 2, 3, 5, 8, 13, 21, 34)


def _bound_problem(model: FleetModel, steps):
    """The cached parametrised (DPP) relaxation of :func:`margin_upper_bound`."""
    import cvxpy as cp
    n = model.n
    x = cp.Variable((n, 2))
    t = cp.Variable()
    x0p = cp.Parameter((n, 2), name='x0')
    tp = cp.Parameter(2, name='total')
    cons = [cp.sum(x, axis=0) == tp]
    ks = [k for k in steps if k <= model.horizon]
    for i in range(n):
        ff = model.ff[i]
        for k in ks + [None]:
            if k is None:
                w = x[i] @ ff
            else:
                kmk = model.km[i, k]
                if not np.any(kmk):          # K = 0: every step is the steady state
                    continue
                # w_k = x ff - K M^k (x0 - x) = x (ff + (K M^k)^T) - x0 (K M^k)^T
                w = x[i] @ (ff + kmk.T) - x0p[i] @ kmk.T
            for d in (model.d_min[i], model.d_max[i]):
                cons.append(cp.norm(cp.hstack([w[0] + d, w[1]])) <= math.sqrt(d)
                            * (model.u_max[i] - t))
    return cp.Problem(cp.Maximize(t), cons), x0p, tp, t


def margin_upper_bound(model: FleetModel, x0s, total, *, steps=_BOUND_STEPS):
    """Upper bound (V) on the achievable max-min margin, and the solver status.

    The upper-voltage-limit relaxation (see the module docstring): maximise
    ``t`` s.t. ``||w_k,i(x_i) + [d, 0]|| <= sqrt(d) (u_max_i - t)`` for ``k`` in
    ``steps`` and the steady state, ``d`` in ``{d_min, d_max}``, ``sum x_i = T``.
    The problem is built once per model and steps (cvxpy parameters for the
    states and the total). Returns ``(bound, status)``; bound is None unless
    cvxpy reports ``OPTIMAL`` (an inaccurate answer is no bound).
    """
    import cvxpy as cp
    key = tuple(steps)
    cache = model.__dict__.setdefault('_bound_cache', {})
    if key not in cache:
        cache[key] = _bound_problem(model, key)
    prob, x0p, tp, t = cache[key]
    x0p.value = np.asarray(x0s, dtype=float)
    tp.value = np.asarray(total, dtype=float)
    try:
        with warnings.catch_warnings():          # the status says it; no stderr noise
            warnings.simplefilter('ignore')
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        return None, f'solver error: {exc}'
    if prob.status == cp.OPTIMAL:
        return float(t.value), prob.status
    return None, str(prob.status)

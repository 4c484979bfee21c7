"""The paper's S-lemma SDPs P1 and P2 (Section III-B), verbatim, with cvxpy.

With ``z = [d, P, Q]``, ``M = [B^-1 E, K]`` (2x3) and
``c = (K - B^-1 A) x_ref`` the command is ``u = c - M z`` and

* premise ``Q_a = z^T Q_a z + r_a^T z + c_a >= 0`` with ``Q_a = diag(-1, 0, 0)``,
  ``r_a = [d_min + d_max, 0, 0]``, ``c_a = -d_min d_max`` (i.e. d in bounds);
* ``Q_b1 = M^T M``, ``r_b1 = -2 (c^T M)^T - [u_min^2, 0, 0]``, ``c_b1 = c^T c``;
* ``Q_b2 = -M^T M``, ``r_b2 = 2 (c^T M)^T + [u_max^2, 0, 0]``, ``c_b2 = -c^T c``;

and Pi: ``min lambda_i^2`` s.t.
``[[Q_bi - lambda_i Q_a, (r_bi - lambda_i r_a)/2], [., c_bi - lambda_i c_a]] >= 0``.
The paper writes no sign constraint on lambda (the S-lemma needs
``lambda >= 0``); P2 forces ``lambda_2 >= 1`` anyway, P1 only ``lambda_1 >= -1``.
Implemented as written; the multipliers are reported so this can be checked.

The premise quantifies over every (P, Q) in R^2, not over the trajectory:
for K != 0 the (P, Q) block of P2's matrix is ``-K^T K``, never PSD, so P2
is infeasible; for an invertible K, P1 is infeasible too (a state with
``u = 0`` exists). For K = 0 they are exactly the steady-state test.

The problem is a cvxpy DPP problem: the data matrix is a Parameter, so it is
compiled once per (solver, d bounds) and reused for every setpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_core import PlantParams, as_gain, state_matrices

from inv_certificate import _cvxpy_adapter

__all__ = ['PaperSolution', 'paper_matrices', 'solve_p1_p2', 'admitted_many', 'SOLVERS']

#: Solvers accepted by mode ``paper`` (cvxpy names).
SOLVERS = ('CLARABEL', 'SCS')

_PROBLEMS: dict = {}


@dataclass(frozen=True)
class PaperSolution:
    """Outcome of P1 and P2 for one setpoint.

    ``status`` holds cvxpy's status strings (``cvxpy.OPTIMAL``, ...) of
    (P1, P2); ``multipliers`` the optimal (lambda_1, lambda_2), None where
    the solver gave no point. ``admitted`` iff both are ``cvxpy.OPTIMAL``.
    """

    solver: str
    status: tuple
    multipliers: tuple
    admitted: bool


def paper_matrices(params: PlantParams, x_ref, gain):
    """The 4x4 data matrices of P1 and P2 at lambda = 0, and of the premise.

    Returns
    -------
    s_b1, s_b2, s_a : ndarray, shape (4, 4)
        ``[[Q, r/2], [r^T/2, c]]`` for Q_b1, Q_b2 and Q_a; the LMI of Pi is
        ``s_bi - lambda_i s_a >= 0``.
    """
    k = as_gain(gain)
    A, B, E = state_matrices(params)
    binv = np.linalg.inv(B)
    m = np.hstack([(binv @ E)[:, None], k])                     # 2x3
    c = (k - binv @ A) @ np.asarray(x_ref, dtype=float)          # 2
    h_lo = np.array([params.u_min ** 2, 0.0, 0.0])
    h_hi = np.array([params.u_max ** 2, 0.0, 0.0])
    q_a = np.diag([-1.0, 0.0, 0.0])
    r_a = np.array([params.d_min + params.d_max, 0.0, 0.0])
    c_a = -params.d_min * params.d_max
    q_b1 = m.T @ m
    r_b1 = -2.0 * (c @ m) - h_lo
    c_b1 = float(c @ c)
    q_b2 = -m.T @ m
    r_b2 = 2.0 * (c @ m) + h_hi
    c_b2 = -float(c @ c)

    def block(q, r, c0):
        s = np.empty((4, 4))
        s[:3, :3] = q
        s[:3, 3] = s[3, :3] = 0.5 * r
        s[3, 3] = c0
        return s

    return block(q_b1, r_b1, c_b1), block(q_b2, r_b2, c_b2), block(q_a, r_a, c_a)


class _Compiled:
    """P_i compiled once by cvxpy (DPP), plus its parameter-to-data map.

    cvxpy compiles ``min lambda^2 s.t. S_b - lambda S_a >> 0`` with ``S_b`` a
    Parameter to a cone program whose data is affine in ``S_b``. The map is
    read off cvxpy's own compiled program at ``S_b = 0`` and at the 10
    symmetric basis matrices, so a solve only sets ``b`` and calls the
    solver's ``solve_via_data``, skipping cvxpy's per-call re-application of
    the reduction chain. Every cvxpy internal this needs is in
    :mod:`inv_certificate._cvxpy_adapter` (pinned version; otherwise the public
    ``Problem.solve`` path is used). ``exact_path``
    solves through ``Problem.solve`` instead (used by the tests to check the
    fast path against it).
    """

    def __init__(self, params: PlantParams, solver: str, scaled: bool):
        import cvxpy as cp
        _, _, s_a = paper_matrices(params, [0.0, 0.0], np.zeros((2, 2)))
        self.scale = _scaling(params) if scaled else np.ones(4)
        s_a = s_a * np.outer(self.scale, self.scale)
        self.lam = cp.Variable(name='lambda')
        self.s_b = cp.Parameter((4, 4), symmetric=True, name='S_b')
        self.prob = cp.Problem(cp.Minimize(cp.square(self.lam)),
                               [self.s_b - self.lam * s_a >> 0])
        if not self.prob.is_dpp():
            raise RuntimeError('paper SDP is not DPP')          # pragma: no cover
        self.solver = solver
        self.s_b.value = np.zeros((4, 4))
        data0, self.solver_impl, inv = _cvxpy_adapter.compile_problem(self.prob, solver)
        self.data0 = {k: v for k, v in data0.items()}
        b0 = np.asarray(data0['b'], dtype=float)
        iu = np.triu_indices(4)
        self.iu = iu
        cols = []
        self.fast = _cvxpy_adapter.usable()
        for i, j in zip(*iu):
            e = np.zeros((4, 4))
            e[i, j] = e[j, i] = 1.0
            self.s_b.value = e
            d, _, _ = self.prob.get_problem_data(solver)
            if (d['A'] != data0['A']).nnz or not np.array_equal(d['c'], data0['c']):
                self.fast = False
            cols.append(np.asarray(d['b'], dtype=float) - b0)
        self.b0 = b0
        self.b_map = np.column_stack(cols)
        # position of lambda in the solver's x
        self.x_index = _cvxpy_adapter.variable_offset(inv, self.lam)
        if self.x_index is None:
            self.fast = False

    def solve(self, data, *, exact_path: bool = False):
        """(status, lambda) for P_i with data matrix ``data`` (4x4, unscaled)."""
        import cvxpy as cp
        import warnings
        data = np.asarray(data, dtype=float) * np.outer(self.scale, self.scale)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', UserWarning)
            if exact_path or not self.fast:
                return _solve_one(self.prob, self.lam, self.s_b, data, self.solver)
            d = dict(self.data0)
            d['b'] = self.b0 + self.b_map @ data[self.iu]
            status, x = _cvxpy_adapter.solve_data(self.solver_impl, self.solver, d)
        if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and x is not None:
            return status, float(x[self.x_index])
        return status, None


def _scaling(params: PlantParams) -> np.ndarray:
    """Diagonal congruence ``D = diag(1, 1, 1, 1/d_max)`` on ``[z; 1]``.

    ``D S D >= 0`` iff ``S >= 0`` and both LMI terms get the same D, so the
    feasible lambdas (and the optimum) are exactly the paper's; it only brings
    the entries (up to ~1e8 V^4 unscaled) to order one, without which
    Clarabel returns ``optimal_inaccurate`` on some K = 0 setpoints.
    """
    return np.array([1.0, 1.0, 1.0, 1.0 / params.d_max])


def _problem(params: PlantParams, solver: str, scaled: bool = True) -> _Compiled:
    """The compiled P_i for (solver, d bounds, scaling), cached."""
    key = (solver, params.d_min, params.d_max, scaled)
    got = _PROBLEMS.get(key)
    if got is None:
        got = _PROBLEMS[key] = _Compiled(params, solver, scaled)
    return got


def _solver_name(solver):
    name = 'CLARABEL' if solver is None else str(solver).upper()
    if name not in SOLVERS:
        raise ValueError(f'unknown solver {solver!r} for mode "paper"; expected one of {SOLVERS}')
    return name


def _solve_one(prob, lam, s_b, data, solver):
    import cvxpy as cp
    s_b.value = 0.5 * (data + data.T)
    try:
        prob.solve(solver=solver, warm_start=False)
        status = prob.status
    except cp.error.SolverError:
        return cp.SOLVER_ERROR, None
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException:                 # noqa: BLE001 Clarabel panics (pyo3 PanicException)
        return cp.SOLVER_ERROR, None
    value = lam.value
    if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and value is not None:
        return status, float(value)
    return status, None


def solve_p1_p2(params: PlantParams, x_ref, gain, *, solver: str | None = None,
                exact_path: bool = False, scaled: bool = True) -> PaperSolution:
    """Solve P1 and P2 for one setpoint (compiled problem reused).

    Parameters
    ----------
    exact_path : bool
        Solve through ``cvxpy.Problem.solve`` rather than the cached data map
        (same answers, slower; for checking).
    scaled : bool
        Apply the exact congruence scaling of :func:`_scaling` (default). With
        False the matrices go to the solver exactly as printed.

    Raises
    ------
    ValueError
        Unknown solver.
    """
    import cvxpy as cp
    name = _solver_name(solver)
    comp = _problem(params, name, scaled)
    s_b1, s_b2, _ = paper_matrices(params, x_ref, gain)
    st1, l1 = comp.solve(s_b1, exact_path=exact_path)
    st2, l2 = comp.solve(s_b2, exact_path=exact_path)
    return PaperSolution(solver=name, status=(st1, st2), multipliers=(l1, l2),
                         admitted=(st1 == cp.OPTIMAL and st2 == cp.OPTIMAL))


def admitted_many(params: PlantParams, x_refs, gain, *, solver: str | None = None) -> np.ndarray:
    """Paper decisions for (N, 2) setpoints (a loop over the compiled problem)."""
    x_refs = np.asarray(x_refs, dtype=float)
    out = np.zeros(x_refs.shape[0], dtype=bool)
    for i, x in enumerate(x_refs):
        out[i] = solve_p1_p2(params, x, gain, solver=solver).admitted
    return out

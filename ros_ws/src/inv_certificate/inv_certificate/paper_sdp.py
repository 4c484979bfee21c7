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

Solver failures. Clarabel panics on some of these problems (``psdtrianglecone.rs``:
``Eigval error``, seen with the shipped gain). The panic becomes an exception that is caught,
but Rust's panic hook has already written its message and backtrace to the process's stderr
(file descriptor 2), which no ``except`` can take back. Every solve therefore runs with fd 2
redirected to a temporary file (:func:`_fd2_captured`): a panic's text becomes the reason of
a ``cvxpy.SOLVER_ERROR`` status, anything else written there is passed on to stderr
unchanged. When the requested solver fails on P1 or P2 (``SOLVER_ERROR``), both problems are
solved again with the other solver of :data:`SOLVERS`; :class:`PaperSolution` names the solver
whose statuses it reports and, in ``note``, why the first one did not answer. SCS as the
second solver runs at most :data:`FALLBACK_SCS_MAX_ITERS` iterations (on the problems where
Clarabel panics it does not converge even at 20000: without a cap each costs about 2 s for an
``optimal_inaccurate``); asked first, it runs with its defaults. Whatever the solver, only
``cvxpy.OPTIMAL`` for both problems admits: an inaccurate answer never does.
"""

from __future__ import annotations

import os
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from inv_core import PlantParams, as_gain, state_matrices

from inv_certificate import _cvxpy_adapter

__all__ = ['PaperSolution', 'paper_matrices', 'solve_p1_p2', 'admitted_many', 'SOLVERS',
           'FALLBACK_SCS_MAX_ITERS']

#: Solvers accepted by mode ``paper`` (cvxpy names).
SOLVERS = ('CLARABEL', 'SCS')
#: Iteration cap of SCS when it is the second solver (after a failure of the first).
FALLBACK_SCS_MAX_ITERS = 5000

_PROBLEMS: dict = {}


@dataclass(frozen=True)
class PaperSolution:
    """Outcome of P1 and P2 for one setpoint.

    ``solver`` is the solver whose answer this is; ``status`` holds cvxpy's
    status strings (``cvxpy.OPTIMAL``, ...) of (P1, P2); ``multipliers`` the
    optimal (lambda_1, lambda_2), None where the solver gave no point.
    ``admitted`` iff both are ``cvxpy.OPTIMAL``. ``note``: '' when the requested
    solver answered, else one sentence saying why it did not (e.g. its panic
    message) and which solver answered instead.
    """

    solver: str
    status: tuple
    multipliers: tuple
    admitted: bool
    note: str = ''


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

    def solve(self, data, *, exact_path: bool = False, opts=None):
        """(status, lambda, why) for P_i with data matrix ``data`` (4x4, unscaled);
        ``opts`` the solver's own options (None: its defaults).

        ``why`` is '' unless the solver panicked: then its panic message (the status is
        ``cvxpy.SOLVER_ERROR``). Nothing the solver writes to fd 2 reaches stderr when it
        panics (see the module docstring).
        """
        import cvxpy as cp
        import warnings
        data = np.asarray(data, dtype=float) * np.outer(self.scale, self.scale)
        with warnings.catch_warnings(), _fd2_captured() as err:
            warnings.simplefilter('ignore', UserWarning)
            if exact_path or not self.fast:
                status, lam = _solve_one(self.prob, self.lam, self.s_b, data, self.solver,
                                         opts)
            else:
                d = dict(self.data0)
                d['b'] = self.b0 + self.b_map @ data[self.iu]
                status, x = _cvxpy_adapter.solve_data(self.solver_impl, self.solver, d, opts)
                lam = None
                if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and x is not None:
                    lam = float(x[self.x_index])
        why = _panic_message(err.text)
        if why:
            status, lam = cp.SOLVER_ERROR, None
        elif err.text:
            _pass_on(err.text)
        return status, lam, why


class _Captured:
    text = ''


_FD2_LOCK = threading.Lock()
_FD2_FILE: dict = {}


@contextmanager
def _fd2_captured():
    """Redirect file descriptor 2 to a temporary file for the block; ``.text`` after it.

    A process-wide redirect (fd 2 is shared by every thread), so one at a time (a lock);
    the temporary file is reused (one per process).
    """
    import sys
    got = _Captured()
    with _FD2_LOCK:
        f = _FD2_FILE.get(os.getpid())
        if f is None:
            f = _FD2_FILE[os.getpid()] = tempfile.TemporaryFile()
        f.seek(0)
        f.truncate()
        try:
            sys.stderr.flush()
        except (AttributeError, OSError, ValueError):
            pass
        saved = os.dup(2)
        try:
            os.dup2(f.fileno(), 2)
            try:
                yield got
            finally:
                try:
                    sys.stderr.flush()
                except (AttributeError, OSError, ValueError):
                    pass
                os.dup2(saved, 2)
        finally:
            os.close(saved)
        f.seek(0)
        got.text = f.read().decode('utf-8', 'replace')


def _panic_message(text: str) -> str:
    """The panic of a Rust solver in captured stderr ``text``, one line; '' if none.

    Rust's hook writes ``thread '<name>' panicked at FILE:LINE:COL:`` then the message
    (then, with RUST_BACKTRACE, the backtrace): the message and where it was raised.
    """
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if "panicked at " in line:
            where = line.split('panicked at ', 1)[1].rstrip(':').strip()
            msg = lines[i + 1].strip() if i + 1 < len(lines) else ''
            return f'{msg} ({where})' if msg else where
    return ''


def _pass_on(text: str) -> None:
    """Write what a solver printed (no panic) to the real stderr, as it would have been."""
    try:
        os.write(2, text.encode('utf-8', 'replace'))
    except OSError:
        pass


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


def _solve_one(prob, lam, s_b, data, solver, opts=None):
    import cvxpy as cp
    s_b.value = 0.5 * (data + data.T)
    try:
        prob.solve(solver=solver, warm_start=False, **dict(opts or {}))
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
                exact_path: bool = False, scaled: bool = True,
                fallback: bool = True) -> PaperSolution:
    """Solve P1 and P2 for one setpoint (compiled problem reused).

    Parameters
    ----------
    solver : str, optional
        ``'CLARABEL'`` (default) or ``'SCS'``: the solver asked first.
    fallback : bool
        When the solver asked first fails on P1 or P2 (``cvxpy.SOLVER_ERROR``, a
        panic included), solve both again with the other solver of :data:`SOLVERS`
        and report its answer (default; SCS then runs at most
        :data:`FALLBACK_SCS_MAX_ITERS` iterations). False: report the first answer as
        it is.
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
    s_b1, s_b2, _ = paper_matrices(params, x_ref, gain)

    def with_solver(which, opts=None):
        comp = _problem(params, which, scaled)
        answers = [comp.solve(s_b, exact_path=exact_path, opts=opts) for s_b in (s_b1, s_b2)]
        return tuple(a[0] for a in answers), tuple(a[1] for a in answers), \
            [f'P{i + 1}: {a[2]}' if a[2] else f'P{i + 1}: {a[0]}'
             for i, a in enumerate(answers) if a[0] == cp.SOLVER_ERROR]

    status, lam, failed = with_solver(name)
    note = ''
    if failed and fallback:
        other = next(s for s in SOLVERS if s != name)
        opts = {'max_iters': FALLBACK_SCS_MAX_ITERS} if other == 'SCS' else None
        status2, lam2, failed2 = with_solver(other, opts)
        note = f'{name} failed ({"; ".join(failed)}); answered by {other}'
        if opts:
            note += f' (at most {FALLBACK_SCS_MAX_ITERS} iterations)'
        if failed2:
            note += f', which failed too ({"; ".join(failed2)})'
        name, status, lam = other, status2, lam2
    return PaperSolution(solver=name, status=status, multipliers=lam,
                         admitted=(status[0] == cp.OPTIMAL and status[1] == cp.OPTIMAL),
                         note=note)


def admitted_many(params: PlantParams, x_refs, gain, *, solver: str | None = None) -> np.ndarray:
    """Paper decisions for (N, 2) setpoints (a loop over the compiled problem)."""
    x_refs = np.asarray(x_refs, dtype=float)
    out = np.zeros(x_refs.shape[0], dtype=bool)
    for i, x in enumerate(x_refs):
        out[i] = solve_p1_p2(params, x, gain, solver=solver).admitted
    return out

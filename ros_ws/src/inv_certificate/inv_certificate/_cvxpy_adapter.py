"""The one adapter around cvxpy internals used by mode ``paper``'s fast path.

``paper_sdp`` solves the same small compiled cone program thousands of times; going through
``Problem.solve`` re-applies cvxpy's reduction chain on every call (measured: about 4x the
time of the fast path, see docs/certificate.md). The fast path needs four things cvxpy does
not promise as public API, and uses them only here:

* the solver object of the compiled chain (``chain.reductions[-1]``);
* its ``solve_via_data(data, warm_start, verbose, solver_opts)``;
* its ``STATUS_MAP`` (solver status -> cvxpy status string);
* the position of a variable in the solver's ``x`` (``inverse_data[k].var_offsets``).

:data:`PINNED_CVXPY` is the version these were checked against (``requirements.txt``). With
any other version :func:`usable` is False and ``paper_sdp`` takes the public
``Problem.solve`` path (slower, same answers); ``tests/unit/test_cvxpy_adapter.py`` fails
loudly on a version change and checks the behaviour (fast path == public path).
"""

from __future__ import annotations

__all__ = ['PINNED_CVXPY', 'usable', 'compile_problem', 'solve_data', 'variable_offset']

#: The cvxpy version the private uses below were written and tested against.
PINNED_CVXPY = '1.9.3'


def usable() -> bool:
    """True iff the installed cvxpy is the pinned one (the fast path may be used)."""
    import cvxpy as cp
    return cp.__version__ == PINNED_CVXPY


def compile_problem(prob, solver: str):
    """``(data, solver_impl, inverse_data)`` of ``prob`` for ``solver``.

    ``Problem.get_problem_data`` is public; the solver object taken from the chain is not.
    """
    data, chain, inverse = prob.get_problem_data(solver)
    return data, chain.reductions[-1], inverse


def solve_data(solver_impl, solver: str, data, opts=None):
    """Solve compiled data directly: ``(cvxpy status string, x or None)``.

    ``opts``: the solver's own options (cvxpy's ``solver_opts``, e.g. SCS ``max_iters``).
    Solver failures, including a Clarabel panic (a pyo3 ``PanicException``, a
    ``BaseException``), give ``(cvxpy.SOLVER_ERROR, None)``.
    """
    import cvxpy as cp
    try:
        raw = solver_impl.solve_via_data(data, False, False, dict(opts or {}))
    except cp.error.SolverError:
        return cp.SOLVER_ERROR, None
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException:                 # noqa: BLE001 Clarabel panics (pyo3 PanicException)
        return cp.SOLVER_ERROR, None
    if solver == 'CLARABEL':
        status = solver_impl.STATUS_MAP.get(str(raw.status), cp.SOLVER_ERROR)
        x = raw.x
    else:
        info = raw['info']
        status = solver_impl.STATUS_MAP.get(info.get('status_val', info.get('statusVal')),
                                            cp.SOLVER_ERROR)
        x = raw['x']
    if x is not None and len(x) == 0:
        x = None
    return status, x


def variable_offset(inverse, var):
    """Index of scalar variable ``var`` in the solver's ``x``, or None if not found."""
    offsets = next((getattr(r, 'var_offsets') for r in inverse if hasattr(r, 'var_offsets')),
                   None)
    if offsets and var.id in offsets:
        return offsets[var.id]
    return None

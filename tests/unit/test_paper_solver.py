"""Mode paper when a solver fails: nothing on stderr, a status, a reason, the second solver
(issue 20, item 3).

With the shipped gain, Clarabel panics on P1 at some setpoints of the paper's domain
(``psdtrianglecone.rs: Eigval error``). Rust's panic hook writes the panic and its backtrace
to fd 2 before the exception reaches Python; ``capfd`` sees fd 2 itself, so these tests see
what a user's terminal would.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from inv_certificate import _cvxpy_adapter, paper_sdp
from inv_certificate.certificate import achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
#: A setpoint where Clarabel panics on P1 with the shipped gain (found by the bench).
PANICS = (7250.0, 150.0)
STATUSES = {cp.OPTIMAL, cp.OPTIMAL_INACCURATE, cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE,
            cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE, cp.USER_LIMIT, cp.SOLVER_ERROR}


def _no_panic(err: str) -> None:
    assert 'panicked' not in err and 'Eigval' not in err and 'backtrace' not in err, err
    assert err == '', err


@pytest.mark.parametrize('exact_path', [False, True])
def test_clarabel_panic_stays_off_stderr_and_scs_answers(capfd, exact_path):
    first = paper_sdp.solve_p1_p2(P, PANICS, K, fallback=False, exact_path=exact_path)
    _no_panic(capfd.readouterr().err)
    # the failure itself, reported as a status with its reason
    assert first.solver == 'CLARABEL' and first.status[0] == cp.SOLVER_ERROR
    assert not first.admitted
    sol = paper_sdp.solve_p1_p2(P, PANICS, K, exact_path=exact_path)
    _no_panic(capfd.readouterr().err)
    assert sol.solver == 'SCS', sol
    assert set(sol.status) <= STATUSES - {cp.SOLVER_ERROR}, sol.status
    assert sol.note.startswith('CLARABEL failed (P1: Eigval error'), sol.note
    assert 'psdtrianglecone.rs' in sol.note
    assert sol.note.endswith(f'answered by SCS (at most {paper_sdp.FALLBACK_SCS_MAX_ITERS} '
                             'iterations)'), sol.note
    assert not sol.admitted                      # P2 is infeasible for K != 0


def test_certificate_names_the_solver_that_answered(capfd):
    c = certify(P, PANICS, (0.0, 0.0), K, mode='paper')
    _no_panic(capfd.readouterr().err)
    assert c.solver == 'SCS' and not c.admitted
    assert tuple(c.solver_status) == paper_sdp.solve_p1_p2(P, PANICS, K).status
    assert '(SCS) [CLARABEL failed (P1: Eigval error' in c.reason, c.reason
    capfd.readouterr()


def test_the_bench_points_leave_stderr_empty(capfd):
    """The 200 points of ``./run bench certificate`` (mode paper, shipped gain)."""
    dom = paper_domain()
    rng = np.random.default_rng(0)
    pts = dom[rng.choice(len(dom), 200, replace=False)]
    sols = [paper_sdp.solve_p1_p2(P, x, K) for x in pts]
    _no_panic(capfd.readouterr().err)
    assert any(s.solver == 'SCS' for s in sols)          # the panic case is among them
    assert all(s.solver == 'CLARABEL' or s.note for s in sols)
    mask = achievable_mask(P, pts, (0.0, 0.0), K, mode='paper')
    _no_panic(capfd.readouterr().err)
    assert not mask.any()


def test_other_solver_output_is_passed_on(capfd, monkeypatch):
    """Only a panic is kept from stderr: anything else a solver writes there still shows."""
    real = _cvxpy_adapter.solve_data

    def chatty(impl, solver, data, opts=None):
        import os
        os.write(2, b'solver: a warning of its own\n')
        return real(impl, solver, data, opts)
    monkeypatch.setattr(_cvxpy_adapter, 'solve_data', chatty)
    sol = paper_sdp.solve_p1_p2(P, (500.0, 0.0), np.zeros((2, 2)))
    err = capfd.readouterr().err
    assert err == 'solver: a warning of its own\n' * 2, err
    assert sol.solver == 'CLARABEL' and sol.admitted and sol.note == ''


class _Fake:
    def __init__(self, answer):
        self.answer = answer

    def solve(self, data, *, exact_path=False, opts=None):
        return self.answer


@pytest.mark.parametrize('second, admitted', [((cp.OPTIMAL, 1.0, ''), True),
                                              ((cp.OPTIMAL_INACCURATE, 1.0, ''), False),
                                              ((cp.SOLVER_ERROR, None, ''), False)])
def test_fallback_answer_admits_only_when_optimal(monkeypatch, second, admitted):
    """The second solver's answer is judged as the first's: only OPTIMAL for both admits."""
    fakes = {'CLARABEL': _Fake((cp.SOLVER_ERROR, None, 'boom (x.rs:1:2)')), 'SCS': _Fake(second)}
    monkeypatch.setattr(paper_sdp, '_problem', lambda params, solver, scaled=True: fakes[solver])
    sol = paper_sdp.solve_p1_p2(P, (500.0, 0.0), K)
    assert sol.solver == 'SCS' and sol.status == (second[0], second[0])
    assert sol.admitted is admitted
    assert sol.note.startswith('CLARABEL failed (P1: boom (x.rs:1:2); P2: boom (x.rs:1:2))')
    if second[0] == cp.SOLVER_ERROR:
        assert sol.note.endswith('answered by SCS (at most '
                                 f'{paper_sdp.FALLBACK_SCS_MAX_ITERS} iterations), which '
                                 'failed too (P1: solver_error; P2: solver_error)'), sol.note

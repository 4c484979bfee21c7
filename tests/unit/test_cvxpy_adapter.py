"""The cvxpy adapter of mode paper: fails loudly when the pinned cvxpy changes.

Version check (the private uses were written against PINNED_CVXPY, the version of
requirements.txt) and behaviour check (the adapter's fast path gives the statuses and
multipliers of cvxpy's public Problem.solve, for both solvers, on feasible, infeasible and
K != 0 problems). No module but the adapter touches cvxpy internals.
"""

from __future__ import annotations

import re
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from inv_certificate import _cvxpy_adapter, paper_sdp
from inv_core import PlantParams

P = PlantParams()
ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / 'ros_ws/src/inv_certificate/inv_certificate'


def test_installed_cvxpy_is_the_pinned_one():
    pinned = re.search(r'^cvxpy==(\S+)', (ROOT / 'requirements.txt').read_text(), re.M).group(1)
    assert _cvxpy_adapter.PINNED_CVXPY == pinned, (
        f'requirements.txt pins cvxpy {pinned} but the adapter was checked against '
        f'{_cvxpy_adapter.PINNED_CVXPY}: re-check inv_certificate/_cvxpy_adapter.py')
    assert cp.__version__ == _cvxpy_adapter.PINNED_CVXPY, (
        f'cvxpy {cp.__version__} installed, adapter pinned to {_cvxpy_adapter.PINNED_CVXPY}: '
        f'the paper fast path is disabled until the adapter is re-checked')
    assert _cvxpy_adapter.usable()


@pytest.mark.parametrize('solver', ['CLARABEL', 'SCS'])
def test_adapter_fast_path_equals_public_solve(solver):
    comp = paper_sdp._problem(P, solver)
    assert comp.fast, 'the adapter could not build the fast path on the pinned cvxpy'
    cases = [([500.0, 0.0], np.zeros((2, 2))), ([900.0, 100.0], np.zeros((2, 2))),
             ([3000.0, -611.0], np.array([[0.08, 0.06], [-0.02, 0.16]]))]
    seen = set()
    for x_ref, gain in cases:
        a = paper_sdp.solve_p1_p2(P, x_ref, gain, solver=solver)
        b = paper_sdp.solve_p1_p2(P, x_ref, gain, solver=solver, exact_path=True)
        assert a.status == b.status
        for la, lb in zip(a.multipliers, b.multipliers):
            assert (la is None) == (lb is None)
            if la is not None:
                assert la == pytest.approx(lb, rel=1e-6, abs=1e-9)
        seen.update(a.status)
    assert cp.OPTIMAL in seen or cp.OPTIMAL_INACCURATE in seen
    assert any(s.startswith('infeasible') for s in seen)


def test_no_other_module_uses_cvxpy_internals():
    private = ('reductions[-1]', 'solve_via_data', 'STATUS_MAP', 'var_offsets')
    for path in PKG.glob('*.py'):
        if path.name == '_cvxpy_adapter.py':
            continue
        code = re.sub(r'"""[\s\S]*?"""', '', path.read_text())
        code = '\n'.join(l.split('#')[0] for l in code.splitlines())
        for word in private:
            assert word not in code, f'{path.name} uses cvxpy internal {word}'

"""inv_certificate.certificate: reference cases, closed form, modes, errors, maps."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from inv_certificate.certificate import (MODES, Certificate, CertificateError, achievable_mask,
                                       certify, steady_state_voltage, worst_case_voltage)
from inv_certificate.domain import paper_domain
from inv_core import PlantParams

P = PlantParams()
K0 = np.zeros((2, 2))
K_FIXED = np.array([[0.08, 0.06], [-0.02, 0.16]])
# The reference cases ship with the repository (a copy of ../shared/reference/cases.json),
# so they always run; where the shared copy sits beside the clone, the two must agree.
CASES_PATH = Path(__file__).resolve().parents[1] / 'data' / 'reference_cases.json'
SHARED_CASES_PATH = Path(__file__).resolve().parents[2].parent / 'shared/reference/cases.json'
_REF = json.loads(CASES_PATH.read_text())


@pytest.mark.skipif(not SHARED_CASES_PATH.exists(), reason=f'no shared copy at {SHARED_CASES_PATH}')
def test_shipped_reference_cases_equal_the_shared_ones():
    assert json.loads(SHARED_CASES_PATH.read_text()) == _REF


def _ids(kind):
    return [f'{kind}-{i}' for i in range(len(_REF[kind]))]


@pytest.mark.parametrize('case', _REF['sampled'], ids=_ids('sampled'))
def test_reference_sampled_cases(case):
    params = PlantParams(**_REF['params'])
    c = certify(params, case['x_ref'], case['x0'], case['gain'], ts=case['ts'], mode=case['mode'])
    assert c.admitted is case['admitted']
    assert c.u_min_worst == pytest.approx(case['u_min_worst'], abs=1e-6)
    assert c.u_max_worst == pytest.approx(case['u_max_worst'], abs=1e-6)
    assert (c.witness is None) is case['admitted']


@pytest.mark.parametrize('case', _REF['steady'], ids=_ids('steady'))
def test_reference_steady_cases(case):
    params = PlantParams(**_REF['params'])
    c = certify(params, case['x_ref'], [0.0, 0.0], K0, mode='steady')
    assert c.admitted is case['admitted']
    assert c.u_min_worst == pytest.approx(case['u_min_worst'], abs=1e-6)
    assert c.u_max_worst == pytest.approx(case['u_max_worst'], abs=1e-6)


def test_reference_paper_domain_fraction():
    ref = _REF['paper_domain']
    x = paper_domain()
    assert x.shape == (ref['points'], 2)
    m = achievable_mask(P, x, [0.0, 0.0], K0, mode='steady')
    assert m.mean() == pytest.approx(ref['fraction_steady'], abs=1e-6)


def test_paper_point_900_100_is_not_achievable():
    c = certify(P, [900.0, 100.0], [0.0, 0.0], K0, mode='steady')
    assert not c.admitted
    assert c.witness.limit == 'upper' and c.witness.vg == pytest.approx(P.vg_max)
    assert c.witness.u == pytest.approx(115.9446, abs=1e-4)


def test_closed_form_against_dense_grid():
    rng = np.random.default_rng(7)
    w = np.column_stack([rng.uniform(-20000, 20000, 400), rng.uniform(-20000, 20000, 400)])
    w[:50] *= 0.01                                   # include small offsets (interior minimum)
    vg = np.linspace(P.vg_min, P.vg_max, 20001)
    d = vg ** 2
    u = np.hypot(w[:, None, 0] + d[None, :], w[:, None, 1]) / vg[None, :]
    u_lo, vg_lo, u_hi, vg_hi = worst_case_voltage(P, w)
    # the closed form is exact: never beaten by the grid, and the grid gets close
    assert np.all(u.max(axis=1) <= u_hi + 1e-9)
    assert np.all(u.min(axis=1) >= u_lo - 1e-9)
    np.testing.assert_allclose(u.max(axis=1), u_hi, atol=1e-9)
    np.testing.assert_allclose(u.min(axis=1), u_lo, atol=1e-5)
    np.testing.assert_allclose(np.hypot(w[:, 0] + vg_hi ** 2, w[:, 1]) / vg_hi, u_hi, rtol=1e-13)
    np.testing.assert_allclose(np.hypot(w[:, 0] + vg_lo ** 2, w[:, 1]) / vg_lo, u_lo, rtol=1e-13)


def test_zero_gain_sampled_equals_steady():
    rng = np.random.default_rng(3)
    for _ in range(40):
        x_ref = [rng.uniform(0, 8000), rng.uniform(-2500, 200)]
        x0 = [rng.uniform(-3000, 3000), rng.uniform(-3000, 3000)]
        a = certify(P, x_ref, x0, K0, mode='sampled')
        b = certify(P, x_ref, x0, K0, mode='steady')
        assert a.admitted is b.admitted
        assert a.u_min_worst == pytest.approx(b.u_min_worst, abs=1e-9)
        assert a.u_max_worst == pytest.approx(b.u_max_worst, abs=1e-9)
        assert a.tail_bound == 0.0


def test_paper_mode_agrees_with_steady_for_zero_gain():
    rng = np.random.default_rng(11)
    dom = paper_domain()
    ok = achievable_mask(P, dom, [0.0, 0.0], K0, mode='steady')
    pts = np.vstack([dom[ok][rng.choice(ok.sum(), 120, replace=False)],
                     np.column_stack([rng.uniform(0, 8000, 160), rng.uniform(-2500, 200, 160)])])
    lo, hi = steady_state_voltage(P, pts)
    margin = np.minimum(lo - P.u_min, P.u_max - hi)
    pts = pts[np.abs(margin) > 1e-3]
    assert len(pts) >= 200
    paper = achievable_mask(P, pts, [0.0, 0.0], K0, mode='paper')
    steady = achievable_mask(P, pts, [0.0, 0.0], K0, mode='steady')
    assert 50 < steady.sum() < len(pts) - 50
    np.testing.assert_array_equal(paper, steady)


@pytest.mark.parametrize('gain', [K_FIXED, [[0.001, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, -0.01]]])
@pytest.mark.parametrize('x_ref', [[500.0, 0.0], [3000.0, -611.0], [7000.0, -2460.0]])
def test_paper_p2_infeasible_for_nonzero_gain(gain, x_ref):
    c = certify(P, x_ref, [0.0, 0.0], gain, mode='paper')
    assert c.solver == 'CLARABEL'
    assert c.solver_status[1] == cp.INFEASIBLE
    assert c.multipliers[1] is None
    assert not c.admitted


def test_paper_zero_gain_optimal_and_scs_inaccurate_not_admitted():
    c = certify(P, [500.0, 0.0], [0.0, 0.0], K0, mode='paper')
    assert c.admitted and c.solver_status == (cp.OPTIMAL, cp.OPTIMAL)
    assert c.multipliers[1] >= 1.0                     # P2 forces lambda_2 >= 1
    # SCS (first order) on a small K != 0: inaccurate answers, reported and never admitted
    small = [[0.001, 0.0], [0.0, 0.0]]
    certs = [certify(P, x, [0.0, 0.0], small, mode='paper', solver='SCS')
             for x in ([500.0, 0.0], [3000.0, -611.0], [7000.0, -2460.0], [1750.0, -425.0])]
    assert all(c.solver == 'SCS' and not c.admitted for c in certs)
    inaccurate = [c for c in certs if cp.OPTIMAL_INACCURATE in c.solver_status]
    assert inaccurate and 'optimal_inaccurate' in inaccurate[0].reason
    # the matrices exactly as printed (no congruence scaling): SCS inaccurate even for K_FIXED
    from inv_certificate import paper_sdp
    raw = paper_sdp.solve_p1_p2(P, [500.0, 0.0], K_FIXED, solver='SCS', scaled=False)
    assert cp.OPTIMAL_INACCURATE in raw.status and not raw.admitted


def test_paper_fast_path_matches_problem_solve():
    from inv_certificate import paper_sdp
    for solver in ('CLARABEL', 'SCS'):
        for x_ref, gain in [([500.0, 0.0], K0), ([900.0, 100.0], K0), ([500.0, 0.0], K_FIXED)]:
            a = paper_sdp.solve_p1_p2(P, x_ref, gain, solver=solver)
            b = paper_sdp.solve_p1_p2(P, x_ref, gain, solver=solver, exact_path=True)
            assert a.status == b.status
            for la, lb in zip(a.multipliers, b.multipliers):
                assert (la is None) == (lb is None)
                if la is not None:
                    assert la == pytest.approx(lb, rel=1e-6, abs=1e-9)


def test_sampled_transient_rejection_has_witness_and_reason():
    c = certify(P, [3000.0, -611.0], [0.0, 0.0], K_FIXED)
    assert not c.admitted
    w = c.witness
    assert w.limit == 'upper' and w.u > P.u_max and w.step >= 0
    assert w.time == pytest.approx(w.step * 1e-3)
    assert w.u == pytest.approx(c.u_max_worst, abs=1e-9)
    assert f'step {w.step}' in c.reason and 'upper limit' in c.reason
    assert c.margin_upper == pytest.approx(P.u_max - c.u_max_worst)
    assert c.margin_lower == pytest.approx(c.u_min_worst - P.u_min)


def test_certificate_fields_and_to_dict_roundtrip():
    for mode in MODES:
        c = certify(P, [3000.0, -611.0], [0.0, 0.0], K_FIXED, mode=mode)
        assert isinstance(c, Certificate) and c.mode == mode
        d = c.to_dict()
        again = json.loads(json.dumps(d))
        assert again == d
        assert d['params'] == P.as_dict()
        assert d['gain'] == K_FIXED.tolist()
        assert d['binding']['limit'] in ('lower', 'upper')
        assert c.compute_time_s > 0.0
        with pytest.raises(AttributeError):
            c.admitted = True


def test_mask_matches_certify_per_setpoint():
    rng = np.random.default_rng(5)
    dom = paper_domain()
    pts = dom[rng.choice(len(dom), 300, replace=False)]
    pts = np.vstack([pts, dom[achievable_mask(P, dom, [0, 0], K0, mode='steady')][:200]])
    for mode in ('steady', 'sampled', 'continuous'):
        m = achievable_mask(P, pts, [0.0, 0.0], K_FIXED, mode=mode)
        loop = np.array([certify(P, x, [0.0, 0.0], K_FIXED, mode=mode).admitted for x in pts])
        np.testing.assert_array_equal(m, loop)
        assert 0 < m.sum() < len(pts)


def test_mask_with_per_setpoint_initial_states():
    x_refs = np.array([[3000.0, -611.0], [3000.0, -611.0]])
    x0 = np.array([[0.0, 0.0], [2940.0, -598.78]])
    np.testing.assert_array_equal(achievable_mask(P, x_refs, x0, K_FIXED), [False, True])
    assert achievable_mask(P, np.zeros((0, 2)), [0, 0], K_FIXED).shape == (0,)


def test_modes_are_ordered_by_strength():
    dom = paper_domain()
    steady = achievable_mask(P, dom, [0.0, 0.0], K_FIXED, mode='steady')
    sampled = achievable_mask(P, dom, [0.0, 0.0], K_FIXED, mode='sampled')
    cont = achievable_mask(P, dom, [0.0, 0.0], K_FIXED, mode='continuous')
    assert np.all(sampled <= steady) and np.all(cont <= steady)
    assert sampled.sum() < steady.sum()


def test_domain_shape_and_power_factor():
    x = paper_domain()
    assert x.shape == (9755, 2)
    pf = x[:, 0] / np.hypot(x[:, 0], x[:, 1])
    assert np.all(pf >= 0.95) and x[:, 0].min() >= 0 and x[:, 1].max() <= 200


_BAD = [
    dict(x_ref=[np.nan, 0.0]), dict(x_ref=[1.0, 2.0, 3.0]), dict(x0=[np.inf, 0.0]),
    dict(x0='ab'), dict(gain=np.zeros((3, 3))), dict(gain=[[np.nan, 0], [0, 0]]),
    dict(mode='robust'), dict(ts=0.0), dict(ts=-1e-3), dict(ts=float('nan')), dict(ts='x'),
    dict(params={'r': 0.12}), dict(solver='MOSEK', mode='paper'), dict(solver='SCS'),
]


@pytest.mark.parametrize('bad', _BAD, ids=[','.join(b) for b in _BAD])
def test_certificate_error_on_bad_input(bad):
    args = dict(params=P, x_ref=[500.0, 0.0], x0=[0.0, 0.0], gain=K_FIXED, ts=1e-3,
                mode='sampled', solver=None)
    args.update(bad)
    with pytest.raises(CertificateError):
        certify(args.pop('params'), args.pop('x_ref'), args.pop('x0'), args.pop('gain'), **args)


@pytest.mark.parametrize('mode, words', [('sampled', 'spectral radius'), ('steady', 'spectral radius'),
                                         ('continuous', 'real part'), ('paper', 'real part')])
def test_certificate_error_on_unstable_gain(mode, words):
    k_paper = -K_FIXED                                  # the paper's printed sign
    with pytest.raises(CertificateError, match=words):
        certify(P, [500.0, 0.0], [0.0, 0.0], k_paper, mode=mode)
    with pytest.raises(CertificateError, match=words):
        achievable_mask(P, np.array([[500.0, 0.0]]), [0.0, 0.0], k_paper, mode=mode)


def test_certificate_error_is_value_error_and_mask_shapes():
    assert issubclass(CertificateError, ValueError)
    with pytest.raises(CertificateError):
        achievable_mask(P, np.zeros((4, 3)), [0, 0], K0)
    with pytest.raises(CertificateError):
        achievable_mask(P, np.zeros((4, 2)), np.zeros((3, 2)), K0)
    with pytest.raises(CertificateError):
        achievable_mask(P, [[np.nan, 0.0]], [0, 0], K0)


def test_reason_states_binding_when_admitted():
    c = certify(P, [500.0, 0.0], [0.0, 0.0], K_FIXED)
    assert c.admitted and c.witness is None
    assert c.reason.startswith('admitted')
    assert c.binding.limit == 'upper' and c.binding.step is not None
    assert math.isfinite(c.tail_bound) and c.horizon_steps > 0

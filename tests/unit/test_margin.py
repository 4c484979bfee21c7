"""Issue 20 item 6: the walk's numerical error bound, the decision margin that covers it, and
the margin recorded in each certificate (message field, conversions, re-certification of
recorded decisions with the margin they were decided with; older ones: 1e-9 V).

The bound's constants are checked against an independent recomputation in 60-digit decimal
arithmetic: the exponential of the model's block matrix by its Taylor series, the exact
powers of the closed-loop matrix, and the worst case over V_G of every walked step from the
exact recursion. The walk's voltages must lie within the stated bound of those.
"""

from __future__ import annotations

import math
from decimal import Decimal as D
from decimal import localcontext
from types import SimpleNamespace

import numpy as np
import pytest

from inv_certificate import EPS, LEGACY_EPS, CertificateError, certify, plan_certificate
from inv_certificate import _walk, _walk_error
from inv_core import PlantParams, discretise, state_matrices
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

P = PlantParams()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
U = 2.0 ** -53
GAINS = [K0, np.eye(2) * 0.05, np.array([[0.08, 0.06], [-0.02, 0.16]]), np.eye(2)]


def _dm(a):
    return [[D(float(x)) for x in row] for row in np.atleast_2d(a)]


def _mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))]
            for i in range(len(a))]


def _sub(a, b):
    return [[a[i][j] - b[i][j] for j in range(len(a[0]))] for i in range(len(a))]


def _f(a):
    return np.array([[float(x) for x in r] for r in a])


def _exact_loop(k, ts=DEFAULT_TS):
    """(phi, gamma B, M) of the model's exact discretisation, 60 digits (Taylor series of
    the block exponential; ||A ts|| < 0.4, 60 terms leave < 1e-80)."""
    a, b, _ = state_matrices(P)
    blk = [[D(0)] * 4 for _ in range(4)]
    for i in range(2):
        for j in range(2):
            blk[i][j] = D(float(a[i, j])) * D(ts)
        blk[i][i + 2] = D(ts)
    term = [[D(int(i == j)) for j in range(4)] for i in range(4)]
    ex = [r[:] for r in term]
    for n in range(1, 60):
        term = [[x / n for x in r] for r in _mul(term, blk)]
        ex = [[ex[i][j] + term[i][j] for j in range(4)] for i in range(4)]
    phi = [r[:2] for r in ex[:2]]
    gb = _mul([r[2:] for r in ex[:2]], _dm(b))
    return phi, gb, _sub(phi, _mul(gb, _dm(k)))


@pytest.mark.parametrize('k', GAINS, ids=['K0', 'diag0.05', 'paper-negated', 'eye'])
def test_the_bound_is_below_the_margin(k):
    ld = _walk.loop_data(P, k, 'sampled', DEFAULT_TS)
    eb = _walk_error.error_bound(ld)
    assert 0.0 < eb.bound <= EPS
    assert eb.beta0 > 0.0 and eb.beta1 >= 0.0 and eb.e_star > 0.0


#: A stabilising gain near the stability limit (spectral radius 0.994) whose bound is 2e-5 V.
NEAR_MARGINAL = np.array([[1.191577271390824, 0.6681510275884744],
                          [0.24822638419435844, -0.7660616997767863]])


def test_a_loop_whose_bound_exceeds_the_margin_is_refused():
    ld = _walk.loop_data(P, NEAR_MARGINAL, 'sampled', DEFAULT_TS)
    assert ld.stable and 0.99 < ld.spectral_radius < 1.0
    assert _walk_error.error_bound(ld).bound > EPS
    with pytest.raises(CertificateError, match='numerical error bound'):
        certify(P, (1000.0, -100.0), (0.0, 0.0), NEAR_MARGINAL)
    with pytest.raises(CertificateError, match='numerical error bound'):
        plan_certificate(P, ((0, (1000.0, -100.0)),), (0.0, 0.0), NEAR_MARGINAL)


def test_the_shipped_gains_bound_exceeds_the_old_margin():
    # why the margin changed: the old 1e-9 V did not cover the bound for the shipped gain
    eb = _walk_error.error_bound(_walk.loop_data(P, K0, 'sampled', DEFAULT_TS))
    assert LEGACY_EPS < eb.bound < 1e-2 * EPS


@pytest.mark.parametrize('ts', [1e-3, 1e-2])
def test_the_closed_loop_matrix_within_delta_m(ts):
    # 10 ms: ||A ts||_1 = 3.4, expm squares twice
    with localcontext() as ctx:
        ctx.prec = 60
        _, _, m_x = _exact_loop(K0, ts)
        ld = _walk.loop_data(P, K0, 'sampled', ts)
        assert np.linalg.norm(_f(_sub(_dm(ld.step), m_x)), 2) <= _walk_error.error_bound(ld).delta_m


@pytest.mark.parametrize('k', GAINS[:2], ids=['K0', 'diag0.05'])
def test_discretisation_and_powers_within_the_constants(k):
    with localcontext() as ctx:
        ctx.prec = 60
        phi_x, gb_x, m_x = _exact_loop(k)
        disc = discretise(P, DEFAULT_TS)
        ld = _walk.loop_data(P, k, 'sampled', DEFAULT_TS)
        eb = _walk_error.error_bound(ld)
        assert np.linalg.norm(_f(_sub(_dm(disc.phi), phi_x)), 2) <= 2 ** 7 * U * np.linalg.norm(disc.phi, 2)
        assert np.linalg.norm(_f(_sub(_dm(ld.step), m_x)), 2) <= eb.delta_m
        r, rinv = ld.r, np.linalg.inv(ld.r)
        kappa = np.linalg.cond(r)
        g = np.linalg.norm(r @ ld.step @ rinv, 2)
        cur = [[D(1), D(0)], [D(0), D(1)]]
        mh = _dm(ld.step)
        for j in range(200):
            tab = np.array([[ld.pw[0][j], ld.pw[1][j]], [ld.pw[2][j], ld.pw[3][j]]])
            f_j = _f(_sub(_dm(tab), cur))              # stored power vs exact power of M_hat
            assert np.linalg.norm(r @ f_j @ rinv, 2) <= 2 ** 8 * U * kappa ** 3 * g ** j
            cur = _mul(cur, mh)


def _exact_extremes(k, x_ref, x0, steps):
    """Max and min over steps 0..steps-1 and the steady state of the worst case over V_G,
    exact recursion e_{k+1} = M e_k with the exact M, 60 digits."""
    _, _, m_x = _exact_loop(k)
    a, _, _ = state_matrices(P)
    ff = [[-(D(P.l) / D(1.5)) * D(float(a[i, j])) for j in range(2)] for i in range(2)]
    v = [D(float(x_ref[0])), D(float(x_ref[1]))]
    w_inf = [ff[0][0] * v[0] + ff[0][1] * v[1], ff[1][0] * v[0] + ff[1][1] * v[1]]
    kx = _dm(k)
    d_lo, d_hi = D(P.vg_min) ** 2, D(P.vg_max) ** 2

    def u_hi_lo(w1, w2):
        n2 = w1 * w1 + w2 * w2
        hi = max((d + 2 * w1 + n2 / d).sqrt() for d in (d_lo, d_hi))
        ds = min(max(n2.sqrt(), d_lo), d_hi)
        return hi, (ds + 2 * w1 + n2 / ds).sqrt()

    s_hi, s_lo = u_hi_lo(*w_inf)
    e = [D(float(x0[0])) - v[0], D(float(x0[1])) - v[1]]
    hi, lo = s_hi, s_lo
    for _ in range(steps):
        w1 = w_inf[0] - (kx[0][0] * e[0] + kx[0][1] * e[1])
        w2 = w_inf[1] - (kx[1][0] * e[0] + kx[1][1] * e[1])
        h, lw = u_hi_lo(w1, w2)
        hi, lo = max(hi, h), min(lo, lw)
        e = [m_x[0][0] * e[0] + m_x[0][1] * e[1], m_x[1][0] * e[0] + m_x[1][1] * e[1]]
    return float(hi), float(lo)


@pytest.mark.parametrize('x_ref, x0', [
    ((1000.0, -100.0), (0.0, 0.0)), ((8000.0, -3000.0), (0.0, 0.0)),
    ((3000.0, -2000.0), (3000.0, -2000.0)), ((0.0, 0.0), (3000.0, -2000.0)),
    ((2000.0, 100.0), (6000.0, -1500.0)), ((5000.0, -1500.0), (-4e5, 1.3e5)),
])
def test_walk_voltages_within_the_bound_of_the_exact_recomputation(x_ref, x0):
    with localcontext() as ctx:
        ctx.prec = 60
        c = certify(P, x_ref, x0, K0)
        ld = _walk.loop_data(P, K0, 'sampled', DEFAULT_TS)
        eb = _walk_error.error_bound(ld)
        e0p = float(np.linalg.norm(ld.r @ (np.array(x0) - np.array(x_ref))))
        tol = eb.beta0 + eb.beta1 * e0p
        hi, lo = _exact_extremes(K0, x_ref, x0, c.horizon_steps)
        assert abs(c.u_max_worst - hi) <= tol, (c.u_max_worst - hi, tol)
        assert abs(c.u_min_worst - lo) <= tol, (c.u_min_worst - lo, tol)
        assert tol <= EPS or e0p > eb.e_star


# --------------------------------------------------------------------------- the margin

def _window_point():
    """A setpoint whose worst-case margin lies in (1e-9, 1e-6) V: bisection on P (Q fixed)
    between an admitted and a rejected setpoint under the old margin."""
    a, b = 1000.0, 2000.0
    q = -100.0
    assert certify(P, (a, q), (0.0, 0.0), K0, margin=LEGACY_EPS).admitted
    assert not certify(P, (b, q), (0.0, 0.0), K0, margin=LEGACY_EPS).admitted
    for _ in range(80):
        mid = 0.5 * (a + b)
        if certify(P, (mid, q), (0.0, 0.0), K0, margin=LEGACY_EPS).admitted:
            a = mid
        else:
            b = mid
    c = certify(P, (a, q), (0.0, 0.0), K0, margin=LEGACY_EPS)
    m = min(c.margin_lower, c.margin_upper)
    assert LEGACY_EPS <= m < EPS
    return (a, q), c


def test_the_default_margin_rejects_inside_the_window_and_records_it():
    x_ref, old = _window_point()
    assert old.admitted and old.margin == LEGACY_EPS
    new = certify(P, x_ref, (0.0, 0.0), K0)
    assert not new.admitted and new.margin == EPS
    assert new.witness is None and 'no margin' in new.reason
    assert f'{EPS:g} V' in new.reason
    # the same worst case either way: only the rule moved
    assert new.u_max_worst == old.u_max_worst and new.u_min_worst == old.u_min_worst


def test_plans_and_holds_use_the_margin():
    x_ref, _ = _window_point()
    segs = ((0, x_ref),)
    old = plan_certificate(P, segs, (0.0, 0.0), K0, margin=LEGACY_EPS)
    new = plan_certificate(P, segs, (0.0, 0.0), K0)
    assert new.margin == EPS and old.margin == LEGACY_EPS
    assert all(h.margin == EPS for h in new.holds)
    assert old.verified and not new.admitted and not new.verified
    assert old.holds[0].admitted and not new.holds[0].admitted


@pytest.mark.parametrize('bad', [0.0, -1e-6, 2.0, math.nan, 'x', None, 10 ** 400, 1j])
def test_bad_margins_refused(bad):
    if bad is None:
        assert certify(P, (1000.0, -100.0), (0.0, 0.0), K0, margin=bad).margin == EPS
        return
    with pytest.raises(CertificateError, match='margin'):
        certify(P, (1000.0, -100.0), (0.0, 0.0), K0, margin=bad)


def test_the_margin_in_the_message_and_from_older_messages():
    from inv_interfaces.msg import Certificate as CertificateMsg
    from inv_ros.conversions import certificate_from_msg, certificate_to_msg
    c = certify(P, (1000.0, -100.0), (0.0, 0.0), K0)
    msg = certificate_to_msg(c, CertificateMsg(), cert_id='c1')
    assert msg.margin == EPS
    assert certificate_from_msg(msg).margin == EPS
    old = SimpleNamespace(**{f: getattr(msg, f) for f in msg.get_fields_and_field_types()
                             if f != 'margin'})
    assert certificate_from_msg(old).margin == LEGACY_EPS     # recorded before the field
    msg.margin = 0.0                                            # an unfilled field: the same
    assert certificate_from_msg(msg).margin == LEGACY_EPS
    msg.margin = -1.0
    with pytest.raises(ValueError, match='margin'):
        certificate_from_msg(msg)


def _decision(cert, seq=1):
    return dict(seq=seq, p=cert.x_ref[0], q=cert.x_ref[1], certificate=cert,
                admitted=cert.admitted, scheduled=False, refused=False, cert_id=f'c{seq}')


def test_recertify_uses_the_margin_a_decision_was_made_with():
    from inv_bag.recertify import recertify
    from inv_certificate.envelope import assumptions_of
    _, old = _window_point()
    assert assumptions_of(old) == {'margin': LEGACY_EPS}
    rep = recertify([_decision(old)])
    assert rep.ok, rep.lines()
    # the same recorded admission claimed under today's margin does not re-certify
    claimed = type(old)(**{**old.__dict__, 'margin': EPS})
    rep = recertify([_decision(claimed)])
    assert not rep.ok and 'decision differs' in ' '.join(rep.lines())

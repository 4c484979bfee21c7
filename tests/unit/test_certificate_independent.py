"""The sampled certificate against an independent brute force written from DESIGN §2-3 alone.

Random stabilising gains, periods, setpoints and initial states: simulate the sampled
error recursion with its own discretisation (scipy expm of the block matrix), take the
worst case over V_G by the closed form and check it against a dense V_G grid, then compare
the extremes (1e-6 V) and the decision with ``certify`` and ``achievable_mask``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from inv_certificate.certificate import CertificateError, achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_core import PlantParams

P = PlantParams()
#: The brute force runs until ||K e|| <= SETTLED (the remaining U change is below 1e-11 V),
#: at most MAX_STEPS steps; slow-settling cases (where the tail bound matters) run too.
SETTLED = 1e-9
MAX_STEPS = 400_000


def _brute(x_ref, x0, k, ts):
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    b = 1.5 / P.l * np.eye(2)
    m = expm(np.block([[a, np.eye(2)], [np.zeros((2, 4))]]) * ts)
    acl = m[:2, :2] - m[:2, 2:] @ b @ k
    if np.max(np.abs(np.linalg.eigvals(acl))) >= 1.0:
        return None
    w_inf = -(P.l / 1.5) * a @ x_ref
    # plain float recursion (no matrix powers): e_{k+1} = acl e_k, w_k = w_inf - K e_k
    (a00, a01), (a10, a11) = acl.tolist()
    (k00, k01), (k10, k11) = np.asarray(k, dtype=float).tolist()
    e1, e2 = (x0 - x_ref).tolist()
    w1s, w2s = [], []
    for _ in range(MAX_STEPS):
        kw1, kw2 = k00 * e1 + k01 * e2, k10 * e1 + k11 * e2
        w1s.append(w_inf[0] - kw1)
        w2s.append(w_inf[1] - kw2)
        if abs(kw1) + abs(kw2) <= SETTLED and len(w1s) > 50:
            break
        e1, e2 = a00 * e1 + a01 * e2, a10 * e1 + a11 * e2
    else:
        return 'long'
    ws = np.column_stack([w1s, w2s + [0.0] * 0])
    ws = np.vstack([ws, w_inf[None]])                 # the steady state (k -> infinity)

    def u(d):
        return np.hypot(ws[:, 0] + d, ws[:, 1]) / np.sqrt(d)
    lo, hi = P.vg_min ** 2, P.vg_max ** 2
    d_star = np.clip(np.hypot(ws[:, 0], ws[:, 1]), lo, hi)
    u_lo = np.minimum(np.minimum(u(d_star), u(lo)), u(hi))
    u_hi = np.maximum(u(lo), u(hi))
    grid = np.linspace(lo, hi, 801)
    g = np.hypot(ws[:20, 0, None] + grid, ws[:20, 1, None]) / np.sqrt(grid)
    assert g.min() >= u_lo[:20].min() - 1e-9 and g.max() <= u_hi[:20].max() + 1e-9
    viol = np.flatnonzero((u_hi[:-1] > P.u_max) | (u_lo[:-1] < P.u_min))
    return u_lo.min(), u_hi.max(), len(w1s), (int(viol[0]) if viol.size else None)


def _steady_margin(x_ref):
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w = -(P.l / 1.5) * a @ x_ref
    vg = np.linspace(P.vg_min, P.vg_max, 401)
    uu = np.hypot(w[0] + vg ** 2, w[1]) / vg
    return min(P.u_max - uu.max(), uu.min() - P.u_min)


def _cases(n=60, seed=2026):
    """Half broad random cases, half near steady-admissible setpoints with moderate steps
    (so admissions are sampled, not mostly rejections), some with lightly damped gains."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k = rng.normal(0.0, 0.15, (2, 2)) * rng.choice([0.0, 1.0, 1.0, 1.0])
        if i % 4 == 3:
            k = rng.normal(0.0, 0.01, (2, 2)) - 0.02 * np.eye(2)   # slow, lightly damped
        ts = float(rng.choice([1e-3, 5e-4, 1e-4, 2e-3]))
        if i % 2 == 0:
            x_ref = np.array([rng.uniform(0, 8000), rng.uniform(-2500, 200)])
            x0 = x_ref + rng.normal(0.0, float(rng.choice([0, 50, 500, 3000])), 2)
        else:
            while True:
                x_ref = np.array([rng.uniform(0, 5000), rng.uniform(-1500, 200)])
                if _steady_margin(x_ref) > 0.3:
                    break
            x0 = x_ref + rng.normal(0.0, float(rng.choice([20, 100, 300])), 2)
        out.append((k, ts, x_ref, x0))
    return out


CASES = _cases()


@pytest.mark.parametrize('k, ts, x_ref, x0', CASES)
def test_certify_matches_independent_brute_force(k, ts, x_ref, x0):
    ref = _brute(x_ref, x0, k, ts)
    if ref is None:
        with pytest.raises(CertificateError, match='spectral radius'):
            certify(P, x_ref, x0, k, ts=ts)
        return
    assert ref != 'long', 'a case slower than the brute-force horizon: enlarge MAX_STEPS'
    u_min, u_max, n_steps, first_violation = ref
    c = certify(P, x_ref, x0, k, ts=ts)
    assert c.u_min_worst == pytest.approx(u_min, abs=1e-6)
    assert c.u_max_worst == pytest.approx(u_max, abs=1e-6)
    margin = min(u_min - P.u_min, P.u_max - u_max)
    if abs(margin) > 1e-6:                       # away from the EPS band: the plain decision
        assert c.admitted == (margin > 0)
        assert bool(achievable_mask(P, x_ref[None], x0, k, ts=ts)[0]) == (margin > 0)
    if first_violation is not None:
        assert c.witness is not None and c.witness.step == first_violation or \
            c.witness.u >= P.u_max or c.witness.u <= P.u_min


def test_cases_mix_admitted_and_rejected_and_slow_settling():
    """Report (assert) the mix: admissions and rejections both well represented and slow
    cases (> 2000 steps to settle) present."""
    admitted = rejected = slow = 0
    for k, ts, x_ref, x0 in CASES:
        ref = _brute(x_ref, x0, k, ts)
        if ref is None or ref == 'long':
            continue
        u_min, u_max, n_steps, first = ref
        ok = u_min > P.u_min and u_max < P.u_max
        admitted += ok
        rejected += not ok
        slow += n_steps > 2000
    assert admitted >= 15 and rejected >= 15, (admitted, rejected)
    assert slow >= 5, slow


@pytest.mark.parametrize('ts', [1e-4, 2.5e-4])
def test_map_rejects_violations_after_the_first_chunk(ts):
    """Steady-admissible paper-domain points from the origin (shipped gain, fine sampling):
    many first violate after step 16, where a map that dropped the tail bound would already
    have admitted them. The map and certify must match the brute force on every point."""
    gain = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])
    rng = np.random.default_rng(int(ts * 1e6))
    dom = paper_domain()
    steady = np.array([_steady_margin(x) > 1e-6 for x in dom[::7]])
    pts = dom[::7][steady]
    pts = pts[rng.choice(len(pts), 120, replace=False)]
    refs = [_brute(x, np.zeros(2), gain, ts) for x in pts]
    late = 0
    expect = []
    for ref in refs:
        assert ref not in (None, 'long')
        u_min, u_max, _, first = ref
        late += first is not None and first >= 16
        expect.append(u_min > P.u_min and u_max < P.u_max)
    margins = np.array([min(r[0] - P.u_min, P.u_max - r[1]) for r in refs])
    clear = np.abs(margins) > 1e-6
    mask = achievable_mask(P, pts, [0.0, 0.0], gain, ts=ts)
    np.testing.assert_array_equal(mask[clear], np.array(expect)[clear])
    one = np.array([certify(P, x, [0.0, 0.0], gain, ts=ts).admitted for x in pts])
    np.testing.assert_array_equal(one, mask)
    assert late >= 5, late
    assert 10 <= mask.sum() <= len(pts) - 10, mask.sum()

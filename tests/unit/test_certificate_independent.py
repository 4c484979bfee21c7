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
from inv_core import PlantParams

P = PlantParams()
N_STEPS = 6000


def _brute(x_ref, x0, k, ts):
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    b = 1.5 / P.l * np.eye(2)
    m = expm(np.block([[a, np.eye(2)], [np.zeros((2, 4))]]) * ts)
    acl = m[:2, :2] - m[:2, 2:] @ b @ k
    if np.max(np.abs(np.linalg.eigvals(acl))) >= 1.0:
        return None
    w_inf = -(P.l / 1.5) * a @ x_ref
    e = x0 - x_ref
    ws = np.empty((N_STEPS, 2))
    for i in range(N_STEPS):
        ws[i] = w_inf - k @ e
        e = acl @ e
    if np.linalg.norm(k @ e) > 1e-9:       # not settled within the horizon: skip the case
        return 'long'

    def u(d):
        return np.hypot(ws[:, 0] + d, ws[:, 1]) / np.sqrt(d)
    lo, hi = P.vg_min ** 2, P.vg_max ** 2
    d_star = np.clip(np.hypot(ws[:, 0], ws[:, 1]), lo, hi)
    u_min = min(u(d_star).min(), u(lo).min(), u(hi).min())
    u_max = max(u(lo).max(), u(hi).max())
    grid = np.linspace(lo, hi, 801)
    g = np.hypot(ws[:20, 0, None] + grid, ws[:20, 1, None]) / np.sqrt(grid)
    assert g.min() >= u_min - 1e-9 and g.max() <= u_max + 1e-9
    return u_min, u_max


def _cases(n=60, seed=2026):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        k = rng.normal(0.0, 0.15, (2, 2)) * rng.choice([0.0, 1.0, 1.0, 1.0])
        ts = float(rng.choice([1e-3, 5e-4, 1e-4, 2e-3]))
        x_ref = np.array([rng.uniform(0, 8000), rng.uniform(-2500, 200)])
        x0 = x_ref + rng.normal(0.0, float(rng.choice([0, 50, 500, 3000])), 2)
        out.append((k, ts, x_ref, x0))
    return out


@pytest.mark.parametrize('k, ts, x_ref, x0', _cases())
def test_certify_matches_independent_brute_force(k, ts, x_ref, x0):
    ref = _brute(x_ref, x0, k, ts)
    if ref is None:
        with pytest.raises(CertificateError, match='spectral radius'):
            certify(P, x_ref, x0, k, ts=ts)
        return
    if ref == 'long':
        pytest.skip('slower than the brute-force horizon')
    u_min, u_max = ref
    c = certify(P, x_ref, x0, k, ts=ts)
    assert c.u_min_worst == pytest.approx(u_min, abs=1e-6)
    assert c.u_max_worst == pytest.approx(u_max, abs=1e-6)
    admitted = u_min >= P.u_min and u_max <= P.u_max
    assert c.admitted == admitted
    assert bool(achievable_mask(P, x_ref[None], x0, k, ts=ts)[0]) == admitted

"""inv_certificate.uncertainty: the box, the closed forms against expm, the enclosure, the delay.

References are independent (``tests/robust_reference.py``: expm of a block matrix built from
(R, L, omega), a plain loop for the delayed command).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate.uncertainty import (PlantUncertainty, cell_enclosure, delayed_matrices,
                                         discrete_closed_form, rotation_scaling)
from inv_core import PlantParams

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import delayed_reference, discretised  # noqa: E402

P = PlantParams()
TS = 1e-3
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])


@pytest.mark.parametrize('kw, match', [
    (dict(r=(0.1,), l=(0.004, 0.004)), 'pair'),
    (dict(r=0.1, l=(0.004, 0.004)), 'pair'),
    (dict(r='ab', l=(0.004, 0.004)), 'pair'),
    (dict(r=(0.2, 0.1), l=(0.004, 0.004)), 'must not exceed'),
    (dict(r=(0.0, 0.1), l=(0.004, 0.004)), 'positive'),
    (dict(r=(0.1, float('inf')), l=(0.004, 0.004)), 'finite'),
    (dict(r=(0.1, float('nan')), l=(0.004, 0.004)), 'finite'),
    (dict(r=(0.1, 0.2), l=(0.004, -0.004)), 'positive'),
    (dict(r=(0.1, 0.2), l=(0.004, True)), 'numbers'),
    (dict(r=(0.1, 0.2), l=(0.004, 0.005), omega=(320.0, 310.0)), 'omega'),
])
def test_invalid_boxes_are_refused_with_the_field_named(kw, match):
    with pytest.raises(ValueError, match=match):
        PlantUncertainty(**kw)


def test_box_helpers():
    u = PlantUncertainty.relative(P, r=0.3, l=0.1)
    assert u.r == pytest.approx((0.084, 0.156)) and u.l == pytest.approx((0.0036, 0.0044))
    assert u.corners(P).shape == (4, 3)
    cells = u.cells(P, 3, 5)
    assert cells.shape == (15, 3, 2)
    # the cells cover the box: union of R and L intervals, shared faces identical floats
    assert cells[:, 0, 0].min() == u.r[0] and cells[:, 0, 1].max() == u.r[1]
    assert cells[:, 1, 0].min() == u.l[0] and cells[:, 1, 1].max() == u.l[1]
    r_edges = np.unique(cells[:, 0, :])
    assert r_edges.size == 4
    deg = PlantUncertainty(r=(P.r, P.r), l=(P.l, P.l))
    assert deg.is_degenerate(P) and deg.cells(P, 4, 4).shape == (1, 3, 2)
    assert not u.is_degenerate(P) and u.contains(0.1, 0.004, P.omega, P)
    with pytest.raises(ValueError, match='n_r'):
        u.cells(P, 0, 2)


def _as_complex(m):
    return m[..., 0, 0] + 1j * m[..., 1, 0]


def test_closed_forms_match_expm_over_random_plants():
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, l = rng.uniform(0.01, 1.0), rng.uniform(1e-3, 2e-2)
        om, ts = rng.uniform(250.0, 380.0), rng.choice([1e-4, 5e-4, 1e-3, 2e-3])
        phi, gb = discrete_closed_form(r, l, ts, om)
        phi_ref, gb_ref, ge_ref = discretised(r, l, om, ts)
        np.testing.assert_allclose(rotation_scaling(phi), phi_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(rotation_scaling(gb), gb_ref, rtol=1e-11, atol=1e-16)
        # B^-1 E = -e1 for every L: Gamma E = -(Gamma B) e1
        np.testing.assert_allclose(ge_ref, -gb_ref[:, 0], rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize('rel_r, rel_l, rel_w, n', [
    (0.3, 0.1, None, (1, 1, 1)), (0.3, 0.1, None, (4, 4, 1)), (0.5, 0.3, 0.02, (2, 3, 2)),
    (0.0, 0.1, None, (1, 5, 1)), (0.3, 0.0, None, (5, 1, 1)), (0.0, 0.0, 0.05, (1, 1, 3)),
])
def test_enclosure_contains_every_sampled_plant(rel_r, rel_l, rel_w, n):
    rng = np.random.default_rng(2)
    u = PlantUncertainty.relative(P, r=rel_r, l=rel_l, omega=rel_w)
    cells = u.cells(P, *n)
    enc = cell_enclosure(cells, TS)
    worst = 0.0
    for c in range(cells.shape[0]):
        lo, hi = cells[c, :, 0], cells[c, :, 1]
        corners = np.array([[a, b, w] for a in cells[c, 0] for b in cells[c, 1]
                            for w in cells[c, 2]])
        pts = np.vstack([corners, lo + (hi - lo) * rng.random((30, 3))])
        for r, l, om in pts:
            phi_ref, gb_ref, _ = discretised(r, l, om, TS)
            dphi = abs(_as_complex(phi_ref) - enc.phi[c])
            dgb = abs(_as_complex(gb_ref) - enc.gamma_b[c])
            # expm's own rounding is ~1e-16: compared with a margin that small
            assert dphi <= enc.rho_phi[c] + 1e-15
            assert dgb <= enc.rho_gb[c] + 1e-15 * abs(enc.gamma_b[c])
            worst = max(worst, dphi / enc.rho_phi[c])
    if rel_r or rel_l or rel_w:
        assert worst > 0.3          # the radius is not absurdly loose either


def test_enclosure_of_a_single_plant_is_rounding_only():
    u = PlantUncertainty(r=(P.r, P.r), l=(P.l, P.l))
    enc = cell_enclosure(u.cells(P, 3, 3), TS)
    assert enc.rho_phi[0] < 1e-13 and enc.rho_gb[0] < 1e-13 * abs(enc.gamma_b[0])
    phi_ref, gb_ref, _ = discretised(P.r, P.l, P.omega, TS)
    assert abs(_as_complex(phi_ref) - enc.phi[0]) <= enc.rho_phi[0] + 1e-16


def test_delayed_matrices_match_a_plain_delayed_loop():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, l = P.r * rng.uniform(0.7, 1.3), P.l * rng.uniform(0.9, 1.1)
        k = SHIPPED + rng.normal(0, 0.02, (2, 2))
        x_ref = np.array([rng.uniform(0, 8000), rng.uniform(-2500, 200)])
        w0 = -(P.l / 1.5) * np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]]) @ x_ref
        x0 = rng.uniform(-1000, 1000, 2)
        u_prev = np.array([12000.0, 300.0])
        vg = rng.uniform(P.vg_min, P.vg_max, 60)
        xs, applied = delayed_reference(r, l, P.omega, TS, k, x_ref, w0, x0, u_prev, vg)
        f, h, d = delayed_matrices(r, l, k, TS, P.omega)
        xi = np.concatenate([x0, u_prev])
        c = w0 + k @ x_ref
        for j, v in enumerate(vg):
            np.testing.assert_allclose(xi[:2], xs[j], rtol=1e-10, atol=1e-8)
            np.testing.assert_allclose(xi[2:], applied[j], rtol=1e-12, atol=1e-8)
            xi = f @ xi + h @ c + d * v * v


@pytest.mark.parametrize('rel_r, rel_l, rel_w, n', [
    (0.3, 0.1, None, (1, 1, 1)), (0.3, 0.1, None, (4, 4, 1)), (0.5, 0.3, 0.02, (2, 3, 2)),
    (0.0, 0.1, None, (1, 5, 1)), (0.0, 0.0, 0.05, (1, 1, 3)),
])
def test_linearisation_remainder_holds_for_every_sampled_plant(rel_r, rel_l, rel_w, n):
    from inv_certificate.uncertainty import cell_linearisation
    rng = np.random.default_rng(4)
    u = PlantUncertainty.relative(P, r=rel_r, l=rel_l, omega=rel_w)
    cells = u.cells(P, *n)
    lin = cell_linearisation(cells, TS)
    enc = lin.enc
    worst = 0.0
    for c in range(cells.shape[0]):
        lo, hi = cells[c, :, 0], cells[c, :, 1]
        corners = np.array([[a, b, w] for a in cells[c, 0] for b in cells[c, 1]
                            for w in cells[c, 2]])
        for r, l, om in np.vstack([corners, lo + (hi - lo) * rng.random((30, 3))]):
            dth = np.array([r / l - enc.a[c], 1.0 / l - enc.m[c], om - enc.omega[c]])
            assert np.all(np.abs(dth) <= lin.rho[c] * (1 + 1e-12) + 1e-300)
            phi_ref, gb_ref, _ = discretised(r, l, om, TS)
            e_phi = abs(_as_complex(phi_ref) - enc.phi[c] - dth @ lin.dphi[c])
            e_gb = abs(_as_complex(gb_ref) - enc.gamma_b[c] - dth @ lin.dgb[c])
            assert e_phi <= lin.nu_phi[c] + 1e-15
            assert e_gb <= lin.nu_gb[c] + 1e-15 * abs(enc.gamma_b[c])
            worst = max(worst, e_phi / lin.nu_phi[c])
    if rel_r or rel_l:
        assert worst > 0.05             # second order, not absurdly loose


def test_linearisation_derivatives_match_finite_differences():
    from inv_certificate.uncertainty import cell_linearisation
    u = PlantUncertainty.relative(P, r=0.2, l=0.1, omega=0.01)
    lin = cell_linearisation(u.cells(P, 2, 2, 2), TS)
    c = 3
    a, m, w = lin.enc.a[c], lin.enc.m[c], lin.enc.omega[c]
    for i, step in enumerate((1e-3 * a, 1e-5 * m, 1e-4 * w)):
        dp = np.zeros(3)
        dp[i] = step
        fp = discrete_closed_form((a + dp[0]) / (m + dp[1]), 1 / (m + dp[1]), TS, w + dp[2])
        fm = discrete_closed_form((a - dp[0]) / (m - dp[1]), 1 / (m - dp[1]), TS, w - dp[2])
        np.testing.assert_allclose((fp[0] - fm[0]) / (2 * step), lin.dphi[c, i],
                                   rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose((fp[1] - fm[1]) / (2 * step), lin.dgb[c, i],
                                   rtol=1e-6, atol=1e-12)

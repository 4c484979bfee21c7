"""inv_core: discretisation, control law, closed loop, stability (analytic references)."""

from __future__ import annotations

import numpy as np
import pytest

from inv_core import (PlantParams, closed_loop_matrix, control_input, damping_ratio, discretise,
                      feedforward_offset, inverter_voltage, is_stabilising, plant_step,
                      spectral_radius, state_matrices)

P = PlantParams()
K_PAPER = np.array([[-0.08, -0.06], [0.02, -0.16]])       # as printed in the paper
K_FIXED = -K_PAPER                                          # sign-corrected


@pytest.mark.parametrize('ts', [1e-4, 1e-3, 5e-3])
def test_discretisation_matches_rotation_closed_form(ts):
    # A = -a I + w J, so e^{A t} = e^{-a t} R(w t) and gamma = A^-1 (phi - I)
    a, w = P.r / P.l, P.omega
    disc = discretise(P, ts)
    rot = np.array([[np.cos(w * ts), -np.sin(w * ts)], [np.sin(w * ts), np.cos(w * ts)]])
    phi = np.exp(-a * ts) * rot
    A, B, E = state_matrices(P)
    gamma = np.linalg.solve(A, phi - np.eye(2))
    np.testing.assert_allclose(disc.phi, phi, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(disc.gamma, gamma, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(disc.gamma_b, gamma @ B, rtol=1e-10)
    np.testing.assert_allclose(disc.gamma_e, gamma @ E, rtol=1e-10)


def test_plant_step_matches_fine_euler():
    ts, n = 1e-3, 20000
    disc = discretise(P, ts)
    A, B, E = state_matrices(P)
    x0 = np.array([[300.0, -200.0], [0.0, 0.0]])
    u = np.array([[13000.0, -400.0], [12500.0, 900.0]])
    d = np.array([112.0 ** 2, 106.0 ** 2])
    x = x0.copy()
    dt = ts / n
    for _ in range(n):
        x = x + dt * (x @ A.T + u @ B.T + d[:, None] * E)
    np.testing.assert_allclose(plant_step(disc, x0, u, d), x, rtol=2e-4, atol=1e-2)


def test_law_cancels_grid_voltage_and_gives_error_dynamics():
    rng = np.random.default_rng(1)
    disc = discretise(P, 1e-3)
    acl = closed_loop_matrix(P, K_FIXED, 1e-3)
    np.testing.assert_allclose(acl, disc.phi - disc.gamma @ state_matrices(P)[1] @ K_FIXED)
    x_ref = np.array([2500.0, -400.0])
    x = np.array([100.0, 50.0])
    e = x - x_ref
    for _ in range(30):
        vg = rng.uniform(P.vg_min, P.vg_max)
        u = control_input(P, x, x_ref, vg ** 2, K_FIXED)
        x = plant_step(disc, x, u, vg ** 2)
        e = acl @ e
        np.testing.assert_allclose(x - x_ref, e, rtol=1e-9, atol=1e-7)


def test_feedforward_holds_setpoint_and_voltage_formula():
    disc = discretise(P, 1e-3)
    x_ref = np.array([3000.0, -611.0])
    w = feedforward_offset(P, x_ref)
    A, B, _ = state_matrices(P)
    np.testing.assert_allclose(w, -np.linalg.solve(B, A @ x_ref))
    u = control_input(P, x_ref, x_ref, 110.0 ** 2, np.zeros((2, 2)))
    np.testing.assert_allclose(plant_step(disc, x_ref, u, 110.0 ** 2), x_ref, atol=1e-8)
    np.testing.assert_allclose(inverter_voltage(u, 110.0), np.hypot(*u) / 110.0)


def test_paper_gain_sign_and_stability():
    ev_paper = np.sort_complex(np.linalg.eigvals(closed_loop_matrix(P, K_PAPER)))
    ev_fixed = np.sort_complex(np.linalg.eigvals(closed_loop_matrix(P, K_FIXED)))
    np.testing.assert_allclose(ev_paper.real, [15.0, 15.0], atol=1e-9)
    np.testing.assert_allclose(np.abs(ev_paper.imag), [298.53, 298.53], atol=0.01)
    np.testing.assert_allclose(ev_fixed.real, [-75.0, -75.0], atol=1e-9)
    np.testing.assert_allclose(np.abs(ev_fixed.imag), [328.57, 328.57], atol=0.01)
    assert not is_stabilising(P, K_PAPER)
    assert not is_stabilising(P, K_PAPER, ts=1e-3)
    assert is_stabilising(P, K_FIXED) and is_stabilising(P, K_FIXED, ts=1e-3)
    assert spectral_radius(closed_loop_matrix(P, np.zeros((2, 2)), 1e-3)) == pytest.approx(
        np.exp(-P.r / P.l * 1e-3), rel=1e-12)
    assert damping_ratio(P, np.zeros((2, 2))) == pytest.approx(30.0 / np.hypot(30.0, 314.0))


@pytest.mark.parametrize('field, value', [('r', -1.0), ('l', 0.0), ('omega', float('nan')),
                                          ('vg_min', float('inf')), ('u_max', 'x')])
def test_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


def test_params_order_checked():
    with pytest.raises(ValueError, match='vg_min'):
        PlantParams(vg_min=120.0)
    with pytest.raises(ValueError, match='u_min'):
        PlantParams(u_min=116.0)

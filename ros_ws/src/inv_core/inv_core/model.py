"""Model matrices and exact zero-order-hold discretisation.

Continuous model (paper Section II), state x = [P, Q] (W, var), input
u = [u_P, u_Q] (V^2), disturbance d = V_G^2 (V^2)::

    xdot = A x + B u + E d
    A = [[-R/L, -w], [w, -R/L]],  B = 1.5/L * I,  E = [-1.5/L, 0]

Exceptions (every function here): ``ValueError`` for an argument that is not real
numbers (:mod:`inv_core.checks`: strings, booleans, complex, None, ``10**400``), of
the wrong shape, or shapes that do not broadcast; ``TypeError`` for a ``params`` or
``disc`` of another type; never any other. NaN and inf inside arrays propagate (IEEE).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from inv_core.checks import instance, pairs, real, real_array
from inv_core.params import PlantParams

__all__ = [
    'state_matrices',
    'Discretisation',
    'discretise',
    'plant_step',
    'grid_voltage_vector',
    'physical_voltage',
    'inverter_voltage',
]


def state_matrices(params: PlantParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (A, B, E) of the continuous model.

    Returns
    -------
    A : ndarray, shape (2, 2), 1/s
    B : ndarray, shape (2, 2), W/(V^2 s)
    E : ndarray, shape (2,), W/(V^2 s)

    Raises
    ------
    TypeError
        If ``params`` is not a PlantParams.
    """
    instance('params', params, PlantParams)
    a = params.r / params.l
    w = params.omega
    A = np.array([[-a, -w], [w, -a]])
    B = (1.5 / params.l) * np.eye(2)
    E = np.array([-1.5 / params.l, 0.0])
    return A, B, E


@dataclass(frozen=True)
class Discretisation:
    """Exact ZOH discretisation with period ``ts`` (s).

    ``x_{k+1} = phi x_k + gamma (B u_k + E d_k)`` with ``phi = e^{A ts}`` and
    ``gamma = integral_0^ts e^{A s} ds``, u and d held over the period.
    ``gamma_b = gamma B`` and ``gamma_e = gamma E`` are precomputed.
    """

    ts: float
    phi: np.ndarray
    gamma: np.ndarray
    gamma_b: np.ndarray
    gamma_e: np.ndarray


def discretise(params: PlantParams, ts: float) -> Discretisation:
    """Exact ZOH discretisation by the block-matrix exponential.

    ``expm([[A, I], [0, 0]] ts) = [[phi, gamma], [0, I]]``.

    Raises
    ------
    ValueError
        If ``ts`` is not a finite positive real number (:mod:`inv_core.checks`).
    TypeError
        If ``params`` is not a PlantParams. Never any other exception.
    """
    instance('params', params, PlantParams)
    ts = real('sample period ts', ts, unit='s', lo=0.0, lo_open=True)
    A, B, E = state_matrices(params)
    block = np.zeros((4, 4))
    block[:2, :2] = A
    block[:2, 2:] = np.eye(2)
    m = expm(block * ts)
    phi = m[:2, :2].copy()
    gamma = m[:2, 2:].copy()
    return Discretisation(ts=ts, phi=phi, gamma=gamma, gamma_b=gamma @ B, gamma_e=gamma @ E)


def plant_step(disc: Discretisation, x, u, d):
    """Advance the plant one period: ``phi x + gamma_b u + gamma_e d``.

    Vectorised: ``x`` and ``u`` have shape (..., 2), ``d`` shape (...).
    """
    instance('disc', disc, Discretisation)
    x = pairs('x', x)
    u = pairs('u', u)
    d = real_array('d', d)
    return x @ disc.phi.T + u @ disc.gamma_b.T + d[..., None] * disc.gamma_e


def grid_voltage_vector(vg, theta):
    """Grid voltage in alpha-beta: ``V_G [cos theta, sin theta]``, volts, shape (..., 2)."""
    vg = real_array('vg', vg)
    theta = real_array('theta', theta)
    return np.stack([vg * np.cos(theta), vg * np.sin(theta)], axis=-1)


def physical_voltage(u, vg, theta):
    """Inverter voltage [u_alpha, u_beta] (V) that realises ``u = [u_P, u_Q]``.

    ``u_P = v_a u_a + v_b u_b`` and ``u_Q = v_b u_a - v_a u_b``; the matrix
    ``M = [[v_a, v_b], [v_b, -v_a]]`` satisfies ``M^2 = V_G^2 I``, so
    ``[u_a, u_b] = M u / V_G^2``.
    """
    u = pairs('u', u)
    v = grid_voltage_vector(vg, theta)
    va, vb = v[..., 0], v[..., 1]
    vg2 = real_array('vg', vg) ** 2
    ua = (va * u[..., 0] + vb * u[..., 1]) / vg2
    ub = (vb * u[..., 0] - va * u[..., 1]) / vg2
    return np.stack([ua, ub], axis=-1)


def inverter_voltage(u, vg):
    """Output voltage magnitude ``U = ||u|| / V_G`` (V), vectorised."""
    u = pairs('u', u)
    return np.hypot(u[..., 0], u[..., 1]) / real_array('vg', vg)

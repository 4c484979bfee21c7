"""The static state-feedback law of the paper (eq. 10) and the closed loop.

``u = -K (x - x_ref) - B^-1 A x_ref - B^-1 E d``. Sign convention: the gain
enters as ``-K e``; the continuous error obeys ``edot = (A - B K) e`` and the
sampled loop (ZOH, controller using the d of its own sample)
``e_{k+1} = (phi - gamma B K) e_k`` exactly, whatever V_G does.

Exceptions (every function here): ``ValueError`` for a gain, state or period that is
not real numbers of the right shape (:mod:`inv_core.checks`), ``TypeError`` for a
``params`` of another type; never any other (a gain so large that the closed-loop
matrix is not finite is a ``ValueError``). ``check_gain`` never raises for a valid ``params``:
it returns the reason.
"""

from __future__ import annotations

import numpy as np

from inv_core.checks import pairs, real_array
from inv_core.model import Discretisation, discretise, state_matrices
from inv_core.params import PlantParams

__all__ = [
    'as_gain',
    'feedforward_offset',
    'control_input',
    'closed_loop_matrix',
    'spectral_radius',
    'is_stabilising',
    'damping_ratio',
    'check_gain',
]


def as_gain(gain) -> np.ndarray:
    """Return ``gain`` as a finite (2, 2) float array.

    Accepts a (2, 2) array-like or a flat sequence of 4 numbers (row-major).

    Raises
    ------
    ValueError
        If an entry is not a real number (:mod:`inv_core.checks`), the shape is
        wrong or an entry is not finite; never any other exception.
    """
    k = real_array('gain K', gain, 'a 2x2 matrix (or 4 numbers row-major)')
    if k.shape == (4,):
        k = k.reshape(2, 2)
    if k.shape != (2, 2):
        raise ValueError(f'gain K must be 2x2 (or 4 numbers row-major), got shape {k.shape}')
    if not np.all(np.isfinite(k)):
        raise ValueError(f'gain K must be finite, got {k.tolist()}')
    return k


def feedforward_offset(params: PlantParams, x_ref):
    """Steady-state offset ``w_inf = -B^-1 A x_ref`` (V^2), vectorised over (..., 2)."""
    A, B, _ = state_matrices(params)
    binv_a = (params.l / 1.5) * A
    return -pairs('x_ref', x_ref) @ binv_a.T


def control_input(params: PlantParams, x, x_ref, d, gain):
    """Control law ``u = -K (x - x_ref) - B^-1 A x_ref + [d, 0]`` (V^2).

    Vectorised: ``x``, ``x_ref`` shape (..., 2) broadcastable, ``d`` = V_G^2 shape (...).
    ``-B^-1 E = [1, 0]`` exactly, so the measured d enters the first channel.
    """
    k = as_gain(gain)
    x = pairs('x', x)
    x_ref = pairs('x_ref', x_ref)
    d = real_array('d', d)
    u = feedforward_offset(params, x_ref) - (x - x_ref) @ k.T
    u = np.array(u, dtype=float, copy=True)
    u[..., 0] = u[..., 0] + d
    return u


def closed_loop_matrix(params: PlantParams, gain, ts: float | None = None,
                       disc: Discretisation | None = None) -> np.ndarray:
    """Closed-loop error matrix.

    ``ts is None`` (and no ``disc``): continuous ``A - B K``. Otherwise the
    sampled ``phi - gamma B K`` for period ``ts``.
    """
    k = as_gain(gain)
    if ts is None and disc is None:
        A, B, _ = state_matrices(params)
        return A - B @ k
    if disc is None:
        disc = discretise(params, ts)
    return disc.phi - disc.gamma_b @ k


def spectral_radius(m: np.ndarray) -> float:
    """Largest eigenvalue modulus of a square matrix (ValueError if it is not a finite
    real square matrix)."""
    m = real_array('matrix', m, finite=True)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
        raise ValueError(f'matrix must be square, got shape {m.shape}')
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def is_stabilising(params: PlantParams, gain, ts: float | None = None) -> bool:
    """True if the loop is asymptotically stable.

    Continuous (``ts is None``): every eigenvalue of ``A - B K`` has negative
    real part. Sampled: spectral radius of ``phi - gamma B K`` below 1.
    """
    m = closed_loop_matrix(params, gain, ts)
    if ts is None:
        if not np.all(np.isfinite(m)):
            raise ValueError(f'the closed-loop matrix is not finite for K={as_gain(gain).tolist()}')
        return bool(np.max(np.linalg.eigvals(m).real) < 0.0)
    return spectral_radius(m) < 1.0


def damping_ratio(params: PlantParams, gain) -> float:
    """Smallest damping ratio ``-Re(s)/|s|`` of the continuous closed-loop poles."""
    m = closed_loop_matrix(params, gain)
    if not np.all(np.isfinite(m)):
        raise ValueError(f'the closed-loop matrix is not finite for K={as_gain(gain).tolist()}')
    s = np.linalg.eigvals(m)
    return float(np.min(-s.real / np.abs(s)))


def check_gain(params: PlantParams, gain, ts: float) -> str | None:
    """None if ``gain`` stabilises the sampled loop, else the reason."""
    try:
        k = as_gain(gain)
    except ValueError as exc:
        return str(exc)
    try:
        stable = is_stabilising(params, k, ts)
    except ValueError as exc:
        return str(exc)
    if not stable:
        rho = spectral_radius(closed_loop_matrix(params, k, ts))
        return (f'gain K={k.tolist()} does not stabilise the sampled loop: spectral radius of '
                f'phi - gamma B K is {rho:.6f} >= 1 (sign convention u = -K (x - x_ref))')
    return None

"""Closed-form worst case of the inverter voltage over the grid voltage.

For a fixed offset ``w`` (V^2), the command is ``u = w + [d, 0]`` and the
inverter voltage ``U(d) = ||w + [d, 0]|| / sqrt(d)`` (V) with ``d = V_G^2``.
``U(d)^2 = d + 2 w_1 + ||w||^2 / d`` is convex in ``d > 0``, so over
``d in [d_min, d_max]``:

* the largest U is at an end point of the interval;
* the smallest U is at ``d* = clamp(||w||, d_min, d_max)``.

Both extremes are ``1/vg_min``-Lipschitz in ``w`` (each ``U(., d)`` is
``1/sqrt(d)``-Lipschitz), and the largest one is convex in ``w``.
"""

from __future__ import annotations

import numpy as np

__all__ = ['voltage_at', 'worst_case_voltage']


def voltage_at(w, d):
    """Inverter voltage ``U = ||w + [d, 0]|| / sqrt(d)`` (V), vectorised.

    Parameters
    ----------
    w : array_like, shape (..., 2)
        Offset ``u - [d, 0]``, V^2.
    d : array_like, shape (...)
        Squared grid voltage, V^2.
    """
    w = np.asarray(w, dtype=float)
    d = np.asarray(d, dtype=float)
    return np.hypot(w[..., 0] + d, w[..., 1]) / np.sqrt(d)


def worst_case_voltage(d_min: float, d_max: float, w):
    """Extremes of U over ``d in [d_min, d_max]`` for offsets ``w``.

    Parameters
    ----------
    d_min, d_max : float
        Bounds of ``d = V_G^2``, V^2.
    w : array_like, shape (..., 2)
        Offsets, V^2.

    Returns
    -------
    u_lo : ndarray, shape (...)
        Smallest U (V), reached at ``d* = clamp(||w||, d_min, d_max)``.
    d_lo : ndarray, shape (...)
        That ``d*`` (V^2).
    u_hi : ndarray, shape (...)
        Largest U (V), reached at an end point.
    hi_at_max : ndarray of bool, shape (...)
        True where the largest U is at ``d_max`` (else at ``d_min``).
    """
    w = np.asarray(w, dtype=float)
    w1 = w[..., 0]
    w2 = w[..., 1]
    u_a = np.hypot(w1 + d_min, w2) * (1.0 / np.sqrt(d_min))
    u_b = np.hypot(w1 + d_max, w2) * (1.0 / np.sqrt(d_max))
    hi_at_max = u_b >= u_a
    u_hi = np.maximum(u_a, u_b)
    d_lo = np.clip(np.hypot(w1, w2), d_min, d_max)
    u_lo = np.hypot(w1 + d_lo, w2) / np.sqrt(d_lo)
    return u_lo, d_lo, u_hi, hi_at_max

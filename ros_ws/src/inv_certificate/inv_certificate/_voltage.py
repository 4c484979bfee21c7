"""The one closed-form worst case of the inverter voltage over the grid voltage.

For an offset ``w`` (V^2) the command is ``u = w + [d, 0]`` with ``d = V_G^2``
and the inverter voltage ``U(w, d) = ||w + [d, 0]|| / sqrt(d)`` (V).
``U^2 = d + 2 w_1 + ||w||^2 / d`` is convex in ``d > 0``, so over an interval
``d in [d_lo, d_hi]`` (per step, any broadcastable shape: the box, or a grid
envelope's band at each step):

* the largest U is at an end point (``d_hi`` iff ``||w||^2 <= d_lo d_hi``);
* the smallest U is at ``d* = clamp(||w||, d_lo, d_hi)``.

Both extremes are ``1/sqrt(d_lo)``-Lipschitz in ``w`` and the largest is
convex in ``w``.

Additive term (bounded offset disturbance, e.g. sensor noise): if the offset
really applied is ``w + n`` with ``||n|| <= r`` (V^2, Euclidean), then
``U(w + n, d) in [U(w, d) - r/sqrt(d), U(w, d) + r/sqrt(d)]`` (triangle
inequality, tight in the direction of ``w + [d, 0]``). Hence

* upper: ``max_d max_n U = max(U(w, d_lo) + r/sqrt(d_lo), U(w, d_hi) + r/sqrt(d_hi))``
  (exact: for every n the max over d is at an end point);
* lower: ``>= max(0, U(w, d*) - r/sqrt(d_lo))`` (sound, conservative by at most
  ``r (1/sqrt(d_lo) - 1/sqrt(d*))``).

:func:`_ends_sq` is the formula; :func:`extremes_sq` (squared, no radius: the
fast path of the walk) and :func:`extremes` (volts, optional radius) are the
views of it, and :func:`row_extremes_sq` (the maps' per-row reduction) is the
same operations in place (bit-identical to :func:`extremes_sq` reduced per
row; tests/unit/test_envelope_cost.py checks it). Everything else in the
package calls one of them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['voltage_at', 'extremes_sq', 'row_extremes_sq', 'extremes']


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


def _ends_sq(w1, w2, d_lo, d_hi):
    """THE closed form: ``(U^2(d_lo) - 2 w1, U^2(d_hi) - 2 w1, 2 w1, d*, U^2(d*))``.

    Elementwise only (no reductions, no matrix products), so a value never
    depends on how many offsets are evaluated together.
    """
    nw2 = w1 * w1 + w2 * w2
    tw1 = w1 + w1
    a = nw2 / d_lo + d_lo
    b = nw2 / d_hi + d_hi
    ds = np.minimum(np.maximum(np.sqrt(nw2), d_lo), d_hi)
    lo2 = np.maximum(nw2 / ds + ds + tw1, 0.0)
    return a, b, tw1, ds, lo2


def extremes_sq(w1, w2, d_lo, d_hi):
    """Squared extremes of U over ``d in [d_lo, d_hi]`` (all broadcastable).

    Parameters
    ----------
    w1, w2 : ndarray
        Offset components (V^2).
    d_lo, d_hi : float or ndarray
        Bounds of ``d = V_G^2`` (V^2), ``0 < d_lo <= d_hi``.

    Returns
    -------
    hi2 : ndarray
        Largest ``U^2`` (V^2).
    at_hi : ndarray of bool
        True where it is reached at ``d_hi`` (else at ``d_lo``).
    lo2 : ndarray
        Smallest ``U^2`` (V^2), at ``d_star``.
    d_star : ndarray
        ``clamp(||w||, d_lo, d_hi)`` (V^2).
    """
    a, b, tw1, ds, lo2 = _ends_sq(w1, w2, d_lo, d_hi)
    at_hi = b >= a
    hi2 = np.maximum(np.maximum(a, b) + tw1, 0.0)
    return hi2, at_hi, lo2, ds


def row_extremes_sq(w1, w2, d_lo, d_hi, axis=0, lower=True):
    """Along ``axis`` (the steps): the largest ``U^2`` and the smallest ``U^2`` (V^2).

    Exactly ``extremes_sq(w1, w2, d_lo, d_hi)[0].max(axis)`` and ``[2].min(axis)``:
    the same elementwise operations of :func:`_ends_sq` in the same order
    (in place), and the clamp at 0 applied after the reduction (``max`` and
    ``min`` commute with it, exactly). For maps, which need no end point or
    ``d_star``. ``lower=False``: the largest only (the smallest is None).
    """
    nw2 = w1 * w1
    nw2 += w2 * w2
    tw1 = w1 + w1
    a = nw2 / d_lo
    a += d_lo
    b = nw2 / d_hi
    b += d_hi
    if lower and math.sqrt(float(nw2.max())) <= float(np.min(d_lo)):
        # every d* = clamp(||w||, d_lo, d_hi) is d_lo (sqrt is monotone), so the smallest
        # U^2 is U^2(d_lo) = (nw2/d_lo + d_lo) + 2 w1: the same operations as a + tw1; and
        # max(a, b) + tw1 = max(a + tw1, b + tw1) exactly (rounding is monotone)
        a += tw1
        b += tw1
        lo2 = a.min(axis=axis)
        hi2 = np.maximum(a, b, out=b).max(axis=axis)
        return np.maximum(hi2, 0.0), np.maximum(lo2, 0.0)
    np.maximum(a, b, out=a)
    a += tw1
    hi2 = a.max(axis=axis)
    if not lower:
        return np.maximum(hi2, 0.0), None
    ds = np.sqrt(nw2, out=b)
    np.maximum(ds, d_lo, out=ds)
    np.minimum(ds, d_hi, out=ds)
    np.divide(nw2, ds, out=nw2)
    nw2 += ds
    nw2 += tw1
    lo2 = nw2.min(axis=axis)
    return np.maximum(hi2, 0.0), np.maximum(lo2, 0.0)


def extremes(w1, w2, d_lo, d_hi, radius=None):
    """Extremes of U (V) over ``d in [d_lo, d_hi]`` and ``||n|| <= radius``.

    Parameters
    ----------
    w1, w2 : ndarray
        Offset components (V^2).
    d_lo, d_hi : float or ndarray
        Bounds of ``d = V_G^2`` (V^2), broadcastable with ``w1``.
    radius : float or ndarray, optional
        Bound ``r >= 0`` (V^2) on an additive offset disturbance ``n``
        (module docstring). None or 0: none.

    Returns
    -------
    hi : ndarray
        Largest U (V) (exact).
    at_hi : ndarray of bool
        True where it is reached at ``d_hi``.
    lo : ndarray
        Smallest U (V) (exact without radius, a sound lower bound with one).
    d_star : ndarray
        The d (V^2) of the smallest U without the disturbance.
    """
    a, b, tw1, ds, lo2 = _ends_sq(w1, w2, d_lo, d_hi)
    if radius is None:
        at_hi = b >= a
        hi = np.sqrt(np.maximum(np.maximum(a, b) + tw1, 0.0))
        return hi, at_hi, np.sqrt(lo2), ds
    u_a = np.sqrt(np.maximum(a + tw1, 0.0)) + radius / np.sqrt(d_lo)
    u_b = np.sqrt(np.maximum(b + tw1, 0.0)) + radius / np.sqrt(d_hi)
    at_hi = u_b >= u_a
    lo = np.maximum(np.sqrt(lo2) - radius / np.sqrt(d_lo), 0.0)
    return np.maximum(u_a, u_b), at_hi, lo, ds

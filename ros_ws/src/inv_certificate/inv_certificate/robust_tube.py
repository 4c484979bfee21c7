"""The states every plant of a box can be in while one reference is held (ROS-free).

For the plant alarm's trajectory check (:class:`inv_identify.alarm.StateTube`): from an
exactly measured state ``x`` and the reference ``x_ref`` in force (the law computed with the
nominal ``params``, no delay, exact measurements, as :mod:`inv_certificate.robust_walk`
models it), per cell of the robust walk a disc holding the state of every plant of that cell

* at every step ``1..steps``: :func:`inv_certificate.robust_plan.switch_sets_over` (the
  robust walk's centre, sensitivities and proved remainder, ``||x_k(p) - y_k|| <= sum_i rho_i
  ||s^i_k|| + ||R^-1|| n_e(k)``);
* at every step after ``steps`` (the tail): the state-space form of the tail set the walk
  judges. For ``j >= M`` (``M = steps``), ``x_j(p) - x_inf(p) = M_p^(j-M) (x_M(p) - x_inf(p))``
  does not grow in the cell's norm ``W`` (``q < 1``), and ``x_inf(p) = y + sum_i dtheta_i s^i
  + E_inf`` with ``||E_inf||_W <= n_inf``, so

      ||x_j(p) - y|| <= sum_i rho_i ||s^i|| + ||R^-1|| (n_inf + ||x_M(p) - x_inf(p)||_W),
      ||x_M(p) - x_inf(p)||_W <= ||R P_M e0|| + ||R|| sum_i rho_i ||s^i_M - s^i||
                                 + n_e(M) + n_inf

  (``y_M - y = P_M e0``, ``s^i_M - s^i = Q^i_M e0 - P_M s^i``; the walk's own terms, the same
  ones its tail radius multiplies by ``||K R^-1||``).

Every magnitude that enters a sum is covered by a relative ``1e-9`` (far above the few
roundings of these sums), ``||R^-1||`` by ``1 + 1e-6`` (a float inverse), as in
:func:`~inv_certificate.robust_plan.switch_sets_over`. A plant is in one cell, so the union
of the cells' discs holds the true state; a check against the union (the alarm's) is sound
and the tube only over-approximates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_core import checks

from inv_certificate import robust_walk as _rw
from inv_certificate.robust_plan import switch_sets_over

__all__ = ['RobustTube', 'robust_tube']

_REL = 1e-9


@dataclass(frozen=True)
class RobustTube:
    """Per cell (C of them) discs (W, var): ``centres[j - 1, c]``, ``radii[j - 1, c]`` at step
    ``j`` (1..steps) after the measured state, ``tail_centres[c]``, ``tail_radii[c]`` at
    every later step."""

    centres: np.ndarray
    radii: np.ndarray
    tail_centres: np.ndarray
    tail_radii: np.ndarray


def robust_tube(params, gain, ts: float, uncertainty, x, x_ref, steps: int) -> RobustTube:
    """The tube of every plant of ``uncertainty`` from the exact state ``x`` (W, var) with
    ``x_ref`` held (module docstring).

    Raises ``ValueError`` for ``steps`` that is not an integer in ``[1, cap]`` (the robust
    walk's step cap), a non-finite state or reference, and for a box whose contraction is
    not proved (its reason).
    """
    try:
        xa = np.asarray(x, dtype=float).reshape(-1)
        v = np.asarray(x_ref, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        xa = v = np.empty(0)
    if xa.shape != (2,) or v.shape != (2,) or not (np.all(np.isfinite(xa))
                                                    and np.all(np.isfinite(v))):
        raise ValueError(f'x and x_ref must be two finite numbers each (W, var), got '
                         f'{checks.show(x)} and {checks.show(x_ref)}')
    x = xa
    rl = _rw.robust_loop(params, gain, ts, uncertainty)
    if rl.problem is not None:
        raise ValueError(rl.problem)
    cap = rl.pw.shape[-1] - 1
    steps = checks.integer('steps', steps, lo=1, hi=cap)
    nc = rl.cells.shape[0]
    x0 = np.repeat(x[None, :], nc, axis=0)
    centres, radii = switch_sets_over(rl, v, x0, None, steps)          # (C, W, 2), (C, W)
    tail_c, tail_r = _tail(rl, v, x0, steps)
    return RobustTube(centres=np.ascontiguousarray(centres.transpose(1, 0, 2)),
                      radii=np.ascontiguousarray(radii.T), tail_centres=tail_c,
                      tail_radii=tail_r)


def _tail(rl, v, x0, m: int):
    """Per cell the disc holding every plant's state at every step ``>= m`` (module
    docstring): centres (C, 2) (the cells' ``y``), radii (C,)."""
    row = _rw._rows(rl, v[None], x0[:, None, :])
    nc = rl.cells.shape[0]
    col = _rw._Cols.gather(row, np.arange(nc), np.zeros(nc, dtype=np.int64))
    ne_m = _rw._block(rl, col, 0, m)[5]                                 # n_e(M), (C,)
    pk = [rl.pw[j][:, m] for j in range(4)]                             # P_M, (C,) each
    e0 = row.e0[:, 0]                                                   # (C, 2)
    ea, eb = e0[:, 0], e0[:, 1]
    z1 = pk[0] * ea + pk[1] * eb                                        # P_M e0
    z2 = pk[2] * ea + pk[3] * eb
    r = rl.r
    rz = np.hypot(r[:, 0, 0] * z1 + r[:, 0, 1] * z2, r[:, 1, 0] * z1 + r[:, 1, 1] * z2)
    y = row.y[:, 0]                                                     # (C, 2)
    ne0 = np.hypot(ea, eb)
    mag = np.hypot(y[:, 0], y[:, 1]) + rl.pw_norm[:, m] * ne0 + np.hypot(z1, z2)
    dsum = np.zeros(nc)
    gen = np.zeros(nc)
    for i in range(rl.rho.shape[1]):
        si = row.s[i, :, 0]                                             # (C, 2)
        s1, s2 = si[:, 0], si[:, 1]
        qk = [rl.qw[i, j][:, m] for j in range(4)]
        d1 = (qk[0] * ea + qk[1] * eb) - (pk[0] * s1 + pk[1] * s2)      # s^i_M - s^i
        d2 = (qk[2] * ea + qk[3] * eb) - (pk[2] * s1 + pk[3] * s2)
        rho = rl.rho[:, i]
        ns = np.hypot(s1, s2)
        dsum = dsum + rho * np.hypot(d1, d2)
        gen = gen + rho * ns
        mag = mag + rho * (ns * (1.0 + rl.pw_norm[:, m]) + rl.q_norm[i][:, m] * ne0)
    n_inf = row.n_inf[:, 0]
    n_ri = _rw._norm2(np.linalg.inv(r)) * (1.0 + 1e-6)
    dist = rz * (1.0 + 1e-10) + rl.n_r * dsum + ne_m * (1.0 + 1e-9) + n_inf
    radius = (gen + n_ri * (n_inf + dist) + _REL * mag) * (1.0 + _REL)
    return y.copy(), radius

"""The live view's derived quantities, ROS-free (numpy in, plain data out).

* :class:`WindowExtremes`: decimation of the 1 kHz truth stream that keeps the extremes
  (a 2 ms transient survives a 50 Hz topic);
* :func:`region_grid`, :func:`achievable_region`, :func:`column_outline`: the achievable
  region (mode sampled from x0, and the steady state) on a coarse grid of the paper domain;
* :func:`plan_map`, :func:`subgrid_mask`: the planned region (one step, or a certified plan
  by :func:`inv_certificate.plan.plan_transition`) from one state on a sub-grid;
* :func:`verdict`: the one classification of a decision (admitted / applied / rejected /
  refused / dry-run) that the view and the figures share.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from inv_certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan import plan_transition

__all__ = ['VERDICTS', 'verdict', 'WindowExtremes', 'Window', 'region_grid', 'Region',
           'achievable_region', 'column_outline', 'PlanMap', 'plan_map', 'subgrid_mask']

#: Every verdict, in legend order.
VERDICTS = ('applied', 'admitted', 'dry-run', 'rejected', 'refused')


def verdict(*, refused: bool, admitted: bool, applied: bool, dry_run: bool) -> str:
    """One word for a decision.

    ``refused``: not certified (bad request, stale state); ``rejected``: certified and not
    admitted (also as a dry run); ``applied``: admitted and sent to the controller;
    ``dry-run``: admitted, asked as a dry run; ``admitted``: admitted but not sent (e.g.
    superseded or refused downstream).
    """
    if refused:
        return 'refused'
    if not admitted:
        return 'rejected'
    if applied:
        return 'applied'
    return 'dry-run' if dry_run else 'admitted'


@dataclass(frozen=True)
class Window:
    """Extremes of one decimation window of the truth stream (V, steps)."""

    first_step: int
    last_step: int
    samples: int
    u: float
    u_lo: float
    u_hi: float
    vg: float
    vg_lo: float
    vg_hi: float
    violations: int
    certificate_id: str
    run_id: int


class WindowExtremes:
    """Collect truth samples; every ``every`` samples, :meth:`add` returns a :class:`Window`.

    A change of ``run_id`` closes the open window first (a restart is not averaged into
    the previous run).
    """

    def __init__(self, every: int) -> None:
        if int(every) < 1:
            raise ValueError(f'envelope window must be >= 1 step, got {every!r}')
        self.every = int(every)
        self._reset()

    def _reset(self) -> None:
        self._n = 0
        self._first = 0
        self._u_lo = math.inf
        self._u_hi = -math.inf
        self._vg_lo = math.inf
        self._vg_hi = -math.inf
        self._viol = 0
        self._last = None

    def _emit(self) -> Window | None:
        if self._n == 0:
            return None
        step, run_id, u, vg, cid = self._last
        w = Window(self._first, step, self._n, u, self._u_lo, self._u_hi, vg, self._vg_lo,
                   self._vg_hi, self._viol, cid, run_id)
        self._reset()
        return w

    def add(self, step: int, run_id: int, u: float, vg: float, violation: bool,
            certificate_id: str = '') -> list:
        """Add one truth sample; the windows it completes (0, 1 or 2 with a restart)."""
        out = []
        if self._last is not None and self._last[1] != run_id:
            out.append(self._emit())
        if self._n == 0:
            self._first = int(step)
        self._n += 1
        self._u_lo = min(self._u_lo, u)
        self._u_hi = max(self._u_hi, u)
        self._vg_lo = min(self._vg_lo, vg)
        self._vg_hi = max(self._vg_hi, vg)
        self._viol += bool(violation)
        self._last = (int(step), int(run_id), float(u), float(vg), certificate_id)
        if self._n >= self.every:
            out.append(self._emit())
        return out


def region_grid(n_p: int = 81, n_q: int = 55):
    """The paper domain (``inv_certificate.domain``) on an ``n_p`` x ``n_q`` grid; (N, 2)."""
    if int(n_p) < 2 or int(n_q) < 2:
        raise ValueError(f'region grid needs >= 2 points per axis, got {n_p} x {n_q}')
    return paper_domain(p_range=(0.0, 8000.0, int(n_p)), q_range=(-2500.0, 200.0, int(n_q)))


@dataclass(frozen=True)
class Region:
    """Admitted setpoints on a grid from one state (see :func:`achievable_region`)."""

    points: np.ndarray        # (N, 2) [P, Q], W, var
    one_step: np.ndarray      # (N,) bool: mode sampled from x0
    steady: np.ndarray        # (N,) bool: steady state admissible
    x0: tuple
    compute_time_s: float


def achievable_region(params, points, x0, gain, ts: float) -> Region:
    """Masks of :func:`inv_certificate.achievable_mask` (modes sampled and steady) from x0."""
    t0 = time.perf_counter()
    one = achievable_mask(params, points, x0, gain, ts=ts, mode='sampled')
    st = achievable_mask(params, points, x0, gain, ts=ts, mode='steady')
    return Region(np.asarray(points, dtype=float), one, st, (float(x0[0]), float(x0[1])),
                  time.perf_counter() - t0)


def column_outline(points, mask):
    """Per distinct P of ``points``: the smallest and largest Q where ``mask`` holds.

    Returns
    -------
    column_p : ndarray, shape (m,)
        The distinct P values, increasing, W.
    q_lo, q_hi : ndarray, shape (m,)
        Extremes of the admitted Q in each column, var; NaN where none is admitted.
    """
    pts = np.asarray(points, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    col_p, inv = np.unique(pts[:, 0], return_inverse=True)
    lo = np.full(col_p.shape, np.inf)
    hi = np.full(col_p.shape, -np.inf)
    np.minimum.at(lo, inv[mask], pts[mask, 1])
    np.maximum.at(hi, inv[mask], pts[mask, 1])
    lo[~np.isfinite(lo)] = np.nan
    hi[~np.isfinite(hi)] = np.nan
    return col_p, lo, hi


def subgrid_mask(points, stride: int) -> np.ndarray:
    """Points of ``points`` on every ``stride``-th distinct P and every ``stride``-th distinct Q.

    The distinct values are taken increasing from the first; ``stride`` 1 selects every
    point. Returns a bool mask of shape (N,).
    """
    s = int(stride)
    if s < 1:
        raise ValueError(f'plan grid stride must be >= 1, got {stride!r}')
    pts = np.asarray(points, dtype=float)
    ps, qs = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    return np.isin(pts[:, 0], ps[::s]) & np.isin(pts[:, 1], qs[::s])


@dataclass(frozen=True)
class PlanMap:
    """The planned region from one state (see :func:`plan_map`); masks over ``points``."""

    points: np.ndarray        # (N, 2) [P, Q], W, var
    evaluated: np.ndarray     # (N,) bool: decided by this map
    one_step: np.ndarray      # (N,) bool: admitted in one step from x0 (mode sampled)
    steady: np.ndarray        # (N,) bool: steady state admissible
    planned: np.ndarray       # (N,) bool: evaluated and (one step, or a plan admitted)
    x0: tuple                 # W, var
    reference: tuple | None   # reference in force the plans start from (None: at rest)
    plans_run: int            # plan_transition calls (the steady-only evaluated points)
    compute_time_s: float     # CPU time of this thread, s


def plan_map(params, points, x0, gain, ts: float, *, reference=None, evaluate=None,
             max_steps: int = 1000, should_stop=None) -> PlanMap | None:
    """Which setpoints of ``points`` are reachable from ``x0`` with a certified plan.

    A point admitted in one step (``achievable_mask`` mode ``sampled``) is planned
    trivially (a direct switch); a point that is not steady-state admissible has no plan
    (no controller converging to it can hold it); only the steady-only points of
    ``evaluate`` need :func:`inv_certificate.plan.plan_transition` (one call each, no
    suggestion), planned when the plan it returns is admitted (verified). Both masks are
    one batched call each.

    Parameters
    ----------
    params : PlantParams
    points : array_like, shape (N, 2)
        [P_ref, Q_ref] candidates, W, var.
    x0 : (float, float)
        State the plans start from, W, var.
    gain : array_like, 4 or (2, 2)
        Feedback gain K, V^2/W.
    ts : float
        Control period, s.
    reference : (float, float), optional
        Reference in force at ``x0`` (default: at rest, ``x0``), W, var.
    evaluate : array_like of bool, shape (N,), optional
        The points to decide (default all); the others are not planned.
    max_steps : int
        Longest plan accepted (steps to the last switch).
    should_stop : callable, optional
        Checked between plans: if it returns true, the map is abandoned (None).

    Returns
    -------
    PlanMap or None
        None only when ``should_stop`` stopped it.
    """
    t0 = time.thread_time()
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f'points must be an (N, 2) array, got shape {pts.shape}')
    ev = np.ones(len(pts), bool) if evaluate is None else np.asarray(evaluate, bool)
    if ev.shape != (len(pts),):
        raise ValueError(f'evaluate must have one flag per point ({len(pts)}), got {ev.shape}')
    x0 = (float(x0[0]), float(x0[1]))
    ref = None if reference is None else (float(reference[0]), float(reference[1]))
    if not all(map(math.isfinite, x0 + (ref or ()))):
        raise ValueError(f'plan map needs a finite state and reference, got {x0}, {ref}')
    one = achievable_mask(params, pts, x0, gain, ts=ts, mode='sampled')
    st = achievable_mask(params, pts, x0, gain, ts=ts, mode='steady')
    planned = one & ev
    todo = np.flatnonzero(ev & st & ~one)
    for i in todo:
        if should_stop is not None and should_stop():
            return None
        pl = plan_transition(params, pts[i], x0, gain, ts=ts, reference=ref,
                             max_steps=int(max_steps), suggest=False)
        planned[i] = pl.admitted
    return PlanMap(pts, ev, one, st, planned, x0, ref, len(todo), time.thread_time() - t0)

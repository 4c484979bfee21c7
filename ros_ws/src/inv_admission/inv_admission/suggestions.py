"""Suggestions of the admission core (ROS-free): what to ask for instead of a rejected target.

Two searches, both pure functions of their inputs (the plant, the gain and period, the
margin, the target, the setpoint in force and, for the segment, the predicted state, mode
and grid assumptions):

- :meth:`SuggestionSearch.nearest_steady`: a target whose steady state itself is
  inadmissible gets the nearest point whose steady state is admissible with the margin
  (no plan reaches the target); the polar map of the steady-admissible set
  (:func:`steady_polar`) answers in bounded work, the ring bisection is its reference
  and fallback;
- :meth:`SuggestionSearch.suggest`: a target rejected only for its transient gets the
  furthest admitted point on the segment from the setpoint in force toward it.

Both are remembered per exact input (:class:`SuggestionCache`, owned by the
:class:`~inv_admission.admission.Admission`, which decides when to ask).
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from inv_core import PlantParams
from inv_core.control import feedforward_offset

from inv_certificate.certificate import (EPS, CertificateError, achievable_mask, certify,
                                        steady_state_voltage)

__all__ = ['SUGGESTION_CACHE_SIZE', 'STEADY_RAYS', 'SuggestionCache', 'SuggestionSearch',
           'SteadyPolar', 'steady_polar']

#: Suggestions remembered per node (:class:`SuggestionCache`): the result of the
#: deterministic search for one exact key (every input of the search, floats by value).
SUGGESTION_CACHE_SIZE = 256


class SuggestionCache:
    """Least-recently-used memo of suggestion searches (bounded, ``SUGGESTION_CACHE_SIZE``).

    The searches (:meth:`SuggestionSearch.nearest_steady`, :meth:`SuggestionSearch.suggest`) are pure
    functions of their inputs: the plant parameters, the margin, the gain and period, the
    target, the setpoint in force and (``suggest``) the predicted state, mode and grid
    assumptions. The key is every one of them by exact float value (``float.hex``), so a hit
    returns bit for bit what the search would compute again; anything else is a miss. At
    240 requests/s most rejected requests repeat a target from the same state.
    """

    def __init__(self, size: int = SUGGESTION_CACHE_SIZE) -> None:
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key, compute):
        """The value for ``key``, computed by ``compute()`` on a miss (then remembered)."""
        if key in self._d:
            self._d.move_to_end(key)
            self.hits += 1
            return self._d[key]
        self.misses += 1
        value = compute()
        self._d[key] = value
        if len(self._d) > self.size:
            self._d.popitem(last=False)
        return value


def _fkey(values) -> tuple:
    """Exact key of a sequence of numbers (``float.hex``: -0.0 and 0.0 differ, NaN is one)."""
    return tuple(float(v).hex() for v in np.ravel(np.asarray(values, dtype=float)))


def _params_key(p) -> tuple:
    return tuple((f.name, float(getattr(p, f.name)).hex()) for f in dataclasses.fields(p))


#: Rays of the polar map of the steady-admissible set (:func:`steady_polar`): the polar
#: nearest search costs O(rays) per request (~0.5 ms); the map ~0.1 s once per key.
STEADY_RAYS = 16384
_STEADY_ITERATIONS = 48
_steady_maps: OrderedDict = OrderedDict()      # (params, margin) key -> SteadyPolar | None
_steady_lock = threading.Lock()


@dataclass(frozen=True)
class SteadyPolar:
    """The steady-admissible set in polar form around ``centre`` (W, var): on the ray of
    unit direction ``u[i]`` it is the radii ``[r_in[i], r_out[i]]`` (empty where
    ``r_in > r_out``); both ends lie on the admissible side of their boundary."""

    centre: np.ndarray
    u: np.ndarray
    r_in: np.ndarray
    r_out: np.ndarray


def steady_polar(params: PlantParams, margin: float):
    """Polar map of the points whose steady state is admissible with ``margin`` (V) to both
    limits (:class:`SteadyPolar`), or None where its structure does not hold.

    Why it is polar: the steady offset is ``w = -B^-1 A x_ref``, a rotation and scaling, and
    (inv_certificate._voltage) ``U(w, d) = ||w + [d, 0]|| / sqrt(d)``, so the upper limit
    holds inside two discs (centres ``(-d, 0)``, ``d`` = the ends of the V_G^2 box) and the
    lower one outside the union of the discs ``||w + [d, 0]|| < c_lo sqrt(d)`` over the box.
    When every one of these discs contains ``c = (-d_mid, 0)`` (checked here:
    ``c_lo sqrt(d_lo) > (d_hi - d_lo) / 2``), the intersection and the union are both
    star-shaped around it, so along every ray from it the admissible radii are one
    interval: its two ends are found by bisection for all rays at once with the steady
    rule of :func:`inv_certificate.certificate.certify` (``steady_state_voltage``, ``EPS``).
    Memoised per exact (params, margin).
    """
    key = (_params_key(params), float(margin).hex())
    with _steady_lock:
        if key in _steady_maps:
            return _steady_maps[key]
    out = _build_steady_polar(params, float(margin))   # outside the lock: ~0.1 s
    with _steady_lock:                                  # (the node's warm-up thread too)
        _steady_maps[key] = out
        while len(_steady_maps) > 16:
            _steady_maps.popitem(last=False)
    return out


def _build_steady_polar(p: PlantParams, margin: float):
    lo_lim, hi_lim = p.u_min + margin, p.u_max - margin
    d_lo, d_hi = p.vg_min ** 2, p.vg_max ** 2
    if not (lo_lim > 0 and hi_lim > lo_lim and lo_lim * p.vg_min > 0.5 * (d_hi - d_lo)):
        return None
    f = feedforward_offset(p, np.eye(2))              # w = x @ f
    try:
        finv = np.linalg.inv(f)
    except np.linalg.LinAlgError:
        return None
    centre = np.array([-0.5 * (d_lo + d_hi), 0.0]) @ finv
    th = np.linspace(0.0, 2 * np.pi, STEADY_RAYS, endpoint=False)
    u = np.column_stack([np.cos(th), np.sin(th)])
    big = 4.0 * p.vg_max * hi_lim * float(np.linalg.norm(finv, 2)) + 1.0   # beyond the discs

    def ok(r):
        s_lo, s_hi = steady_state_voltage(p, centre + r[:, None] * u)
        return hi_lim - s_hi >= EPS, s_lo - lo_lim >= EPS
    z, far = np.zeros(STEADY_RAYS), np.full(STEADY_RAYS, big)
    up0, low0 = ok(z)
    up1, low1 = ok(far)
    if not (up0.all() and not low0.any() and not up1.any() and low1.all()):
        return None
    a_up, b_up = z.copy(), far.copy()        # upper limit holds at a_up, not at b_up
    a_lo, b_lo = z.copy(), far.copy()        # lower limit fails at a_lo, holds at b_lo
    for _ in range(_STEADY_ITERATIONS):
        m_up, m_lo = 0.5 * (a_up + b_up), 0.5 * (a_lo + b_lo)
        up, _ = ok(m_up)
        _, low = ok(m_lo)
        a_up, b_up = np.where(up, m_up, a_up), np.where(up, b_up, m_up)
        a_lo, b_lo = np.where(low, a_lo, m_lo), np.where(low, m_lo, b_lo)
    return SteadyPolar(centre, u, b_lo, a_up)


@dataclass(frozen=True, eq=False)
class SuggestionSearch:
    """The suggestion searches for one plant, gain, period and margin.

    params : the plant; gain : K (2x2); ts : the control period (s);
    margin : a suggestion is admitted with at least this margin to both limits (V);
    points : points of the vectorised map along the segment (:meth:`suggest_search`);
    cache : where the results are remembered (shared across gains: the key holds them).
    """

    params: PlantParams
    gain: np.ndarray
    ts: float
    margin: float
    points: int
    cache: SuggestionCache = field(default_factory=SuggestionCache, compare=False)

    def _key(self, kind: str, target, ref, *extra) -> tuple:
        return (kind, _params_key(self.params), float(self.margin).hex(),
                float(self.ts).hex(), _fkey(self.gain), _fkey(target), _fkey(ref)) + extra

    def nearest_steady(self, target, ref, *, spacing: float = 10.0,
                       iterations: int = 40):
        """The nearest point to ``target`` (W, var) whose steady state is admissible with
        ``margin`` to both limits; None if none.

        The polar map (:meth:`nearest_steady_polar`, bounded work) answers when it is
        available and its point is certified (:meth:`steady_certified`); else the ring
        bisection (:meth:`nearest_steady_rings`). Remembered per exact input
        (:class:`SuggestionCache`).
        """
        key = self._key('steady', target, ref, float(spacing).hex(), int(iterations))

        def compute():
            try:
                cands = self.nearest_steady_polar(target)
            except (ValueError, ArithmeticError, CertificateError):   # the map failed
                cands = []
            for c in cands or ():
                if self.steady_certified(c):
                    return c
            return self.nearest_steady_rings(target, ref, spacing=spacing,
                                              iterations=iterations)
        return self.cache.get(key, compute)

    def tightened(self):
        """The plant with its limits tightened by ``margin`` on both sides (what every
        suggestion is certified under); None when no band is left."""
        m, p = self.margin, self.params
        if p.u_max - p.u_min <= 2 * m:
            return None
        return dataclasses.replace(p, u_min=p.u_min + m, u_max=p.u_max - m)

    def steady_certified(self, point) -> bool:
        """The suggestion's own certificate: steady-admissible with ``margin``
        by :func:`achievable_mask` (mode steady), the rule every decision uses."""
        tight = self.tightened()
        if tight is None:
            return False
        try:
            return bool(achievable_mask(tight, np.asarray([point], dtype=float), (0.0, 0.0),
                                        self.gain, ts=self.ts, mode='steady')[0])
        except CertificateError:
            return False

    def nearest_steady_polar(self, target):
        """Candidates, best first, for the nearest point to ``target`` of the steady-admissible
        set, from its polar map (:func:`steady_polar`); empty when the map is not available
        (then :meth:`nearest_steady_rings` answers). Bounded work, O(``STEADY_RAYS``)
        whatever the target. Not certified: :meth:`nearest_steady` takes the first
        candidate that passes :meth:`steady_certified`.

        The target itself (when admissible); the nearest point of the boundary polyline
        between neighbouring rays, moved onto the true boundary along its own ray (a short
        bisection with the steady rule); the nearest point of the rays' admissible intervals.
        """
        m = self.margin
        p = self.params
        if p.u_max - p.u_min <= 2 * m:
            return []
        sp = steady_polar(p, m)
        if sp is None:
            return []
        t = np.asarray(target, dtype=float)
        valid = sp.r_in <= sp.r_out
        if not valid.any():
            return []
        cands = [(float(t[0]), float(t[1]))]
        tau = np.clip(sp.u @ (t - sp.centre), sp.r_in, sp.r_out)
        pts = sp.centre + tau[:, None] * sp.u
        dist = np.where(valid, np.hypot(pts[:, 0] - t[0], pts[:, 1] - t[1]), np.inf)
        i = int(np.argmin(dist))
        best = (float(dist[i]), None, (float(pts[i, 0]), float(pts[i, 1])))
        pair = valid & np.roll(valid, -1)
        for side, r in (('in', sp.r_in), ('out', sp.r_out)):
            a = sp.centre + r[:, None] * sp.u
            seg = np.roll(a, -1, axis=0) - a
            n2 = np.einsum('ij,ij->i', seg, seg)
            lam = np.clip(np.einsum('ij,ij->i', t - a, seg) / np.where(n2 > 0, n2, 1.0), 0, 1)
            q = a + lam[:, None] * seg
            dq = np.where(pair, np.hypot(q[:, 0] - t[0], q[:, 1] - t[1]), np.inf)
            j = int(np.argmin(dq))
            if dq[j] < best[0]:
                best = (float(dq[j]), side, (q[j], float(np.sqrt(n2[j]))))
        if best[1] is not None:
            snapped = self._snap(sp, best[1], *best[2])
            if snapped is not None:
                cands.append(snapped)
        cands.append((float(pts[i, 0]), float(pts[i, 1])))
        return cands

    def _snap(self, sp: SteadyPolar, side: str, q, h: float):
        """Point ``q`` of a boundary chord (length ``h``) moved along its ray from the
        centre onto the admissible side of the ``side`` ('in': lower, 'out': upper limit)
        boundary: bisection in ``[|q - c| - h, |q - c| + h]``; None if not bracketed."""
        p, m = self.params, self.margin
        lo_lim, hi_lim = p.u_min + m, p.u_max - m
        v = np.asarray(q, dtype=float) - sp.centre
        rho = float(np.hypot(*v))
        if not rho > 0:
            return None
        u = v / rho

        def ok(r):
            s_lo, s_hi = steady_state_voltage(p, sp.centre + r * u)
            return bool(hi_lim - s_hi >= EPS) if side == 'out' else bool(s_lo - lo_lim >= EPS)
        a, b = max(rho - 2 * h, 0.0), rho + 2 * h
        if side == 'out':                         # holds at a, fails at b
            if not ok(a) or ok(b):
                return None
            for _ in range(40):
                mid = 0.5 * (a + b)
                a, b = (mid, b) if ok(mid) else (a, mid)
            x = sp.centre + a * u
        else:                                     # fails at a, holds at b
            if ok(a) or not ok(b):
                return None
            for _ in range(40):
                mid = 0.5 * (a + b)
                a, b = (a, mid) if ok(mid) else (mid, b)
            x = sp.centre + b * u
        return (float(x[0]), float(x[1]))

    def nearest_steady_rings(self, target, ref, *, spacing: float = 10.0,
                              iterations: int = 40):
        """The ring bisection (the reference of :meth:`nearest_steady_polar`, and its fallback).

        The nearest point to ``target`` (Euclidean in the P-Q plane, W and var) whose
        steady state is admissible with ``margin`` to both limits; None if none.

        The set of steady-admissible points is connected here and the setpoint in force
        is in it (its certificate held), so a ring of radius r around the target meets it
        exactly for r between its nearest and furthest distance: bisection on r over
        rings of points ``spacing`` (W, var) apart (vectorised steady map).
        """
        tight = self.tightened()
        if tight is None:
            return None
        t = np.asarray(target, dtype=float)
        ref = np.asarray(ref, dtype=float)

        def ring(r, n=None):
            n = n or int(np.clip(2 * np.pi * r / spacing, 90, 200000))
            a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
            pts = t + r * np.column_stack([np.cos(a), np.sin(a)])
            ok = achievable_mask(tight, pts, (0.0, 0.0), self.gain, ts=self.ts,
                                 mode='steady')
            return pts[ok]
        try:
            hi = float(np.hypot(*(t - ref)))
            if not achievable_mask(tight, ref[None, :], (0.0, 0.0), self.gain, ts=self.ts,
                                   mode='steady')[0]:
                hi = float(np.hypot(*t)) + 1e5
            if len(ring(hi)) == 0 and hi > 0:
                return None
            lo = 0.0
            for _ in range(iterations):
                mid = 0.5 * (lo + hi)
                if len(ring(mid)):
                    hi = mid
                else:
                    lo = mid
            pts = ring(hi)
        except CertificateError:
            return None
        best = pts[int(np.argmin(np.hypot(*(pts - t).T)))]
        return (float(best[0]), float(best[1]))

    def suggest(self, x0, target, r0, mode: str, grid=None):
        """Furthest admitted point on the segment from the setpoint in force toward ``target``
        (:meth:`suggest_search`), remembered per exact input when no grid assumption is
        given (:class:`SuggestionCache`; with an envelope or noise it is computed each time)."""
        if grid:
            return self.suggest_search(x0, target, r0, mode, grid)
        key = self._key('segment', target, r0, _fkey(x0), str(mode),
                               int(self.points))
        return self.cache.get(key, lambda: self.suggest_search(x0, target, r0, mode))

    def suggest_search(self, x0, target, r0, mode: str, grid=None):
        """Furthest admitted point on the segment from ``r0`` (the setpoint in force) toward
        ``target``, certified from ``x0``.

        "Admitted" with a margin: certified under limits tightened by
        ``margin`` volts on both sides, so the suggestion is not a
        point on the boundary that the next grid-voltage bound change would break.
        """
        tight = self.tightened()
        if tight is None:
            return None
        r0 = np.array(r0, dtype=float)
        r1 = np.array(target, dtype=float)
        n = self.points
        t = np.linspace(0.0, 1.0, n)
        pts = r0 + t[:, None] * (r1 - r0)
        try:
            ok = achievable_mask(tight, pts, x0, self.gain, ts=self.ts, mode=mode,
                                 **(grid or {}))
        except CertificateError:
            return None
        if not ok.any():
            return None
        i = int(np.flatnonzero(ok)[-1])
        lo = t[i]
        if i + 1 < n:                      # refine between the last admitted and the next point
            hi = t[i + 1]
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                if certify(tight, r0 + mid * (r1 - r0), x0, self.gain,
                           ts=self.ts, mode=mode, **(grid or {})).admitted:
                    lo = mid
                else:
                    hi = mid
        s = r0 + lo * (r1 - r0)
        return (float(s[0]), float(s[1]))

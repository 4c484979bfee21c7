"""Trajectory scans behind the ``sampled`` and ``continuous`` certificates.

Everything that depends only on (params, gain, step) is built once and kept
in a small LRU (:func:`loop_data`): the one-step error matrix, stacked powers
of it for a few chunk lengths, the Lyapunov tail constant and, for the
continuous loop, the inter-sample constants. :func:`scan` then walks any
number of setpoints at once, chunk by chunk, dropping every setpoint whose
answer is settled, so a call is a handful of numpy operations.

Error dynamics (the measured ``d`` cancels exactly, ``u = w + [d, 0]``)::

    sampled:     e_{k+1} = (phi - gamma B K) e_k,      w_k  = w_inf - K e_k
    continuous:  e(t)    = expm((A - B K) t) e_0,      w(t) = w_inf - K e(t)

Tail bound: with ``P`` solving the Lyapunov equation of the loop
(``Acl^T P Acl - P = -I`` or ``Acl^T P + P Acl = -I``) and ``P = R^T R``,
``V = e^T P e`` never increases, so for every later step or time
``||w - w_inf|| = ||K e|| <= ||K R^-1|| sqrt(V_now)``, and U moves by at most
``g sqrt(V_now)`` with ``g = ||K R^-1|| / vg_min`` (U is 1/vg_min-Lipschitz in
w). This is never larger than DESIGN's ``||K|| sqrt(cond P) ||e|| / vg_min``.

Inter-sample bound (continuous, grid step h, on ``[t_k, t_k + h]``), with
``mu = lambda_max((Acl + Acl^T) / 2)`` and ``c2 = ||K Acl^2|| e^{max(mu,0) h}``:

* upper: ``U_max(w)`` is convex in w, so on the chord it peaks at an end;
  ``||w(t) - chord(t)|| <= h^2/8 sup||w''|| <= h^2/8 c2 ||e_k||``, hence
  ``max U <= max(U_max(w_k), U_max(w_{k+1})) + h^2 c2 ||e_k|| / (8 vg_min)``;
* lower: ``t -> U_min(w(t))`` is L-Lipschitz with
  ``L = (||K Acl e_k|| + h c2 ||e_k||) / vg_min``, hence
  ``min U >= (U_min(w_k) + U_min(w_{k+1})) / 2 - L h / 2``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_continuous_lyapunov, solve_discrete_lyapunov

from inv_core import PlantParams, as_gain, discretise, feedforward_offset, state_matrices

from .voltage_frozen import worst_case_voltage

__all__ = ['LoopData', 'ScanResult', 'loop_data', 'scan', 'scan_one_sampled', 'decide_sampled',
           'TAIL_TOL', 'MAX_STEPS', 'CONTINUOUS_SUBSTEPS']

#: Extremes are resolved once the tail bound is below this (V).
TAIL_TOL = 1e-9
#: Cap on the number of steps (grid points) a scan may walk.
MAX_STEPS = 1 << 20
#: Continuous mode: grid step h = ts / CONTINUOUS_SUBSTEPS.
CONTINUOUS_SUBSTEPS = 100
_CHUNKS = (64, 512, 4096)
_CHUNK_ELEMS = 1 << 21
_CACHE_SIZE = 32


class LoopData:
    """Cached quantities of one closed loop (params, gain, kind, step)."""

    def __init__(self, params: PlantParams, gain: np.ndarray, kind: str, ts: float):
        self.params = params
        self.kind = kind
        self.ts = ts
        self.k = gain
        A, B, _ = state_matrices(params)
        acl_c = A - B @ gain
        self.acl_c = acl_c
        if kind == 'sampled':
            disc = discretise(params, ts)
            self.h = ts
            self.step = disc.phi - disc.gamma_b @ gain
            eig = np.linalg.eigvals(self.step)
            self.spectral_radius = float(np.max(np.abs(eig)))
            self.max_real = float(np.max(np.log(np.abs(eig)) / ts))
            self.stable = self.spectral_radius < 1.0
        else:
            self.h = ts / CONTINUOUS_SUBSTEPS
            eig = np.linalg.eigvals(acl_c)
            self.max_real = float(np.max(eig.real))
            self.stable = self.max_real < 0.0
            self.step = expm(acl_c * self.h)
            self.spectral_radius = float(np.max(np.abs(np.linalg.eigvals(self.step))))
        self.d_min = params.d_min
        self.d_max = params.d_max
        self.vg_min = params.vg_min
        self.vg_max = params.vg_max
        self.u_min = params.u_min
        self.u_max = params.u_max
        self._powers: dict[int, tuple] = {}
        # w_inf = x_ref @ ff (inv_core's feedforward_offset is linear in x_ref)
        self.ff = feedforward_offset(params, np.eye(2))
        self.ff_floats = tuple(self.ff.ravel().tolist())
        if not self.stable:
            return
        eye = np.eye(2)
        if kind == 'sampled':
            p = solve_discrete_lyapunov(self.step.T, eye)
            decay = self.step.T @ p @ self.step - p
        else:
            p = solve_continuous_lyapunov(acl_c.T, -eye)
            decay = acl_c.T @ p + p @ acl_c
        p = 0.5 * (p + p.T)
        # the numerical P must really be a Lyapunov matrix for the bound to hold
        if not (np.all(np.linalg.eigvalsh(p) > 0.0)
                and np.all(np.linalg.eigvalsh(0.5 * (decay + decay.T)) < 0.0)):
            self.stable = False
            return
        self.p = p
        self.r = np.linalg.cholesky(p).T          # P = R^T R
        self.g_tail = float(np.linalg.norm(gain @ np.linalg.inv(self.r), 2)) / self.vg_min
        self.cond_p = float(np.linalg.cond(p))
        if kind == 'continuous':
            mu = float(np.max(np.linalg.eigvalsh(0.5 * (acl_c + acl_c.T))))
            self.c2 = float(np.linalg.norm(gain @ acl_c @ acl_c, 2)) * np.exp(max(mu, 0.0) * self.h)
            self.ka = gain @ acl_c

    def powers(self, c: int):
        """Stacked ``step^m`` (m = 0..c) as flat (2(c+1), 2) GEMM operands."""
        got = self._powers.get(c)
        if got is not None:
            return got
        pw = np.empty((c + 1, 2, 2))
        pw[0] = np.eye(2)
        n = 1
        while n < c + 1:
            m = min(n, c + 1 - n)
            pw[n:n + m] = np.linalg.matrix_power(self.step, n) @ pw[:m]
            n += m
        # recompute the big jump directly (fewer rounding steps)
        jump = np.linalg.matrix_power(self.step, c)
        e_rows = pw.reshape(2 * (c + 1), 2)
        k_rows = (self.k @ pw).reshape(2 * (c + 1), 2)
        ka_rows = (self.ka @ pw).reshape(2 * (c + 1), 2) if self.kind == 'continuous' else None
        r_end = self.r @ jump
        # component-major copy for the one-setpoint path: e @ k_split = [w-parts 1, w-parts 2]
        k_split = np.concatenate([(self.k @ pw)[:, 0, :], (self.k @ pw)[:, 1, :]]).T.copy()
        got = (e_rows.T.copy(), k_rows.T.copy(), None if ka_rows is None else ka_rows.T.copy(),
               r_end.T.copy(), jump.T.copy(), k_split)
        self._powers[c] = got
        return got


_CACHE: OrderedDict = OrderedDict()


def loop_data(params: PlantParams, gain, kind: str, ts: float) -> LoopData:
    """Cached :class:`LoopData` for (params, gain, kind, ts), LRU of 32."""
    if isinstance(gain, tuple) and len(gain) == 4:     # the fast path: a flat float tuple
        key = (params, gain, kind, ts)
    else:
        key = (params, tuple(np.asarray(gain, dtype=float).ravel().tolist()), kind, ts)
    ld = _CACHE.get(key)
    if ld is not None:
        _CACHE.move_to_end(key)
        return ld
    k = np.array(key[1], dtype=float).reshape(2, 2)
    ld = LoopData(params, k, kind, float(ts))
    _CACHE[key] = ld
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return ld


@dataclass
class ScanResult:
    """Per-setpoint outcome of :func:`scan` (arrays of shape (N,))."""

    hi: np.ndarray          # running max of the upper bound (V)
    hi_step: np.ndarray     # step / grid index where it is reached (-1: none)
    hi_vg: np.ndarray       # V_G there (V)
    lo: np.ndarray          # running min of the lower bound (V)
    lo_step: np.ndarray
    lo_vg: np.ndarray
    phi: np.ndarray         # running max of U at the samples themselves (exact)
    phi_step: np.ndarray
    phi_vg: np.ndarray
    plo: np.ndarray         # running min of U at the samples
    plo_step: np.ndarray
    plo_vg: np.ndarray
    tail: np.ndarray        # tail bound after the last step walked (V)
    steps: np.ndarray       # steps (grid points) walked
    capped: np.ndarray      # bool: the step cap ended the walk unresolved


def scan(ld: LoopData, w_inf, e0, s_lo, s_hi, *, extremes: bool,
         max_steps: int = MAX_STEPS) -> ScanResult:
    """Walk the error trajectories of N setpoints until each answer is settled.

    Parameters
    ----------
    ld : LoopData
    w_inf, e0 : ndarray, shape (N, 2)
        Steady-state offsets (V^2) and initial errors (W, var).
    s_lo, s_hi : ndarray, shape (N,)
        Steady-state extremes of U (V).
    extremes : bool
        If True, walk until the extremes are exact to the tail bound (or the
        tail bound is below :data:`TAIL_TOL`) as well as the decision; if
        False (maps), only until the decision is settled.
    """
    n = w_inf.shape[0]
    u_min, u_max = ld.u_min, ld.u_max
    cont = ld.kind == 'continuous'
    res = ScanResult(
        hi=np.full(n, -np.inf), hi_step=np.full(n, -1), hi_vg=np.full(n, np.nan),
        lo=np.full(n, np.inf), lo_step=np.full(n, -1), lo_vg=np.full(n, np.nan),
        phi=np.full(n, -np.inf), phi_step=np.full(n, -1), phi_vg=np.full(n, np.nan),
        plo=np.full(n, np.inf), plo_step=np.full(n, -1), plo_vg=np.full(n, np.nan),
        tail=np.zeros(n), steps=np.zeros(n, dtype=np.int64), capped=np.zeros(n, dtype=bool))
    steady_ok = (s_lo > u_min) & (s_hi < u_max)
    res.tail = ld.g_tail * np.hypot(*(e0 @ ld.r.T).T) if n else res.tail
    if extremes:
        active = np.arange(n)
    else:
        safe0 = steady_ok & (s_hi + res.tail <= u_max) & (s_lo - res.tail >= u_min)
        active = np.flatnonzero(steady_ok & ~safe0)
    e_start = e0[active]
    offset = 0
    sqrt_dmin, sqrt_dmax = np.sqrt(ld.d_min), np.sqrt(ld.d_max)
    while active.size and offset < max_steps:
        if offset == 0:
            c = _CHUNKS[0]
        else:
            c = next((s for s in reversed(_CHUNKS[1:]) if s * active.size <= _CHUNK_ELEMS),
                     _CHUNKS[1])
        e_rows, k_rows, ka_rows, r_end, jump, _ = ld.powers(c)
        m = active.size
        wa = w_inf[active]
        w = (wa[:, None, :] - (e_start @ k_rows).reshape(m, c + 1, 2))
        u_lo, d_lo, u_hi, hi_at_max = worst_case_voltage(ld.d_min, ld.d_max, w)
        # exact values at the samples
        j = np.argmax(u_hi, axis=1)
        rows = np.arange(m)
        v = u_hi[rows, j]
        better = v > res.phi[active]
        idx = active[better]
        res.phi[idx] = v[better]
        res.phi_step[idx] = offset + j[better]
        res.phi_vg[idx] = np.where(hi_at_max[rows, j][better], sqrt_dmax, sqrt_dmin)
        j = np.argmin(u_lo, axis=1)
        v = u_lo[rows, j]
        better = v < res.plo[active]
        idx = active[better]
        res.plo[idx] = v[better]
        res.plo_step[idx] = offset + j[better]
        res.plo_vg[idx] = np.sqrt(d_lo[rows, j][better])
        if cont:
            ev = (e_start @ e_rows).reshape(m, c + 1, 2)
            en = np.hypot(ev[..., 0], ev[..., 1])[:, :-1]
            kae = (e_start @ ka_rows).reshape(m, c + 1, 2)
            kan = np.hypot(kae[..., 0], kae[..., 1])[:, :-1]
            h = ld.h
            up = np.maximum(u_hi[:, :-1], u_hi[:, 1:]) + (h * h * ld.c2 / (8.0 * ld.vg_min)) * en
            lw = (0.5 * (u_lo[:, :-1] + u_lo[:, 1:])
                  - (0.5 * h / ld.vg_min) * (kan + (h * ld.c2) * en))
            j = np.argmax(up, axis=1)
            v = up[rows, j]
            better = v > res.hi[active]
            idx = active[better]
            jb = j[better]
            res.hi[idx] = v[better]
            res.hi_step[idx] = offset + jb
            rb = rows[better]
            second = u_hi[rb, jb + 1] > u_hi[rb, jb]
            at_max = np.where(second, hi_at_max[rb, jb + 1], hi_at_max[rb, jb])
            res.hi_vg[idx] = np.where(at_max, sqrt_dmax, sqrt_dmin)
            j = np.argmin(lw, axis=1)
            v = lw[rows, j]
            better = v < res.lo[active]
            idx = active[better]
            jb = j[better]
            rb = rows[better]
            res.lo[idx] = v[better]
            res.lo_step[idx] = offset + jb
            second = u_lo[rb, jb + 1] < u_lo[rb, jb]
            res.lo_vg[idx] = np.sqrt(np.where(second, d_lo[rb, jb + 1], d_lo[rb, jb]))
        offset += c
        e_end = e_start @ jump
        tail = ld.g_tail * np.hypot(*(e_start @ r_end).T)
        res.tail[active] = tail
        res.steps[active] = offset
        hi = res.phi[active] if not cont else res.hi[active]
        lo = res.plo[active] if not cont else res.lo[active]
        sh, sl, ok = s_hi[active], s_lo[active], steady_ok[active]
        safe = ok & (np.maximum(hi, sh + tail) <= u_max) & (np.minimum(lo, sl - tail) >= u_min)
        done = safe | ~ok | (hi > u_max) | (lo < u_min)
        if extremes:
            done &= ((hi >= sh + tail) | (tail <= TAIL_TOL)) & ((lo <= sl - tail) | (tail <= TAIL_TOL))
        keep = ~done
        active = active[keep]
        e_start = e_end[keep]
    res.capped[active] = True
    if not cont:
        res.hi, res.hi_step, res.hi_vg = res.phi, res.phi_step, res.phi_vg
        res.lo, res.lo_step, res.lo_vg = res.plo, res.plo_step, res.plo_vg
    return res


def _u2(d_min, d_max, w1, w2):
    """Squared extremes of U over d: (hi^2, lo^2), the squared-form closed form.

    ``U(d)^2 = d + 2 w_1 + ||w||^2 / d``; the end point d_max wins iff
    ``||w||^2 <= d_min d_max``.
    """
    nw2 = w1 * w1 + w2 * w2
    tw1 = w1 + w1
    hi2 = np.maximum(nw2 * (1.0 / d_max) + d_max, nw2 * (1.0 / d_min) + d_min)
    hi2 += tw1
    ds = np.minimum(np.maximum(np.sqrt(nw2), d_min), d_max)
    lo2 = nw2 / ds
    lo2 += ds
    lo2 += tw1
    return hi2, lo2


def _chunk(offset):
    return 64 if offset == 0 else (512 if offset < 8192 else 4096)


def scan_one_sampled(ld: LoopData, w_inf, e0, s_lo: float, s_hi: float,
                     max_steps: int = MAX_STEPS):
    """Fast walk of one setpoint in the sampled loop, to exact extremes.

    Same stopping rule as :func:`scan` with ``extremes=True``. Returns
    ``(w_hi, hi_step, w_lo, lo_step, tail, steps, capped)``: the offsets
    (V^2, as float pairs) at the steps of the largest and smallest U.
    """
    u_min, u_max = ld.u_min, ld.u_max
    d_min, d_max = ld.d_min, ld.d_max
    steady_ok = s_lo > u_min and s_hi < u_max
    hi2, hi_k, lo2, lo_k = -np.inf, -1, np.inf, -1
    e = np.asarray(e0, dtype=float)
    w_a, w_b = w_inf
    offset = 0
    tail = 0.0
    g_tail = ld.g_tail
    while offset < max_steps:
        c = _chunk(offset)
        _, _, _, r_end, jump, k_split = ld.powers(c)
        kw = e @ k_split
        w1 = w_a - kw[:c + 1]
        w2 = w_b - kw[c + 1:]
        h2, l2 = _u2(d_min, d_max, w1, w2)
        j = int(h2.argmax())
        if h2[j] > hi2:
            hi2, hi_k, w_hi = float(h2[j]), offset + j, (float(w1[j]), float(w2[j]))
        j = int(l2.argmin())
        if l2[j] < lo2:
            lo2, lo_k, w_lo = float(l2[j]), offset + j, (float(w1[j]), float(w2[j]))
        offset += c
        re = e @ r_end
        tail = g_tail * math.hypot(re[0], re[1])
        e = e @ jump
        hi, lo = math.sqrt(hi2), math.sqrt(lo2)
        safe = steady_ok and max(hi, s_hi + tail) <= u_max and min(lo, s_lo - tail) >= u_min
        if ((safe or not steady_ok or hi > u_max or lo < u_min)
                and (hi >= s_hi + tail or tail <= TAIL_TOL)
                and (lo <= s_lo - tail or tail <= TAIL_TOL)):
            return w_hi, hi_k, w_lo, lo_k, tail, offset, False
    return w_hi, hi_k, w_lo, lo_k, tail, offset, True


def decide_sampled(ld: LoopData, w_inf, e0, s_lo, s_hi, max_steps: int = MAX_STEPS):
    """Decisions (bool array) of the sampled certificate for N setpoints.

    Walks each setpoint only until its decision is settled: a step beyond a
    limit (reject), or a tail bound inside the steady-state margin (admit).
    Same decision as :func:`scan_one_sampled` / ``certify``.
    """
    n = w_inf.shape[0]
    u_min, u_max = ld.u_min, ld.u_max
    steady_ok = (s_lo > u_min) & (s_hi < u_max)
    room = np.minimum(u_max - s_hi, s_lo - u_min)     # steady margin, V
    tail = ld.g_tail * np.hypot(*(e0 @ ld.r.T).T)
    out = steady_ok & (tail <= room)
    active = np.flatnonzero(steady_ok & ~out)
    e = e0[active]
    u_min2, u_max2 = u_min * u_min, u_max * u_max
    offset = 0
    while active.size and offset < max_steps:
        c = 16 if offset == 0 else (64 if offset == 16 else _chunk(offset))
        while c > 64 and c * active.size > _CHUNK_ELEMS:
            c //= 8
        _, k_rows, _, r_end, jump, _ = ld.powers(c)
        m = active.size
        w = w_inf[active][:, None, :] - (e @ k_rows).reshape(m, c + 1, 2)
        h2, l2 = _u2(ld.d_min, ld.d_max, w[..., 0], w[..., 1])
        bad = (h2.max(axis=1) > u_max2) | (l2.min(axis=1) < u_min2)
        offset += c
        re = e @ r_end
        tail = ld.g_tail * np.hypot(re[:, 0], re[:, 1])
        good = ~bad & (tail <= room[active])
        out[active[good]] = True
        keep = ~(bad | good)
        active = active[keep]
        e = (e @ jump)[keep]
    return out

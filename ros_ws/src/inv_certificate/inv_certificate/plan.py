"""Certified transition plans: a reference governor whose plans carry an exact proof (ROS-free).

(Over 600 lines on purpose: the governor, its fallback and the search under a non-nominal
plant model share the search's private state, ``_Ctx``, ``_govern``, ``_route``; a module of
their own would import this one back through :mod:`inv_certificate.plan_proof`.)

The plan's semantics, its proof (:func:`plan_certificate`) and its data (:class:`Plan`,
:class:`PlanCertificate`) are :mod:`inv_certificate.plan_proof`; the route through the
steady-admissible set is :mod:`inv_certificate.plan_route`. This module is the search:
the reference governor, the fallback and :func:`plan_transition`; it re-exports the public
names of both (``inv_certificate.plan.plan_certificate`` etc. keep working).

Fallback (:func:`fallback_plan`): the reference that makes the command's offset
zero, ``v = (F + K)^-1 K x`` with ``F = -B^-1 A``, gives ``u = [d, 0]`` and
``U = V_G`` exactly, inside the limits whenever ``[vg_min, vg_max]`` lies in
``[u_min, u_max]`` with margin (Table I: 1.1 V both sides). Applied every
step (the plant then evolves as ``x_{k+1} = phi x_k``, independent of V_G) it
brings the state to where a hold of the wanted reference (or the origin)
certifies; the whole schedule is again proved by :func:`plan_certificate`.

Planner (:func:`plan_transition`): route from the reference in force to the
target through the steady-admissible set (the straight line when it stays in
the set with margin, else the shortest path on a cached graph of
steady-admissible grid points with margin, shortened by line of sight), then a
reference governor: at each step ~49 candidate references along the remaining
route and a fan of 4 beside each (pushed beyond the route point away from the
state), all certified *held forever* from the current predicted state in one
batched certificate walk (no loop per candidate); then a finish look-ahead: the 16
certified ones nearest the target three steps later are each tried held 1..12 steps
and then switched to the target (the target held forever from the state reached, one
more batched walk); the earliest certified finish wins, else the one under which the
state three steps later is nearest the target becomes the reference (see
:func:`_govern`). Under a grid model (envelope, noise, state box) every
candidate is certified under the hold model of its step (the envelope seen from
that step, the noise, the propagated state box), so the search and the proof
assume the same grid.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from inv_core import PlantParams, checks, closed_loop_matrix, discretise

from inv_certificate import _walk
from inv_certificate._grid import _grid_arrays, _grid_model
from inv_certificate.certificate import _loop, certify
from inv_certificate.envelope import SensorNoise, shifted
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import (_check_model, _check_params, _check_ts, _gain, _guarded,
                                    _vector)
from inv_certificate.records import Witness
from inv_certificate.plan_proof import (ADMIT_MARGIN, MAX_SEGMENTS, PLAN_STATUSES, Plan,
                                        PlanCertificate, _split, _step_refs, hold_certificates,
                                        plan_certificate, predict_states, steady_margin,
                                        zero_offset_reference)
from inv_certificate.plan_route import _graph, _route, warm_up

__all__ = ['PLAN_STATUSES', 'ADMIT_MARGIN', 'Plan', 'PlanCertificate', 'plan_transition',
           'plan_certificate', 'fallback_plan', 'hold_certificates', 'predict_states',
           'steady_margin', 'zero_offset_reference', 'warm_up', 'MAX_SEGMENTS',
           '_split', '_step_refs']

#: Planner: give up (``not_found``) after this many steps of plan.
MAX_PLAN_STEPS = 1000
#: Largest ``max_steps`` :func:`plan_transition` accepts (the governor does a batched
#: certificate walk per plan step: 10^4 steps is seconds of work).
PLAN_STEPS_LIMIT = 10 * MAX_PLAN_STEPS
#: Fallback: zero-offset steps tried before giving up.
MAX_FALLBACK_STEPS = 4000
_SUGGEST_MARGIN = 0.05        # V, like the admission node's suggestions
# The governor picks the furthest certified candidate, i.e. one at the edge of the
# certified set: it searches with this much more margin (V) so that the exact walk's
# rounding (a different summation order) cannot put the chosen plan below ADMIT_MARGIN.
_PLAN_SLACK = 1e-7
#: Margins (V) the nominal search runs with under a non-nominal plant model, in order (the
#: plan found is then proved under the model; a wider margin leaves room for the plants
#: of the box, or the delay, at the cost of longer plans).
_MODEL_SLACKS = (0.05, 0.15, 0.3, 0.6)

# fractions of the remaining route tried at each step (0 = stay is implicit)
_ALPHAS = np.unique(np.concatenate([np.arange(1, 9) / 8.0, 1.0 - 0.5 ** np.arange(1, 45, 2),
                                    0.5 ** np.arange(4, 45, 2)]))[::-1]
# the fan off the route: candidate c + beta (c - x) beside each route point c
_BETAS = np.array([0.25, 0.5, 1.0, 2.0])
# ... scored by the distance to the target of the state this many steps later under it
_LOOK = 3
# the fan's try is given up after this many steps (then route points only)
_FAN_STEPS = 200
# a move shorter than this fraction of the remaining route is not worth a segment
_STAY_FRACTION = 1e-3
# ... but at most this many steps in a row (a run of small moves is progress)
_MAX_STAYS = 4
# finish look-ahead: the _FINISH_TOP certified candidates nearest the target (3-step look)
# are each tried held 1.._FINISH steps then the target (the target held forever from the
# state reached, one batched walk); the earliest certified finish wins
_FINISH = 12
_FINISH_TOP = 16


# --------------------------------------------------------------------------- batched holds

class _Ctx:
    """Per-call loop data and the batched hold decision of the one walk.

    ``grid`` is the checked grid model of :func:`inv_certificate.certificate._grid_model`
    (or None: the box, no noise). Under a grid model a candidate reference at plan step
    ``k`` is accepted iff its hold from the predicted state ``x_k`` certifies under the
    hold's own model (:func:`_hold_assumptions`: the envelope seen from step ``k``, the
    noise, the state box at ``k``): exactly the hold certificate the Plan will carry. With
    an envelope only, the hold walk from ``x_k`` is also the piece of the plan's trajectory
    walk that the candidate adds (the band seen from ``k`` is the plan's band from ``k``).
    With noise the plan's own walk bounds the noise from step 0 (a radius summed through
    the loop) while the hold bounds it by the propagated state box; the exact proof of the
    plan checks the former, and should it refuse a plan the search accepted, the answer is
    ``not_found`` (never an unproved plan). Measured: on 150 noisy plans (five noise / box
    models, 30 targets) also requiring the plan's own model in the search changed no
    outcome, so the search does not pay a second walk for it.
    """

    def __init__(self, params, k, key, ts, slack=None, grid=None):
        self.params = params
        self.k = k
        self.key = key
        self.ts = ts
        self.ld = _loop(params, k, 'sampled', ts, key)
        self.eps = ADMIT_MARGIN + (_PLAN_SLACK if slack is None else slack)
        self.m = self.ld.step
        self.grid = grid
        self._hold_cache = {}
        self._box = None            # running state_box sums (see _state_box)
        self.noise_tail = None      # V: what the noise costs the steady state (walk's r_inf/vg_min)
        if grid is not None:
            vg_lo, vg_hi, rad = _grid_arrays(grid, self.ld, params, ts)
            if rad is not None:
                self.noise_tail = float(rad[-1]) / params.vg_min

    def _state_box(self, step):
        """``inv_certificate.envelope.state_box(params, ts, K, noise, step, x0_box or 0)``,
        the same floating-point operations in the same order, kept running over steps."""
        _, noise, x0_box, _ = self.grid
        if self._box is None or self._box[0] > step:
            nz = noise if noise is not None else SensorNoise()
            n = np.array([nz.p, nz.q])
            gb = discretise(self.params, self.ts).gamma_b
            m = closed_loop_matrix(self.params, self.k, self.ts)
            b0 = np.asarray(x0_box or (0.0, 0.0), dtype=float)
            bz = np.abs(self.k) @ n + np.array([2.0 * self.params.vg_max * nz.vg
                                                + nz.vg * nz.vg, 0.0])
            self._box = [0, np.zeros(2), np.eye(2), m, gb, bz, b0]
        st = self._box
        j, box, mp, m, gb, bz, b0 = st
        while j < step:
            box = box + np.abs(mp @ gb) @ bz
            mp = m @ mp
            j += 1
        st[0], st[1], st[2] = j, box, mp
        out = (box + np.abs(mp) @ b0) * (1.0 + 1e-9)
        return (float(out[0]), float(out[1]))

    def hold_model(self, step):
        """``(vg_lo, vg_hi, radius)`` of the hold certified at plan step ``step``."""
        got = self._hold_cache.get(step)
        if got is None:
            envelope, noise, x0_box, _ = self.grid
            box = self._state_box(step) if (noise is not None or x0_box is not None) else None
            g = _grid_model(shifted(envelope, step), noise, box, 'sampled')
            got = _grid_arrays(g, self.ld, self.params, self.ts)
            if len(self._hold_cache) > 4096:
                self._hold_cache.clear()
            self._hold_cache[step] = got
        return got

    def _ok(self, x0, cands, model):
        kw = {} if model is None else dict(zip(('vg_lo', 'vg_hi', 'radius'), model))
        return _walk.walk(self.ld, x0, cands[:, None, :], (0,), eps=self.eps, **kw).admitted

    def holds_ok(self, x, cands, step=0):
        """Bool (N,): each candidate reference (N, 2) held forever from state x (plan step
        ``step``) certified with margin >= ADMIT_MARGIN + slack under the hold's grid
        model at that step (one batched walk)."""
        cands = np.asarray(cands, dtype=float)
        x0 = np.broadcast_to(np.asarray(x, dtype=float), cands.shape)
        if self.grid is None:
            return self._ok(x0, cands, None)
        return self._ok(x0, cands, self.hold_model(step))

    def finish_and_holds(self, xs, target, x, cands):
        """Box model only: ``(_finish_ok(self, xs, target, .), holds_ok(x, cands))`` in one
        batched walk (a row's decision does not depend on the rows walked with it)."""
        n, lf, _ = xs.shape
        cands = np.asarray(cands, dtype=float)
        x0 = np.vstack([xs.reshape(-1, 2), np.broadcast_to(x, cands.shape)])
        refs = np.vstack([np.broadcast_to(target, (n * lf, 2)), cands])
        ok = _walk.walk(self.ld, x0, refs[:, None, :], (0,), eps=self.eps).admitted
        return ok[:n * lf].reshape(n, lf), ok[n * lf:]

    def holds_ok_many(self, xs, ref, step0=0):
        """Bool (N,): one reference held forever from each of the states (N, 2), row j at
        plan step ``step0 + j``. Under a grid model only a subset of rows is tried (every
        row up to 24, then about 8 % apart): False elsewhere."""
        ref = np.asarray(ref, dtype=float)
        xs = np.asarray(xs, dtype=float)
        if self.grid is None:
            return _walk.walk(self.ld, xs, ref[None, :], (0,), eps=self.eps).admitted
        out = np.zeros(len(xs), dtype=bool)
        j = 0
        while j < len(xs):
            if self.holds_ok(xs[j], ref[None, :], step0 + j)[0]:
                out[j] = True
                break
            j = j + 1 if j < 24 else int(j * 1.08) + 1
        return out


# --------------------------------------------------------------------------- governor

def _govern(ctx, x0, r0, path, max_steps, k0=0, fan=True):
    """Reference governor along a polyline, with a fan of candidates off it.

    At each step the candidates are ~49 points of the remaining route (fractions
    :data:`_ALPHAS`, the target first) and, for each, the points pushed beyond it away
    from the predicted state, ``c + beta (c - x)`` for ``beta`` in :data:`_BETAS` (a
    reference past the route point drives the state there faster). All are certified
    *held forever* from the predicted state in one batched walk (:meth:`_Ctx.holds_ok`);
    among the certified ones the target if it is one; else (finish look-ahead) the
    :data:`_FINISH_TOP` certified ones whose state :data:`_LOOK` steps later (held) is
    nearest the target are each tried held ``L = 1..``:data:`_FINISH` (12) steps then switched
    to the target: the target *held forever* from ``v + M^L (x - v)``, all in one batched
    walk (:func:`_finish_ok`); the candidate with the earliest certified finish becomes the
    reference (a tie: the one nearest the target three steps later). Once a finish at step
    ``F`` is known the reference in force is itself a candidate, later steps only look for
    a finish before ``F`` (else the reference stays), and a finish at ``k + 1`` or ``k + 2``
    is taken at once (nothing can beat it). Without any finish in reach: the candidate
    under which the state :data:`_LOOK` steps later (``v + M^3 (x - v)``, held) is nearest
    the target. A move shorter than :data:`_STAY_FRACTION` of the remaining route is not
    taken (the reference in force stays: already proved, and one hold certificate fewer),
    at most :data:`_MAX_STAYS` steps in a row. ``fan=False``: route points only, the
    furthest certified one, no finish look-ahead (the planner's second try when the greedy
    distance leads nowhere). Returns (segments, x_end) or None.

    The finish look-ahead is search only: the plan found is proved by
    :func:`plan_certificate` (trajectory and every hold) before it is returned.

    ``k0`` is the plan step of ``x0`` (after a fallback prefix); segment steps are
    relative to it.
    """
    seg_len = np.hypot(*np.diff(path, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(cum[-1])
    target = path[-1]
    x = np.asarray(x0, dtype=float).copy()
    sigma = 0.0
    cur = np.asarray(r0, dtype=float)
    segments = []
    m = ctx.m
    na = len(_ALPHAS)
    stays = 0
    m_look, m_fin_t = _powers(m)
    lf = _FINISH if fan else 0
    fin_at = None                              # a finish step known from an earlier step
    ahead = None                               # (x, cands, ok) walked one step ahead

    def candidates(x, with_cur):
        s_c = sigma + (total - sigma) * _ALPHAS
        route = np.column_stack([np.interp(s_c, cum, path[:, 0]),
                                 np.interp(s_c, cum, path[:, 1])])
        route[0] = target                      # alpha = 1 exactly
        if fan:
            cands = np.vstack([route, (route[None, :, :] + _BETAS[:, None, None]
                                       * (route - x)[None]).reshape(-1, 2)])
        else:
            cands = route
        if with_cur:                           # staying on the reference in force
            cands = np.vstack([cands, cur[None, :]])
        return s_c, cands

    for k in range(max_steps + 1):
        s_c, cands = candidates(x, k == 0 or fin_at is not None)
        if (ahead is not None and np.array_equal(ahead[0], x)
                and np.array_equal(ahead[1], cands)):
            ok = ahead[2]                      # walked with the last step's finish rows
        else:
            ok = ctx.holds_ok(x, cands, k0 + k)
        ahead = None
        hit = np.flatnonzero(ok)
        if hit.size and lf and not ok[0]:
            lf_k = lf if fin_at is None else min(lf, fin_at - k - 1)
            lf_k = min(lf_k, max_steps - k)    # the last switch stays <= max_steps
            ch = cands[hit]
            xn = ch + (x - ch) @ m_look.T
            dist = np.hypot(*(xn - target).T)
            if len(hit) > _FINISH_TOP:
                sub = np.argsort(dist, kind='stable')[:_FINISH_TOP]
            else:
                sub = np.arange(len(hit))
            if lf_k >= 1:
                xs = ch[sub, None, :] + ((x - ch[sub]) @ m_fin_t[:lf_k]).swapaxes(0, 1)
                if fin_at is not None and ctx.grid is None and k < max_steps:
                    # the reference in force is likely kept: walk the next step's
                    # candidates (from its state under it) with these finish rows (used
                    # only if the next step's state and candidates are exactly these)
                    xk = cur + m @ (x - cur)
                    ck = candidates(xk, True)[1]
                    fin, okk = ctx.finish_and_holds(xs, target, xk, ck)
                    ahead = (xk, ck, okk)
                else:
                    fin = _finish_ok(ctx, xs, target, k0 + k)      # (n_sub, lf_k)
                anyf = fin.any(axis=1)
            else:
                anyf = np.zeros(len(sub), dtype=bool)
            if anyf.any():
                lstar = np.where(anyf, fin.argmax(axis=1) + 1, lf + 1)
                best = int(lstar.min())
                tie = sub[lstar == best]
                jj = tie[np.argmin(dist[tie])]
                c = ch[jj]
                fin_at = k + best
            elif fin_at is not None:           # nothing finishes earlier: keep the reference
                c, best = cur, fin_at - k
            else:
                c = None
            if c is not None:
                if not (segments and np.array_equal(c, cur)):
                    segments.append((k, (float(c[0]), float(c[1]))))
                    cur = c
                if best <= 2:          # nothing can finish earlier than k + 2 now
                    segments.append((fin_at, (float(target[0]), float(target[1]))))
                    return segments, x
                x = cur + m @ (x - cur)
                continue
        if hit.size:
            if ok[0] or not fan:
                j = int(hit[0])                # alphas descend: the furthest certified
            else:
                xn = cands[hit] + (x - cands[hit]) @ m_look.T
                j = int(hit[np.argmin(np.hypot(*(xn - target).T))])
            small = (float(np.hypot(*(cands[j] - cur))) < _STAY_FRACTION * max(total - sigma, 1.0)
                     and stays < _MAX_STAYS)
            stays = stays + 1 if small else 0
            if j == 0 or not segments or not small:
                cur = cands[j]
                if j < na:                     # a route point: progress along the route
                    sigma = max(sigma, float(s_c[j]))
                segments.append((k, (float(cur[0]), float(cur[1]))))
                if j == 0:
                    return segments, x
        elif not segments:
            return None                        # nothing certified from x0 (not even r0)
        x = cur + m @ (x - cur)
    return None


_POWERS: dict = {}


def _powers(m):
    """``(M^3, [M^1.T .. M^12.T])`` of the loop matrix (by its bytes: the same values as
    computing them again; a few loops at a time, so the cache stays small)."""
    key = m.tobytes()
    got = _POWERS.get(key)
    if got is None:
        got = (np.linalg.matrix_power(m, _LOOK),
               np.array([np.linalg.matrix_power(m, j).T for j in range(1, _FINISH + 1)]))
        if len(_POWERS) >= 64:
            _POWERS.clear()
        _POWERS[key] = got
    return got


def _finish_ok(ctx, xs, target, step):
    """Bool (N, L): the target held forever from state xs[i, l] (plan step step + l + 1)."""
    n, lf, _ = xs.shape
    if ctx.grid is None:
        return ctx.holds_ok_many(xs.reshape(-1, 2), target).reshape(n, lf)
    out = np.zeros((n, lf), dtype=bool)
    for l in range(lf):
        out[:, l] = ctx.holds_ok(xs[:, l], np.broadcast_to(target, (n, 2)), step + l + 1)
    return out


def _fallback_prefix(ctx, x0, hold_refs):
    """Zero-offset steps from x0 until the hold of one of ``hold_refs`` certifies.

    Returns (prefix segments, n, x_n, ref) or None.
    """
    p = ctx.params
    if not (p.vg_min - p.u_min >= ADMIT_MARGIN and p.u_max - p.vg_max >= ADMIT_MARGIN):
        return None
    try:
        zero_offset_reference(p, x0, ctx.k)
    except CertificateError:
        return None
    phi = _phi(p, ctx.ts)
    n_max = MAX_FALLBACK_STEPS
    xs = np.empty((n_max + 1, 2))
    xs[0] = x0
    for j in range(n_max):                     # x+ = phi x (exact, any V_G)
        xs[j + 1] = phi @ xs[j]
    for ref in hold_refs:
        ok = ctx.holds_ok_many(xs, ref)
        hit = np.flatnonzero(ok)
        if hit.size:
            n = int(hit[0])
            z = zero_offset_reference(p, xs[:n], ctx.k) if n else np.zeros((0, 2))
            segs = [(j, (float(z[j, 0]), float(z[j, 1]))) for j in range(n)]
            return segs, n, xs[n], np.asarray(ref, dtype=float)
    return None


def _phi(params, ts):
    return discretise(params, ts).phi


@_guarded
def fallback_plan(params: PlantParams, x0, gain, *, ts: float = 1e-3, hold=None,
                  envelope=None, uncertainty=None, delay: int = 0) -> Plan:
    """The proved fallback from a state where nothing else verifies.

    Zero-offset references ``v_k = (F + K)^-1 K x_k`` (U = V_G exactly at each
    of those steps; the state evolves as ``x_{k+1} = phi x_k``) until the hold
    of ``hold`` (default: the origin) certifies from the state reached; then
    that hold. Every step is proved by :func:`plan_certificate`.

    Returns
    -------
    Plan
        status ``'planned'`` (``'direct'`` if the hold certifies at once) or
        ``'not_found'`` when the fallback is not available (the grid-voltage
        band is not inside the voltage limits with margin, or F + K is
        singular) or the hold never certifies.

    envelope, uncertainty, delay
        The model the fallback is proved under (default: the nominal plant, the V_G box:
        the fallback above, bit-identical). The references are the nominal fallback's
        (zero offset for the nominal plant's predicted states: only there is U = V_G
        exact), and :func:`plan_certificate` proves that schedule under the model (every
        plant of the box from its switch sets, or the delayed loop); ``'not_found'`` when
        that proof does not verify.

    Raises
    ------
    CertificateError
        Bad state, hold, gain or ts; never any other exception.
    """
    t0 = time.perf_counter()
    _check_params(params)
    ts = _check_ts(ts)
    x0 = _vector('x0', x0)
    k, key = _gain(gain)
    unc, delay = _check_model(uncertainty, delay, 'sampled', envelope, None, None, params)
    ctx = _Ctx(params, k, key, ts)
    refs = [np.zeros(2)] if hold is None else [_vector('hold', hold), np.zeros(2)]
    got = _fallback_prefix(ctx, x0, refs)
    tgt = tuple(map(float, refs[0]))
    common = dict(target=tgt, x0=(float(x0[0]), float(x0[1])),
                  gain=tuple(map(tuple, k.tolist())), ts=ts, params=params)
    if got is None:
        return Plan(status='not_found', segments=(), duration_steps=0,
                    reason='no proved fallback: the grid-voltage band is not inside the '
                           'voltage limits with margin, F + K is singular, or no hold certifies '
                           f'within {MAX_FALLBACK_STEPS} zero-offset steps',
                    compute_time_s=time.perf_counter() - t0, certificate=None, **common)
    segs, n, _, ref = got
    segs = segs + [(n, (float(ref[0]), float(ref[1])))]
    model = {} if unc is None and not delay and envelope is None else dict(
        envelope=envelope, uncertainty=unc, delay=delay)
    cert = plan_certificate(params, segs, x0, k, ts, fallback_steps=n, **model)
    status = 'direct' if n == 0 else 'planned'
    if not cert.verified:
        status = 'not_found'
    reason = (f'fallback: {n} zero-offset step(s) (U = V_G) then hold {tuple(map(float, ref))}; '
              + cert.reason)
    return Plan(status=status, segments=cert.segments if status != 'not_found' else (),
                duration_steps=n, reason=reason, compute_time_s=time.perf_counter() - t0,
                certificate=cert, **{**common, 'target': tuple(map(float, ref))})


# --------------------------------------------------------------------------- plan_transition

def _flag(name, v):
    if not isinstance(v, (bool, np.bool_)):
        raise CertificateError(f'{name} must be True or False, got {type(v).__name__} {v!r:.40}')
    return bool(v)


def _nearest_admissible(params, target, margin):
    """Nearest point with steady margin >= margin (approximately: grid, then bisection)."""
    g = _graph(params)
    cand = g.nodes if len(g.nodes) else None
    if cand is None:
        return None
    j = int(np.argmin(np.hypot(*(cand - target).T)))
    a, b = np.asarray(target, dtype=float), cand[j]
    if steady_margin(params, b[None, :])[0] < margin:
        return None
    # bisection on the segment target -> node for the first point with the margin
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if steady_margin(params, (a + mid * (b - a))[None, :])[0] >= margin:
            hi = mid
        else:
            lo = mid
    return a + hi * (b - a)


@_guarded
def plan_transition(params: PlantParams, target, x0, gain, *, ts: float = 1e-3,
                    reference=None, max_steps: int = MAX_PLAN_STEPS,
                    suggest: bool = True, envelope=None, noise=None, x0_box=None,
                    uncertainty=None, delay: int = 0) -> Plan:
    """Plan a certified transition to ``target`` from state ``x0``.

    Parameters
    ----------
    params : PlantParams
    target : array_like, shape (2,)
        Wanted reference [P, Q] (W, var).
    x0 : array_like, shape (2,)
        State at the plan's step 0 (the first command). To have the plan ready
        before it starts, predict it: ``x0 = predict_states(params, ((0, v),),
        x_now, gain, ts=ts, steps=lead)[-1]`` with ``v`` the reference in force
        and ``lead`` the steps until the plan starts.
    gain : array_like (2, 2)
    ts : float
        Sample period, s.
    reference : array_like, shape (2,), optional
        The reference in force at x0 (default: x0, i.e. at rest). The route
        starts there.
    max_steps : int
        Give up (``not_found``) if the last switch would be later than this.
    suggest : bool
        For an unreachable target, also plan to the nearest steady-admissible
        point (``Plan.suggestion``).
    envelope, noise, x0_box
        The grid model (as for :func:`inv_certificate.certify`). The search runs
        under it: each candidate reference at plan step k is certified under the
        model of the hold the Plan will carry from step k (the envelope seen from
        step k, the noise, the state box propagated to k), so a narrower envelope
        gives shorter plans and more ``'direct'`` answers, and noise is planned
        for, not only proved. The plan found is then proved exactly under these
        assumptions by :func:`plan_certificate` (should that proof refuse it:
        ``not_found``, with the reason). A target whose steady state has less
        margin than the noise costs there is ``not_found`` at once.
    uncertainty, delay
        The plant model, as for :func:`inv_certificate.certify` (default: the nominal
        plant, no delay: the search above, bit-identical). Under a non-nominal model
        the one-step plan first (``'direct'`` when :func:`plan_certificate` proves it
        under the model), else the plan the nominal search finds, proved under the
        model (``'planned'`` when that proof verifies, holds included), else
        ``'not_found'`` with both reasons; with ``delay=1`` the reference in force must
        be ``x0`` (the command in force before step 0 is the one holding it).

    Returns
    -------
    Plan

    Raises
    ------
    CertificateError
        Bad input (``max_steps`` not an integer in ``[0, PLAN_STEPS_LIMIT]``, ``suggest``
        not a bool, a bad target, state, reference, ts or grid model) or a gain that does
        not stabilise the sampled loop; never any other exception.
    """
    t0 = time.perf_counter()
    _check_params(params)
    ts = _check_ts(ts)
    max_steps = checks.integer('max_steps', max_steps, error=CertificateError, lo=0,
                               hi=PLAN_STEPS_LIMIT)
    suggest = _flag('suggest', suggest)
    tgt = _vector('target', target)
    x0 = _vector('x0', x0)
    r0 = x0.copy() if reference is None else _vector('reference', reference)
    k, key = _gain(gain)
    gkw = dict(envelope=envelope, noise=noise, x0_box=x0_box)
    unc, delay = _check_model(uncertainty, delay, 'sampled', envelope, noise, x0_box, params)
    if unc is not None or delay:
        return _model_transition(params, tgt, x0, r0, k, ts, envelope, unc, delay, t0,
                                 max_steps, reference, noise, x0_box)
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
        grid = _grid_model(envelope, noise, x0_box, 'sampled')    # refuse bad input now
        if grid[0] is None and grid[1] is None and grid[2] is None:
            grid = None
    t_margin = float(steady_margin(params, tgt[None, :])[0])
    slack = _PLAN_SLACK if t_margin >= ADMIT_MARGIN + 4 * _PLAN_SLACK else \
        max(0.25 * (t_margin - ADMIT_MARGIN), 0.0)
    ctx = _Ctx(params, k, key, ts, slack, grid)
    kt = tuple(map(tuple, k.tolist()))
    common = dict(target=(float(tgt[0]), float(tgt[1])), x0=(float(x0[0]), float(x0[1])),
                  gain=kt, ts=ts, params=params)

    def done(status, segments, reason, cert, suggestion=None, duration=0):
        return Plan(status=status, segments=tuple(segments), duration_steps=int(duration),
                    reason=reason, compute_time_s=time.perf_counter() - t0, certificate=cert,
                    suggestion=suggestion, **common)

    if t_margin < ADMIT_MARGIN:
        sc = certify(params, tgt, x0, k, ts=ts, mode='steady')
        if sc.witness is None:     # margin in (0, ADMIT_MARGIN): the steady extreme is the witness
            lim = 'lower' if sc.margin_lower < sc.margin_upper else 'upper'
            u = sc.steady_u_min if lim == 'lower' else sc.steady_u_max
            sc = replace(sc, admitted=False, witness=Witness(None, None, sc.binding.vg, u, lim))
        sug = None
        if suggest:
            near = _nearest_admissible(params, tgt, _SUGGEST_MARGIN)
            if near is not None:
                sug = plan_transition(params, near, x0, k, ts=ts, reference=reference,
                                      max_steps=max_steps, suggest=False, **gkw)
                if sug.status not in ('direct', 'planned'):
                    sug = None
        w = sc.witness
        reason = (f'unreachable: the target has no steady-state margin of {ADMIT_MARGIN:g} V: '
                  f'in steady state with V_G at {w.vg:.2f} V the inverter voltage would be '
                  f'{w.u:.4f} V ({w.limit} limit); no controller converging to it can hold it')
        if sug is not None:
            reason += (f'; nearest steady-admissible point ({sug.target[0]:.1f}, '
                       f'{sug.target[1]:.1f}) is reachable with a plan of '
                       f'{sug.duration_steps} step(s)')
        return done('unreachable', (), reason, sc, sug)

    if ctx.noise_tail is not None and t_margin - ctx.noise_tail < ADMIT_MARGIN:
        one = certify(params, tgt, x0, k, ts=ts, **gkw)
        return done('not_found', (), f'no plan: under the sensor-noise bound the target\'s '
                    f'steady state keeps only {t_margin - ctx.noise_tail:.3g} V of margin '
                    f'(noise costs {ctx.noise_tail:.3g} V in steady state; the target is '
                    f'steady-admissible without noise); one step: {one.reason}', one)
    segments = None
    fb = 0
    path = _route(params, r0, tgt)
    if path is not None:
        got = _govern(ctx, x0, r0, path, min(max_steps, _FAN_STEPS))
        if got is None:
            got = _govern(ctx, x0, r0, path, max_steps, fan=False)
        if got is not None:
            segments = got[0]
    if segments is None:
        # nothing certified from x0 along the route: the proved fallback first
        pre = _fallback_prefix(ctx, x0, [r0, tgt, np.zeros(2)])
        if pre is not None:
            psegs, n, xn, ref = pre
            path = _route(params, ref, tgt)
            if path is not None and n <= max_steps:
                got = _govern(ctx, xn, ref, path, min(max_steps - n, _FAN_STEPS), n)
                if got is None:
                    got = _govern(ctx, xn, ref, path, max_steps - n, n, fan=False)
                if got is not None:
                    segments = psegs + [(n + s, v) for s, v in got[0]]
                    fb = n
    if segments is None:
        one = certify(params, tgt, x0, k, ts=ts, **gkw)
        return done('not_found', (), f'no plan found within {max_steps} steps (the target '
                    f'is steady-admissible); one step: {one.reason}', one)
    cert = plan_certificate(params, segments, x0, k, ts, fallback_steps=fb, **gkw)
    if not cert.verified:          # the search's proof and the exact proof disagree: refuse
        return done('not_found', (), 'planner result did not verify: ' + cert.reason, cert)
    status = 'direct' if len(segments) == 1 else 'planned'
    dur = int(segments[-1][0])
    what = 'one step' if status == 'direct' else (
        f'{len(segments)} segments, last switch at step {dur} ({dur * ts * 1e3:.1f} ms)'
        + (f', starting with {fb} zero-offset fallback step(s)' if fb else ''))
    return done(status, cert.segments, f'{status}: {what}; {cert.reason}', cert, duration=dur)


def _model_transition(params, tgt, x0, r0, k, ts, envelope, unc, delay, t0, max_steps,
                      reference, noise=None, x0_box=None) -> Plan:
    """:func:`plan_transition` under a non-nominal plant model: the one-step plan, else the
    plan searched under the nominal model (same envelope, noise and box around x0) and
    proved under this one by :func:`plan_certificate` (the proof decides; the search only
    proposes)."""
    if delay and not np.array_equal(r0, x0):
        raise CertificateError('delay=1: the reference in force must be x0 (the command in '
                               'force before step 0 is the one holding it) in this version; '
                               'refused')
    ref = (float(tgt[0]), float(tgt[1]))
    kt = tuple(map(tuple, k.tolist()))
    model = dict(envelope=envelope, noise=noise, x0_box=x0_box, uncertainty=unc, delay=delay)
    cert = plan_certificate(params, ((0, ref),), x0, k, ts, **model)

    def out(status, segments, duration, reason, c):
        return Plan(status=status, segments=segments, duration_steps=duration, reason=reason,
                    target=ref, x0=(float(x0[0]), float(x0[1])), gain=kt, ts=ts,
                    params=params, compute_time_s=time.perf_counter() - t0, certificate=c)

    if cert.verified:
        return out('direct', cert.segments, 0, f'direct: one step; {cert.reason}', cert)
    one = cert
    why = 'no plan of the search under a margin verified'
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
        grid = _grid_model(envelope, noise, x0_box, 'sampled')
        if grid[0] is None and grid[1] is None and grid[2] is None:
            grid = None
    _, key = _gain(k)
    t_margin = float(steady_margin(params, tgt[None, :])[0])
    path = _route(params, r0, tgt)
    for slack in _MODEL_SLACKS:
        if path is None or t_margin < ADMIT_MARGIN + slack:
            break
        ctx = _Ctx(params, k, key, ts, slack, grid)
        got = _govern(ctx, x0, r0, path, min(max_steps, _FAN_STEPS))
        if got is None:
            got = _govern(ctx, x0, r0, path, max_steps, fan=False)
        if got is None or len(got[0]) < 2:
            continue
        cert = plan_certificate(params, got[0], x0, k, ts, **model)
        if cert.verified:
            dur = int(cert.segments[-1][0])
            return out('planned', cert.segments, dur,
                       f'planned: {len(cert.segments)} segments, last switch at step {dur} '
                       f'({dur * ts * 1e3:.1f} ms), searched under the nominal model with a '
                       f'{slack:g} V margin and proved under this one; {cert.reason}', cert)
        why = f'the plan searched with a {slack:g} V margin is not proved: {cert.reason}'
    return out('not_found', (), 0, f'no plan: {why}; one step: {one.reason}', one)

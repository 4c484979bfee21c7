"""Certified transition plans: a reference governor with an exact proof (ROS-free).

A *plan* is a schedule of references ``v_j`` (W, var) in force for the commands
of steps ``start_j <= k < start_{j+1}`` (steps relative to the plan's start;
step 0 is the first command, computed from ``x0``). The command at step k is
inv_core's law with the measured state and the reference in force,
``u_k = -K (x_k - v) - B^-1 A v - B^-1 E d_k``, so with ``e_k = x_k - v`` and
``M = phi - gamma B K`` (sampled loop, ZOH, V_G held over each period)::

    x_{k+1} = v + M (x_k - v)               (whatever V_G does)
    w_k     = w_inf(v) - K (x_k - v)         (offset, V^2), u_k = w_k + [d_k, 0]

At a switch x is continuous and only v jumps. :func:`plan_certificate` walks
that schedule step by step with the closed-form worst case over V_G at every
step (mode ``sampled`` semantics), and after the last switch the usual walk of
the sampled certificate with its Lyapunov tail: the exact proof of the plan.

Safety invariant (Gilbert and Kolmanovsky's reference governor): every
segment's reference is also certified *held forever* from the predicted state
at its switch (the hold certificates), so a plan can be stopped at any switch
by holding the reference in force.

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
from collections import OrderedDict
from dataclasses import dataclass, fields, replace

import numpy as np

from inv_core import PlantParams, checks, discretise, feedforward_offset

from inv_certificate import _walk
from inv_certificate.certificate import (EPS, Binding, Certificate, CertificateError, Witness,
                                         X_MAX, _check_margin, _check_params, _check_ts, _gain,
                                         _guarded, _loop,
                                         _plain, _vector, certify, steady_state_voltage)

__all__ = ['PLAN_STATUSES', 'ADMIT_MARGIN', 'Plan', 'PlanCertificate', 'plan_transition',
           'plan_certificate', 'fallback_plan', 'hold_certificates', 'predict_states',
           'steady_margin', 'zero_offset_reference', 'warm_up']

#: The statuses of a :class:`Plan`.
PLAN_STATUSES = ('direct', 'planned', 'unreachable', 'not_found')
#: A proof admits only with a margin of at least this much to both limits (V): the
#: certificate's one decision margin.
ADMIT_MARGIN = EPS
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


# --------------------------------------------------------------------------- data

@dataclass(frozen=True)
class PlanCertificate(Certificate):
    """The exact proof of a plan: a :class:`Certificate` of the whole schedule.

    Same fields as a Certificate (``mode`` is ``'sampled'``, ``x_ref`` the
    last reference, ``binding``/``witness`` steps are plan steps), plus:

    Attributes
    ----------
    segments : tuple of (int, (float, float))
        The schedule proved.
    switch_states : tuple of (float, float)
        Predicted state [P, Q] (W, var) at each switch (the state the
        controller should measure there).
    holds : tuple of Certificate
        Each segment's reference held forever from its switch state (mode
        sampled); empty if not computed.
    holds_admitted : bool
        Every hold certificate admits with margins >= its ``margin``.
    fallback_steps : int
        Leading one-step segments that are zero-offset fallback references
        (their safety rule is the fallback's, not a hold).
    """

    segments: tuple = ()
    switch_states: tuple = ()
    holds: tuple = ()
    holds_admitted: bool = False
    fallback_steps: int = 0

    @property
    def verified(self) -> bool:
        """Trajectory proved and every non-fallback hold certified."""
        if not self.admitted:
            return False
        return all(_hold_ok(h) for h in self.holds[self.fallback_steps:])

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = [h.to_dict() for h in v] if f.name == 'holds' else _plain(v)
        out['verified'] = self.verified
        return out


@dataclass(frozen=True)
class Plan:
    """A planned transition to ``target`` and its proof.

    Attributes
    ----------
    status : str
        ``'direct'`` (one segment: the target in one step), ``'planned'``,
        ``'unreachable'`` (the target is not steady-admissible; ``certificate``
        is its steady certificate with the witness) or ``'not_found'`` (the
        target is steady-admissible but no plan was found; ``certificate`` is
        the one-step certificate of the target, rejected).
    target, x0 : (float, float)
        Target reference and state at the plan's step 0 (W, var).
    segments : tuple of (int, (float, float))
        ``(start_step, (P_ref, Q_ref))``, first at 0, last = target (empty
        unless direct/planned).
    duration_steps : int
        Step of the last switch (0 for direct).
    reason : str
    compute_time_s : float
    certificate : Certificate or PlanCertificate
    suggestion : Plan or None
        Unreachable only: a plan to the nearest steady-admissible point (with
        a 0.05 V margin), if one was found.
    gain, ts, params
        Loop the plan is for.
    """

    status: str
    target: tuple
    x0: tuple
    segments: tuple
    duration_steps: int
    reason: str
    compute_time_s: float
    certificate: Certificate | None
    gain: tuple
    ts: float
    params: PlantParams
    suggestion: 'Plan | None' = None

    @property
    def admitted(self) -> bool:
        """A proved plan (direct or planned) whose certificate verifies."""
        return (self.status in ('direct', 'planned') and isinstance(self.certificate, PlanCertificate)
                and self.certificate.verified)

    @property
    def holds(self) -> tuple:
        c = self.certificate
        return c.holds if isinstance(c, PlanCertificate) else ()

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ('certificate', 'suggestion'):
                out[f.name] = None if v is None else v.to_dict()
            else:
                out[f.name] = _plain(v)
        out['admitted'] = self.admitted
        return out


def _hold_ok(c: Certificate) -> bool:
    m = c.margin
    return bool(c.admitted and c.margin_lower >= m and c.margin_upper >= m)


# --------------------------------------------------------------------------- helpers

def steady_margin(params: PlantParams, refs) -> np.ndarray:
    """Steady-state margin ``min(U_lo - u_min, u_max - U_hi)`` (V) of references (..., 2)."""
    lo, hi = steady_state_voltage(params, np.asarray(refs, dtype=float))
    return np.minimum(lo - params.u_min, params.u_max - hi)


@_guarded
def predict_states(params: PlantParams, segments, x0, gain, *, ts: float = 1e-3, steps=None):
    """Predicted states (n+1, 2) of a schedule: ``x_{k+1} = v + M (x_k - v)``.

    ``steps`` defaults to the last switch (so the last row is the state at the
    last switch). Use it to certify a plan from the state at a later start
    step: ``predict_states(params, ((0, v_now),), x_now, K, steps=lead)[-1]``.

    Raises
    ------
    CertificateError
        Bad segments, state, gain or ts (as :func:`plan_certificate`), ``steps`` not an
        integer in ``[0, 2^20]`` (an integral float is accepted, ``1e9 + 1`` and ``2.5``
        are not); never any other exception.
    """
    _check_params(params)
    ts = _check_ts(ts)
    k, key = _gain(gain)
    ld = _loop(params, k, 'sampled', ts, key)
    starts, refs = _split(segments)
    n = int(starts[-1]) if steps is None else checks.integer(
        'steps', steps, error=CertificateError, lo=0, hi=_walk.MAX_STEPS)
    return _states(ld.step, _vector('x0', x0), _step_refs(starts, refs, n))


def zero_offset_reference(params: PlantParams, x, gain) -> np.ndarray:
    """The reference ``v = (F + K)^-1 K x`` whose command has zero offset (u = [d, 0]).

    Raises CertificateError if ``F + K`` is singular (``F = -B^-1 A``).
    """
    k, _ = _gain(gain)
    f = feedforward_offset(params, np.eye(2)).T          # w_inf = F v
    a = f + k
    if abs(np.linalg.det(a)) < 1e-12 * max(1.0, np.linalg.norm(a) ** 2):
        raise CertificateError(f'F + K is singular for K={k.tolist()}: no zero-offset reference')
    return np.linalg.solve(a, k @ np.asarray(x, dtype=float).T).T


#: Most segments a plan may have (a segment per step of the longest plan is far less).
MAX_SEGMENTS = 1 << 16


def _split(segments):
    err = CertificateError
    form = 'segments must be ((start_step, (P_ref, Q_ref)), ...)'
    if isinstance(segments, (str, bytes, dict, set)) or not hasattr(segments, '__len__'):
        raise err(f'{form}, got {type(segments).__name__}')
    if len(segments) > MAX_SEGMENTS:
        raise err(f'a plan has at most {MAX_SEGMENTS} segments, got {len(segments)}')
    segs = []
    for i, seg in enumerate(segments):
        try:
            s, v = seg
            if isinstance(v, (str, bytes)) or len(v) != 2:
                raise ValueError
            p, q = v
        except (TypeError, ValueError):
            raise err(f'{form}; segment {i} is {seg!r:.60}') from None
        s = checks.integer(f'segment {i} start step', s, error=err, lo=0,
                           hi=_walk.MAX_STEPS)
        p = checks.real(f'segment {i} P_ref', p, error=err, unit='W', lo=-X_MAX, hi=X_MAX)
        q = checks.real(f'segment {i} Q_ref', q, error=err, unit='var', lo=-X_MAX, hi=X_MAX)
        segs.append((s, (p, q)))
    if not segs:
        raise CertificateError('a plan needs at least one segment')
    starts = np.array([s for s, _ in segs], dtype=np.int64)
    refs = np.array([v for _, v in segs], dtype=float)
    if starts[0] != 0:
        raise CertificateError(f'the first segment must start at step 0, got {int(starts[0])}')
    if np.any(np.diff(starts) <= 0):
        raise CertificateError(f'segment start steps must increase strictly, got {starts.tolist()}')
    return starts, refs


def _step_refs(starts, refs, n):
    """Reference in force at each step 0..n-1, shape (n, 2)."""
    idx = np.searchsorted(starts, np.arange(n), side='right') - 1
    return refs[idx]


def _states(m, x0, step_refs):
    """States x_0..x_n under per-step references (n, 2): x+ = v + M (x - v)."""
    n = len(step_refs)
    out = np.empty((n + 1, 2))
    out[0] = x0
    m00, m01, m10, m11 = (float(v) for v in m.ravel())
    p, q = float(x0[0]), float(x0[1])
    for j in range(n):
        a, b = step_refs[j]
        ep, eq = p - a, q - b
        p, q = a + m00 * ep + m01 * eq, b + m10 * ep + m11 * eq
        out[j + 1, 0] = p
        out[j + 1, 1] = q
    return out


# --------------------------------------------------------------------------- the walk

def _schedule_walk(ld, x0, starts, refs, grid=None, eps=EPS):
    """The certificate's one walk (:func:`inv_certificate._walk.walk`) over a schedule.

    Every step of every segment with the closed-form worst case over V_G, then the
    tail after the last switch; extremes exact (``extremes=True``). Also returns the
    predicted states up to the last switch (for the hold certificates).
    """
    vg_lo = vg_hi = rad = None
    if grid is not None:       # the grid envelope / sensor noise (inv_certificate.envelope)
        from inv_certificate.certificate import _grid_arrays
        vg_lo, vg_hi, rad = _grid_arrays(grid, ld, ld.params, ld.ts)
    res = _walk.walk(ld, np.asarray(x0, dtype=float)[None, :], refs, tuple(int(v) for v in starts),
                     vg_lo=vg_lo, vg_hi=vg_hi, radius=rad, extremes=True, eps=eps)
    n = int(starts[-1])
    xs = _states(ld.step, x0, _step_refs(starts, refs, n))
    s_lo, s_vg_lo, s_hi, s_vg_hi = _walk.steady_one(ld, float(refs[-1][0]), float(refs[-1][1]))
    if rad is not None:         # the steady state as the walk judged it (noise tail)
        nt = float(res.noise_tail[0])
        s_lo, s_hi = s_lo - nt, s_hi + nt
    g = lambda a: a[0].item() if hasattr(a[0], 'item') else a[0]      # noqa: E731
    return dict(admitted=bool(g(res.admitted)), why=int(g(res.why)), hi=float(g(res.hi)),
                hi_k=int(g(res.hi_step)), hi_vg=float(g(res.hi_vg)), lo=float(g(res.lo)),
                lo_k=int(g(res.lo_step)), lo_vg=float(g(res.lo_vg)), tail=float(g(res.tail)),
                steps=int(g(res.steps)), capped=bool(g(res.capped)), s_lo=s_lo, s_hi=s_hi,
                s_vg_lo=s_vg_lo, s_vg_hi=s_vg_hi, states=xs)


# --------------------------------------------------------------------------- plan_certificate

@_guarded
def plan_certificate(params: PlantParams, segments, x0, gain, ts: float = 1e-3, *,
                     holds: bool = True, fallback_steps: int = 0, envelope=None, noise=None,
                     x0_box=None, margin=None) -> PlanCertificate:
    """The exact sampled-mode proof of a given plan.

    Parameters
    ----------
    params : PlantParams
    segments : sequence of (int, (float, float))
        ``(start_step, (P_ref, Q_ref))``, first at step 0, start steps strictly
        increasing; the last reference is held forever.
    x0 : array_like, shape (2,)
        State [P, Q] (W, var) at step 0 (the first command is computed from it).
    gain : array_like (2, 2)
    ts : float
        Sample period, s.
    holds : bool
        Also certify each segment's reference held forever from its switch
        state (the reference governor's invariant); this is what the
        controller re-verifies at a switch, with ``x0`` its measured state and
        the remaining segments shifted to start at 0.
    fallback_steps : int
        Leading one-step zero-offset segments (see :func:`fallback_plan`):
        their holds are not required by :attr:`PlanCertificate.verified`.
    envelope, noise, x0_box
        As for :func:`inv_certificate.certify` (step 0 of the envelope is the
        plan's step 0). Each hold is certified under the same envelope seen from
        its switch, the same noise, and a box around its predicted switch state
        bounding the noise's effect (:func:`inv_certificate.envelope.state_box`).
    margin : float, optional
        The decision margin (V), as for :func:`inv_certificate.certify`
        (default :data:`ADMIT_MARGIN`); the holds use the same.

    Returns
    -------
    PlanCertificate
        ``admitted`` iff every step of every segment and the tail keeps U in
        the limits for every V_G in bounds, with a margin of at least
        ``margin`` (default :data:`ADMIT_MARGIN`, V) to both limits.

    Raises
    ------
    CertificateError
        Bad segments (start steps not integers in ``[0, 2^20]``, e.g. ``2.7``, ``inf``,
        ``1e200``, never truncated; not strictly increasing from 0; references not finite
        real numbers within ``X_MAX``), state, ts, margin, ``fallback_steps`` or a gain
        that does not stabilise the loop; never any other exception.
    """
    t_start = time.perf_counter()
    _check_params(params)
    ts = _check_ts(ts)
    eps = _check_margin(margin)
    x0 = _vector('x0', x0)
    k, key = _gain(gain)
    ld = _loop(params, k, 'sampled', ts, key)
    starts, refs = _split(segments)
    fb = checks.integer('fallback_steps', fallback_steps, error=CertificateError, lo=0,
                        hi=len(starts) - 1)
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
        from inv_certificate.certificate import _grid_model
        grid = _grid_model(envelope, noise, x0_box, 'sampled')
        if grid[0] is None and grid[1] is None and grid[2] is None:
            grid = None
    r = _schedule_walk(ld, x0, starts, refs, grid, eps)
    cert = _assemble(params, ld, r, k, ts, x0, refs[-1], starts, refs, t_start, eps)
    if grid is not None:
        cert = replace(cert, **grid[3])
    hold_certs = ()
    if holds:
        xs = r['states']
        hold_certs = tuple(certify(params, refs[j], xs[starts[j]], k, ts=ts, margin=eps,
                                   **_hold_assumptions(grid, params, ts, k, starts[j]))
                           for j in range(len(starts)))
    segs = tuple((int(s), (float(v[0]), float(v[1]))) for s, v in zip(starts, refs))
    sw = tuple((float(r['states'][s][0]), float(r['states'][s][1])) for s in starts)
    return replace(cert, segments=segs, switch_states=sw, holds=hold_certs,
                   holds_admitted=bool(hold_certs) and all(_hold_ok(h) for h in hold_certs),
                   fallback_steps=fb, compute_time_s=time.perf_counter() - t_start)


def _hold_assumptions(grid, params, ts, k, step) -> dict:
    """The grid model of a hold certified from the switch state at ``step``."""
    if grid is None:
        return {}
    from inv_certificate.envelope import shifted, state_box
    envelope, noise, x0_box, _ = grid
    out = {}
    if envelope is not None:
        out['envelope'] = shifted(envelope, step)
    if noise is not None or x0_box is not None:
        if noise is not None:
            out['noise'] = noise
        out['x0_box'] = state_box(params, ts, k, noise, step, x0_box or (0.0, 0.0))
    return out


def _assemble(params, ld, r, k, ts, x0, last_ref, starts, refs, t_start,
              eps=EPS) -> PlanCertificate:
    hi, lo, tail = r['hi'], r['lo'], r['tail']
    s_lo, s_hi = r['s_lo'], r['s_hi']
    u_max_worst = max(hi, s_hi)
    u_min_worst = min(lo, s_lo)
    b_hi = (Binding(r['hi_k'], r['hi_k'] * ts, r['hi_vg'], 'upper') if hi >= s_hi - 1e-12
            else Binding(None, None, r['s_vg_hi'], 'upper'))
    b_lo = (Binding(r['lo_k'], r['lo_k'] * ts, r['lo_vg'], 'lower') if lo <= s_lo + 1e-12
            else Binding(None, None, r['s_vg_lo'], 'lower'))
    m_lo, m_hi = u_min_worst - params.u_min, params.u_max - u_max_worst
    binding = b_lo if m_lo < m_hi else b_hi
    admitted = r['admitted']           # the walk's one decision rule (EPS, tail included)
    witness = None
    n_sw = len(starts) - 1
    if admitted:
        side, m = ('lower', m_lo) if binding is b_lo else ('upper', m_hi)
        where = ('in steady state' if binding.step is None
                 else f'at plan step {binding.step} ({binding.step * ts * 1e3:.1f} ms)')
        reason = (f'plan proved: {n_sw + 1} segment(s), last switch at step {int(starts[-1])}; '
                  f'for every V_G in [{params.vg_min:.2f}, {params.vg_max:.2f}] V held per step '
                  f'the inverter voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V '
                  f'(limits [{params.u_min:.2f}, {params.u_max:.2f}] V); closest: {m:.3f} V from '
                  f'the {side} limit {where} with V_G = {binding.vg:.2f} V')
    else:
        v_hi, v_lo = hi - params.u_max, params.u_min - lo
        if max(v_hi, v_lo) > -eps:
            if v_hi >= v_lo:
                witness = Witness(r['hi_k'], r['hi_k'] * ts, r['hi_vg'], hi, 'upper')
                words = f'reach {hi:.4f} V, above the {params.u_max:.2f} V upper limit'
            else:
                witness = Witness(r['lo_k'], r['lo_k'] * ts, r['lo_vg'], lo, 'lower')
                words = f'fall to {lo:.4f} V, below the {params.u_min:.2f} V lower limit'
            reason = (f'plan rejected: at plan step {witness.step} ({witness.time * 1e3:.1f} ms) '
                      f'with V_G held at {witness.vg:.2f} V the inverter voltage would {words}')
            if max(v_hi, v_lo) <= 0.0:
                reason += f' (within the {eps:g} V admission margin)'
        elif min(params.u_max - s_hi, s_lo - params.u_min) < eps:
            lim = 'upper' if params.u_max - s_hi <= s_lo - params.u_min else 'lower'
            u_s, vg_s = (s_hi, r['s_vg_hi']) if lim == 'upper' else (s_lo, r['s_vg_lo'])
            witness = Witness(None, None, vg_s, u_s, lim)
            reason = (f'plan rejected: the last reference {tuple(map(float, last_ref))} has no '
                      f'margin of {eps:g} V in steady state (U = {u_s:.6f} V at '
                      f'V_G = {vg_s:.2f} V)')
        else:
            reason = (f'plan rejected (conservatively): the tail bound {tail:.3g} V after '
                      f'{r["steps"]} steps exceeds the margin left')
    kl = k.tolist()
    return PlanCertificate(
        admitted=bool(admitted), mode='sampled', u_min_worst=u_min_worst,
        u_max_worst=u_max_worst, margin_lower=m_lo, margin_upper=m_hi, binding=binding,
        witness=witness, reason=reason, horizon_steps=int(r['steps']), tail_bound=float(tail),
        gain=(tuple(kl[0]), tuple(kl[1])), ts=ts, x0=(float(x0[0]), float(x0[1])),
        x_ref=(float(last_ref[0]), float(last_ref[1])),
        compute_time_s=time.perf_counter() - t_start, params=params, steady_u_min=s_lo,
        steady_u_max=s_hi, horizon_capped=bool(r['capped']), grid_step=ts, margin=eps)


def hold_certificates(params: PlantParams, segments, x0, gain, ts: float = 1e-3) -> tuple:
    """Each segment's reference certified held forever from its predicted switch state."""
    return plan_certificate(params, segments, x0, gain, ts).holds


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
            from inv_certificate.certificate import _grid_arrays
            vg_lo, vg_hi, rad = _grid_arrays(grid, self.ld, params, ts)
            if rad is not None:
                self.noise_tail = float(rad[-1]) / params.vg_min

    def _state_box(self, step):
        """``inv_certificate.envelope.state_box(params, ts, K, noise, step, x0_box or 0)``,
        the same floating-point operations in the same order, kept running over steps."""
        from inv_core import closed_loop_matrix
        from inv_certificate.envelope import SensorNoise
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
            from inv_certificate.certificate import _grid_arrays, _grid_model
            from inv_certificate.envelope import shifted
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


# --------------------------------------------------------------------------- route graph

class _Graph:
    """Steady-admissible grid points with margin, 8-connected, all-pairs shortest paths."""

    def __init__(self, params: PlantParams):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import shortest_path
        self.params = params
        # bounding box of the steady set: w = F v lies in the disk |w + [d_min, 0]| <=
        # u_max vg_min; map the disk's box corners to v and scan
        f = feedforward_offset(params, np.eye(2)).T
        finv = np.linalg.inv(f)
        rad = params.u_max * params.vg_min
        c = np.array([-params.d_min, 0.0])
        corners = np.array([[c[0] - rad, -rad], [c[0] - rad, rad], [c[0] + rad, -rad],
                            [c[0] + rad, rad]]) @ finv.T
        lo, hi = corners.min(0), corners.max(0)
        pts, m, _ = self._scan_box(lo, hi, 400)
        ok = m > 0
        if not np.any(ok):
            self.nodes = np.zeros((0, 2))
            self.margin = np.zeros(0)
            self.pred = np.zeros((0, 0), dtype=np.int32)
            self.dist = np.zeros((0, 0))
            self.max_margin = 0.0
            return
        span = pts[ok].max(0) - pts[ok].min(0)
        pad = 0.02 * span + 1e-9
        lo, hi = pts[ok].min(0) - pad, pts[ok].max(0) + pad
        pts, m, shape = self._scan_box(lo, hi, 200)
        self.max_margin = float(m.max())
        self.node_margin = min(0.3, 0.25 * self.max_margin)
        okg = (m >= self.node_margin).reshape(shape)
        idx = -np.ones(shape, dtype=np.int64)
        idx[okg] = np.arange(int(okg.sum()))
        self.nodes = pts.reshape(shape + (2,))[okg]
        self.margin = m.reshape(shape)[okg]
        rows, cols, wts = [], [], []
        n0, n1 = shape
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = idx[0:n0 - di, max(0, -dj):n1 - max(0, dj)]
            b = idx[di:n0, max(0, dj):n1 - max(0, -dj)]
            sel = (a >= 0) & (b >= 0)
            aa, bb = a[sel], b[sel]
            mid = 0.5 * (self.nodes[aa] + self.nodes[bb])
            good = steady_margin(params, mid) >= 0.5 * self.node_margin
            aa, bb = aa[good], bb[good]
            rows.append(aa)
            cols.append(bb)
            wts.append(np.hypot(*(self.nodes[aa] - self.nodes[bb]).T))
        nn = len(self.nodes)
        g = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nn, nn)).tocsr()
        self.dist, pred = shortest_path(g, directed=False, return_predecessors=True)
        self.pred = pred.astype(np.int32)

    def _scan_box(self, lo, hi, n):
        p = np.linspace(lo[0], hi[0], n)
        q = np.linspace(lo[1], hi[1], n)
        pp, qq = np.meshgrid(p, q, indexing='ij')
        pts = np.column_stack([pp.ravel(), qq.ravel()])
        return pts, steady_margin(self.params, pts), pp.shape

    def path(self, i, j):
        out = [j]
        while out[-1] != i:
            nxt = int(self.pred[i, out[-1]])
            if nxt < 0:
                return None
            out.append(nxt)
        return self.nodes[out[::-1]]


_GRAPHS: OrderedDict = OrderedDict()


def _graph(params) -> _Graph:
    g = _GRAPHS.get(params)
    if g is None:
        g = _Graph(params)
        _GRAPHS[params] = g
        if len(_GRAPHS) > 4:
            _GRAPHS.popitem(last=False)
    else:
        _GRAPHS.move_to_end(params)
    return g


def warm_up(params: PlantParams) -> None:
    """Build the cached route graph of ``params`` now (about 0.1-0.3 s once)."""
    _check_params(params)
    _graph(params)


_LOS_SAMPLES = 48


def _visible(params, a, bs, need):
    """Bool (N,): segment a -> b_i keeps steady margin >= need at sample points."""
    t = np.linspace(0.0, 1.0, _LOS_SAMPLES)[None, :, None]
    pts = a[None, None, :] + t * (bs[:, None, :] - a[None, None, :])
    return np.all(steady_margin(params, pts.reshape(-1, 2)).reshape(len(bs), -1) >= need, axis=1)


def _route(params, a, b):
    """Polyline (m, 2) from reference a to target b through the steady set, or None."""
    need = ADMIT_MARGIN
    if _visible(params, a, b[None, :], need)[0]:
        return np.array([a, b])
    g = _graph(params)
    if len(g.nodes) == 0:
        return None
    kk = min(24, len(g.nodes))
    da = np.hypot(*(g.nodes - a).T)
    db = np.hypot(*(g.nodes - b).T)
    ia = np.argpartition(da, kk - 1)[:kk]
    ib = np.argpartition(db, kk - 1)[:kk]
    ia = ia[_visible(params, a, g.nodes[ia], need)]
    ib = ib[_visible(params, b, g.nodes[ib], need)]
    if len(ia) == 0 or len(ib) == 0:
        return None
    cost = da[ia][:, None] + g.dist[np.ix_(ia, ib)] + db[ib][None, :]
    flat = int(np.argmin(cost))
    if not np.isfinite(cost.flat[flat]):
        return None
    i, j = ia[flat // len(ib)], ib[flat % len(ib)]
    mid = g.path(int(i), int(j))
    if mid is None:
        return None
    pts = np.vstack([a[None, :], mid, b[None, :]])
    # shorten by line of sight (greedy: farthest visible vertex), margin kept as on the graph
    out = [pts[0]]
    cur = 0
    while cur < len(pts) - 1:
        rest = pts[cur + 1:]
        need_i = np.full(len(rest), 0.5 * g.node_margin)
        if cur == 0:
            need_i[:] = need
        need_i[-1] = need
        vis = np.array([_visible(params, pts[cur], rest[j:j + 1], need_i[j])[0]
                        for j in range(len(rest))]) if len(rest) <= 3 else \
            _visible_many(params, pts[cur], rest, need_i)
        far = int(np.flatnonzero(vis)[-1]) if np.any(vis) else 0
        cur = cur + 1 + far
        out.append(pts[cur])
    return np.array(out)


def _visible_many(params, a, bs, needs):
    t = np.linspace(0.0, 1.0, _LOS_SAMPLES)[None, :, None]
    pts = a[None, None, :] + t * (bs[:, None, :] - a[None, None, :])
    m = steady_margin(params, pts.reshape(-1, 2)).reshape(len(bs), -1)
    return np.all(m >= np.asarray(needs)[:, None], axis=1)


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
    m_look = np.linalg.matrix_power(m, _LOOK)
    lf = _FINISH if fan else 0
    m_fin_t = np.array([np.linalg.matrix_power(m, j).T for j in range(1, lf + 1)]) if lf else None
    fin_at = None                              # a finish step known from an earlier step
    for k in range(max_steps + 1):
        s_c = sigma + (total - sigma) * _ALPHAS
        route = np.column_stack([np.interp(s_c, cum, path[:, 0]),
                                 np.interp(s_c, cum, path[:, 1])])
        route[0] = target                      # alpha = 1 exactly
        if fan:
            cands = np.vstack([route, (route[None, :, :] + _BETAS[:, None, None]
                                       * (route - x)[None]).reshape(-1, 2)])
        else:
            cands = route
        if k == 0 or fin_at is not None:       # staying on the reference in force
            cands = np.vstack([cands, cur[None, :]])
        ok = ctx.holds_ok(x, cands, k0 + k)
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
                fin = _finish_ok(ctx, xs, target, k0 + k)          # (n_sub, lf_k)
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
    from inv_core import discretise
    return discretise(params, ts).phi


@_guarded
def fallback_plan(params: PlantParams, x0, gain, *, ts: float = 1e-3, hold=None) -> Plan:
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
    cert = plan_certificate(params, segs, x0, k, ts, fallback_steps=n)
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
                    suggest: bool = True, envelope=None, noise=None, x0_box=None) -> Plan:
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
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
        from inv_certificate.certificate import _grid_model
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

"""The proof of a transition plan: :func:`plan_certificate` and the plan's data (ROS-free).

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


The search that builds plans (the route through the steady-admissible set, the reference
governor, the fallback) is :mod:`inv_certificate.plan`, which re-exports this module's
public names; this module never imports it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace

import numpy as np

from inv_core import PlantParams, checks, feedforward_offset

from inv_certificate._grid import _grid_arrays, _grid_model
from inv_certificate.certificate import _loop, certify, steady_state_voltage
from inv_certificate.envelope import shifted, state_box
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import (X_MAX, _check_margin, _check_model, _check_params,
                                    _check_ts, _gain, _guarded, _vector)
from inv_certificate.records import EPS, Binding, Certificate, Witness, _plain
from inv_certificate import _walk, robust_plan

__all__ = ['PLAN_STATUSES', 'ADMIT_MARGIN', 'Plan', 'PlanCertificate',
           'plan_certificate', 'hold_certificates', 'predict_states',
           'steady_margin', 'zero_offset_reference']

#: The statuses of a :class:`Plan`.
PLAN_STATUSES = ('direct', 'planned', 'unreachable', 'not_found')
#: A proof admits only with a margin of at least this much to both limits (V): the
#: certificate's one decision margin.
ADMIT_MARGIN = EPS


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
                     x0_box=None, margin=None, uncertainty=None,
                     delay: int = 0) -> PlanCertificate:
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
    uncertainty, delay
        The plant model, as for :func:`inv_certificate.certify` (default: the nominal
        plant, no delay: the proof above, bit-identical). Under a non-nominal model the
        walk of that model over the schedule (:mod:`inv_certificate.robust_plan`: the box's
        switch sets, or the delayed loop re-expressed at each switch); each hold is proved
        under the same model (the box: from its switch set, recorded as ``x0_box``).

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
    unc, delay = _check_model(uncertainty, delay, 'sampled', envelope, noise, x0_box, params)
    if unc is not None or delay:
        g = _grid_model(envelope, noise, x0_box, 'sampled')
        return _model_plan(params, ld, refs, starts, x0, k, ts, holds, eps, envelope, unc,
                           delay, fb, t_start, g[1], g[2])
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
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


def _model_plan(params, ld, refs, starts, x0, k, ts, holds, eps, envelope, unc, delay, fb,
                t_start, noise=None, x0_box=None):
    """A plan under a non-nominal plant model (:mod:`inv_certificate.robust_plan`); a
    one-segment plan is ``certify`` under the model (its own hold). ``noise``, ``x0_box``:
    checked, None or non-zero."""
    if len(starts) == 1:
        c = certify(params, refs[0], x0, k, ts=ts, margin=eps, envelope=envelope,
                    noise=noise, x0_box=x0_box, uncertainty=unc, delay=delay)
        base = {f.name: getattr(c, f.name) for f in fields(Certificate)}
        ref = (float(refs[0][0]), float(refs[0][1]))
        hold = (c,) if holds else ()
        return PlanCertificate(**dict(base, compute_time_s=time.perf_counter() - t_start),
                               segments=((0, ref),),
                               switch_states=((float(x0[0]), float(x0[1])),),
                               holds=hold, holds_admitted=bool(hold) and _hold_ok(c),
                               fallback_steps=0)
    kl = k.tolist()
    common = dict(mode='sampled', gain=(tuple(kl[0]), tuple(kl[1])), ts=ts, params=params,
                  margin=eps)
    if unc is not None and delay:
        cert, sw, hold_certs = robust_plan.robust_delayed_plan(params, refs, starts, x0, k, ts,
                                                               unc, envelope, eps, holds,
                                                               common, t_start, noise, x0_box)
    elif unc is not None:
        cert, sw, hold_certs = robust_plan.robust_plan(params, ld, refs, starts, x0, k, ts, unc,
                                                       eps, envelope, holds, common, t_start,
                                                       noise, x0_box)
    else:
        cert, sw, hold_certs = robust_plan.delayed_plan(params, refs, starts, x0, k, ts,
                                                        envelope, eps, holds, common, t_start,
                                                        noise, x0_box)
    base = {f.name: getattr(cert, f.name) for f in fields(Certificate)}
    segs = tuple((int(s), (float(v[0]), float(v[1]))) for s, v in zip(starts, refs))
    return PlanCertificate(**dict(base, compute_time_s=time.perf_counter() - t_start),
                           segments=segs, switch_states=sw, holds=hold_certs,
                           holds_admitted=bool(hold_certs) and all(_hold_ok(h)
                                                                   for h in hold_certs),
                           fallback_steps=fb)


def _hold_assumptions(grid, params, ts, k, step) -> dict:
    """The grid model of a hold certified from the switch state at ``step``."""
    if grid is None:
        return {}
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

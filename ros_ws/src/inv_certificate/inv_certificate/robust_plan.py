"""Plans of several segments under a non-nominal plant model (ROS-free): ``uncertainty=``
(every plant of a box) or ``delay=1`` (one period of computation delay).

The one walk of each model, extended to a schedule of references; nothing is sampled.

Uncertain plant (:func:`robust_plan`)
-------------------------------------
Segment ``j`` holds ``v_j`` over the commands of steps ``s_j <= k < s_{j+1}``. At its switch
every plant of the box is somewhere in a *switch set*, the disc ``D_j`` of centre ``c_j`` and
radius ``r_j`` (``D_0 = {x0}``). Segment j is proved by the robust walk of
:mod:`inv_certificate.robust_walk` from every state of ``D_j`` (its ``x0_rad``: each plant's
trajectory out of ``x0'`` differs from the one out of ``c_j`` by ``M_p^k (x0' - c_j)``, which
contracts with the cell's proved ``q``): the steps before ``s_{j+1}`` (``horizon``), or every
step and the tail for the last segment. ``D_{j+1}`` encloses the state at step
``s_{j+1} - s_j`` of every plant of every cell from every state of ``D_j``
(:func:`switch_set`): per cell ``x_k(p) = y_k + sum_i dtheta_i s^i_k + E_k + M_p^k (x0' - c_j)``
with ``|dtheta_i| <= rho_i``, ``||E_k||_W <= n_e(k)`` (the walk's own remainder recursion)
and ``||M_p^k (x0' - c_j)||_W <= q^k ||R|| r_j``, so ``||x_k(p) - y_k|| <= sum_i rho_i ||s^i_k||
+ ||R^-1|| (n_e(k) + q^k ||R|| r_j)``; the union over the cells is enclosed by one disc around
the mean of the cells' ``y_k`` (rounding: a relative ``1e-9`` of every magnitude that enters,
far above the few roundings of these sums). The plan is admitted iff every segment is.
Forgetting which plant is where at a switch (the set is for every plant, and the next segment
is proved for every plant from every point of it) only enlarges the sets: sound, and
conservative by the spread of the switch set.

Holds: segment j's reference held forever from its switch set, recorded as the box of half
widths ``(r_j, r_j)`` around ``c_j`` (``Certificate.x0_box``) and proved from the disc of radius
``sqrt(2) r_j`` that contains it (the first hold is ``certify`` from ``x0``). A hold that is
admitted also proves its segment's steps (they are steps of the hold); otherwise the segment
is walked to its horizon.

One period of delay (:func:`delayed_plan`)
------------------------------------------
:func:`inv_certificate.delay.delayed_walk` with ``starts``: the augmented state
``[x - v, u_{k-1} - w_inf(v)]`` re-expressed at each switch (x and the command in force are
continuous), the same bound of the V_G changes' response (it does not depend on the
reference), the tail after the last switch. Hold j is the same walk of the schedule cut
after segment j (its reference held forever from the plan's own trajectory, every V_G
sequence of the envelope): recorded with ``x0`` the switch state with V_G held constant.

Rejections name a witness when an exact simulation of the plan finds one
(:func:`inv_certificate.robust_witness.find_plan_witness` for the box; the delayed walk's
held V_G), else say that it is not proved.
"""

from __future__ import annotations

import math
import time

import numpy as np

from inv_core import checks, discretise, feedforward_offset

from inv_certificate import delay as _delay
from inv_certificate import robust as _robust
from inv_certificate import robust_delay as _robust_delay
from inv_certificate import robust_walk as _rw
from inv_certificate.envelope import band_sq, shifted
from inv_certificate._wording import _delayed_model_words
from inv_certificate.records import Binding, Witness, _make_certificate
from inv_certificate.robust_noise import noise_bounds, noise_states
from inv_certificate.robust_witness import find_plan_witness

__all__ = ['switch_sets', 'switch_sets_over', 'state_set', 'robust_plan', 'delayed_plan',
           'robust_delayed_plan']

_REL = 1e-9
_SQRT2_UP = math.sqrt(2.0) * (1.0 + 1e-12)


def switch_sets(rl, x_ref, x0, x0_rad, step: int, noise_rad=None):
    """``(centres (C, 2), radii (C,))``: per cell of ``rl`` a disc (W, var) holding the state
    at ``step`` of every plant of that cell, ``x_ref`` held from every state of the cell's
    disc ``(x0[c], x0_rad[c])`` (module docstring). ``1 <= step <= rl``'s cap. ``noise_rad``:
    sensor noise (as for the robust walk), the discs grow by its share of the state."""
    centres, radii = switch_sets_over(rl, x_ref, x0, x0_rad, step, noise_rad)
    return centres[:, -1], radii[:, -1]


def switch_sets_over(rl, x_ref, x0, x0_rad, steps: int, noise_rad=None):
    """The discs of :func:`switch_sets` at every step ``1..steps`` in one pass: ``(centres
    (C, steps, 2), radii (C, steps))``, column ``j - 1`` the discs of step ``j`` (elementwise
    operations along a step axis: a column's numbers do not depend on the other steps)."""
    x_ref = np.asarray(x_ref, dtype=float)[None]
    x0 = np.asarray(x0, dtype=float)[:, None, :]
    rad = None if x0_rad is None else np.asarray(x0_rad, dtype=float)[:, None]
    row = _rw._rows(rl, x_ref, x0, rad)
    nc = rl.cells.shape[0]
    col = _rw._Cols.gather(row, np.arange(nc), np.zeros(nc, dtype=np.int64))
    js = np.arange(1, int(steps) + 1)
    ne = _rw._block(rl, col, 0, int(steps), ne_all=True)[5][js].T       # (C, W)
    pk = [rl.pw[j][:, js] for j in range(4)]                            # (C, W)
    e0 = row.e0[:, 0]
    ea, eb = e0[:, 0, None], e0[:, 1, None]
    z1 = pk[0] * ea + pk[1] * eb
    z2 = pk[2] * ea + pk[3] * eb
    y = row.y[:, 0]
    yk = np.stack([y[:, 0, None] + z1, y[:, 1, None] + z2], axis=-1)    # (C, W, 2)
    ne0 = np.hypot(e0[:, 0], e0[:, 1])[:, None]
    pwn = rl.pw_norm[:, js]
    mag = np.hypot(y[:, 0], y[:, 1])[:, None] + pwn * ne0 + np.hypot(yk[..., 0], yk[..., 1])
    dev = np.zeros_like(pwn)
    for i in range(rl.rho.shape[1]):
        si = row.s[i, :, 0]
        s1, s2 = si[:, 0, None], si[:, 1, None]
        qk = [rl.qw[i, j][:, js] for j in range(4)]
        d1 = s1 - (pk[0] * s1 + pk[1] * s2) + (qk[0] * ea + qk[1] * eb)
        d2 = s2 - (pk[2] * s1 + pk[3] * s2) + (qk[2] * ea + qk[3] * eb)
        rho = rl.rho[:, i, None]
        dev = dev + rho * np.hypot(d1, d2)
        mag = mag + rho * (np.hypot(si[:, 0], si[:, 1])[:, None] * (1.0 + pwn)
                           + rl.q_norm[i][:, js] * ne0)
    n_ri = _rw._norm2(np.linalg.inv(rl.r))[:, None] * (1.0 + 1e-6)
    rem = ne * (1.0 + 1e-9)
    if row.x0w is not None:
        rem = rem + rl.b_k[:, js] * row.x0w[:, 0, None]
    if noise_rad is not None:          # the noise's share of every plant's state (W norm)
        rem = rem + noise_states(rl, noise_rad, int(steps))[:, js]
    radius = (dev + n_ri * rem + _REL * mag) * (1.0 + _REL)
    return yk, radius


def state_set(params, gain, ts: float, uncertainty, x, segments, steps: int):
    """``(centre (2,), half_widths (2,))``: a box (W, var) holding the state ``steps`` periods
    after the exact state ``x`` for every plant of ``uncertainty``, the law computed with the
    nominal ``params`` (no delay, exact measurements), under the references ``segments``
    (``(start, (P, Q))``, starts relative to ``x``'s step, the first at or before 0).

    The union over the cells of :func:`switch_sets`, chained segment by segment (each
    segment starts from the previous one's per-cell discs; a segment longer than the robust
    walk's cap in pieces of at most the cap, the same reference chained), then boxed: sound
    because every plant lies in a cell and each disc holds that cell's states. ``steps = 0``
    is ``x`` itself. Raises ``ValueError`` for a ``steps`` or a segment start that is not an
    integer (never truncated) in ``[0, MAX_STEPS]``."""
    x = np.asarray(x, dtype=float)
    steps = checks.integer('steps', steps)
    segments = [(checks.integer('segment start', s), r) for s, r in segments]
    if steps <= 0:
        return x.copy(), np.zeros(2)
    rl = _rw.robust_loop(params, gain, ts, uncertainty)
    if rl.problem is not None:
        raise ValueError(rl.problem)
    cap = rl.pw.shape[-1] - 1
    nc = rl.cells.shape[0]
    centres, radii = np.repeat(x[None, :], nc, axis=0), np.zeros(nc)
    cuts = sorted({s for s, _ in segments if 0 < s < steps}) + [steps]
    k = 0
    for nxt in cuts:
        ref = next(r for s, r in reversed(segments) if s <= k)
        while k < nxt:                 # pieces of at most the cap (the powers stored)
            piece = min(nxt - k, cap)
            centres, radii = switch_sets(rl, ref, centres, radii, piece)
            k += piece
    lo = np.min(centres - radii[:, None], axis=0)
    hi = np.max(centres + radii[:, None], axis=0)
    centre = 0.5 * (lo + hi)
    half = np.maximum(hi - centre, centre - lo) * (1.0 + _REL)
    return centre, half


def _words(eps, params):
    return f'limits [{params.u_min:.2f}, {params.u_max:.2f}] V, margin >= {eps:g} V'


def _x0_disc(x0_box):
    """The disc (W, var) holding the box of half widths ``x0_box`` around x0, or None."""
    return None if x0_box is None else math.hypot(*x0_box) * (1.0 + 1e-12)


def _prove(rl, params, refs, starts, x0, ts, eps, envelope, holds, noise=None, x0_box=None):
    """One split's proof of the plan: ``dict`` with ``ok``, ``failed`` (words or None),
    ``hi``/``lo`` (V), ``s_hi``/``s_lo``, ``steps``, ``holds`` [(RobustWalk or None,
    centres, radii)], ``centres``/``radii`` per switch. ``noise``, ``x0_box``: sensor noise
    and a box around x0 (None: exact); the first switch set is the disc of the box, and each
    segment's walk and switch set carry the noise of its own steps."""
    n_seg = len(starts)
    nc = rl.cells.shape[0]
    cap = rl.b_k.shape[1] - 1
    r0 = _x0_disc(x0_box)
    xc = np.tile(np.asarray(x0, dtype=float), (nc, 1))
    rc = None if r0 is None else np.full(nc, r0)
    out = dict(ok=True, failed=None, hi=-math.inf, lo=math.inf, s_hi=math.nan, s_lo=math.nan,
               steps=0, holds=[], centres=[xc], radii=[np.zeros(nc) if rc is None else rc])
    if rl.problem is not None:
        out.update(ok=False, failed=rl.problem)
        return out
    for j in range(n_seg):
        last = j == n_seg - 1
        length = None if last else int(starts[j + 1] - starts[j])
        env_j = shifted(envelope, int(starts[j]))
        d_lo, d_hi = band_sq(env_j, params, ts)
        z_j = noise_bounds(params, ts, rl.k, env_j, noise)
        ref = np.asarray(refs[j], dtype=float)[None]
        kw = dict(eps=eps, d_lo=d_lo, d_hi=d_hi, x0_rad=None if rc is None else rc[:, None],
                  noise_rad=z_j)
        proved = False
        if holds or last:
            hold = _rw.robust_walk(rl, ref, xc[:, None, :], **kw)
            out['holds'].append((hold, xc, rc))
            proved = bool(hold.admitted[0])
            if proved or last:
                out['hi'] = max(out['hi'], float(hold.hi[0]), float(hold.steady_hi[0]))
                out['lo'] = min(out['lo'], float(hold.lo[0]), float(hold.steady_lo[0]))
                out['steps'] = max(out['steps'], int(starts[j]) + int(hold.steps[0]))
            if last:
                out['s_hi'], out['s_lo'] = float(hold.steady_hi[0]), float(hold.steady_lo[0])
        if not proved and not last and length <= cap:
            seg = _rw.robust_walk(rl, ref, xc[:, None, :], horizon=length, **kw)
            proved = bool(seg.admitted[0])
            out['hi'], out['lo'] = max(out['hi'], float(seg.hi[0])), min(out['lo'],
                                                                          float(seg.lo[0]))
        if not proved:
            why = (f'segment {j} lasts {length} steps, beyond the {cap}-step cap of the robust '
                   f'walk' if not last and length > cap else
                   f'segment {j} (reference {tuple(map(float, refs[j]))} from plan step '
                   f'{int(starts[j])})')
            out.update(ok=False, failed=out['failed'] or why)
            if not holds or (not last and length > cap):
                break
        if not last:
            xc, rc = switch_sets(rl, refs[j], xc, rc, length, z_j)
            out['centres'].append(xc)
            out['radii'].append(rc)
    return out


def _hold_record(params, rl, walk, ref, centres, radii, step, envelope, eps, common, x0,
                 noise=None):
    """A hold of a plan under the box as a Certificate (its reference held forever from the
    plan's switch sets, every plant of the box)."""
    hi = max(float(walk.hi[0]), float(walk.steady_hi[0]))
    lo = min(float(walk.lo[0]), float(walk.steady_lo[0]))
    admitted = bool(walk.admitted[0])
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    box = rl.uncertainty.describe(params)
    r = 0.0 if radii is None else float(np.max(radii))
    where = (f'held from plan step {step} of the plan from x0 = ({x0[0]:.1f}, {x0[1]:.1f}) '
             f'(every plant from its own switch set, radius <= {r:.4g} W, var)')
    reason = (f'hold {"admitted" if admitted else "not proved"} for every plant with {box}: '
              f'{where}; U within [{lo:.4f}, {hi:.4f}] V ({_words(eps, params)})')
    c = centres.mean(axis=0)
    base = dict(common, x0=(float(c[0]), float(c[1])), x_ref=(float(ref[0]), float(ref[1])),
                steady_u_min=float(walk.steady_lo[0]), steady_u_max=float(walk.steady_hi[0]),
                uncertainty=rl.uncertainty.as_tuple(), delay=0)
    env = shifted(envelope, step)
    if env is not None and not env.is_box:
        base['envelope'] = env.as_tuple()
    if noise is not None:
        base['noise'] = noise.as_tuple()
    return _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi,
                             binding=Binding(None, None, math.nan,
                                             'lower' if m_lo < m_hi else 'upper'),
                             witness=None, reason=reason, horizon_steps=int(walk.steps[0]),
                             tail_bound=0.0, horizon_capped=int(walk.why[0]) == _rw.WHY_CAP,
                             grid_step=common['ts'], compute_time_s=0.0, **base)


def robust_plan(params, ld, refs, starts, x0, k, ts, unc, eps, envelope, holds, common,
                t_start, noise=None, x0_box=None):
    """``(base Certificate, switch_states, hold certificates)`` of a plan for every plant of
    ``unc`` (module docstring); inputs already checked (``noise``, ``x0_box``: None or
    non-zero). The coarse split first, then the finer ones of
    :data:`inv_certificate.robust.REFINE`, each a whole proof on its own."""
    refs = np.asarray(refs, dtype=float)
    starts = [int(s) for s in starts]
    x0 = np.asarray(x0, dtype=float)
    rl0 = _robust._loop(params, k, ts, unc)
    grid = dict(noise=noise, x0_box=x0_box)
    got = _prove(rl0, params, refs, starts, x0, ts, eps, envelope, holds, **grid)
    rl = rl0
    for cells, cap in _robust.REFINE:
        if got['ok'] and (not holds or all(h[0].admitted[0] for h in got['holds'])):
            break
        if starts[-1] > cap:
            continue
        rl_f = _robust._loop(params, k, ts, unc, cells, cap)
        if rl_f.problem is not None:
            continue
        fine = _prove(rl_f, params, refs, starts, x0, ts, eps, envelope, holds, **grid)
        better = (fine['ok'] and not got['ok']) or (
            fine['ok'] == got['ok'] and sum(bool(h[0].admitted[0]) for h in fine['holds'])
            > sum(bool(h[0].admitted[0]) for h in got['holds']))
        if better:
            got, rl = fine, rl_f
    admitted = got['ok']
    hi, lo = got['hi'], got['lo']
    s_lo, s_hi = got['s_lo'], got['s_hi']
    if not np.isfinite(s_lo):
        s_lo, s_hi = lo, hi
    box = unc.describe(params)
    if noise is not None:
        box += f', {noise.describe()}'
    if x0_box is not None:
        box += f', from any state within +-({x0_box[0]:g} W, {x0_box[1]:g} var) of x0'
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    binding = Binding(None, None, math.nan, 'lower' if m_lo < m_hi else 'upper')
    witness = None
    r_max = max(float(np.max(r)) for r in got['radii'])
    if admitted:
        reason = (f'plan proved for every plant with {box}: {len(starts)} segment(s), last '
                  f'switch at step {starts[-1]}; the inverter voltage stays within '
                  f'[{lo:.4f}, {hi:.4f}] V ({_words(eps, params)}); switch sets of radius up '
                  f'to {r_max:.4g} W, var over {rl.cells.shape[0]} cells')
    else:
        d_lo, d_hi = band_sq(envelope, params, ts)
        wit = find_plan_witness(rl0, refs, starts, x0, d_lo=d_lo, d_hi=d_hi)
        if wit is not None:
            t = None if wit.step is None else wit.step * ts
            witness = Witness(wit.step, t, wit.vg, wit.u, wit.limit,
                              plant=(wit.r, wit.l, wit.omega))
            when = ('in steady state' if wit.step is None
                    else f'at plan step {wit.step} ({wit.step * ts * 1e3:.1f} ms)')
            reason = (f'plan rejected: the plant R = {wit.r:.4g} ohm, L = {wit.l * 1e3:.4g} mH '
                      f'of the box ({box}) gives U = {wit.u:.4f} V ({wit.limit} limit) {when} '
                      f'with V_G held at {wit.vg:.2f} V')
            if noise is not None or x0_box is not None:
                reason += ' (exact measurements, from x0 itself)'
        else:
            reason = (f'plan rejected (not proved): {got["failed"]} is not proved for every '
                      f'plant with {box} ({_words(eps, params)}); no plant tried (corners, '
                      f'centre, cell centres) crosses a limit, so no witness is claimed')
    base = dict(common, x0=(float(x0[0]), float(x0[1])),
                x_ref=(float(refs[-1][0]), float(refs[-1][1])), steady_u_min=s_lo,
                steady_u_max=s_hi, uncertainty=unc.as_tuple(), delay=0)
    if envelope is not None and not envelope.is_box:
        base['envelope'] = envelope.as_tuple()
    if noise is not None:
        base['noise'] = noise.as_tuple()
    if x0_box is not None:
        base['x0_box'] = (float(x0_box[0]), float(x0_box[1]))
    cert = _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=got['steps'],
                             tail_bound=0.0, horizon_capped=False, grid_step=ts,
                             compute_time_s=time.perf_counter() - t_start, **base)
    hold_certs = tuple(_hold_record(params, rl, w, refs[j], c, r, starts[j], envelope, eps,
                                    common, x0, noise)
                       for j, (w, c, r) in enumerate(got['holds'])) if holds else ()
    sw = tuple((float(c[:, 0].mean()), float(c[:, 1].mean())) for c in got['centres'])
    return cert, sw, hold_certs


def delayed_plan(params, refs, starts, x0, k, ts, envelope, eps, holds, common, t_start,
                 noise=None, x0_box=None):
    """``(base Certificate, switch_states, hold certificates)`` of a plan with one period of
    delay (module docstring); inputs already checked (``noise``, ``x0_box``: None or non-zero:
    the delayed walk's discs, which do not depend on the reference, so a schedule keeps
    them as they are)."""
    refs = np.asarray(refs, dtype=float)
    starts = [int(s) for s in starts]
    x0 = np.asarray(x0, dtype=float)
    grid = dict(noise=noise, x0_box=x0_box)
    res = _delay.delayed_walk(params, k, ts, envelope, refs[None], x0[None], eps=eps,
                              starts=starts, **grid)
    # switch states with V_G held constant at the measurement (the predicted ones)
    sw = _delayed_states(params, k, ts, refs, starts, x0, envelope.vg_measured)
    hold_certs = []
    if holds:
        for j in range(len(starts)):
            cut = starts[:j + 1]
            rj = _delay.delayed_walk(params, k, ts, envelope, refs[None, :j + 1], x0[None],
                                     eps=eps, starts=cut, **grid)
            hold_certs.append(_delayed_record(
                params, rj, refs[j], sw[j], ts, shifted(envelope, starts[j]), eps,
                common, f'held from plan step {starts[j]} of the plan from x0 = '
                f'({x0[0]:.1f}, {x0[1]:.1f}) (its own trajectory, the command in force '
                f'before step 0 the one holding x0){_grid_words(noise, x0_box)}',
                noise=noise))
    words = (f'{len(starts)} segment(s), last switch at step {starts[-1]}, from x0 = '
             f'({x0[0]:.1f}, {x0[1]:.1f}){_grid_words(noise, x0_box)}')
    cert = _delayed_record(params, res, refs[-1], x0, ts, envelope, eps, common, words,
                           plan=True, noise=noise, x0_box=x0_box)
    return cert, tuple((float(s[0]), float(s[1])) for s in sw), tuple(hold_certs)


def _delayed_states(params, k, ts, refs, starts, x0, vg):
    """The plan's state at each switch with V_G held at ``vg`` (W, var), delayed loop."""
    disc = discretise(params, ts)
    d = vg * vg
    x = x0.copy()
    u_prev = feedforward_offset(params, x0[None])[0] + np.array([d, 0.0])
    out, j = [], 0
    for step in range(starts[-1] + 1):
        while j + 1 < len(starts) and starts[j + 1] <= step:
            j += 1
        if step in starts:
            out.append(x.copy())
        if step == starts[-1]:
            break
        w = feedforward_offset(params, refs[j][None])[0]
        u_new = w - k @ (x - refs[j]) + np.array([d, 0.0])
        x = disc.phi @ x + disc.gamma_b @ (u_prev - np.array([d, 0.0]))
        u_prev = u_new
    return out


def _grid_words(noise, x0_box):
    """The sensor noise and the box around x0 of a delayed plan, in words ('' for neither)."""
    return _delayed_model_words(noise, x0_box, ', ')


def _held_reason(what, model, words, witness, noise, x0_box, on=''):
    """The rejection of a delayed plan or hold with its witness: V_G held from before the
    first command (``on``: where, e.g. the nominal plant of a box)."""
    exact = '' if noise is None and x0_box is None else ' (exact measurements, from x0 itself)'
    return (f'{what} rejected {model}: {words}; {on}with V_G held at {witness.vg:.2f} V from '
            f'before the first command{exact} U = {witness.u:.4f} V ({witness.limit} '
            f'limit) over step {witness.step}')


def _delayed_cert(params, lo, hi, admitted, witness, reason, steps, capped, ts, base, noise,
                  x0_box):
    """The record of a delayed plan or hold (``base``: its fields but the grid's)."""
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    binding = Binding(None, None, math.nan, 'lower' if m_lo < m_hi else 'upper')
    if noise is not None:
        base['noise'] = noise.as_tuple()
    if x0_box is not None:
        base['x0_box'] = (float(x0_box[0]), float(x0_box[1]))
    return _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=int(steps),
                             tail_bound=0.0, horizon_capped=capped, grid_step=ts,
                             compute_time_s=0.0, **base)


def _delayed_record(params, res, x_ref, x0, ts, envelope, eps, common, words, plan=False,
                    noise=None, x0_box=None):
    hi, lo = float(res.hi[0]), float(res.lo[0])
    admitted, why = bool(res.admitted[0]), int(res.why[0])
    model = (f'with one period of computation delay, for every V_G sequence within the '
             f'envelope ({envelope.describe(params, ts)})')
    what = 'plan' if plan else 'hold'
    witness = None if admitted else _delay.delayed_witness(res, params, ts)
    if admitted:
        reason = (f'{what} proved {model}: {words}; the inverter voltage stays within '
                  f'[{lo:.4f}, {hi:.4f}] V ({_words(eps, params)})')
    elif witness is not None:
        reason = _held_reason(what, model, words, witness, noise, x0_box)
    else:
        where = {1: f'at step {int(res.step[0])}', 2: 'in steady state',
                 3: f'within the {_delay.MAX_STEPS}-step cap'}.get(why, '')
        reason = (f'{what} rejected (conservatively) {model}: {words}; U is only known to stay '
                  f'within [{lo:.4f}, {hi:.4f}] V ({where}; {_words(eps, params)}); no V_G held '
                  f'constant crosses a limit, so no witness is claimed')
    base = dict(common, x0=(float(x0[0]), float(x0[1])),
                x_ref=(float(x_ref[0]), float(x_ref[1])), steady_u_min=float(res.s_lo[0]),
                steady_u_max=float(res.s_hi[0]), envelope=envelope.as_tuple(), delay=1)
    return _delayed_cert(params, lo, hi, admitted, witness, reason, res.steps[0], why == 3, ts,
                         base, noise, x0_box)


def robust_delayed_plan(params, refs, starts, x0, k, ts, unc, envelope, eps, holds, common,
                        t_start, noise=None, x0_box=None):
    """``(base Certificate, switch_states, hold certificates)`` of a plan for every plant of
    ``unc`` with one period of delay (:func:`inv_certificate.robust_delay.
    robust_delayed_plan_walk`: the deviation from every plant's equilibrium re-expressed at
    each switch); inputs already checked. Hold j: the schedule cut after segment j, the same
    walk. A rejection names the nominal plant's held-V_G witness when the nominal delayed
    plan crosses (the box holds it), else says it is not proved."""
    refs = np.asarray(refs, dtype=float)
    starts = [int(s) for s in starts]
    x0 = np.asarray(x0, dtype=float)
    sw = _delayed_states(params, k, ts, refs, starts, x0, envelope.vg_measured)

    grid = dict(noise=noise, x0_box=x0_box)

    def walk(j):
        if j == 0:
            return _robust_delay._decide(params, k, ts, unc, envelope, refs[:1], x0[None], eps,
                                         **grid)
        return _robust_delay.robust_delayed_plan_walk(params, k, ts, unc, envelope,
                                                      refs[:j + 1], starts[:j + 1], x0, eps,
                                                      **grid)

    box = unc.describe(params)
    hold_certs = []
    if holds:
        for j in range(len(starts)):
            hold_certs.append(_robust_delayed_record(
                params, walk(j), refs[j], sw[j], ts, shifted(envelope, starts[j]), eps, common,
                unc, f'held from plan step {starts[j]} of the plan from x0 = ({x0[0]:.1f}, '
                f'{x0[1]:.1f}) (its own trajectory, every plant with {box})'
                f'{_grid_words(noise, x0_box)}', 'hold', noise))
    words = (f'{len(starts)} segment(s), last switch at step {starts[-1]}, from x0 = '
             f'({x0[0]:.1f}, {x0[1]:.1f}){_grid_words(noise, x0_box)}')
    cert = _robust_delayed_record(params, walk(len(starts) - 1), refs[-1], x0, ts, envelope,
                                  eps, common, unc, words, 'plan', noise, x0_box)
    return cert, tuple((float(s[0]), float(s[1])) for s in sw), tuple(hold_certs)


def _robust_delayed_record(params, got, x_ref, x0, ts, envelope, eps, common, unc, words, what,
                           noise=None, x0_box=None):
    adm, hi, lo, steps, nominal, problem = got
    admitted = bool(adm[0])
    hi, lo = float(hi[0]), float(lo[0])
    model = (f'for every plant with {unc.describe(params)}, with one period of computation '
             f'delay and every V_G sequence within the envelope ({envelope.describe(params, ts)})')
    witness = None if admitted or nominal is None else _delay.delayed_witness(
        nominal, params, ts, plant=(params.r, params.l, params.omega))
    if admitted:
        reason = (f'{what} proved {model}: {words}; the inverter voltage stays within '
                  f'[{lo:.4f}, {hi:.4f}] V ({_words(eps, params)})')
    elif witness is not None:
        reason = _held_reason(what, model, words, witness, noise, x0_box,
                              on='on the nominal plant of the box ')
    else:
        why = f'{problem}; ' if problem else ''
        reason = (f'{what} rejected (not proved) {model}: {words}; {why}U is only known to stay '
                  f'within [{lo:.4f}, {hi:.4f}] V ({_words(eps, params)}); no witness is '
                  f'claimed')
    base = dict(common, x0=(float(x0[0]), float(x0[1])),
                x_ref=(float(x_ref[0]), float(x_ref[1])), steady_u_min=lo, steady_u_max=hi,
                envelope=envelope.as_tuple(), uncertainty=unc.as_tuple(), delay=1)
    return _delayed_cert(params, lo, hi, admitted, witness, reason, steps[0], False, ts, base,
                         noise, x0_box)

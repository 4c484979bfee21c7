"""The one trajectory walk behind every certificate that follows a trajectory.

(Over 600 lines on purpose: the one walk of the sampled and continuous loops, its schedules
and its per-block judgement belong together; split, the walk would stand in two places.)

Use :func:`loop_data` once per (params, gain, kind, ts) (cached, LRU of ``_loop.CACHE_SIZE``),
then :func:`walk` for any number of trajectories at once. ``certify``,
``achievable_mask`` (modes ``sampled`` and ``continuous``) and every later
feature (transition plans, grid envelopes, sensor noise) call :func:`walk`;
none may re-implement it. The worst case over V_G at each step is the one
closed form of :mod:`inv_certificate._voltage`.

Model (sampled, ``kind='sampled'``; steps are relative to the walk's start)
--------------------------------------------------------------------------
The command of step ``k`` is inv_core's law with the state ``x_k`` and the
reference ``v_k`` in force at step ``k``: ``u_k = w_k + [d_k, 0]``,
``w_k = w_inf(v_k) - K e_k``, ``e_k = x_k - v_k``, ``w_inf(v) = -B^-1 A v``.
The error obeys ``e_{k+1} = (phi - gamma B K) e_k`` while the reference is
unchanged; V_G never enters (the measured d cancels exactly).

Parameters of :func:`walk`
--------------------------
ld : LoopData
    From :func:`loop_data` (``kind`` 'sampled' or 'continuous').
x0 : ndarray, shape (N, 2)
    State at step 0 (W, var), one row per trajectory.
refs : ndarray, shape (J, 2) or (N, J, 2)
    A schedule of references (W, var): ``refs[..., j, :]`` is in force for
    the commands of steps ``starts[j] <= k < starts[j+1]`` (the last one
    forever). At a switch the state is continuous and only the reference
    jumps, so ``e`` jumps by ``v_j - v_{j+1}``.
starts : sequence of int, shape (J,)
    Switch steps, ``starts[0] == 0``, strictly increasing; shared by the N
    rows. Default ``(0,)``: one reference.
vg_lo, vg_hi : ndarray, shape (M,) or (N, M), optional (V)
    A grid envelope: at step ``k < M`` V_G lies in ``[vg_lo[k], vg_hi[k]]``
    (intersected with ``[vg_min, vg_max]``); at every step ``k >= M`` in the
    whole box. Both or neither. V_G is sampled at the start of a step and
    held over it (sampled kind only).
radius : ndarray, shape (R,) or (N, R), optional (V^2)
    An additive term on the offsets: the offset applied at step ``k`` is
    ``w_k + n_k`` with ``||n_k|| <= radius[k]`` (Euclidean, V^2), and
    ``radius[R-1]`` for every ``k >= R``. ``n_k`` does not feed back into
    the error recursion (a caller modelling noise through the loop inflates
    the radius accordingly). It enters the per-step worst case as in
    :func:`inv_certificate._voltage.extremes` (upper exact, lower sound) and
    the tail as ``radius[R-1] / vg_min``. Sampled kind only.
extremes : bool
    False (maps): stop each row once its decision is settled, and skip a
    row's lower side in the blocks after the tail settled it for good
    (``s_lo - r_inf/vg_min - tail - u_min >= eps``: no later step can
    decide on it; ``lo`` is then the minimum over the blocks walked before).
    True (certificates): also walk until both extremes are exact to the tail
    bound (or the tail is below :data:`TAIL_TOL`). The decision is the same
    either way: it is fixed at the step it is settled.
max_steps : int
    Step cap (grid points in continuous).
eps : float
    Decision margin (V), :data:`EPS`.

Decision rule (one rule, margin ``eps``, default :data:`EPS` = 1e-6 V)
----------------------------------------------
A row is admitted iff every walked step has margin ``>= eps`` to both limits
and, after the last switch, the tail closes it:
``u_max - max(hi, s_hi + r_inf/vg_min + tail) >= eps`` and
``min(lo, s_lo - r_inf/vg_min - tail) - u_min >= eps``, where ``s_lo, s_hi``
are the box extremes of the last reference's steady state and
``tail = ||K R^-1|| sqrt(e^T P e) / vg_min`` (``P`` the Lyapunov matrix of the
loop, ``V = e^T P e`` never increases, U is ``1/vg_min``-Lipschitz in w). It
is rejected as soon as a walked step's margin is ``< eps`` (``why = 1``), if
the steady state's margin (with ``r_inf/vg_min``) is ``< eps`` (``why = 2``),
or when the cap ends the walk undecided (``why = 3``, conservative). The rule
is applied at the end of every block of :func:`chunk_schedule` (16 steps up
to :data:`FINE_STEPS` = 80, then 512, then 4096). Each value is computed
elementwise in an order that depends only on the step and the schedule (each
block from the error at its start, no matrix product across rows), so a row
gets bit-identical numbers, hence the same decision, whether it is walked
alone (``certify``) or with thousands of others (``achievable_mask``; rows
are batched in any grouping and laid out (steps, rows) for speed, which does
not change a value).

Returns (:class:`Walk`, arrays of shape (N,))
---------------------------------------------
``admitted``, ``why`` (0 admitted, 1 step, 2 steady, 3 cap), ``hi``/``lo``:
running max/min over the walked steps of the per-step worst case (V) with
``hi_step``/``lo_step`` (-1: none walked) and ``hi_vg``/``lo_vg`` (V_G there,
V); continuous kind: these are the rigorous inter-sample bounds and
``phi``/``plo`` (+ step, vg) the values at the grid points (sampled: the
same arrays). ``s_lo``/``s_hi`` (V), ``noise_tail = r_inf/vg_min`` (V),
``tail`` (V, after the last step walked), ``steps`` walked, ``capped`` (the
cap ended the walk with the extremes unresolved).

Continuous kind (``e(t) = expm((A - B K) t) e_0`` on a grid ``h = ts/100``):
one reference, the box and no radius only (a ValueError otherwise). The
inter-sample bound on ``[t_k, t_k + h]``, with
``mu = lambda_max((Acl + Acl^T)/2)`` and ``c2 = ||K Acl^2|| e^{max(mu,0) h}``:
upper ``<= max(U_max(w_k), U_max(w_{k+1})) + h^2 c2 ||e_k|| / (8 vg_min)``;
lower ``>= (U_min(w_k) + U_min(w_{k+1}))/2 - h (||K Acl e_k|| + h c2 ||e_k||) / (2 vg_min)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_certificate._loop import (_CHUNK_ELEMS, _MAX_CHUNK, BLOCK, CONTINUOUS_SUBSTEPS, EPS,
                                   FINE_STEPS, LEGACY_EPS, MAX_STEPS, TAIL_TOL, WHY_ADMITTED,
                                   WHY_CAP, WHY_STEADY, WHY_STEP, LoopData, chunk_schedule,
                                   loop_data)
from inv_certificate._voltage import extremes as _extremes
from inv_certificate._voltage import extremes_sq, row_extremes_sq

__all__ = ['LoopData', 'Walk', 'loop_data', 'walk', 'walk_one',
           'chunk_schedule', 'block_end',
           'FINE_STEPS', 'BLOCK', 'EPS', 'LEGACY_EPS', 'TAIL_TOL',
           'MAX_STEPS', 'CONTINUOUS_SUBSTEPS', 'WHY_ADMITTED', 'WHY_STEP', 'WHY_STEADY',
           'WHY_CAP']


@dataclass
class Walk:
    """Per-row outcome of :func:`walk` (arrays of shape (N,)); see the module docstring."""

    admitted: np.ndarray
    why: np.ndarray
    hi: np.ndarray
    hi_step: np.ndarray
    hi_vg: np.ndarray
    lo: np.ndarray
    lo_step: np.ndarray
    lo_vg: np.ndarray
    phi: np.ndarray
    phi_step: np.ndarray
    phi_vg: np.ndarray
    plo: np.ndarray
    plo_step: np.ndarray
    plo_vg: np.ndarray
    s_lo: np.ndarray
    s_hi: np.ndarray
    noise_tail: np.ndarray
    tail: np.ndarray
    steps: np.ndarray
    capped: np.ndarray


def _offsets(wi, ea, eb, ka, kb):
    """``wi - (ka * ea + kb * eb)`` (V^2) in the (steps, rows) layout: ``ka``, ``kb``
    columns (steps, 1), ``wi``, ``ea``, ``eb`` rows (rows,); in place, the walk's
    operations (``ea * ka + eb * kb``, products commute exactly)."""
    t = ka * ea
    t += kb * eb
    return np.subtract(wi, t, out=t)


def _sampled_block(res, rows, ri, w1, w2, dl, dh, offset, npts, extremes, rr):
    """Running extremes of one block (sampled kind, (steps, rows) layout), with the step
    and V_G of each extreme when ``extremes``; ``rr`` the radius (steps, rows) or None."""
    if rr is None:
        hi_, at_hi, lo_, ds = extremes_sq(w1, w2, dl, dh)
    else:
        hi_, at_hi, lo_, ds = _extremes(w1, w2, dl, dh, rr)
    if extremes:
        jh = np.argmax(hi_, axis=0)
        jl = np.argmin(lo_, axis=0)
        vh = hi_[jh, ri]
        vl = lo_[jl, ri]
    else:                 # the same values (first extreme), without the index
        jh = jl = 0
        vh = hi_.max(axis=0)
        vl = lo_.min(axis=0)
    if rr is None:        # squared form: sqrt is monotone, so sqrt(max) = max(sqrt)
        vh = np.sqrt(vh)
        vl = np.sqrt(vl)
    better = vh > res.hi[rows]
    if np.any(better):
        idx = rows[better]
        res.hi[idx] = vh[better]
        res.hi_step[idx] = offset + jh[better] if extremes else offset
        if extremes:
            dlb = np.broadcast_to(dl, w1.shape)
            dhb = np.broadcast_to(dh, w1.shape)
            rb, jb = ri[better], jh[better]
            res.hi_vg[idx] = np.sqrt(np.where(at_hi[jb, rb], dhb[jb, rb], dlb[jb, rb]))
    better = vl < res.lo[rows]
    if np.any(better):
        idx = rows[better]
        res.lo[idx] = vl[better]
        res.lo_step[idx] = offset + jl[better] if extremes else offset
        if extremes:
            res.lo_vg[idx] = np.sqrt(ds[jl[better], ri[better]])


def _better(res, rows, vh, vl, offset):
    """Running max/min of the maps' walk (no step index or V_G: ``hi_step`` is the block)."""
    better = vh > res.hi[rows]
    if better.any():
        idx = rows[better]
        res.hi[idx] = vh[better]
        res.hi_step[idx] = offset
    if vl is None:
        return
    better = vl < res.lo[rows]
    if better.any():
        idx = rows[better]
        res.lo[idx] = vl[better]
        res.lo_step[idx] = offset


def _per_step(a, n, name, lo=None, hi=None):
    """(N or 1, M) float array of a per-step argument, or None."""
    if a is None:
        return None
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] not in (1, n) or a.shape[1] == 0:
        raise ValueError(f'{name} must have shape (M,) or ({n}, M) with M >= 1, got {a.shape}')
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{name} must be finite')
    if lo is not None:
        a = np.clip(a, lo, hi)
    return a


def _slice(a, rows, o, npts, pad):
    """Columns o..o+npts-1 of a per-step array (rows selected), padded with ``pad``."""
    m = a.shape[1]
    sel = a if a.shape[0] == 1 else a[rows]
    if o + npts <= m:
        return sel[:, o:o + npts]
    out = np.empty((sel.shape[0], npts))
    k = max(0, m - o)
    if k:
        out[:, :k] = sel[:, o:]
    out[:, k:] = pad if np.ndim(pad) == 0 else pad[:, None]
    return out


def walk(ld: LoopData, x0, refs, starts=(0,), *, vg_lo=None, vg_hi=None, radius=None,
         extremes: bool = False, max_steps: int = MAX_STEPS, eps: float = EPS) -> Walk:
    """Walk N trajectories of the closed loop; decisions and worst-case extremes.

    See the module docstring for the arguments, the model, the decision rule
    and the result (:class:`Walk`).
    """
    if not ld.stable:
        raise ValueError('walk needs a stable loop with a Lyapunov certificate')
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != 2:
        raise ValueError(f'x0 must have shape (N, 2), got {x0.shape}')
    n = x0.shape[0]
    refs = np.asarray(refs, dtype=float)
    if refs.ndim == 2:
        refs = refs[None]
    if refs.ndim != 3 or refs.shape[0] not in (1, n) or refs.shape[2] != 2:
        raise ValueError(f'refs must have shape (J, 2) or ({n}, J, 2), got {refs.shape}')
    starts = [int(s) for s in starts]
    if len(starts) != refs.shape[1] or starts[0] != 0 or any(
            b <= a for a, b in zip(starts, starts[1:])):
        raise ValueError(f'starts must be strictly increasing from 0, one per reference; '
                         f'got {starts} for {refs.shape[1]} references')
    refs = np.broadcast_to(refs, (n,) + refs.shape[1:])
    cont = ld.kind == 'continuous'
    if (vg_lo is None) != (vg_hi is None):
        raise ValueError('give both vg_lo and vg_hi, or neither')
    d_lo = _per_step(vg_lo, n, 'vg_lo', ld.vg_min, ld.vg_max)
    d_hi = _per_step(vg_hi, n, 'vg_hi', ld.vg_min, ld.vg_max)
    if d_lo is not None:
        if d_lo.shape[1] != d_hi.shape[1]:
            raise ValueError(f'vg_lo and vg_hi must cover the same steps, got {d_lo.shape} '
                             f'and {d_hi.shape}')
        if np.any(d_lo > d_hi):
            raise ValueError('vg_lo must be <= vg_hi at every step')
        d_lo, d_hi = d_lo * d_lo, d_hi * d_hi
    rad = _per_step(radius, n, 'radius')
    if rad is not None:
        if np.any(rad < 0.0):
            raise ValueError('radius must be >= 0')
        if not np.any(rad):
            rad = None
    if cont and (len(starts) > 1 or d_lo is not None or rad is not None):
        raise ValueError('the continuous walk takes one reference, the box and no radius')
    if n == 1 and not cont and len(starts) == 1 and rad is None:
        one = walk_one(ld, float(x0[0, 0]), float(x0[0, 1]), float(refs[0, 0, 0]),
                       float(refs[0, 0, 1]), extremes=extremes, max_steps=max_steps, eps=eps,
                       d_lo=None if d_lo is None else d_lo[0],
                       d_hi=None if d_hi is None else d_hi[0])
        return Walk(**{k: np.asarray(v) for k, v in one.__dict__.items()})
    u_min, u_max = ld.u_min, ld.u_max
    f00, f01, f10, f11 = ld.ff_floats
    r00, r01, r10, r11 = ld.r_floats
    g_tail = ld.g_tail
    d_min, d_max = ld.d_min, ld.d_max
    vg_min, vg_max = ld.vg_min, ld.vg_max
    last = refs[:, -1]
    wl1 = last[:, 0] * f00 + last[:, 1] * f10
    wl2 = last[:, 0] * f01 + last[:, 1] * f11
    s_hi, _, s_lo, _ = _extremes(wl1, wl2, d_min, d_max)
    r_pad = None if rad is None else rad[:, -1]
    if rad is None:           # no noise term: s +- 0.0 is s (the same bits)
        noise_tail = np.zeros(n)
        sh_eff, sl_eff = s_hi, s_lo
    else:
        noise_tail = np.broadcast_to(rad[:, -1], (n,)) / vg_min
        sh_eff, sl_eff = s_hi + noise_tail, s_lo - noise_tail
    hi0, lo0 = np.full(n, -np.inf), np.full(n, np.inf)
    hk0, lk0 = np.full(n, -1), np.full(n, -1)
    hv0, lv0 = np.full(n, np.nan), np.full(n, np.nan)
    if cont:        # sampled: the grid-point values are the same arrays (set at the end)
        grid_pts = dict(phi=hi0.copy(), phi_step=hk0.copy(), phi_vg=hv0.copy(), plo=lo0.copy(),
                        plo_step=lk0.copy(), plo_vg=lv0.copy())
    else:
        grid_pts = dict(phi=hi0, phi_step=hk0, phi_vg=hv0, plo=lo0, plo_step=lk0, plo_vg=lv0)
    res = Walk(admitted=np.zeros(n, dtype=bool), why=np.full(n, WHY_CAP, dtype=np.int8),
               hi=hi0, hi_step=hk0, hi_vg=hv0, lo=lo0, lo_step=lk0, lo_vg=lv0, **grid_pts,
               s_lo=s_lo, s_hi=s_hi, noise_tail=noise_tail, tail=np.zeros(n),
               steps=np.zeros(n, dtype=np.int64), capped=np.zeros(n, dtype=bool))
    steady_bad = ~((u_max - sh_eff >= eps) & (sl_eff - u_min >= eps))
    res.why[steady_bad] = WHY_STEADY
    decided = steady_bad.copy()
    e = x0 - refs[:, 0]
    e1, e2 = e[:, 0].copy(), e[:, 1].copy()
    t_sw = starts[-1]
    if t_sw == 0:
        tail = g_tail * np.hypot(r00 * e1 + r01 * e2, r10 * e1 + r11 * e2)
        res.tail = tail
        good = ~decided & (u_max - (sh_eff + tail) >= eps) & ((sl_eff - tail) - u_min >= eps)
        res.admitted |= good
        res.why[good] = WHY_ADMITTED
        decided |= good
    active = np.arange(n) if extremes else np.flatnonzero(~decided)
    maps = not cont and rad is None and not extremes
    h = ld.h
    offset = 0
    seg = 0
    # the offsets w_inf(v) of segment j's references, per row (elementwise: the same bits
    # as computed per block); the last segment's are wl1, wl2
    w_seg = {len(starts) - 1: (wl1, wl2)}
    while active.size and offset < max_steps:
        while seg + 1 < len(starts) and starts[seg + 1] <= offset:
            seg += 1
        nxt = starts[seg + 1] if seg + 1 < len(starts) else None
        c = chunk_schedule(offset)
        if nxt is not None:
            c = min(c, nxt - offset)
        npts = c + 1 if cont else c
        batch = max(1, _CHUNK_ELEMS // npts)
        if seg not in w_seg:
            vs = refs[:, seg]
            w_seg[seg] = (vs[:, 0] * f00 + vs[:, 1] * f10, vs[:, 0] * f01 + vs[:, 1] * f11)
        ws1, ws2 = w_seg[seg]
        p00, p01, p10, p11 = (a[c] for a in ld.pw)
        if not cont:
            k00, k01, k10, k11 = (a[:npts, None] for a in ld.kp)
        spans = [(0, active.size, True)]
        if maps and offset >= t_sw:
            # rows whose lower side is settled for good (the tail bound keeps every later
            # step >= s_lo - tail >= u_min + eps): their lower extreme cannot decide
            # anything, so maps skip it (their decision is unchanged); those rows last
            settled = (sl_eff[active] - res.tail[active]) - u_min >= eps
            n_need = active.size - int(np.count_nonzero(settled))
            if 0 < n_need < active.size:
                active = np.concatenate([active[~settled], active[settled]])
            spans = [(0, n_need, True), (n_need, active.size, False)]
        # one array pass over every active row (the common case): its errors are the block's
        one_batch = active.size <= batch and sum(b1 > s0 for s0, b1, _ in spans) == 1
        if not one_batch:
            new_e1 = np.empty(active.size)
            new_e2 = np.empty(active.size)
        for b0, rows, with_lo in ((b0, active[b0:min(b0 + batch, b1)], with_lo)
                                  for s0, b1, with_lo in spans
                                  for b0 in range(s0, b1, batch)):
            ea, eb = e1[rows], e2[rows]
            wi1, wi2 = ws1[rows], ws2[rows]
            m = rows.size
            if cont:
                ri = np.arange(m)
                k00, k01, k10, k11 = (a[:npts] for a in ld.kp)
                ea_, eb_ = ea[:, None], eb[:, None]
                w1 = wi1[:, None] - (ea_ * k00 + eb_ * k01)
                w2 = wi2[:, None] - (ea_ * k10 + eb_ * k11)
                _continuous_chunk(ld, res, rows, ri, w1, w2, ea_, eb_, offset, c, h,
                                  extremes)
            else:
                # sampled: (steps, rows) layout, so the reductions over a block's steps run
                # along contiguous rows (the same elementwise operations, the same bits)
                w1 = _offsets(wi1, ea, eb, k00, k01)
                w2 = _offsets(wi2, ea, eb, k10, k11)
                if d_lo is None or offset >= d_lo.shape[1]:     # the box (after the band)
                    dl, dh = d_min, d_max
                else:
                    dl = _slice(d_lo, rows, offset, npts, d_min).T
                    dh = _slice(d_hi, rows, offset, npts, d_max).T
                if maps:              # the row extremes only (the same bits)
                    vh, vl = row_extremes_sq(w1, w2, dl, dh, lower=with_lo)
                    _better(res, rows, np.sqrt(vh), None if vl is None else np.sqrt(vl),
                            offset)
                else:
                    _sampled_block(res, rows, np.arange(m), w1, w2, dl, dh, offset, npts, extremes,
                                   None if rad is None else
                                   _slice(rad, rows, offset, npts,
                                          r_pad if rad.shape[0] == 1 else r_pad[rows]).T)
            ne1 = p00 * ea + p01 * eb
            ne2 = p10 * ea + p11 * eb
            if nxt is not None and offset + c == nxt:
                v = refs[rows, seg]
                vn = refs[rows, seg + 1]
                ne1 = ne1 + (v[:, 0] - vn[:, 0])
                ne2 = ne2 + (v[:, 1] - vn[:, 1])
            if one_batch:
                new_e1, new_e2 = ne1, ne2
            else:
                new_e1[b0:b0 + m] = ne1
                new_e2[b0:b0 + m] = ne2
        offset += c
        e1[active] = new_e1
        e2[active] = new_e2
        res.steps[active] = offset
        hi, lo = res.hi[active], res.lo[active]
        und = ~decided[active]
        bad = und & ~((u_max - hi >= eps) & (lo - u_min >= eps))
        res.why[active[bad]] = WHY_STEP
        decided[active[bad]] = True
        if offset >= t_sw:
            tail = g_tail * np.hypot(r00 * new_e1 + r01 * new_e2, r10 * new_e1 + r11 * new_e2)
            res.tail[active] = tail
            sh, sl = sh_eff[active], sl_eff[active]
            good = (und & ~bad & (u_max - np.maximum(hi, sh + tail) >= eps)
                    & (np.minimum(lo, sl - tail) - u_min >= eps))
            idx = active[good]
            res.admitted[idx] = True
            res.why[idx] = WHY_ADMITTED
            decided[idx] = True
            done = decided[active]
            if extremes:
                done &= (((hi >= sh + tail) | (tail <= TAIL_TOL))
                         & ((lo <= sl - tail) | (tail <= TAIL_TOL)))
        else:
            done = np.zeros(active.size, dtype=bool)
        active = active[~done]
    res.capped[active] = True
    if not cont:
        res.phi, res.phi_step, res.phi_vg = res.hi, res.hi_step, res.hi_vg
        res.plo, res.plo_step, res.plo_vg = res.lo, res.lo_step, res.lo_vg
    return res


def _continuous_chunk(ld, res, rows, ri, w1, w2, ea_, eb_, offset, c, h, extremes_):
    """Grid-point values and inter-sample bounds of one chunk (continuous kind)."""
    u_hi, at_hi, u_lo, d_lo = _extremes(w1, w2, ld.d_min, ld.d_max)
    sqrt_dmin, sqrt_dmax = np.sqrt(ld.d_min), np.sqrt(ld.d_max)
    j = np.argmax(u_hi, axis=1)
    v = u_hi[ri, j]
    better = v > res.phi[rows]
    idx = rows[better]
    res.phi[idx] = v[better]
    res.phi_step[idx] = offset + j[better]
    res.phi_vg[idx] = np.where(at_hi[ri, j][better], sqrt_dmax, sqrt_dmin)
    j = np.argmin(u_lo, axis=1)
    v = u_lo[ri, j]
    better = v < res.plo[rows]
    idx = rows[better]
    res.plo[idx] = v[better]
    res.plo_step[idx] = offset + j[better]
    res.plo_vg[idx] = np.sqrt(d_lo[ri, j][better])
    p00, p01, p10, p11 = (a[:c + 1] for a in ld.pw)
    en = np.hypot(ea_ * p00 + eb_ * p01, ea_ * p10 + eb_ * p11)[:, :-1]
    a00, a01, a10, a11 = (a[:c + 1] for a in ld.kap)
    kan = np.hypot(ea_ * a00 + eb_ * a01, ea_ * a10 + eb_ * a11)[:, :-1]
    up = np.maximum(u_hi[:, :-1], u_hi[:, 1:]) + (h * h * ld.c2 / (8.0 * ld.vg_min)) * en
    lw = (0.5 * (u_lo[:, :-1] + u_lo[:, 1:]) - (0.5 * h / ld.vg_min) * (kan + (h * ld.c2) * en))
    j = np.argmax(up, axis=1)
    v = up[ri, j]
    better = v > res.hi[rows]
    idx = rows[better]
    jb, rb = j[better], ri[better]
    res.hi[idx] = v[better]
    res.hi_step[idx] = offset + jb
    second = u_hi[rb, jb + 1] > u_hi[rb, jb]
    at_max = np.where(second, at_hi[rb, jb + 1], at_hi[rb, jb])
    res.hi_vg[idx] = np.where(at_max, sqrt_dmax, sqrt_dmin)
    j = np.argmin(lw, axis=1)
    v = lw[ri, j]
    better = v < res.lo[rows]
    idx = rows[better]
    jb, rb = j[better], ri[better]
    res.lo[idx] = v[better]
    res.lo_step[idx] = offset + jb
    second = u_lo[rb, jb + 1] < u_lo[rb, jb]
    res.lo_vg[idx] = np.sqrt(np.where(second, d_lo[rb, jb + 1], d_lo[rb, jb]))


def steady_one(ld: LoopData, p_ref: float, q_ref: float):
    """Box extremes of one reference's steady state: ``(s_lo, vg_lo, s_hi, vg_hi)`` floats (V)."""
    f00, f01, f10, f11 = ld.ff_floats
    # the one formula on scalars (the same IEEE operations as on arrays: the same bits)
    hi, at_hi, lo, ds = _extremes(p_ref * f00 + q_ref * f10, p_ref * f01 + q_ref * f11,
                                  ld.d_min, ld.d_max)
    return (float(lo), math.sqrt(ds), float(hi), ld.vg_max if at_hi else ld.vg_min)


def walk_one(ld: LoopData, x0_p: float, x0_q: float, p_ref: float, q_ref: float, *,
             extremes: bool = False, max_steps: int = MAX_STEPS, eps: float = EPS,
             steady=None, d_lo=None, d_hi=None) -> Walk:
    """The fast path of :func:`walk` for one trajectory, one reference, no radius.

    ``d_lo``/``d_hi``: optional grid envelope as squared per-step bounds (V^2,
    1-D, already intersected with the box; the box after them), as :func:`walk`
    slices them.

    The same operations in the same order as :func:`walk` (the one formula
    :func:`inv_certificate._voltage.extremes_sq` per block, the same block
    schedule and tests), without the bookkeeping of N rows: bit-identical
    results. The blocks below :data:`FINE_STEPS` are evaluated in one array
    pass (one row per block, each from the error at its start, computed as
    the walk computes it) and then judged block by block, in order. Returns a
    :class:`Walk` whose fields are 1-element lists. ``steady``:
    :func:`steady_one` of the reference, if the caller has it.
    """
    u_min, u_max = ld.u_min, ld.u_max
    f00, f01, f10, f11 = ld.ff_floats
    r00, r01, r10, r11 = ld.r_floats
    g_tail = ld.g_tail
    d_min, d_max = ld.d_min, ld.d_max
    sqrt_dmin, sqrt_dmax = math.sqrt(d_min), math.sqrt(d_max)
    wi1 = p_ref * f00 + q_ref * f10
    wi2 = p_ref * f01 + q_ref * f11
    if steady is None:
        steady = steady_one(ld, p_ref, q_ref)
    s_lo, s_hi = steady[0], steady[2]
    e1, e2 = x0_p - p_ref, x0_q - q_ref
    decided = not ((u_max - s_hi >= eps) and (s_lo - u_min >= eps))
    why = WHY_STEADY if decided else WHY_CAP
    admitted = False
    tail = g_tail * float(np.hypot(r00 * e1 + r01 * e2, r10 * e1 + r11 * e2))
    if not decided and (u_max - (s_hi + tail) >= eps) and ((s_lo - tail) - u_min >= eps):
        admitted, why, decided = True, WHY_ADMITTED, True
    hi, hi_k, hi_vg = -math.inf, -1, math.nan
    lo, lo_k, lo_vg = math.inf, -1, math.nan
    offset = 0
    capped = False
    kp00, kp01, kp10, kp11 = ld.kp
    pw0, pw1, pw2, pw3 = ld.pw
    n_band = 0 if d_lo is None else d_lo.shape[0]
    done = decided and not extremes
    while not done:
        if offset >= max_steps:
            capped = True
            break
        c = chunk_schedule(offset)
        nb = 1
        if offset < FINE_STEPS:     # every block up to FINE_STEPS (and max_steps) at once
            nb = min((FINE_STEPS - offset) // c, -(-(max_steps - offset) // c))
        # the error at each block's start, as walk() computes it (pw[c] per block)
        p00, p01, p10, p11 = pw0[c], pw1[c], pw2[c], pw3[c]
        es1 = [e1]
        es2 = [e2]
        for _ in range(nb):
            ne1 = p00 * e1 + p01 * e2
            e2 = p10 * e1 + p11 * e2
            e1 = ne1
            es1.append(e1)
            es2.append(e2)
        end = offset + nb * c
        # one row per block, (blocks, steps): the walk's elementwise operations
        ea1 = np.array(es1)
        ea2 = np.array(es2)
        ea = ea1[:nb, None]
        eb = ea2[:nb, None]
        w1 = ea * kp00[:c]
        w1 += eb * kp01[:c]
        np.subtract(wi1, w1, out=w1)
        w2 = ea * kp10[:c]
        w2 += eb * kp11[:c]
        np.subtract(wi2, w2, out=w2)
        if offset >= n_band:
            dl, dh = d_min, d_max
        else:
            dl = _band_slice(d_lo, offset, end, d_min).reshape(nb, c)
            dh = _band_slice(d_hi, offset, end, d_max).reshape(nb, c)
        hi2, at_hi, lo2, ds = extremes_sq(w1, w2, dl, dh)
        jh_a = hi2.argmax(axis=1)
        jl_a = lo2.argmin(axis=1)
        bi = np.arange(nb)
        vhs = np.sqrt(hi2[bi, jh_a]).tolist()
        vls = np.sqrt(lo2[bi, jl_a]).tolist()
        e1n, e2n = ea1[1:], ea2[1:]
        tails = (g_tail * np.hypot(r00 * e1n + r01 * e2n, r10 * e1n + r11 * e2n)).tolist()
        jhs = jh_a.tolist()
        jls = jl_a.tolist()
        for b in range(nb):
            vh, vl = vhs[b], vls[b]
            if vh > hi:
                jh = jhs[b]
                hi, hi_k = vh, offset + jh
                if extremes:
                    if dl.__class__ is np.ndarray:
                        hi_vg = math.sqrt(float(dh[b, jh] if at_hi[b, jh] else dl[b, jh]))
                    else:
                        hi_vg = sqrt_dmax if at_hi[b, jh] else sqrt_dmin
            if vl < lo:
                jl = jls[b]
                lo, lo_k = vl, offset + jl
                if extremes:
                    lo_vg = math.sqrt(ds[b, jl])
            offset += c
            tail = tails[b]
            bad = False
            if not decided and not ((u_max - hi >= eps) and (lo - u_min >= eps)):
                why, decided, bad = WHY_STEP, True, True
            if (not decided and not bad and (u_max - max(hi, s_hi + tail) >= eps)
                    and (min(lo, s_lo - tail) - u_min >= eps)):
                admitted, why, decided = True, WHY_ADMITTED, True
            if decided and (not extremes or (((hi >= s_hi + tail) or (tail <= TAIL_TOL))
                                             and ((lo <= s_lo - tail) or (tail <= TAIL_TOL)))):
                done = True
                break
        e1, e2 = es1[b + 1], es2[b + 1]
    return Walk(admitted=[admitted], why=[why], hi=[hi], hi_step=[hi_k], hi_vg=[hi_vg],
                lo=[lo], lo_step=[lo_k], lo_vg=[lo_vg], phi=[hi], phi_step=[hi_k],
                phi_vg=[hi_vg], plo=[lo], plo_step=[lo_k], plo_vg=[lo_vg], s_lo=[s_lo],
                s_hi=[s_hi], noise_tail=[0.0], tail=[tail], steps=[offset], capped=[capped])


def block_end(m: int) -> int:
    """The first block boundary of :func:`chunk_schedule` at or after step ``m``."""
    o = 0
    while o < m:
        o += chunk_schedule(o)
    return o


def _band_slice(d, start, end, pad):
    """``d[start:end]`` of a 1-D per-step array, padded with ``pad`` past its end."""
    if end <= d.shape[0]:
        return d[start:end]
    out = np.full(end - start, pad)
    m = d.shape[0] - start
    if m > 0:
        out[:m] = d[start:]
    return out

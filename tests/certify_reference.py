"""A frozen copy of ``certify`` on the request path as it was before the speed work (issue 25),
for the tests that compare decisions, margins and reasons with the fast path.

The nominal sampled certificate only (the box, exact measurements, no uncertainty, no delay,
the default margin): the copy of ``inv_certificate.certificate.certify`` at commit 044cc96 with
the branches it does not take removed, and of the one-row walk (``_walk.walk_one``,
``_walk.steady_one``) and the closed form (``_voltage``) it calls, verbatim. Only the loop's
cached data (``inv_certificate._walk.loop_data``: matrices, Lyapunov tail, stored powers) and the
value types are taken from the package. Do not edit to follow the package: it is the reference.
"""

from __future__ import annotations

import math
import time

import numpy as np

from inv_certificate._loop import (EPS, FINE_STEPS, MAX_STEPS, TAIL_TOL, WHY_ADMITTED, WHY_CAP,
                                   WHY_STEADY, WHY_STEP, chunk_schedule, loop_data)
from inv_certificate.records import Binding, Witness, _make_certificate

__all__ = ['certify_reference']

_BIND_TOL = 1e-12


class _Walk:
    def __init__(self, **kw):
        self.__dict__.update(kw)


class _walk:                      # the names the copied functions use
    WHY_STEADY = WHY_STEADY
    WHY_STEP = WHY_STEP


Walk = _Walk


def certify_reference(params, x_ref, x0, gain, ts=1e-3, eps=EPS):
    """The nominal certificate as ``certify(params, x_ref, x0, gain, ts=ts)`` decided it."""
    t_start = time.perf_counter()
    mode = 'sampled'
    x_ref = np.array([float(x_ref[0]), float(x_ref[1])])
    x0 = np.array([float(x0[0]), float(x0[1])])
    k = np.array(gain, dtype=float).reshape(2, 2)
    ld = loop_data(params, tuple(k.ravel().tolist()), 'sampled', ts)
    p_ref, q_ref = float(x_ref[0]), float(x_ref[1])
    steady = steady_one(ld, p_ref, q_ref)
    s_lo, s_vg_lo, s_hi, s_vg_hi = steady
    kl = k.tolist()
    common = dict(mode=mode, gain=(tuple(kl[0]), tuple(kl[1])), ts=ts,
                  x0=(float(x0[0]), float(x0[1])), x_ref=(p_ref, q_ref),
                  params=params, steady_u_min=s_lo, steady_u_max=s_hi, margin=eps)
    res = walk_one(ld, float(x0[0]), float(x0[1]), p_ref, q_ref, extremes=True,
                   steady=steady, eps=eps)
    h = ld.h
    hi, lo, tail = float(res.hi[0]), float(res.lo[0]), float(res.tail[0])
    hi_k, lo_k = int(res.hi_step[0]), int(res.lo_step[0])
    hi_vg, lo_vg = float(res.hi_vg[0]), float(res.lo_vg[0])
    steps, capped = int(res.steps[0]), bool(res.capped[0])
    why = int(res.why[0])
    admitted = bool(res.admitted[0])
    if not (math.isfinite(hi) and math.isfinite(lo) and math.isfinite(tail)):
        raise ValueError('the walk produced non-finite voltages for this input; refused')
    u_max_worst = max(hi, s_hi)
    u_min_worst = min(lo, s_lo)
    if hi >= s_hi - _BIND_TOL:
        b_hi = Binding(hi_k, hi_k * h, hi_vg, 'upper')
    else:
        b_hi = Binding(None, None, s_vg_hi, 'upper')
    if lo <= s_lo + _BIND_TOL:
        b_lo = Binding(lo_k, lo_k * h, lo_vg, 'lower')
    else:
        b_lo = Binding(None, None, s_vg_lo, 'lower')
    m_lo, m_hi = u_min_worst - params.u_min, params.u_max - u_max_worst
    binding = b_lo if m_lo < m_hi else b_hi
    witness = None
    kind = ld.kind
    if admitted:
        where = _where(binding.step, binding.time, kind)
        side = 'lower' if binding is b_lo else 'upper'
        m = m_lo if binding is b_lo else m_hi
        reason = (f'admitted: for every V_G in [{params.vg_min:.2f}, {params.vg_max:.2f}] V the '
                  f'inverter voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V over '
                  f'the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V); '
                  f'closest: {m:.3f} V from the {side} limit {where} with V_G = '
                  f'{binding.vg:.2f} V')
        if capped:
            reason += (f'; extremes known to within {tail:.2g} V only (the {steps}-step '
                       f'cap was reached, the decision is proved)')
    else:
        witness = _witness(params, res, h, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)
        reason = _reject_reason(params, kind, why, witness, res, s_lo, s_vg_lo, s_hi, s_vg_hi,
                                hi, lo, tail, steps, h, eps)
        if witness is None and abs(min(m_lo, m_hi)) <= eps and 'no margin' not in reason:
            reason = (f'rejected: no margin (the worst case is within {eps:g} V of a limit, '
                      f'no witness is claimed): ' + reason)
    return _make_certificate(admitted=admitted, u_min_worst=u_min_worst, u_max_worst=u_max_worst,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=steps, tail_bound=tail,
                             horizon_capped=capped, grid_step=h,
                             compute_time_s=time.perf_counter() - t_start, **common)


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


def _extremes(w1, w2, d_lo, d_hi, radius=None):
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


def steady_one(ld: LoopData, p_ref: float, q_ref: float):
    """Box extremes of one reference's steady state: ``(s_lo, vg_lo, s_hi, vg_hi)`` floats (V)."""
    f00, f01, f10, f11 = ld.ff_floats
    hi, at_hi, lo, ds = _extremes(np.array([p_ref * f00 + q_ref * f10]),
                                  np.array([p_ref * f01 + q_ref * f11]), ld.d_min, ld.d_max)
    return (float(lo[0]), math.sqrt(ds[0]), float(hi[0]),
            ld.vg_max if at_hi[0] else ld.vg_min)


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


def _band_slice(d, start, end, pad):
    """``d[start:end]`` of a 1-D per-step array, padded with ``pad`` past its end."""
    if end <= d.shape[0]:
        return d[start:end]
    out = np.full(end - start, pad)
    m = d.shape[0] - start
    if m > 0:
        out[:m] = d[start:]
    return out


def _ms(t):
    ms = t * 1e3
    return f'{ms:.1f} ms' if ms >= 1.0 or ms == 0.0 else f'{ms:.3g} ms'


def _where(step, t, kind):
    if step is None:
        return 'in steady state'
    if kind == 'continuous':
        return f'at t = {_ms(t)} (grid point {step})'
    return f'at step {step} ({_ms(t)})'


def _limit_words(limit, u, p):
    if limit == 'upper':
        return f'reach {u:.4f} V, above the {p.u_max:.2f} V upper limit'
    return f'fall to {u:.4f} V, below the {p.u_min:.2f} V lower limit'


# --------------------------------------------------------------------------- certify


def _witness(params, res, h, s_lo, s_vg_lo, s_hi, s_vg_hi, eps=EPS):
    """A counterexample only where U exceeds a limit by more than the margin, else None."""
    ex_hi = float(res.phi[0]) - params.u_max
    ex_lo = params.u_min - float(res.plo[0])
    if max(ex_hi, ex_lo) > eps:
        if ex_hi >= ex_lo:
            k = int(res.phi_step[0])
            return Witness(k, k * h, float(res.phi_vg[0]), float(res.phi[0]), 'upper')
        k = int(res.plo_step[0])
        return Witness(k, k * h, float(res.plo_vg[0]), float(res.plo[0]), 'lower')
    return _steady_witness(params, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)


def _steady_witness(params, s_lo, s_vg_lo, s_hi, s_vg_hi, eps=EPS):
    ex_hi, ex_lo = s_hi - params.u_max, params.u_min - s_lo
    if max(ex_hi, ex_lo) <= eps:
        return None
    if ex_hi >= ex_lo:
        return Witness(None, None, s_vg_hi, s_hi, 'upper')
    return Witness(None, None, s_vg_lo, s_lo, 'lower')


def _no_margin(params, u, limit, where, eps=EPS):
    lim = params.u_max if limit == 'upper' else params.u_min
    return (f'rejected: no margin: {where} the inverter voltage reaches {u:.10g} V, within '
            f'{eps:g} V of the {limit} limit {lim:.2f} V (admission needs a margin >= {eps:g} V); '
            f'no witness is claimed')


def _reject_reason(params, kind, why, witness, res, s_lo, s_vg_lo, s_hi, s_vg_hi, hi, lo,
                   tail, steps, h, eps=EPS):
    if witness is not None:
        held = 'held at' if kind == 'sampled' else 'at'
        return (f'rejected: {_where(witness.step, witness.time, kind)} with V_G {held} '
                f'{witness.vg:.2f} V the inverter voltage would '
                f'{_limit_words(witness.limit, witness.u, params)}')
    if why == _walk.WHY_STEADY:
        upper = params.u_max - s_hi <= s_lo - params.u_min
        u, vg = (s_hi, s_vg_hi) if upper else (s_lo, s_vg_lo)
        return _no_margin(params, u, 'upper' if upper else 'lower',
                          f'in steady state with V_G at {vg:.2f} V', eps)
    if why == _walk.WHY_STEP:
        p_hi, p_lo = float(res.phi[0]), float(res.plo[0])
        upper = params.u_max - p_hi <= p_lo - params.u_min
        margin = params.u_max - p_hi if upper else p_lo - params.u_min
        if kind == 'continuous' and margin >= eps:
            return (f'rejected (conservatively): no grid point comes within {eps:g} V of a '
                    f'limit, but the inter-sample bound cannot exclude U reaching '
                    f'[{lo:.4f}, {hi:.4f}] V between grid points (limits '
                    f'[{params.u_min:.2f}, {params.u_max:.2f}] V)')
        k = int(res.phi_step[0] if upper else res.plo_step[0])
        return _no_margin(params, p_hi if upper else p_lo, 'upper' if upper else 'lower',
                          _where(k, k * h, kind), eps)
    return (f'rejected (conservatively): the error decays too slowly to be certified '
            f'within {steps} steps; the tail bound is still {tail:.3g} V, '
            f'more than the margin left; no witness is claimed')

"""The request path of the one-row walk (ROS-free): one trajectory, one reference, the V_G box.

``certify`` on the request path (mode sampled, the box, exact measurements, the nominal plant,
no delay) calls :func:`steady_floats` and :func:`walk_box` instead of
:func:`inv_certificate._walk.steady_one` and :func:`inv_certificate._walk.walk_one`
(``extremes=True``). They are the same operations on the same operands in the same order, so
every value is bit-identical (``tests/unit/test_certify_fast.py`` compares every field of the
certificate with a frozen copy of the walk as it was); they only spend less time around them:

* the steady state in Python floats (``+ - * /`` and ``sqrt`` are correctly rounded in numpy
  and in Python alike; ``min``/``max`` of finite numbers are exact);
* the blocks of 16 steps (up to step 80) in Python floats, block by block (a decision
  takes 32-80 steps; the walk evaluates the five blocks in one array pass), the same
  elementwise operations per step; ``max(a, b) + 2 w1`` taken as ``max(a + 2 w1, b + 2 w1)``
  (rounding is monotone: the same number), the first largest and smallest kept as
  ``argmax``/``argmin`` keep them;
* the longer blocks as one (2, blocks, steps) array for both offset components, the lower
  end of the closed form folded into the upper one where every ``d* = clamp(||w||, d_lo,
  d_hi)`` is ``d_lo`` (then ``U^2(d*) = U^2(d_lo)``, the same operations); which end the
  largest U is at (``b >= a``) is recomputed for the one element that needs it;
* the tail bound's arguments in Python floats, one ``np.hypot`` per pass (numpy's hypot, as the
  walk: Python's ``math.hypot`` may round differently).

Anything the request path does not cover (a squared voltage <= 0 in a pass, where the walk's
clamp at 0 would decide the index) returns None: the caller then runs the general walk.
"""

from __future__ import annotations

import math

import numpy as np

from inv_certificate._loop import (FINE_STEPS, MAX_STEPS, TAIL_TOL, WHY_ADMITTED, WHY_CAP,
                                   WHY_STEADY, WHY_STEP, LoopData, chunk_schedule)

__all__ = ['steady_floats', 'walk_box']


def steady_floats(ld: LoopData, p_ref: float, q_ref: float):
    """:func:`inv_certificate._walk.steady_one` in Python floats (the same bits):
    ``(s_lo, vg_lo, s_hi, vg_hi, wi1, wi2)``, the last two the steady offset (V^2)."""
    f00, f01, f10, f11 = ld.ff_floats
    d_lo, d_hi = ld.d_min, ld.d_max
    w1 = p_ref * f00 + q_ref * f10
    w2 = p_ref * f01 + q_ref * f11
    nw2 = w1 * w1 + w2 * w2
    tw1 = w1 + w1
    a = nw2 / d_lo + d_lo
    b = nw2 / d_hi + d_hi
    ds = min(max(math.sqrt(nw2), d_lo), d_hi)
    lo2 = max(nw2 / ds + ds + tw1, 0.0)
    hi = math.sqrt(max(max(a, b) + tw1, 0.0))
    return (math.sqrt(lo2), math.sqrt(ds), hi, ld.vg_max if b >= a else ld.vg_min, w1, w2)


def _consts(ld, c):
    """Per (loop, block length): the gain's stored powers stacked (2, 1, c) and the box's ends."""
    cache = ld.__dict__.setdefault('_box_consts', {})
    got = cache.get(c)
    if got is None:
        k00, k01, k10, k11 = ld.kp
        ka = np.ascontiguousarray(np.stack([k00[:c], k10[:c]])[:, None, :])
        kb = np.ascontiguousarray(np.stack([k01[:c], k11[:c]])[:, None, :])
        dd = np.array([ld.d_min, ld.d_max]).reshape(2, 1, 1)
        got = cache[c] = (ka, kb, dd)
    return got


def walk_box(ld: LoopData, e1: float, e2: float, wi1: float, wi2: float, s_lo: float,
             s_hi: float, eps: float):
    """``walk_one(ld, ..., extremes=True)`` in the box from the error ``(e1, e2)`` (W, var) and
    the steady offset ``(wi1, wi2)``; ``s_lo``, ``s_hi`` from :func:`steady_floats`.

    Returns ``(admitted, why, hi, hi_step, hi_vg, lo, lo_step, lo_vg, tail, steps, capped)``
    (floats, ints, bools: the walk's values), or None (the caller runs the general walk).
    """
    u_min, u_max = ld.u_min, ld.u_max
    r00, r01, r10, r11 = ld.r_floats
    g_tail = ld.g_tail
    d_min, d_max = ld.d_min, ld.d_max
    sqrt_dmin, sqrt_dmax = math.sqrt(d_min), math.sqrt(d_max)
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
    pw0, pw1, pw2, pw3 = ld.pw
    kp00, kp01, kp10, kp11 = ld.kp
    max_steps = MAX_STEPS
    wi = np.array([wi1, wi2]).reshape(2, 1, 1)
    while True:
        if offset >= max_steps:
            capped = True
            break
        c = chunk_schedule(offset)
        nb = 1
        if offset < FINE_STEPS:
            nb = min((FINE_STEPS - offset) // c, -(-(max_steps - offset) // c))
        p00, p01, p10, p11 = float(pw0[c]), float(pw1[c]), float(pw2[c]), float(pw3[c])
        es1 = [e1]
        es2 = [e2]
        ta = []
        tb = []
        for _ in range(nb):
            ne1 = p00 * e1 + p01 * e2
            e2 = p10 * e1 + p11 * e2
            e1 = ne1
            es1.append(e1)
            es2.append(e2)
            ta.append(r00 * e1 + r01 * e2)
            tb.append(r10 * e1 + r11 * e2)
        if offset < FINE_STEPS:        # blocks of 16 steps: in Python floats, block by block
            tails = np.hypot(ta, tb).tolist()
            ks = _klists(ld, c)
            blocks = None
        else:
            ka, kb, dd = _consts(ld, c)
            ee = np.array((es1[:nb], es2[:nb], ta, tb))             # (4, nb)
            tails = np.hypot(ee[2], ee[3]).tolist()
            w = ee[0, :, None] * ka                                # (2, nb, c): w1, w2
            w += ee[1, :, None] * kb
            np.subtract(wi, w, out=w)
            sq = w * w
            nw2 = sq[0]
            nw2 += sq[1]                                           # w1 * w1 + w2 * w2
            w1 = w[0]
            tw1 = w1 + w1
            ab = nw2 / dd
            ab += dd                                               # a = nw2/d_lo + d_lo, b
            # every d* = clamp(||w||, d_lo, d_hi) is d_lo (sqrt is monotone)
            low_end = math.sqrt(nw2.item(int(nw2.argmax()))) <= d_min
            if low_end:
                ab += tw1
                lo2 = ab[0]                                        # U^2(d_lo) = U^2(d*)
                ds = None
            else:
                ds = np.sqrt(nw2)
                np.maximum(ds, d_min, out=ds)
                np.minimum(ds, d_max, out=ds)
                lo2 = nw2 / ds
                lo2 += ds
                lo2 += tw1
                ab += tw1
            hi2 = np.maximum(ab[0], ab[1])
            jhs = hi2.argmax(axis=1).tolist()
            jls = lo2.argmin(axis=1).tolist()
            vhs = [hi2.item(b * c + j) for b, j in enumerate(jhs)]
            vls = [lo2.item(b * c + j) for b, j in enumerate(jls)]
            if min(vhs) <= 0.0 or min(vls) <= 0.0:
                return None                                        # the clamp at 0 would decide
            blocks = True
        for b in range(nb):
            if blocks is None:
                got = _block(es1[b], es2[b], wi1, wi2, ks, d_min, d_max)
                if got is None:
                    return None                                # the clamp at 0 would decide
                vh2, jh, top_hi, vl2, jl, ds_l = got
                vh = math.sqrt(vh2)
                vl = math.sqrt(vl2)
                if vh > hi:
                    hi, hi_k = vh, offset + jh
                    hi_vg = sqrt_dmax if top_hi else sqrt_dmin
                if vl < lo:
                    lo, lo_k = vl, offset + jl
                    lo_vg = math.sqrt(ds_l)
            else:
                vh = math.sqrt(vhs[b])
                vl = math.sqrt(vls[b])
                if vh > hi:
                    jh = jhs[b]
                    hi, hi_k = vh, offset + jh
                    hi_vg = sqrt_dmax if _at_hi(ab, b, jh, es1[b], es2[b], wi1, wi2, kp00, kp01,
                                                kp10, kp11, d_min, d_max) else sqrt_dmin
                if vl < lo:
                    jl = jls[b]
                    lo, lo_k = vl, offset + jl
                    lo_vg = sqrt_dmin if ds is None else math.sqrt(float(ds[b, jl]))
            offset += c
            tail = g_tail * tails[b]
            bad = False
            if not decided and not ((u_max - hi >= eps) and (lo - u_min >= eps)):
                why, decided, bad = WHY_STEP, True, True
            if (not decided and not bad and (u_max - max(hi, s_hi + tail) >= eps)
                    and (min(lo, s_lo - tail) - u_min >= eps)):
                admitted, why, decided = True, WHY_ADMITTED, True
            if decided and (((hi >= s_hi + tail) or (tail <= TAIL_TOL))
                            and ((lo <= s_lo - tail) or (tail <= TAIL_TOL))):
                return (admitted, why, hi, hi_k, hi_vg, lo, lo_k, lo_vg, tail, offset, capped)
        e1, e2 = es1[nb], es2[nb]
    return (admitted, why, hi, hi_k, hi_vg, lo, lo_k, lo_vg, tail, offset, capped)


def _klists(ld, c):
    """The gain's stored powers ``kp[:c]`` as Python floats, per (loop, block length)."""
    cache = ld.__dict__.setdefault('_box_klists', {})
    got = cache.get(c)
    if got is None:
        got = cache[c] = tuple(a[:c].tolist() for a in ld.kp)
    return got


def _block(e1, e2, wi1, wi2, ks, d_lo, d_hi):
    """One block in Python floats, step by step: the walk's elementwise operations on the same
    operands (its per-element closed form, :func:`inv_certificate._voltage.extremes_sq`).

    Returns ``(hi2, j_hi, at_hi, lo2, j_lo, d_star)``: the largest U^2 of the block and its
    first step, whether it is at ``d_hi`` (the walk's ``b >= a``), the smallest U^2, its first
    step and its ``d*``; None where a U^2 <= 0 (the walk's clamp at 0 would decide).
    """
    k00, k01, k10, k11 = ks
    bh = bl = None
    jh = jl = 0
    ah = bhv = 0.0
    dsl = d_lo
    for j in range(len(k00)):
        w1 = wi1 - (e1 * k00[j] + e2 * k01[j])
        w2 = wi2 - (e1 * k10[j] + e2 * k11[j])
        nw2 = w1 * w1 + w2 * w2
        tw1 = w1 + w1
        a = nw2 / d_lo + d_lo
        b = nw2 / d_hi + d_hi
        x = a + tw1
        y = b + tw1
        h = x if x >= y else y                  # max(a, b) + 2 w1: rounding is monotone
        if bh is None or h > bh:
            bh, jh, ah, bhv = h, j, a, b
        s = math.sqrt(nw2)
        if s <= d_lo:
            lw, ds = x, d_lo                    # d* = d_lo: U^2(d*) = U^2(d_lo)
        else:
            ds = s if s <= d_hi else d_hi
            lw = nw2 / ds + ds + tw1
        if bl is None or lw < bl:
            bl, jl, dsl = lw, j, ds
    if bh <= 0.0 or bl <= 0.0:
        return None
    return bh, jh, bhv >= ah, bl, jl, dsl


def _at_hi(ab, b, j, e1, e2, wi1, wi2, k00, k01, k10, k11, d_lo, d_hi):
    """The walk's ``b >= a`` (the largest U at ``d_hi``) at block ``b``, step ``j``: from
    ``ab`` (``a + 2 w1``, ``b + 2 w1``) where they differ (rounding is monotone), else from
    the element's own operands (the walk's operations, in Python floats)."""
    x, y = float(ab[0, b, j]), float(ab[1, b, j])
    if x != y:
        return y > x
    w1 = wi1 - (e1 * float(k00[j]) + e2 * float(k01[j]))
    w2 = wi2 - (e1 * float(k10[j]) + e2 * float(k11[j]))
    nw2 = w1 * w1 + w2 * w2
    return nw2 / d_hi + d_hi >= nw2 / d_lo + d_lo

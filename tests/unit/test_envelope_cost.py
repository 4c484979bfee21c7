"""The fast envelope path (issue 12, cost <= 1.2x the box) decides exactly as before.

* :func:`_previous_walk` is the walk as it was before the cost work (chunks of 16, 64, 512,
  4096 steps, one chunk per pass, the closed form written out here), for one trajectory
  with the box or a band: ``certify`` (box, envelope, ``rate = inf``) must give its decision
  and its worst-case U to 1e-12 V, and ``achievable_mask`` its decisions, on random gains,
  envelopes (measured V_G, rates, delays, errors), initial states and setpoints.
* the multi-row walk (maps: (steps, rows) layout, batches, the lower side skipped where the
  tail settles it) and the one-row walk (blocks evaluated in one pass) give bit-identical
  values and decisions to each other;
* ``row_extremes_sq`` is bit-identical to ``extremes_sq`` reduced per row;
* the per-envelope cache keys on the value (an equal envelope is the same, another is not).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_certificate import GridEnvelope, achievable_mask, certify
from inv_certificate import _walk
from inv_certificate._voltage import extremes_sq, row_extremes_sq
from inv_certificate.domain import paper_domain
from inv_core import PlantParams, is_stabilising

P = PlantParams()
TS = 1e-3
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])
EPS = 1e-9


def _old_schedule(offset):
    if offset < 16:
        return 16
    if offset < 80:
        return 64
    return 512 if offset < 8192 else 4096


def _band_sq(env, n):
    """The band's definition (issue 12) squared, the box from its first covering step."""
    if env is None or math.isinf(env.rate):
        return None, None
    k = np.arange(n)
    hw = env.measurement_error + env.rate * ((env.steps_since_measurement + k) * TS)
    lo = np.clip(env.vg_measured - hw, P.vg_min, P.vg_max)
    hi = np.clip(env.vg_measured + hw, P.vg_min, P.vg_max)
    return lo * lo, hi * hi


def _u2(w1, w2, d):
    return d + 2.0 * w1 + (w1 * w1 + w2 * w2) / d


_POWERS: dict = {}


def _powers(ld):
    """(K M^j, M^j) for j = 0..4096, by repeated multiplication (computed here)."""
    key = (ld.k.tobytes(), ld.step.tobytes())
    if key not in _POWERS:
        mp = [np.eye(2)]
        for _ in range(4096):
            mp.append(ld.step @ mp[-1])
        mp = np.array(mp)
        _POWERS[key] = (ld.k @ mp, mp)
    return _POWERS[key]


def _previous_walk(ld, x0, x_ref, env, max_steps=1 << 20):
    """Decision and worst-case U (V) of the previous implementation (one trajectory,
    extremes exact): ``(admitted, u_min_worst, u_max_worst)``."""
    k, ff = ld.k, ld.ff
    w_inf = np.asarray(x_ref, float) @ ff
    d_lo_band, d_hi_band = _band_sq(env, 1 << 17)
    dmin, dmax = P.d_min, P.d_max
    # steady state over the box
    nw = math.hypot(*w_inf)
    ds = min(max(nw, dmin), dmax)
    s_hi = math.sqrt(max(_u2(*w_inf, dmin), _u2(*w_inf, dmax)))
    s_lo = math.sqrt(max(_u2(*w_inf, ds), 0.0))
    e = np.asarray(x0, float) - np.asarray(x_ref, float)
    r = ld.r
    g_tail = ld.g_tail

    def tail_of(e):
        return g_tail * float(np.linalg.norm(r @ e))
    decided = not (P.u_max - s_hi >= EPS and s_lo - P.u_min >= EPS)
    admitted = False
    tail = tail_of(e)
    if not decided and P.u_max - (s_hi + tail) >= EPS and (s_lo - tail) - P.u_min >= EPS:
        admitted, decided = True, True
    hi, lo = -math.inf, math.inf
    offset = 0
    kps = _powers(ld)
    while offset < max_steps:
        c = _old_schedule(offset)
        w = w_inf[None, :] - kps[0][:c] @ e                   # K M^j e, j < c
        if d_lo_band is None or offset >= d_lo_band.shape[0]:
            dl = np.full(c, dmin)
            dh = np.full(c, dmax)
        else:
            dl = d_lo_band[offset:offset + c]
            dh = d_hi_band[offset:offset + c]
        w1, w2 = w[:, 0], w[:, 1]
        hi2 = np.maximum(_u2(w1, w2, dl), _u2(w1, w2, dh))
        dst = np.clip(np.hypot(w1, w2), dl, dh)
        lo2 = np.maximum(_u2(w1, w2, dst), 0.0)
        hi = max(hi, math.sqrt(max(float(hi2.max()), 0.0)))
        lo = min(lo, math.sqrt(float(lo2.min())))
        e = kps[1][c] @ e
        offset += c
        bad = False
        if not decided and not (P.u_max - hi >= EPS and lo - P.u_min >= EPS):
            decided, bad = True, True
        tail = tail_of(e)
        if (not decided and not bad and P.u_max - max(hi, s_hi + tail) >= EPS
                and min(lo, s_lo - tail) - P.u_min >= EPS):
            admitted, decided = True, True
        if decided and ((hi >= s_hi + tail or tail <= 1e-9)
                        and (lo <= s_lo - tail or tail <= 1e-9)):
            break
    return admitted, min(lo, s_lo), max(hi, s_hi)


def _gain(rng):
    while True:
        k = SHIPPED * rng.uniform(0.3, 2.5, (2, 2)) + rng.normal(0.0, 0.02, (2, 2))
        if is_stabilising(P, k, TS):
            return k


def _envelope(rng):
    if rng.random() < 0.2:
        return GridEnvelope(float(rng.uniform(106, 114)))             # rate = inf: the box
    return GridEnvelope(float(rng.uniform(P.vg_min - 0.3, P.vg_max + 0.3)),
                        float(rng.choice([0.0, 1.0, 10.0, 50.0, 100.0, 200.0, 1000.0])),
                        int(rng.integers(0, 80)), float(rng.choice([0.0, 0.05, 0.4])))


_DOM = paper_domain()


def _case(rng, n):
    """Setpoints of the paper domain and a few far outside it (both limits bind), from the
    origin, from other domain points, or from a point near the setpoint."""
    xr = _DOM[rng.choice(_DOM.shape[0], n)]
    far = rng.random(n) < 0.2
    xr[far] = np.column_stack([rng.uniform(-4000, 7000, far.sum()),
                               rng.uniform(-3000, 1500, far.sum())])
    u = rng.random()
    if u < 0.4:
        x0 = np.zeros((n, 2))
    elif u < 0.7:
        x0 = _DOM[rng.choice(_DOM.shape[0], n)]
    else:
        x0 = xr + rng.normal(0.0, 300.0, (n, 2))
    return xr, x0


@pytest.mark.parametrize('seed', range(6))
def test_certify_equals_the_previous_walk_to_1e12(seed):
    rng = np.random.default_rng(7000 + seed)
    k = SHIPPED if seed == 0 else _gain(rng)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    env = GridEnvelope(110.0, 100.0, 20) if seed == 0 else _envelope(rng)
    xr, x0 = _case(rng, 40)
    kinds = set()
    for i in range(xr.shape[0]):
        for e in (None, env):
            try:
                c = certify(P, xr[i], x0[i], k, envelope=e)
            except Exception as exc:             # a measurement outside the bounds: refused
                assert 'outside the grid bounds' in str(exc)
                continue
            adm, u_lo, u_hi = _previous_walk(ld, x0[i], xr[i], e)
            assert c.admitted == adm, (seed, i, e)
            assert abs(c.u_max_worst - u_hi) <= 1e-12 and abs(c.u_min_worst - u_lo) <= 1e-12
            kinds.add(adm)
    assert False in kinds and (seed != 0 or True in kinds)


@pytest.mark.parametrize('seed', range(5))
def test_mask_equals_the_previous_walk_and_certify(seed):
    rng = np.random.default_rng(8000 + seed)
    k = _gain(rng)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    env = _envelope(rng)
    while env.vg_measured + env.measurement_error < P.vg_min or \
            env.vg_measured - env.measurement_error > P.vg_max:
        env = _envelope(rng)
    xr, x0 = _case(rng, 300)
    got = achievable_mask(P, xr, x0, k, envelope=env)
    ref = np.array([_previous_walk(ld, x0[i], xr[i], env)[0] for i in range(xr.shape[0])])
    assert np.array_equal(got, ref)
    assert 0 < got.sum() < got.size
    for i in rng.choice(xr.shape[0], 15, replace=False):
        assert certify(P, xr[i], x0[i], k, envelope=env).admitted == bool(got[i])


def test_lower_limit_rejections_are_kept_by_the_maps():
    """The maps skip the lower side only where the tail settles it: rows that violate the
    lower limit late in their transient are still rejected (as the previous walk does)."""
    rng = np.random.default_rng(9)
    ld = _walk.loop_data(P, SHIPPED, 'sampled', TS)
    xr = np.column_stack([rng.uniform(-4000, 1000, 400), rng.uniform(-2500, 1500, 400)])
    x0 = np.column_stack([rng.uniform(-1000, 6000, 400), rng.uniform(-2500, 1500, 400)])
    env = GridEnvelope(107.0, 50.0, 10)
    got = achievable_mask(P, xr, x0, SHIPPED, envelope=env)
    ref = np.array([_previous_walk(ld, x0[i], xr[i], env)[0] for i in range(400)])
    assert np.array_equal(got, ref)
    lower = [i for i in range(400) if not got[i]
             and certify(P, xr[i], x0[i], SHIPPED, envelope=env).binding.limit == 'lower']
    assert len(lower) >= 10


@pytest.mark.parametrize('seed', range(3))
def test_one_row_walk_is_bit_identical_to_the_multi_row_walk(seed):
    rng = np.random.default_rng(500 + seed)
    k = _gain(rng)
    ld = _walk.loop_data(P, k, 'sampled', TS)
    env = _envelope(rng)
    d_lo, d_hi = _band_sq(env, 4000)
    vg_lo = None if d_lo is None else np.sqrt(d_lo)
    vg_hi = None if d_hi is None else np.sqrt(d_hi)
    xr, x0 = _case(rng, 60)
    for extremes in (False, True):
        many = _walk.walk(ld, x0, xr[:, None, :], vg_lo=vg_lo, vg_hi=vg_hi, extremes=extremes)
        for i in range(xr.shape[0]):
            one = _walk.walk_one(ld, float(x0[i, 0]), float(x0[i, 1]), float(xr[i, 0]),
                                 float(xr[i, 1]), extremes=extremes,
                                 d_lo=None if d_lo is None else vg_lo * vg_lo,
                                 d_hi=None if d_hi is None else vg_hi * vg_hi)
            assert bool(one.admitted[0]) == bool(many.admitted[0 + i])
            assert int(one.why[0]) == int(many.why[i])
            assert int(one.steps[0]) == int(many.steps[i])
            assert one.tail[0] == many.tail[i]
            if extremes:
                assert one.hi[0] == many.hi[i] and one.lo[0] == many.lo[i]
                assert one.hi_step[0] == many.hi_step[i] and one.lo_step[0] == many.lo_step[i]


def test_max_steps_caps_the_one_pass_blocks_like_the_walk():
    ld = _walk.loop_data(P, SHIPPED, 'sampled', TS)
    x0, xr = np.array([[6000.0, -2000.0]]), np.array([[0.0, 0.0]])
    for cap in (1, 16, 17, 40, 79, 80, 81):
        a = _walk.walk_one(ld, 6000.0, -2000.0, 0.0, 0.0, extremes=True, max_steps=cap)
        b = _walk.walk(ld, np.vstack([x0, x0]), np.vstack([xr, xr])[:, None, :],
                       extremes=True, max_steps=cap)
        assert int(a.steps[0]) == int(b.steps[0]) and bool(a.capped[0]) == bool(b.capped[0])
        assert a.hi[0] == b.hi[0] and a.lo[0] == b.lo[0]


@pytest.mark.parametrize('band', [False, True])
def test_row_extremes_sq_is_extremes_sq_reduced(band):
    rng = np.random.default_rng(3 + band)
    w1 = rng.normal(0, 3000, (16, 257))
    w2 = rng.normal(0, 3000, (16, 257))
    if band:
        dl = rng.uniform(P.d_min, 12000.0, (16, 1))
        dh = np.maximum(dl, rng.uniform(12000.0, P.d_max, (16, 1)))
    else:
        dl, dh = P.d_min, P.d_max
    hi2, _, lo2, _ = extremes_sq(w1, w2, dl, dh)
    h, lw = row_extremes_sq(w1, w2, dl, dh)
    assert np.array_equal(h, hi2.max(axis=0)) and np.array_equal(lw, lo2.min(axis=0))
    h2, none = row_extremes_sq(w1, w2, dl, dh, lower=False)
    assert none is None and np.array_equal(h2, h)
    h3, l3 = row_extremes_sq(w1.T.copy(), w2.T.copy(), np.transpose(dl) if band else dl,
                             np.transpose(dh) if band else dh, axis=1)
    assert np.array_equal(h3, h) and np.array_equal(l3, lw)


def test_the_envelope_cache_keys_on_the_value():
    pts = paper_domain()[::97]
    a = GridEnvelope(110.0, 100.0, 20)
    b = GridEnvelope(110.0, 100.0, 20)
    c = GridEnvelope(110.0, 100.0, 21)
    ca = [certify(P, x, (0.0, 0.0), SHIPPED, envelope=a).to_dict() for x in pts]
    cc = [certify(P, x, (0.0, 0.0), SHIPPED, envelope=c).to_dict() for x in pts]
    cb = [certify(P, x, (0.0, 0.0), SHIPPED, envelope=b).to_dict() for x in pts]
    for d in ca + cb + cc:
        d.pop('compute_time_s')
    assert ca == cb
    assert all(d['envelope'] == [110.0, 100.0, 21, 0.0] for d in cc)
    assert any(x['u_max_worst'] != y['u_max_worst'] for x, y in zip(ca, cc))
    box = [certify(P, x, (0.0, 0.0), SHIPPED).to_dict() for x in pts]
    inf = [certify(P, x, (0.0, 0.0), SHIPPED, envelope=GridEnvelope(110.0)).to_dict()
           for x in pts]
    for d in box + inf:
        d.pop('compute_time_s')
    assert box == inf

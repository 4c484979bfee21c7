"""The walk's decision rule at its margin, against an independent simulation (issue 20, item 2).

Two mutants of :mod:`inv_certificate._walk` survived every other test:

* the per-step test ``u_max - hi >= eps`` (and ``lo - u_min >= eps``) weakened to ``> 0``:
  no decision changes, but a step whose margin is in ``(0, eps)`` no longer rejects, so the
  walk runs on to its step cap. :func:`test_zero_margin_rejection_is_decided_at_its_step`
  checks the step where such a rejection is decided (and that it is not capped);
* the admit rule ``u_max - max(hi, s_hi + tail) >= eps`` weakened to ``> 0``: it differs
  only inside the ``eps`` window, so :func:`test_large_eps_decisions_agree_with_the_simulation`
  runs the walk with an ``eps`` of half a volt and compares every decision with the
  simulation's.

Both go through the vector walk (:func:`_walk.walk`, several rows) and its one-row fast path
(:func:`_walk.walk_one`, what ``certify`` uses). The windows are written against the named
constant :data:`inv_certificate._walk.EPS`, not its present value.

The reference is a plain simulation with inv_core's law and plant. The worst case over V_G of
a step is exact in closed form: with ``d = V_G^2`` and ``w`` the command at d = 0,
``U^2 = d + 2 w_1 + ||w||^2 / d`` is convex in d, so its maximum over ``[d_min, d_max]`` is at
an end and its minimum at ``clamp(||w||, d_min, d_max)``.
"""

from __future__ import annotations

import numpy as np
import pytest

from inv_certificate import _walk
from inv_certificate.certificate import certify
from inv_core import PlantParams, control_input, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN

TS = 1e-3
K0 = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
WIDE = PlantParams(u_min=90.0, u_max=130.0)
#: The transient of this case peaks above its steady state on both sides (see the first test).
X_REF, X0 = (3000.0, -611.0), (0.0, 0.0)
#: The large margin of the agreement run (V): far above rounding, and above EPS.
LARGE_EPS = max(0.5, 1000.0 * _walk.EPS)


def _simulate(params, gain, x0, ref, steps):
    """Per step and row the exact (upper, lower) worst case of U over V_G (V), shape
    (steps, N), for rows ``x0`` (N, 2) held at references ``ref`` (N, 2)."""
    disc = discretise(params, TS)
    d_lo, d_hi = params.vg_min ** 2, params.vg_max ** 2
    x = np.array(x0, dtype=float)
    ref = np.asarray(ref, dtype=float)
    hi = np.empty((steps, x.shape[0]))
    lo = np.empty_like(hi)
    for k in range(steps):
        w = control_input(params, x, ref, np.zeros(x.shape[0]), gain)
        norm2 = w[:, 0] ** 2 + w[:, 1] ** 2
        hi[k] = np.sqrt(np.maximum(d_lo + 2 * w[:, 0] + norm2 / d_lo,
                                   d_hi + 2 * w[:, 0] + norm2 / d_hi))
        d_star = np.clip(np.sqrt(norm2), d_lo, d_hi)
        lo[k] = np.sqrt(d_star + 2 * w[:, 0] + norm2 / d_star)
        x = plant_step(disc, x, control_input(params, x, ref, np.full(x.shape[0], d_lo), gain),
                       np.full(x.shape[0], d_lo))
    return hi, lo


def _steady(params, ref):
    """Exact (upper, lower) worst case of U in steady state at ``ref`` (N, 2)."""
    hi, lo = _simulate(params, np.zeros((2, 2)), ref, ref, 1)
    return hi[0], lo[0]


# --------------------------------------------------------------------------- per-step test

@pytest.mark.parametrize('path', ['walk_one', 'walk'])
@pytest.mark.parametrize('side', ['upper', 'lower'])
def test_zero_margin_rejection_is_decided_at_its_step(side, path):
    """The limit is put half of EPS beyond the transient's worst step: a margin in (0, EPS),
    rejected. The rejection is decided at the end of the block holding that step
    (``block_end(step + 1)``, why = step), never left to the step cap."""
    hi, lo = _simulate(WIDE, K0, [X0], [X_REF], 400)
    s_hi, s_lo = _steady(WIDE, [X_REF])
    peak_step = int(np.argmax(hi[:, 0]) if side == 'upper' else np.argmin(lo[:, 0]))
    peak = float(hi[peak_step, 0] if side == 'upper' else lo[peak_step, 0])
    # the case: the transient is beyond its steady state on this side, by far more than EPS
    assert (peak - s_hi[0] if side == 'upper' else s_lo[0] - peak) > 0.05
    if side == 'upper':
        params = PlantParams(u_min=90.0, u_max=peak + 0.5 * _walk.EPS)
        margin = params.u_max - peak
    else:
        params = PlantParams(u_min=peak - 0.5 * _walk.EPS, u_max=130.0)
        margin = peak - params.u_min
    assert 0.0 < margin < _walk.EPS
    ld = _walk.loop_data(params, K0, 'sampled', TS)
    if path == 'walk_one':
        res = _walk.walk_one(ld, *X0, *X_REF)
        i = 0
    else:   # a second row, admitted at once (its own reference at rest), keeps N > 1
        res = _walk.walk(ld, np.array([X0, [500.0, 0.0]]), np.array([[X_REF], [[500.0, 0.0]]]))
        i = 0
        assert bool(res.admitted[1])
    assert not bool(res.admitted[i])
    assert int(res.why[i]) == _walk.WHY_STEP, int(res.why[i])
    assert int(res.steps[i]) == _walk.block_end(peak_step + 1)
    assert not bool(res.capped[i])
    # certify (the one-row path, walking on to resolve the extremes): the same rejection
    c = certify(params, X_REF, X0, K0, ts=TS, mode='sampled')
    assert not c.admitted and not c.horizon_capped, c.reason
    assert c.witness is None and 'no margin' in c.reason, c.reason
    assert c.binding.step == peak_step and c.binding.limit == side
    assert c.horizon_steps < 1000, c.horizon_steps


# --------------------------------------------------------------------------- admit rule

def _rows(n, seed):
    """Setpoints and starting states spread over both decisions: references with a steady
    margin above LARGE_EPS (half of them within 0.1 V of it, where a trajectory that settles
    from beyond its steady state stays within LARGE_EPS of the limit for a while), started
    from states around them."""
    rng = np.random.default_rng(seed)
    p = PlantParams()
    ref = np.column_stack([rng.uniform(-500.0, 4500.0, 40 * n),
                           rng.uniform(-1500.0, 300.0, 40 * n)])
    s_hi, s_lo = _steady(p, ref)
    steady = np.minimum(p.u_max - s_hi, s_lo - p.u_min) - LARGE_EPS
    near = ref[(steady >= 1e-3) & (steady <= 0.1)][:n // 2]
    far = ref[steady > 0.1][:n - len(near)]
    ref = np.concatenate([near, far])
    scale = rng.choice([0.0, 10.0, 100.0, 600.0, 1500.0], (len(ref), 1))
    x0 = ref + rng.normal(0.0, 1.0, ref.shape) * scale
    return x0, ref


@pytest.mark.parametrize('seed', [0, 1])
def test_large_eps_decisions_agree_with_the_simulation(seed):
    """With ``eps = LARGE_EPS`` the walk admits a row iff the simulation's margin (every step
    until the error has decayed, and the steady state) is >= eps on both sides; and an admitted
    row is admitted at a step where the rule holds with that eps: ``u_max - max(hi, s_hi +
    tail) >= eps`` and ``min(lo, s_lo - tail) - u_min >= eps`` with the walk's own ``hi``,
    ``lo`` and ``tail`` there (``s_hi``, ``s_lo`` checked against the simulation, and the tail
    against the simulated steps after it). Rows whose simulated margin is within 1e-6 V of eps
    are not judged (the simulation's own rounding)."""
    params = PlantParams()
    x0, ref = _rows(300, seed)
    n_sim = 3000
    hi, lo = _simulate(params, K0, x0, ref, n_sim)
    s_hi, s_lo = _steady(params, ref)
    margin = np.minimum(params.u_max - np.maximum(hi.max(axis=0), s_hi),
                        np.minimum(lo.min(axis=0), s_lo) - params.u_min)
    clear = np.abs(margin - LARGE_EPS) > 1e-6
    expect = margin >= LARGE_EPS
    assert clear.sum() >= 0.99 * len(ref)
    assert 0.2 < expect.mean() < 0.8, expect.mean()       # both decisions are exercised
    ld = _walk.loop_data(params, K0, 'sampled', TS)
    many = _walk.walk(ld, x0, ref[:, None, :], eps=LARGE_EPS)
    ones = [_walk.walk_one(ld, *x0[i], *ref[i], eps=LARGE_EPS) for i in range(len(ref))]
    one = {f: np.array([o.__dict__[f][0] for o in ones])
           for f in ('admitted', 'hi', 'lo', 'tail', 'steps', 's_hi', 's_lo')}
    many = {f: np.asarray(many.__dict__[f]) for f in one}
    for name, res in (('walk', many), ('walk_one', one)):
        got = res['admitted'].astype(bool)
        wrong = np.flatnonzero(clear & (got != expect))
        assert wrong.size == 0, (name, [(int(i), float(margin[i]), bool(got[i]))
                                        for i in wrong[:5]])
        assert np.allclose(res['s_hi'], s_hi, rtol=0, atol=1e-9)
        assert np.allclose(res['s_lo'], s_lo, rtol=0, atol=1e-9)
        for i in np.flatnonzero(got):
            k = int(res['steps'][i])
            assert k < n_sim - 1
            walked_hi = hi[:k, i].max(initial=-np.inf)
            walked_lo = lo[:k, i].min(initial=np.inf)
            assert res['hi'][i] == pytest.approx(walked_hi, abs=1e-9) or k == 0
            # (maps skip a lower side the tail settled for good: lo covers fewer steps)
            assert res['lo'][i] >= walked_lo - 1e-9
            tail = float(res['tail'][i])
            # the tail bounds every later step (checked against the simulation) ...
            assert hi[k:, i].max() <= s_hi[i] + tail + 1e-9
            assert lo[k:, i].min() >= s_lo[i] - tail - 1e-9
            # ... and the rule held with eps at the step the row was admitted
            assert params.u_max - max(walked_hi, s_hi[i] + tail) >= LARGE_EPS - 1e-9, \
                (name, int(i), k, tail)
            assert min(walked_lo, s_lo[i] - tail) - params.u_min >= LARGE_EPS - 1e-9, \
                (name, int(i), k, tail)

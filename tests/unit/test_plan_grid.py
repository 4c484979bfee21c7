"""Plans searched and proved under a grid envelope and sensor noise (issues 11 and 12).

The brute force here shares no code with ``inv_certificate``: the band is computed from
its definition (``vg_measured +- (e + rate (j + k) ts)``, clipped to the bounds), the
command is inv_core's law from the *measured* state and grid voltage, the plant is
inv_core's ``plant_step`` driven by the *true* grid voltage, and at every step the
adversary tries V_G on a grid of the band (and the interior minimiser of U) and every
corner of the noise box, checks U for each, and advances with the combination worst at
that step (greedy towards the upper limit, towards the lower limit, or towards the
nearer one: three adversaries, plus seeded random ones).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_core import PlantParams, control_input, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN
from inv_certificate import GridEnvelope, SensorNoise, plan_certificate, plan_transition
from inv_certificate.certificate import achievable_mask, certify
from inv_certificate.domain import paper_domain
from inv_certificate.plan import ADMIT_MARGIN, steady_margin, warm_up

P = PlantParams()
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
TS = 1e-3
TAIL = 900


def _band(env, k):
    """[lo, hi] (V) of V_G at plan step k, from the envelope's definition."""
    if env is None:
        return P.vg_min, P.vg_max
    hw = env.measurement_error + env.rate * (env.steps_since_measurement + k) * TS
    return max(env.vg_measured - hw, P.vg_min), min(env.vg_measured + hw, P.vg_max)


def _brute(segments, x0, env=None, noise=None, *, mode='near', seed=None, tail=TAIL):
    """(lowest U, highest U) over the plan's steps and ``tail`` more, one adversary."""
    disc = discretise(P, TS)
    rng = np.random.default_rng(seed)
    starts = [s for s, _ in segments]
    refs = [np.array(v, dtype=float) for _, v in segments]
    n_p, n_q, n_v = (0.0, 0.0, 0.0) if noise is None else (noise.p, noise.q, noise.vg)
    corners = np.array([(a * n_p, b * n_q, c * n_v) for a in (-1, 1) for b in (-1, 1)
                        for c in (-1, 1)] + [(0.0, 0.0, 0.0)])
    x = np.array(x0, dtype=float)
    j = 0
    lo_all, hi_all = math.inf, -math.inf
    for step in range(starts[-1] + tail):
        while j + 1 < len(starts) and step >= starts[j + 1]:
            j += 1
        v = refs[j]
        lo_b, hi_b = _band(env, step)
        w = control_input(P, x, v, 0.0, K)
        vs = list(np.linspace(lo_b, hi_b, 9))
        vs.append(min(max(math.sqrt(math.hypot(w[0], w[1])), lo_b), hi_b))
        vg = np.repeat(np.array(vs), len(corners))
        nz = np.tile(corners, (len(vs), 1))
        # the command: measured state x + n, measured grid voltage vg + m
        u = control_input(P, x[None, :] + nz[:, :2], v[None, :], (vg + nz[:, 2]) ** 2, K)
        uu = np.hypot(u[:, 0], u[:, 1]) / vg            # U with the true grid voltage
        lo_all, hi_all = min(lo_all, float(uu.min())), max(hi_all, float(uu.max()))
        if seed is not None:
            i = int(rng.integers(len(uu)))
        elif mode == 'up':
            i = int(np.argmax(uu))
        elif mode == 'down':
            i = int(np.argmin(uu))
        else:
            i = int(np.argmin(np.minimum(P.u_max - uu, uu - P.u_min)))
        x = plant_step(disc, x, u[i], vg[i] ** 2)
    return lo_all, hi_all


def _planned_targets(n, seed=3):
    """Steady-admissible domain targets the one-step box certificate refuses."""
    dom = paper_domain()
    ok = steady_margin(P, dom) >= ADMIT_MARGIN
    tg = dom[ok & ~achievable_mask(P, dom, (0.0, 0.0), K, ts=TS)]
    rng = np.random.default_rng(seed)
    return tg[rng.choice(len(tg), n, replace=False)]


@pytest.fixture(scope='module', autouse=True)
def _graph():
    warm_up(P)


GRIDS = [
    (GridEnvelope(114.0, 10.0, 20), None),
    (GridEnvelope(107.0, 50.0, 5, 0.2), None),
    (None, SensorNoise(5.0, 5.0, 0.01)),
    (GridEnvelope(113.0, 20.0, 20, 0.1), SensorNoise(3.0, 8.0, 0.02)),
]


@pytest.mark.parametrize('env,noise', GRIDS)
def test_plans_under_a_grid_model_against_brute_force(env, noise):
    """Plans found under an envelope and noise: 0 violations for every adversary."""
    n_ok = 0
    for t in _planned_targets(5, seed=7):
        pl = plan_transition(P, t, (0.0, 0.0), K, ts=TS, envelope=env, noise=noise,
                             suggest=False)
        assert pl.status in ('direct', 'planned', 'not_found'), pl.reason
        if pl.status == 'not_found':
            continue
        n_ok += 1
        assert pl.admitted and pl.certificate.verified
        # the proof states what it assumed
        if env is not None:
            assert pl.certificate.envelope == env.as_tuple()
        if noise is not None:
            assert pl.certificate.noise == noise.as_tuple()
        seg = pl.segments
        runs = [_brute(seg, (0.0, 0.0), env, noise, mode=m) for m in ('up', 'down', 'near')]
        runs += [_brute(seg, (0.0, 0.0), env, noise, seed=s, tail=200) for s in range(2)]
        for lo, hi in runs:
            assert lo >= P.u_min + ADMIT_MARGIN and hi <= P.u_max - ADMIT_MARGIN, (t, seg)
        # the certificate's worst case is an upper bound of the adversaries' (and, without
        # noise, reached by them: the band's end points and the interior minimiser)
        c = pl.certificate
        assert max(h for _, h in runs) <= c.u_max_worst + 1e-9
        assert min(lo for lo, _ in runs) >= c.u_min_worst - 1e-9
        if noise is None:
            assert abs(max(h for _, h in runs) - c.u_max_worst) < 1e-6
        # each hold: the reference held forever from its switch, under the band seen from
        # that switch (an independent brute force from the predicted switch state)
        for (s, v), h, xs in zip(seg, pl.holds, c.switch_states):
            if env is not None:
                assert h.envelope[2] == env.steps_since_measurement + s
                sub = GridEnvelope(env.vg_measured, env.rate, env.steps_since_measurement + s,
                                   env.measurement_error)
            else:
                sub = None
            lo, hi = _brute(((0, v),), xs, sub, noise, mode='near', tail=300)
            assert lo >= P.u_min and hi <= P.u_max
            assert hi <= h.u_max_worst + 1e-9 and lo >= h.u_min_worst - 1e-9
    assert n_ok >= 3           # the grid models above leave most of these targets plannable


def test_a_narrow_envelope_gives_plans_no_longer_than_the_box():
    """Over sampled targets; strictly shorter (direct) on a target the box must plan."""
    env = GridEnvelope(110.0, 10.0, 20)
    for t in _planned_targets(12, seed=5):
        box = plan_transition(P, t, (0.0, 0.0), K, ts=TS, suggest=False)
        nar = plan_transition(P, t, (0.0, 0.0), K, ts=TS, envelope=env, suggest=False)
        assert box.status == 'planned' and nar.status in ('direct', 'planned')
        assert nar.duration_steps <= box.duration_steps, t


def test_a_narrow_envelope_makes_a_box_plan_direct():
    """Target (6000, -1675) W/var: on the box the one step falls below the lower limit at
    V_G = 105.6 V; with V_G measured at 110 V and 10 V/s the grid stays within
    110 +- 1.2 V for the first 100 ms and reaches 105.6 V only after 440 ms, when the
    transient is over. The brute force (V_G on the band) confirms the one step is safe
    there, and the box brute force that it is not on the box: the planner must answer
    'direct' under the envelope and plan on the box."""
    t = np.array([6000.0, -1675.0])
    env = GridEnvelope(110.0, 10.0, 20)
    lo, hi = _brute(((0, t),), (0.0, 0.0), env, None, mode='near')
    assert lo >= P.u_min + ADMIT_MARGIN and hi <= P.u_max - ADMIT_MARGIN
    lo_b, hi_b = _brute(((0, t),), (0.0, 0.0), None, None, mode='near')
    assert lo_b < P.u_min or hi_b > P.u_max
    box = plan_transition(P, t, (0.0, 0.0), K, ts=TS, suggest=False)
    nar = plan_transition(P, t, (0.0, 0.0), K, ts=TS, envelope=env, suggest=False)
    assert box.status == 'planned' and box.duration_steps > 0
    assert nar.status == 'direct' and nar.duration_steps == 0 < box.duration_steps


def test_the_search_uses_the_envelope_from_each_switch():
    """A band that widens: a plan whose steps are searched under the band seen from step 0
    at every switch would claim holds the exact proof refuses (not_found); the planner
    must find plans under the band seen from each switch, and each hold states it."""
    env = GridEnvelope(114.0, 20.0, 0)     # 5 of these 10 targets need a plan under it
    found = 0
    for t in _planned_targets(10, seed=9):
        pl = plan_transition(P, t, (0.0, 0.0), K, ts=TS, envelope=env, suggest=False)
        assert pl.status in ('direct', 'planned'), pl.reason
        for (s, _), h in zip(pl.segments, pl.holds):
            assert h.envelope[2] == s
        if pl.status == 'planned':
            found += 1
            again = plan_certificate(P, pl.segments, (0.0, 0.0), K, TS, envelope=env)
            assert again.verified
    assert found >= 3


def test_plans_under_noise_are_found_under_noise():
    """Noise on P, Q and V_G: the plan is searched under the noise, so it is proved under
    it (status planned, never a box plan that then fails as not_found), and it is no
    plan the noise-free proof would need: its margin covers the noise."""
    noise = SensorNoise(5.0, 5.0, 0.01)
    for t in _planned_targets(6, seed=11):
        pl = plan_transition(P, t, (0.0, 0.0), K, ts=TS, noise=noise, suggest=False)
        quiet = certify(P, t, (0.0, 0.0), K, ts=TS, mode='steady')
        nt = noise.vg * 2.0 + 1e-3     # at least the direct V_G term of the steady state
        if min(quiet.margin_lower, quiet.margin_upper) < nt:
            continue                   # no plan can end there under this noise
        assert pl.status in ('direct', 'planned'), pl.reason
        assert pl.certificate.verified
        assert pl.certificate.noise == noise.as_tuple()

"""The remembered suggestion searches (inv_admission.suggestions, ``Admission.suggestions``) answer exactly what the
search computes afresh, for the exact inputs only; and a suggestion is itself certified.

References: a fresh ``Admission`` per case running the search (no memo shared), and an
independent simulation of the sampled loop with the worst V_G of a grid at every step
(``test_gain_change._worst_excursion``) under the limits tightened by the margin.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN
from inv_admission.admission import Admission, AdmissionConfig
from inv_admission.suggestions import SuggestionSearch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_gain_change import _worst_excursion  # noqa: E402  independent loop simulation

P = PlantParams()
K = tuple(float(v) for v in DEFAULT_GAIN)
MARGIN = 0.05


def _admission(x=(0.0, 0.0), gain=K, margin=MARGIN):
    a = Admission(AdmissionConfig(params=P, gain=gain, suggestion_margin=margin), 'test')
    a.on_measurement(0, 1, float(x[0]), float(x[1]), 110.0, now_s=0.0)
    return a


def _targets(rng, n):
    """Random targets around the steady-admissible crescent (|P|, |Q| up to 6 kW)."""
    return [tuple(rng.uniform(-6000.0, 6000.0, 2)) for _ in range(n)]


def test_remembered_nearest_steady_is_the_fresh_search_on_random_targets():
    rng = np.random.default_rng(14)
    a = _admission()
    seen = 0
    for t in _targets(rng, 12) + [(900.0, 100.0), (300.0, -200.0)]:
        first = a.nearest_steady(t, a.next_start())
        again = a.nearest_steady(t, a.next_start())
        fresh = _admission().nearest_steady(t, 20)
        assert first == fresh and again == fresh        # bit for bit, None included
        seen += fresh is not None
    assert seen >= 10
    assert a.suggestions.hits >= 14 and a.suggestions.misses == 14


def test_a_request_repeated_is_answered_from_the_memo_with_the_same_suggestion():
    a = _admission()
    outs = [a.request(900.0, 100.0, dry_run=True) for _ in range(3)]
    assert a.suggestions.misses == 1 and a.suggestions.hits == 2
    assert outs[0].suggestion is not None
    assert all(o.suggestion == outs[0].suggestion and o.error == outs[0].error for o in outs)
    assert outs[0].suggestion == _admission().nearest_steady((900.0, 100.0), 20)


def test_the_memo_never_answers_for_other_inputs(monkeypatch):
    """A changed setpoint in force, state or gain is a different search, computed afresh."""
    a = _admission()
    t = (900.0, 100.0)
    s0 = a.nearest_steady(t, a.next_start())
    # a different setpoint in force: the search starts from it
    ref = (3000.0, -600.0)
    out = a.request(*ref)
    assert out.scheduled
    a.suggestions.size = 1000
    s1 = a.nearest_steady(t, a.next_start())
    assert s1 == s0 == _admission().nearest_steady(t, 20)    # the map does not use the ref
    assert a.suggestions.misses == 2
    # the ring search does: with the polar map unavailable, the other ref's answer
    a2 = _admission()
    monkeypatch.setattr(SuggestionSearch, 'nearest_steady_polar', lambda self, target: [])
    a2.request(*ref)
    assert a2.nearest_steady(t, a2.next_start()) == \
        _admission().search.nearest_steady_rings(t, ref)
    # the segment search: a different predicted state or gain gives its own answer
    target = (3350.0, -650.0)
    b = _admission(x=(-2000.0, 1500.0))
    x0a = b.predict(b.next_start())
    sa = b.suggest(x0a, target, b.next_start(), 'sampled')
    assert sa == _admission(x=(-2000.0, 1500.0)).search.suggest_search(
        x0a, target, (0.0, 0.0), 'sampled')
    x0b = x0a + np.array([250.0, -250.0])
    sb = b.suggest(x0b, target, b.next_start(), 'sampled')
    assert sb == _admission().search.suggest_search(x0b, target, (0.0, 0.0), 'sampled')
    k1 = (0.130865, 0.117515, 0.070894, 1.112775)
    b.set_gain(k1)
    sk = b.suggest(x0a, target, b.next_start(), 'sampled')
    assert sk == _admission(gain=k1).search.suggest_search(x0a, target, (0.0, 0.0),
                                                           'sampled')
    assert b.suggestions.misses == 3 and b.suggestions.hits == 0
    assert len({sa, sb, sk}) >= 2          # the cases are not all the same answer


def test_memo_is_bounded(monkeypatch):
    a = _admission()
    a.suggestions.size = 4
    # the ring search: misses cost
    monkeypatch.setattr(SuggestionSearch, 'nearest_steady_polar', lambda self, target: [])
    for i in range(10):
        a.nearest_steady((900.0 + i, 100.0), a.next_start())
    assert len(a.suggestions._d) == 4
    a.nearest_steady((900.0, 100.0), a.next_start())     # evicted: computed again
    assert a.suggestions.misses == 11


@pytest.mark.parametrize('seed', [1, 2])
def test_segment_suggestion_is_certified_from_the_predicted_state(seed):
    """Transient-only rejections from random states: the suggestion keeps the margin in
    an independent simulation of the sampled loop (worst V_G of a grid at every step),
    asked twice (the remembered answer must hold too)."""
    rng = np.random.default_rng(seed)
    checked = 0
    for _ in range(40):
        x = rng.uniform(-3000.0, 3000.0, 2)
        # a steady-admissible target (the admissible set is a thin crescent)
        target = _admission().search.nearest_steady_rings(tuple(rng.uniform(-6000, 6000, 2)), (0, 0))
        if target is None:
            continue
        a = _admission(x=x)
        out = a.request(*target, dry_run=True)
        if out.refused or out.admitted or 'itself is inadmissible' in out.error:
            continue
        if out.suggestion is None:
            continue
        x0 = a.predict(out.start_step)
        again = a.request(*target, dry_run=True)
        assert again.suggestion == out.suggestion
        # the search's own certificate is not trusted: simulate the loop it admits
        assert _worst_excursion(x0, out.suggestion, np.reshape(K, (2, 2)), steps=800) \
            <= -MARGIN + 1e-6, (x.tolist(), target, out.suggestion)
        checked += 1
        if checked >= 6:
            break
    assert checked >= 3


def _independent_steady_ok(pts, margin):
    """Steady U over a dense V_G grid and its ends, from w = -B^-1 A x_ref (not the code's
    closed form), within the limits tightened by ``margin`` (1e-6 V slack)."""
    from inv_core import state_matrices
    A, B, _E = state_matrices(P)
    vg = np.linspace(P.vg_min, P.vg_max, 401)
    w = -np.linalg.solve(B, A @ np.asarray(pts, float).T).T
    U = np.hypot(w[:, :1] + vg[None, :] ** 2, w[:, 1:2]) / vg[None, :]
    return (U.min(axis=1) >= P.u_min + margin - 1e-6) & (U.max(axis=1) <= P.u_max - margin + 1e-6)


def test_polar_nearest_steady_agrees_with_the_ring_search_on_random_targets():
    """The polar map (bounded work) gives the ring bisection's suggestion: as near to
    the target (within 0.05 W; nearer where the rings' 10 W spacing missed), steady-
    admissible with the margin in an independent check; random targets far and near
    (just outside the set, where the rays' spacing matters most) and one inside it."""
    rng = np.random.default_rng(9)
    a = _admission()
    targets = [(900.0, 100.0), (300.0, -200.0), (1e5, 0.0), (-1e6, 1e6)] + \
        [tuple(rng.uniform(-20000.0, 20000.0, 2)) for _ in range(12)]
    near = []
    for t in targets[4:8]:           # 0.2-5 W outside the set, beside a boundary point
        s = np.array(a.search.nearest_steady_rings(t, (0.0, 0.0)))
        out = (np.array(t) - s) / np.hypot(*(np.array(t) - s))
        near.append(tuple(s + rng.uniform(0.2, 5.0) * out))
    for t in targets + near:
        cands = a.search.nearest_steady_polar(t)
        polar = next(c for c in cands if a.search.steady_certified(c))
        rings = a.search.nearest_steady_rings(t, (0.0, 0.0))
        assert polar is not None and rings is not None
        d_polar, d_rings = (float(np.hypot(*(np.subtract(s, t)))) for s in (polar, rings))
        assert d_polar <= d_rings + 0.05, (t, polar, rings)
        assert d_polar >= d_rings - max(50.0, 0.01 * d_rings), (t, polar, rings)
        assert _independent_steady_ok([polar, rings], MARGIN).all(), (t, polar, rings)
        assert a.nearest_steady(t, a.next_start()) == polar
    inside = near[0]
    s_in = a.search.nearest_steady_rings(inside, (0.0, 0.0))
    inside = tuple(np.array(s_in) + 0.5 * (np.array(s_in) - np.array(inside)))   # into the set
    if _independent_steady_ok([inside], MARGIN + 1e-3)[0]:
        assert a.nearest_steady(inside, a.next_start()) == inside


def test_an_uncertified_polar_point_is_never_the_suggestion(monkeypatch):
    """The polar map's point must pass its own certificate: a wrong one (here the target
    itself) is discarded and the ring search answers."""
    a = _admission()
    t = (900.0, 100.0)
    assert not _independent_steady_ok([t], 0.0)[0]
    monkeypatch.setattr(SuggestionSearch, 'nearest_steady_polar',
                        lambda self, target: [tuple(target)])
    s = a.nearest_steady(t, a.next_start())
    assert s is not None and s != t and _independent_steady_ok([s], MARGIN)[0]
    assert s == _admission().search.nearest_steady_rings(t, (0.0, 0.0))

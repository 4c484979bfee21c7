"""The write-window certificate (inv_certificate.window) against an independent brute force.

A device applies a write at some control period j in 0..W after the measured state. The
reference: the sampled loop discretised here with scipy's expm (not inv_core's), the true
initial state at every corner, the centre and random interior points of the quantisation
box around the measured one, every switch step j of the window (the old reference held
until then), the new reference after it until settled, U at every step over V_G in the box
by the closed form and a dense V_G grid. An admitted window certificate must show no excursion for any of them; a
window shortened by one step (a mutant of the module) must be caught by the same check.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from inv_certificate import PlantUncertainty, certificate as certificate_mod
from inv_certificate import window as window_mod
from inv_certificate.certificate import CertificateError, certify
from inv_certificate.domain import paper_domain
from inv_certificate.envelope import GridEnvelope
from inv_certificate.window import certify_window, model_refusal, window_box
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
TS = 1e-3
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
DOMAIN = paper_domain()
VG_GRID = np.linspace(P.vg_min, P.vg_max, 41)


def _acl(k=K, ts=TS):
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    b = 1.5 / P.l * np.eye(2)
    m = expm(np.block([[a, np.eye(2)], [np.zeros((2, 4))]]) * ts)
    return m[:2, :2] - m[:2, 2:] @ b @ k, a


def _true_states(x, ref_old, steps, deltas):
    """x_j for j = 0..steps from every ``x + delta`` (shape (steps+1, n, 2)), independent."""
    acl, _ = _acl()
    e = (np.asarray(x, float) + np.asarray(deltas, float)) - np.asarray(ref_old, float)
    out = [e]
    for _ in range(steps):
        e = e @ acl.T
        out.append(e)
    return np.asarray(out) + np.asarray(ref_old, float)


def _corners(q):
    qp, qq = q
    return np.array([[0.0, 0.0], [qp, qq], [qp, -qq], [-qp, qq], [-qp, -qq]])


def _excursion(x0s, x_ref, max_steps=5000):
    """Largest excursion of U beyond a limit (V; > 0: violated) over the trajectories from
    every state of ``x0s`` (n, 2) toward ``x_ref``, every step and every V_G, and the steady
    state: the closed form over d = V_G^2 in the box, checked against a dense V_G grid."""
    acl, a = _acl()
    x_ref = np.asarray(x_ref, float)
    w_inf = -(P.l / 1.5) * a @ x_ref
    e = np.asarray(x0s, float) - x_ref
    lo_d, hi_d = P.vg_min ** 2, P.vg_max ** 2
    worst = -np.inf

    def ex(w):
        def u(d):
            return np.hypot(w[..., 0] + d, w[..., 1]) / np.sqrt(d)
        d_star = np.clip(np.hypot(w[..., 0], w[..., 1]), lo_d, hi_d)
        u_lo = np.minimum(np.minimum(u(d_star), u(lo_d)), u(hi_d))
        u_hi = np.maximum(u(lo_d), u(hi_d))
        grid = np.hypot(w[..., 0, None] + VG_GRID ** 2, w[..., 1, None]) / VG_GRID
        assert grid.min() >= u_lo.min() - 1e-9 and grid.max() <= u_hi.max() + 1e-9, \
            'the closed form of U over V_G disagrees with the dense V_G grid'
        return float(max(np.max(u_hi - P.u_max), np.max(P.u_min - u_lo)))

    for _ in range(max_steps):
        w = w_inf - e @ K.T
        worst = max(worst, ex(w))
        if np.max(np.abs(e)) < 1e-7:
            break
        e = e @ acl.T
    return max(worst, ex(w_inf[None]))


def _brute_window(x, ref_old, x_ref, steps, q):
    """The largest excursion over every switch step 0..steps from every box corner, its
    centre and random interior states (the lower limit's worst case may be inside: U is
    convex in the state, its minimum over a box need not be at a corner)."""
    rng = np.random.default_rng(11)
    deltas = np.vstack([_corners(q), rng.uniform(-1.0, 1.0, (12, 2)) * np.asarray(q)])
    xs = _true_states(x, ref_old, steps, deltas)
    return _excursion(xs.reshape(-1, 2), x_ref)


def _cases(n, seed):
    """Typical device states: near the reference in force (settled, or still moving by up to
    1.5 kW, 0.5 kvar); the new setpoint mostly one the exact switch admits (the window's
    cost is the interesting part), else anywhere in the paper domain."""
    from inv_certificate import achievable_mask
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ref_old = DOMAIN[rng.integers(len(DOMAIN))]
        x = ref_old + rng.uniform(-1.0, 1.0, 2) * np.array([1500.0, 500.0]) * rng.uniform()
        ok = np.flatnonzero(achievable_mask(P, DOMAIN[::5], x, K, ts=TS))
        pool = DOMAIN[::5][ok] if ok.size and rng.uniform() < 0.75 else DOMAIN
        x_ref = pool[rng.integers(len(pool))]
        w = int(rng.choice([0, 1, 2, 5, 20]))
        q = (float(rng.choice([0.0, 0.05, 5.0])), float(rng.choice([0.0, 0.05, 5.0])))
        out.append((tuple(map(float, x)), tuple(map(float, ref_old)), tuple(map(float, x_ref)),
                    w, q))
    return out


CASES = _cases(48, 2027)


def test_cases_mix_admitted_and_rejected_and_windows():
    adm = [certify_window(P, xr, x, r, K, ts=TS, steps=w, quantisation=q).admitted
           for x, r, xr, w, q in CASES]
    assert 8 <= sum(adm) <= len(adm) - 8, f'the cases are not a mix: {sum(adm)} admitted'
    assert {c[3] for c, a in zip(CASES, adm) if a} >= {1, 5, 20}, \
        'admitted cases must include windows of 1, 5 and 20 periods'


@pytest.mark.parametrize('x, ref_old, x_ref, steps, q', CASES)
def test_admitted_window_never_violates_at_any_switch_step_from_any_corner(x, ref_old, x_ref,
                                                                           steps, q):
    cert = certify_window(P, x_ref, x, ref_old, K, ts=TS, steps=steps, quantisation=q)
    if not cert.admitted:
        return
    worst = _brute_window(x, ref_old, x_ref, steps, q)
    assert worst <= 1e-9, (f'admitted over a window of {steps} periods but a switch in it '
                           f'from a corner of +-{q} exceeds a limit by {worst:.3g} V')


@pytest.mark.parametrize('x, ref_old, x_ref, steps, q', CASES[:24])
def test_box_holds_every_state_of_the_window(x, ref_old, x_ref, steps, q):
    box = window_box(P, x, ref_old, K, ts=TS, steps=steps, quantisation=q)
    rng = np.random.default_rng(7)
    deltas = np.vstack([_corners(q), rng.uniform(-1, 1, (20, 2)) * np.asarray(q)])
    xs = _true_states(x, ref_old, steps, deltas).reshape(-1, 2)
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    tol = 1e-9 * (1.0 + np.abs(xs))
    out = (xs < lo - tol) | (xs > hi + tol)
    assert not out.any(), (f'{int(out.any(axis=1).sum())} states of the window lie outside '
                           f'the box [{box.lo}, {box.hi}]')
    c, h = np.asarray(box.center), np.asarray(box.half_widths)
    assert np.all(c - h <= lo) and np.all(c + h >= hi), 'center +- half widths lose the box'


def test_window_zero_without_quantisation_is_the_exact_certificate():
    for x, r, xr, _w, _q in CASES[:10]:
        a = certify_window(P, xr, x, r, K, ts=TS, steps=0)
        b = certify(P, xr, x, K, ts=TS)
        assert (a.admitted, a.margin_lower, a.margin_upper, a.x0_box) == \
            (b.admitted, b.margin_lower, b.margin_upper, b.x0_box), \
            f'window 0 from {x} differs from the exact certificate'
        assert a.window == (0, tuple(map(float, x)), tuple(map(float, r)), (0.0, 0.0))


def _boundary_case(steps=1):
    """A setpoint a window of ``steps - 1`` admits, whose switch at step ``steps`` (exactly,
    from the measured state) violates a limit in the brute force: where a window shortened
    by one step is unsound (the device moving from (1000, 0) toward (4000, -1000))."""
    from inv_certificate import achievable_mask
    x, ref_old = (1000.0, 0.0), (4000.0, -1000.0)
    x_w = _true_states(x, ref_old, steps, np.zeros((1, 2)))[steps, 0]
    for i in np.flatnonzero(~achievable_mask(P, DOMAIN, x_w, K, ts=TS)):
        x_ref = tuple(map(float, DOMAIN[i]))
        short = certify_window(P, x_ref, x, ref_old, K, ts=TS, steps=steps - 1)
        if short.admitted and _excursion(x_w[None], x_ref) > 1e-6:
            return x, ref_old, x_ref, steps
    return None


def test_a_window_one_step_short_is_caught_by_the_brute_force(monkeypatch):
    found = _boundary_case()
    assert found is not None, 'no setpoint separates a window of 0 from one of 1 period'
    x, ref_old, x_ref, steps = found
    assert not certify_window(P, x_ref, x, ref_old, K, ts=TS, steps=steps).admitted, \
        f'{x_ref} is admitted over {steps} periods although a switch at step {steps} violates'
    real = window_mod.predict_states

    def short(params, segments, x0, gain, *, ts, steps):     # the mutant: one step less
        return real(params, segments, x0, gain, ts=ts, steps=max(0, steps - 1))

    monkeypatch.setattr(window_mod, 'predict_states', short)
    mutant = certify_window(P, x_ref, x, ref_old, K, ts=TS, steps=steps)
    assert mutant.admitted, 'the shortened window should admit the boundary case'
    assert _brute_window(x, ref_old, x_ref, steps, (0.0, 0.0)) > 1e-6, \
        'the brute force does not catch a window one step short'


def test_envelope_is_taken_at_the_end_of_the_window(monkeypatch):
    seen = []
    real = certificate_mod.certify

    def spy(*a, **kw):
        seen.append(kw.get('envelope'))
        return real(*a, **kw)

    monkeypatch.setattr(window_mod, 'certify', spy)
    env = GridEnvelope(110.0, 10.0, 3, 0.1)
    certify_window(P, (1000.0, 0.0), (900.0, 0.0), (900.0, 0.0), K, ts=TS, steps=7,
                   envelope=env)
    assert seen[-1].steps_since_measurement == 10, \
        f'the envelope must be widened by the window (3 + 7), got {seen[-1]}'


@pytest.mark.parametrize('kw, words', [
    ({'delay': 1}, 'a box of states around x0: delay=1'),
    # a delay under a rate envelope is proved with the command in force
    # (tests/unit/test_window_delay.py), refused without it
    ({'delay': 1, 'envelope': GridEnvelope(110.0, 10.0)}, 'the command in flight does too'),
    ({'delay': 1, 'envelope': GridEnvelope(110.0, 10.0),
      'uncertainty': PlantUncertainty.relative(P, r=0.3, l=0.1)},
     'under a computation delay with a plant box is not proved'),
])
def test_delay_and_a_plant_box_are_refused_with_the_reason(kw, words):
    with pytest.raises(CertificateError, match='write window') as exc:
        certify_window(P, (1000.0, 0.0), (0.0, 0.0), (0.0, 0.0), K, ts=TS, steps=2, **kw)
    assert words in str(exc.value), f'the refusal does not give certify\'s reason: {exc.value}'
    provable = model_refusal(P, K, ts=TS, **kw)
    assert provable == (None if 'command' in words else str(exc.value)), provable


@pytest.mark.parametrize('kw', [
    {'steps': -1}, {'steps': 2.5}, {'steps': window_mod.MAX_WINDOW + 1},
    {'steps': 2, 'quantisation': (-1.0, 0.0)}, {'steps': 2, 'quantisation': (float('nan'), 0)},
])
def test_bad_window_inputs_are_refused(kw):
    with pytest.raises(CertificateError):
        certify_window(P, (1000.0, 0.0), (0.0, 0.0), (0.0, 0.0), K, ts=TS, **kw)


def test_noise_in_the_device_loop_is_refused():
    from inv_certificate.envelope import SensorNoise
    with pytest.raises(CertificateError, match='sensor noise'):
        certify_window(P, (1000.0, 0.0), (0.0, 0.0), (0.0, 0.0), K, ts=TS, steps=2,
                       noise=SensorNoise(1.0, 1.0, 0.0))


def _plant_window_case(x, ref_old, x_ref, w, q, box):
    """(the box, the certificate, the worst margin over plants, switches and start states):
    every plant of a 5 x 5 grid of ``box`` (corners included), every switch step 0..w, every
    corner and the centre of the quantisation box, simulated independently
    (``tests/robust_reference.py``: the plant's own matrices, the law on the nominal model),
    the trajectory after the switch and its plant's equilibrium checked over V_G."""
    import os
    import sys
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from robust_reference import offset_margin, plant_grid, schedule_states, steady_offset
    nom = P.as_dict()
    wb = window_box(P, x, ref_old, K, ts=TS, steps=w, quantisation=q, uncertainty=box)
    cert = certify_window(P, x_ref, x, ref_old, K, ts=TS, steps=w, quantisation=q,
                          uncertainty=box)
    worst = np.inf
    refs = np.array([ref_old, x_ref])
    for plant in plant_grid(*box.r, *box.l, n_r=5, n_l=5):
        for d in _corners(q):
            for j in range(w + 1):
                xs, ws = schedule_states(nom, plant, K, TS, refs, [0, j], np.add(x, d), j + 600)
                assert np.all(np.asarray(wb.lo) <= xs[j]) and np.all(xs[j] <= wb.hi), \
                    (f'plant {plant}: the state {xs[j]} at switch step {j} is outside the '
                     f'window box [{wb.lo}, {wb.hi}]')
                worst = min(worst, offset_margin(nom, ws[j:]),
                            offset_margin(nom, steady_offset(nom, plant, K, TS, x_ref)[None]))
    return wb, cert, worst


@pytest.mark.parametrize('x, ref_old, x_ref, w, q', [
    ((380.0, -95.0), (400.0, -100.0), (800.0, -200.0), 5, (0.05, 0.05)),
    ((1200.0, -150.0), (1400.0, -200.0), (1000.0, -150.0), 3, (5.0, 5.0)),
    ((0.0, 0.0), (0.0, 0.0), (700.0, -100.0), 0, (0.0, 0.0)),
])
def test_a_window_under_a_plant_box_holds_every_plant_and_every_switch(x, ref_old, x_ref, w,
                                                                        q):
    """Under a plant box the window's box holds the state of every grid plant at every
    switch step from every corner of the quantisation box, and an admission keeps every one
    of those plants within the limits after the switch (and at its equilibrium)."""
    box = PlantUncertainty.relative(P, r=0.3, l=0.1)
    wb, cert, worst = _plant_window_case(x, ref_old, x_ref, w, q, box)
    assert cert.admitted, f'the case should be admitted under the box: {cert.reason}'
    assert cert.uncertainty is not None and cert.window[0] == w, cert
    assert worst >= -1e-9, f'an admitted window crosses a limit on a grid plant by {-worst} V'


def test_a_plant_box_window_is_wider_than_the_nominal_one():
    """The plant box's window box contains the nominal one (its centre plant is a plant of
    the box) and is wider away from rest (each plant drifts to its own equilibrium)."""
    box = PlantUncertainty.relative(P, r=0.3, l=0.1)
    args = dict(ts=TS, steps=20, quantisation=(0.05, 0.05))
    nb = window_box(P, (1200.0, -150.0), (1400.0, -200.0), K, **args)
    ub = window_box(P, (1200.0, -150.0), (1400.0, -200.0), K, uncertainty=box, **args)
    assert all(u <= n for u, n in zip(ub.lo, nb.lo)) and all(u >= n for u, n in zip(ub.hi, nb.hi))
    assert (ub.hi[0] - ub.lo[0]) > 1.5 * (nb.hi[0] - nb.lo[0]), (ub, nb)

"""The write-window certificate under one period of delay against an independent brute force.

The reference here is the delayed device loop written out with scipy's ``expm`` (not
inv_core's discretisation, not the certificate's matrices): at the measured step k the state
``x_k`` and the command in force, computed one period before from ``x_c`` under ``r_c`` with
the V_G of step k - 1; the reference ``v`` in force until a switch at step ``s`` (every
``s`` of the window), the new reference after it; every command acting one period after the
measurement it was computed from; V_G held per step along sequences within the envelope
(constant, ramps, zigzags, bang-bang and random at the full rate, from three starts of the
step before the measurement); the snapshot's values at the corners and the centre of their
quantisation boxes. Checked: every state and every held state of the command in force at
every switch lies in the window's box (a box that drops either fails here), and no admitted
setpoint of the window's certificate shows an excursion of U beyond its limits at any step
from the switch on.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.linalg import expm

from inv_certificate.certificate import CertificateError
from inv_certificate.domain import paper_domain
from inv_certificate.envelope import GridEnvelope
from inv_certificate.window import CommandInForce, certify_window, model_refusal, window_box
from inv_certificate import PlantUncertainty
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
TS = 1e-3
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
A = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
_EM = expm(np.block([[A, np.eye(2)], [np.zeros((2, 4))]]) * TS)
PHI, GB = _EM[:2, :2], _EM[:2, 2:] @ (1.5 / P.l * np.eye(2))
WFF = -(P.l / 1.5) * A              # the steady offset w_inf(x) = WFF x (V^2)
W_INV = np.linalg.inv(WFF)
RATE, ERR, VG = 100.0, 0.01, 110.0
Q = (0.005, 0.005)
STEPS = 8                           # the window W
SETTLE = 250                        # steps judged after the switch


def _sequences(n):
    """V_G (V) at steps k-1 .. k+n-2 (n values) within the envelope: held per step, at most
    RATE*TS between two samples, within ERR + RATE*TS*|i| of VG at step k+i, in bounds."""
    rts = RATE * TS
    idx = np.arange(-1, n - 1)
    lo = np.maximum(P.vg_min, VG - ERR - rts * np.abs(idx))
    hi = np.minimum(P.vg_max, VG + ERR + rts * np.abs(idx))
    rng = np.random.default_rng(23)
    signs = [np.ones(n), -np.ones(n), np.resize([1.0, -1.0], n), np.resize([1.0, 1, -1, -1], n),
             np.resize([1.0, 1, 1, -1, -1, -1], n), np.zeros(n)]
    signs += [rng.choice([-1.0, 1.0], n) for _ in range(3)]
    out = []
    for start, sg in itertools.product((lo[0], VG, hi[0]), signs):
        v = np.empty(n)
        v[0] = start
        for i in range(1, n):
            v[i] = min(max(v[i - 1] + sg[i] * rts, lo[i]), hi[i])
        out.append(v)
    seqs = np.array(out)
    assert np.all(np.abs(np.diff(seqs, axis=1)) <= rts + 1e-12)
    assert np.all((seqs >= lo - 1e-12) & (seqs <= hi + 1e-12))
    return seqs


def _corners(c, q, n):
    pts = [(0.0, 0.0), (q[0], q[1]), (q[0], -q[1]), (-q[0], q[1]), (-q[0], -q[1])][:n]
    return np.asarray(c, float) + np.array(pts)


def _run(x_k, x_c, r_c, v, x_ref, steps=STEPS, settle=SETTLE):
    """Every switch step s in 0..steps, corner inputs and V_G sequence: the states and the
    held states at the switch (n, 2) each, and the largest excursion of U beyond a limit from
    the switch on (V; > 0: violated). ``v`` None: the command's own reference holds."""
    n = steps + settle + 2
    seqs = _sequences(n)
    rows = list(itertools.product(range(steps + 1), range(5), range(3), range(3),
                                  range(len(seqs))))
    s, ia, ib, ic, iseq = (np.array(c) for c in zip(*rows))
    xk = _corners(x_k, Q, 5)[ia]
    xc = _corners(x_c, Q, 3)[ib]
    rc = _corners(r_c, Q, 3)[ic]
    vold = rc if v is None else np.broadcast_to(np.asarray(v, float), xk.shape)
    vgs = seqs[iseq]                                   # (N, n): steps k-1 ...
    xref = np.asarray(x_ref, float)

    def law(x, r, d):
        u = r @ WFF.T - (x - r) @ K.T
        u[:, 0] += d
        return u

    u_prev = law(xc, rc, vgs[:, 0] ** 2)              # computed at k-1, in force over k
    x = xk.copy()
    x_sw = np.full_like(x, np.nan)
    y_sw = np.full_like(x, np.nan)
    worst = np.full(len(rows), -np.inf)
    for i in range(steps + settle + 1):
        vg = vgs[:, i + 1]
        d = vg ** 2
        at = s == i
        x_sw[at] = x[at]
        d_prev = vgs[:, i] ** 2
        w_prev = u_prev.copy()
        w_prev[:, 0] -= d_prev
        y_sw[at] = (w_prev @ W_INV.T)[at]
        on = s <= i
        u_mag = np.hypot(u_prev[:, 0], u_prev[:, 1]) / vg
        exc = np.maximum(u_mag - P.u_max, P.u_min - u_mag)
        worst = np.where(on, np.maximum(worst, exc), worst)
        ref = np.where(on[:, None], xref, vold)
        u_new = law(x, ref, d)
        x = x @ PHI.T + (u_prev - np.column_stack([d, np.zeros_like(d)])) @ GB.T
        u_prev = u_new
    return x_sw, y_sw, float(worst.max())


def _moving(frm, to, j):
    """x_j and x_{j-1} of the delayed loop at rest at ``frm`` when ``to`` took effect."""
    x = np.asarray(frm, float)
    u_prev = np.asarray(frm, float) @ WFF.T
    u_prev = u_prev + [VG ** 2, 0.0]
    prev = x
    for _ in range(j):
        u = np.asarray(to, float) @ WFF.T - (x - np.asarray(to, float)) @ K.T + [VG ** 2, 0.0]
        prev, x = x, PHI @ x + GB @ (u_prev - [VG ** 2, 0.0])
        u_prev = u
    return tuple(x), tuple(prev)


_MOVE = _moving((1000.0, -200.0), (1500.0, -250.0), 20)
CASES = [
    # (name, x_k, x_c, r_c, v): at rest; moving 20 periods into a step; a switch at k itself
    # (the command of k-1 under the reference before); the command's own reference (None)
    ('at rest at [1000, -200]', (1000.0, -200.0), (1000.0, -200.0), (1000.0, -200.0),
     (1000.0, -200.0)),
    ("moving [1000, -200] -> [1500, -250]", _MOVE[0], _MOVE[1], (1500.0, -250.0),
     (1500.0, -250.0)),
    ('switched at k', (1000.0, -200.0), (1000.0, -200.0), (1000.0, -200.0), (1500.0, -250.0)),
    ('the command\'s own reference', (1000.0, -200.0), (990.0, -195.0), (1000.0, -200.0), None),
]


def _env():
    return GridEnvelope(VG, RATE, 0, ERR)


def _cert(x_ref, x_k, x_c, r_c, v, steps=STEPS):
    return certify_window(P, x_ref, x_k, v, K, ts=TS, steps=steps, quantisation=Q, delay=1,
                          command=CommandInForce(x_c, r_c, Q), envelope=_env())


@pytest.mark.parametrize('name,x_k,x_c,r_c,v', CASES, ids=[c[0] for c in CASES])
def test_the_box_holds_every_state_and_held_state_at_every_switch(name, x_k, x_c, r_c, v):
    box = window_box(P, x_k, v, K, ts=TS, steps=STEPS, quantisation=Q, delay=1,
                     command=CommandInForce(x_c, r_c, Q), envelope=_env())
    x_sw, y_sw, _ = _run(x_k, x_c, r_c, v, (0.0, 0.0), settle=0)
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    for what, pts in (('state', x_sw), ('held state of the command in force', y_sw)):
        out = np.any((pts < lo) | (pts > hi), axis=1)
        assert not out.any(), (f'{name}: a {what} at a switch lies outside the window box '
                               f'{box.lo} .. {box.hi}: {pts[out][:3].tolist()}')
    # the box is not vacuous: the brute force reaches most of its width
    span = np.maximum(x_sw.max(0), y_sw.max(0)) - np.minimum(x_sw.min(0), y_sw.min(0))
    assert np.all(span >= 0.25 * (hi - lo)), f'{name}: box {hi - lo} vs reached {span}'


def _near_boundary(x_k, x_c, r_c, v, n=4):
    """Up to ``n`` admitted setpoints of a sample of the paper domain with the least margins
    (the admissions with the most to lose), and how many of the sample were rejected."""
    dom = paper_domain()
    rng = np.random.default_rng(5)
    sample = dom[rng.choice(len(dom), 50, replace=False)]
    admitted, rejected = [], 0
    for x_ref in sample:
        c = _cert(tuple(x_ref), x_k, x_c, r_c, v)
        if c.admitted:
            admitted.append((min(c.margin_lower, c.margin_upper), tuple(x_ref)))
        else:
            rejected += 1
    admitted.sort()
    return [x for _, x in admitted[:n]], rejected


@pytest.mark.parametrize('name,x_k,x_c,r_c,v', CASES, ids=[c[0] for c in CASES])
def test_no_admission_over_the_delayed_window_violates(name, x_k, x_c, r_c, v):
    picks, rejected = _near_boundary(x_k, x_c, r_c, v)
    assert picks and rejected, f'{name}: the sample is all admitted or all rejected'
    for x_ref in picks:
        _, _, worst = _run(x_k, x_c, r_c, v, x_ref)
        assert worst <= 0.0, (f'{name}: [{x_ref[0]:g}, {x_ref[1]:g}] admitted over the delayed '
                              f'window, the brute force crosses a limit by {worst:.4g} V')


def test_a_delay_without_the_command_in_force_is_refused():
    with pytest.raises(CertificateError, match='the command in flight does too'):
        certify_window(P, (400.0, -100.0), (0.0, 0.0), (0.0, 0.0), K, ts=TS, steps=2,
                       delay=1, envelope=_env())


@pytest.mark.parametrize('kw,words', [
    ({}, 'needs a bound on the rate of V_G'),
    ({'envelope': GridEnvelope(VG, RATE), 'uncertainty': PlantUncertainty.relative(P, r=0.3)},
     'under a computation delay with a plant box is not proved'),
])
def test_a_delay_without_an_envelope_or_with_a_plant_box_is_refused(kw, words):
    cmd = CommandInForce((0.0, 0.0), (0.0, 0.0))
    with pytest.raises(CertificateError, match='write window') as exc:
        certify_window(P, (400.0, -100.0), (0.0, 0.0), (0.0, 0.0), K, ts=TS, steps=2,
                       delay=1, command=cmd, **kw)
    assert words in str(exc.value), str(exc.value)
    assert model_refusal(P, K, ts=TS, delay=1, **kw) == str(exc.value)


def test_the_certificate_says_the_delay_and_the_command():
    c = _cert((400.0, -100.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    assert c.admitted and c.delay == 1, c.reason
    assert c.window == (STEPS, (0.0, 0.0), (0.0, 0.0), Q)
    assert 'one period of delay: the command in force computed from [0, 0]' in c.reason, c.reason

"""``certify`` / ``achievable_mask`` with ``delay=1`` (one period of computation delay) under a
V_G envelope, against an independent brute force.

Reference: the delayed loop simulated here with ``tests/robust_reference.py``'s own matrices
(expm of the block matrix, the full ``Phi x + Gamma (B u + E d)``, the whole command applied one
period late, the command in force before step 0 the one holding ``x0``), under adversarial V_G
sequences that keep the envelope (band per step, ``|V_k - V_{k-1}| <= rate ts``): ramps at the
full rate, bang-bang at the full rate, random. It finds counterexamples only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_certificate import CertificateError, GridEnvelope, achievable_mask, certify
from inv_certificate import delay as dl
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import discretised  # noqa: E402

P = PlantParams()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
ENV = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
DOMAIN = paper_domain()
STEPS = 300


def _sequences(env, n, seed):
    """(n, STEPS + 1) V_G sequences (V), index 0 the sample before step 0, in the envelope."""
    rng = np.random.default_rng(seed)
    j = env.steps_since_measurement
    width = env.measurement_error + env.rate * TS * np.abs(np.arange(-1, STEPS) + j)
    lo = np.maximum(P.vg_min, env.vg_measured - width)
    hi = np.minimum(P.vg_max, env.vg_measured + width)
    rts = env.rate * TS
    out = np.empty((n, STEPS + 1))
    for s in range(n):
        v = rng.uniform(lo[0], hi[0]) if s > 3 else (lo[0], hi[0], env.vg_measured, lo[0])[s]
        period = int(rng.integers(1, 8))
        out[s, 0] = v
        for i in range(1, STEPS + 1):
            kind = s % 4
            step = (-rts, rts, rts if (i // period) % 2 else -rts,
                    rng.uniform(-rts, rts))[kind]
            out[s, i] = v = min(max(v + step, lo[i], v - rts), hi[i], v + rts)
    return out


SEQS = _sequences(ENV, 24, 0)


def _worst_margin(x_ref, x0, seqs=SEQS):
    """min over the sequences and steps of the margin (V) of the delayed loop; < 0 a violation."""
    phi, gb, ge = discretised(P.r, P.l, P.omega, TS)
    a = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ x_ref)     # the law's feedforward
    w_x0 = -np.linalg.solve((1.5 / P.l) * np.eye(2), a @ x0)
    d = seqs * seqs
    n = seqs.shape[0]
    x = np.tile(x0, (n, 1))
    u_app = w_x0[None, :] + np.column_stack([d[:, 0], np.zeros(n)])
    best = np.inf
    for i in range(1, seqs.shape[1]):
        u_new = w0[None, :] - (x - x_ref) @ K0.T + np.column_stack([d[:, i], np.zeros(n)])
        u = np.hypot(u_app[:, 0], u_app[:, 1]) / seqs[:, i]
        best = min(best, float(np.min(P.u_max - u)), float(np.min(u - P.u_min)))
        x = x @ phi.T + u_app @ gb.T + np.outer(d[:, i], ge)
        u_app = u_new
    return best


def test_no_delayed_admission_violates_under_adversarial_sequences():
    mask = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    pts = DOMAIN[mask]
    assert pts.shape[0] > 500, f'only {pts.shape[0]} admitted: a vacuous test'
    rng = np.random.default_rng(1)
    for x in pts[rng.choice(pts.shape[0], 80, replace=False)]:
        m = _worst_margin(x, np.zeros(2))
        assert m >= 0.0, f'delay-admitted {x} crosses a limit by {-m:.3g} V'


def test_ignoring_the_delay_admits_setpoints_that_cross():
    """The brute force has teeth: the envelope certificate without the delay (the mutant that
    drops it everywhere) admits setpoints the delayed loop drives across a limit."""
    with_delay = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    without = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV)
    assert not np.any(with_delay & ~without)
    extra = DOMAIN[without & ~with_delay]
    assert any(_worst_margin(x, np.zeros(2)) < 0.0 for x in extra)


def test_dropping_the_v_g_change_from_the_walk_is_caught(monkeypatch):
    """A mutant walk without the V_G change ``delta_k`` between samples admits a setpoint the
    adversarial sequences break."""
    real = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    monkeypatch.setattr(dl, '_changes', lambda lo, hi, rts: np.zeros(len(lo) - 1))
    mutant = achievable_mask(P, DOMAIN, (0.0, 0.0), K0, envelope=ENV, delay=1)
    extra = DOMAIN[mutant & ~real]
    assert extra.shape[0] > 0
    assert any(_worst_margin(x, np.zeros(2)) < 0.0 for x in extra), \
        'the mutant admitted nothing the brute force breaks'


def test_certify_and_the_mask_decide_alike_and_record_the_model():
    pts = DOMAIN[::61]
    mask = achievable_mask(P, pts, (0.0, 0.0), K0, envelope=ENV, delay=1)
    certs = [certify(P, x, (0.0, 0.0), K0, envelope=ENV, delay=1) for x in pts]
    np.testing.assert_array_equal(mask, [c.admitted for c in certs])
    assert mask.any() and not mask.all()
    c = certs[int(np.argmax(mask))]
    assert c.delay == 1 and c.envelope == ENV.as_tuple() and c.to_dict()['delay'] == 1
    assert 'delay' in c.reason


def test_a_rejection_witness_is_a_held_v_g_the_reference_reproduces():
    """With a measurement error as wide as the box, V_G held at a bound is in the envelope:
    a setpoint whose transient crosses there gets that witness, reproduced independently."""
    wide = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20,
                        measurement_error=5.0)
    res = dl.delayed_walk(P, K0, TS, wide, DOMAIN, np.zeros_like(DOMAIN), eps=1e-6)
    found = np.flatnonzero(~np.isnan(res.witness_vg))
    assert found.size > 0, 'no held-V_G witness on the whole domain'
    x_ref = DOMAIN[found[0]]
    c = certify(P, x_ref, (0.0, 0.0), K0, envelope=wide, delay=1)
    assert not c.admitted and c.witness is not None, c.reason
    assert c.witness.vg in (P.vg_min, P.vg_max) or P.vg_min < c.witness.vg < P.vg_max
    seq = np.full((1, STEPS + 1), c.witness.vg)
    assert _worst_margin(x_ref, np.zeros(2), seq) < 0.0, c.reason
    assert 'held at' in c.reason


def test_a_delay_from_a_state_at_rest_holds_it():
    c = certify(P, (2000.0, -300.0), (2000.0, -300.0), K0, envelope=ENV, delay=1)
    assert c.admitted, c.reason
    assert _worst_margin(np.array([2000.0, -300.0]), np.array([2000.0, -300.0])) >= 0.0


def test_an_unbounded_rate_is_refused_with_the_reason():
    for env in (None, GridEnvelope(vg_measured=110.0)):
        with pytest.raises(CertificateError, match=r'123\.9 V at rest'):
            certify(P, (1000.0, 0.0), (0.0, 0.0), K0, envelope=env, delay=1)

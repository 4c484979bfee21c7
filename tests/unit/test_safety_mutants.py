"""Tests that kill the unsafe mutants of the safety code (issue 20, item 2).

A mutation run of the safety code left seven mutants that every other test let through.
Each test below is the one that kills one of them; ``tests/mutants.py`` applies each mutant
in a temporary copy and checks that its test fails (run it by hand, see its docstring).

* controller re-verification skipped when the offered setpoint is the reference in force:
  :func:`test_offered_reference_in_force_is_reverified_and_refused_with_its_certificate`;
* ``Controller.schedule_gain`` skipping its certify check:
  :func:`test_gain_change_that_does_not_certify_is_refused_at_scheduling`;
* ``Admission.set_gain`` skipping ``check_gain``:
  :func:`test_admission_set_gain_refuses_an_unstable_gain_and_keeps_its_gain`;
* the dispatcher accepting a split when ``any`` share is certified instead of ``all``:
  :func:`test_dispatch_refuses_a_split_with_one_refused_share`;
* ``fallback_plan`` ignoring its own failed proof:
  :func:`test_fallback_plan_whose_proof_fails_is_not_found`;
* the walk's per-step test and its admit rule at ``eps``: ``test_walk_mutants.py``.

The references are independent of the code under test where a number is checked (a plain
simulation with inv_core's law and plant, every V_G of a dense grid at every step).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate import plan as plan_mod
from inv_control import Controller, GainAck, SetpointOrder
from inv_core import (PlantParams, SampledPlant, check_gain, control_input, discretise,
                      inverter_voltage, plant_step)
from inv_core.defaults import DEFAULT_GAIN
from inv_fleet import dispatch as dispatch_mod
from inv_fleet.fleet_model import FleetModel, Unit

P = PlantParams()
TS = 1e-3
K0 = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
K1 = np.array([[0.130865, 0.117515], [0.070894, 1.112775]])      # issue 9, item 1
VG_GRID = np.unique(np.concatenate([np.linspace(P.vg_min, P.vg_max, 89), [P.vg_min, P.vg_max]]))


def _excursions(x0, ref, gain, steps):
    """Per step the largest U beyond a limit (V, > 0: violated) of the commands from ``x0``
    toward ``ref`` under ``gain``, over every V_G of VG_GRID (independent of the certificate)."""
    disc = discretise(P, TS)
    x = np.asarray(x0, dtype=float)
    out = np.empty(steps)
    for k in range(steps):
        d = VG_GRID ** 2
        u = control_input(P, np.broadcast_to(x, (len(d), 2)), ref, d, gain)
        big_u = inverter_voltage(u, VG_GRID)
        out[k] = max(float(np.max(big_u - P.u_max)), float(np.max(P.u_min - big_u)))
        x = plant_step(disc, x, u[0], d[0])          # the state does not depend on V_G
    return out


def _order(ref, start, gain, *, cid='c-1', run_id=1):
    return SetpointOrder(float(ref[0]), float(ref[1]), int(start), run_id, cid, True,
                         tuple(np.ravel(gain)), TS, P, '')


# --------------------------------------------------------------------------- controller

def test_offered_reference_in_force_is_reverified_and_refused_with_its_certificate():
    """Holding [0, 0] from the state (3000, -2000) violates the lower limit a few steps later;
    an order for [0, 0], the reference already in force, must still be re-verified from the
    measured state: refused, with the re-verification's certificate in the ack."""
    x = (3000.0, -2000.0)
    exc = _excursions(x, (0.0, 0.0), K0, 40)
    worst = int(np.argmax(exc))              # the reference: the largest violation, below u_min
    assert exc[worst] > 0.5
    c = Controller(P, K0, TS)                            # hold_ref: [0, 0] is in force
    assert c.active[:2] == (0.0, 0.0)
    assert c.offer(_order((0.0, 0.0), 0, K0)) is None
    *_, acks = c.on_measurement(0, 1, *x, 110.0)
    (ack,) = acks
    assert not ack.accepted, ack.reason
    assert "does not hold from the controller's state at step 0" in ack.reason
    cert = ack.certificate
    assert cert is not None and not cert.admitted
    assert cert.x0 == x and cert.x_ref == (0.0, 0.0)
    assert cert.witness is not None and cert.witness.limit == 'lower'
    assert cert.witness.step == worst
    assert P.u_min - cert.witness.u == pytest.approx(exc[worst], abs=1e-9)
    assert c.active_order is None


# --------------------------------------------------------------------------- gain changes

def test_gain_change_that_does_not_certify_is_refused_at_scheduling():
    """The issue 9 example: K1 scheduled at step 15 of the transient to (3350, -650) with a
    lead of one step would first act on the state of step 16, from which K1 crosses u_max. ``schedule_gain`` must refuse it then
    (ValueError naming the certificate), nothing pending, not only at the switch."""
    target = (3350.0, -650.0)
    lead = 1
    c = Controller(P, K0, TS, gain_lead_steps=lead)
    plant = SampledPlant(P, TS)
    x = (0.0, 0.0)
    assert c.offer(_order(target, 0, K0)) is None
    states = {}
    for k in range(16):
        states[k] = x
        u_p, u_q, _ = c.on_measurement(k, 1, *x, 114.4)
        x = plant.step(*x, u_p, u_q, 114.4 ** 2)
    # the reference: K1 from the state predicted for the switch step violates
    pred = x
    for k in range(16, 15 + lead):
        u_p, u_q = c.law(*pred, *target, 114.4 ** 2)
        pred = plant.step(*pred, u_p, u_q, 114.4 ** 2)
    assert np.max(_excursions(pred, target, K1, 600)) > 1e-3
    with pytest.raises(ValueError, match='not certified under the new gain from the state at '
                                         f'its switch step {15 + lead}'):
        c.schedule_gain(K1)
    assert c.pending_gain is None and np.array_equal(c.gain, K0)
    # and the switch step brings no gain ack: nothing was scheduled
    for k in range(16, 16 + lead + 2):
        u_p, u_q, acks = c.on_measurement(k, 1, *x, 114.4)
        assert not [a for a in acks if isinstance(a, GainAck)]
        x = plant.step(*x, u_p, u_q, 114.4 ** 2)


def test_admission_set_gain_refuses_an_unstable_gain_and_keeps_its_gain():
    """``Admission.set_gain`` with a gain that does not stabilise the loop: ValueError with
    check_gain's reason, and every copy of the gain (the gain, the config, the closed loop)
    unchanged."""
    bad = -K0
    reason = check_gain(P, bad, TS)
    assert reason                                      # the reference: -K0 is unstable
    a = Admission(AdmissionConfig(params=P, gain=tuple(K0.ravel()), ts=TS, lead_steps=3),
                  'mutants')
    m0 = a.m.copy()
    with pytest.raises(ValueError) as info:
        a.set_gain(bad, from_step=7)
    assert str(info.value) == reason
    assert np.array_equal(a.gain, K0)
    assert a.cfg.gain == tuple(float(v) for v in K0.ravel())
    assert np.array_equal(a.m, m0) and a.gain_from_step == 0


# --------------------------------------------------------------------------- dispatcher

def test_dispatch_refuses_a_split_with_one_refused_share(monkeypatch):
    """Two inverters; every certificate of inverter #1 is made a refusal (monkeypatched
    ``certify`` in the dispatcher): no split may be accepted, since a split is certified
    only when all of its shares are."""
    units = [Unit(P, tuple(DEFAULT_GAIN), TS) for _ in range(2)]
    model = FleetModel(units)
    x0s = np.zeros((2, 2))
    total = (3000.0, -400.0)
    ok = dispatch_mod.dispatch(model, x0s, total, bound=False)
    assert ok.achievable and all(c.admitted for c in ok.certificates)   # the test can fail
    real = dispatch_mod.certify
    calls = {'n': 0}

    def certify_refusing_second(params, x_ref, x0, gain, **kw):
        cert = real(params, x_ref, x0, gain, **kw)
        calls['n'] += 1
        if calls['n'] % 2 == 0:                      # _certify_all: unit #1 of each split
            return dataclasses.replace(cert, admitted=False, reason='refused by the test')
        return cert
    monkeypatch.setattr(dispatch_mod, 'certify', certify_refusing_second)
    d = dispatch_mod.dispatch(model, x0s, total, bound=False)
    assert calls['n'] >= 2
    assert not d.achievable, d.reason
    assert d.shares is None and d.certificates == (), d.reason
    assert 'no certified split' in d.reason


# --------------------------------------------------------------------------- fallback

def test_fallback_plan_whose_proof_fails_is_not_found(monkeypatch):
    """``fallback_plan`` proves its own schedule with ``plan_certificate``; when that proof
    does not verify (forced here), the fallback is 'not_found' with no segments."""
    x0 = (3000.0, -2000.0)
    ok = plan_mod.fallback_plan(P, x0, K0, ts=TS)
    assert ok.status == 'planned' and ok.segments and ok.certificate.verified
    real = plan_mod.plan_certificate

    def unverified(*args, **kw):
        cert = real(*args, **kw)
        return dataclasses.replace(cert, admitted=False, reason='forced: does not verify')
    monkeypatch.setattr(plan_mod, 'plan_certificate', unverified)
    got = plan_mod.fallback_plan(P, x0, K0, ts=TS)
    assert not got.certificate.verified
    assert got.status == 'not_found' and got.segments == (), got
    assert 'forced: does not verify' in got.reason

"""Gain changes and setpoint switches through the cores, against an independent reference.

The reference is a plain vectorised simulation (``inv_core.discretise`` /
``plant_step`` / ``control_input``, not the controller's fast law) with the
worst grid voltage chosen at every step from a dense grid of V_G values plus
both bounds (the error dynamics do not depend on V_G, so a per-step choice is
a valid V_G history). It never calls the certificate.
"""

from __future__ import annotations

import numpy as np
import pytest

from inv_core import (PlantParams, SampledPlant, check_gain, control_input, discretise,
                      inverter_voltage, plant_step)
from inv_core.defaults import DEFAULT_GAIN
from inv_admission.admission import Admission, AdmissionConfig
from inv_control import Ack, Controller, GainAck, SetpointOrder

P = PlantParams()
TS = 1e-3
K0 = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
K1 = np.array([[0.130865, 0.117515], [0.070894, 1.112775]])      # issue 9, item 1
TARGET = (3350.0, -650.0)
VG_GRID = np.unique(np.concatenate([np.linspace(P.vg_min, P.vg_max, 89), [P.vg_min, P.vg_max]]))
TOL = 1e-9          # V


def _worst_excursion(x0, ref, gain, steps: int = 600) -> float:
    """Largest U beyond a limit (V, > 0: violated) over ``steps`` commands from ``x0``
    under ``gain`` toward ``ref``, with the worst V_G of VG_GRID at every step."""
    disc = discretise(P, TS)
    x = np.asarray(x0, dtype=float)
    worst = -np.inf
    for _ in range(steps):
        d = VG_GRID ** 2
        u = control_input(P, np.broadcast_to(x, (len(d), 2)), ref, d, gain)
        U = inverter_voltage(u, VG_GRID)
        worst = max(worst, float(np.max(U - P.u_max)), float(np.max(P.u_min - U)))
        # the state does not depend on V_G (the law cancels the measured d)
        x = plant_step(disc, x, u[0], d[0])
    return worst


def _order(ref, start, gain, *, cid='c-1', run_id=1, token=''):
    return SetpointOrder(float(ref[0]), float(ref[1]), int(start), run_id, cid, True,
                         tuple(np.ravel(gain)), TS, P, token)


def _run_example(lead: int, vg: float = 114.4, steps: int = 400):
    """The issue's example through the controller core and the plant; (max U, gain acks)."""
    c = Controller(P, K0, TS, gain_lead_steps=lead)
    plant = SampledPlant(P, TS)
    x = (0.0, 0.0)
    assert c.offer(_order(TARGET, 0, K0)) is None          # in force from step 0
    u_max, gain_acks, states = 0.0, [], {}
    for k in range(steps):
        states[k] = x
        u_p, u_q, acks = c.on_measurement(k, 1, *x, vg)
        gain_acks += [a for a in acks if isinstance(a, GainAck)]
        if k == 0:
            assert [a.accepted for a in acks] == [True]
        if k == 15:
            try:
                c.schedule_gain(K1)
            except ValueError as exc:
                gain_acks.append(str(exc))
        u_max = max(u_max, plant.voltage(u_p, u_q, vg))
        x = plant.step(*x, u_p, u_q, vg * vg)
    return u_max, gain_acks, states, c


def test_example_original_timing_violates_without_the_check():
    """The reference itself: K1 first acting on the state of step 16 crosses 115.5 V."""
    *_, states, _ = _run_example(lead=10 ** 6)           # never switches
    assert _worst_excursion(states[16], TARGET, K1) > 0.1


@pytest.mark.parametrize('lead', [1, 2, 5, 20, 60])
def test_example_gain_change_mid_transient(lead):
    u_max, gain_acks, states, c = _run_example(lead)
    assert u_max <= P.u_max + TOL, u_max
    switch = 15 + lead
    must_refuse = _worst_excursion(states[switch], TARGET, K1) > TOL
    accepted = [a for a in gain_acks if isinstance(a, GainAck) and a.accepted]
    if must_refuse:
        assert not accepted and np.allclose(c.gain, K0), gain_acks
        assert gain_acks and all(isinstance(a, str) or not a.accepted for a in gain_acks)
        reason = gain_acks[0] if isinstance(gain_acks[0], str) else gain_acks[0].reason
        assert 'not certified under the new gain' in reason
    else:
        assert len(accepted) == 1 and accepted[0].applied_step == switch
        assert np.allclose(c.gain, K1)


def test_switch_recertifies_from_the_measured_state_not_the_prediction():
    """Scheduled from a state where K1 is safe; at the switch the measured state is one
    where K1 crosses the limit: the controller must keep K0 (and say why)."""
    c = Controller(P, K0, TS, gain_lead_steps=20)
    *_, states, _ = _run_example(lead=10 ** 6)
    late = 200                                     # settled: K1 certified from here
    assert _worst_excursion(states[late], TARGET, K1) <= 0
    assert _worst_excursion(states[16], TARGET, K1) > 0.1
    c.offer(_order(TARGET, 0, K0))
    c.on_measurement(0, 1, 0.0, 0.0, 114.4)
    c.on_measurement(late, 1, *states[late], 114.4)
    ch = c.schedule_gain(K1)
    assert ch.switch_step == late + 20
    *_, acks = c.on_measurement(late + 20, 1, *states[16], 114.4)   # not what was predicted
    (ack,) = acks
    assert isinstance(ack, GainAck) and not ack.accepted
    assert 'measured state' in ack.reason and np.allclose(c.gain, K0)
    assert ack.certificate is not None and not ack.certificate.admitted


def test_setpoint_reverified_from_the_measured_state():
    """A setpoint whose steady state is admissible and whose certificate holds from the
    origin, offered when the plant is elsewhere: refused from the measured state."""
    x_bad = (-2000.0, 1500.0)
    assert _worst_excursion(x_bad, TARGET, K0) > TOL            # the reference says: violates
    assert _worst_excursion((0.0, 0.0), TARGET, K0) <= 0        # ... and holds from the origin
    c = Controller(P, K0, TS)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.offer(_order(TARGET, 1, K0))
    *_, acks = c.on_measurement(1, 1, *x_bad, 110.0)
    assert len(acks) == 1 and not acks[0].accepted and 'does not hold' in acks[0].reason
    assert c.active[:2] == (0.0, 0.0)


def test_gain_change_refusals():
    c = Controller(P, K0, TS, gain_lead_steps=5)
    with pytest.raises(ValueError, match='spectral radius'):
        c.schedule_gain(-K0)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.offer(_order((500.0, 0.0), 3, K0))
    with pytest.raises(ValueError, match='setpoint is pending'):
        c.schedule_gain(K0 * 0.5)
    for k in (1, 2, 3):
        c.on_measurement(k, 1, 0.0, 0.0, 110.0)
    ch = c.schedule_gain(K0 * 0.5)
    assert ch.switch_step == 8
    with pytest.raises(ValueError, match='already pending'):
        c.schedule_gain(K0)


def test_setpoint_certified_for_another_gain_is_refused_after_the_switch():
    c = Controller(P, K0, TS, gain_lead_steps=2)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.schedule_gain(K0 * 0.5)
    c.offer(_order((500.0, 0.0), 2, K0))            # certified with K0, starts at the switch
    *_, acks = c.on_measurement(2, 1, 0.0, 0.0, 110.0)
    assert [type(a) for a in acks] == [GainAck, Ack]
    assert acks[0].accepted and not acks[1].accepted
    assert 'gain in force at step 2' in acks[1].reason


# --------------------------------------------------------------------------- property

def _random_gain(rng):
    while True:
        g = K0 + rng.normal(0.0, 0.15, (2, 2)) * np.array([[0.5, 0.5], [0.5, 2.0]])
        if check_gain(P, g, TS) is None:
            return g


def _target_pool(rng, n=400):
    """Setpoints admitted from the origin under K0 (a vectorised map, then sampled)."""
    from inv_certificate.certificate import achievable_mask
    pts = np.column_stack([rng.uniform(-500, 6000, 4 * n), rng.uniform(-2500, 1500, 4 * n)])
    ok = achievable_mask(P, pts, (0.0, 0.0), K0, ts=TS)
    return pts[ok][:n]


def _property(n_gains: int, seed: int) -> dict:
    """Random setpoints and gain changes through the cores (see the test below)."""
    rng = np.random.default_rng(seed)
    pool = _target_pool(rng)
    plant = SampledPlant(P, TS)
    d = VG_GRID ** 2
    n_gain = n_gain_refused = n_sp = n_sp_refused = 0
    worst = -np.inf
    while n_gain < n_gains:
        c = Controller(P, K0, TS, gain_lead_steps=int(rng.integers(1, 15)))
        a = Admission(AdmissionConfig(params=P, gain=tuple(K0.ravel()), ts=TS,
                                      lead_steps=int(rng.integers(1, 10))), 'prop')
        a.suggest = lambda *args: None            # suggestions are not under test here
        x = (0.0, 0.0)
        t_gain = int(rng.integers(2, 40))
        t_sp2 = int(rng.integers(10, 70))
        for k in range(130):
            a.on_measurement(k, 1, *x, 110.0, now_s=0.0)
            if k in (0, t_sp2):
                tgt = tuple(float(v) for v in pool[rng.integers(len(pool))])
                out = a.request(*tgt, now_s=0.0)
                if out.scheduled:
                    cert = out.certificate
                    c.offer(SetpointOrder(*tgt, out.start_step, 1, out.certificate_id, True,
                                          tuple(np.ravel(cert.gain)), cert.ts, cert.params))
            if k == t_gain:
                g = _random_gain(rng)
                try:
                    c.schedule_gain(g)
                    a.on_gain_requested(g.ravel())
                except ValueError:
                    n_gain_refused += 1
            u_p, u_q, acks = c.on_measurement(k, 1, *x, 110.0)
            for ack in acks:
                if isinstance(ack, GainAck):
                    a.on_gain_ack(ack.accepted, ack.applied_step,
                                  ack.change.gain if ack.accepted else None)
                    n_gain += ack.accepted
                    n_gain_refused += not ack.accepted
                elif ack.accepted:
                    n_sp += 1
                else:
                    n_sp_refused += 1
                    a.on_refused(ack.order.certificate_id)
            # the worst V_G for this step's command (u = w + [d, 0], checked below)
            U = np.hypot(u_p - 110.0 ** 2 + d, u_q) / VG_GRID
            i = int(np.argmax(np.maximum(U - P.u_max, P.u_min - U)))
            vg = float(VG_GRID[i])
            u_p, u_q, again = c.on_measurement(k, 1, *x, vg)       # the same step, that V_G
            U_vg = plant.voltage(u_p, u_q, vg)
            assert again == [] and abs(U_vg - U[i]) <= 1e-9
            worst = max(worst, U_vg - P.u_max, P.u_min - U_vg)
            x = plant.step(*x, u_p, u_q, vg * vg)
    return dict(worst=worst, gains=n_gain, gains_refused=n_gain_refused, setpoints=n_sp,
                setpoints_refused=n_sp_refused)


def test_property_random_gain_changes_and_setpoints_never_violate():
    """>= 1000 accepted gain changes in the middle of setpoint transients (and the
    setpoints around them), worst V_G chosen at every step: no command leaves the limits.

    Runs in a subprocess with single-threaded BLAS: on this 2-core machine under load a
    threaded OpenBLAS makes each 4x4 expm ~13 ms instead of ~0.04 ms.
    """
    import json
    import os
    import subprocess
    import sys
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1')
    out = subprocess.run([sys.executable, __file__, '1000', '20261213'], env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res['gains'] >= 1000
    assert res['worst'] <= TOL, res
    assert res['setpoints'] >= 1000 and res['gains_refused'] >= 50, res


if __name__ == '__main__':
    import json
    import sys
    print(json.dumps(_property(int(sys.argv[1]), int(sys.argv[2]))))


@pytest.mark.parametrize('gain', [[[0.0, np.inf], [-1e-308, 1e308]],
                                  [[1e308, 1e-308], [5e-324, -1e-308]],
                                  [[-0.08, -0.06], [0.02, -0.16]]])
def test_an_accepted_gain_ack_with_a_gain_that_does_not_certify_is_not_followed(gain):
    """A gain-change ack (unsigned, from the topic) whose gain is not finite or does not
    stabilise the loop: the admission keeps its gain and says why; it never raises (the node
    logged it as an internal error)."""
    a = Admission(AdmissionConfig(params=PlantParams(), gain=DEFAULT_GAIN, ts=1e-3))
    before = a.gain.copy()
    a.on_gain_requested(np.ravel(gain))
    why = a.on_gain_ack(True, 10, gain)
    assert why and 'not followed' in why, why
    np.testing.assert_array_equal(a.gain, before)
    assert a.gain_pending is None
    assert a.on_gain_ack(True, 10, DEFAULT_GAIN) is None

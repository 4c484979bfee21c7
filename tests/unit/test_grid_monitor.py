"""The grid monitor and the admission/controller use of envelopes and noise (ROS-free)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_admission.grid_monitor import ERROR, OK, WARN, GridMonitor
from inv_certificate import GridEnvelope, SensorNoise, certify
from inv_control import Controller
from inv_core import PlantParams, control_input, discretise, plant_step

P = PlantParams()
TS = 1e-3
K = (0.0288, 0.0937, 0.0978, 0.3207)


def test_rate_rule_is_dv_over_rate_dt_plus_two_errors():
    m = GridMonitor(P, TS, rate=100.0, measurement_error=0.05, recovery_s=0.01)
    assert m.observe(0, 110.0).level == OK
    # 0.1 V/step allowed + 2 x 0.05 V: 0.2 V passes, 0.2001 does not
    assert m.observe(1, 110.2).level == OK
    st = m.observe(2, 110.4001)
    assert st.level == ERROR and abs(st.observed_rate - 200.1) < 1e-6
    assert 'V/s' in st.message and st.violations == 1
    # recovering for 10 ms, then OK
    for k in range(3, 12):
        assert m.observe(k, 110.4001).level == WARN
        assert m.blocked() is not None and 'resume' in m.blocked()
    assert m.observe(13, 110.4001).level == OK and m.blocked() is None
    # a gap of several steps allows rate x gap
    assert m.observe(23, 110.4001 + 1.0 + 0.1).level == OK


def test_box_means_nothing_is_checked():
    m = GridMonitor(P, TS)
    m.observe(0, 110.0)
    st = m.observe(1, 114.0)
    assert st.level == OK and st.observed_rate == pytest.approx(4000.0)
    assert m.blocked() is None


@pytest.mark.parametrize('seed', range(5))
def test_certificates_are_flagged_iff_vg_leaves_their_band_in_the_transient(seed):
    rng = np.random.default_rng(seed)
    rate, e = float(rng.choice([20.0, 100.0])), float(rng.uniform(0, 0.2))
    m = GridMonitor(P, TS, rate=1e9, measurement_error=e)     # the rate rule never fires
    env = GridEnvelope(110.0, rate, 20, e)
    m.track('a', env, 100)
    box = 100 + env.box_step(P, TS)
    # the reference: the band's definition at each step, plus the measurement's own error
    vg = 110.0 + rng.uniform(-1, 1) * np.minimum(e + rate * (np.arange(80, 400) - 80) * TS + e,
                                                 4.4) * rng.uniform(0.9, 1.1)
    expect = False
    for s, v in zip(range(80, 400), vg):
        hw = e + rate * (s - 80) * TS
        if s < box and abs(v - 110.0) > hw + e + 1e-9:
            expect = True
        m.observe(s, float(v))
        assert (m.status.flagged == ['a']) == expect
    assert m.status.tracked == 0


def _admission(**kw):
    return Admission(AdmissionConfig(params=P, gain=K, ts=TS, **kw))


def test_admission_builds_the_envelope_from_its_measurement():
    a = _admission(grid_rate=100.0, grid_measurement_error=0.1, noise=(0.0, 0.0, 0.05))
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    a.on_measurement(5, 1, 0.0, 0.0, 110.3, 0.0)
    out = a.request(3000.0, -500.0, now_s=0.0)
    c = out.certificate
    assert c.envelope == (110.3, 100.0, 20, pytest.approx(0.15)) and out.start_step == 25
    assert c.noise == (0.0, 0.0, 0.05)
    ref = certify(P, (3000.0, -500.0), c.x0, K, envelope=GridEnvelope(110.3, 100.0, 20, 0.15),
                  noise=SensorNoise(0.0, 0.0, 0.05), x0_box=c.x0_box)
    assert ref.admitted == c.admitted and ref.u_max_worst == c.u_max_worst
    # without a rate: exactly the box certificate
    b = _admission()
    b.on_measurement(5, 1, 0.0, 0.0, 110.3, 0.0)
    cb = b.request(3000.0, -500.0, now_s=0.0).certificate
    plain = certify(P, (3000.0, -500.0), cb.x0, K)
    assert cb.envelope is None and cb.admitted == plain.admitted == False  # noqa: E712
    assert c.admitted                     # the envelope admits what the box rejects


def test_admission_refuses_while_the_grid_breaks_its_envelope_and_flags():
    a = _admission(grid_rate=100.0, grid_recovery_s=0.05)
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = a.request(500.0, 0.0, now_s=0.0)
    assert out.scheduled and a.monitor.status.tracked == 1
    a.on_measurement(1, 1, 0.0, 0.0, 110.05, 0.0)
    a.on_measurement(2, 1, 0.0, 0.0, 113.0, 0.0)                # a step: breaks both rules
    assert a.monitor.status.level == ERROR
    assert a.monitor.status.flagged == [out.certificate_id]
    r = a.request(600.0, 0.0, now_s=0.0)
    assert r.refused and 'broke its declared envelope' in r.error
    for k in range(3, 60):
        a.on_measurement(k, 1, 0.0, 0.0, 113.0, 0.0)
    assert not a.request(600.0, 0.0, now_s=0.0).refused


def test_prediction_box_bounds_the_true_state_under_noise():
    """The true state at the switch stays in the box around the noise-free prediction for
    adversarial noise (a plain loop: plant with the true V_G, law on noisy measurements)."""
    nz = (20.0, 15.0, 0.2)
    a = _admission(noise=nz)
    j = 20
    box = np.array(a.prediction_box(j))
    disc = discretise(P, TS)
    kk = np.reshape(K, (2, 2))
    rng = np.random.default_rng(0)
    x_ref = np.array([2000.0, -300.0])
    x_meas = np.array([500.0, 0.0])
    pred = x_ref + np.linalg.matrix_power(a.m, j) @ (x_meas - x_ref)
    worst = np.zeros(2)
    for trial in range(300):
        n0 = rng.choice([-1, 1], 2) * nz[:2] if trial % 2 else rng.uniform(-1, 1, 2) * nz[:2]
        x = x_meas - n0
        for s in range(j):
            vg = rng.uniform(P.vg_min, P.vg_max)
            n = rng.choice([-1, 1], 2) * nz[:2]
            m = rng.choice([-1, 1]) * nz[2]
            u = control_input(P, x + n, x_ref, (vg + m) ** 2, kk)
            x = plant_step(disc, x, u, vg * vg)
        worst = np.maximum(worst, np.abs(x - pred))
    assert np.all(worst <= box)
    assert np.all(worst >= 0.2 * box)              # not vacuous


def test_controller_reverifies_with_the_same_envelope_from_its_measurement():
    c = Controller(P, K, TS, grid_rate=100.0, grid_measurement_error=0.1, noise=(1.0, 2.0, 0.05))
    got = c.assumptions(111.0)
    assert got['envelope'] == GridEnvelope(111.0, 100.0, 0, 0.1 + 0.05)
    assert got['noise'] == SensorNoise(1.0, 2.0, 0.05) and got['x0_box'] == (1.0, 2.0)
    assert Controller(P, K, TS).assumptions(111.0) == {}
    with pytest.raises(ValueError, match='rate'):
        Controller(P, K, TS, grid_rate=-1.0)
    with pytest.raises(ValueError, match='noise'):
        Controller(P, K, TS, noise=(0.0, math.nan, 0.0))

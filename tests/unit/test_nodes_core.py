"""ROS-free cores of the nodes: fast law/plant paths, grid profiles, simulator,
controller switching and re-verification, admission decisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_core import (ControlLaw, PlantParams, SampledPlant, closed_loop_matrix, control_input,
                      discretise, physical_voltage, plant_step)
from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate.certificate import certify
from inv_control import Controller, SetpointOrder
from inv_core import check_gain
from inv_sim.grid import GridProfile, GridProfileConfig, validate_profile
from inv_sim.sim_node import parse_hold
from inv_sim.simulator import Simulator

P = PlantParams()
K = np.array([[0.08, 0.06], [-0.02, 0.16]])
TS = 1e-3


# --------------------------------------------------------------------------- inv_core fast

@pytest.mark.parametrize('x, x_ref, vg', [
    ((0.0, 0.0), (0.0, 0.0), 110.0),
    ((100.0, -50.0), (500.0, 20.0), 105.6),
    ((7000.0, -2400.0), (3000.0, -611.0), 114.4),
])
def test_fast_law_matches_vectorised_law(x, x_ref, vg):
    law = ControlLaw(P, K)
    got = law(*x, *x_ref, vg * vg)
    want = control_input(P, x, x_ref, vg * vg, K)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-9)


def test_fast_plant_matches_vectorised_plant():
    plant = SampledPlant(P, TS)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x, u, d = rng.normal(0, 1000, 2), rng.normal(0, 1e4, 2), rng.uniform(105.6, 114.4) ** 2
        np.testing.assert_allclose(plant.step(*x, *u, d), plant_step(discretise(P, TS), x, u, d),
                                   rtol=1e-12, atol=1e-9)


def test_fast_physical_voltage_matches_model():
    u, vg, theta = (12345.0, -678.0), 110.0, 0.7
    va, vb = vg * math.cos(theta), vg * math.sin(theta)
    np.testing.assert_allclose(ControlLaw.physical(*u, va, vb),
                               physical_voltage(u, vg, theta), rtol=1e-12)
    # and it realises u: u_P = va ua + vb ub, u_Q = vb ua - va ub
    ua, ub = ControlLaw.physical(*u, va, vb)
    np.testing.assert_allclose([va * ua + vb * ub, vb * ua - va * ub], u, rtol=1e-12)


# --------------------------------------------------------------------------- grid profiles

@pytest.mark.parametrize('cfg, steps, want', [
    (GridProfileConfig(kind='constant', vg=111.0), [0, 5, 999], [111.0, 111.0, 111.0]),
    (GridProfileConfig(kind='step', vg=108.0, vg2=112.0, at_step=10), [9, 10, 50],
     [108.0, 112.0, 112.0]),
    (GridProfileConfig(kind='ramp', vg=106.0, vg2=114.0, at_step=0, end_step=8), [0, 4, 8, 20],
     [106.0, 110.0, 114.0, 114.0]),
    (GridProfileConfig(kind='bang_bang', period=3), [0, 2, 3, 5, 6], [114.4, 114.4, 105.6, 105.6,
                                                                      114.4]),
    (GridProfileConfig(kind='constant', vg=110.0, hold=((4, 114.4),)), [3, 4, 5],
     [110.0, 114.4, 110.0]),
])
def test_grid_profiles(cfg, steps, want):
    g = GridProfile(cfg, P.vg_min, P.vg_max, TS)
    assert [g(k) for k in steps] == pytest.approx(want)


def test_sine_profile():
    g = GridProfile(GridProfileConfig(kind='sine', vg=110.0, amplitude=3.0, frequency=5.0),
                    P.vg_min, P.vg_max, TS)
    assert g(50) == pytest.approx(110.0 + 3.0 * math.sin(2 * math.pi * 5.0 * 0.05))


def test_random_walk_is_seeded_and_bounded():
    cfg = GridProfileConfig(kind='random_walk', vg=110.0, sigma=2.0, seed=3)
    a = GridProfile(cfg, P.vg_min, P.vg_max, TS)
    b = GridProfile(cfg, P.vg_min, P.vg_max, TS)
    va = np.array([a(k) for k in range(5000)])
    assert np.array_equal(va, [b(k) for k in range(5000)])
    assert va.min() >= P.vg_min and va.max() <= P.vg_max
    assert va.std() > 1.0                       # it moves
    a.reset()
    assert a(0) == va[0] and a(1) == va[1]


@pytest.mark.parametrize('cfg, needle', [
    (GridProfileConfig(kind='triangle'), 'unknown'),
    (GridProfileConfig(vg=float('nan')), 'finite'),
    (GridProfileConfig(vg=-3.0), 'positive'),
    (GridProfileConfig(kind='ramp', at_step=5, end_step=5), 'end_step'),
    (GridProfileConfig(kind='bang_bang', period=0), 'period'),
    (GridProfileConfig(hold=((3, -1.0),)), 'hold'),
])
def test_grid_profile_validation(cfg, needle):
    errs = validate_profile(cfg, P.vg_min, P.vg_max)
    assert errs and needle in ' '.join(errs)
    with pytest.raises(ValueError, match=needle):
        GridProfile(cfg, P.vg_min, P.vg_max, TS)


@pytest.mark.parametrize('text, want', [
    ('', ()), ('12:114.4', ((12, 114.4),)), ('1:105.6, 3:114.4', ((1, 105.6), (3, 114.4))),
])
def test_parse_hold(text, want):
    assert parse_hold(text) == want


@pytest.mark.parametrize('text', ['12', 'a:1', '1:x', '1;2'])
def test_parse_hold_rejects(text):
    with pytest.raises(ValueError, match='step:V_G'):
        parse_hold(text)


# --------------------------------------------------------------------------- simulator

def test_simulator_truth_and_state():
    sim = Simulator(P, TS, (0.0, 0.0), GridProfileConfig(kind='constant', vg=110.0))
    law = ControlLaw(P, K)
    m = sim.measurement()
    assert (m.step, m.p, m.q, m.vg) == (0, 0.0, 0.0, 110.0)
    u = law(m.p, m.q, 0.0, 0.0, m.vg ** 2)
    t = sim.apply(*u)
    assert t.u_mag == pytest.approx(110.0) and not t.violation and sim.step == 1
    # an out-of-limit command is flagged and counted
    t = sim.apply(200.0 * 110.0, 0.0)
    assert t.violation and t.violation_count == 1 and t.u_mag == pytest.approx(200.0)
    sim.restart(9)
    assert (sim.step, sim.p, sim.q, sim.violation_count, sim.run_id) == (0, 0.0, 0.0, 0, 9)


def test_simulator_grid_angle():
    sim = Simulator(P, TS, (0.0, 0.0), GridProfileConfig(kind='constant', vg=110.0))
    for _ in range(3):
        sim.apply(110.0 ** 2, 0.0)
    m = sim.measurement()
    assert m.theta == pytest.approx(314.0 * 3e-3)
    assert math.hypot(m.v_alpha, m.v_beta) == pytest.approx(110.0)


# --------------------------------------------------------------------------- controller

def _order(p, q, start, *, run_id=1, cid='c-1', admitted=True, gain=K, ts=TS, params=P):
    return SetpointOrder(p, q, start, run_id, cid, admitted, tuple(np.ravel(gain)), ts, params)


def test_check_gain():
    assert check_gain(P, K, TS) is None
    reason = check_gain(P, -K, TS)
    assert 'spectral radius' in reason and 'does not stabilise' in reason
    with pytest.raises(ValueError, match='spectral radius'):
        Controller(P, -K, TS)


def test_controller_switches_at_start_step_after_reverification():
    c = Controller(P, K, TS)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    assert c.offer(_order(500.0, 0.0, 3)) is None
    for step in (1, 2):
        *_, acks = c.on_measurement(step, 1, 0.0, 0.0, 110.0)
        assert acks == [] and c.active[:2] == (0.0, 0.0)
    u_p, u_q, acks = c.on_measurement(3, 1, 0.0, 0.0, 110.0)
    assert len(acks) == 1 and acks[0].accepted and acks[0].applied_step == 3
    assert acks[0].certificate.admitted
    assert c.active == (500.0, 0.0, 'c-1')
    np.testing.assert_allclose((u_p, u_q), control_input(P, (0, 0), (500, 0), 110.0 ** 2, K))


@pytest.mark.parametrize('order, needle', [
    (_order(500.0, 0.0, 1, cid=''), 'no certificate id'),
    (_order(500.0, 0.0, 1, admitted=False), 'does not admit'),
    (_order(500.0, 0.0, 1, gain=K * 0.5), 'gain'),
    (_order(500.0, 0.0, 1, ts=1e-4), 'period'),
    (_order(500.0, 0.0, 1, params=PlantParams(u_max=130.0)), 'plant parameters'),
    (_order(900.0, 100.0, 1), 'does not hold'),                              # not admissible
])
def test_controller_refuses_bad_orders(order, needle):
    c = Controller(P, K, TS)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.offer(order)
    *_, acks = c.on_measurement(1, 1, 0.0, 0.0, 110.0)
    assert len(acks) == 1 and not acks[0].accepted
    assert needle in acks[0].reason
    assert c.active[:2] == (0.0, 0.0)


def test_controller_late_order_is_reverified_from_actual_state():
    c = Controller(P, K, TS)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.offer(_order(500.0, 0.0, 1))
    *_, acks = c.on_measurement(5, 1, 0.0, 0.0, 110.0)
    assert acks[0].accepted and 'late' in acks[0].reason and acks[0].applied_step == 5


def test_controller_restart_drops_pending_and_holds():
    c = Controller(P, K, TS)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    c.offer(_order(500.0, 0.0, 1))
    c.on_measurement(1, 1, 0.0, 0.0, 110.0)
    c.offer(_order(600.0, 0.0, 9))
    *_, acks = c.on_measurement(0, 2, 0.0, 0.0, 110.0)     # simulator restarted: run 2
    assert [a.accepted for a in acks] == [False] and 'restarted' in acks[0].reason
    assert c.active == (0.0, 0.0, '') and c.pending == []
    refused = c.offer(_order(500.0, 0.0, 3, run_id=1))
    assert refused is not None and 'run 1' in refused.reason


def test_controller_gain_change_validated():
    c = Controller(P, K, TS, gain_lead_steps=3)
    with pytest.raises(ValueError, match='spectral radius'):
        c.schedule_gain(-K)
    c.on_measurement(0, 1, 0.0, 0.0, 110.0)
    assert c.schedule_gain(K * 0.5).switch_step == 3
    for step in (1, 2):
        assert c.on_measurement(step, 1, 0.0, 0.0, 110.0)[2] == []
        np.testing.assert_allclose(c.gain, K)           # not before its switch step
    (ack,) = c.on_measurement(3, 1, 0.0, 0.0, 110.0)[2]
    assert ack.accepted and ack.applied_step == 3
    np.testing.assert_allclose(c.gain, K * 0.5)


# --------------------------------------------------------------------------- admission

def _admission(**kw):
    return Admission(AdmissionConfig(params=P, gain=tuple(K.ravel()), ts=TS, **kw), 'test')


@pytest.mark.parametrize('p, q, mode, needle', [
    (float('nan'), 0.0, '', 'finite'),
    (float('inf'), 0.0, '', 'finite'),
    (0.0, float('-inf'), '', 'finite'),
    (1e12, 0.0, '', 'outside the range'),
    (500.0, 0.0, 'bogus', 'unknown'),
])
def test_admission_refuses_bad_requests(p, q, mode, needle):
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, now_s=0.0)
    out = a.request(p, q, mode, now_s=0.0)
    assert out.refused and needle in out.error and out.certificate is None


def test_admission_refuses_without_fresh_in_bounds_measurement():
    a = _admission(max_age_s=0.5)
    assert 'no measurement' in a.request(500.0, 0.0, now_s=0.0).error
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, now_s=0.0)
    assert 'old' in a.request(500.0, 0.0, now_s=0.6).error
    a.on_measurement(1, 1, 0.0, 0.0, 120.0, now_s=1.0)
    assert 'outside the certified bounds' in a.request(500.0, 0.0, now_s=1.0).error


def test_admission_certifies_from_the_exact_state_at_the_switch():
    """The predicted x0 equals the simulated state at start_step, whatever V_G does."""
    a = _admission(lead_steps=7)
    sim = Simulator(P, TS, (0.0, 0.0), GridProfileConfig(kind='random_walk', sigma=1.0, seed=5))
    ctrl = Controller(P, K, TS)
    a.on_measurement(0, 1, 0.0, 0.0, sim.vg, 0.0)
    out = a.request(500.0, 0.0, now_s=0.0)
    assert out.admitted and out.scheduled and out.start_step == 7
    ctrl.on_measurement(0, 1, sim.p, sim.q, sim.vg)
    ctrl.offer(_order(500.0, 0.0, out.start_step, cid=out.certificate_id))
    # run the loop to step 3, then ask for a second setpoint scheduled after the first
    states = {}
    for k in range(40):
        m = sim.measurement()
        states[k] = (m.p, m.q)
        u_p, u_q, acks = ctrl.on_measurement(m.step, 1, m.p, m.q, m.vg)
        if k == 3:
            a.on_measurement(m.step, 1, m.p, m.q, m.vg, 0.0)
            out2 = a.request(520.0, -10.0, now_s=0.0)
            assert out2.start_step == 10
            ctrl.offer(_order(520.0, -10.0, out2.start_step, cid=out2.certificate_id))
        sim.apply(u_p, u_q)
    np.testing.assert_allclose(out.certificate.x0, states[7], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(out2.certificate.x0, states[10], rtol=1e-9, atol=1e-6)
    assert ctrl.active[:2] == (520.0, -10.0)


def test_admission_rejection_gives_admitted_suggestion_on_the_segment():
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = a.request(500.0, 50.0, now_s=0.0)
    assert not out.refused and not out.admitted and not out.scheduled
    assert out.certificate.witness is not None
    assert 'itself is inadmissible' not in out.error        # a transient-only rejection
    sp, sq = out.suggestion
    # on the segment from the setpoint in force (origin) toward the request
    assert sq == pytest.approx(sp * 50.0 / 500.0, rel=1e-9, abs=1e-9)
    assert 0.0 <= sp < 500.0
    c = certify(P, (sp, sq), out.certificate.x0, K, ts=TS)
    m = a.cfg.suggestion_margin
    assert c.admitted and min(c.margin_lower, c.margin_upper) >= m - 1e-9
    # and slightly further loses that margin (furthest, to the refinement's resolution)
    t = sp / 500.0 + 2.0 / 32 / 1024 + 1e-3
    c = certify(P, (500.0 * t, 50.0 * t), out.certificate.x0, K, ts=TS)
    assert min(c.margin_lower, c.margin_upper) < m


def test_admission_non_sound_modes_are_never_applied():
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = a.request(3000.0, -611.0, 'steady', now_s=0.0)
    assert out.admitted and not out.scheduled and 'not a proof' in out.error
    assert a.schedule.entries == []


def test_admission_dry_run_does_not_schedule():
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = a.request(500.0, 0.0, dry_run=True, now_s=0.0)
    assert out.admitted and not out.scheduled and a.schedule.entries == []


def test_admission_forgets_refused_and_restarted():
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = a.request(500.0, 0.0, now_s=0.0)
    assert a.ref_at(out.start_step) == (500.0, 0.0)
    a.on_refused(out.certificate_id)
    assert a.ref_at(out.start_step) == (0.0, 0.0)
    a.request(500.0, 0.0, now_s=0.0)
    a.on_measurement(0, 2, 0.0, 0.0, 110.0, 0.0)          # new run
    assert a.schedule.entries == []


def test_prediction_uses_the_sampled_closed_loop():
    a = _admission()
    a.on_measurement(0, 1, 100.0, -20.0, 110.0, 0.0)
    m = closed_loop_matrix(P, K, TS)
    np.testing.assert_allclose(a.predict(5), np.linalg.matrix_power(m, 5) @ [100.0, -20.0])


def test_docs_parameter_tables_match_the_node_specs():
    """docs/nodes.md lists every parameter of every node as the specs declare it."""
    from pathlib import Path

    from inv_admission.admission_node import SPECS as ADMISSION
    from inv_controller.controller_node import SPECS as CONTROLLER
    from inv_ros.rosparam import describe
    from inv_sim.sim_node import SPECS as SIM
    doc = (Path(__file__).resolve().parents[2] / 'docs' / 'nodes.md').read_text()
    for specs in (SIM, CONTROLLER, ADMISSION):
        for row in describe(specs).splitlines()[2:]:
            assert row in doc, f'docs/nodes.md is out of date: missing {row}'


def test_admission_takes_a_new_run_seen_a_few_steps_in_but_not_far_in():
    # the node keeps only the newest measurements: a loaded admission may first see a
    # restarted run at step 5; a measurement of another run far in is not a restart
    from inv_admission.admission import NEW_RUN_STEPS
    a = _admission()
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    a.request(500.0, 0.0, now_s=0.0)
    assert a.schedule.entries
    assert not a.on_measurement(NEW_RUN_STEPS, 2, 0.0, 0.0, 110.0, 0.0)
    assert a.latest.run_id == 1 and a.schedule.entries
    assert a.on_measurement(5, 2, 0.0, 0.0, 110.0, 0.0)
    assert a.latest.run_id == 2 and a.latest.step == 5 and a.schedule.entries == []

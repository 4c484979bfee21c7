"""The audit re-certifies plans like single setpoints: from the recorded measurement of the
step a plan actually started (late here: the controller received it after its start step)
and at every switch, with the switches placed by the controller's rule. The run is made by
the controller core and the simulator core (exact ZOH) in lockstep; the audit's verdict is
compared with an independent expectation (the premise is checked with plan_certificate)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from inv_bag.audit import audit
from inv_bag.reproof import plan_schedule
from inv_bag.bagdata import RunData
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_certificate.plan import plan_certificate, plan_transition
from inv_control import Controller, SetpointOrder
from inv_sim.grid import GridProfileConfig
from inv_sim.simulator import Simulator

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
RUN = 5
START = 20            # the plan's certificate start step
LATE = 4              # the controller gets it LATE steps after that
TARGET = (2050.0, -500.0)   # a plan of ~20 segments (the tests pick switches 3 and 5)
CID = 'plan-A'


@pytest.fixture(scope='module')
def tight_plan():
    tight = dataclasses.replace(P, u_min=P.u_min + 0.02, u_max=P.u_max - 0.02)
    pl = plan_transition(tight, TARGET, (0.0, 0.0), K, ts=DEFAULT_TS, suggest=False)
    assert pl.status == 'planned'
    return pl


@pytest.fixture(scope='module')
def recorded(tight_plan):
    return _record(tight_plan)


def _record(pl, disturb=None):
    """A lockstep run of the controller core and the simulator core; ``disturb(k, sim)`` may
    move the plant's state before the measurement of step k (a disturbance)."""
    ctl = Controller(P, K, DEFAULT_TS)
    sim = Simulator(P, DEFAULT_TS, (0.0, 0.0),
                    GridProfileConfig(kind='random_walk', vg=110.0, sigma=0.2, seed=2), run_id=RUN)
    order = SetpointOrder(TARGET[0], TARGET[1], START, RUN, CID, True, tuple(np.ravel(K)),
                          DEFAULT_TS, P, segments=tuple(pl.segments))
    meas = {k: [] for k in ('step', 'run_id', 'p', 'q', 'vg', 'log_ns')}
    cmd = {k: [] for k in ('step', 'run_id', 'u_p', 'u_q', 'u_mag', 'p_ref', 'q_ref', 'cert',
                           'log_ns')}
    truth = {k: [] for k in ('step', 'run_id', 'vg', 'u_mag', 'u_min', 'u_max', 'violation',
                             'cert', 'log_ns')}
    acks = []
    for k in range(START + LATE + 120):
        if k == START + LATE:
            assert ctl.offer(order) is None
        if disturb is not None:
            disturb(k, sim)
        md = sim.measurement()
        for key, v in zip(meas, (k, RUN, md.p, md.q, md.vg, k)):
            meas[key].append(v)
        up, uq, a = ctl.on_measurement(k, RUN, md.p, md.q, md.vg)
        acks += a
        p_ref, q_ref, cid = ctl.active
        for key, v in zip(cmd, (k, RUN, up, uq, math.hypot(up, uq) / md.vg, p_ref, q_ref, cid,
                                k)):
            cmd[key].append(v)
        t = sim.apply(up, uq)
        for key, v in zip(truth, (k, RUN, t.vg, t.u_mag, P.u_min, P.u_max, t.violation, cid,
                                  k)):
            truth[key].append(v)
    run = RunData()
    for name, cols in (('meas', meas), ('cmd', cmd), ('truth', truth)):
        setattr(run, name, {key: np.array(v, dtype=(
            object if key == 'cert' else np.int64 if key in ('step', 'run_id', 'log_ns')
            else bool if key == 'violation' else float)) for key, v in cols.items()})
    run.acks = [{'id': a.order.certificate_id, 'accepted': a.accepted, 'step': a.applied_step,
                 'run_id': RUN, 'reason': a.reason, 'p': a.order.p_ref, 'q': a.order.q_ref,
                 'certificate': a.certificate, 'plan_phase': a.phase} for a in acks]
    run.setpoints = [{'cert_id': CID, 'run_id': RUN, 'segments': tuple(pl.segments),
                      'certificate': pl.certificate}]
    run.decisions = [{'scheduled': True, 'certificate': pl.certificate, 'cert_id': CID,
                      'start_step': START, 'segments': tuple(pl.segments),
                      'plan_status': 'planned'}]
    return run, pl


def test_the_recorded_plan_started_late_and_completed(recorded):
    run, pl = recorded
    phases = [(a['plan_phase'], a['accepted'], a['step']) for a in run.acks]
    assert phases == [('started', True, START + LATE),
                      ('completed', True, START + LATE + pl.segments[-1][0])], phases


def test_a_plan_started_late_audits_clean_when_the_recorded_state_verifies_it(recorded):
    run, pl = recorded
    i = int(np.flatnonzero(run.meas['step'] == START + LATE)[0])
    x = (run.meas['p'][i], run.meas['q'][i])
    assert plan_certificate(P, pl.segments, x, K, DEFAULT_TS).verified      # the premise
    rep = audit(run, params=P, gain=K)
    text = str(rep)
    assert rep.ok, text
    assert f'started late at step {START + LATE}' in text
    chk = rep.checks['plans re-certified from the recorded state at their start and every switch']
    assert chk.checked == len(pl.segments) and chk.ok


def _refusing_offset(segments, x):
    """A state offset (W, var) from which ``segments`` does not verify (the premise)."""
    for dx in ((400.0, -300.0), (-400.0, 300.0), (1000.0, 0.0), (0.0, -1000.0), (0.0, 1000.0),
               (-1000.0, 0.0), (2500.0, -2500.0)):
        if not plan_certificate(P, segments, (x[0] + dx[0], x[1] + dx[1]), K,
                                DEFAULT_TS).verified:
            return dx
    raise AssertionError('no refusing offset found')


def _audit_with_state_moved(run, meas, step, segments):
    """The audit of ``run`` with ``meas`` (a copy of its measurements) in which the state
    recorded at ``step`` is moved to where ``segments`` do not verify."""
    i = int(np.flatnonzero(meas['step'] == step)[0])
    dx = _refusing_offset(segments, (meas['p'][i], meas['q'][i]))
    meas['p'][i] += dx[0]
    meas['q'][i] += dx[1]
    saved = run.meas
    run.meas = meas
    try:
        return audit(run, params=P, gain=K)
    finally:
        run.meas = saved


def test_a_tampered_state_at_a_switch_fails_the_plan_audit(recorded):
    run, pl = recorded
    run = dataclasses.replace(run) if dataclasses.is_dataclass(run) else run
    meas = {k: v.copy() for k, v in run.meas.items()}
    j = 5
    k = START + LATE + pl.segments[j][0]
    rest = tuple((s - pl.segments[j][0], v) for s, v in pl.segments[j:])
    rep = _audit_with_state_moved(run, meas, k, rest)
    chk = rep.checks['plans re-certified from the recorded state at their start and every switch']
    assert not rep.ok and not chk.ok
    assert f'segment {j} at step {k}: the remaining plan does not verify' in chk.failures[0]


def test_a_tampered_start_state_fails_the_late_start(recorded):
    run, pl = recorded
    meas = {k: v.copy() for k, v in run.meas.items()}
    rep = _audit_with_state_moved(run, meas, START + LATE, pl.segments)
    chk = rep.checks['applied setpoints took effect at their start_step']
    assert not chk.ok
    assert f'{CID}: plan planned for step {START}, started at step {START + LATE}' in \
        chk.failures[0]


def test_plan_schedule_follows_the_controller_rule():
    segs = ((0, (1, 1)), (2, (2, 2)), (3, (3, 3)), (6, (4, 4)))
    seen = [10, 11, 13, 14, 15, 16, 17, 18, 19, 20]        # step 12 never computed
    # segment 1 due at 12 -> 13 (late by 1); segment 2 due at 14; segment 3 due at 17
    assert plan_schedule(10, segs, seen) == [(0, 10), (1, 13), (2, 14), (3, 17)]
    assert plan_schedule(10, segs, seen, end=14) == [(0, 10), (1, 13)]


def test_a_plan_stopped_into_the_controllers_fallback_audits_clean(tight_plan):
    """A disturbance at a switch: the controller refuses the rest of the plan, the reference
    in force is not certified from the disturbed state, its proved fallback runs. The
    fallback is on no topic but the commands: the audit re-derives it from the recorded
    state (fallback_plan, the controller's rule) and the commands match the law under it."""
    pl = tight_plan
    j = 3
    at = START + LATE + pl.segments[j][0]
    for dx in ((3000.0, 3000.0), (-3000.0, -3000.0), (5000.0, 0.0), (0.0, 5000.0),
               (-6000.0, 2000.0)):
        def disturb(k, sim, dx=dx):
            if k == at:
                sim.p += dx[0]
                sim.q += dx[1]
        run, _ = _record(pl, disturb)
        stops = [a for a in run.acks if a['plan_phase'] == 'stopped']
        if stops and 'fallback plan of' in stops[0]['reason']:
            break
    else:
        pytest.fail('no disturbance led to the fallback (the premise of this test)')
    assert stops[0]['step'] == at
    cmds = set(run.cmd['cert'][run.cmd['step'] >= at])
    assert f'{CID}/fallback' in cmds                 # the fallback's references were served
    rep = audit(run, params=P, gain=K)
    assert rep.checks['commands match the control law'].ok, str(rep)
    assert rep.ok, str(rep)

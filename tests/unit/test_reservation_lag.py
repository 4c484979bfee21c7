"""A fleet switch mapped from a host time, with a simulator that lags real time: the
admission refuses the reservation or its commit as too late when the simulator could reach
the switch step before the setpoint reaches the controller (the lag, a backlog the
simulator takes as fast as its commands come, exceeds the lead), so no inverter switches at
a step other than the one its certificate proved. Host times and steps are explicit here;
the bound is checked against an independent count of the steps the plant can take."""

from __future__ import annotations

import math

import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_admission.reservation import COMMIT, MIN_LEAD_STEPS, PREPARE, Reservations
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

TS = 1e-3
T0 = 1_000_000.0          # host time of the latest measurement (step 100), s
STEP = 100


def _res():
    c = Admission(AdmissionConfig(params=PlantParams(), gain=tuple(DEFAULT_GAIN), ts=TS,
                                  max_age_s=3600.0))
    c.on_measurement(STEP, 7, 0.0, 0.0, 110.0, T0)
    return c, Reservations(c)


def _prepare(res, now, lead_s, deadline_s=0.01):
    return res.handle(PREPARE, 't1', 500.0, -100.0, 'sampled', now + lead_s, now + deadline_s,
                      0, now)


def _reachable(now, lag_s):
    """The furthest step the plant may have taken by ``now`` (independent count): one per
    period since the measurement's stamp, plus the lag's backlog taken at once."""
    return STEP + int(math.ceil(round((now - T0 + lag_s) / TS, 6)))


@pytest.mark.parametrize('lag_s, lead_s, ok', [
    (0.0, 0.050, True),           # no lag: the lead is enough
    (0.020, 0.050, True),         # lag below the lead
    (0.060, 0.050, False),        # lag beyond the lead: too late
    (0.0499, 0.050, False),       # within MIN_LEAD_STEPS of the lead: too late
    (0.0470, 0.050, True),        # just outside them
    (0.030, 0.020, False),
])
def test_prepare_is_too_late_when_the_lag_exceeds_the_lead(lag_s, lead_s, ok):
    _c, res = _res()
    now = T0 + 0.001
    res.report_sim_lag(lag_s, now)
    r = _prepare(res, now, lead_s)
    assert r.ok == ok, r.reason
    if ok:
        assert _reachable(now, lag_s) + MIN_LEAD_STEPS <= r.switch_step
    else:
        assert r.reason.startswith('too late: the simulator may be at step '), r.reason
        assert f'lags real time by {lag_s:.3f} s' in r.reason, r.reason
        assert res.held is None


def test_a_commit_is_refused_when_the_simulator_started_lagging_after_prepare():
    c, res = _res()
    now = T0 + 0.001
    res.report_sim_lag(0.0, now)
    r = _prepare(res, now, 0.050)
    assert r.ok, r.reason
    switch = r.switch_step
    # the plant falls 60 ms behind before the COMMIT: it will take that backlog at once
    res.report_sim_lag(0.060, now + 0.002)
    r = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, now + 0.003)
    assert not r.ok and r.reason.startswith('too late'), r.reason
    assert res.held.state == 'aborted' and not c.schedule.entries
    assert _reachable(now + 0.003, 0.060) + MIN_LEAD_STEPS > switch     # it could pass it


def test_without_a_lag_the_same_commit_is_scheduled_at_the_mapped_step():
    c, res = _res()
    now = T0 + 0.001
    res.report_sim_lag(0.0, now)
    r = _prepare(res, now, 0.050)
    r2 = res.handle(COMMIT, 't1', 0, 0, '', 0, 0, 0, now + 0.003)
    assert r2.ok and r2.schedule, r2.reason
    assert c.schedule.entries[-1][0] == r.switch_step


def test_a_stale_lag_report_no_longer_counts_but_the_measurements_age_does():
    _c, res = _res()
    res.report_sim_lag(0.060, T0 - 10.0)         # reported 10 s ago: not current
    now = T0 + 0.001
    assert _prepare(res, now, 0.050).ok
    # the latest measurement is 45 ms old: the plant may be 45 steps on (a step per period),
    # and a switch 0.5 ms ahead leaves less than MIN_LEAD_STEPS for the setpoint
    _c, res = _res()
    r = _prepare(res, T0 + 0.045, 0.0005, deadline_s=0.0002)
    assert not r.ok and r.reason.startswith('too late: the simulator may be at step 145'), \
        r.reason
    assert 'is 0.045 s old' in r.reason, r.reason


def test_a_lockstep_switch_step_is_not_subject_to_the_lag():
    _c, res = _res()
    res.report_sim_lag(5.0, T0)                  # the barrier holds the simulators
    r = res.handle(PREPARE, 't1', 500.0, -100.0, 'sampled', 0.0, T0 + 0.01, STEP + 10, T0)
    assert r.ok and r.switch_step == STEP + 10, r.reason

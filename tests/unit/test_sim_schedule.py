"""The simulator's real-time schedule (inv_sim.schedule): due times, the three kinds of
step, catching up after a stall and dropping a backlog beyond max_lag. A synthetic clock
(ns); no ROS, no sleeping."""

from __future__ import annotations

import pytest

from inv_sim.schedule import LATE, NOT_DUE, ON_TIME, WAIT, WAITED, RealtimeSchedule

TS = 1_000_000           # 1 ms


def _sched(max_lag=100 * TS, timing='wait'):
    s = RealtimeSchedule(TS, max_lag, timing)
    s.start(0)
    return s


def test_a_tick_with_the_steps_own_command_is_on_time_and_the_next_step_one_period_on():
    s = _sched()
    assert s.decide(0, own_command=True, measured_ns=-TS, from_command=False) == ON_TIME
    assert s.stepped(0) == 0
    assert s.next_ns == TS
    # not due before half a period ahead of its time, due from then on
    assert s.decide(TS // 2 - 1, own_command=True, measured_ns=0, from_command=False) == NOT_DUE
    assert s.decide(TS // 2, own_command=True, measured_ns=0, from_command=False) == ON_TIME
    assert s.counts == {ON_TIME: 2, WAITED: 0, LATE: 0, 'missed_periods': 0}


def test_an_early_tick_waits_for_the_command_and_the_step_is_taken_on_its_arrival():
    s = _sched()
    s.decide(0, own_command=True, measured_ns=-TS, from_command=False)
    s.stepped(600_000)                 # this step was taken 0.6 ms late: measurement at 0.6
    # the timer keeps its phase: the next tick at 1.0 ms finds no command yet and the
    # controller has had only 0.4 ms: wait, nothing counted
    assert s.decide(TS, own_command=False, measured_ns=600_000, from_command=False) == WAIT
    assert s.counts[LATE] == 0 and s.counts[WAITED] == 0
    # its command arrives at 1.1 ms: the step is taken then, with its own command
    assert s.decide(1_100_000, own_command=True, measured_ns=600_000, from_command=True) == WAITED
    assert s.counts[WAITED] == 1


def test_timing_hold_no_command_within_a_full_period_of_the_measurement_is_late():
    s = _sched(timing='hold')
    s.decide(0, own_command=True, measured_ns=-TS, from_command=False)
    s.stepped(0)
    assert s.decide(TS, own_command=False, measured_ns=10, from_command=False) == WAIT
    # a full period after the measurement went out, still not its own command: late
    assert s.decide(TS + 10, own_command=False, measured_ns=10, from_command=False) == LATE
    assert s.counts[LATE] == 1


def test_after_a_stall_the_steps_behind_are_due_at_once_and_taken_with_their_own_commands():
    s = _sched()
    s.decide(0, own_command=True, measured_ns=-TS, from_command=False)
    s.stepped(0)
    now = 40 * TS                      # a 40 ms stall of the process
    taken = 0
    assert s.decide(now, own_command=True, measured_ns=0, from_command=False) == ON_TIME
    assert s.stepped(now) == 0
    taken += 1
    while s.next_ns - TS // 2 <= now:  # each measurement answered 50 us later
        now += 50_000
        assert s.decide(now, own_command=True, measured_ns=now - 50_000,
                        from_command=True) == WAITED
        assert s.stepped(now) == 0
        taken += 1
    # every period of the stall was a step: none dropped, none late
    assert taken >= 40 and s.counts[LATE] == 0 and s.counts['missed_periods'] == 0
    assert s.reset_max_lag() >= 39 * TS
    assert s.reset_max_lag() == 0


def test_a_backlog_beyond_max_lag_is_dropped_and_counted_as_missed_periods():
    s = _sched(max_lag=10 * TS)
    s.decide(0, own_command=True, measured_ns=-TS, from_command=False)
    s.stepped(0)
    now = 25 * TS + 300_000            # 25 ms behind
    assert s.decide(now, own_command=True, measured_ns=0, from_command=False) == ON_TIME
    dropped = s.stepped(now)
    assert dropped == 24               # periods 2 .. 25 are gone
    assert s.counts['missed_periods'] == 24
    assert now < s.next_ns <= now + TS  # the schedule is back in step with the clock
    assert s.decide(now + 1, own_command=True, measured_ns=now, from_command=False) == NOT_DUE


def test_timing_wait_never_takes_a_step_without_its_own_command_and_reports_the_lag():
    s = _sched()
    s.decide(0, own_command=True, measured_ns=-TS, from_command=False)
    s.stepped(0)
    # a full period, then 50 periods after the measurement: still waiting, nothing counted
    for now in (TS, TS + 10, 51 * TS):
        assert s.decide(now, own_command=False, measured_ns=10, from_command=False) == WAIT
        assert s.lag_ns(now) == now - TS
    assert s.counts == {ON_TIME: 1, WAITED: 0, LATE: 0, 'missed_periods': 0}
    # the command comes: the step is taken with it (waited)
    assert s.decide(51 * TS, own_command=True, measured_ns=10, from_command=True) == WAITED
    assert s.reset_max_lag() == 50 * TS


def test_an_unknown_timing_policy_is_refused():
    with pytest.raises(ValueError, match='timing must be one of wait, hold'):
        RealtimeSchedule(TS, TS, 'late')


def test_hold_and_not_running():
    s = RealtimeSchedule(TS, TS)
    assert not s.running
    assert s.decide(0, own_command=True, measured_ns=0, from_command=False) == NOT_DUE
    s.start(5)
    s.hold(5)                          # nothing applied: the next step one period on
    assert s.next_ns == 5 + TS
    with pytest.raises(ValueError):
        RealtimeSchedule(0, 0)

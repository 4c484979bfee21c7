"""./run admit --fleet's report of a RequestFleet answer: each share's plan and exit codes."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')

from inv_bringup.admit_fleet import (EXIT_ADMITTED, EXIT_ERROR, EXIT_REJECTED,  # noqa: E402
                                     exit_code, format_fleet_response)
from inv_interfaces.msg import PlanSegment, Share  # noqa: E402
from inv_interfaces.srv import RequestFleet  # noqa: E402


def _answer(**kw):
    r = RequestFleet.Response()
    r.achievable = True
    r.reason = 'achievable with plans'
    r.alpha = 1.0                 # the whole request (as the dispatcher answers it)
    r.shares = [
        Share(name='inv1', p_ref=3000.0, q_ref=0.0, answered=True, admitted=True,
              plan_status='planned', plan_duration_steps=9,
              segments=[PlanSegment(start_step=0, p_ref=1500.0),
                        PlanSegment(start_step=9, p_ref=3000.0)]),
        Share(name='inv2', p_ref=2600.0, q_ref=0.0, answered=True, admitted=True,
              plan_status='direct')]
    for k, v in kw.items():
        setattr(r, k, v)
    return r


def test_each_share_lists_its_plan_status_and_duration():
    out = format_fleet_response(5600.0, 0.0, _answer(), dry_run=True)
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.strip().startswith('inv')}
    assert 'plan: planned, 9 steps, 2 segments' in lines['inv1']
    assert lines['inv2'].endswith('plan: direct')
    assert exit_code(_answer()) == EXIT_ADMITTED


def test_a_refused_commit_of_planned_shares_is_exit_1_and_says_why():
    r = _answer(achievable=False, reason='achievable with plans; nothing applied: inv1 need '
                'a plan, and a reservation holds one setpoint')
    out = format_fleet_response(5600.0, 0.0, r, dry_run=False)
    assert 'NOT APPLIED' in out and 'nothing applied' in out
    assert exit_code(r) == EXIT_REJECTED
    bad = RequestFleet.Response(refused=True, error='P_total and Q_total must be finite')
    assert exit_code(bad) == EXIT_ERROR and 'REFUSED' in format_fleet_response(
        float('nan'), 0.0, bad, dry_run=True)

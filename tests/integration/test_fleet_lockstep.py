"""The fleet in lockstep is independent of the machine's speed: a committed plan starts at
its switch step on every inverter however long the controllers' proofs ahead of time take
(they are wall-time work; lockstep steps are not wall time), and a committed request returns
only once every share has reached its controller."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
AT, SWITCH_STEPS = 100, 30


def test_a_committed_plan_starts_at_its_switch_step_when_proofs_ahead_are_slow(
        ros_context, monkeypatch):
    import inv_control.plan_runner as plan_runner
    from inv_bringup.fleet_suite import FleetSuite
    from inv_interfaces.msg import SetpointAck
    slow = plan_runner.compute_anchor

    def compute_anchor(model, tolerance, job):   # a loaded machine: each proof ahead takes 0.5 s
        time.sleep(0.5)
        return slow(model, tolerance, job)
    monkeypatch.setattr(plan_runner, 'compute_anchor', compute_anchor)
    with FleetSuite(FLEET, context=ros_context, switch_steps=SWITCH_STEPS) as fs:
        acks = {n: [] for n in fs.fleet.names}
        for n in fs.fleet.names:
            fs.operator.create_subscription(SetpointAck, f'/{n}/setpoint_ack', acks[n].append,
                                            RELIABLE)
        fs.run_to(AT)
        assert wait_until(lambda: fs.dispatcher.recovery['done'], timeout=30.0)
        r = fs.request(3500.0, 0.0, plan=True)    # the fleet demo's last commit
        assert r.applied, r.reason
        assert all(fs.landed().values()), fs.landed()     # request returned after landing
        starts = {s.name: int(s.certificate.start_step) for s in r.shares}
        assert any(s.plan_status == 'planned' for s in r.shares), \
            [(s.name, s.plan_status) for s in r.shares]
        cids = {s.name: s.certificate.id for s in r.shares}
        end = max(starts.values()) + max(s.plan_duration_steps for s in r.shares) + 20
        fs.run_to(end)
        assert wait_until(lambda: all(any(a.certificate_id == cids[n] and a.accepted
                                          for a in acks[n]) for n in cids), timeout=30.0), \
            {n: [(a.certificate_id, a.accepted, a.applied_step, a.reason) for a in acks[n]]
             for n in cids}
    applied = {n: min(a.applied_step for a in acks[n]
                      if a.certificate_id == cids[n] and a.accepted) for n in cids}
    assert applied == starts, f'applied at {applied}, switch steps {starts}'

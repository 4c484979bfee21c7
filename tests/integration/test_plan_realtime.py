"""A plan executed through the nodes in real time (in-process Suite, realtime simulator,
1 kHz, the controller's worker thread proving the plan ahead of time), recorded and
audited. Outcomes only, no durations: the plan starts (proved ahead of time or on the exact
path) and ends with a final ack: completed, or stopped safely when a late command (a loaded
host) moved the state off the plan; either way 0 violations in the truth and the audit
(which re-certifies the plan from the recorded state at its start and every switch) passes.
"""

from __future__ import annotations

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_bag.audit import audit  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_interfaces.msg import SetpointAck  # noqa: E402

LONG = (8000.0, -3000.0)           # one step rejected from the origin; a plan (8 segments with the planner)


def test_a_plan_in_real_time_completes_or_stops_safely_and_audits_clean(tmp_path):
    from inv_certificate.plan import warm_up
    from inv_core import PlantParams
    warm_up(PlantParams())
    bag = tmp_path / 'rt_plan.mcap'
    cfg = SuiteConfig(mode='realtime', executor='events', record=str(bag),
                      grid={'kind': 'constant', 'vg': 110.0})
    acks = []
    with Suite(cfg) as s:
        s.operator.create_subscription(SetpointAck, f'{s.namespace}/setpoint_ack', acks.append,
                                       QoSProfile(depth=1000,
                                                  reliability=ReliabilityPolicy.RELIABLE))
        assert wait_until(lambda: s.admission.core.latest is not None, 15.0)
        assert wait_until(lambda: s.sim.sim.step > 300, 60.0)      # running, in real time
        one = s.request(*LONG, plan=False, timeout=30.0)
        assert not one.admitted                        # the transient refuses one step
        r = s.request(*LONG, plan=True, timeout=30.0)
        assert r.admitted and r.plan_status == 'planned', r.error
        cid = r.certificate.id

        def phases():
            return [(a.plan_phase, a.accepted) for a in acks if a.certificate_id == cid]
        assert wait_until(lambda: len(phases()) >= 2, 60.0), phases()
        ctl = s.controller.core
        stats = dict(ctl.stats)
        assert s.sim.sim.violation_count == 0
    got = phases()
    print('plan outcome', got, stats)
    assert got[0] == ('started', True), [a.reason for a in acks]
    assert got[1] in (('completed', True), ('stopped', False)), got
    final = [a for a in acks if a.certificate_id == cid][1]
    if got[1] == ('stopped', False):
        # the only way a plan stops here: the measured state left the plan, re-verification
        # refused, and the stop rule held a certified reference
        assert 'does not verify from the measured state' in final.reason, final.reason
        assert 'certified from the measured state' in final.reason, final.reason
    assert stats['fast'] + stats['exact'] >= 2, stats
    rep = audit(load_run(bag))
    assert rep.ok, str(rep)
    assert 'plans re-certified from the recorded state at their start and every switch' in \
        str(rep)

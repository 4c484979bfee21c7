"""The plant alarm's trajectory check in the admission node (issue 22): the measured state
leaves the certified set.

The certificates are proved for L within +-10 % of nominal. After a setpoint is applied (its
``setpoint_ack``), the admission node watches every measurement against the states every
plant of that box can be in from the measurement at the switch (``inv_admission.tube``). The
identification is kept out of the way (``plant.alarm_window`` longer than the run), so only
the trajectory check can raise the alarm: on a plant 25 % below nominal L it does, ERROR on
``/diagnostics`` and the next request refused; on a plant inside the box it stays OK and the
next request is admitted. In-process suite, lockstep.
"""

from __future__ import annotations

import dataclasses

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402
from inv_core import PlantParams  # noqa: E402

P = PlantParams()
BOX = {'plant.uncertainty.l_lo': 0.9 * P.l, 'plant.uncertainty.l_hi': 1.1 * P.l}


def _suite(ros_context, true_l):
    cfg = SuiteConfig(true_params=dataclasses.replace(P, l=true_l), model=BOX,
                      admission={'plant.alarm_window': 20000})
    return Suite(cfg, context=ros_context)


def _plant_model_statuses(s):
    got = []
    s.operator.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda m: got.extend(st for st in m.status if st.name.endswith(': plant model')), 100)
    return got


@pytest.mark.parametrize('true_l, leaves', [(0.75 * P.l, True), (0.95 * P.l, False)])
def test_the_admission_node_watches_the_trajectory(ros_context, true_l, leaves):
    with _suite(ros_context, true_l) as s:
        statuses = _plant_model_statuses(s)
        s.run_to(50)
        r = s.request(1400.0, -200.0)
        assert r.admitted and r.scheduled, r.error or r.certificate.reason
        s.run_to(600)
        alarm = s.admission.alarm
        assert wait_until(lambda: alarm.status().values.get('trajectory_check', '')
                          .startswith('from step'), timeout=30.0), alarm.status().values
        if leaves:
            assert wait_until(lambda: alarm.status().refuse, timeout=30.0), \
                alarm.status().message
            st = alarm.status()
            assert 'left the certified set' in st.message, st.message
            assert st.identification is None, 'the identification raised it, not the tube'
            assert wait_until(lambda: any(d.level == d.ERROR and 'left the certified set'
                                          in d.message for d in list(statuses)),
                              timeout=30.0), [d.message for d in list(statuses)]
            r2 = s.request(1000.0, -150.0)
            assert r2.refused and 'plant alarm' in r2.error and 'certified set' in r2.error, \
                r2.error
        else:
            st = alarm.status()
            assert st.level == 0 and not st.refuse, st.message
            assert float(st.values['trajectory_excess']) <= 0.0, st.values
            r2 = s.request(1000.0, -150.0)
            assert r2.admitted and r2.scheduled, r2.error or r2.certificate.reason
            s.run_to(1200)                 # the second setpoint's tube, after its ack
            assert wait_until(lambda: alarm.status().values['trajectory_check'] != st.values[
                'trajectory_check'], timeout=30.0), alarm.status().values
            st2 = alarm.status()
            assert st2.level == 0 and float(st2.values['trajectory_excess']) <= 0.0, \
                st2.values

"""Two suites side by side on one ROS domain, each in its own namespace (issue 9, item 5),
and the pairing token the launcher gives each suite's controller and admission node."""

from __future__ import annotations

import pytest

rclpy = pytest.importorskip('rclpy')

from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402

K = (0.08, 0.06, -0.02, 0.16)

def _cfg(seed):
    return SuiteConfig(gain=K, stop_at_step=0, max_measurement_age=3600.0,
                       grid={'kind': 'random_walk', 'sigma': 0.5, 'seed': seed})


def test_two_namespaced_suites_run_side_by_side(ros_context):
    a = Suite(_cfg(1), context=ros_context, namespace='/inv_a')
    try:
        b = Suite(_cfg(2), context=ros_context, namespace='/inv_b')
        try:
            # /diagnostics is shared by ROS convention (the grid-envelope state, each status
            # named by its node); everything else is the suite's own
            own_a = set(a.topics) - {'/diagnostics'}
            assert own_a.isdisjoint(b.topics)
            assert all(t.startswith('/inv_a/') for t in own_a)
            a.run_to(30)
            b.run_to(60)
            ra = a.request(500.0, 0.0)
            rb = b.request(400.0, 0.0)
            assert ra.scheduled and rb.scheduled, (ra.error, rb.error)
            a.run_to(30 + a.cfg.lead_steps + 5)
            b.run_to(60 + b.cfg.lead_steps + 5)
            # each controller took its own suite's setpoint, from its own measurements
            assert tuple(a.controller.core.active[:2]) == pytest.approx((500.0, 0.0))
            assert tuple(b.controller.core.active[:2]) == pytest.approx((400.0, 0.0))
            assert a.sim.sim.step == 30 + a.cfg.lead_steps + 6
            assert b.sim.sim.step == 60 + b.cfg.lead_steps + 6
            pa, pb = a.published(), b.published()
            assert set(pa) == set(a.topics) and set(pb) == set(b.topics)
            # one measurement per step, each suite its own count
            assert pa['/inv_a/measurement'] != pb['/inv_b/measurement']
        finally:
            b.close()
    finally:
        a.close()


def test_each_suite_pairs_its_controller_and_admission_node(ros_context):
    with Suite(_cfg(3), context=ros_context) as s:
        tc = s.controller.get_parameter('pairing_token').value
        ta = s.admission.get_parameter('pairing_token').value
        assert tc == ta == s.pairing_token and len(tc) >= 16
    with Suite(_cfg(3), context=ros_context) as s2:
        assert s2.pairing_token != tc
    with Suite(_cfg(3), context=ros_context, pairing_token='pair-fixed') as s3:
        assert s3.controller.get_parameter('pairing_token').value == 'pair-fixed'


def test_a_bad_namespace_is_refused(ros_context):
    for bad in ('/', '/9x', '/a b', '/a//b'):
        with pytest.raises(ValueError, match='not a ROS namespace'):
            Suite(_cfg(1), context=ros_context, namespace=bad)

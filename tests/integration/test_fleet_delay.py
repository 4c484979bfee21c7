"""A fleet whose inverters run one period of computation delay (the fleet file's ``model:
{control.delay: 1}`` and ``envelope: {rate: ...}``), in lockstep: every simulator applies
the delay, every controller, admission and the dispatcher prove it under the envelope; a
dry run is confirmed by every admission with its delayed certificate; a committed total
switches at the common step with each admission's delayed certificate, and every
inverter's truth has 0 violations afterwards (expected to fail until the admission's
reservations certify under its envelope: the marker says what is missing)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

AT, SWITCH_STEPS, AFTER = 100, 30, 400
RATE = 100.0
FLEET = """\
fleet:
  name: delayed-2
  ts: 0.001
  model: {control.delay: 1}
  envelope: {rate: %(rate)r, measurement_error: 0.1}
  inverters:
    - name: dly1
      grid: {kind: sine, vg: 110.0, amplitude: 2.0, frequency: 1.0}
    - name: dly2
      plant: {r: 0.18, l: 0.005}
      hold: [200.0, 0.0]
      x0: [200.0, 0.0]
      grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 3}
"""


@pytest.fixture
def delayed_fleet(tmp_path) -> Path:
    f = tmp_path / 'fleet_delay.yaml'
    f.write_text(FLEET % {'rate': RATE})
    return f


TOTAL = (1500.0, -100.0)


def _delayed_everywhere(fs) -> None:
    """Every simulator runs the delay, every admission, controller and the dispatcher
    prove it under the fleet file's envelope."""
    for name, (sim, ctl, adm) in fs.suites.items():
        assert sim.sim.delay == 1, f'{name}: the simulator runs delay {sim.sim.delay}'
        assert adm.core.model_kw.get('delay') == 1, (name, adm.core.model_kw)
        assert adm.core.cfg.grid_rate == RATE, (name, adm.core.cfg.grid_rate)
        assert ctl.get_parameter('control.delay').value == 1, name
        assert ctl.get_parameter('grid.rate').value == RATE, name
    assert all(u.delay == 1 and u.grid_rate == RATE for u in fs.dispatcher.model.units), \
        fs.dispatcher.model.units


def test_a_delayed_fleets_dry_run_is_confirmed_by_every_admission_under_the_delay(
        ros_context, delayed_fleet):
    from inv_bringup.fleet_suite import FleetSuite
    with FleetSuite(delayed_fleet, context=ros_context, switch_steps=SWITCH_STEPS) as fs:
        _delayed_everywhere(fs)
        fs.run_to(AT)
        r = fs.request(*TOTAL, dry_run=True)
        assert not r.refused, r.error
        assert r.achievable, r.reason
        assert 'certified under: nominal plant, delay 1 period, grid envelope 100 V/s' \
            in r.reason, r.reason
        for s in r.shares:
            c = s.certificate         # the admission's own, from its prediction
            assert s.admitted and c.admitted and c.delay == 1, (s.name, c.delay, c.reason)
            assert c.envelope[1] == RATE, (s.name, list(c.envelope))
        fs.run_to(AT + AFTER)
        for name, (sim, _c, _a) in fs.suites.items():
            assert sim.sim.violation_count == 0, \
                f'{name}: {sim.sim.violation_count} steps of the truth outside the limits'


def test_a_delayed_fleet_commits_a_total_with_no_violation_in_any_truth(ros_context,
                                                                        delayed_fleet):
    from inv_bringup.fleet_suite import FleetSuite
    with FleetSuite(delayed_fleet, context=ros_context, switch_steps=SWITCH_STEPS) as fs:
        _delayed_everywhere(fs)
        fs.run_to(AT)
        assert wait_until(lambda: fs.dispatcher.recovery['done'], timeout=30.0), \
            fs.dispatcher.recovery
        total = TOTAL
        r = fs.request(*total)
        assert not r.refused, r.error
        assert r.applied and r.achievable, r.reason
        assert 'certified under: nominal plant, delay 1 period, grid envelope 100 V/s' \
            in r.reason, r.reason
        np.testing.assert_allclose([sum(s.p_ref for s in r.shares),
                                    sum(s.q_ref for s in r.shares)], total, atol=1e-6)
        switch = AT + SWITCH_STEPS
        for s in r.shares:
            c = s.certificate         # the admission's own, from its prediction at the switch
            assert c.admitted and c.delay == 1, (s.name, c.delay, c.reason)
            assert c.start_step == switch, (s.name, c.start_step)
            assert c.envelope[1] == RATE and c.envelope[2] == switch - AT, \
                (s.name, list(c.envelope))
        fs.run_to(switch + AFTER)
        for s in r.shares:
            _sim, ctl, _adm = fs.suites[s.name]
            assert ctl.core.active[:2] == (s.p_ref, s.q_ref), \
                f'{s.name}: the reference in force is {ctl.core.active[:2]}, not its share'
        for name, (sim, _c, _a) in fs.suites.items():
            assert sim.sim.step == switch + AFTER + 1, (name, sim.sim.step)
            assert sim.sim.violation_count == 0, \
                f'{name}: {sim.sim.violation_count} steps of the truth outside the limits'



def test_the_dispatcher_refuses_a_delay_without_a_finite_rate_at_start(ros_context, tmp_path):
    from rclpy.parameter import Parameter
    from inv_fleet.dispatcher_node import DispatcherNode
    f = tmp_path / 'fleet_box.yaml'
    f.write_text('fleet:\n  inverters:\n    - name: box1\n')
    with pytest.raises(ValueError, match=r"inverter 'box1'.*needs a finite grid.rate.*"
                                         r"vg_max\^2 / vg_min = 123.9 V at rest"):
        DispatcherNode(context=ros_context, parameter_overrides=[
            Parameter('fleet_file', value=str(f)), Parameter('control.delay', value=1)])

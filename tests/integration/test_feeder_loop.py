"""Simulators on a feeder: six lockstep simulators with grid.kind feeder, the grid node, and
a stand-in controller. Every simulator's V_G of step k+1 is the grid node's of step k, and
at every solve it equals pandapower's own power flow at the recorded P, Q (independent
recompute); one inverter's setpoint moves the others' V_G."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN  # noqa: E402
from inv_core.fast import ControlLaw  # noqa: E402
from inv_feeder.bounds import inverter_bounds  # noqa: E402
from inv_feeder.feeder import load_feeder  # noqa: E402
from inv_feeder.fleet_file import fleet_document  # noqa: E402
from inv_feeder.network import build, pandapower_flow  # noqa: E402
from inv_grid.grid_node import GridNode  # noqa: E402
from inv_interfaces.msg import Command, Measurement  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402
from inv_sim.sim_node import SimNode  # noqa: E402

FEEDER = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
STEPS, M = 60, 10


def test_simulators_take_the_power_flow_vg(ros_context):
    fn = build(load_feeder(FEEDER))
    b = inverter_bounds(fn)
    doc = fleet_document(fn, b)['fleet']['inverters']
    names = fn.feeder.names
    refs = {n: (1000.0, 0.0) for n in names}
    refs[names[0]] = (8000.0, 0.0)                  # inv1 far above the others
    grid = GridNode(context=ros_context, parameter_overrides=[
        Parameter('feeder', value=str(FEEDER)), Parameter('period_steps', value=M)])
    sims = []
    for d in doc:
        sims.append(SimNode(context=ros_context, namespace='/' + d['name'], parameter_overrides=[
            Parameter('grid.kind', value='feeder'), Parameter('grid.vg', value=d['grid']['vg']),
            Parameter('plant.vg_min', value=d['plant']['vg_min']),
            Parameter('plant.vg_max', value=d['plant']['vg_max']),
            Parameter('stop_at_step', value=STEPS)]))
    ctl = rclpy.create_node('stand_in_controller', context=ros_context)
    meas = {n: [] for n in names}
    pubs = {n: ctl.create_publisher(Command, f'/{n}/command', RELIABLE) for n in names}
    laws = {d['name']: ControlLaw(PlantParams(vg_min=d['plant']['vg_min'],
                                              vg_max=d['plant']['vg_max']), DEFAULT_GAIN)
            for d in doc}

    def on_meas(n, m):
        meas[n].append(m)
        u_p, u_q = laws[n](m.p, m.q, *refs[n], m.vg * m.vg)
        c = Command()
        c.step, c.run_id, c.u_p, c.u_q = m.step, m.run_id, u_p, u_q
        pubs[n].publish(c)
    for n in names:
        ctl.create_subscription(Measurement, f'/{n}/measurement',
                                lambda m, n=n: on_meas(n, m), RELIABLE)
    ex = SingleThreadedExecutor(context=ros_context)
    for node in (grid, ctl, *sims):
        ex.add_node(node)
    spin = SpinThread(ex)
    spin.start()
    try:
        done = wait_until(lambda: all(any(m.step == STEPS for m in meas[n]) for n in names),
                          timeout=60.0)
        assert done, f'steps reached: {[max((m.step for m in meas[n]), default=-1) for n in names]}'
    finally:
        spin.stop()
        ex.shutdown()
        for node in (grid, ctl, *sims):
            node.destroy_node()
    # one measurement per step (resends of a step carry the same values)
    rec = {n: {int(m.step): m for m in meas[n]} for n in names}
    vg = np.array([[rec[n][k].vg for n in names] for k in range(STEPS + 1)])
    pq = np.array([[[rec[n][k].p, rec[n][k].q] for n in names] for k in range(STEPS + 1)])
    for k in range(0, STEPS, M):
        ref = pandapower_flow(fn, pq[k], grid.grid.factors[k // M])['inverter_vg']
        assert np.max(np.abs(vg[k + 1] - ref)) < 1e-5, (k, vg[k + 1], ref)
        # held until the next solve (rate inf)
        assert np.all(vg[k + 1:k + M + 1] == vg[k + 1]), k
    assert np.all(vg >= b.vg_min) and np.all(vg <= b.vg_max)
    # inv1 rising to 8 kW lifts inv2's V_G (same residential feeder) more than inv5's
    assert vg[STEPS, 1] - vg[1, 1] > vg[STEPS, 4] - vg[1, 4], (vg[1], vg[STEPS])

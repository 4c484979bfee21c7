"""The grid node in the loop: the measurements of every inverter of a step in, each
inverter's V_G out, equal to the ROS-free FeederGrid on the same inputs; bus voltages at
every solve; the solve cost on /diagnostics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from inv_feeder.feeder import load_feeder  # noqa: E402
from inv_feeder.feeder_grid import FeederGrid  # noqa: E402
from inv_feeder.network import build  # noqa: E402
from inv_grid.grid_node import GridNode  # noqa: E402
from inv_interfaces.msg import BusVoltages, Measurement  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402

FEEDER = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
STEPS, M, RATE = 30, 10, 500.0


def _pq(k, n):
    """The stand-in fleet's P, Q at step k: inv1 steps to full power at step 12."""
    pq = np.zeros((n, 2))
    pq[:, 0] = 1000.0 + 100.0 * np.arange(n)
    if k >= 12:
        pq[0] = [8000.0, 200.0]
    return pq


def test_grid_node_publishes_the_power_flow_vg(ros_context):
    node = GridNode(context=ros_context, parameter_overrides=[
        Parameter('feeder', value=str(FEEDER)), Parameter('period_steps', value=M),
        Parameter('rate', value=RATE)])
    names = node.names
    peer = rclpy.create_node('fake_fleet', context=ros_context)
    pubs = {n: peer.create_publisher(Measurement, f'/{n}/measurement', RELIABLE) for n in names}
    got = {n: [] for n in names}
    for n in names:
        peer.create_subscription(Measurement, f'/{n}/grid_vg', got[n].append, RELIABLE)
    buses, diags = [], []
    peer.create_subscription(BusVoltages, '/feeder/bus_voltages', buses.append, RELIABLE)
    peer.create_subscription(DiagnosticArray, '/diagnostics', diags.append, RELIABLE)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(peer)
    spin = SpinThread(ex)
    spin.start()
    try:
        assert wait_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                          and all(len(peer.get_publishers_info_by_topic(f'/{n}/grid_vg')) >= 1
                                  for n in names)), 'the grid node did not connect'
        for k in range(STEPS):
            for n, (p, q) in zip(names, _pq(k, len(names))):
                m = Measurement()
                m.step, m.ts, m.p, m.q, m.vg = k, 1e-3, float(p), float(q), 110.0
                pubs[n].publish(m)
        assert wait_until(lambda: all(len(got[n]) == STEPS for n in names)), \
            f'V_G messages: {[len(got[n]) for n in names]} of {STEPS}'
        assert wait_until(lambda: len(diags) >= 1, timeout=5.0), 'no /diagnostics'
    finally:
        spin.stop()
        ex.shutdown()
        peer.destroy_node()
        node.destroy_node()
    ref = FeederGrid(build(load_feeder(FEEDER)), M, 1e-3, RATE)
    want, reports = [], []
    for k in range(STEPS):
        want.append(ref.step(k, _pq(k, len(names))))
        if k % M == 0:
            reports.append(ref.bus_report())
    want = np.array(want)
    have = np.array([[m.vg for m in got[n]] for n in names]).T
    assert [m.step for m in got[names[0]]] == list(range(STEPS))
    assert np.array_equal(have, want), np.abs(have - want).max()
    # inv1's step at 12 moves inv2's V_G after the solve at 20, by at most rate x ts a step
    assert have[25, 1] > have[15, 1] and np.abs(np.diff(have, axis=0)).max() <= RATE * 1e-3 + 1e-12
    # every bus at every solve, named, as the ROS-free grid computes it
    assert [b.step for b in buses] == [r.step for r in reports] == list(range(0, STEPS, M))
    for b, r in zip(buses, reports):
        assert len(b.buses) == node.fn.n and [x.name for x in b.buses] == list(r.names)
        assert np.array_equal([x.vm_pu for x in b.buses], r.vm_pu), b.step
        assert (b.lowest_bus, b.lowest_pu, b.highest_bus, b.highest_pu) == (*r.lowest,
                                                                            *r.highest)
        assert b.band_min_pu <= b.lowest_pu <= b.highest_pu <= b.band_max_pu, b
    assert [b.solve for b in buses] == [1, 2, 3]
    st = diags[-1].status[0]
    vals = {kv.key: kv.value for kv in st.values}
    assert st.name == '/feeder/grid: power flow' and set(vals) >= {
        'solves', 'solve_mean_s', 'solve_max_s', 'skipped_steps', 'lag_steps'}, st
    assert vals['skipped_steps'] == '0' and vals['lag_steps'] == '0', vals


def test_grid_node_starts_late_and_skips_a_lost_step(ros_context):
    """Real time: the simulators may step before the grid node subscribes (it starts at the
    first step every inverter reported) and a measurement may be lost (the step is skipped
    and counted, not waited for)."""
    node = GridNode(context=ros_context, parameter_overrides=[
        Parameter('feeder', value=str(FEEDER)), Parameter('period_steps', value=M)])
    names = node.names
    peer = rclpy.create_node('fake_fleet', context=ros_context)
    pubs = {n: peer.create_publisher(Measurement, f'/{n}/measurement', RELIABLE) for n in names}
    got = []
    peer.create_subscription(Measurement, f'/{names[1]}/grid_vg', got.append, RELIABLE)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(peer)
    spin = SpinThread(ex)
    spin.start()
    first = {n: 3 + i for i, n in enumerate(names)}      # inv1 from step 3, ..., inv6 from 8
    try:
        assert wait_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                          and len(peer.get_publishers_info_by_topic(
                              f'/{names[1]}/grid_vg')) >= 1), 'the grid node did not connect'
        for k in range(20):
            for n, (p, q) in zip(names, _pq(k, len(names))):
                if k < first[n] or (n == names[0] and k == 12):      # inv1's step 12 lost
                    continue
                m = Measurement()
                m.step, m.ts, m.p, m.q, m.vg = k, 1e-3, float(p), float(q), 110.0
                pubs[n].publish(m)
        assert wait_until(lambda: len(got) == 11), f'{[m.step for m in got]}'
    finally:
        spin.stop()
        ex.shutdown()
        peer.destroy_node()
        node.destroy_node()
    start = max(first.values())
    assert [m.step for m in got] == [k for k in range(start, 20) if k != 12]
    assert node.skipped_steps == 1 and node.grid.solves == 2       # the first, then step 10


EXE = Path(__file__).resolve().parents[2] / 'ros_ws/install/lib/inv_grid/grid_node'


def _run(*args):
    import subprocess
    import sys
    return subprocess.run([sys.executable, str(EXE), *args], capture_output=True, text=True,
                          timeout=120)


def test_help_lists_the_parameters():
    from inv_grid.grid_node import SPECS
    r = _run('--help')
    assert r.returncode == 0, r.stderr
    for spec in SPECS:
        assert f'  {spec.name} (default {spec.default!r}' in r.stdout, spec.name


@pytest.mark.parametrize('params, needle', [
    ([], 'parameter feeder'),
    (['feeder:=/nonexistent.yaml'], 'cannot read'),
    ([f'feeder:={FEEDER}', 'period_steps:=0'], "'period_steps'"),
])
def test_startup_errors_are_one_line(params, needle):
    args = ['--ros-args']
    for p in params:
        args += ['-p', p]
    r = _run(*args)
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(err) == 1 and err[0].startswith('error: '), r.stderr
    assert needle in err[0] and 'Traceback' not in r.stderr, err[0]

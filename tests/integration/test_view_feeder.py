"""The feeder's bus voltages reach a live-view client.

The grid node (CIGRE LV, a solve every few steps) fed by a stand-in fleet's measurements,
and the fleet's view node started with the argv that ``./run up --fleet FEEDER --view`` uses
(:func:`inv_bringup.fleet_up.fleet_view_command` with the feeder's topic). A Foxglove
protocol client must see ``/feeder/bus_voltages`` (``inv_interfaces/msg/BusVoltages``) and
decode, at every solve it receives, every bus's name and voltage equal to what the
ROS-free :class:`inv_feeder.feeder_grid.FeederGrid` gives on the same inputs; the fleet's
layout with its feeder tab names only topics the view advertises.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from waiting import wait_until

pytest.importorskip('websockets')
rclpy = pytest.importorskip('rclpy')

from test_view import Client, _decoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FEEDER = ROOT / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'
M = 5                                   # steps between solves


def _pq(k, n):
    """The stand-in fleet's P, Q at step k: inv1 rises to full power from step 12."""
    pq = np.zeros((n, 2))
    pq[:, 0] = 500.0 + 300.0 * np.arange(n)
    if k >= 12:
        pq[0] = [8000.0, -400.0]
    return pq


def test_bus_voltages_reach_a_view_client(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from inv_bringup.fleet_up import fleet_view_command
    from inv_feeder.feeder import load_feeder
    from inv_feeder.feeder_grid import FeederGrid
    from inv_feeder.network import build
    from inv_fleet import load_fleet
    from inv_grid.grid_node import GridNode
    from inv_interfaces.msg import Measurement
    from inv_ros.spin import SpinThread
    from inv_view.layout import layout_json, layout_topics
    from inv_view.view_node import ViewNode
    from inv_view.view_topics import FEEDER_BUS_VOLTAGES

    fleet_file = tmp_path / 'fleet.yaml'
    assert _fleet_file(FEEDER, fleet_file) == 0
    fleet = load_fleet(fleet_file)
    argv = fleet_view_command(fleet, 0, feeder_topic=FEEDER_BUS_VOLTAGES)
    assert f'feeder_topic:={FEEDER_BUS_VOLTAGES}' in argv
    grid = GridNode(context=ros_context, parameter_overrides=[
        Parameter('feeder', value=str(FEEDER)), Parameter('period_steps', value=M)])
    names = grid.names
    assert list(names) == list(fleet.names)
    view = ViewNode(context=ros_context, namespace='/fleet', cli_args=argv[
        argv.index('--ros-args'):] + ['-p', 'region_rate:=0.1', '-p', 'region_grid:=[11,7]',
                                      '-p', 'plan_rate:=0.0'])
    peer = rclpy.create_node('fake_fleet', context=ros_context)
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {n: peer.create_publisher(Measurement, f'/{n}/measurement', reliable)
            for n in names}
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (grid, view, peer):
        ex.add_node(n)
    spin = SpinThread(ex).start()
    c = None
    sent = 0
    try:
        c = Client(view.server.port)
        assert wait_until(lambda: (c.pump(0.1), FEEDER_BUS_VOLTAGES in c.by_topic())[1],
                          timeout=20), f'not advertised: {sorted(c.by_topic())}'
        chan = c.by_topic()[FEEDER_BUS_VOLTAGES]
        assert chan['schemaName'] == 'inv_interfaces/msg/BusVoltages'
        subs = c.subscribe_all()
        sub = subs[FEEDER_BUS_VOLTAGES]
        assert wait_until(lambda: all(p.get_subscription_count() >= 2 for p in pubs.values())
                          and grid.count_subscribers(FEEDER_BUS_VOLTAGES) >= 1, timeout=20), \
            'the grid node and the view did not connect'

        def publish_steps(count):
            nonlocal sent
            for k in range(sent, sent + count):
                for n, (p, q) in zip(names, _pq(k, len(names))):
                    m = Measurement()
                    m.step, m.ts, m.p, m.q, m.vg = k, 1e-3, float(p), float(q), 110.0
                    pubs[n].publish(m)
            sent += count

        def three_after_the_rise():
            # a solve's worth of steps at a time until the client holds three solves, one
            # of them after inv1's rise (the client's subscription takes effect when it does)
            if sent < 400:
                publish_steps(M)
            c.pump(0.1)
            got = [_decoder(chan)(p) for _, p in c.data.get(sub, [])]
            return len(got) >= 3 and any(g.step >= 15 for g in got)
        assert wait_until(three_after_the_rise, timeout=60), \
            f'{len(c.data.get(sub, []))} bus-voltage messages reached the client ({sent} steps)'
        lay = json.loads(layout_json([s.namespace for s in fleet.inverters],
                                     FEEDER_BUS_VOLTAGES))
        assert [t['title'] for t in lay['content']['tabs']][-1] == 'feeder'
        assert FEEDER_BUS_VOLTAGES in layout_topics(lay)
        assert layout_topics(lay) <= set(c.by_topic()) | {'/diagnostics'}
    finally:
        if c is not None:
            c.close()
        spin.stop()
        ex.shutdown()
        for n in (peer, view, grid):
            n.destroy_node()

    got = [_decoder(chan)(p) for _, p in c.data[sub]]
    ref = FeederGrid(build(load_feeder(FEEDER)), M, 1e-3)
    reports = {}
    for k in range(sent):
        before = ref.solves
        ref.step(k, _pq(k, len(names)))
        if ref.solves != before:
            reports[ref.solves] = ref.bus_report()
    rise = None
    for g in got:
        want = reports[g.solve]
        assert g.feeder == 'cigre-lv' and g.step == want.step, (g.step, want.step)
        assert [b.name for b in g.buses] == list(want.names)
        assert np.array_equal([b.vm_pu for b in g.buses], want.vm_pu), g.solve
        assert np.allclose([b.v for b in g.buses], want.v, rtol=0, atol=1e-9)
        assert [b.slack for b in g.buses].count(True) == 1 and g.buses[want.slack].slack
        assert (g.band_min_pu, g.band_max_pu) == want.band
        assert (g.lowest_bus, g.lowest_pu) == want.lowest
        assert (g.highest_bus, g.highest_pu) == want.highest
        # line-to-line volts: 0.4 kV buses near 400 V, the 20 kV bus near 20 kV
        assert {round(b.v / b.vm_pu) for b in g.buses} == {400, 20000}
        if g.step >= 15:
            rise = g
    # inv1 at full power lifts its own bus above where it was before the rise
    bus1 = _bus_of(FEEDER, 'inv1')
    first = got[0]
    assert rise is not None and first.step < 12, [g.step for g in got]
    v = {g.step: next(b.vm_pu for b in g.buses if b.name == bus1) for g in (first, rise)}
    assert v[rise.step] > v[first.step], (bus1, v)


def _bus_of(feeder, name):
    import yaml
    d = yaml.safe_load(Path(feeder).read_text())
    return next(i['bus'] for i in d['feeder']['inverters'] if i['name'] == name)


def _fleet_file(feeder, out):
    from inv_feeder.fleet_file import main
    return main([str(feeder), '--out', str(out)])

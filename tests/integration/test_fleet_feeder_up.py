"""``./run up --fleet FEEDER.yaml``'s processes: six CIGRE LV inverters (each its composed
suite process), the grid node and the dispatcher over DDS in real time.

The fleet file is the feeder's (:func:`inv_bringup.fleet_up.feeder_fleet_file`, the
feeder's V_G bounds in every plant), run at 200 Hz with a solve every 20 steps (this
shared 2-core machine; the test checks function, not speed). Every simulator must take its
V_G from the grid node (each measured V_G after the first solve is one the grid node sent
that inverter, and it moves from the file's constant), the grid node must publish every
bus voltage, and a dry-run fleet request must be certified under the feeder bounds and
checked against the network by the dispatcher.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import yaml

from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

# alone: several suites at 1 kHz (or 200 Hz) over DDS take both cores; ./run test runs it after
# the parallel part, by itself, so that it neither starves nor is starved by another test
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[2]
FEEDER = ROOT / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'


def test_up_fleet_on_a_feeder_runs_the_grid_node_in_the_loop(tmp_path, ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message
    from inv_bringup.fleet_up import feeder_fleet_file, fleet_commands, start_fleet, stop_fleet
    from inv_fleet import load_fleet
    from inv_interfaces.msg import BusVoltages, Measurement
    from inv_interfaces.srv import RequestFleet
    from inv_ros.spin import SpinThread

    ffile = feeder_fleet_file(FEEDER, tmp_path / 'fleet.yaml')
    data = yaml.safe_load(ffile.read_text())
    data['fleet']['ts'] = 0.005
    ffile.write_text(yaml.safe_dump(data))
    fleet = load_fleet(ffile)
    const = {i['name']: i['grid']['vg'] for i in data['fleet']['inverters']}
    cmds = fleet_commands(fleet, ffile, processes='inverter', feeder=FEEDER, grid_period=20,
                          dispatcher_params=[('max_measurement_age', 5.0)])
    assert sorted(cmds) == sorted(list(fleet.names) + ['grid', 'dispatcher'])
    node = rclpy.create_node('feeder_up_test', context=ros_context)
    buses = []

    raw_vg = {n: [] for n in fleet.names}
    raw_meas = {n: [] for n in fleet.names}
    # serialised messages, decoded after the run: the observer's callbacks stay cheap, so it
    # keeps up with twelve 200 Hz topics on a loaded machine
    for n in fleet.names:
        node.create_subscription(Measurement, f'/{n}/grid_vg', raw_vg[n].append, 1000, raw=True)
        node.create_subscription(Measurement, f'/{n}/measurement', raw_meas[n].append, 1000,
                                 raw=True)
    node.create_subscription(BusVoltages, '/feeder/bus_voltages', buses.append, 100)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    procs = start_fleet(fleet, cmds, timeout=180.0)
    try:
        assert wait_until(lambda: len(buses) >= 5 and all(len(raw_vg[n]) >= 100
                                                          for n in fleet.names), timeout=90), \
            f'{len(buses)} bus-voltage messages, grid_vg {[len(v) for v in raw_vg.values()]}'
        cli = node.create_client(RequestFleet, '/fleet/request_fleet')
        assert cli.wait_for_service(timeout_sec=30), 'no dispatcher'
        done = threading.Event()
        fut = cli.call_async(RequestFleet.Request(p_total=3000.0, q_total=0.0, dry_run=True))
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(90), 'no answer from the dispatcher'
        r = fut.result()
        assert all(p.poll() is None for p in procs.values()), 'a process died'
    finally:
        codes = stop_fleet(procs)
        spin.stop()
        node.destroy_node()
    assert not r.refused, r.error
    assert r.achievable and 'network ok' in r.reason, r.reason
    assert all(c == 0 for c in codes.values()), codes
    for n in fleet.names:
        sent = {}
        for b in raw_vg[n]:
            m = deserialize_message(b, Measurement)
            sent[int(m.step)] = m.vg
        given = set(sent.values())
        vgs = [deserialize_message(b, Measurement).vg for b in raw_meas[n]]
        # a real-time simulator holds the latest V_G the grid node sent it (the file's value
        # until the first arrives), never one of its own; a V_G the observer did not see is
        # allowed only where it missed grid_vg messages (a gap in their steps: the grid node
        # publishes every step)
        steps = sorted(sent)
        missed = sum(b - a - 1 for a, b in zip(steps, steps[1:]))
        unseen = sorted({vg for vg in vgs if vg not in given and vg != const[n]})
        assert not unseen or missed > 0, \
            (f'{n}: measured V_G {unseen[:3]} never sent by the grid node (it saw every '
             f'grid_vg of steps {steps[0]}..{steps[-1]}; the file\'s is {const[n]})')
        assert (vgs[-1] in given or missed > 0) and any(vg in given and vg != const[n] for vg in vgs), \
            f'{n} kept the file\'s V_G {const[n]}'
    b = buses[-1]
    assert len(b.buses) == 41 and b.band_min_pu <= b.lowest_pu <= b.highest_pu <= b.band_max_pu

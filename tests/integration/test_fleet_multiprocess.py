"""A fleet of four suites as separate processes over DDS (``./run up --fleet`` style).

Every inverter (its simulator, controller and admission composed in one process, or
each node its own process), the dispatcher and one recorder are processes on this
test's reserved domain (real time). The
test asks the dispatcher for a dry run and a commit, stops the fleet in order,
and reads the one fleet bag with the independent readers (rosbags decodes CDR
from the schema text itself; mcap_ros2 for the setpoints).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from inv_bringup.fleet_up import fleet_commands, fleet_topics, start_fleet, stop_fleet  # noqa: E402
from inv_certificate import certify  # noqa: E402
from inv_fleet import load_fleet  # noqa: E402

# alone: several suites at 1 kHz (or 200 Hz) over DDS take both cores; ./run test runs it after
# the parallel part, by itself, so that it neither starves nor is starved by another test
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[2]
FLEET4 = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet4.yaml'


def _call(node, client, req, timeout):
    assert client.wait_for_service(timeout_sec=timeout), 'no dispatcher'
    done = threading.Event()
    fut = client.call_async(req)
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(timeout), 'no answer from the dispatcher'
    return fut.result()


@pytest.mark.parametrize('processes', ['inverter', 'node'])
def test_fleet_of_four_over_dds_commit_and_the_bag(tmp_path, ros_context, processes):
    from inv_interfaces.srv import RequestFleet
    from inv_ros.spin import SpinThread
    from rclpy.executors import SingleThreadedExecutor
    # 200 Hz instead of 1 kHz: 14 processes on this shared 2-core machine, and this test
    # checks function (every step recorded), not speed (./run bench fleet does that)
    import yaml
    data = yaml.safe_load(FLEET4.read_text())
    data['fleet']['ts'] = 0.005
    ffile = tmp_path / 'fleet4_200hz.yaml'
    ffile.write_text(yaml.safe_dump(data))
    fleet = load_fleet(ffile)
    bag = tmp_path / 'fleet4.mcap'
    # one process per inverter (./run up --fleet's default, its nodes composed) or per node
    cmds = fleet_commands(fleet, ffile, record=str(bag), processes=processes,
                          dispatcher_params=[('max_measurement_age', 5.0)])
    assert len(cmds) == (1 if processes == 'inverter' else 3) * 4 + 2
    procs = start_fleet(fleet, cmds, record_path=str(bag), timeout=180.0)
    node = rclpy.create_node('fleet_mp_test', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    committed = None
    try:
        cli = node.create_client(RequestFleet, '/fleet/request_fleet')
        from inv_interfaces.msg import Command, SetpointAck
        from inv_ros.cdr import COMMAND
        acks = {s.name: set() for s in fleet.inverters}
        commanded = {s.name: set() for s in fleet.inverters}   # certificate ids seen
        for s in fleet.inverters:
            node.create_subscription(
                SetpointAck, f'{s.namespace}/setpoint_ack',
                lambda m, name=s.name: m.accepted and acks[name].add(m.certificate_id), 100)
            node.create_subscription(
                Command, f'{s.namespace}/command',
                lambda d, name=s.name: commanded[name].add(COMMAND.decode(d)[3]), 1000,
                raw=True)
        r = _call(node, cli, RequestFleet.Request(p_total=1600.0, q_total=-100.0,
                                                  dry_run=True), 60.0)
        assert not r.refused, r.error
        assert r.achievable and not r.applied, r.reason
        for s in r.shares:                   # every share re-certified here, independently
            spec = fleet.get(s.name)
            c = certify(spec.params, [s.p_ref, s.q_ref], [s.x0_p, s.x0_q], spec.gain,
                        ts=fleet.ts, mode='sampled')
            assert c.admitted and s.admitted, (s.name, s.error, c.reason)
        np.testing.assert_allclose(np.sum([[s.p_ref, s.q_ref] for s in r.shares], axis=0),
                                   [1600.0, -100.0], atol=1e-6)
        # a commit: applied at every inverter, or (on this loaded machine) compensated; never
        # half-applied once final
        from inv_auth.signed import FleetRequestFields, sign_message
        from inv_bringup.suite import _keyset
        r = _call(node, cli, sign_message(   # applied: signed by the operator key
            RequestFleet.Request(p_total=1600.0, q_total=-100.0, dry_run=False),
            _keyset(os.environ['INV_KEYS_DIR'])[0].operator, FleetRequestFields, '/fleet'), 60.0)
        assert not r.refused, r.error
        assert ('committed' in r.reason) == r.applied
        assert r.applied or 'compensated' in r.reason or 'aborted' in r.reason, r.reason
        if r.applied:
            committed = {s.name: (s.p_ref, s.q_ref, s.certificate.id,
                                  int(s.certificate.start_step)) for s in r.shares}
        assert all(p.poll() is None for p in procs.values()), 'a process died'
        if r.applied:       # until every controller acknowledged its share (bounded)
            from waiting import wait_until
            # and until this node has seen a command under every share: the recorder,
            # subscribed like it and stopped last, must then hold it too (a bag without it
            # lost the tail of the run: seen once with a 2 s drain, recorder_node._drain)
            assert wait_until(lambda: all(committed[n][2] in acks[n]
                                          and committed[n][2] in commanded[n]
                                          for n in committed),
                              timeout=60.0), acks
    finally:
        spin.stop()
        node.destroy_node()
        codes = stop_fleet(procs)
    bad = {k: c for k, c in codes.items() if c not in (0, -2, 130)}
    assert not bad, (f'{len(bad)} of {len(codes)} processes ended badly (exit status; -9: '
                     f'killed after the grace period): {bad}')

    # ---- the one fleet bag, read by rosbags (its own CDR decoder)
    from rosbags.highlevel import AnyReader
    want = fleet_topics(fleet)
    truth = {s.name: [] for s in fleet.inverters}
    meas = {s.name: [] for s in fleet.inverters}
    cmd_first = {}
    n = {}
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert set(topics) <= set(want) and all(topics[t] == want[t] for t in topics)
        for name in fleet.names:
            for rel in ('measurement', 'command', 'truth'):
                assert f'/{name}/{rel}' in topics
        diag_ns = set()
        for conn, _t, raw in reader.messages():
            n[conn.topic] = n.get(conn.topic, 0) + 1
            if conn.topic == '/diagnostics':
                m = reader.deserialize(raw, conn.msgtype)
                diag_ns |= {ds.hardware_id for ds in m.status}
                continue
            name, rel = conn.topic.strip('/').split('/')
            if rel == 'measurement':
                meas[name].append(reader.deserialize(raw, conn.msgtype).step)
            elif rel == 'truth':
                m = reader.deserialize(raw, conn.msgtype)
                truth[name].append((m.step, m.violation, m.certificate_id))
            elif rel == 'command' and committed is not None:
                m = reader.deserialize(raw, conn.msgtype)
                if m.certificate_id == committed[name][2] and name not in cmd_first:
                    cmd_first[name] = (m.step, m.p_ref, m.q_ref, m.header.stamp)
    # every admission's grid-envelope diagnostics are in the one bag (at least the first)
    assert diag_ns == {s.namespace for s in fleet.inverters}, diag_ns
    for name, steps in meas.items():
        # the simulator publishes every step's measurement (step 0 again while it waits
        # for its readers): every step is in the bag, in order
        assert steps and all(b >= a for a, b in zip(steps, steps[1:])), name
        assert sorted(set(steps)) == list(range(steps[0], steps[-1] + 1)), name
    for name, rows in truth.items():
        # a truth per command that arrived in time (real time on a loaded machine: some
        # steps have none), in order
        steps = [s for s, _v, _c in rows]
        assert steps and all(b > a for a, b in zip(steps, steps[1:])), name
        assert not any(v and c for _s, v, c in rows), f'{name}: violation while admitted'
    if committed is not None:
        for name, (p, q, _cid, step) in committed.items():
            assert name in cmd_first, name
            st, cp, cq, _stamp = cmd_first[name]
            assert st == step and (cp, cq) == (p, q)

    # ---- the setpoints, read by mcap_ros2
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    seen = 0
    with open(bag, 'rb') as f:
        for _schema, channel, _msg, m in make_reader(
                f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if channel.topic.endswith('/setpoint'):
                seen += 1
                assert m.certificate.admitted and m.certificate.mode == 'sampled'
    if committed is not None:
        assert seen >= len(fleet)

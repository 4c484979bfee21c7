"""The live view as a client of the Foxglove WebSocket protocol sees it (``websockets``,
subprotocol ``foxglove.sdk.v1``, the SDK's name of ``foxglove.websocket.v1``), and the recorder records what its layout shows.

The view node runs in-process beside a test node that publishes the suite's topics with
known values; the client checks the advertised channels and schemas, decodes the live
messages with an independent CDR decoder (``mcap_ros2``, from the schema text the server
advertised) and compares them with what was published and with independent references
(numpy extremes, a per-setpoint ``certify`` loop); the server must advertise no client
capability and ignore a client that tries to publish.
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from waiting import wait_until

websockets = pytest.importorskip('websockets')
from websockets.sync.client import connect  # noqa: E402

NS = '/inverter'
GAIN = (0.08, 0.06, -0.02, 0.16)
LAYOUT = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_view/layouts/inverter.json'
DIAG, DIAG_TYPE = '/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'
FORBIDDEN = {'clientPublish', 'services', 'parameters', 'parametersSubscribe',
             'connectionGraph', 'assets'}


class Client:
    """A minimal Foxglove WebSocket protocol client (JSON control, binary data)."""

    def __init__(self, port: int) -> None:
        # The SDK's server (foxglove-sdk >= 0.x, foxglove_bridge >= 3) names the protocol
        # foxglove.sdk.v1; it is foxglove.websocket.v1 renamed, which it no longer accepts.
        self._cm = connect(f'ws://127.0.0.1:{port}', open_timeout=10,
                           subprotocols=['foxglove.sdk.v1', 'foxglove.websocket.v1'])
        self.ws = self._cm.__enter__()
        assert self.ws.subprotocol == 'foxglove.sdk.v1'
        self.info = None
        self.channels = {}          # id -> advertised channel
        self.data = {}              # subscription id -> [(timestamp, payload)]
        self.other = []             # other JSON messages (status, ...)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                m = self.ws.recv(timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                return
            if isinstance(m, bytes):
                assert m[0] == 0x01, f'unexpected binary opcode {m[0]}'
                sub, ts = struct.unpack_from('<IQ', m, 1)
                self.data.setdefault(sub, []).append((ts, m[13:]))
                continue
            j = json.loads(m)
            if j['op'] == 'serverInfo':
                self.info = j
            elif j['op'] == 'advertise':
                for c in j['channels']:
                    self.channels[c['id']] = c
            elif j['op'] == 'unadvertise':
                for i in j['channelIds']:
                    self.channels.pop(i, None)
            else:
                self.other.append(j)

    def by_topic(self) -> dict:
        return {c['topic']: c for c in self.channels.values()}

    def subscribe_all(self) -> dict:
        subs = {}
        for i, c in enumerate(sorted(self.channels.values(), key=lambda c: c['id']), 1):
            subs[c['topic']] = i
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': subs[c['topic']], 'channelId': c['id']} for c in self.channels.values()]}))
        return subs

    def close(self) -> None:
        self._cm.__exit__(None, None, None)


def _decoder(channel):
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    assert channel['encoding'] == 'cdr' and channel['schemaEncoding'] == 'ros2msg'
    schema = Schema(id=1, name=channel['schemaName'], encoding='ros2msg',
                    data=channel['schema'].encode())
    return DecoderFactory().decoder_for('cdr', schema)


@pytest.fixture
def view(ros_context, tmp_path):
    """(view node, publisher node, recorder, bag path), spinning in a thread."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from inv_bag.recorder_node import Recorder
    from inv_ros.spin import SpinThread
    from inv_view.view_topics import served_topics
    from inv_view.view_node import ViewNode

    node = ViewNode(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('gain', value=list(GAIN)),
        Parameter('envelope_steps', value=5), Parameter('region_rate', value=10.0),
        Parameter('region_grid', value=[21, 15]), Parameter('table_rows', value=3)])
    bag = tmp_path / 'view.mcap'
    rec = Recorder(context=ros_context, output=str(bag),
                   topics=[f'{t}:{ty}' for t, ty in served_topics(NS).items()]
                   + [f'{DIAG}:{DIAG_TYPE}'])
    pub = rclpy.create_node('suite_stub', namespace=NS, context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (node, rec, pub):
        ex.add_node(n)
    spin = SpinThread(ex).start()
    try:
        yield node, pub, rec, bag
    finally:
        spin.stop()
        for n in (pub, rec, node):
            n.destroy_node()


def _publishers(pub):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from inv_interfaces.msg import (Command, Decision, Measurement, SetpointAck, VoltageTruth)
    q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    return {'measurement': pub.create_publisher(Measurement, 'measurement', q),
            'truth': pub.create_publisher(VoltageTruth, 'truth', q),
            'command': pub.create_publisher(Command, 'command', q),
            'decisions': pub.create_publisher(Decision, 'decisions', q),
            'setpoint_ack': pub.create_publisher(SetpointAck, 'setpoint_ack', q)}


def test_protocol_client_sees_channels_schemas_live_values_and_no_write_access(view):
    from inv_core import PlantParams
    from inv_certificate import certify
    from inv_interfaces.msg import Decision, Measurement, SetpointAck, VoltageTruth
    from inv_view.derive import region_grid
    from inv_view.view_topics import served_topics

    node, pub, rec, bag = view
    pubs = _publishers(pub)
    c = Client(node.server.port)
    try:
        assert wait_until(lambda: (c.pump(0.1), len(c.channels) >= len(served_topics(NS)))[1],
                          timeout=10)
        # --- read-only: no capability that writes, calls or sets anything
        assert c.info is not None and c.info['op'] == 'serverInfo'
        caps = set(c.info.get('capabilities', []))
        assert not caps & FORBIDDEN, caps
        assert not c.info.get('supportedEncodings'), c.info
        # --- every served topic advertised once, with its ROS schema; nothing else
        chans = c.by_topic()
        assert set(chans) == set(served_topics(NS))
        for topic, type_name in served_topics(NS).items():
            ch = chans[topic]
            assert ch['schemaName'] == type_name and ch['encoding'] == 'cdr'
            assert ch['schemaEncoding'] == 'ros2msg'
            _decoder(ch)                         # a complete, parseable ros2msg text
        subs = c.subscribe_all()
        c.pump(0.3)
        for p in pubs.values():                  # the view (and the recorder) matched
            assert wait_until(lambda p=p: p.get_subscription_count() >= 2, timeout=10)

        # --- live values: measurements, truth (20 steps -> 4 envelope windows of 5)
        rng = np.random.default_rng(7)
        x0 = (1234.5, -321.0)
        u_vals = rng.uniform(100.0, 120.0, 20)
        vg_vals = rng.uniform(105.6, 114.4, 20)
        for k in range(20):
            m = Measurement(step=k, run_id=3, ts=1e-3, p=x0[0] + k, q=x0[1] - k, vg=vg_vals[k])
            pubs['measurement'].publish(m)
            pubs['truth'].publish(VoltageTruth(
                step=k, run_id=3, vg=vg_vals[k], u_mag=u_vals[k], u_min=104.5, u_max=115.5,
                violation=bool(u_vals[k] > 115.5 or u_vals[k] < 104.5),
                certificate_id='c1'))
        d = Decision(request_seq=1, p_ref_requested=900.0, q_ref_requested=100.0,
                     mode_requested='', dry_run=False, refused=False, admitted=False)
        d.certificate.mode = 'sampled'
        d.certificate.u_min_worst, d.certificate.u_max_worst = 105.0, 116.2
        d.certificate.margin_lower, d.certificate.margin_upper = 0.5, -0.7
        d.certificate.reason = 'rejected: test'
        pubs['decisions'].publish(d)
        pubs['decisions'].publish(Decision(request_seq=2, p_ref_requested=math.nan,
                                           refused=True, error='P_ref must be finite'))

        env_sub, reg_sub = subs[f'{NS}/view/u_envelope'], subs[f'{NS}/view/region']
        tab_sub, meas_sub = subs[f'{NS}/view/decisions_table'], subs[f'{NS}/measurement']

        def enough():
            c.pump(0.1)
            return (len(c.data.get(env_sub, [])) >= 4 and len(c.data.get(meas_sub, [])) >= 20
                    and len(c.data.get(tab_sub, [])) >= 2 and any(
                        _decoder(chans[f'{NS}/view/region'])(p).step == 19
                        for _, p in c.data.get(reg_sub, [])))
        assert wait_until(enough, timeout=15)

        meas = [_decoder(chans[f'{NS}/measurement'])(p) for _, p in c.data[meas_sub]]
        assert [m.step for m in meas[:20]] == list(range(20))
        assert np.allclose([m.p for m in meas[:20]], x0[0] + np.arange(20))
        assert np.allclose([m.vg for m in meas[:20]], vg_vals)

        envs = [_decoder(chans[f'{NS}/view/u_envelope'])(p) for _, p in c.data[env_sub]][:4]
        for i, e in enumerate(envs):
            w = slice(5 * i, 5 * i + 5)
            assert (e.first_step, e.last_step, e.samples) == (5 * i, 5 * i + 4, 5)
            assert e.u_hi == pytest.approx(u_vals[w].max()) and e.u_lo == pytest.approx(u_vals[w].min())
            assert e.vg_hi == pytest.approx(vg_vals[w].max()) and e.vg_lo == pytest.approx(vg_vals[w].min())
            assert e.u == pytest.approx(u_vals[5 * i + 4])
            assert e.violations == int(np.sum((u_vals[w] > 115.5) | (u_vals[w] < 104.5)))
            assert (e.u_min, e.u_max, e.vg_min, e.vg_max) == (104.5, 115.5, 105.6, 114.4)
            assert math.isnan(e.u_pred_lo)       # no acknowledged setpoint yet

        reg = next(r for r in (_decoder(chans[f'{NS}/view/region'])(p)
                               for _, p in c.data[reg_sub]) if r.step == 19)
        xs = (x0[0] + 19, x0[1] - 19)
        assert tuple(reg.x0) == pytest.approx(xs)
        pts = region_grid(21, 15)
        assert np.allclose(np.column_stack([reg.p, reg.q]), pts)
        params = PlantParams()
        ref = [certify(params, x, xs, GAIN, ts=1e-3, mode='sampled').admitted for x in pts]
        ref_st = [certify(params, x, xs, GAIN, ts=1e-3, mode='steady').admitted for x in pts]
        assert list(reg.one_step) == ref and list(reg.steady) == ref_st
        assert 0 < reg.one_step_count == sum(ref) < reg.steady_count == sum(ref_st)
        # outline: per P column, the extreme admitted Q (brute force)
        for j, p in enumerate(reg.column_p):
            qs = [x[1] for x, ok in zip(pts, ref) if ok and x[0] == p]
            if qs:
                assert (reg.one_step_q_lo[j], reg.one_step_q_hi[j]) == (min(qs), max(qs))
            else:
                assert math.isnan(reg.one_step_q_lo[j]) and math.isnan(reg.one_step_q_hi[j])

        tables = [_decoder(chans[f'{NS}/view/decisions_table'])(p) for _, p in c.data[tab_sub]]
        rows = tables[-1].rows
        assert [r.request_seq for r in rows] == [2, 1]
        assert [r.verdict for r in rows] == ['refused', 'rejected']
        assert rows[1].margin == pytest.approx(-0.7) and rows[0].reason == 'P_ref must be finite'

        # an acknowledged setpoint: its certificate's worst case appears in the envelope
        ack = SetpointAck(accepted=True, p_ref=500.0, q_ref=0.0, certificate_id='c2')
        ack.certificate.gain = list(GAIN)
        ack.certificate.u_min_worst, ack.certificate.u_max_worst = 106.25, 114.75
        pubs['setpoint_ack'].publish(ack)
        assert wait_until(lambda: (c.pump(0.05), node.units[0].in_force is not None)[1], timeout=10)
        n_env = len(c.data[env_sub])
        for k in range(20, 25):
            pubs['truth'].publish(VoltageTruth(step=k, run_id=3, vg=110.0, u_mag=110.0,
                                               u_min=104.5, u_max=115.5, certificate_id='c2'))
        assert wait_until(lambda: (c.pump(0.05), len(c.data[env_sub]) > n_env)[1], timeout=10)
        e = _decoder(chans[f'{NS}/view/u_envelope'])(c.data[env_sub][-1][1])
        assert (e.u_pred_lo, e.u_pred_hi, e.certificate_id) == (106.25, 114.75, 'c2')

        # --- the grid diagnostics: served once a publisher appears, decoded
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        dpub = pub.create_publisher(DiagnosticArray, DIAG, 10)
        sent = DiagnosticArray(status=[DiagnosticStatus(level=DiagnosticStatus.WARN,
                                                        name='adm: grid envelope',
                                                        hardware_id=NS, message='rate high')])

        def diag_seen():
            dpub.publish(sent)
            c.pump(0.1)
            ch = c.by_topic().get(DIAG)
            if ch is None:
                return False
            if 1000 not in c.data and not getattr(c, '_diag_sub', False):
                c.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                    {'id': 1000, 'channelId': ch['id']}]}))
                c._diag_sub = True
            return bool(c.data.get(1000))
        assert wait_until(diag_seen, timeout=20)
        ch = c.by_topic()[DIAG]
        assert ch['schemaName'] == DIAG_TYPE and ch['encoding'] == 'cdr'
        got_d = _decoder(ch)(c.data[1000][-1][1])
        assert [(x.level, x.hardware_id, x.message) for x in got_d.status] == [
            (1, NS, "rate high")]

        # --- a client that tries to write: advertise a channel on the setpoint topic and
        # publish on it, call a service, set a parameter. Nothing reaches ROS.
        got = []
        from inv_interfaces.msg import Setpoint
        pub.create_subscription(Setpoint, f'{NS}/setpoint', got.append, 10)
        c.ws.send(json.dumps({'op': 'advertise', 'channels': [
            {'id': 1, 'topic': f'{NS}/setpoint', 'encoding': 'cdr',
             'schemaName': 'inv_interfaces/msg/Setpoint'}]}))
        c.ws.send(b'\x01' + struct.pack('<I', 1) + b'\x00\x01\x00\x00' + b'\x00' * 64)
        c.ws.send(b'\x02' + struct.pack('<III', 1, 1, 3) + b'cdr' + b'\x00' * 8)
        c.ws.send(json.dumps({'op': 'setParameters', 'parameters': [
            {'name': '/inverter/view.port', 'value': 1}]}))
        c.pump(1.0)
        assert got == []
        assert pub.count_publishers(f'{NS}/setpoint') == 0
        assert node.get_parameter('port').value == 0
        # the server stays up and serving after the attempt
        n = len(c.data[meas_sub])
        pubs['measurement'].publish(Measurement(step=99, run_id=3, ts=1e-3))
        assert wait_until(lambda: (c.pump(0.05), len(c.data[meas_sub]) > n)[1], timeout=10)
    finally:
        c.close()

    # --- the recorder has every topic the layout refers to, with messages on each derived one
    from mcap.reader import make_reader
    rec.close()
    with open(bag, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        stats = summary.statistics.channel_message_counts
        recorded = {ch.topic: stats.get(cid, 0) for cid, ch in summary.channels.items()}
    from inv_view.layout import layout_topics
    used = layout_topics(json.loads(LAYOUT.read_text()))
    assert used <= set(recorded), used - set(recorded)
    for t in (f'{NS}/view/u_envelope', f'{NS}/view/region', f'{NS}/view/decisions_table'):
        assert recorded[t] > 0, (t, recorded)


def test_layout_refers_only_to_served_topics_and_matches_its_builder():
    from inv_view.layout import layout_json, layout_topics
    from inv_view.view_topics import served_topics
    text = LAYOUT.read_text()
    assert text == layout_json([NS]), 'layouts/inverter.json is stale: python -m inv_view.layout'
    used = layout_topics(json.loads(text))
    allowed = {**served_topics(NS), DIAG: DIAG_TYPE}      # /diagnostics once it appears
    assert used and used <= set(allowed), used - set(allowed)
    assert DIAG in used
    # every message path names a field of its topic's type (first field after the topic)
    import importlib
    import re
    served = allowed
    paths = set(re.findall(r'"(?:value|xValuePath|topicPath)": "(/[^"]+)"', text))
    assert paths
    for path in paths:
        topic = next(t for t in sorted(served, key=len, reverse=True) if path.startswith(t))
        rest = path[len(topic):]
        if not rest:
            continue
        field = re.match(r'\.([a-z_0-9]+)', rest).group(1)
        pkg, kind, name = served[topic].split('/')
        cls = getattr(importlib.import_module(f'{pkg}.{kind}'), name)
        assert field in cls.get_fields_and_field_types(), (path, served[topic])
    assert any('planned_q_hi' in p for p in paths)
    # each panel kind the issue asks for is there
    kinds = [p['panelType'] for p in _panels(json.loads(text))]
    assert kinds.count('Plot') >= 4 and 'Table' in kinds and 'RawMessages' in kinds
    # a fleet: one tab per namespace, each on its own topics only
    fleet = json.loads(layout_json(['/inv1', '/inv2']))
    assert [t['title'] for t in fleet['content']['tabs']] == ['/inv1', '/inv2']
    for tab in fleet['content']['tabs']:
        ns = tab['title']
        assert layout_topics(tab) <= set(served_topics(ns)) | {DIAG}


def _panels(o):
    if isinstance(o, dict):
        if o.get('type') == 'panel':
            yield o
        for v in o.values():
            yield from _panels(v)
    elif isinstance(o, list):
        for v in o:
            yield from _panels(v)


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def test_up_with_view_serves_every_topic_at_its_rate():
    """./run up --view's processes: a protocol client sees every topic the view advertises
    and decodes them; every measurement is forwarded (contiguous steps) and the envelope
    comes once per 20 truth steps, windows back to back."""
    from inv_bringup.up import node_commands, start, stop
    port = _free_port()
    procs = start(node_commands(gain=GAIN, ts=1e-3, mode='realtime', grid={'kind': 'sine'},
                                view=port))
    c = None
    try:
        def listening() -> bool:
            nonlocal c
            assert procs['view'].poll() is None, 'the view process died'
            try:
                c = Client(port)
            except OSError:
                return False
            return True
        assert wait_until(listening, timeout=30, period=0.3), 'the view never listened'
        assert wait_until(lambda: (c.pump(0.1), len(c.channels) >= 9)[1], timeout=20)
        assert not set(c.info.get('capabilities', [])) & FORBIDDEN
        subs = c.subscribe_all()
        chans = c.by_topic()
        need = [f'{NS}/measurement', f'{NS}/command', f'{NS}/truth', f'{NS}/view/u_envelope',
                f'{NS}/view/region']
        assert wait_until(lambda: (c.pump(0.2), all(len(c.data.get(subs[t], [])) >= 5
                                                    for t in need))[1], timeout=30)
        c.pump(2.0)
        assert all(p.poll() is None for p in procs.values()), 'a node process died'
    finally:
        if c is not None:
            c.close()
        codes = stop(procs)
    assert codes['view'] == 0, codes
    dec = {t: _decoder(chans[t]) for t in need}
    meas = [dec[need[0]](p).step for _, p in c.data[subs[need[0]]]]
    # (the simulator repeats step 0 until its subscribers are there, then steps)
    assert meas == sorted(meas) and meas[-1] > 500
    assert sorted(set(meas)) == list(range(meas[0], meas[-1] + 1)), 'a measurement was lost'
    envs = [dec[need[3]](p) for _, p in c.data[subs[need[3]]]]
    assert all(e.samples == 20 and e.last_step - e.first_step == 19 for e in envs[:-1])
    assert all(b.first_step == a.last_step + 1 for a, b in zip(envs, envs[1:]))
    # (U itself may leave the limits here: a late command under load is the plant's business)
    assert all(e.u_lo <= e.u <= e.u_hi and (e.u_min, e.u_max) == (104.5, 115.5) for e in envs)
    for _, p in c.data[subs[need[2]]]:
        t = dec[need[2]](p)
        assert t.u_min == 104.5 and t.u_max == 115.5
    regs = [dec[need[4]](p) for _, p in c.data[subs[need[4]]]]
    assert regs and all(0 < r.one_step_count <= r.steady_count for r in regs)


def test_a_taken_port_is_a_clear_error(ros_context):
    import socket
    from rclpy.parameter import Parameter
    from inv_view.view_node import ViewNode
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match=f'cannot serve the live view on 127.0.0.1:{port}'):
            ViewNode(context=ros_context, parameter_overrides=[Parameter('port', value=port)])


def test_up_view_and_record_commands():
    """./run up --view N --record: the view process on port N, reading the admission node's
    decisions topic, and the recorder taking the view's derived topics too."""
    from inv_bringup.suite import TOPICS
    from inv_bringup.up import node_commands
    from inv_view.view_topics import view_topics
    cmds = node_commands(gain=GAIN, ts=1e-3, view=9123, record='/tmp/x.mcap')
    view = cmds['view']
    assert view[1].endswith('inv_view/view_node') and 'port:=9123' in view
    decisions = next(t for t, ty in TOPICS.items() if ty.endswith('/Decision'))
    assert f'decisions_topic:={decisions}' in view
    rec = next(a for a in cmds['recorder'] if a.startswith('topics:='))
    for t, ty in {**TOPICS, **view_topics()}.items():
        assert f'"{t}:{ty}"' in rec
    assert 'view' not in node_commands(gain=GAIN, ts=1e-3)


def test_region_carries_the_planned_region_from_its_own_state(ros_context):
    """view/region's plan map (background worker): from the measured state it names,
    one step <= planned <= steady on the evaluated points, each steady-only point planned
    exactly when plan_transition (called here) finds a plan within plan_max_steps, and the
    planned outline is the brute-force one; decoded by a protocol client."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from inv_certificate.plan import plan_transition
    from inv_core import PlantParams
    from inv_interfaces.msg import Measurement
    from inv_ros.spin import SpinThread
    from inv_view.derive import region_grid
    from inv_view.view_node import ViewNode

    node = ViewNode(context=ros_context, parameter_overrides=[
        Parameter('port', value=0), Parameter('gain', value=list(GAIN)),
        Parameter('region_rate', value=10.0), Parameter('region_grid', value=[21, 15]),
        Parameter('plan_rate', value=10.0), Parameter('plan_duty', value=1.0),
        Parameter('plan_stride', value=1), Parameter('plan_max_steps', value=10)])
    pub = rclpy.create_node('suite_stub', namespace=NS, context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (node, pub):
        ex.add_node(n)
    spin = SpinThread(ex).start()
    c = Client(node.server.port)
    x0 = (1234.5, -321.0)
    try:
        mp = pub.create_publisher(Measurement, 'measurement',
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        assert wait_until(lambda: (c.pump(0.1), len(c.channels) >= 9)[1], timeout=10)
        subs = c.subscribe_all()
        assert wait_until(lambda: mp.get_subscription_count() >= 1, timeout=10)
        mp.publish(Measurement(step=7, run_id=1, ts=1e-3, p=x0[0], q=x0[1], vg=110.0))
        chan = c.by_topic()[f'{NS}/view/region']
        dec = _decoder(chan)
        found = []

        def planned():
            c.pump(0.1)
            found[:] = [r for r in (dec(p) for _, p in c.data.get(subs[chan['topic']], []))
                        if len(r.plan_evaluated) and r.plan_step == 7]
            return bool(found)
        # the planned region is a few hundred plan searches: on a loaded machine minutes, so
        # the bound is generous (the wait ends at the event)
        assert wait_until(planned, timeout=180), 'no planned region from step 7'
    finally:
        c.close()
        spin.stop()
        pub.destroy_node()
        node.destroy_node()
    r = found[-1]
    assert tuple(r.plan_x0) == x0 and tuple(r.x0) == x0
    assert all(math.isnan(v) for v in r.plan_reference)      # no setpoint in force: at rest
    pts = region_grid(21, 15)
    assert np.allclose(np.column_stack([r.p, r.q]), pts)
    ev, pl = np.array(r.plan_evaluated), np.array(r.planned)
    one, st = np.array(r.one_step), np.array(r.steady)
    assert ev.all()                                           # stride 1: every point
    assert np.all(pl[one]) and not np.any(pl & ~st)           # one step <= planned <= steady
    assert r.plan_one_step_count == one.sum() < r.planned_count == pl.sum() < st.sum()
    assert r.plan_evaluated_count == len(pts) and r.plan_compute_time_s > 0
    params = PlantParams()
    for i in np.flatnonzero(st & ~one):
        p = plan_transition(params, pts[i], x0, GAIN, ts=1e-3, max_steps=10, suggest=False)
        assert bool(pl[i]) == (p.admitted and p.duration_steps <= 10), (pts[i], p.status)
    for j, pc in enumerate(r.column_p):
        qs = [q for (pp, q), ok in zip(pts, pl) if ok and pp == pc]
        if qs:
            assert (r.planned_q_lo[j], r.planned_q_hi[j]) == (min(qs), max(qs))
        else:
            assert math.isnan(r.planned_q_lo[j]) and math.isnan(r.planned_q_hi[j])

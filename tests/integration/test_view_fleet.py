"""The fleet's one live view as a client of the Foxglove protocol sees it.

An in-process fleet of three different inverters (``scenarios/fleet3.yaml``, lockstep,
:class:`inv_bringup.fleet_suite.FleetSuite`) and the view node started with the argv that
``./run up --fleet FLEET --view`` uses (:func:`inv_bringup.fleet_up.fleet_view_command`:
namespaces, plants, gains and decisions topics from the fleet file). A protocol client
(``websockets``) must see every inverter's channels, named with its namespace, and decode
live messages on each; the derived topics must use that inverter's own plant and gain
(checked against ``certify`` with the fleet file's values, which differ per inverter).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from waiting import wait_until

pytest.importorskip('websockets')
rclpy = pytest.importorskip('rclpy')

from test_view import FORBIDDEN, Client, _decoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET3 = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'


def test_fleet_commands_with_view_serve_and_record_every_inverter():
    from inv_bringup.fleet_up import fleet_commands, fleet_view_topics
    from inv_bringup.names import suite_names
    from inv_fleet import load_fleet
    from inv_view.view_topics import view_topics
    fleet = load_fleet(FLEET3)
    cmds = fleet_commands(fleet, FLEET3, record='/tmp/f.mcap', view=9124)
    view = cmds['view']
    assert view[1].endswith('inv_view/view_node') and 'port:=9124' in view
    assert 'namespaces:=/inv1,/inv2,/inv3' in view
    for s in fleet.inverters:
        assert f'ns.{s.name}.plant.l:={s.params.l!r}' in view
        assert f'ns.{s.name}.decisions_topic:={suite_names(s.namespace)["decisions"]}' in view
    rec = next(a for a in cmds['recorder'] if a.startswith('topics:='))
    want = {'/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
    for s in fleet.inverters:
        want.update(view_topics(s.namespace))
    assert want == fleet_view_topics(fleet)
    for t, ty in want.items():
        assert f'"{t}:{ty}"' in rec
    assert 'view' not in fleet_commands(fleet, FLEET3)
    assert '/inv1/view/region' not in ''.join(fleet_commands(fleet, FLEET3, record='/x.mcap')
                                               ['recorder'])


def test_one_view_serves_every_inverter_of_the_fleet(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from inv_bringup.fleet_suite import FleetSuite
    from inv_bringup.fleet_up import fleet_view_command
    from inv_certificate import achievable_mask
    from inv_ros.spin import SpinThread
    from inv_view.derive import region_grid
    from inv_view.layout import layout_json, layout_topics
    from inv_view.view_topics import served_topics
    from inv_view.view_node import ViewNode

    fs = FleetSuite(FLEET3, context=ros_context)
    fleet = fs.fleet
    argv = fleet_view_command(fleet, 0)
    node = spin = c = None
    try:
        node = ViewNode(context=ros_context, namespace='/fleet', cli_args=argv[
            argv.index('--ros-args'):] + ['-p', 'region_rate:=10.0', '-p', 'region_grid:=[21,15]',
                                          '-p', 'plan_rate:=10.0', '-p', 'plan_duty:=1.0'])
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        spin = SpinThread(ex).start()
        want = {}
        for s in fleet.inverters:
            want.update(served_topics(s.namespace))
        c = Client(node.server.port)
        assert wait_until(lambda: (c.pump(0.1), set(want) <= set(c.by_topic()))[1], timeout=20)
        assert not set(c.info.get('capabilities', [])) & FORBIDDEN
        chans = c.by_topic()
        for t, ty in want.items():
            assert chans[t]['schemaName'] == ty and chans[t]['encoding'] == 'cdr'
        subs = c.subscribe_all()
        c.pump(0.5)
        meas_sub = {s.name: subs[f'{s.namespace}/measurement'] for s in fleet.inverters}
        for sim, _c, _a in fs.suites.values():      # the view is matched on measurement
            assert wait_until(lambda sim=sim: sim._pub_meas.get_subscription_count() >= 4,
                              timeout=20)
        fs.run_to(200)
        per_ns = ['measurement', 'command', 'truth', 'view/u_envelope', 'view/region']

        def enough():
            c.pump(0.1)
            return all(len(c.data.get(subs[f'{s.namespace}/{t}'], [])) >= 3
                       for s in fleet.inverters for t in per_ns) and all(
                any(_decoder(chans[f'{s.namespace}/view/region'])(p).step == 200
                    for _, p in c.data.get(subs[f'{s.namespace}/view/region'], []))
                for s in fleet.inverters)
        assert wait_until(enough, timeout=60)
        # a dry-run fleet dispatch: every inverter's admission decides its share
        resp = fs.request(1500.0, 0.0, dry_run=True)
        assert not resp.refused, resp.error
        shares = {sh.name: sh for sh in resp.shares}
        assert set(shares) == set(fleet.names) and all(sh.answered for sh in shares.values())
        assert wait_until(lambda: (c.pump(0.1), all(
            c.data.get(subs[f'{s.namespace}/{t}']) for s in fleet.inverters
            for t in ('decisions', 'view/decisions_table')))[1], timeout=30)
        # /diagnostics (every admission publishes it) is served once, when it appears
        assert wait_until(lambda: (c.pump(0.1), '/diagnostics' in c.by_topic())[1], timeout=20)
        # the fleet's layout (one tab per inverter) names only advertised topics
        lay = json.loads(layout_json([s.namespace for s in fleet.inverters]))
        assert layout_topics(lay) <= set(c.by_topic())
        assert [t['title'] for t in lay['content']['tabs']] == ['/inv1', '/inv2', '/inv3']
    finally:
        if c is not None:
            c.close()
        if spin is not None:
            spin.stop()
        if node is not None:
            node.destroy_node()
        fs.close()

    pts = region_grid(21, 15)
    for s in fleet.inverters:
        ns = s.namespace
        dec = {t: _decoder(chans[f'{ns}/{t}']) for t in per_ns}
        meas = [dec['measurement'](p) for _, p in c.data[meas_sub[s.name]]]
        steps = [m.step for m in meas]
        assert steps == sorted(steps) and steps[-1] >= 200
        cmd = [dec['command'](p) for _, p in c.data[subs[f'{ns}/command']]]
        assert cmd and all(math.isfinite(m.u_p) for m in cmd)
        truth = [dec['truth'](p) for _, p in c.data[subs[f'{ns}/truth']]]
        assert {(t.u_min, t.u_max) for t in truth} == {(s.params.u_min, s.params.u_max)}
        envs = [dec['view/u_envelope'](p) for _, p in c.data[subs[f'{ns}/view/u_envelope']]]
        for e in envs:          # this inverter's own limits and V_G bounds (they differ)
            assert (e.u_min, e.u_max) == (s.params.u_min, s.params.u_max)
            assert (e.vg_min, e.vg_max) == (s.params.vg_min, s.params.vg_max)
            assert e.u_lo <= e.u <= e.u_hi
        r = next(r for r in (dec['view/region'](p) for _, p in
                             c.data[subs[f'{ns}/view/region']]) if r.step == 200)
        m200 = next(m for m in meas if m.step == 200)
        assert tuple(r.x0) == (m200.p, m200.q)
        assert tuple(r.gain) == pytest.approx(np.ravel(s.gain))
        ref = achievable_mask(s.params, pts, tuple(r.x0), s.gain, ts=fleet.ts, mode='sampled')
        ref_st = achievable_mask(s.params, pts, tuple(r.x0), s.gain, ts=fleet.ts, mode='steady')
        assert list(r.one_step) == ref.tolist() and list(r.steady) == ref_st.tolist()
        d = _decoder(chans[f'{ns}/decisions'])(c.data[subs[f'{ns}/decisions']][-1][1])
        assert (d.p_ref_requested, d.q_ref_requested) == (shares[s.name].p_ref,
                                                          shares[s.name].q_ref)
        assert d.dry_run and d.admitted == shares[s.name].admitted
        tab = _decoder(chans[f'{ns}/view/decisions_table'])(
            c.data[subs[f'{ns}/view/decisions_table']][-1][1])
        row = tab.rows[0]
        assert (row.p_ref, row.q_ref) == (shares[s.name].p_ref, shares[s.name].q_ref)
        assert row.verdict == ('dry-run' if shares[s.name].admitted else 'rejected')
    # the three inverters' regions differ (different plants): a shared plant would not
    counts = {s.name: next(dec_r.steady_count for dec_r in (
        _decoder(chans[f'{s.namespace}/view/region'])(p)
        for _, p in c.data[subs[f'{s.namespace}/view/region']]) if dec_r.step == 200)
        for s in fleet.inverters}
    assert len(set(counts.values())) > 1, counts

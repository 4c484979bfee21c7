"""The dispatcher against three in-process suites in three namespaces (no launch).

Each suite (simulator in lockstep, controller, admission) lives in ``/<name>``
of ``scenarios/fleet3.yaml`` (three different plants); the dispatcher spins on
its own executor (its service waits for the admissions, which must keep
spinning). Every share the dispatcher reports is re-certified here with
``certify`` from the measured state, and the inverters' own admissions must
have admitted it.
"""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402

from inv_certificate import certify  # noqa: E402
from inv_fleet import load_fleet  # noqa: E402
from inv_interfaces.srv import RequestFleet  # noqa: E402
from inv_ros.cdr import MEASUREMENT  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET3 = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'
HOLD_STEP = 40


def _plant(spec):
    return [Parameter(f'plant.{k}', value=float(v)) for k, v in spec.params.as_dict().items()]


class FleetHarness:
    """Simulator, controller, admission per inverter of a fleet, one executor; the
    dispatcher (optional) on a second executor; an operator node to call it."""

    def __init__(self, context, fleet_file, *, skip=(), dispatcher_params=()):
        from inv_admission.admission_node import AdmissionNode
        from inv_controller.controller_node import ControllerNode
        from inv_fleet.dispatcher_node import DispatcherNode
        from inv_sim.sim_node import SimNode
        from rclpy.experimental import EventsExecutor

        self.fleet = load_fleet(fleet_file)
        self.context = context
        self.nodes, self.suites = [], {}
        self.spins = []
        try:
            for s in self.fleet.inverters:
                if s.name in skip:
                    continue
                ns = s.namespace
                plant = _plant(s)
                common = plant + [Parameter('ts', value=self.fleet.ts),
                                  Parameter('gain', value=list(s.gain))]
                ctl = ControllerNode(context=context, namespace=ns, parameter_overrides=common + [
                    Parameter('hold_ref', value=list(s.hold))])
                # today's admission node uses absolute /inverter/... names: remap them
                adm = AdmissionNode(
                    context=context, namespace=ns,
                    cli_args=['--ros-args',
                              '-r', f'/inverter/measurement:={ns}/measurement',
                              '-r', f'/inverter/setpoint_ack:={ns}/setpoint_ack',
                              '-r', f'/inverter/setpoint:={ns}/setpoint'],
                    parameter_overrides=common + [
                        Parameter('hold_ref', value=list(s.hold)),
                        Parameter('max_measurement_age', value=3600.0),
                        Parameter('fleet_reservations', value=True),
                        Parameter('controller_node', value=f'{ns}/controller')])
                grid = [Parameter(f'grid.{k}', value=v) for k, v in s.grid.items()]
                sim = SimNode(context=context, namespace=ns, parameter_overrides=plant + grid + [
                    Parameter('ts', value=self.fleet.ts), Parameter('mode', value='lockstep'),
                    Parameter('x0', value=list(s.x0)),
                    Parameter('allow_restart', value=True),
                    Parameter('stop_at_step', value=0)])
                self.nodes += [ctl, adm, sim]
                self.suites[s.name] = (sim, ctl, adm)
            self.operator = rclpy.create_node('operator', namespace='/fleet_test', context=context)
            self.nodes.append(self.operator)
            self.dispatcher = DispatcherNode(context=context, parameter_overrides=[
                Parameter('fleet_file', value=str(fleet_file)),
                Parameter('max_measurement_age', value=3600.0)] + list(dispatcher_params))
            ex = EventsExecutor(context=context)
            for n in self.nodes:
                ex.add_node(n)
            self.spins.append(SpinThread(ex, name='fleet-suites').start())
            from rclpy.executors import SingleThreadedExecutor
            ex2 = SingleThreadedExecutor(context=context)
            ex2.add_node(self.dispatcher)
            self.spins.append(SpinThread(ex2, name='fleet-dispatcher').start())
            self.client = self.operator.create_client(RequestFleet, '/fleet/request_fleet')
            # every measurement publisher matched (controller, admission, dispatcher), then go
            sims = [v[0] for v in self.suites.values()]
            if not wait_until(lambda: all(sm._pub_meas.get_subscription_count() >= 3
                                          for sm in sims), timeout=30.0):
                raise TimeoutError('the fleet graph did not match within 30 s')
            for sm in sims:
                res = sm.set_parameters([Parameter('stop_at_step', value=HOLD_STEP)])[0]
                if not res.successful:
                    raise ValueError(res.reason)
        except BaseException:
            self.close()
            raise

    def held(self) -> bool:
        """Every simulator paused at HOLD_STEP, its admission and the dispatcher saw it."""
        for name, (sim, _c, adm) in self.suites.items():
            lt = adm.core.latest
            if not (sim.paused and lt is not None and lt.step == HOLD_STEP):
                return False
            data = self.dispatcher._latest.get(name)
            if data is None or MEASUREMENT.decode(data)[2][0] != HOLD_STEP:
                return False
        return True

    def request(self, p, q, *, mode='', dry_run=True, plan=False, timeout=30.0):
        assert self.client.wait_for_service(timeout_sec=timeout)
        req = RequestFleet.Request(p_total=float(p), q_total=float(q), mode=mode,
                                   dry_run=dry_run, plan=plan)
        if not dry_run:                  # applied: signed by the test's operator key
            from inv_auth.signed import FleetRequestFields, sign_message
            from inv_bringup.suite import _keyset
            sign_message(req, _keyset(os.environ['INV_KEYS_DIR'])[0].operator, FleetRequestFields,
                         '/fleet')
        fut = self.client.call_async(req)
        done = threading.Event()
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(timeout), 'no answer from the dispatcher'
        return fut.result()

    def close(self):
        for sp in reversed(self.spins):
            sp.stop(timeout=5.0)
        d = getattr(self, 'dispatcher', None)
        if d is not None:
            d.destroy_node()
        for n in self.nodes:
            n.destroy_node()


@pytest.fixture
def harness(ros_context):
    h = FleetHarness(ros_context, FLEET3)
    try:
        assert wait_until(h.held, timeout=60.0), 'the suites did not reach the hold step'
        yield h
    finally:
        h.close()


def _check_shares_independently(h, r):
    """Every share re-certified here from the state the dispatcher says it used."""
    assert [s.name for s in r.shares] == list(h.fleet.names)
    for s in r.shares:
        spec = h.fleet.get(s.name)
        adm = h.suites[s.name][2]
        # the state used is the held measurement (what that inverter's admission saw too)
        assert s.measurement_step == HOLD_STEP
        np.testing.assert_allclose([s.x0_p, s.x0_q], adm.core.latest.x, rtol=0, atol=1e-9)
        c = certify(spec.params, [s.p_ref, s.q_ref], [s.x0_p, s.x0_q], spec.gain,
                    ts=h.fleet.ts, mode='sampled')
        assert c.admitted, (s.name, c.reason)
        assert math.isclose(s.margin, min(c.margin_lower, c.margin_upper), abs_tol=1e-9)
        assert s.answered and s.admitted, (s.name, s.error)
        assert s.certificate.admitted and s.certificate.mode == 'sampled'
        np.testing.assert_allclose(s.certificate.x_ref, [s.p_ref, s.q_ref])


def test_dry_run_split_is_certified_by_every_admission(harness):
    h = harness
    r = h.request(2400.0, -150.0)
    assert not r.refused, r.error
    assert r.achievable and not r.applied, r.reason
    assert len(r.shares) == 3
    total = np.sum([[s.p_ref, s.q_ref] for s in r.shares], axis=0)
    np.testing.assert_allclose(total, [2400.0, -150.0], atol=1e-6)
    _check_shares_independently(h, r)
    assert math.isclose(r.min_margin, min(s.margin for s in r.shares), abs_tol=1e-12)
    assert r.has_bound and r.bound >= r.min_margin - 1e-6
    # different plants get different shares (the split is not the equal split)
    assert np.ptp([s.p_ref for s in r.shares]) > 1.0
    # the current total is the sum of the held states
    x0 = np.sum([[s.x0_p, s.x0_q] for s in r.shares], axis=0)
    np.testing.assert_allclose([r.current_p, r.current_q], x0, atol=1e-9)


def test_unachievable_total_reports_the_largest_on_the_segment(harness):
    h = harness
    r = h.request(30000.0, 0.0)
    assert not r.refused, r.error
    assert not r.achievable
    assert 0.0 < r.alpha < 1.0
    cur = np.array([r.current_p, r.current_q])
    got = np.array([r.p_total, r.q_total])
    np.testing.assert_allclose(got, cur + r.alpha * (np.array([30000.0, 0.0]) - cur), atol=1e-6)
    total = np.sum([[s.p_ref, s.q_ref] for s in r.shares], axis=0)
    np.testing.assert_allclose(total, got, atol=1e-6)
    assert r.binding and set(r.binding) <= set(h.fleet.names)
    assert 'not achievable' in r.reason
    _check_shares_independently(h, r)
    # a little further along the segment, the dispatcher's own search finds nothing certified
    r2 = h.request(*(cur + min(1.0, r.alpha * 1.2 + 0.02) * (np.array([30000.0, 0.0]) - cur)))
    assert not r2.achievable


@pytest.mark.parametrize('kwargs, words', [
    (dict(p=float('nan'), q=0.0), 'finite'),
    (dict(p=1e12, q=0.0), 'at most'),
    (dict(p=1000.0, q=0.0, mode='paper'), 'sampled only'),
    (dict(p=float('inf'), q=0.0, plan=True), 'finite'),
])
def test_bad_requests_are_refused_and_the_node_stays_up(harness, kwargs, words):
    h = harness
    p, q = kwargs.pop('p'), kwargs.pop('q')
    r = h.request(p, q, **kwargs)
    assert r.refused and words in r.error, r.error
    assert not r.shares
    ok = h.request(1500.0, 0.0)
    assert not ok.refused and ok.achievable, ok.error or ok.reason


def test_missing_inverter_is_named(ros_context, tmp_path):
    """The fleet file names an inverter whose suite never started: refused, named."""
    data = yaml.safe_load(FLEET3.read_text())
    data['fleet']['inverters'].append({'name': 'inv9'})
    f = tmp_path / 'fleet_missing.yaml'
    f.write_text(yaml.safe_dump(data))
    h = FleetHarness(ros_context, f, skip=('inv9',))
    try:
        assert wait_until(h.held, timeout=60.0)
        r = h.request(1500.0, 0.0)
        assert r.refused and 'inv9' in r.error and 'no measurement' in r.error, r.error
        for name in ('inv1', 'inv2', 'inv3'):
            assert name not in r.error
    finally:
        h.close()


def test_admission_gone_is_a_timeout_with_the_reason(ros_context):
    h = FleetHarness(ros_context, FLEET3, dispatcher_params=[
        Parameter('call_timeout', value=1.0)])
    try:
        assert wait_until(h.held, timeout=60.0)
        # inv3's admission stops answering (a hung process: its node alive and in the graph,
        # not spun; its measurement is still there). Destroying the node instead waits on the
        # DDS graph forgetting its service, seen here to take over 60 s now and then.
        adm = h.suites['inv3'][2]
        h.spins[0].executor.remove_node(adm)
        r = h.request(1500.0, 0.0)
        assert not r.refused, r.error
        assert not r.achievable
        bad = {s.name: s for s in r.shares}
        assert not bad['inv3'].answered and 'timeout' in bad['inv3'].error
        assert bad['inv1'].admitted and bad['inv2'].admitted
        assert 'inv3' in r.reason
    finally:
        h.close()


# ---------------------------------------------------------------- two-phase commit
SWITCH_STEPS = 30          # lockstep barrier: switch at HOLD_STEP + 30, one common step


class CommandLog:
    """Every command of every inverter (raw CDR, decoded here): step, p_ref, q_ref, id."""

    def __init__(self, h):
        from inv_interfaces.msg import Command
        from inv_ros.cdr import COMMAND
        self.by = {n: [] for n in h.fleet.names}
        self._lock = threading.Lock()
        for s in h.fleet.inverters:
            def cb(data, name=s.name):
                stamp, _f, v, cid = COMMAND.decode(data)
                with self._lock:
                    self.by[name].append((int(v[0]), int(v[1]), float(v[7]), float(v[8]), cid,
                                          stamp))
            h.operator.create_subscription(Command, f'{s.namespace}/command', cb, 1000,
                                           raw=True)

    def at(self, name, step, run_id=None):
        with self._lock:
            rows = [r for r in self.by[name] if r[0] == step and
                    (run_id is None or r[1] == run_id)]
        return rows[-1] if rows else None


def _run_all_to(h, step):
    for sim, _c, adm in h.suites.values():
        res = sim.set_parameters([Parameter('stop_at_step', value=int(step))])[0]
        assert res.successful, res.reason
    assert wait_until(lambda: all(sim.paused and adm.core.latest.step == step
                                  for sim, _c, adm in h.suites.values()), timeout=60.0)


@pytest.fixture
def commit_harness(ros_context):
    h = FleetHarness(ros_context, FLEET3, dispatcher_params=[
        Parameter('switch_steps', value=SWITCH_STEPS)])
    try:
        log = CommandLog(h)
        assert wait_until(h.held, timeout=60.0), 'the suites did not reach the hold step'
        yield h, log
    finally:
        h.close()


def test_commit_applies_every_share_at_one_common_step(commit_harness):
    h, log = commit_harness
    r = h.request(2400.0, -150.0, dry_run=False)
    assert not r.refused, r.error
    assert r.applied and r.achievable, r.reason
    assert 'committed' in r.reason
    _check_shares_independently(h, r)
    switch = HOLD_STEP + SWITCH_STEPS
    for s in r.shares:
        adm = h.suites[s.name][2]
        # the admission's reservation certified the share from its prediction at the switch
        assert s.certificate.start_step == switch
        assert adm.reservations.held.state == 'committed'
        assert adm.core.ref_at(switch) == (s.p_ref, s.q_ref)
        assert adm.core.ref_at(switch - 1) == tuple(h.fleet.get(s.name).hold)
    _run_all_to(h, switch + 10)
    # the first command under the new share is the switch step's, at every inverter: the
    # skew of the applied shares is 0 steps behind the lockstep barrier
    for s in r.shares:
        before, first = log.at(s.name, switch - 1), log.at(s.name, switch)
        assert before is not None and first is not None
        assert (before[2], before[3]) == tuple(h.fleet.get(s.name).hold)
        assert (first[2], first[3]) == (s.p_ref, s.q_ref), s.name
        assert first[4] == s.certificate.id                    # the reservation's certificate
    # the simulators' truth (U from the plant itself): no violation under the shares
    for name, (sim, _c, _a) in h.suites.items():
        assert sim.sim.step == switch + 11 and sim.sim.violation_count == 0, name


def test_refusal_at_commit_rolls_every_other_inverter_back(commit_harness):
    from inv_admission.reservation import Reply
    h, log = commit_harness
    adm2 = h.suites['inv2'][2]
    adm2.reservations.commit = lambda txn, now: Reply(False, 'injected refusal at commit',
                                                      state='aborted', txn_id=txn)
    r = h.request(2400.0, -150.0, dry_run=False)
    assert not r.refused, r.error
    assert not r.applied and not r.achievable
    assert 'compensated' in r.reason, r.reason
    sh = {s.name: s for s in r.shares}
    assert 'injected refusal' in sh['inv2'].error and not sh['inv2'].admitted
    switch = HOLD_STEP + SWITCH_STEPS
    # inv2 never got its share; inv1 and inv3 are asked back to their previous setpoints,
    # each return certified and scheduled after the switch step (the share's entry)
    assert adm2.core.ref_at(switch + 50) == tuple(h.fleet.get('inv2').hold)
    restore = {}
    for name in ('inv1', 'inv3'):
        adm = h.suites[name][2]
        entries = adm.core.schedule.entries
        assert [e[1] for e in entries][-2:] == [(sh[name].p_ref, sh[name].q_ref),
                                                tuple(h.fleet.get(name).hold)]
        restore[name] = entries[-1][0]
        assert restore[name] > switch
    _run_all_to(h, max(restore.values()) + 5)
    for name in ('inv1', 'inv3'):
        hold = tuple(h.fleet.get(name).hold)
        first = log.at(name, switch)
        assert (first[2], first[3]) == (sh[name].p_ref, sh[name].q_ref)
        back = log.at(name, restore[name])
        assert (back[2], back[3]) == hold and back[4] != '', name
    for step in range(switch - 1, max(restore.values()) + 5):
        row = log.at('inv2', step)
        assert (row[2], row[3]) == tuple(h.fleet.get('inv2').hold)


def test_refusal_at_prepare_aborts_and_applies_nothing(commit_harness):
    h, log = commit_harness
    # inv3's admission has a controller gain change pending: it refuses to reserve
    h.suites['inv3'][2].core.on_gain_requested([0.02, 0.09, 0.09, 0.3])
    r = h.request(2400.0, -150.0, dry_run=False)
    assert not r.refused and not r.applied, r.reason
    assert 'aborted' in r.reason
    sh = {s.name: s for s in r.shares}
    assert 'gain change' in sh['inv3'].error
    for name, (_s, _c, adm) in h.suites.items():
        assert not adm.core.schedule.entries, name
        assert adm.reservations.held is None or adm.reservations.held.state != 'committed'


def test_commit_after_a_simulator_restart_uses_the_new_run(commit_harness):
    from std_srvs.srv import Trigger
    h, log = commit_harness
    sim2, _c, adm2 = h.suites['inv2']
    old_run = sim2.sim.run_id
    res = sim2.set_parameters([Parameter('stop_at_step', value=HOLD_STEP)])[0]
    assert res.successful
    cli = h.operator.create_client(Trigger, '/inv2/sim/restart')
    assert cli.wait_for_service(timeout_sec=10.0)
    done = threading.Event()
    fut = cli.call_async(Trigger.Request())
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(10.0) and fut.result().success
    new_run = sim2.sim.run_id
    assert new_run != old_run
    assert wait_until(lambda: adm2.core.latest.run_id == new_run and h.held(), timeout=60.0)
    r = h.request(2400.0, -150.0, dry_run=False)
    assert r.applied, r.reason
    sh = {s.name: s for s in r.shares}
    assert sh['inv2'].run_id == new_run
    switch = HOLD_STEP + SWITCH_STEPS
    _run_all_to(h, switch + 2)
    first = log.at('inv2', switch, run_id=new_run)
    assert (first[2], first[3]) == (sh['inv2'].p_ref, sh['inv2'].q_ref)


def test_dispatcher_killed_between_prepare_and_commit_then_restarted(ros_context, monkeypatch):
    """The dispatcher dies with every inverter reserved and no COMMIT sent; nothing is
    applied; a new dispatcher finds the dead transaction's reservations by STATUS and
    aborts them (long before their deadline), and its own commit then succeeds."""
    from inv_fleet import commit as tpc
    from inv_fleet.dispatcher_node import DispatcherNode
    from rclpy.executors import SingleThreadedExecutor

    h = FleetHarness(ros_context, FLEET3, dispatcher_params=[
        Parameter('switch_steps', value=SWITCH_STEPS),
        Parameter('commit_timeout', value=40.0), Parameter('commit_lead', value=45.0)])
    try:
        log = CommandLog(h)
        assert wait_until(h.held, timeout=60.0)
        prepared = threading.Event()
        real = tpc.Transaction.on_reply

        def no_commit(self, *a, **kw):         # the dispatcher "dies" before its COMMITs
            acts = real(self, *a, **kw)
            if any(x.op == tpc.COMMIT for x in acts):
                prepared.set()
                return []
            return acts
        monkeypatch.setattr(tpc.Transaction, 'on_reply', no_commit)
        result = {}
        th = threading.Thread(target=lambda: result.setdefault(
            'r', h.request(2400.0, -150.0, dry_run=False, timeout=120.0)), daemon=True)
        th.start()
        assert prepared.wait(60.0), 'the reservations were not all made'
        dead = {name: adm.reservations.held for name, (_s, _c, adm) in h.suites.items()}
        assert all(r is not None and r.state == 'reserved' for r in dead.values())
        txn_dead = {r.txn_id for r in dead.values()}
        assert len(txn_dead) == 1
        txn_dead = txn_dead.pop()
        # kill: stop its executor and destroy it (its in-flight transaction is abandoned)
        h.dispatcher._stopping.set()
        h.spins[1].stop(timeout=10.0)
        h.dispatcher.destroy_node()
        th.join(10.0)
        monkeypatch.setattr(tpc.Transaction, 'on_reply', real)
        for name, (_s, _c, adm) in h.suites.items():
            assert not adm.core.schedule.entries, name        # nothing was applied
            assert adm.reservations.held.state == 'reserved'  # still held: deadline far
        # restart
        d2 = DispatcherNode(context=ros_context, parameter_overrides=[
            Parameter('fleet_file', value=str(FLEET3)),
            Parameter('max_measurement_age', value=3600.0),
            Parameter('switch_steps', value=SWITCH_STEPS), Parameter('recovery_delay', value=0.2)])
        h.dispatcher = d2
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(d2)
        h.spins[1] = SpinThread(ex, name='fleet-dispatcher-2').start()
        assert wait_until(lambda: d2.recovery['done'], timeout=30.0), d2.recovery
        assert d2.recovery['unknown'] == [txn_dead]
        for name, (_s, _c, adm) in h.suites.items():
            assert adm.reservations.held.state == 'aborted', name
            assert d2.recovery['results'][f'{name}:abort:{txn_dead}'] == 'ok'
            assert not adm.core.schedule.entries, name
        # the inverters stayed on their certified hold setpoints through all of this
        _run_all_to(h, HOLD_STEP + 5)
        for name in h.fleet.names:
            for step in range(HOLD_STEP, HOLD_STEP + 5):
                row = log.at(name, step)
                assert (row[2], row[3]) == tuple(h.fleet.get(name).hold), (name, step)
        # a new dispatch through the restarted dispatcher succeeds
        r = h.request(2400.0, -150.0, dry_run=False)
        assert r.applied, r.reason
        for s in r.shares:
            adm = h.suites[s.name][2]
            assert adm.reservations.held.state == 'committed'
            assert adm.reservations.held.txn_id != txn_dead
    finally:
        h.close()


def _plan_total(h):
    """A total P whose one-step split the dispatch core does not find but whose steady
    split it plans (scanned from the held states, so the test does not depend on them)."""
    from inv_fleet.dispatch import dispatch
    x0s = np.array([h.suites[n][2].core.latest.x for n in h.fleet.names])
    for p in np.arange(3000.0, 12000.0, 250.0):
        one = dispatch(h.dispatcher.model, x0s, [p, 0.0], bound=False)
        if one.achievable:
            continue
        d = dispatch(h.dispatcher.model, x0s, [p, 0.0], bound=False, plan=True)
        if d.achievable and 'planned' in d.plan_status:
            return float(p), x0s
    pytest.fail('no total that needs plans found in the scan')


def test_dry_run_with_plans_every_share_direct_or_planned(harness):
    """plan=true: a total no one-step split reaches, split by steady margins; every share
    is certified in one step or planned, by the dispatcher and by its own admission."""
    h = harness
    p, x0s = _plan_total(h)
    no_plan = h.request(p, 0.0)
    assert not no_plan.refused and not no_plan.achievable, no_plan.reason
    r = h.request(p, 0.0, plan=True)
    assert not r.refused, r.error
    assert r.achievable and not r.applied, r.reason
    assert 'with plans' in r.reason
    np.testing.assert_allclose(np.sum([[s.p_ref, s.q_ref] for s in r.shares], axis=0),
                               [p, 0.0], atol=1e-6)
    statuses = {s.name: s.plan_status for s in r.shares}
    assert set(statuses.values()) <= {'direct', 'planned'} and 'planned' in statuses.values()
    for s, x0 in zip(r.shares, x0s):
        spec = h.fleet.get(s.name)
        np.testing.assert_allclose([s.x0_p, s.x0_q], x0, atol=1e-9)
        one = certify(spec.params, [s.p_ref, s.q_ref], x0, spec.gain, ts=h.fleet.ts,
                      mode='sampled')
        # held forever at the share, the inverter is admissible (independent certify)
        held = certify(spec.params, [s.p_ref, s.q_ref], [s.p_ref, s.q_ref], spec.gain,
                       ts=h.fleet.ts, mode='sampled')
        assert held.admitted, (s.name, held.reason)
        assert s.answered and s.admitted, (s.name, s.error)
        if s.plan_status == 'direct':
            # one step: the admission's plan is the share itself from step 0
            assert one.admitted and s.plan_duration_steps == 0
            assert [(g.start_step, g.p_ref, g.q_ref) for g in s.segments] in (
                [], [(0, s.p_ref, s.q_ref)])
        else:
            # one step is not certified (that is why it is planned); the admission's plan
            # ends at the share, its switches in order, its duration the last switch
            assert not one.admitted
            assert s.plan_duration_steps > 0 and len(s.segments) >= 2
            starts = [g.start_step for g in s.segments]
            assert starts[0] == 0 and starts == sorted(set(starts))
            assert starts[-1] == s.plan_duration_steps
            assert (s.segments[-1].p_ref, s.segments[-1].q_ref) == pytest.approx(
                (s.p_ref, s.q_ref))
    # a dry run applies nothing, reserves nothing
    for name, (_s, _c, adm) in h.suites.items():
        assert not adm.core.schedule.entries, name
        assert adm.reservations.held is None, name


# ------------------------------------------------------- commit of planned shares (issue 13)
class PlantLog:
    """Every inverter's acks (certificate id, accepted, plan phase, segment), measured
    states and truth (step -> (p, q) and step -> U) from its own topics."""

    def __init__(self, h):
        from inv_interfaces.msg import Measurement, SetpointAck, VoltageTruth
        from inv_ros.cdr import VOLTAGE_TRUTH
        self.acks = {n: [] for n in h.fleet.names}
        self.x = {n: {} for n in h.fleet.names}
        self.u = {n: {} for n in h.fleet.names}
        self._lock = threading.Lock()
        for s in h.fleet.inverters:
            def ack(m, name=s.name):
                with self._lock:
                    self.acks[name].append((m.certificate_id, bool(m.accepted), m.plan_phase,
                                            int(m.plan_segment), int(m.applied_step)))

            def meas(data, name=s.name):
                _st, _f, v, _ = MEASUREMENT.decode(data)
                with self._lock:
                    self.x[name][int(v[0])] = (float(v[3]), float(v[4]))

            def truth(data, name=s.name):
                _st, _f, v, _ = VOLTAGE_TRUTH.decode(data)
                with self._lock:
                    self.u[name][int(v[0])] = float(v[3])
            h.operator.create_subscription(SetpointAck, f'{s.namespace}/setpoint_ack', ack, 1000)
            h.operator.create_subscription(Measurement, f'{s.namespace}/measurement', meas,
                                           1000, raw=True)
            h.operator.create_subscription(VoltageTruth, f'{s.namespace}/truth', truth, 1000,
                                           raw=True)

    def phases(self, name, cid):
        with self._lock:
            return [(a[2], a[1]) for a in self.acks[name] if a[0] == cid]

    def violations(self, h, name, first, last):
        """Steps in [first, last] whose recorded U left the fleet file's limits (the
        limits from the fleet file, not from the message); raises if a step is missing."""
        p = h.fleet.get(name).params
        with self._lock:
            u = dict(self.u[name])
        missing = [k for k in range(first, last + 1) if k not in u]
        assert not missing, f'{name}: no truth for steps {missing[:5]}...'
        return [k for k in range(first, last + 1) if not p.u_min <= u[k] <= p.u_max]


@pytest.fixture
def plan_harness(ros_context):
    h = FleetHarness(ros_context, FLEET3, dispatcher_params=[
        Parameter('switch_steps', value=SWITCH_STEPS)])
    try:
        log, plant = CommandLog(h), PlantLog(h)
        assert wait_until(h.held, timeout=60.0), 'the suites did not reach the hold step'
        yield h, log, plant
    finally:
        h.close()


def test_commit_with_plans_every_planned_inverter_executes_its_plan(plan_harness):
    """A total no one-step split reaches, committed with plan=true: each admission plans
    its share from its own prediction at the switch, the controllers execute the plans
    (acks started, completed), every command follows the plan, no violation in the truth."""
    from inv_certificate.plan import plan_certificate
    h, log, plant = plan_harness
    p, _x0s = _plan_total(h)
    r = h.request(p, 0.0, plan=True, dry_run=False)
    assert not r.refused, r.error
    assert r.applied and r.achievable, r.reason
    assert 'committed' in r.reason
    np.testing.assert_allclose(np.sum([[s.p_ref, s.q_ref] for s in r.shares], axis=0),
                               [p, 0.0], atol=1e-6)
    switch = HOLD_STEP + SWITCH_STEPS
    planned = [s for s in r.shares if s.plan_status == 'planned']
    assert planned, [s.plan_status for s in r.shares]
    assert {s.plan_status for s in r.shares} <= {'direct', 'planned'}
    end = switch + max(s.plan_duration_steps for s in r.shares) + 20
    _run_all_to(h, end)
    for s in r.shares:
        spec = h.fleet.get(s.name)
        adm = h.suites[s.name][2]
        assert s.admitted and adm.reservations.held.state == 'committed', (s.name, s.error)
        cid = s.certificate.id
        assert s.certificate.start_step == switch
        x_sw = plant.x[s.name][switch]                  # the plant's state at the switch
        if s.plan_status == 'planned':
            segs = tuple((int(g.start_step), (g.p_ref, g.q_ref)) for g in s.segments)
            assert segs[0][0] == 0 and segs[-1][1] == pytest.approx((s.p_ref, s.q_ref))
            assert s.plan_duration_steps == segs[-1][0] > 0
            # independent: not one step from the plant's state at the switch, and the
            # plan verifies from it (the proof the controller re-runs)
            assert not certify(spec.params, [s.p_ref, s.q_ref], x_sw, spec.gain,
                               ts=h.fleet.ts, mode='sampled').admitted
            assert plan_certificate(spec.params, segs, x_sw, spec.gain, h.fleet.ts).verified
            ph = plant.phases(s.name, cid)
            assert ('started', True) in ph and ('completed', True) in ph, ph
            assert ph.index(('started', True)) < ph.index(('completed', True))
            assert not [a for a in ph if not a[1] or a[0] == 'stopped'], ph
            # every command from the switch on follows the plan's reference in force
            for k in range(switch, end):
                ref = [v for st, v in segs if switch + st <= k][-1]
                row = log.at(s.name, k)
                assert (row[2], row[3]) == pytest.approx(ref), (s.name, k)
                assert row[4] == cid
        else:
            assert certify(spec.params, [s.p_ref, s.q_ref], x_sw, spec.gain,
                           ts=h.fleet.ts, mode='sampled').admitted
            row = log.at(s.name, switch)
            assert (row[2], row[3]) == (s.p_ref, s.q_ref) and row[4] == cid
        assert (log.at(s.name, switch - 1)[2], log.at(s.name, switch - 1)[3]) == \
            tuple(spec.hold)
        assert plant.violations(h, s.name, HOLD_STEP, end) == [], s.name
    for name, (sim, _c, _a) in h.suites.items():
        assert sim.sim.violation_count == 0, name


def test_a_refused_plan_at_prepare_aborts_every_reservation(plan_harness, monkeypatch):
    import inv_admission.reservation as resmod
    from inv_admission.planning import ShareProof
    h, log, plant = plan_harness
    p, _x0s = _plan_total(h)
    dry = h.request(p, 0.0, plan=True)
    victim = next(s.name for s in dry.shares if s.plan_status == 'planned')
    core = h.suites[victim][2].core
    real = resmod.share_at

    def refusing(adm, *a, **kw):
        out = real(adm, *a, **kw)
        if adm is core and out.status == 'planned':
            return ShareProof('not_found', certificate=out.certificate, x0=out.x0,
                              reason='injected: no plan found')
        return out
    monkeypatch.setattr(resmod, 'share_at', refusing)
    r = h.request(p, 0.0, plan=True, dry_run=False)
    assert not r.refused and not r.applied, r.reason
    assert 'aborted' in r.reason, r.reason
    sh = {s.name: s for s in r.shares}
    assert 'injected: no plan found' in sh[victim].error and not sh[victim].admitted
    for name, (_s, _c, adm) in h.suites.items():
        assert not adm.core.schedule.entries, name
        held = adm.reservations.held
        assert held is None or held.state in ('aborted', 'expired'), (name, held.state)
    _run_all_to(h, HOLD_STEP + SWITCH_STEPS + 10)
    for name in h.fleet.names:
        for k in range(HOLD_STEP, HOLD_STEP + SWITCH_STEPS + 10):
            row = log.at(name, k)
            assert (row[2], row[3]) == tuple(h.fleet.get(name).hold), (name, k)


def test_a_refusal_at_commit_of_plans_restores_the_others(plan_harness):
    """One inverter refuses its COMMIT: every inverter that applied its (planned) share is
    returned to its previous setpoint by a certified request (planned where needed)."""
    from inv_admission.reservation import Reply
    h, log, plant = plan_harness
    p, _x0s = _plan_total(h)
    dry = h.request(p, 0.0, plan=True)
    planned = [s.name for s in dry.shares if s.plan_status == 'planned']
    victim = next(n for n in h.fleet.names if n not in planned[:1])
    adm_v = h.suites[victim][2]
    adm_v.reservations.commit = lambda txn, now: Reply(False, 'injected refusal at commit',
                                                       state='aborted', txn_id=txn)
    r = h.request(p, 0.0, plan=True, dry_run=False)
    assert not r.refused and not r.applied, r.reason
    assert 'compensated' in r.reason, r.reason
    sh = {s.name: s for s in r.shares}
    assert 'injected refusal' in sh[victim].error
    far = HOLD_STEP + SWITCH_STEPS + 400
    for name in h.fleet.names:
        assert h.suites[name][2].core.ref_at(far) == tuple(h.fleet.get(name).hold), name
    assert sh[planned[0]].plan_status == 'planned' and sh[planned[0]].segments
    last = max(e[0] for n in h.fleet.names for e in h.suites[n][2].core.schedule.entries)
    end = last + 30
    _run_all_to(h, end)
    for name in h.fleet.names:
        row = log.at(name, end - 1)
        assert (row[2], row[3]) == tuple(h.fleet.get(name).hold), name
        assert plant.violations(h, name, HOLD_STEP, end - 1) == [], name
    assert all(sim.sim.violation_count == 0 for sim, _c, _a in h.suites.values())

"""A fleet in one process (lockstep), and ``./run demo scenarios/fleet.yaml``.

:class:`FleetSuite` creates, for every inverter of a fleet file, the simulator
(lockstep), controller and admission node in ``/<name>`` (its plant, gain,
hold setpoint, initial state, grid profile), the dispatcher on an executor of
its own (its service waits for the admissions), and ONE recorder for the whole
fleet. :meth:`FleetSuite.run_to` is the lockstep barrier: every simulator is
let run to one common step and held there. The dispatcher's ``switch_steps``
makes a commit switch every inverter at one common step behind that barrier.

A fleet scenario (``scenarios/fleet.yaml``)::

    fleet_demo:
      name: fleet-demo
      fleet: fleet3.yaml          # relative to this file
      steps: 400                  # the run ends when every simulator held at this step
      switch_steps: 30            # commit: switch at the largest measured step + this
      requests:                   # in order; each at a lockstep step of the whole fleet
        - {at_step: 50, p: 2400, q: -150, dry_run: true, note: ...}

:func:`main` runs it, prints a fleet table (one row per request) and a table
per inverter, and verifies from the bag, per namespace (:mod:`inv_bringup.verify`):
0 violations under admitted setpoints on every inverter, every published message
recorded; exit 0 PASSED, 1 FAILED, 2 error.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path


from inv_core.waiting import wait_until
from inv_admission.admission_node import AdmissionNode
from inv_auth.signed import FleetRequestFields, sign_message
from inv_bag.bagdata import load_run
from inv_bag.recorder_node import Recorder
from inv_bag.split_bag import bag_files
from inv_bringup.fleet_up import fleet_topics
from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
from inv_bringup.suite import _keyset, make_executor, release
from inv_bringup.up import new_pairing_token
from inv_bringup.verify import count_lines, violation_summary
from inv_controller.controller_node import ControllerNode
from inv_fleet import FleetError, load_fleet
from inv_fleet.fleet import node_model_params
from inv_fleet.dispatcher_node import DispatcherNode
from inv_interfaces.srv import RequestFleet
from inv_ros.cdr import MEASUREMENT
from inv_ros.spin import SpinThread
from inv_sim.sim_node import SimNode
from inv_core.yamlfile import read_yaml

__all__ = ['FleetSuite', 'FleetScenario', 'load_fleet_scenario', 'run_fleet_scenario', 'main']


@dataclass(frozen=True)
class FleetRequest:
    at_step: int
    p: float
    q: float
    dry_run: bool = False
    note: str = ''
    plan: bool = False


@dataclass(frozen=True)
class FleetScenario:
    name: str
    fleet_file: Path
    steps: int
    switch_steps: int
    requests: tuple
    source: str = ''


def load_fleet_scenario(path) -> FleetScenario:
    """Validate a fleet scenario; ValueError with one line naming the file and key."""
    path = Path(path)
    where = f'{path}: fleet_demo'
    data = read_yaml(path, ValueError)
    d = data.get('fleet_demo') if isinstance(data, dict) else None
    if not isinstance(d, dict):
        raise ValueError(f'{where}: missing (a mapping)')
    unknown = set(d) - {'name', 'fleet', 'steps', 'switch_steps', 'requests'}
    if unknown:
        raise ValueError(f'{where}: unknown keys {sorted(unknown)}')

    def integer(v, what, lo):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f'{where}.{what} must be an integer >= {lo}, got {v!r}')
        return v
    if not isinstance(d.get('fleet'), str):
        raise ValueError(f'{where}.fleet must be the fleet file (a path)')
    ff = (path.parent / d['fleet']).resolve()
    steps = integer(d.get('steps'), 'steps', 1)
    switch = integer(d.get('switch_steps', 30), 'switch_steps', 2)
    reqs = []
    last = -1
    for i, r in enumerate(d.get('requests') or []):
        w = f'requests[{i}]'
        if not isinstance(r, dict) or set(r) - {'at_step', 'p', 'q', 'dry_run', 'note', 'plan'}:
            raise ValueError(f'{where}.{w} must be a mapping of at_step, p, q, dry_run, plan, '
                             'note')
        at = integer(r.get('at_step'), f'{w}.at_step', 0)
        if at < last or at > steps:
            raise ValueError(f'{where}.{w}.at_step {at} must be in order and <= steps')
        last = at
        for k in ('p', 'q'):
            v = r.get(k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f'{where}.{w}.{k} must be a finite number, got {v!r}')
        for k in ('dry_run', 'plan'):
            if not isinstance(r.get(k, False), bool):
                raise ValueError(f'{where}.{w}.{k} must be true or false')
        reqs.append(FleetRequest(at, float(r['p']), float(r['q']), bool(r.get('dry_run', False)),
                                 str(r.get('note', '')), bool(r.get('plan', False))))
    return FleetScenario(str(d.get('name', path.stem)), ff, steps, switch, tuple(reqs),
                         str(path))


class FleetSuite:
    """Every inverter's suite, the dispatcher and one recorder in one context (lockstep).

    Parameters
    ----------
    fleet_file : path
    record : path, optional
        The fleet's one bag.
    switch_steps : int
        The dispatcher's lockstep switch (common step = largest measured step + this).
    executor : ``events`` | ``single``
    setpoint_max_lateness : float, optional
        The controllers' window for a setpoint's signature (s; default theirs, 1 s). In
        lockstep the time from signing to arrival is the machine's, not the loop's: a test
        that holds a signed setpoint while it does other work sets the window it needs.
    dispatcher_params : sequence of rclpy Parameter
        Extra parameters of the dispatcher (the feeder demo's ``feeder``).
    extra_topics : dict
        Topic -> type the recorder records besides the fleet's (the feeder demo's bus
        voltages, ``inv_ros.topics.feeder_topics``).
    """

    def __init__(self, fleet_file, *, record=None, switch_steps: int = 30,
                 executor: str = 'events', context=None, timeout: float = 60.0,
                 auth=None, setpoint_max_lateness: float | None = None,
                 dispatcher_params=(), extra_topics=None) -> None:
        import rclpy
        from rclpy.parameter import Parameter

        # as Suite: the nodes' key set (default: a throw-away one, removed at close); the
        # dispatcher signs with its dispatcher key, every admission trusts it
        self.keys, self._keys_tmp = _keyset(auth)
        kdir = [Parameter('keys_dir', value=str(self.keys.paths.keys_dir))]

        self.fleet = load_fleet(fleet_file)
        # the fleet file's loop model and grid envelope, as each node's parameters
        model = {n: [Parameter(k, value=v) for k, v in node_model_params(self.fleet, n).items()]
                 for n in ('sim', 'controller', 'admission', 'dispatcher')}
        self._own_context = context is None
        if context is None:
            context = rclpy.Context()
            rclpy.init(context=context)
        self.context = context
        self.nodes, self.suites, self.spins = [], {}, []
        self.recorder = None
        try:
            if record:
                Path(record).parent.mkdir(parents=True, exist_ok=True)
                self.recorder = Recorder(context=context, output=str(record),
                                         topics=list({**fleet_topics(self.fleet),
                                                      **(extra_topics or {})}.items()),
                                         source_timestamps=executor != 'events')
                self.nodes.append(self.recorder)
            for s in self.fleet.inverters:
                ns = s.namespace
                plant = [Parameter(f'plant.{k}', value=float(v))
                         for k, v in s.params.as_dict().items()]
                common = plant + [Parameter('ts', value=float(self.fleet.ts)),
                                  Parameter('gain', value=[float(v) for v in s.gain])]
                token = [Parameter('pairing_token', value=new_pairing_token())]
                hold = [Parameter('hold_ref', value=[float(v) for v in s.hold])]
                # lockstep: a plan's start never waits for its proof ahead of time (that
                # wait is counted in steps, which lockstep takes at the machine's speed)
                ctl_extra = [Parameter('plan.max_start_delay_steps', value=0)]
                if setpoint_max_lateness is not None:
                    ctl_extra.append(Parameter('setpoint_max_lateness',
                                               value=float(setpoint_max_lateness)))
                ctl = ControllerNode(context=context, namespace=ns,
                                     parameter_overrides=common + hold + token + kdir
                                     + ctl_extra + model['controller'])
                adm = AdmissionNode(context=context, namespace=ns, parameter_overrides=(
                    common + hold + token + kdir + [
                        Parameter('max_measurement_age', value=3600.0),
                        Parameter('fleet_reservations', value=True),
                        Parameter('controller_node', value=f'{ns}/controller')]
                    + model['admission']))
                grid = [Parameter(f'grid.{k}', value=v) for k, v in s.grid.items()]
                sim = SimNode(context=context, namespace=ns, parameter_overrides=plant + grid + [
                    Parameter('ts', value=float(self.fleet.ts)),
                    Parameter('mode', value='lockstep'),
                    Parameter('allow_restart', value=True),     # tests restart simulators
                    Parameter('x0', value=[float(v) for v in s.x0]),
                    Parameter('stop_at_step', value=0)] + model['sim'])
                self.nodes += [ctl, adm, sim]
                self.suites[s.name] = (sim, ctl, adm)
            self.operator = rclpy.create_node('fleet_operator', namespace='/fleet',
                                              context=context)
            self.nodes.append(self.operator)
            self.dispatcher = DispatcherNode(context=context, parameter_overrides=[
                Parameter('fleet_file', value=str(fleet_file)),
                Parameter('max_measurement_age', value=3600.0),
                Parameter('switch_steps', value=int(switch_steps))] + kdir
                + model['dispatcher'] + list(dispatcher_params))
            ex = make_executor(executor, context)
            for n in self.nodes:
                ex.add_node(n)
            self.spins.append(SpinThread(ex, name='fleet-suites').start())
            from rclpy.executors import SingleThreadedExecutor
            ex2 = SingleThreadedExecutor(context=context)
            ex2.add_node(self.dispatcher)
            self.spins.append(SpinThread(ex2, name='fleet-dispatcher').start())
            self.client = self.operator.create_client(RequestFleet, '/fleet/request_fleet')
            need = 3 + (1 if self.recorder is not None else 0)
            self._wait(lambda: all(sm._pub_meas.get_subscription_count() >= need
                                   for sm, _c, _a in self.suites.values()), timeout,
                       'the fleet graph did not match')
            if self.recorder is not None:
                time.sleep(0.5)          # matching is asymmetric: let every writer match
        except BaseException:
            self.close()
            raise

    def _wait(self, cond, timeout, what) -> None:
        def met() -> bool:
            if cond():
                return True
            for sp in self.spins:
                if sp.error is not None:
                    raise RuntimeError(f'executor thread failed: {sp.error!r}')
            return False
        if wait_until(met, timeout=timeout, period=0.002):
            return
        raise TimeoutError(f'{what() if callable(what) else what} within {timeout:g} s')

    def held_at(self, step: int) -> bool:
        """Every simulator paused at ``step``; its admission and the dispatcher saw it."""
        for name, (sim, _c, adm) in self.suites.items():
            lt = adm.core.latest
            if not (sim.paused and sim.sim.step == step + 1 and lt is not None
                    and lt.step == step and lt.run_id == sim.sim.run_id):
                return False
            data = self.dispatcher._latest.get(name)
            if data is None or MEASUREMENT.decode(data)[2][0] != step:
                return False
        return True

    def run_to(self, step: int, timeout: float = 120.0) -> None:
        """The lockstep barrier: every simulator runs to ``step`` and is held there."""
        from rclpy.parameter import Parameter
        for sim, _c, _a in self.suites.values():
            res = sim.set_parameters([Parameter('stop_at_step', value=int(step))])[0]
            if not res.successful:
                raise ValueError(res.reason)
        self._wait(lambda: self.held_at(step), timeout,
                   f'the fleet did not reach step {step}')

    def landed(self) -> dict:
        """name -> the committed setpoint of its admission's latest reservation has reached
        its controller (queued or in force), or there is none to wait for."""
        out = {}
        for name, (_sim, ctl, adm) in self.suites.items():
            h = adm.reservations.held
            if h is None or h.state != 'committed' or not h.certificate_id:
                out[name] = True
                continue
            core, cid = ctl.core, h.certificate_id
            out[name] = (any(o.certificate_id == cid for o in list(core.pending))
                         or core.active[2] == cid)
        return out

    def request(self, p: float, q: float, *, dry_run: bool = False, plan: bool = False,
                timeout: float = 60.0):
        """Call the dispatcher (from outside the executor threads); its response.

        A committed request returns once every committed share has reached its controller
        (:meth:`landed`): the lockstep barrier released afterwards cannot pass a switch
        step before the setpoint for it arrived."""
        if not self.client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError('the dispatcher service is not available')
        done = threading.Event()
        req = RequestFleet.Request(p_total=float(p), q_total=float(q), mode='',
                                   dry_run=bool(dry_run), plan=plan)
        fut = self.client.call_async(req if dry_run else     # applied: signed by the operator
                                     sign_message(req, self.keys.operator, FleetRequestFields,
                                                  '/fleet'))
        fut.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            self.client.remove_pending_request(fut)
            raise TimeoutError(f'no answer from the dispatcher within {timeout:g} s')
        r = fut.result()
        if r is not None and r.applied:
            self._wait(lambda: all(self.landed().values()), timeout,
                       lambda: 'the committed setpoint did not reach the controller of '
                       + ', '.join(n for n, ok in self.landed().items() if not ok))
        return r

    def restart_sim(self, name: str, *, hold_at: int = 0, timeout: float = 10.0) -> int:
        """Restart inverter ``name``'s simulator (its ~/restart); the new run id."""
        from rclpy.parameter import Parameter
        from std_srvs.srv import Trigger
        sim = self.suites[name][0]
        sim.set_parameters([Parameter('stop_at_step', value=int(hold_at))])
        cli = self.operator.create_client(Trigger, f'/{name}/sim/restart')
        try:
            if not cli.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f'{name}: simulator restart service not available')
            done = threading.Event()
            fut = cli.call_async(Trigger.Request())
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout) or not fut.result().success:
                raise TimeoutError(f'{name}: simulator did not restart within {timeout:g} s')
        finally:
            self.operator.destroy_client(cli)
        return sim.sim.run_id

    def published(self) -> dict:
        """Messages published per fully qualified topic by every inverter's nodes, on every
        topic the fleet recorder records (``fleet_topics``: each suite's own topics and the
        shared absolute ``/diagnostics``, summed over the admissions)."""
        recorded = fleet_topics(self.fleet)
        out = {t: 0 for t in recorded}
        for sim, ctl, adm in self.suites.values():
            for n in (sim, ctl, adm):
                for topic, count in n.published.items():
                    if topic in recorded:
                        out[topic] += count
        return out

    def quiesce(self, timeout: float = 10.0) -> dict:
        """Stop everything that still publishes by itself (the admissions' 1 Hz diagnostics
        timers, the simulators' 1 Hz plant status; the simulators are otherwise held by the
        lockstep barrier), then wait (bounded) until
        the recorder has every message published: the published counts, final.

        Without this, a diagnostics message published between reading the counts and
        closing the recorder is recorded but not counted (or the reverse).
        """
        self._quiesced = True
        for sim, _ctl, adm in self.suites.values():
            for t in list(adm.timers) + [sim.plant_timer]:
                t.cancel()
        time.sleep(0.05)                # a callback already running finishes
        published = self.published()
        if self.recorder is not None:
            wait_until(lambda: all(self.recorder.counts().get(t, 0) >= n
                                   for t, n in published.items()), timeout=timeout, period=0.01)
        return published

    def close(self) -> None:
        if self.recorder is not None and self.spins and not getattr(self, '_quiesced', False):
            try:                   # the bag takes everything published before it is closed
                self.quiesce()
            except Exception:  # noqa: BLE001  closing after a failure: close anyway
                pass
        for sp in reversed(self.spins):
            sp.stop(timeout=5.0)
        d = getattr(self, 'dispatcher', None)
        if d is not None:
            d.destroy_node()
        release(self.nodes, self.recorder, self.context if self._own_context else None,
                getattr(self, '_keys_tmp', None))
        self.nodes, self._keys_tmp = [], None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_fleet_scenario(scn: FleetScenario, bag: Path, *, executor='events', log=print):
    """Run ``scn``; (rows, published, recorded counts, inverter-steps/s)."""
    rows = []
    with FleetSuite(scn.fleet_file, record=bag, switch_steps=scn.switch_steps,
                    executor=executor) as fs:
        t0 = time.perf_counter()
        for rq in scn.requests:
            fs.run_to(rq.at_step)
            r = fs.request(rq.p, rq.q, dry_run=rq.dry_run, plan=rq.plan)
            rows.append((rq, r))
            plans = ', '.join(f'{s.name} {s.plan_status} {s.plan_duration_steps} steps'
                              for s in r.shares if s.plan_status) if rq.plan else ''
            log(f'  step {rq.at_step}: [{rq.p:g}, {rq.q:g}]{" dry run" if rq.dry_run else ""}'
                f'{" plan" if rq.plan else ""}: {_outcome(r)}' + (f' ({plans})' if plans else ''))
        fs.run_to(scn.steps)
        dt = time.perf_counter() - t0
        published = fs.quiesce()
        rate = len(fs.fleet) * scn.steps / dt if dt > 0 else float('nan')
        fleet = fs.fleet
    recorded = fs.recorder.counts() if hasattr(fs.recorder, 'counts') else None
    return fleet, rows, published, recorded, rate


def _outcome(r) -> str:
    if r.refused:
        return f'REFUSED ({r.error})'
    if r.applied:
        return 'COMMITTED'
    if r.achievable:
        return 'ACHIEVABLE (dry run)'
    return 'NOT APPLIED' if r.alpha >= 1.0 else f'NOT ACHIEVABLE (alpha {r.alpha:.3f})'


def skew(run, cert_ids: dict) -> tuple:
    """(steps, wall spread s) of the first commands under the committed shares.

    ``run``: name -> RunData of that namespace; ``cert_ids``: name -> certificate id.
    None entries when a share's command is not in the bag.
    """
    import numpy as np
    steps, stamps = [], []
    for name, cid in cert_ids.items():
        c = run[name].cmd
        idx = np.flatnonzero(c['cert'] == cid) if len(c.get('cert', ())) else []
        if len(idx) == 0:
            return None, None
        steps.append(int(c['step'][idx[0]]))
        stamps.append(int(c['log_ns'][idx[0]]))
    return max(steps) - min(steps), (max(stamps) - min(stamps)) * 1e-9


def _bag_counts(bag, topics) -> dict:
    """Messages per topic in the bag, counted by the mcap reader (no decoding)."""
    from mcap.reader import make_reader

    out = {t: 0 for t in topics}
    if not topics:
        return out
    for f_path in bag_files(bag):
        with open(f_path, 'rb') as f:
            for _schema, channel, _msg in make_reader(f).iter_messages(topics=list(topics)):
                out[channel.topic] += 1
    return out


def report(scn, fleet, bag, rows, published, recorded, rate, *, out=sys.stdout) -> int:
    """Print the fleet and per-inverter tables and verify from the bag; exit code."""
    p = lambda *a: print(*a, file=out)          # noqa: E731
    p('\nfleet requests:')
    p(f'  {"step":>5} {"request [W, var]":>20} {"outcome":<26} {"shares total":>18} '
      f'{"min margin":>10} {"gap":>7} {"skew":>14}')
    runs = {s.name: load_run(bag, s.namespace) for s in fleet.inverters}
    for rq, r in rows:
        sk = ''
        if r.applied:
            st, wall = skew(runs, {s.name: s.certificate.id for s in r.shares})
            sk = 'not in bag' if st is None else f'{st} steps, {wall * 1e3:.1f} ms'
        gap = f'{r.gap:.3f}' if r.has_bound and math.isfinite(r.gap) else '-'
        p(f'  {rq.at_step:>5} {f"[{rq.p:g}, {rq.q:g}]":>20} {_outcome(r)[:26]:<26} '
          f'{f"[{r.p_total:.0f}, {r.q_total:.0f}]":>18} {r.min_margin:>+10.3f} {gap:>7} {sk:>14}')
    p('\nper inverter (from the bag):')
    p(f'  {"inverter":<9} {"truth steps":>11} {"admitted":>9} {"violations":>10} '
      f'{"setpoints applied":>17}')
    ok = True
    for s in fleet.inverters:
        vs = violation_summary(runs[s.name])
        applied = sum(1 for a in runs[s.name].acks if a['accepted'])
        p(f'  {s.name:<9} {len(runs[s.name].truth.get("step", ())):>11} {vs.steps_admitted:>9} '
          f'{vs.violations_admitted:>10} {applied:>17}')
        ok &= vs.violations_admitted == 0 and vs.steps_admitted + vs.steps_hold > 0
    rec = {}
    for run in runs.values():
        rec.update(run.counts)
    rec.update(_bag_counts(bag, [t for t in published if t not in rec]))
    good, lines = count_lines({t: n for t, n in published.items()}, rec)
    p('\nmessages published / recorded:')
    for line in lines:
        p('  ' + line)
    ok &= good
    p(f'\nlockstep fleet throughput: {rate:,.0f} inverter-steps/s')
    p(f'verification: {"PASSED" if ok else "FAILED"} (0 violations under admitted setpoints '
      'on every inverter, every published message recorded)')
    return 0 if ok else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run demo FLEET_SCENARIO.yaml',
                                 description=__doc__.splitlines()[0])
    ap.add_argument('scenario')
    ap.add_argument('--bag', help='output .mcap (default bags/fleet_demo_<UTC time>.mcap)')
    ap.add_argument('--executor', default='events', choices=('events', 'single'))
    ap.add_argument('--domain', type=int, default=None, metavar='N')
    args = ap.parse_args(argv)
    try:
        scn = load_fleet_scenario(args.scenario)
        try:
            load_fleet(scn.fleet_file)
        except FleetError as exc:
            raise ValueError(str(exc)) from None
        reservation = DomainReservation(args.domain)
        domain = reservation.acquire()
    except (ValueError, DomainBusy, RuntimeError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        isolate_env(domain)
        stamp = datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')
        bag = Path(args.bag or Path('bags') / f'fleet_demo_{stamp}_{os.getpid()}.mcap')
        print(f'fleet scenario {scn.name!r} ({scn.source}): fleet {scn.fleet_file.name}, '
              f'{scn.steps} lockstep steps, {len(scn.requests)} requests; ROS domain {domain} '
              '(reserved), discovery localhost only')
        try:
            fleet, rows, published, recorded, rate = run_fleet_scenario(
                scn, bag, executor=args.executor)
        except (TimeoutError, RuntimeError, ValueError) as exc:
            print(f'error: {exc}', file=sys.stderr)
            print('\nverification: FAILED (the run did not complete)')
            return 1
        print(f'bag: {bag}')
        return report(scn, fleet, bag, rows, published, recorded, rate)
    finally:
        reservation.release()


if __name__ == '__main__':
    raise SystemExit(main())

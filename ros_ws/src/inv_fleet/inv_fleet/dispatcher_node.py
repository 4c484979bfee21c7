"""Dispatcher node: the ``request_fleet`` service of a fleet of inverters.

(Over 600 lines on purpose: the node's ROS surface, its parameters, the service it serves,
the clients and transport of the coordinator and the messages of a split; the
orchestration itself is the ROS-free inv_fleet.coordinator.)

Namespace ``/fleet``, node ``dispatcher``; service ``request_fleet``
(inv_interfaces/srv/RequestFleet). The fleet file (parameter ``fleet_file``),
not DDS discovery, says who is in the fleet: for every inverter ``<name>`` it
subscribes ``/<name>/measurement`` (raw CDR, latest kept) and calls
``/<name>/request_setpoint``.

A dry run: read every inverter's latest measurement (refused, naming the
inverter, if one is missing or older than ``max_measurement_age``), split the
total with :func:`inv_fleet.dispatch.dispatch` (every share certified from
that inverter's measured state), then ask each inverter's own admission to
certify its share (``dry_run=True``), all at once, each answer bounded by
``call_timeout``; the response carries every share, the dispatcher's margin
and the inverter's own certificate (or why there is none). Commit (not a dry
run) goes through every admission's ``reserve_setpoint`` in two phases
(:class:`inv_fleet.commit.Transaction`, docs/fleet.md section 5): PREPARE at
every inverter, COMMIT when all reserved, compensation (ABORT, or RESTORE of
the previous setpoint through ``request_setpoint``) on any refusal or timeout,
final within the sum of the phase timeouts. With ``plan``, shares that are
admissible held forever but not in one step are planned (by the dispatcher from the
measured state, to choose the split, and by each admission from its own prediction):
a dry run asks ``request_setpoint`` with ``plan``; a commit PREPAREs every share with
``plan`` (the admission plans the share from its prediction at the switch step and
holds the plan and its certificate; COMMIT publishes the plan, signed, which the
controller executes and re-verifies), and a compensating RESTORE asks with ``plan``
too (the previous setpoint may not be one step away from a planned share).

The exchanges with the admissions (dry runs, the commit, the recovery) are
:class:`inv_fleet.coordinator.CommitCoordinator`'s, ROS-free; this node supplies its
transport (:class:`_AdmissionTransport`: a call becomes the signed service request, a
reply an answer). The calls go out on a private client node with its own executor
thread, so the service callback can wait for them (bounded) whatever executor
spins this node. Nothing raises out of a callback.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from inv_auth.signed import (FleetRequestFields, RequestFields, ReservationFields,
                             read_fields, sign_message)
from inv_auth.verifiers import MALFORMED, Refusal
from inv_core import MODEL_PARAM_SPECS, ParamSpec, loop_model_from
from inv_core.model_params import describe_model
from inv_interfaces.msg import Measurement, Share
from inv_interfaces.srv import RequestFleet, RequestSetpoint, ReserveSetpoint
from inv_ros import topics
from inv_ros.cdr import MEASUREMENT
from inv_ros.nodemain import default_executor, run_node
from inv_ros.rosparam import declare
from inv_ros.spin import SpinThread

from inv_fleet import commit as tpc
from inv_fleet.coordinator import DRY_RUN, RECOVERY_MODES, Answer, CommitCoordinator
from inv_fleet.credentials import dispatcher_key, fleet_verifier
from inv_fleet.dispatch import dispatch, with_bound
from inv_feeder.feeder import FeederError
from inv_fleet.fleet_model import DispatchError, FleetModel, Unit, steps_to_switch
from inv_fleet.fleet import FleetError, load_fleet, node_model_params

__all__ = ['DispatcherNode', 'SPECS', 'NAMESPACE', 'SERVICE', 'main']

#: The dispatcher's namespace and service (relative to it).
NAMESPACE = '/fleet'
SERVICE = 'request_fleet'
#: |P_total|, |Q_total| above this are refused (W, var).
MAX_TOTAL = 1e8

SPECS = MODEL_PARAM_SPECS + (
    ParamSpec('grid.rate', math.inf, 'declared bound on |dV_G/dt| (as the admission node\'s): '
              'every share is certified with V_G within a band around its inverter\'s measured '
              'V_G that widens at this rate up to the switch step (.inf: the whole box; '
              'control.delay = 1 needs it finite)', 'V/s', read_only=True),
    ParamSpec('grid.measurement_error', 0.0, 'error bound of one V_G measurement (as the '
              'admission node\'s)', 'V', 0.0, 100.0, read_only=True),
    ParamSpec('fleet_file', '', 'fleet description (YAML, docs/fleet.md)', read_only=True),
    ParamSpec('feeder', '', 'feeder description (YAML, docs/feeder.md): every split must also '
              'keep the feeder\'s buses, lines and transformers within limits ("" = none)',
              read_only=True),
    ParamSpec('call_timeout', 2.0, "bound on each inverter admission's answer", 's', 1e-3,
              600.0),
    ParamSpec('max_measurement_age', 0.5, 'refuse when an inverter\'s latest measurement is '
              'older than this (node clock vs its stamp)', 's', 1e-3, 1e6),
    ParamSpec('bound', True, 'compute the upper bound of the max-min margin (cvxpy)'),
    ParamSpec('search_budget', 0.03, 'wall-time budget of each split search (0: none)', 's',
              0.0, 60.0),
    ParamSpec('prepare_timeout', 1.5, 'commit: bound on every PREPARE answer', 's', 1e-3, 60.0),
    ParamSpec('commit_timeout', 1.5, 'commit: bound on every COMMIT answer', 's', 1e-3, 60.0),
    ParamSpec('restore_timeout', 3.0, 'commit: bound on every compensating RESTORE', 's', 1e-3,
              60.0),
    ParamSpec('hold_before_commit', 0.0, 'fault injection (tests): wait this long between the '
              'last PREPARE answer and the COMMITs; taken from commit_timeout', 's', 0.0, 60.0,
              read_only=True),
    ParamSpec('commit_lead', 3.5, 'commit: switch time = start + this (host clock); must '
              'cover prepare_timeout + commit_timeout', 's', 1e-3, 60.0),
    ParamSpec('switch_steps', 0, 'lockstep barrier: switch at the common step (largest '
              'measured step + this) instead of mapping the switch time (0: map the time)',
              'steps', 0, 1000000),
    ParamSpec('recovery', 'abort', 'on start (and before the first request): ask every inverter '
              'for STATUS and ABORT the reservations of transactions this dispatcher does not '
              'know (abort); also RESTORE inverters where an unknown transaction committed '
              'but not everywhere (restore); or nothing (off)', choices=RECOVERY_MODES,
              read_only=True),
    ParamSpec('recovery_delay', 1.0, 'seconds after start of the first recovery attempt', 's',
              0.0, 600.0, read_only=True),
    ParamSpec('keys_dir', '', 'key directory (a path; "" = $INV_KEYS_DIR, else '
              '~/.config/inv-suite/keys)', read_only=True),
    ParamSpec('dispatcher_key_file', '', 'the dispatcher principal\'s private key that signs '
              'every request and reservation to an inverter ("" = KEYS_DIR/dispatcher.key)',
              read_only=True),
    ParamSpec('trusted_keys_dir', '', 'operators whose signed fleet requests are accepted '
              '("" = $INV_TRUSTED_DIR, else KEYS_DIR/trusted)', read_only=True),
    ParamSpec('nonce_store_file', '', 'seen fleet-request nonces, survives a restart '
              '("" = KEYS_DIR/state/fleet.nonces)', read_only=True),
    ParamSpec('request_window', 10.0, 'a signed fleet request older than this is refused', 's',
              0.1, 3600.0, read_only=True),
    ParamSpec('max_clock_skew', 2.0, 'a signed fleet request stamped further in the future is '
              'refused', 's', 0.0, 60.0, read_only=True),
)


def _reported(shares: list, reports: dict) -> list:
    """``shares`` (Share messages) with what each admission reported of its share."""
    for sh in shares:
        rep = reports[sh.name]
        sh.answered = sh.answered or rep.answered
        sh.admitted = rep.admitted
        if rep.error:
            sh.error = rep.error
        if rep.certificate is not None:
            sh.certificate = rep.certificate
        if rep.plan_status is not None:
            sh.plan_status = rep.plan_status
        if rep.plan_duration_steps is not None:
            sh.plan_duration_steps = rep.plan_duration_steps
        if rep.segments is not None:
            sh.segments = list(rep.segments)
    return shares


class _AdmissionTransport:
    """The :class:`inv_fleet.coordinator.Transport` of the dispatcher node: a Call becomes
    the inverter's ``reserve_setpoint`` (PREPARE, COMMIT, ABORT, STATUS) or
    ``request_setpoint`` (RESTORE, DRY_RUN) request, signed with the dispatcher key
    (STATUS, a read, unsigned), sent on the private client node; the reply becomes an
    Answer on the client executor's thread."""

    _OPS = {tpc.PREPARE: ReserveSetpoint.Request.PREPARE,
            tpc.COMMIT: ReserveSetpoint.Request.COMMIT,
            tpc.ABORT: ReserveSetpoint.Request.ABORT,
            tpc.STATUS: ReserveSetpoint.Request.STATUS}

    def __init__(self, node: 'DispatcherNode') -> None:
        self.node = node

    def _client(self, call):
        if call.op in (tpc.RESTORE, DRY_RUN):
            return self.node._adm_clients[call.inverter]
        return self.node._reserve_clients[call.inverter]

    def where(self, call) -> str:
        ns = self.node.fleet.get(call.inverter).namespace
        return topics.qualified(ns, topics.REQUEST_SETPOINT if call.op in (tpc.RESTORE, DRY_RUN)
                                else topics.RESERVE_SETPOINT)

    def ready(self, call) -> bool:
        return self._client(call).service_is_ready()

    def wait_ready(self, call, timeout: float) -> bool:
        return self._client(call).wait_for_service(timeout_sec=timeout)

    def request(self, call):
        """The signed service request of ``call``."""
        ns = self.node.fleet.get(call.inverter).namespace
        if call.op in (tpc.RESTORE, DRY_RUN):
            return self.node.signed(RequestSetpoint.Request(
                p_ref=call.p, q_ref=call.q, mode=call.mode, dry_run=call.op == DRY_RUN,
                plan=call.plan), ns)
        req = ReserveSetpoint.Request(
            op=self._OPS[call.op], txn_id=call.txn_id, p_ref=call.p, q_ref=call.q,
            mode=call.mode, plan=call.plan, switch_time=call.switch_time,
            deadline=call.deadline, switch_step=call.switch_step)
        return req if call.op == tpc.STATUS else self.node.signed_reservation(req, ns)

    def send(self, call, done):
        fut = self._client(call).call_async(self.request(call))

        def answered(f):
            try:
                ans = _answer(call.op, f.result())
            except Exception as exc:      # noqa: BLE001  never out of the executor's callback
                self.node.get_logger().error(f'unreadable {call.op} answer from '
                                             f'{call.inverter}: {exc!r}')
                ans = None
            done(ans)
        fut.add_done_callback(answered)
        return fut

    def cancel(self, call, handle) -> None:
        self._client(call).remove_pending_request(handle)


def _answer(op: str, r):
    """The coordinator's Answer from a service reply (None: no reply)."""
    if r is None:
        return None
    if op in (tpc.RESTORE, DRY_RUN):
        return Answer(ok=(bool(r.scheduled) and not r.refused) if op == tpc.RESTORE
                      else not r.refused,
                      reason=r.error, admitted=bool(r.admitted), certificate=r.certificate,
                      certificate_reason=r.certificate.reason, plan_status=r.plan_status,
                      plan_duration_steps=int(r.plan_duration_steps),
                      segments=tuple(r.segments))
    return Answer(ok=bool(r.ok), reason=r.reason, certificate=r.certificate,
                  certificate_reason=r.certificate.reason,
                  previous=(r.previous_p, r.previous_q), state=r.state, txn_id=r.txn_id,
                  plan_status=r.plan_status, plan_duration_steps=int(r.plan_duration_steps),
                  segments=tuple(r.segments))


def fleet_model_values(values: dict, fleet) -> dict:
    """``values`` (the declared parameters) with the fleet file's ``model`` / ``envelope``
    (:func:`inv_fleet.fleet.node_model_params`) where a parameter is left at its default:
    the dispatcher proves the model its inverters prove.

    Raises ValueError when a parameter set to another value than its default contradicts
    the fleet file (the split would be proved under another model than the inverters')."""
    defaults = {sp.name: sp.default for sp in SPECS}
    out = dict(values)
    for k, want in node_model_params(fleet, 'dispatcher').items():
        got = values.get(k, defaults.get(k))
        if got == want:
            continue
        if got != defaults.get(k):
            raise ValueError(f'inv_fleet: parameter {k} = {got!r} contradicts the fleet file\'s '
                             f'{want!r} (its model / envelope): one model for the fleet')
        out[k] = want
    return out


def fleet_unit(values: dict, spec, ts: float) -> Unit:
    """The :class:`inv_fleet.fleet_model.Unit` of one inverter of the fleet: its plant and
    gain from the fleet file, the model from the dispatcher's ``plant.uncertainty.*``,
    ``control.delay``, ``grid.rate`` and ``grid.measurement_error`` (one model for the
    fleet; a bound left at 0 is that inverter's nominal value).

    Raises ValueError naming the inverter: an invalid bound, an inverter whose nominal plant
    lies outside the box (the box is meant for another plant), ``control.delay = 1`` with
    ``grid.rate = inf`` (the certificate's reason: in the box model the delayed command
    gives ``U = vg_max^2 / vg_min`` at rest, nothing is certifiable).
    """
    box, delay = fleet_unit_model(values, spec)
    try:
        return Unit(spec.params, spec.gain, ts, box, delay,
                    float(values.get('grid.rate', math.inf)),
                    float(values.get('grid.measurement_error', 0.0)))
    except DispatchError as exc:
        raise ValueError(f'inv_fleet: inverter {spec.name!r}: {exc}') from None


def fleet_unit_model(values: dict, spec) -> tuple:
    """``(box or None, delay)`` of one inverter of the fleet from the dispatcher's
    ``plant.uncertainty.*`` and ``control.delay`` (one box for the fleet; a bound left at
    0 is that inverter's nominal value).

    Raises ValueError naming the inverter: an invalid bound, an inverter whose nominal plant
    lies outside the box (the box is meant for another plant).
    """
    try:
        box, delay = loop_model_from(values, spec.params)
    except ValueError as exc:
        raise ValueError(f'inv_fleet: inverter {spec.name!r}: {exc}') from None
    if box is not None:
        p = spec.params
        (r_lo, r_hi), (l_lo, l_hi), om = box
        om = om or (p.omega, p.omega)
        if not (r_lo <= p.r <= r_hi and l_lo <= p.l <= l_hi and om[0] <= p.omega <= om[1]):
            raise ValueError(f'inv_fleet: inverter {spec.name!r}: its nominal plant (R = '
                             f'{p.r:g} ohm, L = {p.l:g} H, omega = {p.omega:g} rad/s) is '
                             f'outside the declared box ({describe_model(box, 0)})')
    return box, delay


class DispatcherNode(Node):
    """Thin ROS wrapper around :mod:`inv_fleet.dispatch` for the fleet of ``fleet_file``."""

    def __init__(self, *, context=None, namespace: str = NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('dispatcher', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        v = declare(self, SPECS)
        if not v['fleet_file']:
            raise ValueError('inv_fleet: parameter fleet_file (the fleet YAML) is required')
        try:
            self.fleet = load_fleet(v['fleet_file'])
        except FleetError as exc:
            raise ValueError(f'inv_fleet: {exc}') from None
        v = fleet_model_values(v, self.fleet)
        self._values = v
        self.sign_key = dispatcher_key(v)
        self.fleet_auth = fleet_verifier(v, self.sign_key, self.get_namespace())
        self.model = FleetModel([fleet_unit(v, s, self.fleet.ts)
                                 for s in self.fleet.inverters])
        self.feeder = None
        if v['feeder']:
            # on demand: pandapower (about 3 s), only when a feeder is configured
            from inv_feeder.feeder import load_feeder
            from inv_feeder.network import build
            try:
                self.feeder = build(load_feeder(v['feeder']))
            except FeederError as exc:
                raise ValueError(f'inv_fleet: {exc}') from None
            if self.feeder.feeder.names != self.fleet.names:
                raise ValueError(f'inv_fleet: the feeder\'s inverters {list(self.feeder.feeder.names)} '
                                 f'are not the fleet\'s {list(self.fleet.names)}')
        self._latest = {s.name: None for s in self.fleet.inverters}
        self.requests = 0
        #: wall times (s) of the last request's parts: search_s (split search + certify),
        #: bound_s (the cvxpy bound), admissions_s (send to the last admission's answer)
        self.last_timing = {}
        # Every inverter's latest measurement, without a callback per sample: the readers
        # keep the last sample (KEEP_LAST 1) on a private node no executor spins, and are
        # polled (take) at 20 Hz and on every request. A callback per sample cost this
        # process ~10 % of a core per inverter at 1 kHz (N kHz of Python wake-ups).
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._state_node = rclpy.create_node('dispatcher_states', namespace=namespace,
                                             context=self.context)
        self._meas_subs = {
            s.name: self._state_node.create_subscription(
                Measurement, topics.qualified(s.namespace, topics.MEASUREMENT),
                lambda _d: None, qos, raw=True)
            for s in self.fleet.inverters}
        self._poll_lock = threading.Lock()
        self.create_timer(0.05, self._poll_measurements)
        # the admission calls: a private node on its own executor thread (rclpy's
        # EventsExecutor: the SingleThreadedExecutor's Python wait-set loop adds its own
        # milliseconds to every answer, measured on the load clients, bench/_floor.py)
        self._client_node = rclpy.create_node('dispatcher_clients', namespace=namespace,
                                              context=self.context)
        self._adm_clients = {
            s.name: self._client_node.create_client(
                RequestSetpoint, topics.qualified(s.namespace, topics.REQUEST_SETPOINT),
                qos_profile=QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            for s in self.fleet.inverters}
        self._reserve_clients = {
            s.name: self._client_node.create_client(
                ReserveSetpoint, topics.qualified(s.namespace, topics.RESERVE_SETPOINT),
                qos_profile=QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            for s in self.fleet.inverters}
        self._client_exec = default_executor(self.context)
        self._client_exec.add_node(self._client_node)
        self._client_spin = SpinThread(self._client_exec, name='dispatcher-clients').start()
        self._lock = threading.Lock()
        self.create_service(RequestFleet, SERVICE, self._on_request,
                            qos_profile=QoSProfile(depth=100,
                                                   reliability=ReliabilityPolicy.RELIABLE))
        self._warm = self.create_timer(0.01, self._warm_up)
        self._stopping = threading.Event()
        #: the dry runs, the two-phase commits and the recovery, over the clients above
        self.coordinator = CommitCoordinator(
            self.fleet.names, _AdmissionTransport(self), self.get_logger(),
            stopping=self._stopping.is_set, recovery_mode=self._values['recovery'])
        self._recover_timer = None
        if not self.recovery['done']:
            self._recover_timer = self.create_timer(
                max(1e-3, float(v['recovery_delay'])), self._on_recover_timer)

    @property
    def recovery(self) -> dict:
        """The report of the recovery after a restart (:attr:`CommitCoordinator.recovery`)."""
        return self.coordinator.recovery

    @property
    def transactions(self) -> list:
        """The finished Transactions, newest last (the last 20)."""
        return self.coordinator.transactions

    def signed_reservation(self, req, namespace: str):
        """``req`` (a ReserveSetpoint request) signed with the dispatcher key for the inverter
        suite ``namespace`` (unsigned without a key: every admission refuses it then)."""
        if self.sign_key is None:
            return req
        return sign_message(req, self.sign_key, ReservationFields, namespace)

    def _authorize(self, request, response) -> bool:
        """Check the operator's signature of a fleet request (unsigned dry runs are open);
        on a refusal fill the response (refused, auth_code, error) and return False."""
        try:
            fields = read_fields(FleetRequestFields, request)
        except (TypeError, ValueError, OverflowError, AttributeError) as exc:
            refusal = Refusal(MALFORMED, f'fleet request cannot be checked: {exc}')
        else:
            refusal = self.fleet_auth.verify(fields, request.key_id, bytes(request.signature),
                                             time.time_ns())
        if refusal is None:
            return True
        response.refused = True
        response.auth_code = refusal.code
        response.error = f'not authorized: {refusal}'
        self.get_logger().warning(f'refused a fleet request: {response.error}',
                                  throttle_duration_sec=1.0)
        return False

    def signed(self, req, namespace: str):
        """``req`` (a RequestSetpoint request) signed with the dispatcher key for the inverter
        suite ``namespace`` (docs/security.md); unsigned when the node has no dispatcher key
        (dry runs only: the admission refuses an unsigned request to apply)."""
        if self.sign_key is None:
            return req
        return sign_message(req, self.sign_key, RequestFields, namespace)

    # ---------------------------------------------------------------- callbacks
    def _warm_up(self) -> None:
        """Build the bound's cvxpy problem once, off the first request's path, and the
        planner's route graph of every plant (background thread)."""
        self._warm.cancel()

        def plans():
            try:
                from inv_certificate.plan import warm_up   # the planner, loaded off the start
                for params in {s.params for s in self.fleet.inverters}:
                    warm_up(params)
            except Exception as exc:  # noqa: BLE001  the first plan request builds it then
                self.get_logger().warning(f'planner warm-up failed: {exc!r}')
        threading.Thread(target=plans, name='dispatcher-plan-warm-up', daemon=True).start()
        if not self._values['bound']:
            return
        try:
            from inv_fleet.margin_bound import margin_upper_bound   # cvxpy: optional
            margin_upper_bound(self.model, np.zeros((self.model.n, 2)), np.zeros(2))
        except Exception as exc:      # the bound is optional; never take the node down
            self.get_logger().warning(f'margin bound unavailable: {exc!r}')

    def _on_recover_timer(self) -> None:
        try:
            with self._lock:
                self._recover()
            if self.recovery['done'] and self._recover_timer is not None:
                self._recover_timer.cancel()
        except Exception as exc:       # noqa: BLE001  never out of a callback
            self.get_logger().error(f'recovery failed: {exc!r}')

    def _recover(self) -> None:
        """One round of the recovery after a restart (docs/fleet.md section 5), under the
        request lock: :meth:`CommitCoordinator.recover`, each wait bounded by
        ``call_timeout``."""
        self.coordinator.recover(float(self.get_parameter('call_timeout').value))

    def _on_measurement(self, name: str, data: bytes) -> None:
        self._latest[name] = data           # decoded only when a request needs it

    def _poll_measurements(self) -> None:
        """Take the newest sample of every measurement reader (raw CDR; never raises)."""
        try:
            with self._poll_lock:
                for name, sub in self._meas_subs.items():
                    while True:
                        with sub.handle:
                            got = sub.handle.take_message(sub.msg_type, sub.raw)
                        if got is None:
                            break
                        self._on_measurement(name, got[0])
        except Exception as exc:       # noqa: BLE001  (destroyed at shutdown, ...)
            self.get_logger().warning(f'measurement poll failed: {exc!r}',
                                      throttle_duration_sec=5.0)

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _states(self):
        """(x0s (N, 2), [(step, run_id)], problems, grid) from the latest measurements;
        ``grid``: ``(vg (N,), stamps_ns (N,))``, every inverter's measured V_G (V) and its
        measurement's stamp (the envelopes' centre and start)."""
        self._poll_measurements()
        max_age = float(self.get_parameter('max_measurement_age').value)
        now = self._now_ns()
        x0s = np.zeros((len(self.fleet), 2))
        vgs = np.full(len(self.fleet), math.nan)
        stamps = np.zeros(len(self.fleet), dtype=np.int64)
        meta, problems = [], []
        for i, s in enumerate(self.fleet.inverters):
            data = self._latest[s.name]
            if data is None:
                problems.append(f'{s.name}: no measurement received on '
                                f'{topics.qualified(s.namespace, topics.MEASUREMENT)}')
                meta.append((0, 0))
                continue
            try:
                stamp_ns, _f, vals, _t = MEASUREMENT.decode(data)
            except ValueError as exc:
                problems.append(f'{s.name}: unreadable measurement ({exc})')
                meta.append((0, 0))
                continue
            step, run_id, _ts, p, q, vg = vals[:6]
            age = (now - stamp_ns) * 1e-9
            if not (math.isfinite(p) and math.isfinite(q)):
                problems.append(f'{s.name}: measurement with non-finite state')
            elif self.model.units[i].has_envelope and not (
                    s.params.vg_min <= vg <= s.params.vg_max):
                problems.append(f'{s.name}: measured V_G = {vg!r:.12} V is outside its bounds '
                                f'[{s.params.vg_min:g}, {s.params.vg_max:g}] V: no certificate '
                                'under the grid envelope can hold')
            elif age > max_age:
                problems.append(f'{s.name}: latest measurement is {age:.3f} s old '
                                f'(max_measurement_age {max_age:g} s)')
            x0s[i] = (p, q)
            vgs[i], stamps[i] = vg, stamp_ns
            meta.append((int(step), int(run_id)))
        return x0s, meta, problems, (vgs, stamps)

    def _switch_steps(self, meta, stamps) -> np.ndarray:
        """Per inverter, the steps from its latest measurement to the switch step a commit
        asks for (:func:`inv_fleet.fleet_model.steps_to_switch`, now on the host clock)."""
        g = self.get_parameter
        return steps_to_switch([m[0] for m in meta], stamps, ts=self.fleet.ts,
                               switch_steps=int(g('switch_steps').value),
                               lead_s=float(g('commit_lead').value), now_ns=time.time_ns())

    def _on_request(self, request, response):
        self.requests += 1
        try:
            with self._lock:                   # one fleet request at a time
                if not self.recovery['done']:
                    self._recover()            # a restart's leftovers first (bounded)
                self._handle(request, response)
        except Exception as exc:               # last resort: never let a request take us down
            self.get_logger().error(f'fleet request failed: {exc!r}')
            response.refused = True
            response.error = f'internal error: {exc!r}'
        return response

    def _handle(self, request, response) -> None:
        if not self._authorize(request, response):
            return
        p, q = request.p_total, request.q_total
        if not (math.isfinite(p) and math.isfinite(q)):
            response.refused, response.error = True, f'P_total and Q_total must be finite, ' \
                                                     f'got [{p!r}, {q!r}]'
            return
        if abs(p) > MAX_TOTAL or abs(q) > MAX_TOTAL:
            response.refused, response.error = True, (f'|P_total|, |Q_total| must be at most '
                                                      f'{MAX_TOTAL:g} W / var')
            return
        if request.mode not in ('', 'sampled'):
            response.refused, response.error = True, (f'mode {request.mode!r}: a fleet split '
                                                      f'is certified in mode sampled only')
            return
        x0s, meta, problems, (vgs, stamps) = self._states()
        if problems:
            response.refused = True
            response.error = 'cannot split: ' + '; '.join(problems)
            return
        try:
            budget = float(self.get_parameter('search_budget').value)
            # every certificate under the model: the envelope from each inverter's measured
            # V_G to the switch step a commit asks for (a dry run too: the same proposal)
            grid = dict(vg=vgs, steps=self._switch_steps(meta, stamps))
            # the bound (cvxpy) is computed off the search's path: while the admissions'
            # answers are on the way (dry run), or after the search (commit, unachievable)
            d = dispatch(self.model, x0s, [p, q], bound=False, names=self.fleet.names,
                         budget_s=budget if budget > 0 else None, plan=bool(request.plan),
                         **grid)
            if self.feeder is not None:
                # on demand: pandapower through inv_feeder, only with a feeder
                from inv_fleet.network_cut import network_cut
                d = network_cut(self.feeder, self.model, x0s, d, names=self.fleet.names,
                                budget_s=budget if budget > 0 else None, **grid)
        except (DispatchError, FeederError) as exc:
            response.refused, response.error = True, str(exc)
            return
        want_bound = bool(self._values['bound'])
        self.last_timing = {'search_s': d.compute_time_s}
        if d.shares is not None and request.dry_run:
            out = self._share_msgs(d, x0s, meta)
            runs = self.coordinator.send_dry_runs(
                {sh.name: (sh.p_ref, sh.q_ref) for sh in out}, plan=bool(request.plan),
                timeout=float(self.get_parameter('call_timeout').value))
            if want_bound:
                d = self._bounded(d, x0s)
            shares = _reported(out, self.coordinator.collect_dry_runs(runs))
            self.last_timing['admissions_s'] = time.perf_counter() - runs.t_send
            self._fill(response, d)
            response.shares = shares
            reason = d.reason
            bad = [f'{s.name}: {s.error}' for s in shares if not s.admitted]
            if bad:
                response.achievable = False
                reason += '; not confirmed by every inverter\'s admission: ' + '; '.join(bad)
            response.reason = reason
            return
        if want_bound:
            d = self._bounded(d, x0s)
        self._fill(response, d)
        reason = d.reason
        if d.shares is not None and not request.dry_run and not d.achievable:
            response.shares = self._share_msgs(d, x0s, meta)
            response.reason = reason + '; nothing applied (the request is not achievable)'
            return
        if d.shares is not None and not request.dry_run:
            shares, txn = self._commit(d, x0s, meta, plan=bool(request.plan))
            response.shares = shares
            response.applied = txn.phase == 'committed'
            response.achievable = response.applied
            why = '; '.join(f'{n}: {st} ({r})' for n, (st, r) in txn.states().items() if r)
            response.reason = (f'{reason}; transaction {txn.txn_id}: {txn.phase}'
                               + (f' ({why})' if why and not response.applied else ''))
            return
        response.reason = reason

    def _bounded(self, d, x0s):
        """``d`` with the margin bound (a failure of the optional bound is logged, not fatal)."""
        try:
            d = with_bound(self.model, x0s, d)
        except Exception as exc:     # noqa: BLE001  the bound is optional
            self.get_logger().warning(f'margin bound failed: {exc!r}')
        self.last_timing['bound_s'] = d.bound_time_s
        return d

    def _fill(self, response, d) -> None:
        """The dispatch's fields of a RequestFleet response (not the shares)."""
        response.achievable = d.achievable
        response.applied = False
        response.p_total, response.q_total = d.total
        response.alpha = float(d.alpha)
        response.current_p, response.current_q = d.current
        response.min_margin = float(d.min_margin)
        response.has_bound = d.bound is not None
        response.bound = float(d.bound) if d.bound is not None else math.nan
        response.gap = float(d.gap) if d.gap is not None else math.nan
        response.bound_status = d.bound_status
        response.binding = [self.fleet.names[i] for i in d.binding]
        response.compute_time_s = float(d.compute_time_s)

    def _share_msgs(self, d, x0s, meta) -> list:
        """One Share per inverter from the dispatch (no admission's word yet)."""
        out = []
        for i, s in enumerate(self.fleet.inverters):
            sh = Share()
            sh.name = s.name
            sh.p_ref, sh.q_ref = (float(v) for v in d.shares[i])
            sh.x0_p, sh.x0_q = (float(v) for v in x0s[i])
            sh.measurement_step, sh.run_id = meta[i]
            c = d.certificates[i]
            pl = d.plans[i] if d.plans else None
            if pl is not None:           # planned: the plan's proof, not the one step's
                c = pl.certificate
                sh.plan_duration_steps = int(pl.duration_steps)
            sh.margin = float(min(c.margin_lower, c.margin_upper))
            sh.plan_status = d.plan_status[i] if d.plan_status else ''
            out.append(sh)
        return out

    def _commit(self, d, x0s, meta, *, plan: bool = False):
        """Two-phase commit of the split ``d`` (:meth:`CommitCoordinator.commit`, the
        timeouts and lead from the parameters): (Share list, the finished Transaction)."""
        out = self._share_msgs(d, x0s, meta)
        g = self.get_parameter
        steps = int(g('switch_steps').value)
        txn, reports = self.coordinator.commit(
            {sh.name: (sh.p_ref, sh.q_ref) for sh in out}, plan=plan,
            switch_step=(max(m[0] for m in meta) + steps) if steps > 0 else 0,
            lead=float(g('commit_lead').value),
            prepare_timeout=float(g('prepare_timeout').value),
            commit_timeout=float(g('commit_timeout').value),
            restore_timeout=float(g('restore_timeout').value),
            hold_before_commit=float(g('hold_before_commit').value))
        return _reported(out, reports), txn

    def destroy_node(self):
        self._stopping.set()          # an in-flight commit is abandoned, as by a kill
        try:
            self.fleet_auth.nonces.close()
            self._client_spin.stop(timeout=2.0)
            self._client_node.destroy_node()
            self._state_node.destroy_node()
        except Exception:         # the context may be shutting down
            pass
        return super().destroy_node()


def main(args=None) -> int:
    return run_node(DispatcherNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

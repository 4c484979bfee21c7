"""Dispatcher node: the ``request_fleet`` service of a fleet of inverters.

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

The admission calls go out on a private client node with its own executor
thread, so the service callback can wait for them (bounded) whatever executor
spins this node. Nothing raises out of a callback.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from inv_core import ParamSpec
from inv_interfaces.msg import Measurement, Share
from inv_interfaces.srv import RequestFleet, RequestSetpoint, ReserveSetpoint
from inv_ros import topics
from inv_ros.cdr import MEASUREMENT
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_ros.spin import SpinThread

from inv_fleet import commit as tpc
from inv_fleet.dispatch import dispatch, with_bound
from inv_feeder.feeder import FeederError
from inv_fleet.fleet_model import DispatchError, FleetModel, Unit
from inv_fleet.fleet import FleetError, load_fleet

__all__ = ['DispatcherNode', 'SPECS', 'NAMESPACE', 'SERVICE', 'main']

#: The dispatcher's namespace and service (relative to it).
NAMESPACE = '/fleet'
SERVICE = 'request_fleet'
#: |P_total|, |Q_total| above this are refused (W, var).
MAX_TOTAL = 1e8

SPECS = (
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
    ParamSpec('commit_lead', 3.5, 'commit: switch time = start + this (host clock); must '
              'cover prepare_timeout + commit_timeout', 's', 1e-3, 60.0),
    ParamSpec('switch_steps', 0, 'lockstep barrier: switch at the common step (largest '
              'measured step + this) instead of mapping the switch time (0: map the time)',
              'steps', 0, 1000000),
    ParamSpec('recovery', 'abort', 'on start (and before the first request): ask every inverter '
              'for STATUS and ABORT the reservations of transactions this dispatcher does not '
              'know (abort); also RESTORE inverters where an unknown transaction committed '
              'but not everywhere (restore); or nothing (off)', choices=('abort', 'restore',
                                                                          'off'),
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


def _dispatcher_key(v):
    """The dispatcher's private key from the path parameters, None if there is no file.

    Raises ValueError (KeyFileError) with one line for a file that exists but is not a
    usable private key (group/world readable, not Ed25519).
    """
    from inv_auth.keys import KeyPaths, load_private_key
    paths = KeyPaths.resolve(v['keys_dir'] or None)
    f = Path(v['dispatcher_key_file']).expanduser() if v['dispatcher_key_file'] else \
        paths.keys_dir / 'dispatcher.key'
    if not f.exists():
        return None
    return load_private_key(f, what='dispatcher key')


def _fleet_verifier(v, own_key, namespace):
    """The check of operator-signed fleet requests (docs/security.md §4b): trusted operators
    from ``trusted_keys_dir`` (none if it does not exist: then only unsigned dry runs pass),
    never the dispatcher's own key; nonces in ``KEYS_DIR/state/fleet.nonces`` when the key
    directory exists (else in memory)."""
    from inv_auth.signed import FleetRequestFields
    from inv_auth.verifiers import NonceVerifier
    from inv_auth.keys import KeyPaths, key_id, load_trusted_keys
    from inv_auth.node_auth import state_file
    from inv_auth.noncestore import NonceStore
    paths = KeyPaths.resolve(v['keys_dir'] or None, trusted_dir=v['trusted_keys_dir'] or None)
    trusted = load_trusted_keys(paths.trusted_dir) if paths.trusted_dir.is_dir() else {}
    if own_key is not None:
        trusted.pop(key_id(own_key), None)
    path = v['nonce_store_file'] or (state_file(paths.keys_dir, namespace, 'nonces')
                                     if paths.keys_dir.is_dir() else None)
    if path is not None and not v['nonce_store_file']:
        Path(path).parent.mkdir(mode=0o700, exist_ok=True)     # DIR/state, owner only
    return NonceVerifier(FleetRequestFields, trusted, float(v['request_window']),
                         NonceStore(path), max_future_s=float(v['max_clock_skew']),
                         namespace=namespace)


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
        self._values = v
        self.sign_key = _dispatcher_key(v)
        self.fleet_auth = _fleet_verifier(v, self.sign_key, self.get_namespace())
        self.model = FleetModel([Unit(s.params, s.gain, self.fleet.ts)
                                 for s in self.fleet.inverters])
        self.feeder = None
        if v['feeder']:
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
        from inv_ros.nodemain import default_executor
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
        self.transactions = []          # finished Transactions, newest last (kept: 20)
        self._client_exec = default_executor(self.context)
        self._client_exec.add_node(self._client_node)
        self._client_spin = SpinThread(self._client_exec, name='dispatcher-clients').start()
        self._lock = threading.Lock()
        self.create_service(RequestFleet, SERVICE, self._on_request,
                            qos_profile=QoSProfile(depth=100,
                                                   reliability=ReliabilityPolicy.RELIABLE))
        self._warm = self.create_timer(0.01, self._warm_up)
        self._stopping = threading.Event()
        #: recovery after a restart: statuses (name -> dict or None), actions sent, results
        self.recovery = {'done': self._values['recovery'] == 'off', 'statuses': {},
                         'unknown': [], 'actions': [], 'results': {}, 'half_applied': []}
        self._recover_timer = None
        if not self.recovery['done']:
            self._recover_timer = self.create_timer(
                max(1e-3, float(v['recovery_delay'])), self._on_recover_timer)

    def signed_reservation(self, req, namespace: str):
        """``req`` (a ReserveSetpoint request) signed with the dispatcher key for the inverter
        suite ``namespace`` (unsigned without a key: every admission refuses it then)."""
        if self.sign_key is None:
            return req
        from inv_auth.signed import ReservationFields, sign_message
        return sign_message(req, self.sign_key, ReservationFields, namespace)

    def _authorize(self, request, response) -> bool:
        """Check the operator's signature of a fleet request (unsigned dry runs are open);
        on a refusal fill the response (refused, auth_code, error) and return False."""
        import time as _time
        from inv_auth.signed import FleetRequestFields, read_fields
        from inv_auth.verifiers import MALFORMED, Refusal
        try:
            fields = read_fields(FleetRequestFields, request)
        except (TypeError, ValueError, OverflowError, AttributeError) as exc:
            refusal = Refusal(MALFORMED, f'fleet request cannot be checked: {exc}')
        else:
            refusal = self.fleet_auth.verify(fields, request.key_id, bytes(request.signature),
                                             _time.time_ns())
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
        from inv_auth.signed import RequestFields, sign_message
        return sign_message(req, self.sign_key, RequestFields, namespace)

    # ---------------------------------------------------------------- callbacks
    def _warm_up(self) -> None:
        """Build the bound's cvxpy problem once, off the first request's path, and the
        planner's route graph of every plant (background thread)."""
        self._warm.cancel()

        def plans():
            try:
                from inv_certificate.plan import warm_up
                for params in {s.params for s in self.fleet.inverters}:
                    warm_up(params)
            except Exception as exc:  # noqa: BLE001  the first plan request builds it then
                self.get_logger().warning(f'planner warm-up failed: {exc!r}')
        threading.Thread(target=plans, name='dispatcher-plan-warm-up', daemon=True).start()
        if not self._values['bound']:
            return
        try:
            from inv_fleet.margin_bound import margin_upper_bound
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
        """Recovery after a restart (docs/fleet.md section 5), under the request lock.

        STATUS to every inverter that has not answered one yet (bounded by
        ``call_timeout``); once every inverter answered, the actions of
        :func:`inv_fleet.commit.recovery_actions` for the transactions this process does
        not know: ABORT of their reservations (``recovery`` abort or restore) and, with
        ``recovery`` restore, the RESTORE of inverters where one committed but not
        everywhere (with abort these are only reported: a later admit at one inverter is
        indistinguishable from a transaction that died half-way). Reported in
        ``self.recovery`` and the log.
        """
        rec = self.recovery
        if rec['done']:
            return
        timeout = float(self.get_parameter('call_timeout').value)
        deadline = time.monotonic() + timeout
        pending = []
        for s in self.fleet.inverters:
            if rec['statuses'].get(s.name) is not None:
                continue
            cli = self._reserve_clients[s.name]
            if not cli.service_is_ready():
                continue
            ev = threading.Event()
            fut = cli.call_async(ReserveSetpoint.Request(op=ReserveSetpoint.Request.STATUS,
                                                         txn_id=''))
            fut.add_done_callback(lambda _f, ev=ev: ev.set())
            pending.append((s.name, fut, ev))
        for name, fut, ev in pending:
            if not ev.wait(max(0.0, deadline - time.monotonic())):
                self._reserve_clients[name].remove_pending_request(fut)
                continue
            r = fut.result()
            if r is not None:
                rec['statuses'][name] = {'state': r.state, 'txn_id': r.txn_id,
                                         'previous': (r.previous_p, r.previous_q)}
        if any(rec['statuses'].get(n) is None for n in self.fleet.names):
            return                         # again at the next attempt / request
        known = {t.txn_id for t in self.transactions}
        statuses = {n: (st if st['txn_id'] not in known else None)
                    for n, st in rec['statuses'].items()}
        acts = tpc.recovery_actions(rec['statuses'])
        acts = [a for a in acts if a.txn_id not in known]
        rec['unknown'] = sorted({st['txn_id'] for st in statuses.values()
                                 if st is not None and st['state'] in ('reserved', 'committed')
                                 and st['txn_id']})
        rec['half_applied'] = sorted({a.txn_id for a in acts if a.op == tpc.RESTORE})
        if self._values['recovery'] != 'restore':
            acts = [a for a in acts if a.op != tpc.RESTORE]
        rec['actions'] = acts
        deadline = time.monotonic() + timeout
        sent = []
        for a in acts:
            if a.op == tpc.RESTORE:
                cli = self._adm_clients[a.inverter]
                ns = self.fleet.get(a.inverter).namespace
                req = self.signed(RequestSetpoint.Request(p_ref=a.p, q_ref=a.q, mode='sampled',
                                                          dry_run=False), ns)
            else:
                cli = self._reserve_clients[a.inverter]
                req = self.signed_reservation(      # unsigned ABORTs are refused
                    ReserveSetpoint.Request(op=ReserveSetpoint.Request.ABORT, txn_id=a.txn_id),
                    self.fleet.get(a.inverter).namespace)
            ev = threading.Event()
            fut = cli.call_async(req)
            fut.add_done_callback(lambda _f, ev=ev: ev.set())
            sent.append((a, fut, ev))
        for a, fut, ev in sent:
            key = f'{a.inverter}:{a.op}:{a.txn_id}'
            if not ev.wait(max(0.0, deadline - time.monotonic())):
                rec['results'][key] = 'no answer'
                continue
            r = fut.result()
            if a.op == tpc.RESTORE:
                ok = bool(r.scheduled) and not r.refused
                rec['results'][key] = 'ok' if ok else f'refused: {r.error or r.certificate.reason}'
            else:
                rec['results'][key] = 'ok' if r.ok else f'refused: {r.reason}'
        rec['done'] = True
        log = self.get_logger()
        if rec['unknown']:
            log.warning(f'recovery: transactions not known to this dispatcher: '
                        f'{", ".join(rec["unknown"])}; sent: '
                        + (', '.join(f'{k} -> {v}' for k, v in rec['results'].items())
                           or 'nothing')
                        + (f'; half-applied (restore not enabled, every inverter is on a '
                           f'certified setpoint): {", ".join(rec["half_applied"])}'
                           if rec['half_applied'] and self._values['recovery'] != 'restore'
                           else ''))
        else:
            log.info('recovery: no unknown transaction at any inverter')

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
        """(x0s (N, 2), [(step, run_id)], problems) from the latest measurements."""
        self._poll_measurements()
        max_age = float(self.get_parameter('max_measurement_age').value)
        now = self._now_ns()
        x0s = np.zeros((len(self.fleet), 2))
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
            step, run_id, _ts, p, q = vals[:5]
            age = (now - stamp_ns) * 1e-9
            if not (math.isfinite(p) and math.isfinite(q)):
                problems.append(f'{s.name}: measurement with non-finite state')
            elif age > max_age:
                problems.append(f'{s.name}: latest measurement is {age:.3f} s old '
                                f'(max_measurement_age {max_age:g} s)')
            x0s[i] = (p, q)
            meta.append((int(step), int(run_id)))
        return x0s, meta, problems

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
        x0s, meta, problems = self._states()
        if problems:
            response.refused = True
            response.error = 'cannot split: ' + '; '.join(problems)
            return
        try:
            budget = float(self.get_parameter('search_budget').value)
            # the bound (cvxpy) is computed off the search's path: while the admissions'
            # answers are on the way (dry run), or after the search (commit, unachievable)
            d = dispatch(self.model, x0s, [p, q], bound=False, names=self.fleet.names,
                         budget_s=budget if budget > 0 else None, plan=bool(request.plan))
            if self.feeder is not None:
                from inv_fleet.network_cut import network_cut
                d = network_cut(self.feeder, self.model, x0s, d, names=self.fleet.names,
                                budget_s=budget if budget > 0 else None)
        except (DispatchError, FeederError) as exc:
            response.refused, response.error = True, str(exc)
            return
        want_bound = bool(self._values['bound'])
        self.last_timing = {'search_s': d.compute_time_s}
        if d.shares is not None and request.dry_run:
            pending = self._send_dry_runs(d, x0s, meta, plan=bool(request.plan))
            if want_bound:
                d = self._bounded(d, x0s)
            shares = self._collect_dry_runs(pending)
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
        """Two-phase commit of the split ``d``: (Share list, the finished Transaction).

        ``plan``: every reservation op carries ``plan`` (each admission plans a share that
        one step does not reach from its own prediction at the switch; the share then
        reports the admission's plan), and a compensating RESTORE asks with ``plan``.
        Bounded: the transaction is final by ``prepare + commit + restore timeouts``
        after its start (the loop also stops a little after that bound).
        """
        import queue
        import uuid
        out = self._share_msgs(d, x0s, meta)
        by_name = {sh.name: sh for sh in out}
        g = self.get_parameter
        shares = {sh.name: (sh.p_ref, sh.q_ref) for sh in out}
        txn = tpc.Transaction(f'txn-{uuid.uuid4().hex[:12]}', shares, dict(shares),
                              now=time.time(), lead=float(g('commit_lead').value),
                              prepare_timeout=float(g('prepare_timeout').value),
                              commit_timeout=float(g('commit_timeout').value),
                              restore_timeout=float(g('restore_timeout').value))
        steps = int(g('switch_steps').value)
        switch_step = (max(m[0] for m in meta) + steps) if steps > 0 else 0
        replies: queue.Queue = queue.Queue()
        ops = {tpc.PREPARE: ReserveSetpoint.Request.PREPARE,
               tpc.COMMIT: ReserveSetpoint.Request.COMMIT,
               tpc.ABORT: ReserveSetpoint.Request.ABORT}

        def send(actions):
            for a in actions:
                ns = next(s.namespace for s in self.fleet.inverters if s.name == a.inverter)
                if a.op == tpc.RESTORE:
                    cli = self._adm_clients[a.inverter]
                    req = self.signed(RequestSetpoint.Request(p_ref=a.p, q_ref=a.q,
                                                              mode='sampled', dry_run=False,
                                                              plan=plan), ns)
                else:
                    cli = self._reserve_clients[a.inverter]
                    req = self.signed_reservation(ReserveSetpoint.Request(
                        op=ops[a.op], txn_id=a.txn_id, p_ref=a.p, q_ref=a.q, mode='sampled',
                        plan=plan, switch_time=a.switch_time, deadline=a.deadline,
                        switch_step=switch_step), ns)
                if not cli.service_is_ready():
                    continue                   # silent: the phase timeout handles it
                fut = cli.call_async(req)
                fut.add_done_callback(lambda f, a=a: replies.put((a, f)))

        send(txn.start())
        hard_end = txn.end_bound + 0.5
        while not txn.done and time.time() < hard_end and not self._stopping.is_set():
            try:
                a, f = replies.get(timeout=0.005)
            except queue.Empty:
                send(txn.on_tick(time.time()))
                continue
            r = f.result()
            if r is None:
                continue
            if a.op == tpc.RESTORE:
                ok = bool(r.scheduled) and not r.refused
                why = r.error or ('' if ok else f'restore not certified: {r.certificate.reason}')
            else:
                ok, why = bool(r.ok), r.reason
                if a.op == tpc.PREPARE:
                    sh = by_name[a.inverter]
                    sh.answered = True
                    if ok:
                        sh.certificate = r.certificate
                        self._plan_of_reply(sh, r, plan)
                    elif plan and r.plan_status:
                        sh.plan_status = r.plan_status
                elif a.op == tpc.COMMIT and ok:
                    # re-certified at COMMIT; carries the id the controller applies
                    by_name[a.inverter].certificate = r.certificate
                    self._plan_of_reply(by_name[a.inverter], r, plan)
            prev = (r.previous_p, r.previous_q) if a.op == tpc.PREPARE and ok else None
            send(txn.on_reply(a.inverter, a.op, ok, why, time.time(), previous=prev))
            send(txn.on_tick(time.time()))
        if self._stopping.is_set() and not txn.done:
            self.get_logger().warning(f'{txn.txn_id}: abandoned in phase {txn.phase} (the '
                                      'node is stopping): reservations expire at their '
                                      'deadline, the next start recovers the rest')
        for name, (state, why) in txn.states().items():
            sh = by_name[name]
            sh.admitted = state == 'committed' and txn.phase == 'committed'
            if not sh.admitted:
                sh.error = f'{state}: {why}' if why else state
        for t, text in txn.log:
            self.get_logger().info(f'{txn.txn_id}: {text}')
        self.transactions = (self.transactions + [txn])[-20:]
        return out, txn

    @staticmethod
    def _plan_of_reply(sh, r, plan: bool) -> None:
        """The admission's own plan of the share (a PREPARE's or COMMIT's reply) into
        the Share: its status, duration and segments (direct: none)."""
        if not plan:
            return
        sh.plan_status = r.plan_status
        sh.plan_duration_steps = int(r.plan_duration_steps)
        sh.segments = list(r.segments)

    def _ask_admissions(self, d, x0s, meta) -> list:
        """Dry-run every share at its inverter's admission, in parallel, bounded."""
        return self._collect_dry_runs(self._send_dry_runs(d, x0s, meta))

    def _send_dry_runs(self, d, x0s, meta, plan: bool = False):
        """Send every share's dry run (asynchronous): the pending state for
        :meth:`_collect_dry_runs`."""
        timeout = float(self.get_parameter('call_timeout').value)
        t_send = time.perf_counter()
        deadline = time.monotonic() + timeout
        out, futs = self._share_msgs(d, x0s, meta), []
        for i, s in enumerate(self.fleet.inverters):
            sh = out[i]
            cli = self._adm_clients[s.name]
            if not cli.service_is_ready() and not cli.wait_for_service(
                    timeout_sec=max(0.0, deadline - time.monotonic())):
                sh.error = (f'timeout: {topics.qualified(s.namespace, topics.REQUEST_SETPOINT)} '
                            f'not available within {timeout:g} s')
                futs.append(None)
                continue
            req = self.signed(RequestSetpoint.Request(p_ref=sh.p_ref, q_ref=sh.q_ref,
                                                      mode='sampled', dry_run=True, plan=plan),
                              s.namespace)
            ev = threading.Event()
            fut = cli.call_async(req)
            fut.add_done_callback(lambda _f, ev=ev: ev.set())
            futs.append((fut, ev))
        return out, futs, deadline, timeout, t_send

    def _collect_dry_runs(self, pending) -> list:
        """Wait (bounded by ``call_timeout`` from the send) for the dry runs' answers."""
        out, futs, deadline, timeout, t_send = pending
        for i, (sh, f) in enumerate(zip(out, futs)):
            if f is None:
                continue
            fut, ev = f
            if not ev.wait(max(0.0, deadline - time.monotonic())):
                self._adm_clients[sh.name].remove_pending_request(fut)
                sh.error = f'timeout: no answer from {sh.name}\'s admission within {timeout:g} s'
                continue
            r = fut.result()
            sh.answered = True
            if r.refused:
                sh.error = f'refused by its admission: {r.error}'
                continue
            sh.certificate = r.certificate
            sh.admitted = bool(r.admitted)
            if r.plan_status:            # the admission's own plan, from its prediction
                sh.plan_status = r.plan_status
                sh.plan_duration_steps = int(r.plan_duration_steps)
                sh.segments = list(r.segments)
            if not r.admitted:
                sh.error = (f'rejected by its admission: {r.certificate.reason}'
                            + (f' ({r.error})' if r.error else ''))
        self.last_timing['admissions_s'] = time.perf_counter() - t_send
        return out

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

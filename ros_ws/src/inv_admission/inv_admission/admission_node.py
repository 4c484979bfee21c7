"""Admission node: the ``request_setpoint`` service and the ``decisions`` topic.

Every name is relative, in the suite's namespace (default ``/inverter``; see
:mod:`inv_ros.topics`; ``--ros-args -r __ns:=/inv2`` moves all of them):
service ``request_setpoint`` (inv_interfaces/RequestSetpoint), publishes
``decisions`` (Decision, every request) and ``setpoint`` (scheduled setpoints
with their certificate and the ``pairing_token``); subscribes ``measurement``
and ``setpoint_ack`` (the controller's final word on setpoints and gain changes); with
``write_window`` (against a SunSpec device) also the driver's ``write_window``: single
setpoints are certified over the device's measured write window (docs/device.md).

(Just over 600 lines: the node wires one core, :class:`inv_admission.admission.Admission`,
to its service, the fleet's reservations, the plant alarm and their diagnostics; each piece
is a few callbacks that share the node's publishers.)
"""

from __future__ import annotations

import math
import uuid

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import ParameterEvent, ParameterType, SetParametersResult
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from inv_core import (MODEL_PARAM_SPECS, PLANT_PARAM_SPECS, ParamSpec, loop_model_from,
                      plant_params_from)
from inv_ros import topics
from inv_ros.cdr import COMMAND, MEASUREMENT
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_interfaces.msg import Command, Decision, Measurement, Setpoint, SetpointAck, WriteWindow
from inv_interfaces.srv import RequestSetpoint, ReserveSetpoint

from inv_admission.admission import Admission, AdmissionConfig, Outcome
from inv_certificate.certificate import MODES
from inv_ros.conversions import certificate_from_msg, certificate_to_msg, params_from_msg

from inv_admission import authorization
from inv_admission.planning import PLAN_MARGIN
from inv_admission.reservation import OPS, Reservations, STATUS
from inv_admission.suggestions import steady_polar
from inv_certificate.plan import warm_up
from inv_certificate import PlantUncertainty
from inv_identify.alarm import PlantAlarm

from inv_admission.tube import certified_tube

#: Certificate ids of the controller's gain-change acknowledgements start with this.
GAIN_CHANGE_PREFIX = 'gain-change-'

SPECS = PLANT_PARAM_SPECS + MODEL_PARAM_SPECS + (
    ParamSpec('ts', DEFAULT_TS, 'control period of the controller', 's', 1e-6, 1.0, read_only=True),
    ParamSpec('gain', list(DEFAULT_GAIN), 'feedback gain K of the controller, row-major',
              'V^2/W', read_only=True),
    ParamSpec('lead_steps', 20, 'steps from the latest measurement to the switch', 'steps',
              1, 1000000, read_only=True),
    ParamSpec('max_measurement_age', 0.5, 'refuse requests when the latest measurement is '
              'older than this', 's', 1e-3, 3600.0),
    ParamSpec('default_mode', 'sampled', 'certificate mode of requests that name none',
              choices=MODES, read_only=True),
    ParamSpec('fleet_reservations', False, 'serve reserve_setpoint, the two-phase commit of a '
              'fleet dispatcher: every PREPARE/COMMIT/ABORT must be signed by a key in '
              'dispatchers_dir (docs/security.md)', read_only=True),
    ParamSpec('max_abs_power', 1e6, 'largest |P_ref|, |Q_ref| certified', 'W, var', read_only=True),
    ParamSpec('hold_ref', [0.0, 0.0], 'setpoint in force at the start of a simulator run',
              'W, var', read_only=True),
    ParamSpec('controller_node', 'controller', 'node whose gain parameter this node follows '
              '(through /parameter_events and its setpoint_ack); relative to this node\'s '
              'namespace unless it starts with /', read_only=True),
    ParamSpec('pairing_token', '', 'token put in every Setpoint; the controller applies only '
              'setpoints with its own (the launcher gives both the same); "" pairs only with ""',
              read_only=True),
    ParamSpec('grid.rate', math.inf, 'declared bound on |dV_G/dt|: certificates assume V_G within '
              'a band around the measurement that widens at this rate (.inf: the whole box, as '
              'without it)', 'V/s', read_only=True),
    ParamSpec('grid.measurement_error', 0.0, 'error bound of one V_G measurement', 'V', 0.0,
              100.0, read_only=True),
    ParamSpec('grid.recovery', 0.5, 'after the grid broke its envelope, refuse admissions until '
              'it has been within it this long', 's', 0.0, 3600.0, read_only=True),
    ParamSpec('noise.p', 0.0, 'per-step bound of the P measurement error', 'W', 0.0, 1e6,
              read_only=True),
    ParamSpec('noise.q', 0.0, 'per-step bound of the Q measurement error', 'var', 0.0, 1e6,
              read_only=True),
    ParamSpec('noise.vg', 0.0, 'per-step bound of the V_G measurement error', 'V', 0.0, 100.0,
              read_only=True),
    ParamSpec('write_window', False, 'against a SunSpec device (./run up --device sets it): '
              'certify single setpoints over the write window the driver measures (topic '
              'write_window: a switch at any control period of it, from the box of states), not '
              'from the state at an exact switch step', read_only=True),
    ParamSpec('plant.alarm', True, 'with a declared plant box (plant.uncertainty.*): identify '
              'R and L from the running loop (inv_identify.alarm) and watch every measurement '
              'against the certified set (inv_admission.tube); refuse new requests, ERROR on '
              '/diagnostics, once the identified plant leaves the box or a measured state '
              'leaves the set', read_only=True),
    ParamSpec('plant.alarm_window', 2000, 'steps identified by the plant alarm', 'steps', 40,
              1_000_000, read_only=True),
    ParamSpec('plant.alarm_confidence', 0.99, 'confidence of the identified box the alarm '
              'compares with the declared one', '', 0.5, 0.999999, read_only=True),
) + authorization.AUTH_SPECS


def plan_to_response(out: Outcome, response) -> None:
    """Fill the plan fields of a RequestSetpoint response from the outcome.

    ``planned``: the plan's segments; ``unreachable``: the segments of the plan to the
    suggestion (the nearest steady-admissible point); ``direct``: one segment.
    """
    from inv_interfaces.msg import PlanSegment
    response.plan_status = out.plan_status
    plan = out.plan
    if out.plan_status == 'unreachable' and plan is not None:
        plan = plan.suggestion
    if out.plan_status == 'direct' and out.certificate is not None:
        segs = ((0, tuple(out.certificate.x_ref)),)
    else:
        segs = plan.segments if plan is not None and plan.status in ('direct', 'planned') else ()
    response.segments = [PlanSegment(start_step=int(s), p_ref=float(v[0]), q_ref=float(v[1]))
                         for s, v in segs]
    response.plan_duration_steps = int(segs[-1][0]) if segs else 0
    holds = plan.holds if plan is not None else ()
    response.plan_holds_admitted = bool(
        getattr(plan.certificate, 'holds_admitted', False)) if holds else \
        out.plan_status == 'direct'


#: Depth of the admission's measurement reader (KEEP_LAST); see AdmissionNode.__init__.
MEASUREMENT_DEPTH = 20


class AdmissionNode(Node):
    """Thin ROS wrapper around :class:`inv_admission.admission.Admission`."""

    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('admission', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        v = declare(self, SPECS)
        params = plant_params_from(v)
        box, delay = loop_model_from(v, params)
        cfg = AdmissionConfig(params=params, gain=tuple(v['gain']), ts=v['ts'],
                              lead_steps=v['lead_steps'], max_age_s=v['max_measurement_age'],
                              default_mode=v['default_mode'], max_abs_power=v['max_abs_power'],
                              hold_ref=tuple(v['hold_ref']), grid_rate=float(v['grid.rate']),
                              grid_measurement_error=float(v['grid.measurement_error']),
                              grid_recovery_s=float(v['grid.recovery']),
                              noise=(float(v['noise.p']), float(v['noise.q']),
                                     float(v['noise.vg'])), uncertainty=box, delay=delay,
                              write_window=bool(v['write_window']))
        self.core = Admission(cfg, id_prefix=uuid.uuid4().hex[:8])
        # the plant alarm: is the running plant still in the box the certificates prove?
        self.alarm = None
        self._tube_due = None       # build the alarm's tube at the first measurement >= this
        if box is not None and v['plant.alarm']:
            window = int(v['plant.alarm_window'])
            self.alarm = PlantAlarm(params, float(v['ts']), PlantUncertainty(
                r=box[0], l=box[1], omega=box[2]), delay=delay, window=window,
                every=max(1, window // 4), confidence=float(v['plant.alarm_confidence']),
                noise=(float(v['noise.p']), float(v['noise.q'])))
        self.pairing_token = str(v['pairing_token'])
        # requests to apply must be signed by a trusted key; every setpoint is signed
        # (docs/security.md): a missing key is the node's one-line start-up error
        self.auth = authorization.make_auth(v, namespace=self.get_namespace(),
                                        pairing_token=self.pairing_token)
        self.requests = 0
        # Only the newest measurements are kept: a certificate is computed from the latest
        # state, and a node that fell behind (a stall, a burst of requests) skips to it
        # instead of working through a backlog while requests wait and their measurement
        # grows stale (seen: 0.9 s behind with KEEP_LAST 1000). The grid monitor judges a
        # gap between two samples by its length (grid_monitor.observe).
        qos = QoSProfile(depth=MEASUREMENT_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(Measurement, topics.MEASUREMENT,
                                 guarded(self, 'measurement', self._on_measurement), qos,
                                 raw=True)
        self.create_subscription(SetpointAck, topics.SETPOINT_ACK,
                                 guarded(self, 'setpoint ack', self._on_ack),
                                 QoSProfile(depth=100))
        if cfg.write_window:                 # the device driver's measured write window
            self.create_subscription(WriteWindow, topics.WRITE_WINDOW,
                                     guarded(self, 'write window', self._on_write_window),
                                     QoSProfile(depth=1,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        if self.alarm is not None:           # the commands the loop applied: the alarm's input
            self.create_subscription(Command, topics.COMMAND,
                                     guarded(self, 'command', self._on_command), qos, raw=True)
        self._pub_setpoint = self.create_publisher(Setpoint, topics.SETPOINT,
                                                   QoSProfile(depth=100))
        self._pub_decision = self.create_publisher(Decision, topics.DECISIONS,
                                                   QoSProfile(depth=1000))
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics',
                                               QoSProfile(depth=100))
        self._diag_sent = None                  # (level, flagged count) last published
        self.create_timer(1.0, guarded(self, 'diagnostics', self._publish_diagnostics))
        self.published = {self._pub_decision.topic_name: 0, self._pub_setpoint.topic_name: 0,
                          self._pub_diag.topic_name: 0}
        # KEEP_LAST 10 (the services default) loses a request or response whose first
        # transmission is dropped once 10 more follow before the repair (seen under load).
        self.create_service(RequestSetpoint, topics.REQUEST_SETPOINT,
                            guarded(self, 'request', self._on_request, self._refuse_request),
                            qos_profile=QoSProfile(depth=1000,
                                                   reliability=ReliabilityPolicy.RELIABLE))
        self._init_reservations(qos, serve=bool(v['fleet_reservations']))
        self.add_on_set_parameters_callback(guarded(
            self, 'parameter change', self._on_set_parameters,
            lambda reason, _changes: SetParametersResult(successful=False, reason=reason)))
        name = v['controller_node']
        self._controller_node = name if name.startswith('/') else \
            topics.qualified(self.get_namespace(), name)
        self.create_subscription(ParameterEvent, '/parameter_events',
                                 guarded(self, 'parameter event', self._on_parameter_event),
                                 QoSProfile(depth=100))
        self._warm_up_plans(cfg.params)

    def _warm_up_plans(self, params) -> None:
        """Build the planner's route graph in the background (once per plant parameters,
        ~0.6 s), so that the first plan request is not late (docs/plans.md)."""
        import threading

        def run():
            try:
                import dataclasses

                steady_polar(params, self.core.cfg.suggestion_margin)   # suggestions' map
                warm_up(params)
                warm_up(dataclasses.replace(params, u_min=params.u_min + PLAN_MARGIN,
                                            u_max=params.u_max - PLAN_MARGIN))
            except Exception as exc:  # noqa: BLE001  the first plan request builds it then
                self.get_logger().warning(f'planner warm-up failed: {exc}')
        threading.Thread(target=run, name='plan-warm-up', daemon=True).start()

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_set_parameters(self, changes):
        for p in changes:
            if p.name == 'use_sim_time':     # a /clock from anyone would move the node clock
                return SetParametersResult(successful=False, reason='use_sim_time is read-only '
                                           'at run time (docs/security.md §7)')
            if p.name == 'max_measurement_age':
                v = p.value
                if not (isinstance(v, float) and not isinstance(v, bool)
                        and math.isfinite(v) and v > 0):
                    return SetParametersResult(successful=False,
                                               reason=f'max_measurement_age must be > 0 s, got {v!r}')
                self.core.cfg = type(self.core.cfg)(**{**self.core.cfg.__dict__, 'max_age_s': v})
        return SetParametersResult(successful=True)

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        """Follow the controller's gain when it changes (so certificates keep matching)."""
        if event.node != self._controller_node:
            return
        for p in event.changed_parameters:
            if p.name == 'gain' and p.value.type == ParameterType.PARAMETER_DOUBLE_ARRAY:
                gain = [float(x) for x in p.value.double_array_value]
                self.core.on_gain_requested(gain)
                if self.core.gain_pending is not None:
                    self.get_logger().info(f'controller gain change to K={gain} pending: '
                                           'requests are refused until its setpoint_ack')

    def _on_measurement(self, data: bytes) -> None:
        try:                                   # CDR bytes: see inv_ros.cdr
            stamp_ns, _frame, v, _ = MEASUREMENT.decode(data)
        except ValueError as exc:
            self.get_logger().error(f'ignored a measurement: {exc}', throttle_duration_sec=1.0)
            return
        step, run_id, _ts, p, q, vg = v[:6]
        # age is judged from the measurement's own stamp (the simulator's node clock)
        self.core.on_measurement(step, run_id, p, q, vg, stamp_ns * 1e-9)
        if self.alarm is not None:
            before = self.alarm.status().level
            lt = self.core.latest
            if self._tube_due is not None and lt is not None and lt.step >= self._tube_due:
                self._tube_due = None         # the reference acknowledged is in force now
                self.alarm.set_tube(*certified_tube(self.core))
            self.alarm.observe(step=int(step), run_id=int(run_id), p=p, q=q, vg=vg)
            if self.alarm.status().level != before:
                self._publish_diagnostics()
        st = self.core.monitor.status
        if (st.level, len(st.flagged)) != self._diag_sent:
            self._publish_diagnostics()

    def _on_write_window(self, msg: WriteWindow) -> None:
        ref = tuple(msg.reference) if msg.reference_known else None
        cmd = (tuple(msg.command_x), tuple(msg.command_reference)) if msg.command_known \
            else None
        why = self.core.on_write_window(int(msg.run_id), int(msg.window_steps), ref,
                                        tuple(msg.quantisation), cmd, int(msg.step))
        if why:
            self.get_logger().error(why, throttle_duration_sec=1.0)

    def _on_command(self, data: bytes) -> None:
        try:
            _stamp, _frame, v, _cid = COMMAND.decode(data)
        except ValueError as exc:
            self.get_logger().error(f'ignored a command: {exc}', throttle_duration_sec=1.0)
            return
        step, run_id, u_p, u_q = v[:4]
        self.alarm.observe_command(step=int(step), run_id=int(run_id), u_p=u_p, u_q=u_q)

    def _alarm_status(self) -> DiagnosticStatus:
        """The plant alarm as a DiagnosticStatus (``<node>: plant model``)."""
        st = self.alarm.status()
        ds = DiagnosticStatus()
        ds.level = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)[st.level]
        ds.name = f'{self.get_fully_qualified_name()}: plant model'
        ds.hardware_id = self.get_namespace()
        ds.message = st.message
        ds.values = [KeyValue(key=k, value=str(val)) for k, val in st.values.items()]
        return ds

    def _publish_diagnostics(self) -> None:
        """The grid-envelope assumption on /diagnostics (OK / WARN / ERROR, observed rate)."""
        st = self.core.monitor.status
        mon = self.core.monitor
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        ds = DiagnosticStatus()
        ds.level = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)[st.level]
        ds.name = f'{self.get_fully_qualified_name()}: grid envelope'
        ds.hardware_id = self.get_namespace()
        ds.message = st.message
        values = (('declared_rate_V_per_s', f'{mon.rate:g}'),
                  ('measurement_error_V', f'{mon.e:g}'),
                  ('observed_rate_V_per_s', f'{st.observed_rate:.6g}'),
                  ('max_observed_rate_V_per_s', f'{st.max_rate:.6g}'),
                  ('violations', str(st.violations)),
                  ('last_violation_step', '' if st.last_violation_step is None
                   else str(st.last_violation_step)),
                  ('certificates_in_transient', str(st.tracked)),
                  ('envelope_broken', ','.join(st.flagged)))
        ds.values = [KeyValue(key=k, value=val) for k, val in values]
        arr.status = [ds] + ([self._alarm_status()] if self.alarm is not None else [])
        self._pub_diag.publish(arr)
        self.published[self._pub_diag.topic_name] += 1
        self._diag_sent = (st.level, len(st.flagged))

    def _on_ack(self, ack: SetpointAck) -> None:
        if self.alarm is not None:       # what is in force changed there: a tube from it
            self._tube_due = int(ack.applied_step)
        if ack.certificate_id.startswith(GAIN_CHANGE_PREFIX):
            gain = None
            if ack.accepted:
                gain = certificate_from_msg(ack.certificate).gain
            why = self.core.on_gain_ack(bool(ack.accepted), int(ack.applied_step), gain)
            if why:
                self.get_logger().warning(f'ignored a gain-change acknowledgement: {why}',
                                          throttle_duration_sec=5.0)
            elif ack.accepted:
                self.get_logger().info(f'following the controller gain K={list(gain)} from '
                                       f'step {ack.applied_step}')
            return
        if not ack.accepted:
            self.core.on_refused(ack.certificate_id, int(ack.applied_step))
            self.reservations.on_refused(ack.certificate_id)

    # -- the fleet's two-phase commit (inv_admission.reservation, docs/fleet.md) --------
    def _init_reservations(self, qos, *, serve: bool) -> None:
        """Serve ``reserve_setpoint`` (only with ``fleet_reservations``; PREPARE, COMMIT and
        ABORT must be signed by an authorized dispatcher, STATUS is open). A reservation expires at its
        deadline by itself: every call checks the deadline first (host clock), so a COMMIT
        after it is refused and the next PREPARE is free; nothing is applied without COMMIT
        meanwhile."""
        self.reservations = Reservations(self.core)
        if not serve:
            return
        self.create_service(ReserveSetpoint, topics.RESERVE_SETPOINT,
                            guarded(self, 'reservation', self._on_reserve,
                                    self._refuse_reserve), qos_profile=qos)
        # the simulator's lag behind real time (its /diagnostics): a switch mapped from a
        # host time is refused as too late when the lag exceeds the lead (reservation.py)
        from diagnostic_msgs.msg import DiagnosticArray
        self.create_subscription(DiagnosticArray, '/diagnostics',
                                 guarded(self, 'diagnostics', self._on_diagnostics), 100)

    def _on_diagnostics(self, msg) -> None:
        ns = self.get_namespace()
        for st in msg.status:
            if st.hardware_id != ns or not st.name.endswith('/sim: real time'):
                continue
            v = {kv.key: kv.value for kv in st.values}
            try:
                lag = max(float(v.get('lag_s', 0.0)), float(v.get('max_lag_s', 0.0)))
            except ValueError:
                continue
            self.reservations.report_sim_lag(lag, self._wall_s())

    @staticmethod
    def _wall_s() -> float:
        """Host clock (s since the epoch): switch times and deadlines are on it."""
        import time
        return time.time()

    def _refuse_reserve(self, reason: str, request, response):
        response.ok = False
        response.reason = reason
        return response

    def _on_reserve(self, request, response):
        op = int(request.op)
        signer = ''
        if op != STATUS:          # PREPARE/COMMIT/ABORT (and unknown ops) must be signed
            refusal = authorization.check_reservation(self.auth, request)
            response.auth_code = refusal.code if refusal is not None else ''
            if refusal is not None:
                response.ok = False
                response.reason = f'not authorized: {refusal}'
                self.get_logger().warning(f'refused a reservation: {response.reason}',
                                          throttle_duration_sec=1.0)
                self._publish_reservation(request, response, OPS.get(op, f'op {op}'))
                return response
            signer = str(request.key_id)
        r = self.reservations.handle(op, request.txn_id, request.p_ref,
                                     request.q_ref, request.mode, request.switch_time,
                                     request.deadline, int(request.switch_step),
                                     self._wall_s(), signer=signer, check_match=True,
                                     plan=bool(request.plan))
        response.ok = r.ok
        response.reason = r.reason
        response.state = r.state
        response.txn_id = r.txn_id
        response.switch_step = int(r.switch_step)
        response.run_id = int(r.run_id)
        response.previous_p, response.previous_q = (float(v) for v in r.previous)
        if r.certificate is not None:
            certificate_to_msg(r.certificate, response.certificate,
                               cert_id=r.certificate_id, start_step=int(r.switch_step))
        from inv_interfaces.msg import PlanSegment
        response.plan_status = r.plan_status
        response.segments = [PlanSegment(start_step=int(st), p_ref=float(v[0]),
                                         q_ref=float(v[1])) for st, v in r.segments]
        response.plan_duration_steps = int(r.duration_steps)
        if r.schedule:
            sp = Setpoint()
            sp.header.stamp = self.get_clock().now().to_msg()
            sp.start_step = int(r.switch_step)
            sp.run_id = int(r.run_id)
            sp.certificate = response.certificate
            sp.pairing_token = self.pairing_token
            if r.plan_status == 'planned':          # the reserved plan, signed as one
                sp.segments = list(response.segments)
            # signed like every setpoint (the controller applies nothing else), naming the
            # dispatcher-signed COMMIT (key id, nonce) it answers, for the audit
            try:
                authorization.sign_into(self.auth, sp, request,
                                    params=params_from_msg(sp.certificate.params))
            except (ValueError, TypeError, OSError) as exc:
                self.get_logger().error(f'could not sign the committed share: {exc}')
                response.ok = False
                response.reason = f'internal error: setpoint not signed: {exc}'
                self._publish_reservation(request, response, OPS[op], scheduled=False)
                return response
            self._publish_reservation(request, response, OPS[op], scheduled=True)
            self._pub_setpoint.publish(sp)
            self.published[self._pub_setpoint.topic_name] += 1
            self.get_logger().info(f'transaction {r.txn_id}: share [{r.certificate.x_ref[0]:g}, '
                                   f'{r.certificate.x_ref[1]:g}] scheduled for step '
                                   f'{r.switch_step}')
        else:
            self._publish_reservation(request, response, OPS.get(op, f'op {op}'))
        return response

    def _publish_reservation(self, request, response, op_name: str, *,
                             scheduled: bool = False) -> None:
        """Record a reservation op and its verdict in ``decisions`` (docs/security.md §4b)."""
        if op_name == 'status':
            return
        self.requests += 1
        d = Decision()
        d.header.stamp = self.get_clock().now().to_msg()
        d.request_seq = self.requests
        d.refused = not response.ok
        d.error = response.reason
        d.admitted = bool(response.ok and response.certificate.admitted
                          and op_name in ('prepare', 'commit'))
        d.scheduled = scheduled
        if d.admitted:
            d.certificate = response.certificate
            # a planned share: its plan, as a plan request's decision records it (the bag's
            # plan verification, inv_bringup.verify.verify_plans, reads these)
            d.plan_status = response.plan_status
            d.segments = list(response.segments)
            d.plan_duration_steps = int(response.plan_duration_steps)
        key_id = request.key_id if isinstance(request.key_id, str) else ''
        authorization.record_reservation(d, request, op_name, response.auth_code,
                                     self.auth.dispatcher(key_id) if key_id else '')
        d.envelope_broken = list(self.core.monitor.status.flagged)
        self._pub_decision.publish(d)
        self.published[self._pub_decision.topic_name] += 1

    def _refuse_request(self, reason: str, request, response):
        """Fallback after an internal error on a request: refused, with the reason."""
        response.refused = True
        response.error = reason
        response.admitted = False
        response.scheduled = False
        return response

    def _on_request(self, request, response):
        self.requests += 1
        refusal = authorization.check_request(self.auth, request)
        response.auth_code = refusal.code if refusal is not None else ''
        if refusal is not None:
            response.refused = True
            response.error = f'not authorized: {refusal}'
            response.admitted = False
            response.scheduled = False
            self.get_logger().warning(f'refused a request: {response.error}',
                                      throttle_duration_sec=1.0)
            self._publish_decision(request, response)
            return response
        alarm = self.alarm.status() if self.alarm is not None else None
        if alarm is not None and alarm.refuse and not request.dry_run:
            response.refused = True
            response.error = f'plant alarm: {alarm.message}'
            response.admitted = False
            response.scheduled = False
            self.get_logger().warning(f'refused a request: {response.error}',
                                      throttle_duration_sec=1.0)
            self._publish_decision(request, response)
            return response
        try:
            out = self.core.request(request.p_ref, request.q_ref, request.mode,
                                    request.dry_run, self._now_s(), plan=bool(request.plan))
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  never let a request take the node down
            # (BaseException: a solver's Rust panic is pyo3's PanicException)
            self.get_logger().error(f'request failed: {exc!r}')
            out = Outcome(refused=True, error=f'internal error: {type(exc).__name__}: {exc}')
        response.refused = out.refused
        response.error = out.error
        response.admitted = out.admitted
        response.scheduled = out.scheduled
        if out.certificate is not None:
            certificate_to_msg(out.certificate, response.certificate,
                               cert_id=out.certificate_id, start_step=out.start_step)
        response.has_suggestion = out.suggestion is not None
        if out.suggestion is not None:
            response.suggested_p, response.suggested_q = out.suggestion
        plan_to_response(out, response)
        self._publish_decision(request, response)
        if out.scheduled:
            sp = Setpoint()
            sp.header.stamp = self.get_clock().now().to_msg()
            sp.start_step = out.start_step
            sp.run_id = out.run_id
            sp.certificate = response.certificate
            sp.pairing_token = self.pairing_token
            if out.plan_status == 'planned':
                sp.segments = list(response.segments)
            if not self._sign(sp, request, response):
                return response
            self._pub_setpoint.publish(sp)
            self.published[self._pub_setpoint.topic_name] += 1
        return response

    def _sign(self, sp, request, response) -> bool:
        """Sign ``sp``; on failure the response says refused (nothing is published)."""
        try:
            authorization.sign_into(self.auth, sp, request,
                                params=params_from_msg(sp.certificate.params))
            return True
        except (ValueError, TypeError, OSError) as exc:
            self.get_logger().error(f'could not sign a setpoint, not published: {exc}')
            response.refused = True
            response.scheduled = False
            response.error = f'internal error: setpoint not signed: {exc}'
            self.core.on_refused(response.certificate.id)
            return False

    def destroy_node(self):
        auth = getattr(self, 'auth', None)
        if auth is not None:
            auth.close()
        return super().destroy_node()

    def _publish_decision(self, request, response) -> None:
        d = Decision()
        d.header.stamp = self.get_clock().now().to_msg()
        d.request_seq = self.requests
        d.p_ref_requested = float(request.p_ref)
        d.q_ref_requested = float(request.q_ref)
        d.mode_requested = request.mode
        d.dry_run = request.dry_run
        d.refused = response.refused
        d.error = response.error
        d.admitted = response.admitted
        d.scheduled = response.scheduled
        d.certificate = response.certificate
        d.has_suggestion = response.has_suggestion
        d.suggested_p = response.suggested_p
        d.suggested_q = response.suggested_q
        d.plan_requested = bool(request.plan)
        d.plan_status = response.plan_status
        d.segments = list(response.segments)
        d.plan_duration_steps = response.plan_duration_steps
        authorization.record_request(d, request, response.auth_code,
                                 self.auth.signer(request.key_id) if request.key_id else '')
        d.envelope_broken = list(self.core.monitor.status.flagged)
        self._pub_decision.publish(d)
        self.published[self._pub_decision.topic_name] += 1


def main(args=None) -> int:
    return run_node(AdmissionNode, args, specs=SPECS, name='admission')


if __name__ == '__main__':
    raise SystemExit(main())

"""Controller node: the law of inv_core on every measurement; certified setpoints only.

Topics (relative, in the suite's namespace, default ``/inverter``; see
:mod:`inv_ros.topics`): subscribes ``measurement`` and ``setpoint``;
publishes ``command`` (one per measurement) and ``setpoint_ack`` (the final
word on every setpoint and every gain change: accepted or refused, with the
controller's own re-verification).
"""

from __future__ import annotations

import math

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rcl_interfaces.msg import SetParametersResult

from inv_core import (MODEL_PARAM_SPECS, PLANT_PARAM_SPECS, ControlLaw, ParamSpec,
                      loop_model_from, plant_params_from)
from inv_ros import topics
from inv_ros.cdr import COMMAND, MEASUREMENT
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_ros.conversions import certificate_to_msg, refusal_fields
from inv_interfaces.msg import Command, Measurement, Setpoint, SetpointAck
from inv_control import AUTH_SPECS, Ack, AnchorWorker, Controller, GainAck
from inv_control.reverification import check_setpoint, make_auth, order_from_fields

SPECS = PLANT_PARAM_SPECS + MODEL_PARAM_SPECS + (
    ParamSpec('ts', DEFAULT_TS, 'control period', 's', 1e-6, 1.0, read_only=True),
    ParamSpec('gain', list(DEFAULT_GAIN), 'feedback gain K, row-major 2x2 '
              '(u = -K (x - x_ref) + feedforward); must stabilise the sampled loop; a change '
              'takes effect at its switch step (gain_lead_steps after the latest measurement) '
              'if the setpoint in force is certified under it from the state there', 'V^2/W'),
    ParamSpec('gain_lead_steps', 20, 'steps from the latest measurement to the switch step of '
              'a gain change', 'steps', 1, 1000000, read_only=True),
    ParamSpec('hold_ref', [0.0, 0.0], 'setpoint before any admitted one and after a simulator '
              'restart [P, Q]', 'W, var', read_only=True),
    ParamSpec('pairing_token', '', 'apply only setpoints carrying this token (the launcher '
              'gives the same one to the admission node); "" pairs only with ""',
              read_only=True),
    ParamSpec('grid.rate', math.inf, 'declared bound on |dV_G/dt|: re-verification assumes V_G '
              'within a band around this controller\'s own measurement at the switch (.inf: '
              'the whole box)', 'V/s', read_only=True),
    ParamSpec('grid.measurement_error', 0.0, 'error bound of one V_G measurement', 'V', 0.0,
              100.0, read_only=True),
    ParamSpec('noise.p', 0.0, 'per-step bound of the P measurement error', 'W', 0.0, 1e6,
              read_only=True),
    ParamSpec('noise.q', 0.0, 'per-step bound of the Q measurement error', 'var', 0.0, 1e6,
              read_only=True),
    ParamSpec('noise.vg', 0.0, 'per-step bound of the V_G measurement error', 'V', 0.0, 100.0,
              read_only=True),
    ParamSpec('plan.switch_tolerance', [0.01, 0.01], 'plans: half widths of the box around a '
              'predicted switch state that a proof computed ahead of time covers (plus '
              'noise.p/q); a measured state outside it takes the exact re-verification '
              '(docs/plans.md, execution in real time)', 'W, var', read_only=True),
    ParamSpec('plan.precompute', True, 'plans: prove the remaining plan ahead of time in a '
              'worker thread (false: every switch is re-verified exactly on the measurement '
              'path, several control periods for a long plan)', read_only=True),
    ParamSpec('plan.anchor_ahead_steps', 10, 'plans: after a switch proved on the exact path, '
              'the next proof ahead of time is for the first switch at least this many steps '
              'later', 'steps', 1, 100000, read_only=True),
    ParamSpec('plan.max_start_delay_steps', 1000, 'plans: when the proof ahead of time of a '
              'plan\'s start is not ready at its start step, wait (holding the reference in '
              'force) for one from a later predicted start, at most this many steps; then the '
              'exact re-verification; 0: never wait', 'steps', 0, 1000000, read_only=True),
    ParamSpec('allow_gain_parameter', False, 'let the gain parameter change at run time (a '
              'certified change at its switch step); false: gain is read-only at run time, '
              'since anyone on the DDS domain can set a parameter (docs/security.md §7)',
              read_only=True),
) + AUTH_SPECS

#: Orders more than this many steps ahead of the latest measurement are refused.
MAX_START_AHEAD = 10_000_000


class ControllerNode(Node):
    """Thin ROS wrapper around :class:`inv_control.controller.Controller`."""

    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('controller', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        values = declare(self, SPECS)
        params = plant_params_from(values)
        box, delay = loop_model_from(values, params)
        self.core = Controller(params, values['gain'], values['ts'], values['hold_ref'],
                               gain_lead_steps=values['gain_lead_steps'],
                               pairing_token=values['pairing_token'],
                               grid_rate=float(values['grid.rate']),
                               grid_measurement_error=float(values['grid.measurement_error']),
                               noise=(float(values['noise.p']), float(values['noise.q']),
                                      float(values['noise.vg'])),
                               switch_tolerance=tuple(values['plan.switch_tolerance']),
                               anchor_ahead_steps=int(values['plan.anchor_ahead_steps']),
                               max_start_delay_steps=int(values['plan.max_start_delay_steps']),
                               uncertainty=box, delay=delay)
        self._worker = None
        if bool(values['plan.precompute']):
            self._worker = AnchorWorker(self.core, self.get_logger())
            self.core.on_job = self._worker.wake
        self._reverting = False
        self.allow_gain_parameter = bool(values['allow_gain_parameter'])
        # only setpoints signed by the configured admission key (docs/security.md);
        # a missing key is the node's one-line start-up error
        self.auth = make_auth(values, namespace=self.get_namespace(),
                              pairing_token=str(values['pairing_token']))
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._pub_cmd = self.create_publisher(Command, topics.COMMAND, qos)
        # transient local: an operator CLI that subscribes just before its request still gets
        # the ack when DDS matching takes longer than the lead (a loaded host)
        self._pub_ack = self.create_publisher(SetpointAck, topics.SETPOINT_ACK, QoSProfile(
            depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.published = {self._pub_cmd.topic_name: 0, self._pub_ack.topic_name: 0}
        # the first serialisation of an ack (its type support, nested certificate types)
        # costs ~17 ms: pay it now, not in the step that starts the first plan
        serialize_message(SetpointAck())
        self._clock = self.get_clock()
        self.create_subscription(Measurement, topics.MEASUREMENT,
                                 guarded(self, 'measurement', self._on_measurement), qos,
                                 raw=True)
        self.create_subscription(Setpoint, topics.SETPOINT,
                                 guarded(self, 'setpoint', self._on_setpoint,
                                         self._refuse_setpoint),
                                 QoSProfile(depth=100))
        self.add_on_set_parameters_callback(guarded(
            self, 'parameter change', self._on_set_parameters,
            lambda reason, _changes: SetParametersResult(successful=False, reason=reason)))
        self.get_logger().info(f'controller K={self.core.gain.ravel().tolist()} '
                               f'ts={self.core.ts * 1e3:g} ms')

    def destroy_node(self):
        if self._worker is not None:
            self._worker.close()
        return super().destroy_node()

    # -- parameters -------------------------------------------------------------
    def _on_set_parameters(self, changes):
        for p in changes:
            if p.name == 'use_sim_time':     # a /clock from anyone would move the node clock
                return SetParametersResult(successful=False, reason='use_sim_time is read-only '
                                           'at run time (docs/security.md §7)')
            if p.name != 'gain':
                continue
            if self._reverting:           # our own revert after a refused switch
                continue
            if not self.allow_gain_parameter:
                return SetParametersResult(
                    successful=False, reason='gain is read-only at run time on this '
                    'controller (allow_gain_parameter is false: anyone on the DDS domain can '
                    'set parameters); restart it with the new gain')
            if p.type_ != Parameter.Type.DOUBLE_ARRAY:
                return SetParametersResult(successful=False,
                                           reason=f'gain must be 4 numbers, got {p.value!r}')
            try:
                ch = self.core.schedule_gain(list(p.value))
            except ValueError as exc:
                self.get_logger().warning(f'refused gain change to {list(p.value)}: {exc}')
                return SetParametersResult(successful=False, reason=str(exc))
            self.get_logger().info(f'gain change {ch.change_id} to K={list(ch.gain)} scheduled '
                                   f'for step {ch.switch_step}')
        return SetParametersResult(successful=True)

    def _revert_gain(self, previous) -> None:
        self._reverting = True
        try:
            self.set_parameters([Parameter('gain', value=[float(v) for v in previous])])
        finally:
            self._reverting = False

    # -- setpoints ------------------------------------------------------------------
    def _on_setpoint(self, msg: Setpoint) -> None:
        fields, refusal = check_setpoint(self.auth, msg)
        if refusal is not None:
            self._refuse_setpoint(f'not authorized: {refusal}', msg, auth_code=refusal.code)
            return
        # the verified values, not the message
        order = order_from_fields(fields)
        last = self.core.last
        if last is not None and order.start_step > last[0] + MAX_START_AHEAD:
            ack = Ack(order, False, order.start_step, f'start_step {order.start_step} is more '
                      f'than {MAX_START_AHEAD} steps ahead of the latest measurement '
                      f'(step {last[0]})', None)
        else:
            ack = self.core.offer(order)
        if ack is not None:
            self._publish_ack(ack, msg.run_id)

    def _refuse_setpoint(self, reason: str, msg, auth_code: str = '') -> None:
        """A refusal ack with the reason (after an internal error, or not authorized)."""
        out = SetpointAck()
        out.header.stamp = self.get_clock().now().to_msg()
        refusal_fields(out, msg, reason, auth_code)
        if auth_code:
            self.get_logger().warning(f'refused setpoint ({out.certificate_id!r}): {reason}',
                                      throttle_duration_sec=1.0)
        self._pub_ack.publish(out)
        self.published[self._pub_ack.topic_name] += 1

    def _publish_ack(self, ack, run_id: int) -> None:
        msg = SetpointAck()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.accepted = bool(ack.accepted)
        msg.applied_step = max(0, int(ack.applied_step))
        msg.run_id = int(run_id) & 0xFFFFFFFF
        msg.reason = ack.reason
        if isinstance(ack, GainAck):
            ch = ack.change
            msg.certificate_id = ch.change_id
            msg.p_ref, msg.q_ref = (float(v) for v in self.core.active[:2])
            cid = ch.change_id
        else:
            o = ack.order
            msg.certificate_id = o.certificate_id
            msg.p_ref, msg.q_ref = float(o.p_ref), float(o.q_ref)
            cid = o.certificate_id
            msg.plan_phase = ack.phase
            msg.plan_segment = int(ack.segment) & 0xFFFFFFFF
        if ack.certificate is not None:
            certificate_to_msg(ack.certificate, msg.certificate,
                               cert_id=cid + '/verified', start_step=msg.applied_step)
        self._pub_ack.publish(msg)
        self.published[self._pub_ack.topic_name] += 1
        log = self.get_logger()
        if isinstance(ack, GainAck):
            if ack.accepted:
                log.info(f'gain change {cid}: K={list(ack.change.gain)} in force from step '
                         f'{ack.applied_step} {ack.reason}')
            else:
                log.warning(f'gain change {cid} to K={list(ack.change.gain)} refused at step '
                            f'{ack.applied_step}: {ack.reason}')
                self._revert_gain(ack.change.previous)
        elif ack.accepted:
            log.info(f'applied setpoint [{msg.p_ref:g}, {msg.q_ref:g}] ({cid}) at step '
                     f'{ack.applied_step} {ack.reason}')
        else:
            log.warning(f'refused setpoint [{msg.p_ref:g}, {msg.q_ref:g}] '
                        f'({cid or "no certificate"}): {ack.reason}')

    # -- the loop ---------------------------------------------------------------------
    def _on_measurement(self, data: bytes) -> None:
        # Per-step path on CDR bytes (inv_ros.cdr): rclpy's own (de)serialisation
        # would cost more than the whole control step.
        try:
            _stamp, _frame, v, _ = MEASUREMENT.decode(data)
        except ValueError as exc:
            self.get_logger().error(f'ignored a measurement: {exc}', throttle_duration_sec=1.0)
            return
        step, run_id, _ts, p, q, vg, v_alpha, v_beta, _theta = v
        why = self.core.implausible(step, run_id, p, q, vg)
        if why is None and not (math.isfinite(v_alpha) and math.isfinite(v_beta)):
            why = 'grid voltage vector not finite'
        if why is not None:
            self.get_logger().error(f'ignored a measurement (no command): {why}',
                                    throttle_duration_sec=1.0)
            return
        u_p, u_q, acks = self.core.on_measurement(step, run_id, p, q, vg)
        p_ref, q_ref, cid = self.core.active
        u_alpha, u_beta = ControlLaw.physical(u_p, u_q, v_alpha, v_beta)
        self._pub_cmd.publish(COMMAND.encode(
            self._clock.now().nanoseconds, b'inverter',
            (step, run_id, u_p, u_q, u_alpha, u_beta, math.hypot(u_p, u_q) / vg, p_ref, q_ref),
            cid))
        self.published[self._pub_cmd.topic_name] += 1
        # the acks after the command: encoding a plan's certificate (one hold per segment)
        # takes longer than the rest of the step, and the command is due within the period
        for ack in acks:
            self._publish_ack(ack, run_id)


def main(args=None) -> int:
    return run_node(ControllerNode, args, specs=SPECS, name='controller')


if __name__ == '__main__':
    raise SystemExit(main())

"""Controller node: the law of inv_core on every measurement; certified setpoints only.

Topics (namespace ``/inverter``): subscribes ``measurement`` and ``setpoint``;
publishes ``command`` (one per measurement) and ``setpoint_ack`` (accepted or
refused, with the controller's own re-verification).
"""

from __future__ import annotations

import math

import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import SetParametersResult

from inv_core import PLANT_PARAM_SPECS, ControlLaw, ParamSpec, plant_params_from
from inv_ros.cdr import COMMAND, MEASUREMENT
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_ros.conversions import certificate_to_msg, params_from_msg
from inv_interfaces.msg import Command, Measurement, Setpoint, SetpointAck

from inv_controller.controller import Controller, SetpointOrder, check_gain

SPECS = PLANT_PARAM_SPECS + (
    ParamSpec('ts', DEFAULT_TS, 'control period', 's', 1e-6, 1.0, read_only=True),
    ParamSpec('gain', list(DEFAULT_GAIN), 'feedback gain K, row-major 2x2 '
              '(u = -K (x - x_ref) + feedforward); must stabilise the sampled loop', 'V^2/W'),
    ParamSpec('hold_ref', [0.0, 0.0], 'setpoint before any admitted one and after a simulator '
              'restart [P, Q]', 'W, var', read_only=True),
)


def order_from_msg(msg: Setpoint) -> SetpointOrder:
    c = msg.certificate
    try:
        params = params_from_msg(c.params)
    except ValueError:
        params = None
    x_ref = tuple(c.x_ref)
    return SetpointOrder(p_ref=x_ref[0], q_ref=x_ref[1], start_step=msg.start_step,
                         run_id=msg.run_id, certificate_id=c.id, admitted=c.admitted,
                         gain=tuple(c.gain), ts=c.ts, params=params)


class ControllerNode(Node):
    """Thin ROS wrapper around :class:`inv_controller.controller.Controller`."""

    def __init__(self, *, context=None, namespace: str = '/inverter',
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('controller', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        values = declare(self, SPECS)
        params = plant_params_from(values)
        self.core = Controller(params, values['gain'], values['ts'], values['hold_ref'])
        self._last_x = None
        self.published = {'/inverter/command': 0, '/inverter/setpoint_ack': 0}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self._pub_cmd = self.create_publisher(Command, 'command', qos)
        self._pub_ack = self.create_publisher(SetpointAck, 'setpoint_ack', QoSProfile(depth=100))
        self._clock = self.get_clock()
        self.create_subscription(Measurement, 'measurement', self._on_measurement, qos, raw=True)
        self.create_subscription(Setpoint, 'setpoint', self._on_setpoint, QoSProfile(depth=100))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f'controller K={self.core.gain.ravel().tolist()} '
                               f'ts={self.core.ts * 1e3:g} ms')

    def _on_set_parameters(self, changes):
        for p in changes:
            if p.name == 'gain':
                try:
                    self.core.set_gain(list(p.value), self._last_x)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_setpoint(self, msg: Setpoint) -> None:
        try:
            order = order_from_msg(msg)
            ack = self.core.offer(order)
        except (ValueError, TypeError) as exc:
            self.get_logger().error(f'refused a malformed setpoint: {exc}')
            return
        if ack is not None:
            self._publish_ack(ack, msg.run_id)

    def _publish_ack(self, ack, run_id: int) -> None:
        o = ack.order
        msg = SetpointAck()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.certificate_id = o.certificate_id
        msg.accepted = ack.accepted
        msg.applied_step = int(ack.applied_step)
        msg.run_id = int(run_id)
        msg.p_ref = float(o.p_ref)
        msg.q_ref = float(o.q_ref)
        msg.reason = ack.reason
        if ack.certificate is not None:
            certificate_to_msg(ack.certificate, msg.certificate,
                               cert_id=o.certificate_id + '/verified', start_step=ack.applied_step)
        self._pub_ack.publish(msg)
        self.published['/inverter/setpoint_ack'] += 1
        if ack.accepted:
            self.get_logger().info(f'applied setpoint [{o.p_ref:g}, {o.q_ref:g}] '
                                   f'({o.certificate_id}) at step {ack.applied_step} {ack.reason}')
        else:
            self.get_logger().warning(f'refused setpoint [{o.p_ref:g}, {o.q_ref:g}] '
                                      f'({o.certificate_id or "no certificate"}): {ack.reason}')

    def _on_measurement(self, data: bytes) -> None:
        # Per-step path on CDR bytes (inv_ros.cdr): rclpy's own (de)serialisation
        # would cost more than the whole control step.
        try:
            _stamp, _frame, v, _ = MEASUREMENT.decode(data)
        except ValueError as exc:
            self.get_logger().error(f'ignored a measurement: {exc}', throttle_duration_sec=1.0)
            return
        step, run_id, _ts, p, q, vg, v_alpha, v_beta, _theta = v
        if not (math.isfinite(p) and math.isfinite(q) and math.isfinite(vg) and vg > 0):
            self.get_logger().error(f'ignored a non-finite measurement at step {step}',
                                    throttle_duration_sec=1.0)
            return
        self._last_x = (p, q)
        u_p, u_q, acks = self.core.on_measurement(step, run_id, p, q, vg)
        for ack in acks:
            self._publish_ack(ack, run_id)
        p_ref, q_ref, cid = self.core.active
        u_alpha, u_beta = ControlLaw.physical(u_p, u_q, v_alpha, v_beta)
        self._pub_cmd.publish(COMMAND.encode(
            self._clock.now().nanoseconds, b'inverter',
            (step, run_id, u_p, u_q, u_alpha, u_beta, math.hypot(u_p, u_q) / vg, p_ref, q_ref),
            cid))
        self.published['/inverter/command'] += 1


def main(args=None) -> int:
    return run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

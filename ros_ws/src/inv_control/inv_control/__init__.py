"""inv_control: the controller's logic, ROS-free, for every node that drives a plant.

Owns what happens between a certified, signed setpoint and the command a plant gets: the
value types (``orders``, a leaf), the model in force a setpoint is checked against
(``loop_model``), the re-verification of the setpoint (``reverification``: the last check
before the plant), proofs of a plan computed ahead of time (``anchors``), the execution of
certified plans by a :class:`PlanRunner` that holds the reference in force (``plan_runner``),
the controller core with its gain changes at switch steps (``controller``, owner of the
model and the runner) and the thread that computes the proofs ahead of time
(``anchor_worker``). It may import ``inv_core``, ``inv_certificate``, ``inv_auth``, numpy
and scipy; never rclpy, message types or another package of the suite. Used by the
controller node (``inv_controller``) and any node that writes setpoints to a device.

Re-verifying a setpoint (what a node that writes to a device calls)
-------------------------------------------------------------------
::

    from inv_control import (AUTH_SPECS, LoopModel, MeasuredState, Reverifier, make_auth)

    model = LoopModel.build(params, gain, ts, grid_rate=rate,
                            grid_measurement_error=err, noise=(n_p, n_q, n_vg))
    rv = Reverifier(model, pairing_token=token,
                    auth=make_auth(values, namespace='/inverter', pairing_token=token))
    v = rv.check_message(msg, MeasuredState(step, p_meas, q_meas, vg_meas))
    if v.ok:
        write(v.order.p_ref, v.order.q_ref)       # v.certificate: the proof from the state
    else:
        refuse(v.reason, v.code)                  # one line; code: the signature stage's

* ``values``: the node's declared :data:`AUTH_SPECS` parameters (key directory, admission
  public key, maximum lateness, sequence state file).
* ``model`` (:class:`LoopModel`) is the model in force: :class:`~inv_core.PlantParams`, the
  gain K, the period ts, the certificate mode that proves the loop (``'sampled'``) and the
  declared assumptions of the re-verification (grid envelope: ``grid_rate`` V/s and V_G
  measurement error V; per-step sensor-noise bounds). ``LoopModel.build`` raises
  ValueError with the reason (TypeError for params of another type).
* :meth:`Reverifier.check` (an order already built from verified fields,
  :func:`order_from_fields`) and :meth:`Reverifier.check_message` (a Setpoint message)
  return a :class:`Verdict` ``(ok, reason, order, certificate, phase, code, path)``; every
  order, however malformed, gets a Verdict; TypeError only for arguments of another type.

The same functions are the controller's: :func:`check_setpoint` on receipt (the node),
:func:`admissible` when the order is offered and :func:`reverify` at its start step
(:class:`Controller`), so the two cannot drift apart. A node writing to a device that applies
a write within a window (a SunSpec driver) re-proves over it: :func:`reverify_window`.
"""

from inv_control.anchor_worker import AnchorWorker
from inv_control.controller import Controller
from inv_control.loop_model import LoopModel
from inv_control.orders import Ack, GainAck, GainChange, SetpointOrder, malformed
from inv_control.plan_runner import PlanRunner, RunningPlan
from inv_control.reverification import (AUTH_SPECS, MeasuredState, Reverifier, Verdict,
                                        admissible, check_setpoint, make_auth,
                                        order_from_fields, reverify, reverify_window,
                                        verify_plan)

__all__ = ['AUTH_SPECS', 'Ack', 'AnchorWorker', 'Controller', 'GainAck', 'GainChange',
           'LoopModel', 'MeasuredState', 'PlanRunner', 'Reverifier', 'RunningPlan',
           'SetpointOrder', 'Verdict', 'admissible', 'check_setpoint', 'make_auth', 'malformed',
           'order_from_fields', 'reverify', 'reverify_window', 'verify_plan']

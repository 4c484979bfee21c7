"""ADAPTER (temporary): the controller's own re-verification, called from the driver.

The suite's re-verification of a signed, certified setpoint lives today in the controller
node's package (``inv_controller.setpoint_verification`` for the signature,
``inv_controller.controller.Controller._verify`` for the certificate). It is being moved into
a ROS-free package (``inv_control``, DESIGN §8) that this driver and the controller will both
use. Until it lands, this one module imports it from ``inv_controller`` (the only import of a
node package by another, listed as such in tests/unit/test_architecture.py) so that the driver
re-verifies exactly as the controller does, not by a copy. Replace the imports below by
``inv_control``'s and delete the exception in the architecture test.
"""

from __future__ import annotations

import dataclasses
import math

from inv_controller import setpoint_verification as _sv
from inv_controller.controller import Controller as _Controller
from inv_controller.controller import malformed as _malformed

__all__ = ['AUTH_SPECS', 'make_auth', 'check_setpoint', 'order_from_fields', 'Reverifier']

AUTH_SPECS = _sv.AUTH_SPECS
make_auth = _sv.make_auth
check_setpoint = _sv.check_setpoint
order_from_fields = _sv.order_from_fields


class Reverifier:
    """Re-verifies an order from a measured state, as the controller does at a switch.

    ``noise`` (P W, Q var, V_G V): bounds of the measurement error (the registers'
    quantisation at least); ``run_id`` the driver's session.
    """

    def __init__(self, params, gain, ts: float, *, pairing_token: str, noise=(0.0, 0.0, 0.0),
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0) -> None:
        self._c = _Controller(params, gain, ts, pairing_token=pairing_token, noise=noise,
                              grid_rate=grid_rate, grid_measurement_error=grid_measurement_error,
                              max_start_delay_steps=0)

    def verify(self, order, *, run_id: int, step: int, x, vg: float, x_ref=None):
        """``(admitted, reason, certificate)``; ``x_ref`` replaces the order's reference (the
        quantised value the device will run)."""
        why = _malformed(order)
        if why is not None:
            return False, why, None
        if x_ref is not None:
            order = dataclasses.replace(order, p_ref=float(x_ref[0]), q_ref=float(x_ref[1]))
        self._c.run_id = int(run_id)
        ack = self._c._verify(order, int(step), (float(x[0]), float(x[1])), float(vg))
        return bool(ack.accepted), ack.reason, ack.certificate

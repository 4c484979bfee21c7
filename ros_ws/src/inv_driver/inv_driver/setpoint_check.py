"""The driver's last check before the device: the suite's one re-verification (inv_control).

The signature stage (:func:`check_setpoint`, :data:`AUTH_SPECS`, :func:`make_auth`,
:func:`order_from_fields`) and the re-certification from the measured state
(:func:`inv_control.reverification.reverify` under a :class:`~inv_control.loop_model.LoopModel`)
are the controller's own, not a copy. What this module adds is the device's side: the
reference that is re-verified is the *quantised* one the device will run (``x_ref``), and
the measurement error includes the registers' quantisation (``noise``).
"""

from __future__ import annotations

import dataclasses
import math

from inv_control import LoopModel, malformed, reverify
from inv_control.reverification import AUTH_SPECS, check_setpoint, make_auth, order_from_fields

__all__ = ['AUTH_SPECS', 'make_auth', 'check_setpoint', 'order_from_fields', 'Reverifier']


class Reverifier:
    """Re-verifies an order from a measured state, as the controller does at a switch.

    ``noise`` (P W, Q var, V_G V): bounds of the measurement error (the registers'
    quantisation at least). Raises ValueError (or TypeError) for a model
    :meth:`LoopModel.build` refuses.
    """

    def __init__(self, params, gain, ts: float, *, pairing_token: str, noise=(0.0, 0.0, 0.0),
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0) -> None:
        self.model = LoopModel.build(params, gain, ts, grid_rate=grid_rate,
                                     grid_measurement_error=grid_measurement_error,
                                     noise=tuple(noise))
        self.pairing_token = pairing_token

    def verify(self, order, *, run_id: int, step: int, x, vg: float, x_ref=None):
        """``(admitted, reason, certificate)``; ``x_ref`` replaces the order's reference (the
        quantised value the device will run)."""
        why = malformed(order)
        if why is not None:
            return False, why, None
        if x_ref is not None:
            order = dataclasses.replace(order, p_ref=float(x_ref[0]), q_ref=float(x_ref[1]))
        v = reverify(self.model, order, step=int(step), x=(float(x[0]), float(x[1])),
                     vg=float(vg), run_id=int(run_id))
        return bool(v.ok), v.reason, v.certificate

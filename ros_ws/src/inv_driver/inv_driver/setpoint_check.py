"""The driver's last check before the device: the suite's one re-verification (inv_control).

The signature stage (:func:`check_setpoint`, :data:`AUTH_SPECS`, :func:`make_auth`,
:func:`order_from_fields`) and the re-certification from the measured state are the
controller's own (:mod:`inv_control.reverification`), not a copy. What this module adds is
the device's side: the switch step is not known exactly but lies in the measured write
window, so the setpoint is re-proved over that window
(:func:`inv_control.reverification.reverify_window`: from the box of every state the device
can be in at a switch in the window, :mod:`inv_certificate.window`), the reference re-verified
is the *quantised* one the device will run (``x_ref``), and the measured state is known
within the registers' quantisation (``quantisation``: half a register step of W and Var).
Under a computation delay the state does not determine the loop: the command in force at the
polled step does too (:class:`inv_certificate.window.CommandInForce`, from the device's
snapshot, :func:`inv_sunspec.der.read_snapshot`), and V_G must obey a grid envelope with a
finite rate (the device file's ``grid``); a delay without a snapshot is refused with the
reason.
"""

from __future__ import annotations

import dataclasses
import math

from inv_certificate import GridEnvelope, PlantUncertainty
from inv_certificate.window import CommandInForce, model_refusal
from inv_control import LoopModel, malformed
from inv_control.reverification import (AUTH_SPECS, check_setpoint, make_auth, order_from_fields,
                                        reverify_window)

__all__ = ['AUTH_SPECS', 'make_auth', 'check_setpoint', 'order_from_fields', 'Reverifier']


class Reverifier:
    """Re-verifies an order over a device's write window, from a polled state.

    ``quantisation`` (P W, Q var): half widths of the measurement error of the polled state
    (the registers' quantisation at least). ``uncertainty``, ``delay``: the device file's
    plant model; ``grid_rate`` (V/s), ``grid_measurement_error`` (V): its V_G envelope;
    ``snapshot``: the device exposes the command in force with its state (needed under a
    delay). A model the window certificate does not prove makes :attr:`refusal` the reason
    every order is refused with (None: none).
    """

    def __init__(self, params, gain, ts: float, *, pairing_token: str,
                 quantisation=(0.0, 0.0), uncertainty=None, delay: int = 0,
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0,
                 snapshot: bool = False) -> None:
        unc = None if uncertainty is None else PlantUncertainty(*uncertainty)
        probe = None if math.isinf(grid_rate) else GridEnvelope(
            0.5 * (params.vg_min + params.vg_max), grid_rate, 0, grid_measurement_error)
        self.refusal = model_refusal(params, gain, ts=ts, uncertainty=unc, delay=delay,
                                     envelope=probe)
        if delay and not snapshot and not self.refusal:
            self.refusal = ('under a delay the state at the switch does not determine the '
                            'loop, the command in flight does too, and SunSpec does not '
                            'expose it: the device file declares no snapshot of it '
                            '(snapshot: model_64900, docs/device.md)')
        try:
            self.model = LoopModel.build(params, gain, ts, grid_rate=grid_rate,
                                         grid_measurement_error=grid_measurement_error,
                                         uncertainty=uncertainty, delay=delay)
        except ValueError as exc:
            self.refusal = self.refusal or str(exc)
            self.model = LoopModel.build(params, gain, ts, grid_rate=grid_rate,
                                         grid_measurement_error=grid_measurement_error)
        self.quantisation = (float(quantisation[0]), float(quantisation[1]))
        self.pairing_token = pairing_token

    def verify(self, order, *, run_id: int, step: int, x, vg: float, reference, window: int,
               x_ref=None, quantisation=None, command=None):
        """``(admitted, reason, certificate)`` of ``order`` written now: a switch within
        ``window`` periods after the polled state ``x`` (at session step ``step``), the
        device holding ``reference`` until then (None under a delay: the command's own).
        ``x_ref`` replaces the order's reference (the quantised value the device will
        run); ``quantisation`` replaces the registers' (a wider box); ``command``: the
        snapshot's command in force ``(x, reference)``, known within the quantisation."""
        why = malformed(order)
        if why is not None:
            return False, why, None
        if self.refusal:
            return False, self.refusal, None
        if x_ref is not None:
            order = dataclasses.replace(order, p_ref=float(x_ref[0]), q_ref=float(x_ref[1]))
        q = quantisation or self.quantisation
        held = None if command is None else CommandInForce(
            (float(command[0][0]), float(command[0][1])),
            (float(command[1][0]), float(command[1][1])), q)
        v = reverify_window(self.model, order, step=int(step), x=(float(x[0]), float(x[1])),
                            reference=None if reference is None else
                            (float(reference[0]), float(reference[1])),
                            window=int(window), vg=float(vg), run_id=int(run_id),
                            quantisation=q, command=held)
        return bool(v.ok), v.reason, v.certificate

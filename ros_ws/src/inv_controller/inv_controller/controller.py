"""Controller core (ROS-free): the law of inv_core, setpoint switching, re-verification.

Switching rule (shared with the admission node, see docs/nodes.md): an
admitted setpoint carries ``start_step``; the controller applies it to the
first measurement whose step is >= ``start_step`` (normally exactly
``start_step``). Before applying it, the controller re-verifies the
certificate itself from its own measured state at that step (mode
``sampled``, ~100 us): the certificate must claim admission for this
controller's gain, period and plant parameters, and the re-certification of
its setpoint (x_ref) from the actual state must admit. Anything
else is refused with a reason and the setpoint in force stays.

A new simulator run (``run_id`` changed) drops every pending setpoint and
falls back to the hold setpoint (default: the origin, where the plant restarts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import ControlLaw, PlantParams, as_gain, check_gain

__all__ = ['SetpointOrder', 'Ack', 'Controller', 'check_gain', 'malformed']


@dataclass(frozen=True)
class SetpointOrder:
    """An admitted setpoint as the controller receives it (``p_ref``, ``q_ref``: the
    certificate's x_ref, W and var; the Setpoint message carries it once)."""

    p_ref: float
    q_ref: float
    start_step: int
    run_id: int
    certificate_id: str
    admitted: bool            # what the certificate claims
    gain: tuple               # K the certificate was computed with (row-major, 4)
    ts: float
    params: PlantParams | None


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def malformed(order: SetpointOrder) -> str | None:
    """None if the order is well-formed (sizes, finite numbers), else why not.

    A setpoint may come from anyone on the topic: a malformed one must be refused
    with a reason, never raise inside the measurement callback.
    """
    if not (_finite(order.p_ref) and _finite(order.q_ref)):
        return f'setpoint is not finite: [{order.p_ref!r}, {order.q_ref!r}]'
    gain = tuple(order.gain)
    if len(gain) != 4:
        return (f'certificate gain has {len(gain)} entries, expected 4 (K 2x2 row-major)')
    if not all(_finite(v) for v in gain):
        return f'certificate gain is not finite: {list(gain)!r}'
    if not (_finite(order.ts) and order.ts > 0):
        return f'certificate period ts must be a positive number of seconds, got {order.ts!r}'
    if isinstance(order.start_step, bool) or not isinstance(order.start_step, int) \
            or order.start_step < 0:
        return f'start_step must be an integer >= 0, got {order.start_step!r}'
    return None


@dataclass(frozen=True)
class Ack:
    """The controller's verdict on an order."""

    order: SetpointOrder
    accepted: bool
    applied_step: int
    reason: str
    certificate: object | None     # the controller's re-verification (Certificate) or None


class Controller:
    """The static state-feedback law with certified setpoint switching.

    Parameters
    ----------
    params : PlantParams
    gain : array_like (2, 2)
    ts : float
        Control period, s.
    hold_ref : (float, float)
        Setpoint in force before any admitted one and after a simulator restart.
    """

    def __init__(self, params: PlantParams, gain, ts: float, hold_ref=(0.0, 0.0)) -> None:
        reason = check_gain(params, gain, ts)
        if reason:
            raise ValueError(reason)
        self.params = params
        self.ts = float(ts)
        self.gain = as_gain(gain)
        self.law = ControlLaw(params, self.gain)
        self.hold_ref = (float(hold_ref[0]), float(hold_ref[1]))
        self.active = (self.hold_ref[0], self.hold_ref[1], '')
        self.pending: list[SetpointOrder] = []
        self.run_id: int | None = None

    def set_gain(self, gain, x_now=None) -> None:
        """Change K (ValueError with the reason if it does not stabilise, or if the
        setpoint in force is not certified from ``x_now`` under the new gain)."""
        reason = check_gain(self.params, gain, self.ts)
        if reason:
            raise ValueError(reason)
        if x_now is not None:
            from inv_certificate.certificate import certify
            cert = certify(self.params, self.active[:2], x_now, gain, ts=self.ts, mode='sampled')
            if not cert.admitted:
                raise ValueError('the setpoint in force is not certified from the current state '
                                 f'under the new gain: {cert.reason}')
        self.gain = as_gain(gain)
        self.law = ControlLaw(self.params, self.gain)

    def offer(self, order: SetpointOrder) -> Ack | None:
        """Queue an order; returns an immediate refusal Ack if it can never apply."""
        why = malformed(order)
        if why:
            return Ack(order, False, order.start_step, why, None)
        if self.run_id is not None and order.run_id != self.run_id:
            return Ack(order, False, order.start_step,
                       f'certificate is for simulator run {order.run_id}, the running one is '
                       f'{self.run_id}', None)
        self.pending = [o for o in self.pending if o.start_step < order.start_step]
        self.pending.append(order)
        return None

    def _verify(self, order: SetpointOrder, step: int, x) -> Ack:
        from inv_certificate.certificate import CertificateError, certify

        def refuse(why: str) -> Ack:
            return Ack(order, False, step, why, None)
        if not order.certificate_id:
            return refuse('setpoint has no certificate id (only the admission node may set it)')
        if not order.admitted:
            return refuse('its certificate does not admit the setpoint')
        if order.run_id != self.run_id:
            return refuse(f'certificate is for simulator run {order.run_id}, not {self.run_id}')
        if not np.allclose(np.asarray(order.gain, float).reshape(2, 2), self.gain,
                           rtol=1e-12, atol=1e-12):
            return refuse(f'certificate was computed for gain {list(order.gain)}, the controller '
                          f'runs {self.gain.ravel().tolist()}')
        if not math.isclose(order.ts, self.ts, rel_tol=1e-12):
            return refuse(f'certificate period {order.ts} s differs from the controller\'s {self.ts} s')
        if order.params != self.params:
            return refuse('certificate was computed for other plant parameters')
        try:
            cert = certify(self.params, (order.p_ref, order.q_ref), x, self.gain,
                           ts=self.ts, mode='sampled')
        except CertificateError as exc:
            return refuse(f're-verification failed: {exc}')
        if not cert.admitted:
            return Ack(order, False, step, 'does not hold from the controller\'s state at step '
                       f'{step}: {cert.reason}', cert)
        late = '' if step == order.start_step else \
            f' (late: planned for step {order.start_step}, re-verified from step {step})'
        return Ack(order, True, step, late.strip(), cert)

    def on_measurement(self, step: int, run_id: int, p: float, q: float, vg: float):
        """Command for this measurement: returns ``(u_p, u_q, acks)``."""
        acks = []
        if run_id != self.run_id:
            if self.run_id is not None:
                for o in self.pending:
                    acks.append(Ack(o, False, step, f'simulator restarted (run {run_id})', None))
                self.pending = []
                self.active = (self.hold_ref[0], self.hold_ref[1], '')
            self.run_id = run_id
        while self.pending and self.pending[0].start_step <= step:
            order = self.pending.pop(0)
            try:
                ack = self._verify(order, step, (p, q))
            except (ValueError, TypeError, IndexError) as exc:   # never take the loop down
                ack = Ack(order, False, step, f'malformed setpoint: {exc}', None)
            if ack.accepted:
                self.active = (order.p_ref, order.q_ref, order.certificate_id)
            acks.append(ack)
        u_p, u_q = self.law(p, q, self.active[0], self.active[1], vg * vg)
        return u_p, u_q, acks

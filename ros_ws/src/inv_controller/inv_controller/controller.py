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

from inv_core import ControlLaw, PlantParams, as_gain, check_gain, closed_loop_matrix

__all__ = ['SetpointOrder', 'Ack', 'GainChange', 'GainAck', 'Controller', 'check_gain',
           'malformed']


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
    pairing_token: str = ''   # the admission node's token (must equal the controller's)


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


@dataclass(frozen=True)
class GainChange:
    """A scheduled change of K: in force for the commands from ``switch_step`` on.

    ``gain`` row-major (4,), V^2/W; ``previous`` the gain it replaces.
    """

    change_id: str
    gain: tuple
    previous: tuple
    switch_step: int
    run_id: int | None


@dataclass(frozen=True)
class GainAck:
    """The controller's verdict on a gain change at its switch step.

    ``certificate`` is the certification of the setpoint in force from the
    measured state at ``applied_step`` under the new gain (None if none ran).
    """

    change: GainChange
    accepted: bool
    applied_step: int
    reason: str
    certificate: object | None


def _flat(gain) -> tuple:
    return tuple(float(v) for v in as_gain(gain).ravel())


class Controller:
    """The static state-feedback law with certified setpoint and gain switching.

    Parameters
    ----------
    params : PlantParams
    gain : array_like (2, 2)
    ts : float
        Control period, s.
    hold_ref : (float, float)
        Setpoint in force before any admitted one and after a simulator restart.
    gain_lead_steps : int
        A gain change requested after measurement k takes effect at the first
        measurement with step >= k + gain_lead_steps (its switch step).
    pairing_token : str
        Only setpoints carrying this token are applied (see docs/nodes.md).
    grid_rate, grid_measurement_error : float
        The declared grid envelope (V/s, V; inf: the box): re-verification assumes V_G
        within ``grid_measurement_error + noise[2]`` of this controller's own V_G
        measurement at the switch, widening at ``grid_rate``.
    noise : (float, float, float)
        Per-step bounds of the measurement errors (P W, Q var, V_G V): re-verification
        then starts from the box ``+-(noise[0], noise[1])`` around the measured state.
    """

    def __init__(self, params: PlantParams, gain, ts: float, hold_ref=(0.0, 0.0), *,
                 gain_lead_steps: int = 20, pairing_token: str = '',
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0,
                 noise=(0.0, 0.0, 0.0)) -> None:
        from inv_certificate.certificate import CertificateError
        from inv_certificate.envelope import GridEnvelope, SensorNoise
        try:
            self.noise = SensorNoise(*tuple(noise))
            GridEnvelope(110.0, grid_rate, 0, grid_measurement_error)
        except (CertificateError, TypeError) as exc:
            raise ValueError(f'grid envelope / noise: {exc}') from None
        self.grid_rate = float(grid_rate)
        self.grid_error = float(grid_measurement_error)
        reason = check_gain(params, gain, ts)
        if reason:
            raise ValueError(reason)
        if isinstance(gain_lead_steps, bool) or not isinstance(gain_lead_steps, int) \
                or gain_lead_steps < 1:
            raise ValueError(f'gain_lead_steps must be an integer >= 1, got {gain_lead_steps!r}')
        self.params = params
        self.ts = float(ts)
        self.gain = as_gain(gain)
        self.law = ControlLaw(params, self.gain)
        self.hold_ref = (float(hold_ref[0]), float(hold_ref[1]))
        self.active = (self.hold_ref[0], self.hold_ref[1], '')
        self.pending: list[SetpointOrder] = []
        self.run_id: int | None = None
        self.gain_lead_steps = int(gain_lead_steps)
        self.pairing_token = str(pairing_token)
        self.pending_gain: GainChange | None = None
        self.last: tuple | None = None          # (step, (p, q)) of the latest measurement
        self._gain_seq = 0

    # -- gain changes -------------------------------------------------------------
    def schedule_gain(self, gain) -> GainChange:
        """Schedule a change of K at a switch step; ValueError with the reason if refused.

        Rule (docs/nodes.md, "gain changes"): the change takes effect at the first
        measurement with step >= ``k + gain_lead_steps`` (k: the latest measured
        step; the first measurement if none came yet). It is refused now if K
        does not stabilise the loop, if another gain change or a setpoint is
        pending (their certificates name the gain in force at their switch), or
        if the setpoint in force is not certified (mode ``sampled``) under the
        new K from the state predicted exactly at the switch step. At the switch
        the controller certifies again from the measured state, before computing
        that step's command, and keeps the old K if that fails (a refused GainAck).
        """
        from inv_certificate.certificate import CertificateError, certify
        reason = check_gain(self.params, gain, self.ts)
        if reason:
            raise ValueError(reason)
        new = _flat(gain)
        if self.pending_gain is not None:
            raise ValueError(f'gain change {self.pending_gain.change_id} is already pending '
                             f'(switch at step {self.pending_gain.switch_step})')
        if self.pending:
            raise ValueError('a setpoint is pending (start_step '
                             f'{self.pending[0].start_step}, {self.pending[0].certificate_id}): '
                             'its certificate names the gain in force; retry after its switch')
        if self.last is None:
            switch = 0
        else:
            k, x = self.last
            switch = k + self.gain_lead_steps
            ref = np.asarray(self.active[:2], dtype=float)
            m = closed_loop_matrix(self.params, self.gain, self.ts)
            x_sw = ref + np.linalg.matrix_power(m, switch - k) @ (np.asarray(x, float) - ref)
            try:
                cert = certify(self.params, self.active[:2], x_sw, as_gain(gain), ts=self.ts,
                               mode='sampled')
            except CertificateError as exc:
                raise ValueError(f'the gain change cannot be certified: {exc}') from None
            if not cert.admitted:
                raise ValueError(f'the setpoint in force [{self.active[0]:g}, {self.active[1]:g}] '
                                 f'is not certified under the new gain from the state at its '
                                 f'switch step {switch}: {cert.reason}')
        self._gain_seq += 1
        self.pending_gain = GainChange(f'gain-change-{self._gain_seq}', new,
                                       _flat(self.gain), int(switch), self.run_id)
        return self.pending_gain

    def assumptions(self, vg: float) -> dict:
        """``envelope``/``noise``/``x0_box`` of a re-verification from this controller's own
        measurement at the switch (V_G ``vg``, V)."""
        from inv_certificate.envelope import GridEnvelope
        out = {}
        if not math.isinf(self.grid_rate):
            out['envelope'] = GridEnvelope(float(vg), self.grid_rate, 0,
                                           self.grid_error + self.noise.vg)
        if not self.noise.is_zero:
            out['noise'] = self.noise
            out['x0_box'] = (self.noise.p, self.noise.q)
        return out

    def _switch_gain(self, step: int, x, vg: float = math.nan) -> GainAck:
        from inv_certificate.certificate import CertificateError, certify
        ch = self.pending_gain
        self.pending_gain = None
        try:
            cert = certify(self.params, self.active[:2], x, as_gain(ch.gain), ts=self.ts,
                           mode='sampled', **self.assumptions(vg))
        except CertificateError as exc:
            return GainAck(ch, False, step, f'kept the old gain: re-verification failed: {exc}',
                           None)
        if not cert.admitted:
            return GainAck(ch, False, step, 'kept the old gain: the setpoint in force is not '
                           f'certified under the new gain from the measured state at step {step}: '
                           f'{cert.reason}', cert)
        self.gain = as_gain(ch.gain)
        self.law = ControlLaw(self.params, self.gain)
        late = '' if step == ch.switch_step else \
            f'late: planned for step {ch.switch_step}, re-verified from step {step}'
        return GainAck(ch, True, step, late, cert)

    # -- setpoints ----------------------------------------------------------------
    def offer(self, order: SetpointOrder) -> Ack | None:
        """Queue an order; returns an immediate refusal Ack if it can never apply."""
        why = malformed(order)
        if why:
            return Ack(order, False, order.start_step, why, None)
        if order.pairing_token != self.pairing_token:
            return Ack(order, False, order.start_step,
                       f'not from the paired admission node: pairing token '
                       f'{_token(order.pairing_token)} is not this controller\'s '
                       f'{_token(self.pairing_token)}', None)
        if self.run_id is not None and order.run_id != self.run_id:
            return Ack(order, False, order.start_step,
                       f'certificate is for simulator run {order.run_id}, the running one is '
                       f'{self.run_id}', None)
        self.pending = [o for o in self.pending if o.start_step < order.start_step]
        self.pending.append(order)
        return None

    def _verify(self, order: SetpointOrder, step: int, x, vg: float = math.nan) -> Ack:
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
            return refuse(f'certificate was computed for gain {list(order.gain)}, the gain in '
                          f'force at step {step} is {self.gain.ravel().tolist()}')
        if not math.isclose(order.ts, self.ts, rel_tol=1e-12):
            return refuse(f'certificate period {order.ts} s differs from the controller\'s {self.ts} s')
        if order.params != self.params:
            return refuse('certificate was computed for other plant parameters')
        try:
            cert = certify(self.params, (order.p_ref, order.q_ref), x, self.gain,
                           ts=self.ts, mode='sampled', **self.assumptions(vg))
        except CertificateError as exc:
            return refuse(f're-verification failed: {exc}')
        if not cert.admitted:
            return Ack(order, False, step, 'does not hold from the controller\'s state at step '
                       f'{step}: {cert.reason}', cert)
        late = '' if step == order.start_step else \
            f' (late: planned for step {order.start_step}, re-verified from step {step})'
        return Ack(order, True, step, late.strip(), cert)

    def implausible(self, step: int, run_id: int, p: float, q: float, vg: float) -> str | None:
        """Why a measurement is not one of the running simulation (None: plausible).

        Not finite; abs(P), abs(Q) > MAX_ABS_STATE; V_G outside
        [vg_min / 2, 2 vg_max] (the law would cancel a d the plant does not
        have); a new run that does not start at step 0 (a restart starts there);
        a step before the latest one or more than MAX_STEP_GAP after it. Such a
        measurement gets no command and changes nothing.
        """
        vals = (p, q, vg)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            return f'not finite: P={p!r}, Q={q!r}, V_G={vg!r}'
        if abs(p) > MAX_ABS_STATE or abs(q) > MAX_ABS_STATE:
            return f'state [{p:g}, {q:g}] beyond {MAX_ABS_STATE:g} W/var'
        if not (0.5 * self.params.vg_min <= vg <= 2.0 * self.params.vg_max):
            return (f'V_G={vg:g} V outside [{0.5 * self.params.vg_min:g}, '
                    f'{2.0 * self.params.vg_max:g}] V')
        if self.run_id is None:
            return None
        if run_id != self.run_id:
            return None if step == 0 else \
                f'run {run_id} at step {step}: a new run starts at step 0 (running: {self.run_id})'
        last = self.last[0] if self.last is not None else None
        if last is not None and not (last <= step <= last + MAX_STEP_GAP):
            return f'step {step} is not within [{last}, {last + MAX_STEP_GAP}] of run {run_id}'
        return None

    def on_measurement(self, step: int, run_id: int, p: float, q: float, vg: float):
        """Command for this measurement: returns ``(u_p, u_q, acks)``.

        ``acks`` holds an :class:`Ack` per setpoint decided at this step and a
        :class:`GainAck` for a gain change decided at this step (decided first:
        setpoints switching at the same step are checked against the new gain).
        """
        acks = []
        if run_id != self.run_id:
            if self.run_id is not None:
                for o in self.pending:
                    acks.append(Ack(o, False, step, f'simulator restarted (run {run_id})', None))
                self.pending = []
                self.active = (self.hold_ref[0], self.hold_ref[1], '')
                if self.pending_gain is not None and self.pending_gain.run_id is not None:
                    acks.append(GainAck(self.pending_gain, False, step, 'kept the old gain: '
                                        f'simulator restarted (run {run_id})', None))
                    self.pending_gain = None
            self.run_id = run_id
        self.last = (int(step), (float(p), float(q)))
        if self.pending_gain is not None and step >= self.pending_gain.switch_step:
            try:
                acks.append(self._switch_gain(step, (p, q), vg))
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  last resort: keep the old gain
                acks.append(GainAck(self.pending_gain or GainChange('?', (), (), step, None),
                                    False, step, f'kept the old gain: internal error: {exc!r}',
                                    None))
                self.pending_gain = None
        while self.pending and self.pending[0].start_step <= step:
            order = self.pending.pop(0)
            try:
                ack = self._verify(order, step, (p, q), vg)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  last resort: never take the loop down
                ack = Ack(order, False, step, f'refused: could not be verified: {exc!r}', None)
            if ack.accepted:
                self.active = (order.p_ref, order.q_ref, order.certificate_id)
            acks.append(ack)
        u_p, u_q = self.law(p, q, self.active[0], self.active[1], vg * vg)
        return u_p, u_q, acks


#: Measurements with |P| or |Q| above this (W, var) are not of this inverter.
MAX_ABS_STATE = 1e7
#: A measurement more than this many steps after the latest one is not of the running loop.
MAX_STEP_GAP = 100_000


def _token(t: str) -> str:
    return repr(t[:8] + '...' if len(t) > 8 else t)

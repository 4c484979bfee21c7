"""Controller core (ROS-free): the law of inv_core, setpoint switching, gain changes.

Switching rule (shared with the admission node, see docs/nodes.md): an
admitted setpoint carries ``start_step``; the controller applies it to the
first measurement whose step is >= ``start_step`` (normally exactly
``start_step``). Before applying it, the controller re-verifies the
certificate itself from its own measured state at that step
(:func:`inv_control.reverification.reverify`, mode ``sampled``, ~100 us): the
certificate must claim admission for this controller's gain, period and plant
parameters, and the re-certification of its setpoint (x_ref) from the actual
state must admit. Anything else is refused with a reason and the setpoint in
force stays. Plans are run by the controller's :class:`~inv_control.plan_runner.PlanRunner`.

A new simulator run (``run_id`` changed) drops every pending setpoint and
falls back to the hold setpoint (default: the origin, where the plant restarts).
"""

from __future__ import annotations

import math

from inv_core import ControlLaw, PlantParams, as_gain, check_gain, checks
from inv_certificate import CertificateError, certify

from inv_control.loop_model import LoopModel, sensor_noise
from inv_control.orders import Ack, GainAck, GainChange, SetpointOrder
from inv_control.plan_runner import PlanRunner
from inv_control.reverification import admissible, reverify

__all__ = ['Controller', 'MAX_ABS_STATE', 'MAX_STEP_GAP']

#: Measurements with |P| or |Q| above this (W, var) are not of this inverter.
MAX_ABS_STATE = 1e7
#: A measurement more than this many steps after the latest one is not of the running loop.
MAX_STEP_GAP = 100_000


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
    switch_tolerance : (float, float)
        Plans (fast switches, docs/plans.md): half widths (W, var) of the box around a
        predicted switch state that a proof computed ahead of time covers (plus the
        noise bound); a measured state whose back-map leaves it takes the exact path.
    anchor_ahead_steps : int
        Plans: after a switch proved by the exact path, the next proof ahead of time is
        for the first switch at least this many steps later.
    max_start_delay_steps : int
        Plans: when the proof ahead of time of a plan's start is not ready at its start
        step, the start waits (the reference in force is held, as before the start) for
        a proof from a later predicted start, at most this many steps; then the exact
        re-verification runs on the measurement path. 0: never wait.
    uncertainty : PlantUncertainty, its tuple, or None
        The box of the true plant (``plant.uncertainty.*``); None: the nominal ``params``.
        Every re-verification proves the loop for every plant of it, and a setpoint whose
        certificate proves another model is refused (:func:`reverification.certificate_mismatch`).
    delay : int
        Periods of computation delay (``control.delay``; 1 needs a finite ``grid_rate``).

    Raises
    ------
    ValueError
        With the reason, for any parameter above out of its range (a gain that does not
        stabilise the sampled loop included).

    The model in force is ``model`` (:class:`~inv_control.loop_model.LoopModel`, replaced
    whole at a gain change); the reference in force, the plan in progress and the proofs
    ahead of time are the ``runner``'s (``active``, ``active_order``, ``plan``, ``anchors``,
    ``stats`` read them).
    """

    def __init__(self, params: PlantParams, gain, ts: float, hold_ref=(0.0, 0.0), *,
                 gain_lead_steps: int = 20, pairing_token: str = '',
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0,
                 noise=(0.0, 0.0, 0.0), switch_tolerance=(0.01, 0.01),
                 anchor_ahead_steps: int = 10, max_start_delay_steps: int = 1000,
                 uncertainty=None, delay: int = 0) -> None:
        sensors = sensor_noise(noise, grid_rate, grid_measurement_error)
        self.runner = PlanRunner(hold_ref, pairing_token=str(pairing_token),
                                 switch_tolerance=switch_tolerance,
                                 anchor_ahead_steps=anchor_ahead_steps,
                                 max_start_delay_steps=max_start_delay_steps)
        self.model = LoopModel.build(params, gain, ts, grid_rate=grid_rate,
                                     grid_measurement_error=grid_measurement_error,
                                     noise=sensors, uncertainty=uncertainty, delay=delay)
        if isinstance(gain_lead_steps, bool) or not isinstance(gain_lead_steps, int) \
                or gain_lead_steps < 1:
            raise ValueError(f'gain_lead_steps must be an integer >= 1, got {gain_lead_steps!r}')
        self.law = ControlLaw(params, self.model.gain)
        self.pairing_token = self.runner.pairing_token
        self.hold_ref = self.runner.hold_ref
        self.pending: list[SetpointOrder] = []
        self.run_id: int | None = None
        self.gain_lead_steps = int(gain_lead_steps)
        self.pending_gain: GainChange | None = None
        self.last: tuple | None = None          # (step, (p, q)) of the latest measurement
        self.last_vg = math.nan
        self._gain_seq = 0
        self._restarted = False                 # a restart: certify the hold at the next step
        self._fast_start = False                # the plan started was proved ahead of time
        self._in_force = None                   # offset (V^2) of the latest command computed
        self._held = None                       # delay: the state the command in force holds

    # -- the model in force and the runner's state, read-only ----------------------------
    params = property(lambda self: self.model.params, doc='PlantParams in force.')
    gain = property(lambda self: self.model.gain, doc='K in force, (2, 2), V^2/W.')
    ts = property(lambda self: self.model.ts, doc='Control period, s.')
    noise = property(lambda self: self.model.noise, doc='Declared sensor-noise bounds.')
    grid_rate = property(lambda self: self.model.grid_rate, doc='Declared |dV_G/dt|, V/s.')
    grid_error = property(lambda self: self.model.grid_error, doc='V_G measurement error, V.')
    active = property(lambda self: self.runner.active,
                      doc='(P_ref, Q_ref, certificate id) of the reference in force.')
    active_order = property(lambda self: self.runner.active_order,
                            doc='The order whose reference is in force (None: the hold).')
    plan = property(lambda self: self.runner.plan, doc='The RunningPlan in progress or None.')
    anchors = property(lambda self: self.runner.anchors,
                       doc='Proofs ahead of time, by id of the order they prove.')
    stats = property(lambda self: self.runner.stats,
                     doc='Counts of fast and exact switches and of proofs ahead of time.')

    @property
    def on_job(self):
        """Called (no argument) when a proof ahead of time is queued (the node's worker)."""
        return self.runner.on_job

    @on_job.setter
    def on_job(self, cb) -> None:
        self.runner.on_job = cb

    def assumptions(self, vg: float) -> dict:
        """``envelope``/``noise``/``x0_box`` of a re-verification from this controller's own
        measurement at the switch (V_G ``vg``, V)."""
        return self.model.assumptions(vg)

    # -- gain changes -------------------------------------------------------------
    def schedule_gain(self, gain) -> GainChange:
        """Schedule a change of K at a switch step; ValueError with the reason if refused
        (also for a ``gain`` that is not a finite real 2x2 or 4 numbers: ``10**400``,
        complex, ``'nan'``, None, Decimal; never any other exception).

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
        reason = check_gain(self.params, gain, self.ts)
        if reason:
            raise ValueError(reason)
        new = _flat(gain)
        if self.pending_gain is not None:
            raise ValueError(f'gain change {self.pending_gain.change_id} is already pending '
                             f'(switch at step {self.pending_gain.switch_step})')
        if self.plan is not None:
            raise ValueError(f'a plan ({self.plan.order.certificate_id}) is in progress: its '
                             'certificate names the gain in force; retry after its final ack')
        if self.pending:
            raise ValueError('a setpoint is pending (start_step '
                             f'{self.pending[0].start_step}, {self.pending[0].certificate_id}): '
                             'its certificate names the gain in force; retry after its switch')
        if self.last is None:
            switch = 0
        else:
            k, x = self.last
            switch = k + self.gain_lead_steps
            x_sw = self.model.predict(x, self.active[:2], switch - k)
            try:
                cert = certify(self.params, self.active[:2], x_sw, as_gain(gain), ts=self.ts,
                               mode='sampled', **self.model.model_kw())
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

    def _switch_gain(self, step: int, x, vg: float = math.nan) -> GainAck:
        ch = self.pending_gain
        self.pending_gain = None
        try:
            cert = certify(self.params, self.active[:2], x, as_gain(ch.gain), ts=self.ts,
                           mode='sampled', **self.assumptions(vg), **self.model.model_kw())
        except CertificateError as exc:
            return GainAck(ch, False, step, f'kept the old gain: re-verification failed: {exc}',
                           None)
        if not cert.admitted:
            return GainAck(ch, False, step, 'kept the old gain: the setpoint in force is not '
                           f'certified under the new gain from the measured state at step {step}: '
                           f'{cert.reason}', cert)
        self.model = self.model.with_gain(ch.gain)
        self.law = ControlLaw(self.params, self.gain)
        late = '' if step == ch.switch_step else \
            f'late: planned for step {ch.switch_step}, re-verified from step {step}'
        return GainAck(ch, True, step, late, cert)

    # -- setpoints ----------------------------------------------------------------
    def offer(self, order: SetpointOrder) -> Ack | None:
        """Queue an order; returns an immediate refusal Ack if it can never apply.

        A malformed order (:func:`~inv_control.orders.malformed`: a field that is not a
        finite real number, an integer step, ...), one not from the paired admission node
        or for another simulator run is such a refusal
        (:func:`~inv_control.reverification.admissible`), never an exception. Raises
        ``TypeError`` only if ``order`` is not a :class:`SetpointOrder`.
        """
        if not isinstance(order, SetpointOrder):
            raise TypeError(f'offer takes a SetpointOrder, got {type(order).__name__}')
        why = admissible(order, pairing_token=self.pairing_token, run_id=self.run_id)
        if why:
            return Ack(order, False, order.start_step, why, None)
        self.pending = [o for o in self.pending if o.start_step < order.start_step]
        self.pending.append(order)
        if order.segments and len(self.pending) == 1:
            self.runner.request_start_anchor(self.model, order, self.last, self.last_vg)
        return None

    def compute_anchors(self, max_jobs: int | None = None) -> int:
        """Compute queued proofs ahead of time (expensive: call off the measurement path, e.g.
        from a worker thread; thread-safe with on_measurement). Returns how many were
        computed."""
        return self.runner.compute_anchors(self.model, self._awaiting_start, max_jobs)

    def _awaiting_start(self, job) -> bool:
        """Is the order of the start proof ``job`` still pending, its start step ahead?"""
        return (any(o is job.order for o in self.pending)
                and (self.last is None or job.step > self.last[0]))

    def _verify(self, order: SetpointOrder, step: int, x, vg: float = math.nan) -> Ack:
        """The re-verification of ``order`` due at ``step`` from the measured ``x``, ``vg``."""
        v = reverify(self.model, order, step=step, x=x, vg=vg, run_id=self.run_id,
                     ahead=self._start_proof, held=self._held)
        return Ack(order, v.ok, step, v.reason, v.certificate, v.phase, 0)

    def _start_proof(self, order: SetpointOrder, step: int, x):
        """The proof ahead of time of ``order``'s plan start at ``step`` from ``x``, or None
        (counted: a fast or an exact start)."""
        found = self.runner.find_anchor(self.model, order, 0, step, x)
        self._fast_start = found is not None
        self.stats['fast' if found is not None else 'exact'] += 1
        return found

    # -- measurements -------------------------------------------------------------------
    def implausible(self, step: int, run_id: int, p: float, q: float, vg: float) -> str | None:
        """Why a measurement is not one of the running simulation (None: plausible).

        Not finite; abs(P), abs(Q) > MAX_ABS_STATE; V_G outside
        ``params.vg_plausible`` ([vg_min / 2, 2 vg_max]: the law would cancel a d the
        plant does not have); a new run that does not start at step 0 (a restart starts there);
        a step before the latest one or more than MAX_STEP_GAP after it. Such a
        measurement gets no command and changes nothing.
        """
        vals = (p, q, vg)
        if not all(checks.is_finite_real(v) for v in vals):
            return (f'not finite real numbers: P={checks.show(p, 30)}, Q={checks.show(q, 30)}, '
                    f'V_G={checks.show(vg, 30)}')
        try:
            step = checks.integer('step', step, lo=0, hi=1 << 62)
            run_id = checks.integer('run_id', run_id, lo=-(1 << 63), hi=(1 << 64) - 1)
        except ValueError as exc:
            return str(exc)
        p, q, vg = float(p), float(q), float(vg)
        if abs(p) > MAX_ABS_STATE or abs(q) > MAX_ABS_STATE:
            return f'state [{p:g}, {q:g}] beyond {MAX_ABS_STATE:g} W/var'
        lo, hi = self.params.vg_plausible
        if not lo <= vg <= hi:
            return f'V_G={vg:g} V outside [{lo:g}, {hi:g}] V'
        if self.run_id is None:
            return None
        if run_id != self.run_id:
            return None if step == 0 else \
                f'run {run_id} at step {step}: a new run starts at step 0 (running: {self.run_id})'
        last = self.last[0] if self.last is not None else None
        if last is not None and not (last <= step <= last + MAX_STEP_GAP):
            return f'step {step} is not within [{last}, {last + MAX_STEP_GAP}] of run {run_id}'
        return None

    def _restart(self, step: int, run_id: int) -> list:
        """A new simulator run: every pending order, the plan and a pending gain change end."""
        why = f'simulator restarted (run {run_id})'
        acks = [Ack(o, False, step, why, None) for o in self.pending]
        self.pending = []
        acks += self.runner.restart(step, why)
        self._restarted = True
        self._in_force = None                   # the new run's first command holds its state
        if self.pending_gain is not None and self.pending_gain.run_id is not None:
            acks.append(GainAck(self.pending_gain, False, step, f'kept the old gain: {why}',
                                None))
            self.pending_gain = None
        return acks

    def on_measurement(self, step: int, run_id: int, p: float, q: float, vg: float):
        """Command for this measurement: returns ``(u_p, u_q, acks)``.

        ``acks`` holds an :class:`Ack` per setpoint decided at this step and a
        :class:`GainAck` for a gain change decided at this step (decided first:
        setpoints switching at the same step are checked against the new gain).

        Raises
        ------
        ValueError
            If ``step`` is not an integer in ``[0, 2^62]``, ``run_id`` not an integer,
            or ``p``, ``q``, ``vg`` not finite real numbers (:mod:`inv_core.checks`:
            ``10**400``, complex, ``'nan'``, None, Decimal, bool are refused); nothing
            changes then. Never any other exception. Plausibility (range, step gaps)
            is :meth:`implausible`'s, which the node asks first.
        """
        step = checks.integer('step', step, lo=0, hi=1 << 62)
        run_id = checks.integer('run_id', run_id, lo=-(1 << 63), hi=(1 << 64) - 1)
        p = checks.real('P', p, unit='W')
        q = checks.real('Q', q, unit='var')
        vg = checks.real('V_G', vg, unit='V')
        x = (p, q)
        acks = []
        if run_id != self.run_id:
            if self.run_id is not None:
                acks += self._restart(step, run_id)
            self.run_id = run_id
        self.last = (int(step), (float(p), float(q)))
        self.last_vg = float(vg)
        # with one period of delay the command computed at the previous measurement is the
        # one in force now: the state it holds is part of what a re-proof starts from
        self._held = self.model.held_state(self._in_force) if self.model.delay else None
        runner = self.runner
        had_plan = runner.plan is not None or bool(runner.anchors)
        if self.pending_gain is not None and step >= self.pending_gain.switch_step:
            try:
                acks.append(self._switch_gain(step, x, vg))
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  last resort: keep the old gain
                acks.append(GainAck(self.pending_gain or GainChange('?', (), (), step, None),
                                    False, step, f'kept the old gain: internal error: {exc!r}',
                                    None))
                self.pending_gain = None
        if self._restarted:
            self._restarted = False
            acks += runner.guard(runner.hold_after_restart, step, self.model, x, self.run_id)
        while self.pending and self.pending[0].start_step <= step:
            order = self.pending[0]
            if order.segments and runner.defer_start(
                    self.model, order, step, x, vg,
                    others_due=any(o.start_step <= step for o in self.pending[1:])):
                break                      # its proof ahead of time is not ready: wait
            self.pending.pop(0)
            cancelled = runner.take_plan()  # a new setpoint cancels the plan in progress
            self._fast_start = False
            try:
                ack = self._verify(order, step, x, vg)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  last resort: never take the loop down
                ack = Ack(order, False, step, f'refused: could not be verified: {exc!r}', None)
            if cancelled is not None:
                acks += runner.guard(runner.cancel, step, self.model, x, cancelled, order, ack,
                                     self.run_id)
            if ack.accepted:
                runner.put_in_force(order)
                if order.segments:
                    runner.begin(self.model, order, step, x, vg, proved_ahead=self._fast_start)
            acks.append(ack)
        if runner.plan is not None:
            acks += runner.guard(runner.advance, step, self.model, x, vg, self.run_id,
                                 self._held)
        if had_plan and runner.plan is None:
            runner.prune(self.pending)
        u_p, u_q = self.law(p, q, self.active[0], self.active[1], vg * vg)
        self._in_force = (u_p - vg * vg, u_q)
        return u_p, u_q, acks


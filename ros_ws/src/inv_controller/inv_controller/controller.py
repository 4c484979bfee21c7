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
import threading
import time
from dataclasses import dataclass

import numpy as np

from inv_core import ControlLaw, PlantParams, as_gain, check_gain, checks, closed_loop_matrix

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
    segments: tuple = ()      # a certified plan ((start_step, (p, q)), ...), relative to
                              # start_step; () = the single reference (see planexec)


def _finite(v) -> bool:
    return checks.is_finite_real(v)


def malformed(order: SetpointOrder) -> str | None:
    """None if the order is well-formed (sizes, finite numbers), else why not.

    A setpoint may come from anyone on the topic: a malformed one must be refused
    with a reason, never raise inside the measurement callback.
    """
    if not (_finite(order.p_ref) and _finite(order.q_ref)):
        return (f'setpoint is not finite (two real numbers needed): '
                f'[{checks.show(order.p_ref)}, {checks.show(order.q_ref)}]')
    if not isinstance(order.gain, (tuple, list, np.ndarray)):
        return f'certificate gain must be 4 numbers (K 2x2 row-major), got {checks.show(order.gain)}'
    gain = tuple(order.gain)
    if len(gain) != 4:
        return (f'certificate gain has {len(gain)} entries, expected 4 (K 2x2 row-major)')
    if not all(_finite(v) for v in gain):
        return (f'certificate gain is not finite (4 real numbers needed): '
                f'{[checks.show(v, 30) for v in gain]}')
    if not (_finite(order.ts) and order.ts > 0):
        return (f'certificate period ts must be a positive number of seconds, got '
                f'{checks.show(order.ts)}')
    if isinstance(order.start_step, bool) or not isinstance(order.start_step, int) \
            or order.start_step < 0:
        return f'start_step must be an integer >= 0, got {checks.show(order.start_step)}'
    if isinstance(order.run_id, bool) or not isinstance(order.run_id, int):
        return f'run_id must be an integer, got {checks.show(order.run_id)}'
    if not isinstance(order.certificate_id, str) or not isinstance(order.pairing_token, str):
        return 'certificate_id and pairing_token must be strings'
    if order.params is not None and not isinstance(order.params, PlantParams):
        return f'params must be a PlantParams or None, got {checks.show(order.params)}'
    if not isinstance(order.segments, tuple):
        return f'segments must be a tuple, got {checks.show(order.segments)}'
    from inv_controller.planexec import malformed_segments
    return malformed_segments(order)


@dataclass(frozen=True)
class Ack:
    """The controller's verdict on an order."""

    order: SetpointOrder
    accepted: bool
    applied_step: int
    reason: str
    certificate: object | None     # the controller's re-verification (Certificate) or None
    phase: str = ''                # plans: started | completed | stopped ('' single setpoint)
    segment: int = 0               # plans: index of the segment the ack is about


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
    """

    def __init__(self, params: PlantParams, gain, ts: float, hold_ref=(0.0, 0.0), *,
                 gain_lead_steps: int = 20, pairing_token: str = '',
                 grid_rate: float = math.inf, grid_measurement_error: float = 0.0,
                 noise=(0.0, 0.0, 0.0), switch_tolerance=(0.01, 0.01),
                 anchor_ahead_steps: int = 10, max_start_delay_steps: int = 1000) -> None:
        from inv_certificate.certificate import CertificateError
        from inv_certificate.envelope import GridEnvelope, SensorNoise
        try:
            self.noise = SensorNoise(*tuple(noise))
            GridEnvelope(110.0, grid_rate, 0, grid_measurement_error)
        except (CertificateError, TypeError) as exc:
            raise ValueError(f'grid envelope / noise: {exc}') from None
        self.grid_rate = float(grid_rate)
        self.grid_error = float(grid_measurement_error)
        try:
            tol = tuple(float(v) for v in switch_tolerance)
        except (TypeError, ValueError):
            tol = ()
        if len(tol) != 2 or not all(math.isfinite(v) and 0.0 <= v <= 1e6 for v in tol):
            raise ValueError(f'switch_tolerance must be two half widths in [0, 1e6] (W, var), '
                             f'got {switch_tolerance!r}')
        if isinstance(anchor_ahead_steps, bool) or not isinstance(anchor_ahead_steps, int) \
                or not 1 <= anchor_ahead_steps <= 100_000:
            raise ValueError(f'anchor_ahead_steps must be an integer in [1, 100000], got '
                             f'{anchor_ahead_steps!r}')
        if isinstance(max_start_delay_steps, bool) or not isinstance(max_start_delay_steps, int) \
                or not 0 <= max_start_delay_steps <= 1_000_000:
            raise ValueError(f'max_start_delay_steps must be an integer in [0, 1000000], got '
                             f'{max_start_delay_steps!r}')
        self.max_start_delay_steps = int(max_start_delay_steps)
        self._start_target: dict = {}           # id(order) -> start step of its latest job
        self._anchor_failed: set = set()        # id(order) of plans a proof ahead refused
        self.anchor_cost_s = 0.0                # wall time of the latest proof ahead of time
        self.switch_tolerance = tol
        self.anchor_ahead_steps = int(anchor_ahead_steps)
        # proofs computed ahead of time (planexec.Anchor), by id of the order they prove;
        # jobs are queued here and computed by compute_anchors (the node's worker thread)
        self.anchors: dict = {}
        self.anchor_requested: dict = {}
        self._jobs: list = []
        self._anchor_lock = threading.Lock()
        self.on_job = None                      # called (no argument) when a job is queued
        self.stats = {'fast': 0, 'exact': 0, 'box_used': 0.0, 'anchors': 0,
                      'anchors_failed': 0, 'anchor_why': ''}
        self.last_vg = math.nan
        self._fast_start = False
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
        self.plan = None                        # planexec.RunningPlan in progress, or None
        self._restarted = False                 # a restart: certify the hold at the next step
        self.active_order: SetpointOrder | None = None   # the order whose reference is in force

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
        from inv_certificate.certificate import CertificateError, certify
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
        """Queue an order; returns an immediate refusal Ack if it can never apply.

        A malformed order (:func:`malformed`: a field that is not a finite real number,
        an integer step, ...) is such a refusal, never an exception. Raises
        ``TypeError`` only if ``order`` is not a :class:`SetpointOrder`.
        """
        if not isinstance(order, SetpointOrder):
            raise TypeError(f'offer takes a SetpointOrder, got {type(order).__name__}')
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
        if order.segments:
            self._request_start_anchor(order)
        return None

    # -- plans: proofs ahead of time (planexec.Anchor) ------------------------------------
    def _request_start_anchor(self, order: SetpointOrder) -> None:
        """Queue the proof of ``order``'s plan from the state predicted at its start step
        (exact under the reference in force, when nothing else switches before it)."""
        from inv_controller.planexec import AnchorJob, controller_key
        if self.last is None or self.plan is not None or len(self.pending) != 1 \
                or order.params != self.params:
            return
        k, x = self.last
        if k >= order.start_step:
            return
        try:
            m = closed_loop_matrix(self.params, self.gain, self.ts)
            ref = np.asarray(self.active[:2], dtype=float)
            x_sw = ref + np.linalg.matrix_power(m, order.start_step - k) @ \
                (np.asarray(x, float) - ref)
        except (ValueError, np.linalg.LinAlgError):
            return
        if not np.all(np.isfinite(x_sw)):
            return
        self.submit_anchor(AnchorJob(order, 0, int(order.start_step),
                                     (float(x_sw[0]), float(x_sw[1])), float(self.last_vg),
                                     int(k), controller_key(self)))

    def submit_anchor(self, job) -> None:
        """Queue a :class:`inv_controller.planexec.AnchorJob` (computed by compute_anchors)."""
        with self._anchor_lock:
            self._jobs.append(job)
            self.anchor_requested[id(job.order)] = max(
                self.anchor_requested.get(id(job.order), -1), int(job.index))
        cb = self.on_job
        if cb is not None:
            cb()

    def compute_anchors(self, max_jobs: int | None = None) -> int:
        """Compute queued proofs (expensive: call off the measurement path, e.g. from a
        worker thread; thread-safe with on_measurement). Returns how many were computed."""
        from inv_controller.planexec import compute_anchor
        done = 0
        while max_jobs is None or done < max_jobs:
            with self._anchor_lock:
                if not self._jobs:
                    break
                job = self._jobs.pop(0)
                if not self._job_useful(job):
                    continue
            t0 = time.perf_counter()
            try:
                anchor, why = compute_anchor(self, job)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  a failed precomputation: exact path
                anchor, why = None, f'internal error {exc!r}'
            done += 1
            self.anchor_cost_s = time.perf_counter() - t0
            with self._anchor_lock:
                if anchor is None:
                    self._anchor_failed.add(id(job.order))
                    self.stats['anchors_failed'] += 1
                    self.stats['anchor_why'] = why
                else:
                    self.stats['anchors'] += 1
                    self.anchors.setdefault(id(job.order), []).append(anchor)
        return done

    def _defer_plan(self, order: SetpointOrder, step: int, x, vg: float) -> bool:
        """True: the plan ``order``, due at ``step``, waits for its proof ahead of time.

        It waits when proofs are computed ahead of time (a worker: ``on_job`` set), no
        proof of its start at this very step is ready, nothing else
        is due or running, and it is not later than ``max_start_delay_steps``; a proof
        from the state predicted a little later (exact under the reference in force,
        held meanwhile) is then queued. Its start is then late, re-proved for the step it
        takes effect (the acks say so), like any late application.
        """
        from inv_controller.planexec import AnchorJob, controller_key, find_anchor
        if self.on_job is None or self.max_start_delay_steps == 0 or self.plan is not None \
                or step - order.start_step >= self.max_start_delay_steps \
                or any(o.start_step <= step for o in self.pending[1:]) \
                or order.params != self.params or not order.admitted \
                or id(order) in self._anchor_failed:
            return False                   # (a refused proof: the exact path says why, now)
        if find_anchor(self, order, 0, step, x) is not None:
            return False
        target = self._start_target.get(id(order), order.start_step)
        if target <= step:
            cost = max(self.anchor_cost_s, ANCHOR_COST_PRIOR_S)
            ahead = max(self.anchor_ahead_steps, int(math.ceil(2.0 * cost / self.ts)) + 1)
            ahead = min(ahead, max(1, order.start_step + self.max_start_delay_steps - step))
            m = closed_loop_matrix(self.params, self.gain, self.ts)
            ref = np.asarray(self.active[:2], dtype=float)
            x_sw = ref + np.linalg.matrix_power(m, ahead) @ (np.asarray(x, float) - ref)
            if not np.all(np.isfinite(x_sw)):
                return False
            self._start_target[id(order)] = step + ahead
            self.submit_anchor(AnchorJob(order, 0, int(step + ahead),
                                         (float(x_sw[0]), float(x_sw[1])), float(vg), int(step),
                                         controller_key(self)))
        return True

    def _job_useful(self, job) -> bool:
        """Is the proof ``job`` still of use (no CPU, hence no GIL, spent on one that is not)?

        A start proof (index 0) only while its order is pending, its step not passed and
        not superseded by a later start (:meth:`_defer_plan`); a switch proof only while
        its order's plan runs and the switch is still ahead of the segment in force.
        """
        run = self.plan
        if job.index == 0:
            return (any(o is job.order for o in self.pending)
                    and (self.last is None or job.step > self.last[0])
                    and self._start_target.get(id(job.order), job.step) == job.step)
        return run is not None and run.order is job.order and job.index > run.index

    def _prune_anchors(self) -> None:
        """Forget proofs of orders that are neither pending nor running (O(kept))."""
        live = {id(o) for o in self.pending}
        if self.plan is not None:
            live.add(id(self.plan.order))
        with self._anchor_lock:
            for key in [k for k in self.anchors if k not in live]:
                del self.anchors[key]
            for key in [k for k in self.anchor_requested if k not in live]:
                del self.anchor_requested[key]
            for key in [k for k in self._start_target if k not in live]:
                del self._start_target[key]
            self._anchor_failed &= live
            self._jobs = [j for j in self._jobs if id(j.order) in live]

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
        if order.segments:
            from inv_controller.planexec import find_anchor, fast_words, verify_plan
            fast = find_anchor(self, order, 0, step, x)
            self._fast_start = fast is not None
            if fast is not None:
                self.stats['fast'] += 1
                return Ack(order, True, step, f'plan started: {len(order.segments)} segments, '
                           f'last switch {order.segments[-1][0]} steps later; '
                           f'{fast_words(fast)}', fast.cert, 'started', 0)
            self.stats['exact'] += 1
            ok, cert, why = verify_plan(self, order.segments, x, 0, vg)
            if not ok:
                return Ack(order, False, step, 'plan refused: it does not verify from the '
                           f'controller\'s state at step {step}: {why}', cert, 'started', 0)
            late = '' if step == order.start_step else \
                f' (late: planned for step {order.start_step}, re-verified from step {step})'
            return Ack(order, True, step, f'plan started: {len(order.segments)} segments, '
                       f'last switch {order.segments[-1][0]} steps later{late}', cert,
                       'started', 0)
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

    # -- plans (inv_controller.planexec) ----------------------------------------------
    def _plan_guard(self, fn, step, x, *args) -> list:
        """Run a plan step; an internal error stops the plan (keeping the reference in force)."""
        try:
            return fn(step, x, *args)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  last resort: never take the loop down
            run, self.plan = self.plan, None
            if run is None:
                return []
            return [Ack(run.order, False, step, f'plan stopped: internal error {exc!r}; '
                        'keeping the reference in force', None, 'stopped', run.index)]

    def _advance(self, step, x, vg=math.nan) -> list:
        from inv_controller.planexec import advance
        run = self.plan
        got = advance(self, step, x, vg)
        if got is None:
            return []
        phase, accepted, reason, cert, seg = got
        return [Ack(run.order, accepted, step, reason, cert, phase, seg)]

    def _cancel(self, step, x, run, order, ack) -> list:
        """The plan ``run`` is cancelled by ``order`` at ``step`` (``ack``: its verdict)."""
        from inv_controller.planexec import stop
        why = f'plan cancelled at step {step} by setpoint {order.certificate_id or "?"}'
        if ack.accepted:
            return [Ack(run.order, False, step, why + ' (accepted: its reference is in force)',
                        ack.certificate, 'stopped', run.index)]
        reason, cert = stop(self, step, x, why + f' (refused: {ack.reason})')
        return [Ack(run.order, False, step, reason, cert, 'stopped', run.index)]

    def _hold_after_restart(self, step, x) -> list:
        """After a restart: the hold setpoint is in force only if certified from the
        measured state; else the proved fallback (acked as ``hold/fallback``)."""
        from inv_controller.planexec import hold_or_fallback, start_run
        reason, cert, run = hold_or_fallback(self, step, x, f'simulator restarted (run '
                                             f'{self.run_id})')
        if run is None:
            return []
        start_run(self, run)
        return [Ack(run.order, True, step, reason, cert, 'started', 0)]

    def implausible(self, step: int, run_id: int, p: float, q: float, vg: float) -> str | None:
        """Why a measurement is not one of the running simulation (None: plausible).

        Not finite; abs(P), abs(Q) > MAX_ABS_STATE; V_G outside
        ``params.vg_plausible`` ([vg_min / 2, 2 vg_max]: the law would cancel a d the
        plant does not have); a new run that does not start at step 0 (a restart starts there);
        a step before the latest one or more than MAX_STEP_GAP after it. Such a
        measurement gets no command and changes nothing.
        """
        vals = (p, q, vg)
        if not all(_finite(v) for v in vals):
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
        acks = []
        if run_id != self.run_id:
            if self.run_id is not None:
                for o in self.pending:
                    acks.append(Ack(o, False, step, f'simulator restarted (run {run_id})', None))
                self.pending = []
                if self.plan is not None:
                    acks.append(Ack(self.plan.order, False, step, f'plan stopped: simulator '
                                    f'restarted (run {run_id})', None, 'stopped',
                                    self.plan.index))
                    self.plan = None
                self.active = (self.hold_ref[0], self.hold_ref[1], '')
                self.active_order = None
                self._restarted = True
                if self.pending_gain is not None and self.pending_gain.run_id is not None:
                    acks.append(GainAck(self.pending_gain, False, step, 'kept the old gain: '
                                        f'simulator restarted (run {run_id})', None))
                    self.pending_gain = None
            self.run_id = run_id
        self.last = (int(step), (float(p), float(q)))
        self.last_vg = float(vg)
        had_plan = self.plan is not None or bool(self.anchors)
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
        if self._restarted:
            self._restarted = False
            acks += self._plan_guard(self._hold_after_restart, step, (p, q))
        while self.pending and self.pending[0].start_step <= step:
            order = self.pending[0]
            if order.segments and self._defer_plan(order, step, (p, q), vg):
                break                      # its proof ahead of time is not ready: wait
            self.pending.pop(0)
            cancelled = self.plan
            self.plan = None               # a new setpoint cancels the plan in progress
            try:
                ack = self._verify(order, step, (p, q), vg)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001  last resort: never take the loop down
                ack = Ack(order, False, step, f'refused: could not be verified: {exc!r}', None)
            if cancelled is not None:
                acks += self._plan_guard(self._cancel, step, (p, q), cancelled, order, ack)
            if ack.accepted:
                self.active = (order.p_ref, order.q_ref, order.certificate_id)
                self.active_order = order
                if order.segments:
                    from inv_controller.planexec import RunningPlan, request_anchor, start_run
                    start_run(self, RunningPlan(order, step, order.segments))
                    if self.plan is not None and not self._fast_start:
                        request_anchor(self, self.plan, step, (p, q), vg)
            acks.append(ack)
        if self.plan is not None:
            acks += self._plan_guard(self._advance, step, (p, q), vg)
        if had_plan and self.plan is None:
            self._prune_anchors()
        u_p, u_q = self.law(p, q, self.active[0], self.active[1], vg * vg)
        return u_p, u_q, acks


#: Wall time assumed for a proof ahead of time before one was measured (s).
ANCHOR_COST_PRIOR_S = 0.03
#: Measurements with |P| or |Q| above this (W, var) are not of this inverter.
MAX_ABS_STATE = 1e7
#: A measurement more than this many steps after the latest one is not of the running loop.
MAX_STEP_GAP = 100_000


def _token(t: str) -> str:
    return repr(t[:8] + '...' if len(t) > 8 else t)

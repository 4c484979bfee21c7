"""Admission side of the fleet's two-phase commit (ROS-free): ``reserve_setpoint``.

One :class:`Reservations` sits beside an :class:`inv_admission.admission.Admission`
core and answers the four operations of ``inv_interfaces/srv/ReserveSetpoint``:

``PREPARE``
    map the switch to this inverter's own step (the common ``switch_step`` of a
    lockstep barrier, or the host-clock ``switch_time`` mapped through the
    latest measurement's stamp: the first step whose stamp, extrapolated at one
    step per ``ts``, is at or after it; *too late* when the simulator may reach that
    step before the setpoint does: see :meth:`Reservations.too_late`), certify the share from the state
    predicted at that step (exact, V_G-independent: see
    :mod:`inv_admission.admission`), and hold it until ``deadline``. With
    ``plan`` a share that one step does not reach is planned there, from the
    same prediction, by the planner path of ``request_setpoint`` with
    ``plan = true`` (:func:`inv_admission.planning.share_at`): the reservation
    then holds the plan and its certificate (the dispatcher sends no segments;
    the admission proves its own). At most one reservation is held; after the
    deadline it is ``expired`` by itself (nothing was applied: this covers a
    dispatcher that died).
``COMMIT``
    schedule the reserved share for the switch step, as an ordinary admitted
    setpoint, or the reserved plan (every segment scheduled under one
    certificate id from the switch step, published as one Setpoint with
    ``segments``; the controller executes and re-verifies it). Refused
    when the reservation expired or is another transaction's, a switch mapped from a
    host time is now too late (:meth:`Reservations.too_late`: the simulator's lag
    behind real time exceeds the lead left), the simulator run changed, the gain changed or a change is pending, the switch step was
    reached already, or the state predicted at the switch moved off the one
    certified at PREPARE (another setpoint was scheduled meanwhile, a new
    measurement disagrees); the share (or its plan, with
    :func:`inv_certificate.plan.plan_certificate`) is also re-certified from the
    prediction now and refused if that fails.
``ABORT``
    release the reservation (idempotent; refused once committed).
``STATUS``
    the reservation, or the transaction of the committed setpoint, and the
    setpoint that was in force before it.

Who may ask: the node verifies the dispatcher's signature of every PREPARE,
COMMIT and ABORT first (:mod:`inv_admission.authorization`, docs/security.md §4b)
and passes the signer's key id here: a reservation is bound to the key that
prepared it (a COMMIT or ABORT signed by another key is refused and changes
nothing), and with ``check_match`` a COMMIT must repeat exactly the signed
share, mode, plan flag, switch time, deadline and switch step of its PREPARE.

Nothing here raises on bad input: every refusal is a :class:`Reply` with a
reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_certificate.certificate import Certificate, CertificateError

from inv_admission.admission import MAX_STEP_GAP, SOUND_MODES, Admission
from inv_admission.planning import certify_share, recheck_plan, share_at

__all__ = ['PREPARE', 'COMMIT', 'ABORT', 'STATUS', 'OPS', 'Reply', 'Reservations',
           'STATE_TOLERANCE', 'MAX_HOLD_S', 'MIN_LEAD_STEPS', 'LAG_VALID_S']

PREPARE, COMMIT, ABORT, STATUS = 1, 2, 3, 4
OPS = {PREPARE: 'prepare', COMMIT: 'commit', ABORT: 'abort', STATUS: 'status'}

#: The state predicted at the switch may differ from the one certified at PREPARE by
#: at most this (W, var) at COMMIT (floating-point noise of the exact prediction).
STATE_TOLERANCE = 1e-3
#: A reservation is held at most this long (s of host clock).
MAX_HOLD_S = 60.0
#: The switch step must be at least this many steps after the latest measurement
#: (the setpoint must reach the controller before the measurement of that step).
MIN_LEAD_STEPS = 2
#: A lag reported by the simulator counts this long after it was received (s of host
#: clock); its /diagnostics come once a second.
LAG_VALID_S = 3.0
#: Longest transaction id accepted (characters).
MAX_TXN_ID = 128


@dataclass(frozen=True)
class Reply:
    """The answer to one operation (fields as in ReserveSetpoint's response).

    When ``schedule`` is True (a COMMIT that succeeded now) the caller publishes
    the setpoint: ``certificate``, ``certificate_id``, ``switch_step``, ``run_id``,
    and, for a plan (``plan_status == 'planned'``), its ``segments``
    ((start_step relative to the switch, (P, Q)), ...).
    """

    ok: bool
    reason: str = ''
    state: str = 'idle'
    txn_id: str = ''
    switch_step: int = 0
    run_id: int = 0
    previous: tuple = (0.0, 0.0)
    certificate: Certificate | None = None
    certificate_id: str = ''
    schedule: bool = False
    plan_status: str = ''             # '' (no plan asked) | direct | planned | ... (refused)
    segments: tuple = ()              # planned: ((start_step, (P, Q)), ...), relative
    duration_steps: int = 0           # planned: the last switch, steps after switch_step


@dataclass
class _Held:
    txn_id: str
    share: tuple
    mode: str
    switch_step: int
    deadline: float
    run_id: int
    gain: tuple
    x_pred: tuple
    previous: tuple
    certificate: Certificate
    state: str = 'reserved'           # reserved | committed | aborted | expired
    certificate_id: str = ''
    signer: str = ''                  # key id of the dispatcher that prepared it
    asked: tuple = ()                 # (p, q, mode, plan, switch_time, deadline, switch_step)
    plan: object | None = None        # inv_certificate.plan.Plan when the share is planned
    plan_status: str = ''             # '' (no plan asked) | direct | planned
    by_time: bool = False             # the switch step was mapped from a host time


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class Reservations:
    """At most one held reservation of an :class:`Admission` core, and its fate.

    Parameters
    ----------
    core : Admission
        The node's admission core (its latest measurement, schedule, gain).
    max_hold_s : float
        Longest ``deadline - now`` accepted at PREPARE, s.
    """

    def __init__(self, core: Admission, max_hold_s: float = MAX_HOLD_S) -> None:
        self.core = core
        self.max_hold_s = float(max_hold_s)
        self.held: _Held | None = None
        self.sim_lag: tuple | None = None     # (lag s, host time s it was reported)

    def report_sim_lag(self, lag_s: float, now_s: float) -> None:
        """The simulator's lag behind real time as it reports it (its ``/diagnostics``,
        the larger of ``lag_s`` and ``max_lag_s``), received at host time ``now_s``."""
        if _finite(lag_s) and lag_s >= 0 and _finite(now_s):
            self.sim_lag = (float(lag_s), float(now_s))

    def too_late(self, step: int, now_s: float) -> str:
        """Why a switch at ``step``, mapped from a host time, is too late at ``now_s``
        ('' if it is not).

        The simulator may be past its latest measurement here by the time since that
        measurement's stamp (a step per ``ts``) and, when it lags real time, by its
        backlog as well, which it takes as fast as its commands come (timing ``wait``
        catches up so; see :mod:`inv_sim.sim_node`). With ``MIN_LEAD_STEPS`` more for
        the setpoint to reach the controller, a switch step not beyond that could be
        reached by the plant before the setpoint is, and applied later than proved:
        refused. Equivalently, for a step mapped from a switch time: the lag exceeds the
        lead (switch time - now) less ``MIN_LEAD_STEPS`` periods.
        """
        lt = self.core.latest
        ts = self.core.cfg.ts
        stale = max(0.0, float(now_s) - lt.stamp_s)
        lag = 0.0
        if self.sim_lag is not None and 0.0 <= now_s - self.sim_lag[1] <= LAG_VALID_S:
            lag = self.sim_lag[0]
        reach = lt.step + math.ceil((stale + lag) / ts - 1e-6)     # 1e-6 steps: float noise
        if reach + MIN_LEAD_STEPS <= step:
            return ''
        return (f'too late: the simulator may be at step {reach} already (its latest '
                f'measurement, step {lt.step}, is {stale:.3f} s old, and it lags real time '
                f'by {lag:.3f} s, a backlog it takes as fast as its commands come), the '
                f'switch step is {step}: a lead of more than the lag plus {MIN_LEAD_STEPS} '
                'steps is needed')

    # ------------------------------------------------------------------ helpers
    def _reply(self, ok: bool, reason: str = '', **kw) -> Reply:
        h = self.held
        base = dict(state='idle', txn_id='', switch_step=0, run_id=0, previous=(0.0, 0.0),
                    certificate=None, certificate_id='', plan_status='', segments=(),
                    duration_steps=0)
        if h is not None:
            base.update(state=h.state, txn_id=h.txn_id, switch_step=h.switch_step,
                        run_id=h.run_id, previous=h.previous, certificate=h.certificate,
                        certificate_id=h.certificate_id, plan_status=h.plan_status,
                        segments=tuple(h.plan.segments) if h.plan is not None else (),
                        duration_steps=int(h.plan.duration_steps) if h.plan is not None
                        else 0)
        base.update(kw)
        return Reply(ok=ok, reason=reason, **base)

    def tick(self, now_s: float) -> bool:
        """Expire a reservation whose deadline passed; True if one expired now."""
        h = self.held
        if h is not None and h.state == 'reserved' and _finite(now_s) and now_s > h.deadline:
            h.state = 'expired'
            return True
        return False

    def switch_step(self, switch_time: float, switch_step: int) -> tuple:
        """(step, None) the switch maps to, or (None, why not)."""
        lt = self.core.latest
        if lt is None:
            return None, 'no measurement received yet: is the simulator running?'
        if switch_step:
            step = int(switch_step)
        else:
            if not _finite(switch_time):
                return None, f'switch_time must be a finite host time (s), got {switch_time!r}'
            # first step whose stamp (one step per ts after the latest one) is >= switch_time
            ahead = (float(switch_time) - lt.stamp_s) / self.core.cfg.ts
            if ahead > MAX_STEP_GAP:
                return None, (f'switch_time is {switch_time - lt.stamp_s:.3f} s after the '
                              f'latest measurement: more than {MAX_STEP_GAP} steps ahead')
            step = lt.step + max(0, math.ceil(ahead - 1e-9))
        if step < lt.step + MIN_LEAD_STEPS:
            return None, (f'too late: the switch maps to step {step}, but the latest '
                          f'measurement is step {lt.step} (at least {MIN_LEAD_STEPS} steps '
                          'of lead are needed)')
        if step > lt.step + MAX_STEP_GAP:
            return None, f'switch step {step} is more than {MAX_STEP_GAP} steps ahead'
        last = self._last_start()
        if step <= last:
            return None, (f'a setpoint is already scheduled for step {last}, at or after the '
                          f'switch step {step}')
        return step, None

    def _last_start(self) -> int:
        """Latest scheduled start of a single setpoint or of a plan (-1: none). The later
        switches of a plan in progress do not count: a committed share cancels them from
        its switch step on, as a new request does (``Admission.cancel_plans_from``)."""
        c = self.core
        firsts = [s for s, _, cid in c.schedule.entries
                  if cid not in c.plans or s == c.plans[cid]]
        return max(firsts) if firsts else -1

    def _certify(self, share, start, mode) -> tuple:
        """(certificate, None) or (None, why it failed): the share switching at ``start``
        proved as a request is (:func:`inv_admission.planning.certify_share`: envelope,
        noise, the state set and the plant model)."""
        try:
            return certify_share(self.core, share, start, mode), None
        except CertificateError as exc:
            return None, f'cannot certify: {exc}'
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  a solver failure is no certificate
            return None, f'cannot certify: {type(exc).__name__}: {exc}'

    # --------------------------------------------------------------- operations
    def handle(self, op, txn_id, p_ref, q_ref, mode, switch_time, deadline, switch_step,
               now_s, *, signer: str = '', check_match: bool = False,
               plan: bool = False) -> Reply:
        """Dispatch one request; never raises on bad input.

        ``signer``: key id of the (verified) dispatcher signature; the reservation is
        bound to it. ``check_match``: a COMMIT must carry exactly the fields of its PREPARE
        (``plan`` included). ``plan``: PREPARE may plan a share one step does not reach.
        """
        if not isinstance(plan, bool):
            return self._reply(False, f'plan must be a bool, got {plan!r}')
        if not isinstance(txn_id, str) or len(txn_id) > MAX_TXN_ID or \
                not txn_id.isprintable():
            return self._reply(False, f'txn_id must be printable text of at most '
                                      f'{MAX_TXN_ID} characters')
        self.tick(now_s)
        if op == PREPARE:
            r = self.prepare(txn_id, p_ref, q_ref, mode, switch_time, deadline,
                             switch_step, now_s, plan=plan)
            if r.ok and self.held is not None:
                self.held.signer = signer
                self.held.asked = (p_ref, q_ref, mode, plan, switch_time, deadline,
                                   switch_step)
            return r
        if op == COMMIT:
            why = self.bound_to(txn_id, signer, (p_ref, q_ref, mode, plan, switch_time,
                                                 deadline, switch_step)
                                if check_match else None)
            return self._reply(False, why) if why else self.commit(txn_id, now_s)
        if op == ABORT:
            why = self.bound_to(txn_id, signer)
            return self._reply(False, why) if why else self.abort(txn_id)
        if op == STATUS:
            return self._reply(True)
        return self._reply(False, f'op {op!r} is unknown (1 PREPARE, 2 COMMIT, 3 ABORT, '
                                  '4 STATUS)')

    def prepare(self, txn_id, p_ref, q_ref, mode, switch_time, deadline, switch_step,
                now_s, *, plan: bool = False) -> Reply:
        """Certify and hold ``[p_ref, q_ref]`` for the switch step until ``deadline``
        (with ``plan``: one step, else a plan from the state predicted there)."""
        c = self.core
        self.tick(now_s)
        if not txn_id:
            return self._reply(False, 'txn_id must not be empty')
        h = self.held
        if h is not None and h.state == 'reserved':
            if h.txn_id == txn_id:
                return self._reply(False, f'transaction {txn_id} is reserved already')
            return self._reply(False, f'busy: transaction {h.txn_id} holds a reservation '
                                      f'until {h.deadline:.3f}')
        mode = mode or c.cfg.default_mode
        why = c.check_request(p_ref, q_ref, mode, now_s)
        if why:
            return self._reply(False, why)
        if mode not in SOUND_MODES:
            return self._reply(False, f'mode {mode!r} is not a proof for the loop that runs: '
                                      f'a share is reserved in {" or ".join(SOUND_MODES)} only')
        if not _finite(deadline) or not deadline > now_s:
            return self._reply(False, f'deadline {deadline!r} is not after the host time now '
                                      f'({now_s:.3f} s)')
        if deadline - now_s > self.max_hold_s:
            return self._reply(False, f'deadline is {deadline - now_s:.3f} s away: a '
                                      f'reservation is held at most {self.max_hold_s:g} s')
        if not isinstance(switch_step, int) or isinstance(switch_step, bool) or switch_step < 0:
            return self._reply(False, f'switch_step must be an integer >= 0, got '
                                      f'{switch_step!r}')
        if not switch_step and _finite(switch_time) and deadline > switch_time:
            return self._reply(False, f'deadline {deadline:.3f} is after the switch time '
                                      f'{switch_time:.3f}: a commit could arrive too late')
        step, why = self.switch_step(switch_time, switch_step)
        if why:
            return self._reply(False, why)
        if not switch_step:
            why = self.too_late(step, now_s)
            if why:
                return self._reply(False, why)
        share = (float(p_ref), float(q_ref))
        proof = share_at(c, share[0], share[1], mode, step, plan=plan)
        if proof.certificate is None:
            return self._reply(False, proof.reason, plan_status=proof.status if plan else '')
        if not proof.ok:
            why = proof.reason if plan else proof.certificate.reason
            return self._reply(False, f'share [{share[0]:g}, {share[1]:g}] not certified from '
                                      f'the state predicted at step {step}: {why}',
                               certificate=proof.certificate, switch_step=step, state='idle',
                               txn_id='', plan_status=proof.status if plan else '',
                               previous=(0.0, 0.0), certificate_id='', segments=(),
                               duration_steps=0)
        self.held = _Held(txn_id, share, mode, step, float(deadline), c.latest.run_id,
                          tuple(float(v) for v in c.gain.ravel()), proof.x0,
                          tuple(float(v) for v in c.ref_at(step)), proof.certificate,
                          plan=proof.plan, plan_status=proof.status if plan else '',
                          by_time=not switch_step)
        return self._reply(True, proof.reason if proof.status == 'planned' else '')

    def bound_to(self, txn_id, signer, asked=None) -> str:
        """Why a COMMIT/ABORT of ``txn_id`` signed by ``signer`` may not act on the held
        reservation ('' if it may, or if ``txn_id`` is not the held one).

        The reservation is bound to the key that prepared it; ``asked`` (a COMMIT's
        p, q, mode, switch_time, deadline, switch_step), when given, must repeat the
        PREPARE's. A refusal changes nothing (the reservation stays as it is).
        """
        h = self.held
        if h is None or h.txn_id != txn_id or not txn_id:
            return ''
        if h.signer and signer != h.signer:
            return (f'transaction {h.txn_id} was prepared by dispatcher key {h.signer}, this '
                    f'request is signed by {str(signer)[:64]!r}: refused, nothing changed')
        if asked is not None and h.state == 'reserved' and tuple(asked) != tuple(h.asked):
            return (f'the COMMIT of {txn_id} does not repeat its PREPARE (share, mode, plan, '
                    'switch time, deadline, switch step): refused, the reservation is kept')
        return ''

    def commit(self, txn_id, now_s) -> Reply:
        """Schedule the reserved share of ``txn_id`` (``Reply.schedule``) or say why not."""
        c = self.core
        self.tick(now_s)
        h = self.held
        if h is None or h.txn_id != txn_id or not txn_id:
            return self._reply(False, f'no reservation of transaction {txn_id!r}')
        if h.state == 'committed':
            return self._reply(True, 'committed already')
        if h.state != 'reserved':
            return self._reply(False, f'the reservation of {txn_id} is {h.state}')

        def fail(why):
            h.state = 'aborted'
            return self._reply(False, why)
        lt = c.latest
        if lt is None or lt.run_id != h.run_id:
            return fail(f'the simulator run changed (reserved for run {h.run_id}, now '
                        f'{None if lt is None else lt.run_id})')
        if c.gain_pending is not None or \
                tuple(float(v) for v in c.gain.ravel()) != h.gain:
            return fail('the controller gain changed since PREPARE')
        if lt.step + MIN_LEAD_STEPS > h.switch_step:
            return fail(f'too late: the latest measurement is step {lt.step}, the switch '
                        f'step {h.switch_step}')
        if h.by_time:
            why = self.too_late(h.switch_step, now_s)
            if why:
                return fail(why)
        last = self._last_start()
        if last >= h.switch_step:
            return fail(f'a setpoint was scheduled for step {last} since PREPARE')
        why = c.check_request(h.share[0], h.share[1], h.mode, now_s)
        if why:
            return fail(why)
        x0 = c.predict(h.switch_step)
        moved = float(np.max(np.abs(x0 - np.asarray(h.x_pred))))
        if moved > STATE_TOLERANCE:
            return fail(f'the state moved: predicted at step {h.switch_step} is '
                        f'[{x0[0]:.3f}, {x0[1]:.3f}], certified from [{h.x_pred[0]:.3f}, '
                        f'{h.x_pred[1]:.3f}] (W, var)')
        if h.plan is not None:
            cert, why = recheck_plan(c, h.plan, x0, h.switch_step)
            if why:
                return fail(why)
        else:
            cert, why = self._certify(h.share, h.switch_step, h.mode)
            if why:
                return fail(why)
            if not cert.admitted:
                return fail(f'the share is no longer certified: {cert.reason}')
        c.seq += 1
        h.certificate_id = f'{c.id_prefix}-{c.seq:06d}'
        h.certificate = cert
        h.state = 'committed'
        c.cancel_plans_from(h.switch_step)       # a plan in progress stops at the switch
        if h.plan is not None:
            for s, v in h.plan.segments:
                c.schedule.entries.append((h.switch_step + int(s), (float(v[0]), float(v[1])),
                                           h.certificate_id))
            c.plans[h.certificate_id] = h.switch_step
        else:
            c.schedule.entries.append((h.switch_step, h.share, h.certificate_id))
        # the grid monitor watches the envelope this share was proved under, as a request's
        c.monitor.track(h.certificate_id, c.assumptions(h.switch_step).get('envelope'),
                        h.switch_step)
        return self._reply(True, schedule=True)

    def abort(self, txn_id) -> Reply:
        """Release the reservation of ``txn_id`` (idempotent; refused once committed)."""
        h = self.held
        if h is None or h.txn_id != txn_id:
            return self._reply(True, f'no reservation of transaction {txn_id!r}: nothing '
                                     'to release')
        if h.state == 'committed':
            return self._reply(False, f'transaction {txn_id} is committed: restore the '
                                      'previous setpoint with request_setpoint instead')
        if h.state == 'reserved':
            h.state = 'aborted'
        return self._reply(True)

    def on_refused(self, certificate_id: str) -> None:
        """The controller refused a setpoint; if it was the committed share, say so."""
        h = self.held
        if h is not None and h.state == 'committed' and h.certificate_id == certificate_id:
            h.state = 'aborted'

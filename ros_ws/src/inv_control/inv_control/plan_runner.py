"""Execution of certified transition plans (ROS-free): the :class:`PlanRunner`.

A Setpoint with ``segments`` is a plan (docs/plans.md): reference ``v_j`` in force
for the commands of plan steps ``s_j <= k < s_{j+1}``, plan step 0 = the order's
``start_step``. The controller trusts none of it:

* **Start** (the order's start step, or the first measurement after it): the
  whole plan is re-proved from the measured state
  (:func:`inv_control.reverification.reverify`). Refused with the reason otherwise.
* **At every switch j** (:meth:`PlanRunner.advance`): the remaining plan
  ``segments[j:]``, re-based to start at 0, is re-proved from the measured state at
  that step. Verified: ``v_j`` is in force. Not verified: the plan is *stopped*
  (refused with the reason) and the runner falls back safely (:meth:`PlanRunner.stop`).
  A switch seen late (a measurement lost in real time) is re-proved from the step it is
  seen at and the rest of the plan is delayed by the same number of steps, so that what
  runs is exactly what was re-proved.
* **Stop** (refusal at a switch, a new setpoint taking effect, a simulator
  restart): hold the reference in force if it is certified held forever from
  the measured state (``certify``, mode sampled), else the proved fallback
  (:func:`inv_certificate.plan.fallback_plan`: zero-offset references, U = V_G,
  then the hold), executed like a plan with the same re-verification. Nothing
  proved: keep the reference in force and say so (the ack's reason).

**Fast switches** (:mod:`inv_control.anchors`): proofs computed *ahead of time* off the
measurement path (:meth:`PlanRunner.compute_anchors`, e.g. in the node's worker thread)
cover a switch in O(1) when the measured state lies in their box
(:meth:`PlanRunner.find_anchor`); otherwise the exact re-verification runs, as the
reference path.

The runner holds the state of execution: the reference in force (``active``), the order
it came with (``active_order``), the plan in progress (``plan``), and the store of proofs
ahead of time (jobs, anchors, statistics). The controller owns the runner and the model
in force (:class:`~inv_control.loop_model.LoopModel`), and passes that model to every
call. Acks: one when the plan starts (``phase='started'``, accepted or refused) and a
final one (``'completed'`` at the last switch, or ``'stopped'``); the commands'
``p_ref``/``q_ref`` record the execution step by step.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from inv_certificate import CertificateError, certify, fallback_plan
from inv_certificate.plan import predict_states

from inv_control.anchors import AnchorJob, anchor_accepts, compute_anchor, fast_words, rebase
from inv_control.loop_model import LoopModel
from inv_control.orders import Ack, SetpointOrder
from inv_control.reverification import verify_plan

__all__ = ['ANCHOR_COST_PRIOR_S', 'RunningPlan', 'PlanRunner', 'switch_due']

#: Wall time assumed for a proof ahead of time before one was measured (s).
ANCHOR_COST_PRIOR_S = 0.03


@dataclass
class RunningPlan:
    """A plan in progress.

    order : the SetpointOrder it came with (its certificate id names the acks)
    base : absolute step of the current plan step 0 (re-based at each switch)
    segments : the remaining segments, relative to ``base``; segment 0 in force
    index : index of segment 0 in the original plan
    fallback_steps : leading zero-offset segments (a fallback plan)
    fallback : True for the runner's own fallback (no final ack of its own)
    """

    order: object
    base: int
    segments: tuple
    index: int = 0
    fallback_steps: int = 0
    fallback: bool = False


def switch_due(run: RunningPlan, step: int) -> int | None:
    """Index (in ``run.segments``) of the latest switch due at ``step``, or None."""
    segs = run.segments
    j = None
    for i in range(1, len(segs)):
        if run.base + segs[i][0] <= step:
            j = i
        else:
            break
    return j


class PlanRunner:
    """The reference in force, the plan in progress and the proofs of it computed ahead.

    Parameters
    ----------
    hold_ref : (float, float)
        The reference in force before any order and after :meth:`restart`.
    pairing_token : str
        Names the runner's own hold order (a fallback from the hold setpoint).
    switch_tolerance : (float, float)
        Half widths (W, var) of the box around a predicted switch state that a proof
        ahead of time covers (plus the noise bound).
    anchor_ahead_steps : int
        After a switch proved by the exact path, the next proof ahead of time is for the
        first switch at least this many steps later.
    max_start_delay_steps : int
        A plan's start waits for its proof ahead of time at most this many steps
        (:meth:`defer_start`; 0: never).

    Raises
    ------
    ValueError
        With the reason, for a parameter out of its range or of the wrong kind.
    """

    def __init__(self, hold_ref, *, pairing_token: str = '', switch_tolerance=(0.01, 0.01),
                 anchor_ahead_steps: int = 10, max_start_delay_steps: int = 1000) -> None:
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
        try:
            ref = tuple(float(v) for v in hold_ref)
        except (TypeError, ValueError):
            ref = ()
        if len(ref) != 2 or not all(math.isfinite(v) for v in ref):
            raise ValueError(f'hold_ref must be two finite numbers (W, var), got {hold_ref!r}')
        if not isinstance(pairing_token, str):
            raise ValueError(f'pairing_token must be a str, got {type(pairing_token).__name__}')
        self.hold_ref = ref
        self.pairing_token = pairing_token
        self.switch_tolerance = tol
        self.anchor_ahead_steps = int(anchor_ahead_steps)
        self.max_start_delay_steps = int(max_start_delay_steps)
        self.active = (self.hold_ref[0], self.hold_ref[1], '')
        self.active_order: SetpointOrder | None = None   # the order whose reference is in force
        self.plan: RunningPlan | None = None
        # proofs computed ahead of time (anchors.Anchor), by id of the order they prove;
        # jobs are queued here and computed by compute_anchors (the node's worker thread)
        self.anchors: dict = {}
        self.anchor_requested: dict = {}
        self._jobs: list = []
        self._anchor_lock = threading.Lock()
        self._start_target: dict = {}           # id(order) -> start step of its latest job
        self._anchor_failed: set = set()        # id(order) of plans a proof ahead refused
        self.anchor_cost_s = 0.0                # wall time of the latest proof ahead of time
        self.on_job = None                      # called (no argument) when a job is queued
        self.stats = {'fast': 0, 'exact': 0, 'box_used': 0.0, 'anchors': 0,
                      'anchors_failed': 0, 'anchor_why': ''}

    # -- the reference in force -----------------------------------------------------
    def put_in_force(self, order: SetpointOrder) -> None:
        """``order`` (accepted) is in force: its setpoint, or its plan's first segment until
        :meth:`begin` runs it."""
        self.active = (order.p_ref, order.q_ref, order.certificate_id)
        self.active_order = order

    def restart(self, step: int, why: str) -> list:
        """A new simulator run: the plan in progress stops (its ack), the hold is in force."""
        acks = []
        if self.plan is not None:
            acks.append(Ack(self.plan.order, False, step, f'plan stopped: {why}', None,
                            'stopped', self.plan.index))
            self.plan = None
        self.active = (self.hold_ref[0], self.hold_ref[1], '')
        self.active_order = None
        return acks

    def take_plan(self) -> RunningPlan | None:
        """The plan in progress, now no longer in progress (a new setpoint cancels it)."""
        run, self.plan = self.plan, None
        return run

    def _start_run(self, run: RunningPlan) -> None:
        """Put ``run`` in force: its segment 0 is the reference from ``run.base`` on."""
        v = run.segments[0][1]
        self.active = (float(v[0]), float(v[1]), run.order.certificate_id)
        self.active_order = run.order
        self.plan = run if len(run.segments) > 1 else None

    def begin(self, model: LoopModel, order: SetpointOrder, step: int, x, vg: float,
              proved_ahead: bool) -> None:
        """Run the accepted plan ``order`` from ``step`` (state ``x``); unless its start was
        proved ahead of time, queue a proof of its next switches."""
        self._start_run(RunningPlan(order, step, order.segments))
        if self.plan is not None and not proved_ahead:
            self.request_anchor(model, self.plan, step, x, vg)

    def guard(self, fn, step, *args) -> list:
        """Run a plan step ``fn(step, *args)``; an internal error stops the plan (keeping
        the reference in force) with a ``stopped`` ack."""
        try:
            return fn(step, *args)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  last resort: never take the loop down
            run, self.plan = self.plan, None
            if run is None:
                return []
            return [Ack(run.order, False, step, f'plan stopped: internal error {exc!r}; '
                        'keeping the reference in force', None, 'stopped', run.index)]

    # -- stopping ---------------------------------------------------------------------
    def hold_or_fallback(self, model: LoopModel, step: int, x, why: str, run_id):
        """Stop rule from state ``x``: ``(reason, certificate, RunningPlan or None)``.

        Keep the reference in force if its hold is certified from ``x``; else the
        proved fallback plan (returned, to run); else keep it and say that nothing
        is proved. ``run_id``: the running simulator run (names the hold's own order).
        """
        ref = (float(self.active[0]), float(self.active[1]))
        try:
            hold = certify(model.params, ref, x, model.gain, ts=model.ts, mode=model.mode,
                           **model.model_kw())
        except CertificateError as exc:
            hold = None
            hold_why = str(exc)
        else:
            hold_why = hold.reason
        if hold is not None and hold.admitted:
            return (f'{why}; holding the reference in force [{ref[0]:g}, {ref[1]:g}] '
                    f'(certified from the measured state at step {step})'), hold, None
        if not model.is_nominal:
            return (f'{why}; the reference in force is not certified from the measured state '
                    f'({hold_why}) and no fallback is proved under the model in force '
                    f'({model.model_words()}): keeping it'), hold, None
        try:
            fb = fallback_plan(model.params, x, model.gain, ts=model.ts, hold=ref)
        except CertificateError as exc:
            return (f'{why}; the reference in force is not certified from the measured state '
                    f'({hold_why}) and there is no proved fallback ({exc}): keeping it'), \
                hold, None
        if fb.status not in ('direct', 'planned'):
            return (f'{why}; the reference in force is not certified from the measured state '
                    f'({hold_why}) and there is no proved fallback ({fb.reason}): keeping it'), \
                hold, None
        order = self.active_order
        if order is None:                          # the hold setpoint: no order of its own
            order = SetpointOrder(ref[0], ref[1], step, run_id if run_id is not None else 0,
                                  'hold', True, model.flat_gain, model.ts, model.params,
                                  self.pairing_token)
        fb_order = dataclasses.replace(
            order, p_ref=float(fb.target[0]), q_ref=float(fb.target[1]),
            certificate_id=order.certificate_id.split('/')[0] + '/fallback',
            segments=fb.segments)
        run = RunningPlan(fb_order, step, fb.segments, 0, fb.certificate.fallback_steps, True)
        return (f'{why}; the reference in force is not certified from the measured state: '
                f'fallback plan of {len(fb.segments)} segment(s) ({fb.reason})'), \
            fb.certificate, run

    def stop(self, model: LoopModel, step: int, x, why: str, run_id):
        """Stop the plan in progress at ``step`` (state ``x``): ``(reason, certificate)``.

        Applies the stop rule (:meth:`hold_or_fallback`) and, for a fallback, starts it.
        """
        self.plan = None
        reason, cert, run = self.hold_or_fallback(model, step, x, why, run_id)
        if run is not None:
            self._start_run(run)
        return reason, cert

    def hold_after_restart(self, step: int, model: LoopModel, x, run_id) -> list:
        """After a restart: the hold setpoint is in force only if certified from the
        measured state; else the proved fallback (acked as ``hold/fallback``)."""
        reason, cert, run = self.hold_or_fallback(model, step, x, f'simulator restarted (run '
                                                  f'{run_id})', run_id)
        if run is None:
            return []
        self._start_run(run)
        return [Ack(run.order, True, step, reason, cert, 'started', 0)]

    def cancel(self, step: int, model: LoopModel, x, run: RunningPlan, order: SetpointOrder,
               ack: Ack, run_id) -> list:
        """The plan ``run`` is cancelled by ``order`` at ``step`` (``ack``: its verdict)."""
        why = f'plan cancelled at step {step} by setpoint {order.certificate_id or "?"}'
        if ack.accepted:
            return [Ack(run.order, False, step, why + ' (accepted: its reference is in force)',
                        ack.certificate, 'stopped', run.index)]
        reason, cert = self.stop(model, step, x, why + f' (refused: {ack.reason})', run_id)
        return [Ack(run.order, False, step, reason, cert, 'stopped', run.index)]

    # -- switches -----------------------------------------------------------------------
    def advance(self, step: int, model: LoopModel, x, vg: float, run_id, held=None) -> list:
        """The switch due at ``step`` (if any): re-verify and switch, or stop.

        Fast path first (:meth:`find_anchor`, O(1)); else the exact re-verification (with a
        delay from ``x`` and ``held``, the state the command in force holds).
        Returns the ack due (the plan completed or stopped), or none (no switch, or an
        intermediate switch).
        """
        run = self.plan
        j = switch_due(run, step)
        if j is None:
            return []
        seg = run.index + j
        fast = None if run.fallback else self.find_anchor(model, run.order, seg, step, x)
        rest = rebase(run.segments, j)
        fb = max(0, run.fallback_steps - j)
        if fast is not None:
            ok, cert, why = True, fast.cert, fast.cert.reason
            self.stats['fast'] += 1
        else:
            ok, cert, why = verify_plan(model, rest, x, fb, vg, held)
            self.stats['exact'] += 1
        if not ok:
            where = f'plan segment {seg} at step {step}'
            if run.fallback:
                # the fallback itself left its prediction: a new one from the measured state
                self.plan = None
                reason, cert2 = self.stop(model, step, x, f'fallback re-verification failed '
                                          f'at {where}: {why}', run_id)
                return [Ack(run.order, False, step, reason,
                            cert2 if cert2 is not None else cert, 'stopped', seg)]
            reason, cert2 = self.stop(model, step, x, f'refused {where}: the remaining plan '
                                      f'does not verify from the measured state '
                                      f'[{x[0]:.3f}, {x[1]:.3f}]: {why}', run_id)
            return [Ack(run.order, False, step, reason, cert if cert is not None else cert2,
                        'stopped', seg)]
        late = step - (run.base + run.segments[j][0])
        nxt = RunningPlan(run.order, step, rest, seg, fb, run.fallback)
        self._start_run(nxt)
        if self.plan is None:                      # the last segment: held forever, proved
            note = f' (late by {late} step(s))' if late else ''
            how = fast_words(fast) if fast is not None else 'exact re-verification'
            return [Ack(run.order, True, step, f'plan completed: last segment {seg} in force '
                        f'from step {step}{note}; {how}', cert, 'completed', seg)]
        if fast is None and not run.fallback:
            self.request_anchor(model, nxt, step, x, vg)   # the next switches: ahead again
        elif fast is not None and self.stats['box_used'] > 0.5:
            self.request_anchor(model, nxt, step, x, vg)   # the box is filling: a fresh one
        return []

    # -- proofs ahead of time --------------------------------------------------------------
    def find_anchor(self, model: LoopModel, order, seg: int, step: int, x):
        """The anchor that proves ``order``'s plan from its segment ``seg`` on at ``step`` from
        the measured state ``x``, or None (then the exact path runs). O(1) per anchor kept.

        Conditions: same order (identity), ``seg`` within the anchored segments, the switch
        at exactly the anchored absolute step, the same model (gain, period, plant,
        assumptions), and the box test of :func:`~inv_control.anchors.anchor_accepts`.
        Under a plant box or a delay (``not model.is_nominal``) only the anchor's own switch
        (``i = 0``: the measured state inside the box its proof starts from): its later
        switches map the state back through the nominal closed loop, which is not the true
        plant's.
        """
        found = self.anchors.get(id(order))
        if not found or model.delay:
            return None                # with a delay the command in force is part of the
        key = model.key()              # state: the exact path proves from it
        nominal = model.is_nominal
        for an in found:
            if an.order is not order or an.key != key:
                continue
            i = seg - an.index
            if not 0 <= i < len(an.starts) or an.step + an.starts[i] != step:
                continue
            if i and not nominal:
                continue
            ok, used = anchor_accepts(an, i, x, (model.noise.p, model.noise.q))
            if ok:
                self.stats['box_used'] = used
                return an
        return None

    def submit_anchor(self, job: AnchorJob) -> None:
        """Queue a job (computed by :meth:`compute_anchors`); tells ``on_job``."""
        with self._anchor_lock:
            self._jobs.append(job)
            self.anchor_requested[id(job.order)] = max(
                self.anchor_requested.get(id(job.order), -1), int(job.index))
        cb = self.on_job
        if cb is not None:
            cb()

    def request_anchor(self, model: LoopModel, run: RunningPlan, step: int, x,
                       vg: float) -> None:
        """Queue a proof of ``run``'s plan from a switch about ``anchor_ahead_steps`` ahead
        of ``step`` (state ``x`` measured there), predicted exactly under ``run``'s
        schedule."""
        segs = run.segments
        if run.base != step or run.fallback:
            return
        ahead = step + self.anchor_ahead_steps
        j = next((i for i in range(1, len(segs)) if run.base + segs[i][0] >= ahead), None)
        if j is None or self.anchor_requested.get(id(run.order), -1) >= run.index + j:
            return
        try:
            xs = predict_states(model.params, segs, x, model.gain, ts=model.ts,
                                steps=run.base + segs[j][0] - step)
        except CertificateError:
            return
        self.submit_anchor(AnchorJob(run.order, run.index + j, run.base + segs[j][0],
                                     (float(xs[-1][0]), float(xs[-1][1])), float(vg),
                                     int(step), model.key()))

    def request_start_anchor(self, model: LoopModel, order: SetpointOrder, last,
                             last_vg: float) -> None:
        """Queue the proof of ``order``'s plan from the state predicted at its start step
        from the latest measurement ``last`` = ``(step, (p, q))`` (exact under the reference
        in force, when nothing else switches before it: the caller's to know)."""
        if last is None or self.plan is not None or order.params != model.params:
            return
        k, x = last
        if k >= order.start_step:
            return
        try:
            x_sw = model.predict(x, self.active[:2], order.start_step - k)
        except (ValueError, np.linalg.LinAlgError):
            return
        if not np.all(np.isfinite(x_sw)):
            return
        self.submit_anchor(AnchorJob(order, 0, int(order.start_step),
                                     (float(x_sw[0]), float(x_sw[1])), float(last_vg),
                                     int(k), model.key()))

    def defer_start(self, model: LoopModel, order: SetpointOrder, step: int, x, vg: float,
                    others_due: bool) -> bool:
        """True: the plan ``order``, due at ``step``, waits for its proof ahead of time.

        It waits when proofs are computed ahead of time (a worker: ``on_job`` set), no
        proof of its start at this very step is ready, nothing else is due
        (``others_due``) or running, and it is not later than ``max_start_delay_steps``;
        a proof from the state predicted a little later (exact under the reference in
        force, held meanwhile) is then queued. Its start is then late, re-proved for the
        step it takes effect (the acks say so), like any late application.
        """
        if self.on_job is None or self.max_start_delay_steps == 0 or self.plan is not None \
                or model.delay \
                or step - order.start_step >= self.max_start_delay_steps or others_due \
                or order.params != model.params or not order.admitted \
                or id(order) in self._anchor_failed:
            return False                   # (a refused proof: the exact path says why, now)
        if self.find_anchor(model, order, 0, step, x) is not None:
            return False
        target = self._start_target.get(id(order), order.start_step)
        if target <= step:
            cost = max(self.anchor_cost_s, ANCHOR_COST_PRIOR_S)
            ahead = max(self.anchor_ahead_steps, int(math.ceil(2.0 * cost / model.ts)) + 1)
            ahead = min(ahead, max(1, order.start_step + self.max_start_delay_steps - step))
            x_sw = model.predict(x, self.active[:2], ahead)
            if not np.all(np.isfinite(x_sw)):
                return False
            self._start_target[id(order)] = step + ahead
            self.submit_anchor(AnchorJob(order, 0, int(step + ahead),
                                         (float(x_sw[0]), float(x_sw[1])), float(vg),
                                         int(step), model.key()))
        return True

    def _job_useful(self, job: AnchorJob, awaiting) -> bool:
        """Is the proof ``job`` still of use (no CPU, hence no GIL, spent on one that is not)?

        A start proof (index 0) only while ``awaiting(job)`` (its order is pending and its
        step not passed: the controller's to say) and not superseded by a later start
        (:meth:`defer_start`); a switch proof only while its order's plan runs and the
        switch is still ahead of the segment in force.
        """
        run = self.plan
        if job.index == 0:
            return awaiting(job) and self._start_target.get(id(job.order), job.step) == job.step
        return run is not None and run.order is job.order and job.index > run.index

    def compute_anchors(self, model: LoopModel, awaiting, max_jobs: int | None = None) -> int:
        """Compute queued proofs under ``model`` (expensive: call off the measurement path,
        e.g. from a worker thread; thread-safe with the measurement path). ``awaiting(job)``:
        is a start job's order still waiting for its start. Returns how many were
        computed."""
        done = 0
        while max_jobs is None or done < max_jobs:
            with self._anchor_lock:
                if not self._jobs:
                    break
                job = self._jobs.pop(0)
                if not self._job_useful(job, awaiting):
                    continue
            t0 = time.perf_counter()
            try:
                anchor, why = compute_anchor(model, self.switch_tolerance, job)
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

    def prune(self, pending) -> None:
        """Forget proofs of orders that are neither in ``pending`` nor running (O(kept))."""
        live = {id(o) for o in pending}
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

"""Execution of certified transition plans by the controller core (ROS-free).

A Setpoint with ``segments`` is a plan (docs/plans.md): reference ``v_j`` in force
for the commands of plan steps ``s_j <= k < s_{j+1}``, plan step 0 = the order's
``start_step``. The controller trusts none of it:

* **Start** (the order's start step, or the first measurement after it): the
  whole plan is re-proved from the measured state,
  ``plan_certificate(params, segments, x_meas, K, ts).verified`` (trajectory,
  tail and every segment's hold). Refused with the reason otherwise.
* **At every switch j**: the remaining plan ``segments[j:]``, re-based to start
  at 0, is re-proved from the measured state at that step. Verified: ``v_j`` is
  in force. Not verified: the plan is *stopped* (refused with the reason) and
  the controller falls back safely (:func:`stop`). A switch seen late (a
  measurement lost in real time) is re-proved from the step it is seen at and
  the rest of the plan is delayed by the same number of steps, so that what
  runs is exactly what was re-proved.
* **Stop** (refusal at a switch, a new setpoint taking effect, a simulator
  restart): hold the reference in force if it is certified held forever from
  the measured state (``certify``, mode sampled), else the proved fallback
  (:func:`inv_certificate.plan.fallback_plan`: zero-offset references, U = V_G,
  then the hold), executed like a plan with the same re-verification. Nothing
  proved: keep the reference in force and say so (the ack's reason).

**Fast switches** (docs/plans.md "Execution in real time"): the exact
re-verification of a long plan costs several control periods, so it is done
*ahead of time* (:class:`Anchor`, computed off the measurement path by
:meth:`inv_controller.controller.Controller.compute_anchors`, e.g. in the
node's worker thread): the remaining plan is proved from the state predicted at
a future switch (exact: the error dynamics do not depend on V_G) within a box
(``x0_box``). At that switch, and at every later one of the same schedule, the
controller only checks in O(1) (:func:`anchor_accepts`) that its measured state
(with the noise box around it) maps back, through the inverse closed loop, into
that box; then the anchor's proof covers the remaining plan. Otherwise (outside
the box, no anchor ready, another schedule, gain or assumptions) the exact
re-verification above runs, as the reference path.

Acks: one when the plan starts (``phase='started'``, accepted or refused) and a
final one (``'completed'`` at the last switch, or ``'stopped'``); the commands'
``p_ref``/``q_ref`` record the execution step by step.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ['MAX_PLAN_SEGMENTS', 'RunningPlan', 'Anchor', 'AnchorJob', 'malformed_segments',
           'verify_plan', 'switch_due', 'stop', 'hold_or_fallback', 'compute_anchor',
           'anchor_accepts', 'find_anchor']

#: Plans with more segments than this are refused as malformed (the planner's plans have
#: at most inv_certificate.plan.MAX_PLAN_STEPS + 1; each segment costs a hold certificate).
MAX_PLAN_SEGMENTS = 2_000
#: The last switch of a plan must come within this many steps of its start (the walk of
#: a re-verification is explicit up to the last switch).
MAX_PLAN_SPAN = 5_000


@dataclass
class RunningPlan:
    """A plan in progress.

    order : the SetpointOrder it came with (its certificate id names the acks)
    base : absolute step of the current plan step 0 (re-based at each switch)
    segments : the remaining segments, relative to ``base``; segment 0 in force
    index : index of segment 0 in the original plan
    fallback_steps : leading zero-offset segments (a fallback plan)
    fallback : True for the controller's own fallback (no final ack of its own)
    """

    order: object
    base: int
    segments: tuple
    index: int = 0
    fallback_steps: int = 0
    fallback: bool = False


def malformed_segments(order) -> str | None:
    """None if ``order.segments`` is a well-formed plan for ``order``'s setpoint, else why."""
    segs = order.segments
    if not isinstance(segs, tuple) or not segs:
        return None
    if len(segs) > MAX_PLAN_SEGMENTS:
        return f'plan has {len(segs)} segments, more than {MAX_PLAN_SEGMENTS}'
    prev = -1
    for i, seg in enumerate(segs):
        try:
            s, (p, q) = seg
        except (TypeError, ValueError):
            return f'plan segment {i} is not (start_step, (P_ref, Q_ref))'
        if isinstance(s, bool) or not isinstance(s, int) or s <= prev:
            return (f'plan segment {i} starts at step {s!r}: start steps must be integers '
                    'increasing strictly from 0')
        if i == 0 and s != 0:
            return f'the first plan segment must start at step 0, got {s}'
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (p, q)):
            return f'plan segment {i} reference is not finite: [{p!r}, {q!r}]'
        prev = s
    if prev > MAX_PLAN_SPAN:
        return f'the last switch of the plan is at step {prev}, beyond {MAX_PLAN_SPAN}'
    last = segs[-1][1]
    if (float(last[0]), float(last[1])) != (float(order.p_ref), float(order.q_ref)):
        return (f'the last plan segment [{last[0]:g}, {last[1]:g}] is not the certificate\'s '
                f'setpoint [{order.p_ref:g}, {order.q_ref:g}]')
    return None


def verify_plan(ctl, segments, x, fallback_steps: int = 0, vg: float = math.nan):
    """``(verified, PlanCertificate or None, reason)`` of ``segments`` from state ``x``.

    The exact path: ``plan_certificate`` from the measured state, under the
    controller's declared assumptions (:meth:`Controller.assumptions`, built from
    its own V_G measurement ``vg``, V; nan: none known, the box).
    """
    from inv_certificate.certificate import CertificateError
    from inv_certificate.plan import plan_certificate
    try:
        kw = ctl.assumptions(vg) if math.isfinite(vg) else \
            {k: v for k, v in ctl.assumptions(110.0).items() if k != 'envelope'}
        cert = plan_certificate(ctl.params, segments, x, ctl.gain, ctl.ts,
                                fallback_steps=fallback_steps, **kw)
    except CertificateError as exc:
        return False, None, f'the plan cannot be verified: {exc}'
    if cert.verified:
        return True, cert, cert.reason
    if not cert.admitted:
        return False, cert, cert.reason
    bad = [i for i, h in enumerate(cert.holds) if i >= fallback_steps and not
           (h.admitted and min(h.margin_lower, h.margin_upper) >= h.margin)]
    return False, cert, (f'the hold of segment(s) {bad[:5]} is not certified from its '
                         'switch state (the plan could not be stopped safely there)')


def rebase(segments, j: int) -> tuple:
    """``segments[j:]`` shifted to start at step 0."""
    s0 = segments[j][0]
    return tuple((int(s) - s0, (float(v[0]), float(v[1]))) for s, v in segments[j:])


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


def hold_or_fallback(ctl, step: int, x, why: str):
    """Stop rule from state ``x``: ``(reason, certificate, RunningPlan or None)``.

    Keep the reference in force if its hold is certified from ``x``; else the
    proved fallback plan (returned, to run); else keep it and say that nothing
    is proved.
    """
    from inv_certificate.certificate import CertificateError, certify
    from inv_certificate.plan import fallback_plan
    ref = (float(ctl.active[0]), float(ctl.active[1]))
    try:
        hold = certify(ctl.params, ref, x, ctl.gain, ts=ctl.ts, mode='sampled')
    except CertificateError as exc:
        hold = None
        hold_why = str(exc)
    else:
        hold_why = hold.reason
    if hold is not None and hold.admitted:
        return (f'{why}; holding the reference in force [{ref[0]:g}, {ref[1]:g}] '
                f'(certified from the measured state at step {step})'), hold, None
    try:
        fb = fallback_plan(ctl.params, x, ctl.gain, ts=ctl.ts, hold=ref)
    except CertificateError as exc:
        return (f'{why}; the reference in force is not certified from the measured state '
                f'({hold_why}) and there is no proved fallback ({exc}): keeping it'), hold, None
    if fb.status not in ('direct', 'planned'):
        return (f'{why}; the reference in force is not certified from the measured state '
                f'({hold_why}) and there is no proved fallback ({fb.reason}): keeping it'), \
            hold, None
    order = ctl.active_order
    if order is None:                          # the hold setpoint: no order of its own
        from inv_controller.controller import SetpointOrder
        order = SetpointOrder(ref[0], ref[1], step, ctl.run_id if ctl.run_id is not None else 0,
                              'hold', True, tuple(float(v) for v in ctl.gain.ravel()), ctl.ts,
                              ctl.params, ctl.pairing_token)
    fb_order = dataclasses.replace(order, p_ref=float(fb.target[0]), q_ref=float(fb.target[1]),
                                   certificate_id=order.certificate_id.split('/')[0] + '/fallback',
                                   segments=fb.segments)
    run = RunningPlan(fb_order, step, fb.segments, 0, fb.certificate.fallback_steps, True)
    return (f'{why}; the reference in force is not certified from the measured state: '
            f'fallback plan of {len(fb.segments)} segment(s) ({fb.reason})'), fb.certificate, run


def stop(ctl, step: int, x, why: str):
    """Stop the plan in progress at ``step`` (state ``x``): ``(reason, certificate)``.

    Applies the stop rule (:func:`hold_or_fallback`) and, for a fallback, starts it.
    """
    ctl.plan = None
    reason, cert, run = hold_or_fallback(ctl, step, x, why)
    if run is not None:
        start_run(ctl, run)
    return reason, cert


def start_run(ctl, run: RunningPlan) -> None:
    """Put ``run`` in force: its segment 0 is the reference from ``run.base`` on."""
    v = run.segments[0][1]
    ctl.active = (float(v[0]), float(v[1]), run.order.certificate_id)
    ctl.active_order = run.order
    ctl.plan = run if len(run.segments) > 1 else None


def advance(ctl, step: int, x, vg: float = math.nan):
    """The switch due at ``step`` (if any): re-verify and switch, or stop.

    Fast path first (:func:`find_anchor`, O(1)); else the exact re-verification.
    Returns ``(phase, accepted, reason, certificate, segment)`` for an ack, or
    None when no ack is due (no switch, or an intermediate switch).
    """
    run = ctl.plan
    j = switch_due(run, step)
    if j is None:
        return None
    seg = run.index + j
    fast = None if run.fallback else find_anchor(ctl, run.order, seg, step, x)
    rest = rebase(run.segments, j)
    fb = max(0, run.fallback_steps - j)
    if fast is not None:
        ok, cert, why = True, fast.cert, fast.cert.reason
        ctl.stats['fast'] += 1
    else:
        ok, cert, why = verify_plan(ctl, rest, x, fb, vg)
        ctl.stats['exact'] += 1
    if not ok:
        where = f'plan segment {seg} at step {step}'
        if run.fallback:
            # the fallback itself left its prediction: a new one from the measured state
            ctl.plan = None
            reason, cert2 = stop(ctl, step, x, f'fallback re-verification failed at {where}: {why}')
            return ('stopped', False, reason, cert2 if cert2 is not None else cert, seg)
        reason, cert2 = stop(ctl, step, x, f'refused {where}: the remaining plan does not '
                             f'verify from the measured state [{x[0]:.3f}, {x[1]:.3f}]: {why}')
        return ('stopped', False, reason, cert if cert is not None else cert2, seg)
    late = step - (run.base + run.segments[j][0])
    nxt = RunningPlan(run.order, step, rest, seg, fb, run.fallback)
    start_run(ctl, nxt)
    if ctl.plan is None:                       # the last segment: held forever, proved
        note = f' (late by {late} step(s))' if late else ''
        how = fast_words(fast) if fast is not None else 'exact re-verification'
        return ('completed', True, f'plan completed: last segment {seg} in force from step '
                f'{step}{note}; {how}', cert, seg)
    if fast is None and not run.fallback:
        request_anchor(ctl, nxt, step, x, vg)   # the next switches: ahead of time again
    elif fast is not None and ctl.stats['box_used'] > 0.5:
        request_anchor(ctl, nxt, step, x, vg)   # the box is filling (noise): a fresh one
    return None


def reference_of(segments) -> np.ndarray:
    """The references of ``segments`` as an (n, 2) array (W, var)."""
    return np.array([v for _, v in segments], dtype=float)


# --------------------------------------------------------------------------- fast switches

@dataclass(frozen=True)
class AnchorJob:
    """A proof to compute ahead of time: the plan of ``order`` from its segment ``index`` on,
    starting at absolute step ``step`` from the predicted state ``x_pred`` (W, var).

    ``vg``/``vg_step``: the V_G measurement (V) and its step the envelope is centred on
    (the envelope of the anchor widens from there); ``key``: the controller's gain, period,
    plant parameters and assumptions when the job was made.
    """

    order: object
    index: int
    step: int
    x_pred: tuple
    vg: float
    vg_step: int
    key: tuple


@dataclass(frozen=True)
class Anchor:
    """A verified proof of a plan's remaining segments from a box, for the fast switch check.

    order, index, step : as the :class:`AnchorJob`
    starts : plan steps of the anchored segments, relative to the anchor (first 0)
    switch_pred : (n, 2) predicted state at each anchored switch (W, var)
    inv_pow : (n, 2, 2) ``M^-(starts[i])`` (the inverse closed loop over each offset)
    box : (dP, dQ) half widths (W, var) of the proof's ``x0_box`` around ``switch_pred[0]``
    key : as the job (must equal the controller's at the switch)
    cert : the anchor's PlanCertificate (verified)
    """

    order: object
    index: int
    step: int
    starts: tuple
    switch_pred: np.ndarray
    inv_pow: np.ndarray
    box: tuple
    key: tuple
    cert: object


def controller_key(ctl) -> tuple:
    """What a precomputed proof depends on besides the plan: K, ts, plant, assumptions."""
    return (tuple(float(v) for v in np.asarray(ctl.gain).ravel()), float(ctl.ts), ctl.params,
            float(ctl.grid_rate), float(ctl.grid_error), ctl.noise.as_tuple())


#: The smallest switch tolerance tried (W, var) when the configured one does not verify (a
#: plan with almost no margin): still far above the rounding between the plant and the
#: prediction (~1e-10 W for the demo's plans).
MIN_SWITCH_TOLERANCE = 1e-6


def anchor_boxes(ctl) -> list:
    """``x0_box`` candidates (W, var) of an anchor: the switch tolerance plus the P/Q noise
    bound; then :data:`MIN_SWITCH_TOLERANCE` plus the noise bound if that is smaller."""
    out = []
    for tol in (ctl.switch_tolerance, (MIN_SWITCH_TOLERANCE, MIN_SWITCH_TOLERANCE)):
        box = (min(float(tol[0]), float(ctl.switch_tolerance[0])) + float(ctl.noise.p),
               min(float(tol[1]), float(ctl.switch_tolerance[1])) + float(ctl.noise.q))
        if box not in out:
            out.append(box)
    return out


def compute_anchor(ctl, job: AnchorJob):
    """The :class:`Anchor` of ``job`` (``plan_certificate`` over the box), or ``(None, why)``.

    Returns ``(anchor, '')`` when the proof verifies. This is the expensive part
    (milliseconds): call it off the measurement path.
    """
    from inv_certificate.certificate import CertificateError
    from inv_certificate.envelope import GridEnvelope
    from inv_certificate.plan import plan_certificate
    from inv_core import closed_loop_matrix
    if job.key != controller_key(ctl):
        return None, 'the controller\'s gain, period, plant or assumptions changed'
    segs = rebase(job.order.segments, job.index)
    kw = {}
    if not ctl.noise.is_zero:
        kw['noise'] = ctl.noise
    if not math.isinf(ctl.grid_rate):
        if not math.isfinite(job.vg) or job.step < job.vg_step:
            return None, 'no V_G measurement to centre the envelope on'
        kw['envelope'] = GridEnvelope(float(job.vg), ctl.grid_rate, int(job.step - job.vg_step),
                                      ctl.grid_error + ctl.noise.vg)
    cert = None
    for box in anchor_boxes(ctl):      # the configured box; a tight plan: a minimal one
        try:
            cert = plan_certificate(ctl.params, segs, job.x_pred, ctl.gain, ctl.ts,
                                    x0_box=box, **kw)
        except CertificateError as exc:
            return None, f'the plan cannot be verified over the box: {exc}'
        if cert.verified:
            break
    if cert is None or not cert.verified:
        return None, cert.reason if cert is not None else 'no box to prove the plan from'
    m = closed_loop_matrix(ctl.params, ctl.gain, ctl.ts)
    if abs(np.linalg.det(m)) < 1e-12:
        return None, 'the closed loop M is singular: no inverse map'
    minv = np.linalg.inv(m)
    starts = tuple(int(s) for s, _ in segs)
    inv_pow = np.empty((len(starts), 2, 2))
    p = np.eye(2)
    at = 0
    for i, s in enumerate(starts):
        while at < s:
            p = minv @ p
            at += 1
        inv_pow[i] = p
    sw = np.array(cert.switch_states, dtype=float).reshape(-1, 2)
    return Anchor(job.order, int(job.index), int(job.step), starts, sw, inv_pow, box, job.key,
                  cert), ''


#: Relative safety factor on the box membership test (the inverse powers carry rounding).
BOX_SHRINK = 1.0 - 1e-6


def anchor_accepts(anchor: Anchor, i: int, x, noise_pq=(0.0, 0.0)) -> tuple:
    """``(ok, used)``: does the measured state ``x`` at the anchor's switch ``i`` lie in its proof?

    Every true state within ``noise_pq`` (W, var) of ``x`` must map back through
    ``M^-(starts[i])`` into the anchor's box around its predicted start: then the
    true state at this switch is the state the anchored schedule reaches from a
    start inside the box (x_{k+1} - x'_{k+1} = M (x_k - x'_k) under the same
    references), and the anchor's proof covers every step, the tail and every hold
    from here. Checked on the four corners (the map is linear, the box convex).
    ``used``: the largest fraction of the box used (for re-anchoring).
    """
    d0 = float(x[0]) - float(anchor.switch_pred[i, 0])
    d1 = float(x[1]) - float(anchor.switch_pred[i, 1])
    if not (math.isfinite(d0) and math.isfinite(d1)):
        return False, math.inf
    a, b, c, d = (float(v) for v in anchor.inv_pow[i].ravel())
    bp, bq = anchor.box[0] * BOX_SHRINK, anchor.box[1] * BOX_SHRINK
    np_, nq = float(noise_pq[0]), float(noise_pq[1])
    used = 0.0
    ok = True
    for sp in (-1.0, 1.0):
        for sq in (-1.0, 1.0):
            e0 = a * (d0 + sp * np_) + b * (d1 + sq * nq)
            e1 = c * (d0 + sp * np_) + d * (d1 + sq * nq)
            if not (abs(e0) <= bp and abs(e1) <= bq):
                ok = False
            used = max(used, abs(e0) / bp if bp > 0 else (0.0 if e0 == 0 else math.inf),
                       abs(e1) / bq if bq > 0 else (0.0 if e1 == 0 else math.inf))
    return ok, used


def find_anchor(ctl, order, seg: int, step: int, x):
    """The anchor that proves ``order``'s plan from its segment ``seg`` on at ``step`` from the
    measured state ``x``, or None (then the exact path runs). O(1) per anchor kept.

    Conditions: same order (identity), ``seg`` within the anchored segments, the switch
    at exactly the anchored absolute step, same gain/period/plant/assumptions, and the
    box test of :func:`anchor_accepts`.
    """
    anchors = ctl.anchors.get(id(order))
    if not anchors:
        return None
    key = controller_key(ctl)
    best = None
    for an in anchors:
        if an.order is not order or an.key != key:
            continue
        i = seg - an.index
        if not 0 <= i < len(an.starts) or an.step + an.starts[i] != step:
            continue
        ok, used = anchor_accepts(an, i, x, (ctl.noise.p, ctl.noise.q))
        if ok:
            best = an
            ctl.stats['box_used'] = used
            break
    return best


def fast_words(anchor: Anchor) -> str:
    """How a fast-path switch was proved (for the ack's reason)."""
    return (f'pre-verified ahead of time from the state predicted at step {anchor.step} '
            f'within +-({anchor.box[0]:g} W, {anchor.box[1]:g} var); measured state inside')


def request_anchor(ctl, run: RunningPlan, step: int, x, vg: float) -> None:
    """Queue a proof of ``run``'s plan from a switch about ``ctl.anchor_ahead_steps`` ahead of
    ``step`` (state ``x`` measured there), predicted exactly under ``run``'s schedule."""
    segs = run.segments
    if run.base != step or run.fallback:
        return
    ahead = step + int(ctl.anchor_ahead_steps)
    j = next((i for i in range(1, len(segs)) if run.base + segs[i][0] >= ahead), None)
    if j is None or ctl.anchor_requested.get(id(run.order), -1) >= run.index + j:
        return
    from inv_certificate.certificate import CertificateError
    from inv_certificate.plan import predict_states
    try:
        xs = predict_states(ctl.params, segs, x, ctl.gain, ts=ctl.ts,
                            steps=run.base + segs[j][0] - step)
    except CertificateError:
        return
    ctl.submit_anchor(AnchorJob(run.order, run.index + j, run.base + segs[j][0],
                                (float(xs[-1][0]), float(xs[-1][1])), float(vg), int(step),
                                controller_key(ctl)))

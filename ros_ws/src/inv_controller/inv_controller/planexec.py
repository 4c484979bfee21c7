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

Acks: one when the plan starts (``phase='started'``, accepted or refused) and a
final one (``'completed'`` at the last switch, or ``'stopped'``); the commands'
``p_ref``/``q_ref`` record the execution step by step.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ['MAX_PLAN_SEGMENTS', 'RunningPlan', 'malformed_segments', 'verify_plan',
           'switch_due', 'stop', 'hold_or_fallback']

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


def verify_plan(ctl, segments, x, fallback_steps: int = 0):
    """``(verified, PlanCertificate or None, reason)`` of ``segments`` from state ``x``."""
    from inv_certificate.certificate import CertificateError
    from inv_certificate.plan import plan_certificate
    try:
        cert = plan_certificate(ctl.params, segments, x, ctl.gain, ctl.ts,
                                fallback_steps=fallback_steps)
    except CertificateError as exc:
        return False, None, f'the plan cannot be verified: {exc}'
    if cert.verified:
        return True, cert, cert.reason
    if not cert.admitted:
        return False, cert, cert.reason
    bad = [i for i, h in enumerate(cert.holds) if i >= fallback_steps and not
           (h.admitted and min(h.margin_lower, h.margin_upper) >= 1e-9)]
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


def advance(ctl, step: int, x):
    """The switch due at ``step`` (if any): re-verify and switch, or stop.

    Returns ``(phase, accepted, reason, certificate, segment)`` for an ack, or
    None when no ack is due (no switch, or an intermediate switch).
    """
    run = ctl.plan
    j = switch_due(run, step)
    if j is None:
        return None
    rest = rebase(run.segments, j)
    fb = max(0, run.fallback_steps - j)
    ok, cert, why = verify_plan(ctl, rest, x, fb)
    seg = run.index + j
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
        return ('completed', True, f'plan completed: last segment {seg} in force from step '
                f'{step}{note}', cert, seg)
    return None


def reference_of(segments) -> np.ndarray:
    """The references of ``segments`` as an (n, 2) array (W, var)."""
    return np.array([v for _, v in segments], dtype=float)

"""Plan requests of the admission core (ROS-free): ``RequestSetpoint.plan = true``.

When one step to the target is admitted, the answer is the ordinary one-step
setpoint (``plan_status = 'direct'``). When it is not, the core plans with
:func:`inv_certificate.plan.plan_transition` from the state predicted exactly at
the start step (``x_start``, with the reference in force there as the route's
start), and answers with the plan and its certificate (the
:class:`~inv_certificate.plan.PlanCertificate`). The plan's step 0 is the start
step; its switches are scheduled like setpoints (one schedule entry per
segment, all under the plan's certificate id), so the next request predicts
through them.

Ready before the start step: planning is given half the lead (wall time). If
it takes longer (the simulator runs in real time and keeps going while the
admission plans), the start moves later to the lead plus four times the time
spent so far (in steps) and the plan is made again from the state predicted
there, up to :data:`PLAN_RETRIES` times; then the request is refused. (In
lockstep the simulator waits for the command, so a late plan only moves the
start.)

A new scheduled request cancels the switches of a plan in progress from its own
start step on (:meth:`inv_admission.admission.Admission.cancel_plans_from`): its
certificate starts from the state predicted with the plan's reference in force
until then, and the controller does the same (docs/nodes.md, "Plans").
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from inv_certificate.certificate import LOOP_MODES, CertificateError, certify
from inv_certificate.plan import plan_certificate, plan_transition, steady_margin

__all__ = ['plan_from', 'model_plan_from', 'plan_in_time', 'PlanSearch', 'decide', 'PlanDecision', 'share_at',
           'ShareProof', 'recheck_plan', 'PLAN_LEAD_FRACTION', 'PLAN_RETRIES', 'PLAN_MARGIN',
           'MODEL_PLAN_PRIOR_S']

#: Planning may take at most this fraction of the lead (wall time) before the start moves.
PLAN_LEAD_FRACTION = 0.5
#: Plans are searched under limits tightened by this much (V), then proved under the true
#: limits: the controller's re-verification then tolerates small deviations of the state.
PLAN_MARGIN = 0.02
#: Times the start moves later (and the plan is made again) before the request is refused.
PLAN_RETRIES = 4
#: The time (s) a plan under a plant box is taken to need before one was measured (the
#: first request's start is set from it; measured: 0.5-1.9 s per plan, docs/plans.md).
MODEL_PLAN_PRIOR_S = 1.0


def plan_from(params, gain, ts: float, target, x0, ref):
    """A plan from ``x0`` (the state predicted at the start step; ``ref`` the setpoint in
    force just before it): first under limits tightened by :data:`PLAN_MARGIN` (so that a
    measured state a little off the prediction, e.g. after a late command in real time,
    still verifies at the controller), proved again under the true limits; else (a target
    too close to the steady boundary, or no plan) under the true limits."""
    p = params
    if p.u_max - p.u_min > 4 * PLAN_MARGIN and \
            steady_margin(p, np.asarray([target]))[0] > 2 * PLAN_MARGIN:
        tight = dataclasses.replace(p, u_min=p.u_min + PLAN_MARGIN, u_max=p.u_max - PLAN_MARGIN)
        plan = plan_transition(tight, target, x0, gain, ts=ts, reference=ref, suggest=False)
        if plan.status in ('direct', 'planned'):
            cert = plan_certificate(p, plan.segments, x0, gain, ts,
                                    fallback_steps=plan.certificate.fallback_steps)
            if cert.verified:
                return dataclasses.replace(
                    plan, certificate=cert, params=p,
                    reason=plan.reason.split('; ')[0] + f' (planned with a {PLAN_MARGIN:g} V '
                    f'margin to both limits); {cert.reason}')
    return plan_transition(p, target, x0, gain, ts=ts, reference=ref)


def model_plan_from(params, gain, ts: float, target, x0, ref, model: dict):
    """A plan under a non-nominal plant model (a plant box, a delay): ``plan_transition``
    with the certificate keywords ``model`` (``uncertainty``, ``delay``, ``envelope``,
    ``noise``, ``x0_box``: the set the state at the start can be in), from ``x0`` with ``ref``
    in force (with a delay the command in force is taken as the one holding ``x0``, as a
    single setpoint's certificate takes it: no reference is passed). The search proposes
    plans under a margin (:data:`inv_certificate.plan._MODEL_SLACKS`), the model's proof
    decides; no tightening of the limits (the proof covers the set, not a point)."""
    return plan_transition(params, target, x0, gain, ts=ts,
                           reference=None if model.get('delay') else ref, suggest=False,
                           **model)


@dataclasses.dataclass(frozen=True)
class PlanSearch:
    """A plan found in time (:func:`plan_in_time`): ``plan`` from ``x0``, the state
    predicted at ``start`` (the step its step 0 switches at); ``model``: the certificate
    keywords it was proved under (empty: the nominal proof from the exact ``x0``);
    ``attempts``: plans made (the start moved ``attempts - 1`` times)."""

    plan: object
    x0: np.ndarray
    start: int
    model: dict = dataclasses.field(default_factory=dict)
    attempts: int = 1


def plan_in_time(params, gain, ts: float, target, start: int, *, latest_step: int,
                 lead_steps: int, predict, ref_at, model_at=None, expected_s: float = 0.0):
    """A :class:`PlanSearch` ready before its start, or why not (a str); never raises.

    ``predict(step)`` is the state predicted at ``step``, ``ref_at(step)`` the setpoint
    in force there (the admission's, read only). Planning may take
    :data:`PLAN_LEAD_FRACTION` of the lead from ``latest_step`` (the latest measurement)
    to ``start``; when it takes longer the start moves later and the plan is made again
    from there, up to :data:`PLAN_RETRIES` times. ``model_at(step)``: under a plant box or a
    delay, ``(x0, model)``, the state and the certificate keywords of a certificate
    switching at ``step`` (the admission's :meth:`~inv_admission.admission.Admission.
    start_state` and assumptions); the plan is then :func:`model_plan_from` (a plan under
    a box takes about 0.5-1.5 s). ``expected_s``: the time (s) a plan is expected to take
    (the admission's latest under the model): the first start is then at least the lead plus
    four times that after the latest measurement, as a late first attempt would move it.
    """
    t0 = time.perf_counter()
    if expected_s > 0.0:
        start = max(start, latest_step + lead_steps + 4 * math.ceil(expected_s / ts))

    def make(at):
        if model_at is None:
            x = predict(at)
            return plan_from(params, gain, ts, target, x, ref_at(at - 1)), x, {}
        x, model = model_at(at)
        return model_plan_from(params, gain, ts, target, x, ref_at(at - 1), model), x, model

    try:
        plan, x0, model = make(start)
        attempts = 1
        for _ in range(PLAN_RETRIES):
            spent = time.perf_counter() - t0          # wall time since the request came
            if spent <= PLAN_LEAD_FRACTION * (start - latest_step) * ts:
                break
            # not ready in time: start later (the lead plus four times the time spent so
            # far, so that half of it covers a new plan as long as all before), plan again
            start = max(start, latest_step + lead_steps + 4 * math.ceil(spent / ts))
            plan, x0, model = make(start)
            attempts += 1
        else:
            spent = time.perf_counter() - t0
            if spent > PLAN_LEAD_FRACTION * (start - latest_step) * ts:
                return (f'planning took {spent * 1e3:.1f} ms in all, longer than '
                        f'the lead allows after {PLAN_RETRIES} later starts; retry')
    except CertificateError as exc:
        return f'cannot plan: {exc}'
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001  a planner failure is no plan: refuse, with what
        return f'cannot plan: {type(exc).__name__}: {exc}'
    return PlanSearch(plan, np.asarray(x0, dtype=float), start, model, attempts)


@dataclasses.dataclass(frozen=True)
class PlanDecision:
    """What a plan request decides (:func:`decide`); the admission applies it (the
    certificate id, the schedule).

    ``segments``: ``((steps after the start, (P, Q)), ...)`` to schedule when admitted
    (and not a dry run); ``is_plan``: they are a plan's switches (a later request cancels
    them from its own start on). ``refusal``: not empty, the request is refused with it.
    """

    admitted: bool = False
    certificate: object = None
    segments: tuple = ()
    is_plan: bool = False
    error: str = ''
    suggestion: tuple | None = None
    refusal: str = ''


def decide(found: PlanSearch, one, params, gain, ts: float, target, mode: str) -> PlanDecision:
    """The decision on ``found`` (:func:`plan_in_time`) for a target whose one step from
    the first start was not admitted (``one``, its certificate); never raises a
    :class:`CertificateError` (a refusal then)."""
    plan, x0 = found.plan, found.x0
    if plan.status == 'direct' and plan.admitted:
        # one step from the (moved) start: the ordinary one-step certificate, one entry
        # (under the model the plan was proved under, from the same set)
        try:
            c1 = certify(params, target, x0, gain, ts=ts, mode=mode, **found.model)
        except CertificateError as exc:
            return PlanDecision(refusal=f'cannot certify: {exc}')
        if c1.admitted:
            return PlanDecision(admitted=True, certificate=c1, segments=((0, tuple(target)),))
    if plan.status in ('direct', 'planned') and plan.admitted:
        note = f'one step is not admitted ({one.reason}); {plan.reason.split("; ")[0]}'
        segments = tuple((int(s), (float(v[0]), float(v[1]))) for s, v in plan.segments)
        return PlanDecision(admitted=True, certificate=plan.certificate, segments=segments,
                            is_plan=True, error=note)
    if plan.status == 'unreachable':
        sug = plan.suggestion
        return PlanDecision(certificate=plan.certificate, error=plan.reason,
                            suggestion=None if sug is None else tuple(sug.target))
    # not_found (or a planned result that did not verify): the one-step certificate
    return PlanDecision(certificate=plan.certificate or one, error=plan.reason)


@dataclasses.dataclass(frozen=True)
class ShareProof:
    """A fleet share proved from the state predicted at a fixed switch step
    (:func:`share_at`).

    ``status``: ``'direct'`` (``certificate`` the one-step Certificate, ``plan`` None),
    ``'planned'`` (``plan`` the Plan, ``certificate`` its verified PlanCertificate), else
    the planner's status (``'unreachable'``, ``'not_found'``) or ``''`` with ``reason``
    saying why there is no proof. ``x0``: the predicted state at the switch (W, var).
    """

    status: str
    certificate: object = None
    plan: object = None
    x0: tuple = (0.0, 0.0)
    reason: str = ''

    @property
    def ok(self) -> bool:
        return self.status in ('direct', 'planned')


def certify_share(adm, target, start: int, mode: str):
    """The certificate of ``target`` switching at ``start`` under everything ``adm`` (an
    :class:`~inv_admission.admission.Admission`) proves a request under, as its
    ``request`` does: in a loop mode from its state at the switch (the set every plant of
    a box can be in) with its envelope, sensor noise, prediction box and plant model
    (:meth:`~inv_admission.admission.Admission.model_at`); otherwise from the predicted
    state alone. Raises CertificateError as ``certify`` does."""
    cfg = adm.cfg
    if mode not in LOOP_MODES:
        return certify(cfg.params, target, adm.predict(start), adm.gain, ts=cfg.ts, mode=mode)
    x0, model = adm.model_at(start)
    return certify(cfg.params, target, x0, adm.gain, ts=cfg.ts, mode=mode, **model)


def share_at(adm, p_ref, q_ref, mode: str, start: int, *, plan: bool) -> ShareProof:
    """Prove ``[p_ref, q_ref]`` from the state predicted at the given ``start`` step (a
    fleet reservation's switch step; :mod:`inv_admission.reservation`); never raises.

    One step first (mode ``mode``; under the admission's plant box or delay, the robust
    certificate); when that is not admitted and ``plan`` is asked, the same planner path
    as a ``request_setpoint`` with ``plan = true`` (:func:`plan_from`: the plan from the
    state predicted at ``start``, with the reference in force at ``start - 1`` as the
    route's start; under a plant box, a delay or sensor noise :func:`model_plan_from` from
    the set the state can be in at ``start`` under every assumption, as the one step,
    :meth:`~inv_admission.admission.Admission.model_at`). The start does not move
    (the dispatcher chose the switch for every inverter): a plan that is not ready
    before the switch is caught at COMMIT (too late).
    """
    cfg = adm.cfg
    target = (float(p_ref), float(q_ref))
    x0 = adm.predict(start)
    xt = (float(x0[0]), float(x0[1]))
    model = getattr(adm, 'model_kw', {}) if mode in LOOP_MODES else {}   # a box, a delay
    try:
        one = certify_share(adm, target, start, mode)
    except CertificateError as exc:
        return ShareProof('', x0=xt, reason=f'cannot certify: {exc}')
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001  a solver failure is no certificate
        return ShareProof('', x0=xt, reason=f'cannot certify: {type(exc).__name__}: {exc}')
    if one.admitted:
        return ShareProof('direct', certificate=one, x0=xt)
    if not plan:
        return ShareProof('', certificate=one, x0=xt, reason=one.reason)
    if mode not in LOOP_MODES:
        return ShareProof('', certificate=one, x0=xt, reason=(
            f'plans are proved for the loop that runs (mode {" or ".join(LOOP_MODES)}), '
            f'not in mode {mode!r}'))
    try:
        ref = adm.ref_at(int(start) - 1)
        if model or not adm.noise.is_zero:   # from the set the state can be in, every assumption
            xm, kw = adm.model_at(start)
            pl = model_plan_from(cfg.params, adm.gain, cfg.ts, target, xm, ref, kw)
        else:
            pl = plan_from(cfg.params, adm.gain, cfg.ts, target, x0, ref)
    except CertificateError as exc:
        return ShareProof('', certificate=one, x0=xt, reason=f'cannot plan: {exc}')
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001  a planner failure is no plan
        return ShareProof('', certificate=one, x0=xt,
                          reason=f'cannot plan: {type(exc).__name__}: {exc}')
    if pl.status == 'planned' and pl.admitted:
        return ShareProof('planned', certificate=pl.certificate, plan=pl, x0=xt,
                          reason=f'one step is not admitted ({one.reason}); '
                                 f'{pl.reason.split("; ")[0]}')
    return ShareProof(pl.status if pl.status != 'direct' else '',
                      certificate=pl.certificate or one, x0=xt,
                      reason=f'one step is not admitted ({one.reason}); no plan: {pl.reason}')


def recheck_plan(adm, plan, x0, start: int):
    """The exact proof of ``plan``'s segments from ``x0`` (the state predicted now at its
    start) with the admission's plant, gain and ``ts``; a plan proved under a plant box, a
    delay or sensor noise is proved again as it was found, from the set the state at
    ``start`` can be in under every assumption (:meth:`~inv_admission.admission.Admission.
    model_at`) (:func:`inv_certificate.plan.plan_certificate`); (certificate, None) when it
    verifies, else (certificate or None, why not). Never raises."""
    cfg = adm.cfg
    pc = plan.certificate
    model = {}
    try:
        if (getattr(pc, 'uncertainty', None) is not None or getattr(pc, 'delay', 0)
                or getattr(pc, 'noise', None)):
            x0, model = adm.model_at(start)
        cert = plan_certificate(cfg.params, plan.segments, x0, adm.gain, cfg.ts,
                                fallback_steps=getattr(plan.certificate, 'fallback_steps', 0),
                                **model)
    except CertificateError as exc:
        return None, f'cannot re-verify the plan: {exc}'
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001
        return None, f'cannot re-verify the plan: {type(exc).__name__}: {exc}'
    if not cert.verified:
        return cert, f'the plan no longer verifies: {cert.reason}'
    return cert, None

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

from inv_certificate.certificate import CertificateError, certify

__all__ = ['request_plan', 'share_at', 'ShareProof', 'recheck_plan', 'PLAN_LEAD_FRACTION',
           'PLAN_RETRIES', 'PLAN_MARGIN']

#: Planning may take at most this fraction of the lead (wall time) before the start moves.
PLAN_LEAD_FRACTION = 0.5
#: Plans are searched under limits tightened by this much (V), then proved under the true
#: limits: the controller's re-verification then tolerates small deviations of the state.
PLAN_MARGIN = 0.02
#: Times the start moves later (and the plan is made again) before the request is refused.
PLAN_RETRIES = 4


def _plan_from(adm, target, start):
    """Plan from the state predicted at ``start``: first under limits tightened by
    :data:`PLAN_MARGIN` (so that a measured state a little off the prediction, e.g. after
    a late command in real time, still verifies at the controller), proved again under
    the true limits; else (a target too close to the steady boundary, or no plan) under
    the true limits."""
    from inv_certificate.plan import plan_certificate, plan_transition, steady_margin
    cfg = adm.cfg
    p = cfg.params
    x0 = adm.predict(start)
    ref = adm.ref_at(start - 1)
    if p.u_max - p.u_min > 4 * PLAN_MARGIN and \
            steady_margin(p, np.asarray([target]))[0] > 2 * PLAN_MARGIN:
        tight = dataclasses.replace(p, u_min=p.u_min + PLAN_MARGIN, u_max=p.u_max - PLAN_MARGIN)
        plan = plan_transition(tight, target, x0, adm.gain, ts=cfg.ts, reference=ref,
                               suggest=False)
        if plan.status in ('direct', 'planned'):
            cert = plan_certificate(p, plan.segments, x0, adm.gain, cfg.ts,
                                    fallback_steps=plan.certificate.fallback_steps)
            if cert.verified:
                return dataclasses.replace(
                    plan, certificate=cert, params=p,
                    reason=plan.reason.split('; ')[0] + f' (planned with a {PLAN_MARGIN:g} V '
                    f'margin to both limits); {cert.reason}'), x0
    plan = plan_transition(p, target, x0, adm.gain, ts=cfg.ts, reference=ref)
    return plan, x0


def request_plan(adm, p_ref, q_ref, mode: str, dry_run: bool, now_s: float):
    """The answer to a plan request (an :class:`inv_admission.admission.Outcome`).

    ``adm`` is the :class:`~inv_admission.admission.Admission` (``check_request``
    already passed). Never raises: a failure of the planner is a refusal with
    what failed.
    """
    from inv_admission.admission import SOUND_MODES, Outcome
    if mode not in SOUND_MODES:
        return adm._refuse(f'plans are proved for the loop that runs (mode '
                           f'{" or ".join(SOUND_MODES)}), not in mode {mode!r}')
    cfg = adm.cfg
    lt = adm.latest
    target = (float(p_ref), float(q_ref))
    start = adm.next_start()
    x0 = adm.predict(start)
    try:
        one = certify(cfg.params, target, x0, adm.gain, ts=cfg.ts, mode=mode)
    except CertificateError as exc:
        return adm._refuse(f'cannot certify: {exc}')
    if one.admitted:                   # one step: the ordinary setpoint
        out = adm.request(p_ref, q_ref, mode, dry_run, now_s, plan=False)
        return _with(out, plan_status='direct' if out.admitted else '')
    t0 = time.perf_counter()
    try:
        plan, x0 = _plan_from(adm, target, start)
        for _ in range(PLAN_RETRIES):
            spent = time.perf_counter() - t0          # wall time since the request came
            if spent <= PLAN_LEAD_FRACTION * (start - lt.step) * cfg.ts:
                break
            # not ready in time: start later (the lead plus four times the time spent so
            # far, so that half of it covers a new plan as long as all before), plan again
            start = max(start, lt.step + cfg.lead_steps + 4 * math.ceil(spent / cfg.ts))
            plan, x0 = _plan_from(adm, target, start)
        else:
            spent = time.perf_counter() - t0
            if spent > PLAN_LEAD_FRACTION * (start - lt.step) * cfg.ts:
                return adm._refuse(f'planning took {spent * 1e3:.1f} ms in all, longer than '
                                   f'the lead allows after {PLAN_RETRIES} later starts; retry')
    except CertificateError as exc:
        return adm._refuse(f'cannot plan: {exc}')
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001  a planner failure is no plan: refuse, with what
        return adm._refuse(f'cannot plan: {type(exc).__name__}: {exc}')
    adm.seq += 1
    cid = f'{adm.id_prefix}-{adm.seq:06d}'
    common = dict(refused=False, certificate_id=cid, start_step=start, run_id=lt.run_id,
                  plan=plan, plan_status=plan.status)
    if plan.status == 'direct' and plan.admitted:
        # one step from the (moved) start: the ordinary one-step certificate, one entry
        try:
            c1 = certify(cfg.params, target, x0, adm.gain, ts=cfg.ts, mode=mode)
        except CertificateError as exc:
            return adm._refuse(f'cannot certify: {exc}')
        if c1.admitted:
            scheduled = not dry_run
            if scheduled:
                adm.cancel_plans_from(start)
                adm.schedule.entries.append((start, target, cid))
            return Outcome(admitted=True, scheduled=scheduled, certificate=c1, **common)
    if plan.status in ('direct', 'planned') and plan.admitted:
        scheduled = not dry_run
        if scheduled:
            adm.cancel_plans_from(start)
            for s, v in plan.segments:
                adm.schedule.entries.append((start + int(s), (float(v[0]), float(v[1])), cid))
            adm.plans[cid] = start
        note = f'one step is not admitted ({one.reason}); {plan.reason.split("; ")[0]}'
        return Outcome(admitted=True, scheduled=scheduled, certificate=plan.certificate,
                       error=note, **common)
    if plan.status == 'unreachable':
        sug = plan.suggestion
        return Outcome(admitted=False, scheduled=False, certificate=plan.certificate,
                       error=plan.reason, suggestion=None if sug is None else tuple(sug.target),
                       **common)
    # not_found (or a planned result that did not verify): the one-step certificate
    return Outcome(admitted=False, scheduled=False, certificate=plan.certificate or one,
                   error=plan.reason, **common)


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


def share_at(adm, p_ref, q_ref, mode: str, start: int, *, plan: bool) -> ShareProof:
    """Prove ``[p_ref, q_ref]`` from the state predicted at the given ``start`` step (a
    fleet reservation's switch step; :mod:`inv_admission.reservation`); never raises.

    One step first (mode ``mode``); when that is not admitted and ``plan`` is asked,
    the same planner path as a ``request_setpoint`` with ``plan = true``
    (:func:`_plan_from`: the plan from the state predicted at ``start``, with the
    reference in force at ``start - 1`` as the route's start). The start does not move
    (the dispatcher chose the switch for every inverter): a plan that is not ready
    before the switch is caught at COMMIT (too late).
    """
    cfg = adm.cfg
    target = (float(p_ref), float(q_ref))
    x0 = adm.predict(start)
    xt = (float(x0[0]), float(x0[1]))
    try:
        one = certify(cfg.params, target, x0, adm.gain, ts=cfg.ts, mode=mode)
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
    from inv_admission.admission import SOUND_MODES
    if mode not in SOUND_MODES:
        return ShareProof('', certificate=one, x0=xt, reason=(
            f'plans are proved for the loop that runs (mode {" or ".join(SOUND_MODES)}), '
            f'not in mode {mode!r}'))
    try:
        pl, _x = _plan_from(adm, target, int(start))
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


def recheck_plan(adm, plan, x0):
    """The exact proof of ``plan``'s segments from ``x0`` (the state predicted now at its
    start) with the admission's plant, gain and ``ts``
    (:func:`inv_certificate.plan.plan_certificate`); (certificate, None) when it verifies,
    else (certificate or None, why not). Never raises."""
    from inv_certificate.plan import plan_certificate
    cfg = adm.cfg
    try:
        cert = plan_certificate(cfg.params, plan.segments, x0, adm.gain, cfg.ts,
                                fallback_steps=getattr(plan.certificate, 'fallback_steps', 0))
    except CertificateError as exc:
        return None, f'cannot re-verify the plan: {exc}'
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001
        return None, f'cannot re-verify the plan: {type(exc).__name__}: {exc}'
    if not cert.verified:
        return cert, f'the plan no longer verifies: {cert.reason}'
    return cert, None


def _with(out, **changes):
    from dataclasses import replace
    return replace(out, **changes)

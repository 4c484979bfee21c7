"""The audit's re-proofs of the controller's own rules (ROS-free, over decoded data).

What the controller decided at run time, re-derived from the recording alone: the steps
at which a plan's switches took effect (:func:`plan_schedule`), the proof of a plan from
the recorded state at its start and every switch (:func:`plan_recertify`), the
controller's proved fallback plan (:func:`fallback_id`, :func:`rederive_fallback`) and a
setpoint applied later than planned (:func:`late_application`; a device's write: re-proved
over its write window from the recorded poll, :mod:`inv_certificate.window`, under a
computation delay from the command in force of that poll, :func:`delayed_write`). Used by
:func:`inv_bag.audit.audit`.
"""

from __future__ import annotations

import bisect

import numpy as np

from inv_certificate.certificate import CertificateError, certify
from inv_certificate.envelope import GridEnvelope
from inv_certificate.plan import fallback_plan, plan_certificate
from inv_certificate.window import CommandInForce, certify_window, window_envelope

from inv_bag.recertify import proved_under

__all__ = ['delayed_decisions', 'delayed_write', 'fallback_id', 'late_application', 'plan_recertify',
           'plan_schedule', 'poll_of', 'poll_windows', 'rederive_fallback']

#: Tolerance (V) on the worst-case U bounds of a delayed write re-proved (as recertify's).
BOUND_TOL = 1e-6
#: Relative tolerance on the box of states (centre, half widths) a delayed write is proved
#: from: the same inputs give the same box (a message round trip is exact).
BOX_TOL = 1e-9


def fallback_id(ack) -> str:
    """The id of the controller's fallback plan this ack starts ('' if none): a plan stopped
    (or a restart) whose reason says a fallback plan runs."""
    reason = str(ack.get('reason', ''))
    if 'fallback plan of' not in reason:
        return ''
    cid = str(ack['id'])
    if ack.get('plan_phase') == 'stopped':
        return cid.split('/')[0] + '/fallback'
    if ack.get('plan_phase') == 'started' and ack.get('accepted') and cid.endswith('/fallback'):
        return cid
    return ''


def rederive_fallback(run, ack, fid, rid, k, mi, m, params, gain, hold_ref, entries, seen):
    """``[(step, P_ref, Q_ref)]`` of the fallback ``fid`` started at step ``k``, or a note why
    it could not be re-derived."""
    cert = ack.get('certificate')
    ts = float(cert.ts) if cert is not None else None
    if ts is None:
        ts = next((float(d['certificate'].ts) for d in run.decisions if d.get('certificate')),
                  None)
    i = mi.get((rid, k))
    if params is None or gain is None or ts is None or i is None:
        return (f'{fid}: the fallback plan started at step {k} could not be re-derived (no '
                'plant parameters, gain, period or recorded measurement of that step)')
    if ack.get('plan_phase') == 'started':          # after a restart: to the hold setpoint
        ref = (float(hold_ref[0]), float(hold_ref[1]))
    else:                                            # the reference in force before the stop
        ref = (float(hold_ref[0]), float(hold_ref[1]))
        for s_, p_, q_, cid_, _g in entries:
            if s_ < k and not cid_.startswith('gain-change-'):
                ref = (p_, q_)
    x = (float(m['p'][i]), float(m['q'][i]))
    try:
        fb = fallback_plan(params, x, gain, ts=ts, hold=ref)
    except CertificateError as exc:
        return f'{fid}: the fallback plan started at step {k} could not be re-derived: {exc}'
    if fb.status not in ('direct', 'planned'):
        return (f'{fid}: the fallback plan started at step {k} could not be re-derived: '
                f'{fb.reason}')
    end = next((int(b['step']) for b in run.acks if str(b['id']) == fid and int(b['run_id'])
                == rid and b.get('plan_phase') == 'stopped' and int(b['step']) > k), None)
    sched = plan_schedule(k, fb.segments, seen, end)
    return [(s_, float(fb.segments[j][1][0]), float(fb.segments[j][1][1])) for j, s_ in sched]


def plan_schedule(start: int, segments, steps_seen, end=None) -> list:
    """The switches of a plan as the controller takes them: ``[(segment, step)]``.

    Segment 0 at ``start``; segment j is due ``s_j - s_{j-1}`` steps after the previous
    switch and takes effect at the first step >= its due step in ``steps_seen`` (sorted:
    the steps the controller computed a command for); a switch at or after ``end`` (the
    step of the plan's stop) never happens.
    """
    out = [(0, int(start))]
    at = int(start)
    for j in range(1, len(segments)):
        due = at + int(segments[j][0]) - int(segments[j - 1][0])
        i = bisect.bisect_left(steps_seen, due)
        if i >= len(steps_seen):
            break
        k = int(steps_seen[i])
        if end is not None and k >= end:
            break
        out.append((j, k))
        at = k
    return out


def plan_recertify(ack, segments, sched, mi, m, params, gain, only_start=False) -> str:
    """'' if the plan of ``ack`` verifies (``plan_certificate``, exact, trajectory, tail and
    holds) from the recorded measurement at its start and at every switch of ``sched``
    (the remaining segments re-based there, the controller's rule), else why not."""
    cert = ack.get('certificate')
    if cert is None or params is None or gain is None or not segments:
        return 'no re-verification certificate (or plan) recorded with the acknowledgement'
    kw = proved_under(cert)              # its assumptions and the plant model it proved
    kw.pop('x0_box', None)
    if kw.get('noise') is not None:
        kw['x0_box'] = (kw['noise'].p, kw['noise'].q)
    for j, k in (sched[:1] if only_start else sched):
        i = mi.get((int(ack['run_id']), int(k)))
        if i is None:
            return f'no recorded measurement of step {k} (segment {j}) to re-certify from'
        x = (float(m['p'][i]), float(m['q'][i]))
        s0 = int(segments[j][0])
        rest = tuple((int(s) - s0, (float(v[0]), float(v[1]))) for s, v in segments[j:])
        try:
            c = plan_certificate(params, rest, x, gain, float(cert.ts), **kw)
        except CertificateError as exc:
            return f'segment {j} at step {k}: cannot be re-certified: {exc}'
        if not c.verified:
            return (f'segment {j} at step {k}: the remaining plan does not verify from the '
                    f'recorded state [{x[0]:.3f}, {x[1]:.3f}]: {c.reason}')
    return ''


def poll_windows(windows) -> dict:
    """``(run_id, step) -> [write_window message, ...]`` of each poll (recorded order):
    :attr:`inv_bag.bagdata.RunData.windows` indexed for :func:`delayed_write`."""
    out: dict = {}
    for w in windows or ():
        out.setdefault((int(w['run_id']), int(w['step'])), []).append(w)
    return out


def poll_of(m, cert, before_ns=None):
    """Row index of the recorded measurement a device's certificate (a write window) was
    proved from: the latest, recorded at or before ``before_ns``, whose P, Q are the window's
    state and whose V_G is the envelope's measured one (exact: the same float64 values);
    None if there is none (or ``cert`` has no window)."""
    win = getattr(cert, 'window', None)
    if win is None:
        return None
    env = getattr(cert, 'envelope', None)
    sel = (np.asarray(m.get('p', []), dtype=float) == float(win[1][0])) \
        & (np.asarray(m.get('q', []), dtype=float) == float(win[1][1]))
    if env:
        sel &= np.asarray(m.get('vg', []), dtype=float) == float(env[0])
    if before_ns is not None:
        sel &= np.asarray(m.get('log_ns', []), dtype=np.int64) <= int(before_ns)
    at = np.flatnonzero(sel)
    return int(at[-1]) if len(at) else None


def late_application(ack, step, mi, m, params, gain, polls=None) -> str:
    """'' if a setpoint applied at ``step`` (later than planned) is certified from the recorded
    measurement of that step (mode sampled, the recorded certificate's assumptions and plant
    model), else why not. A device's write under a delay: :func:`delayed_write` (``polls``:
    :func:`poll_windows` of the recorded write_window messages)."""
    cert = ack.get('certificate')
    if cert is None or params is None or gain is None:
        return 'no re-verification certificate recorded with the acknowledgement'
    if ack.get('plan_phase'):
        return 'a plan applied late is not re-checked by the audit'
    i = mi.get((int(ack['run_id']), int(step)))
    if i is None:
        return f'no recorded measurement of step {step} to re-certify from'
    x = (float(m['p'][i]), float(m['q'][i]))
    win = getattr(cert, 'window', None)
    if win is not None and int(getattr(cert, 'delay', 0) or 0):
        return delayed_write(cert, int(ack['run_id']), int(step), x, float(m['vg'][i]),
                             params, gain, polls or {})
    try:
        if win is None:
            c = certify(params, tuple(cert.x_ref), x, gain, ts=cert.ts, mode='sampled',
                        **proved_under(cert))
        else:                  # a device's write: the window from the recorded poll
            steps, _x, ref, quant = win
            kw = {k: v for k, v in proved_under(cert).items() if k not in ('x0_box', 'noise')}
            env = kw.get('envelope')
            if env is not None:        # recorded widened by the window: as measured
                kw['envelope'] = GridEnvelope(env.vg_measured, env.rate,
                                              env.steps_since_measurement - int(steps),
                                              env.measurement_error)
            c = certify_window(params, tuple(cert.x_ref), x, ref, gain, ts=cert.ts,
                               steps=int(steps), quantisation=quant, mode='sampled', **kw)
    except CertificateError as exc:
        return f'cannot be re-certified from the state of step {step}: {exc}'
    return '' if c.admitted else f'not certified from the state of step {step}: {c.reason}'


def delayed_write(cert, run_id: int, step: int, x, vg: float, params, gain, polls) -> str:
    """'' if a device's write under one period of delay re-proves from the recording, else
    why not (a sentence).

    The write's certificate ``cert`` (the driver's re-verification, its window ``W``) is
    proved again as the driver and the admission node prove it
    (:func:`inv_certificate.window.certify_window` with ``delay=1``): from the recorded
    measurement ``x`` of the poll of session ``step`` and, from the recorded write_window
    message of that poll (``polls``: :func:`poll_windows`), the command in force (its state,
    its reference, both within the message's quantisation), the reference 704 held (None:
    the command's own) and the quantisation; the grid envelope measured at that poll (V_G
    ``vg``, the rate and the error the certificate states: the bag does not record the
    device file). It must admit from the recorded box of states (:data:`BOX_TOL`) with the
    recorded worst-case U bounds (:data:`BOUND_TOL`),
    over a window no shorter than the one the driver measured at that poll. A write without
    the write_window message of its poll, or one without the command in force, is not
    re-proved: said so (the state alone does not determine the delayed loop).
    """
    msgs = polls.get((int(run_id), int(step)), ())
    if not msgs:
        return (f'no recorded write_window message of the poll of step {step} (run {run_id}): '
                'under a delay the write is proved from the command in force of that poll, '
                'which the bag does not hold (record write_window); not re-proved')
    held = [w for w in msgs if w.get('command') is not None]
    if not held:
        return (f'the recorded write_window message of the poll of step {step} carries no '
                'command in force: the write under a delay cannot be re-proved from the '
                'state alone')
    w = held[0]
    steps, _x, _ref, _quant = cert.window
    measured = min(int(v['window_steps']) for v in msgs)
    if int(steps) < measured:
        return (f'proved over a window of {int(steps)} periods, the driver measured '
                f'{measured} at the poll of step {step}')
    kw = {k: v for k, v in proved_under(cert).items()
          if k not in ('x0_box', 'noise', 'envelope', 'delay')}
    env = proved_under(cert).get('envelope')
    if env is None:
        return 'its certificate states no grid envelope, which a delay needs'
    q = tuple(float(v) for v in w['quantisation'])
    command = CommandInForce(tuple(w['command'][0]), tuple(w['command'][1]), q)
    measured_env = GridEnvelope(float(vg), env.rate, 0, env.measurement_error)
    try:
        c = certify_window(params, tuple(cert.x_ref), x, w['reference'], gain, ts=cert.ts,
                           steps=int(steps), quantisation=q, mode='sampled',
                           envelope=measured_env, delay=1, command=command, **kw)
    except CertificateError as exc:
        return (f'cannot be re-proved from the poll of step {step} and its command in force: '
                f'{exc}')
    if not c.admitted:
        return (f'not certified from the poll of step {step} and its command in force: '
                f'{c.reason}')
    for name, a, b in (('box centre', cert.x0, c.x0), ('box half widths', cert.x0_box,
                                                       c.x0_box)):
        a, b = tuple(map(float, a or (0.0, 0.0))), tuple(map(float, b or (0.0, 0.0)))
        if any(not abs(u - v) <= BOX_TOL * (1.0 + abs(v)) for u, v in zip(a, b)):
            return (f're-proved from the poll of step {step} and its command in force, the '
                    f'box of states has {name} [{b[0]:.6f}, {b[1]:.6f}], the write\'s '
                    f'certificate [{a[0]:.6f}, {a[1]:.6f}]: not the proof of that poll')
    for name in ('u_min_worst', 'u_max_worst'):
        a, b = float(getattr(cert, name)), float(getattr(c, name))
        if not abs(a - b) <= BOUND_TOL:
            return (f're-proved from the poll of step {step} and its command in force, {name} '
                    f'{b:.9f} V, the write\'s certificate says {a:.9f} V (|diff| '
                    f'{abs(a - b):.3g} V > {BOUND_TOL:g} V): not the proof of that poll')
    if window_envelope(measured_env, int(steps), 1) != env:
        return (f'its certificate\'s grid envelope {tuple(cert.envelope)} is not the one measured '
                f'at the poll of step {step} (V_G {vg:.6f} V) taken over its window')
    return ''


def delayed_decisions(decisions, m, params, gain, polls) -> tuple:
    """``(checked, failures)``: every scheduled decision of a delayed device (a delayed
    certificate with a write window) re-proved as the admission node proved it
    (:func:`delayed_write`) from its poll (:func:`poll_of`, recorded before the decision) and
    that poll's write_window message; a failure names the certificate and why."""
    checked, failures = 0, []
    for d in decisions:
        c = d.get('certificate')
        if not (d.get('scheduled') and getattr(c, 'window', None) is not None
                and getattr(c, 'delay', 0)):
            continue
        checked += 1
        i = poll_of(m, c, d.get('log_ns'))
        why = ("no recorded measurement of its window's state and V_G (the poll it was proved "
               'from)') if i is None else \
            delayed_write(c, int(m['run_id'][i]), int(m['step'][i]),
                          (float(m['p'][i]), float(m['q'][i])), float(m['vg'][i]), params,
                          gain, polls)
        if why:
            failures.append(f'{d.get("cert_id", "")}: {why}')
    return checked, failures

"""The audit of a recorded run (ROS-free, over decoded data).

(Over 600 lines on purpose: its checks read one recorded run through the same indexes and
each other's results, in the order the report lists them; the re-proofs are
:mod:`inv_bag.reproof`.)

Input is a :class:`inv_bag.bagdata.RunData` (decoded with ``mcap_ros2``, see
:func:`inv_bag.bagdata.load_run`); nothing here trusts the nodes' code paths
beyond the shared model and law of ``inv_core`` and the certificate.

* :func:`audit`: from the recorded measurements, commands, acknowledgements and
  truth:

  1. no step run under an admitted setpoint saw a violation, by the simulator's
     truth topic and, independently, by the true U of the command each step really
     applied: U = |u_j| / V_G(k) from the recorded command j and the measured V_G of
     step k, where j is the command the simulator held at step k (j = k on time; in
     real time a late command leaves an older j in force: those steps are counted
     apart as outside the proof, since no certificate mode models a late command, and
     their true U is still checked against the limits). A failure names the step, the
     limit crossed, the command applied and the certificate;
  2. every command is the control law ``inv_core.control_input`` with the
     recorded gain, the setpoint in force (from the controller's accepted
     acknowledgements, not from the command itself) and the measurement of its
     step (1e-6 relative);
  3. every applied setpoint took effect at its certificate's ``start_step``, or, applied
     later, is certified from the recorded measurement of the step it took effect (a
     plan: ``plan_certificate`` of the whole plan from there), the controller's rule; a
     device's write under a delay: always, from its poll's recorded write_window
     (:func:`inv_bag.reproof.delayed_write`; without it a failure); 5. so is each of its
     scheduled decisions, from its poll (:func:`inv_bag.reproof.delayed_decisions`);
  4. every started plan: the remaining plan re-proved (``plan_certificate``, exact,
     holds included) from the recorded measurement at its start and at every switch,
     the switches placed by the controller's rule (:func:`plan_schedule`: a switch due
     at a step the controller did not compute takes effect at the next one it did).

  Steps whose measured V_G lies outside the certified bounds [vg_min, vg_max]
  break the certificate's premise: violations there are reported apart
  (``outside_bounds``) and do not fail the audit.

Each check is one function (``_check_truth``, ``_applied_commands``, ``_check_law``,
``_check_start_steps``, ``_check_plans``) over the decoded run and the setpoint in force
per step (``_setpoints_in_force``); the re-proofs of the controller's own rules (plan
switches, fallback plans, late applications) are :mod:`inv_bag.reproof`, the
re-certification of the recorded decisions :mod:`inv_bag.recertify`.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from inv_certificate.envelope import assumptions_of
from inv_core import PlantParams, control_input

from inv_bag.reproof import (delayed_decisions, fallback_id, late_application, plan_recertify,
                             plan_schedule, poll_of, poll_windows, rederive_fallback)

__all__ = ['Check', 'AuditReport', 'audit', 'envelope_flags']


# --------------------------------------------------------------------------- audit

@dataclass
class Check:
    """One audit check: how many items it covered and what failed (sentences)."""

    name: str
    checked: int = 0
    failures: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


@dataclass
class AuditReport:
    checks: dict = field(default_factory=dict)      # name -> Check
    notes: list = field(default_factory=list)       # informative, do not fail
    outside_bounds: int = 0                         # admitted steps with V_G outside bounds
    outside_bounds_violations: int = 0
    applied_on_time: int = 0                        # truth steps that applied their own command
    late_steps: int = 0                             # ... an older one (outside the proof)
    late_max: int = 0                               # the latest, steps
    timing: str = ''                                # the simulator's timing policy ('' unknown)
    max_failures_shown: int = 10

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks.values())

    def check(self, name: str) -> Check:
        return self.checks.setdefault(name, Check(name))

    def lines(self) -> list[str]:
        out = ['audit:']
        for c in self.checks.values():
            out.append(f'  {c.name}: {c.checked} checked, {len(c.failures)} failures '
                       f'{"OK" if c.ok else "FAIL"}')
            for f in c.failures[:self.max_failures_shown]:
                out.append(f'      {f}')
            if len(c.failures) > self.max_failures_shown:
                out.append(f'      ... and {len(c.failures) - self.max_failures_shown} more')
        if self.applied_on_time or self.late_steps:
            out.append(f'  applied commands: {self.applied_on_time} steps on time (inside the '
                       f'proof), {self.late_steps} late (an older command held; outside the '
                       f'proof{f", late by up to {self.late_max} steps" if self.late_steps else ""}'
                       '); every one checked against the limits above')
        if self.timing:
            out.append(f'  simulator timing: {self.timing} ' + (
                '(each step waits for its own command: the loop the certificates prove)'
                if self.timing == 'wait' else
                '(a command a period late is held: a loop for studying late controllers; its '
                'late steps are outside the proof by choice)'))
        if self.outside_bounds:
            out.append(f'  warning: {self.outside_bounds} steps under admitted setpoints had the '
                       f'measured V_G outside the certified bounds ({self.outside_bounds_violations} '
                       'of them violated the limits): the certificates do not cover them')
        for n in self.notes:
            out.append(f'  note: {n}')
        out.append(f'audit: {"PASSED" if self.ok else "FAILED"}')
        return out

    def __str__(self) -> str:
        return '\n'.join(self.lines())


def _index(cols: dict) -> dict:
    """(run_id, step) -> row index (the last row wins: lockstep resends are identical)."""
    return {(int(r), int(s)): i for i, (r, s) in enumerate(zip(cols.get('run_id', ()),
                                                                   cols.get('step', ())))}


def _recorded_setup(run, params, gain):
    """Plant parameters and gain from the recorded certificates (unless given)."""
    certs = [d['certificate'] for d in run.decisions if d.get('certificate')]
    certs += [a['certificate'] for a in run.acks if a.get('certificate')]
    if params is None and certs:
        params = certs[0].params
    if gain is None and certs:
        gain = np.asarray(certs[0].gain, dtype=float).reshape(2, 2)
    return params, gain


def _sim_delay(run) -> int:
    """The simulator's computation delay (periods) from its recorded ``/diagnostics`` (the
    ``delay`` of its ``real time`` and ``plant`` statuses); 0 when none says 1 (or they
    disagree: then a delayed command counts as late, the stricter reading)."""
    vals = {str(d['values'].get('delay')) for d in getattr(run, 'diagnostics', ())
            if d['name'].endswith(('/sim: real time', '/sim: plant'))
            and d['values'].get('delay') is not None}
    return 1 if vals == {'1'} else 0


def _applied_commands(rep, m, c, t, mi, params, u_lo, u_hi, rtol, lag: int = 0) -> None:
    """Per truth step: which recorded command the simulator applied, and its true U.

    In lockstep the simulator applies the command of the step's own measurement; in
    real time it applies, at each tick, the latest command it has received (zero-order
    hold), which is an older one when the command of the step arrived late. The applied
    command of truth step k is the newest recorded command j <= k of the same run whose
    ``|u_j| / V_G(k)`` (V_G(k) from the recorded measurement of step k) reproduces the
    truth's U within ``rtol`` and whose certificate id matches. j = k: on time, inside
    the proof. j < k: late by k - j steps, a loop no certificate mode models, counted
    apart as outside the proof. ``lag`` (the simulator's computation delay, 0 or 1): the
    command of step k - lag is the one on time (with a delay the command of step k acts
    over step k + 1, the loop ``delay=1`` proves; over the first step the command that held
    the state before, which is not a recorded command). Either way the true U must lie within the limits under an
    admitted setpoint (failures name the step, the limit, the command and the
    certificate); a truth step that no recorded command reproduces is a failure.
    """
    chk = rep.check('true U of every applied command (from truth, commands, measurements)')
    by_run: dict = {}           # run_id -> (sorted steps, row indexes)
    for i, (r, s_) in enumerate(zip(c.get('run_id', ()), c.get('step', ()))):
        by_run.setdefault(int(r), []).append((int(s_), i))
    for r in by_run:
        rows = sorted(by_run[r])
        by_run[r] = ([s_ for s_, _ in rows], [i for _, i in rows])
    late_steps = 0
    late_max = 0
    late_violations = 0
    on_time = 0
    for i in range(len(t.get('step', ()))):
        run_id, step = int(t['run_id'][i]), int(t['step'][i])
        where = f'run {run_id} step {step}'
        jm = mi.get((run_id, step))
        vg = float(m['vg'][jm]) if jm is not None else float(t['vg'][i])
        u_true = float(t['u_mag'][i])
        cert = t['cert'][i]
        steps, rows = by_run.get(run_id, ([], []))
        if step < lag:                   # the command in force before the run's first
            chk.checked += 1
            on_time += 1
            continue
        pos = bisect.bisect_right(steps, step - lag) - 1
        found = None
        while pos >= 0:
            ci = rows[pos]
            u = math.hypot(float(c['u_p'][ci]), float(c['u_q'][ci])) / vg if vg > 0 \
                else math.inf
            if c['cert'][ci] == cert and math.isclose(u, u_true, rel_tol=rtol):
                found = (steps[pos], u)
                break
            pos -= 1
        chk.checked += 1
        if found is None:
            chk.failures.append(
                f'{where}: the simulator applied U = {u_true:.6f} V (V_G = {vg:.4f} V, '
                f'certificate {cert or "none"}) but no recorded command of this run up to '
                'this step gives that U: the command it applied is not in the recording')
            continue
        j, u = found
        late = step - lag - j
        if late:
            late_steps += 1
            late_max = max(late_max, late)
        else:
            on_time += 1
        if cert == '':
            continue                     # hold before any certificate: no promise made
        lo = u_lo if u_lo is not None else float(t['u_min'][i])
        hi = u_hi if u_hi is not None else float(t['u_max'][i])
        if params is not None and not (params.vg_min <= vg <= params.vg_max):
            continue                     # premise broken: counted by the truth check
        if not lo <= u <= hi:
            late_violations += int(late > 0)
            which = (f'upper limit u_max = {hi:g} V' if u > hi
                     else f'lower limit u_min = {lo:g} V')
            how = (f'the command of step {j}, late by {late} steps (outside the proof)'
                   if late else 'its own command (on time)')
            chk.failures.append(
                f'{where}: true U = {u:.6f} V crosses the {which} (by {abs(u - (hi if u > hi else lo)):.6f} V) '
                f'with V_G = {vg:.4f} V; applied {how}; certificate {cert}')
    rep.applied_on_time = on_time
    rep.late_steps = late_steps
    rep.late_max = late_max
    if late_steps:
        rep.notes.append(
            f'{late_steps} of {late_steps + on_time} steps applied an older command (the '
            f"step's own command arrived after the simulator's tick; late by up to "
            f'{late_max} steps): outside the proof, since no certificate mode models a late '
            f'command; their true U was checked against the limits: {late_violations} '
            'violations')


def _timing_policy(rep, run) -> None:
    """The simulator's timing policy from its recorded ``/diagnostics`` (``timing``); with
    ``wait`` no step may have applied an older command."""
    policies = {d['values'].get('timing') for d in getattr(run, 'diagnostics', ())
                if d['name'].endswith('/sim: real time')} - {None}
    rep.timing = ', '.join(sorted(policies))
    if policies == {'wait'}:
        chk = rep.check('timing wait: every step applied its own command')
        chk.checked = rep.applied_on_time + rep.late_steps
        if rep.late_steps:
            chk.failures.append(f'{rep.late_steps} steps applied an older command although the '
                                'simulator recorded timing: wait')


def _recorded_hold(cmd):
    """The hold setpoint the commands before any certificate served (``None``: no such
    command). The bag does not record the controller's ``hold_ref`` parameter (a fleet's
    inverters each have their own); its commands of no certificate carry it."""
    for i, cid in enumerate(cmd.get('cert', ())):
        if cid == '':
            return (float(cmd['p_ref'][i]), float(cmd['q_ref'][i]))
    return None


@dataclass
class _Recorded:
    """What every check of :func:`audit` reads: the run's columns, their (run_id, step)
    indexes, the plant, gain and hold setpoint, the tolerance."""

    run: object
    params: object
    gain: object
    hold_ref: tuple
    rtol: float

    def __post_init__(self) -> None:
        self.m, self.c, self.t = self.run.meas, self.run.cmd, self.run.truth
        self.mi = _index(self.m)
        self.ci = _index(self.c)
        # a SunSpec driver's write_window messages per poll (a device's bag; none otherwise)
        self.polls = poll_windows(getattr(self.run, 'windows', ()))


@dataclass
class _InForce:
    """The setpoint in force at every step, from the controller's accepted acknowledgements
    (and its re-derived fallback plans), not from the commands themselves.

    ``entries``: run_id -> sorted [(applied step, P, Q, certificate id, gain)];
    ``schedules``: (run_id, certificate id) -> [(segment, step it took effect)] of every
    started plan; ``plan_segs``: certificate id -> its segments; ``seen``: run_id -> the
    sorted steps the controller computed a command for.
    """

    rec: _Recorded
    entries: dict
    schedules: dict
    plan_segs: dict
    seen: dict

    def at(self, run_id: int, step: int):
        """(P_ref, Q_ref, certificate id, gain) in force at ``step`` of run ``run_id``."""
        hold = self.rec.hold_ref
        ref = (float(hold[0]), float(hold[1]), '', self.rec.gain)
        for s, p, q, cid, g in self.entries.get(run_id, ()):
            if s <= step:
                # a controller gain change (its ack id 'gain-change-N') changes K only
                ref = (ref[0], ref[1], ref[2], g) if cid.startswith('gain-change-') \
                    else (p, q, cid, g)
        return ref


def audit(run, *, rtol: float = 1e-6, hold_ref=None, params: PlantParams | None = None,
          gain=None) -> AuditReport:
    """Audit a decoded run (see the module docstring): one function per check, in order.

    Parameters
    ----------
    run : RunData
    rtol : float
        Relative tolerance of the law and U comparisons.
    hold_ref : (float, float), optional
        Setpoint in force before any accepted one and after a simulator restart
        (the controller's ``hold_ref``; W, var). Default: the setpoint the first recorded
        command of no certificate serves (said in a note), else (0, 0).
    params, gain : optional
        Plant parameters and K; default: those of the recorded certificates.
    """
    rep = AuditReport()
    params, gain = _recorded_setup(run, params, gain)
    if hold_ref is None:
        hold_ref = _recorded_hold(run.cmd) or (0.0, 0.0)
        if tuple(hold_ref) != (0.0, 0.0):
            rep.notes.append(f'hold setpoint [{hold_ref[0]:g}, {hold_ref[1]:g}] (before any '
                             'certificate) as the first such command serves it: the bag does '
                             "not record the controller's hold_ref")
    rec = _Recorded(run, params, gain, hold_ref, rtol)
    if params is None:
        rep.notes.append('no certificate in the bag: plant parameters and gain unknown, the '
                         'law check used the truth topic\'s limits only')
    in_force = _setpoints_in_force(rep, rec)
    _check_truth(rep, rec)                                   # 1. the truth topic
    _applied_commands(rep, rec.m, rec.c, rec.t, rec.mi, params,    # 1b. what really happened
                      params.u_min if params is not None else None,
                      params.u_max if params is not None else None, rtol,
                      _sim_delay(run))
    _timing_policy(rep, run)
    _check_law(rep, rec, in_force)                           # 2. the control law
    acks = _check_start_steps(rep, rec, in_force)            # 3. applied at start_step
    _check_plans(rep, rec, in_force)                         # 4. plans re-proved
    n, fails = delayed_decisions(run.decisions, rec.m, params, gain, rec.polls)
    if n:                                                    # 5. a delayed device's proofs
        chk = rep.check("a delayed device's decisions re-proved from their poll's write_window")
        chk.checked, chk.failures = n, fails
    _note_foreign_setpoints(rep, run, acks)
    return rep


def _setpoints_in_force(rep, rec: _Recorded) -> _InForce:
    """The setpoint in force per step, from the controller's accepted acknowledgements; the
    controller's fallback plans re-derived (a note says why one could not be)."""
    run, gain = rec.run, rec.gain
    entries: dict = {}      # run_id -> sorted [(applied_step, p, q, cert_id, gain)]
    plan_segs = {sp['cert_id']: tuple(sp.get('segments') or ()) for sp in run.setpoints}
    stopped = {(int(a['run_id']), str(a['id'])): int(a['step']) for a in run.acks
               if a.get('plan_phase') == 'stopped'}
    seen: dict = {}         # run_id -> sorted steps the controller computed a command for
    for r, k in zip(rec.c.get('run_id', ()), rec.c.get('step', ())):
        seen.setdefault(int(r), []).append(int(k))
    for v in seen.values():
        v.sort()
    schedules = {}          # (run_id, cert_id) -> [(segment, step it took effect)]
    for a in run.acks:
        if a['accepted']:
            g = a['certificate'].gain if a.get('certificate') else gain
            rid, cid = int(a['run_id']), str(a['id'])
            segs = plan_segs.get(cid, ())
            if a.get('plan_phase') == 'started' and segs:
                # a plan: each segment from its switch by the controller's rule (a switch
                # takes effect at the first step >= its due step the controller computed a
                # command for; the rest of the plan is then re-based there), up to its stop
                end = stopped.get((rid, cid))
                sched = plan_schedule(int(a['step']), segs, seen.get(rid, ()), end)
                schedules[(rid, cid)] = sched
                for i, k in sched:
                    p, q = segs[i][1]
                    entries.setdefault(rid, []).append((k, float(p), float(q), cid, g))
                continue
            if a.get('plan_phase') == 'completed':
                continue                  # the last segment, already in force from the plan
            if fallback_id(a):
                continue                  # the controller's own fallback plan: below
            entries.setdefault(rid, []).append(
                (int(a['step']), float(a['p']), float(a['q']), cid, g))
    for v in entries.values():
        v.sort(key=lambda e: e[0])
    # the controller's proved fallback (its stop rule, docs/plans.md): not on the setpoint
    # topic, so re-derived here from the recorded state at the step it started and the
    # reference in force then, as the controller derives it (fallback_plan is deterministic)
    for a in run.acks:
        fid = fallback_id(a)
        if not fid:
            continue
        rid, k = int(a['run_id']), int(a['step'])
        got = rederive_fallback(run, a, fid, rid, k, rec.mi, rec.m, rec.params, gain,
                                 rec.hold_ref, entries.get(rid, ()), seen.get(rid, ()))
        if isinstance(got, str):
            rep.notes.append(got)
            continue
        for step_, p_, q_ in got:
            entries.setdefault(rid, []).append((step_, p_, q_, fid, gain))
        entries[rid].sort(key=lambda e: e[0])
    return _InForce(rec, entries, schedules, plan_segs, seen)


def _check_truth(rep, rec: _Recorded) -> None:
    """1. The simulator's truth topic: no violation under an admitted setpoint (steps with
    V_G outside the certified bounds counted apart)."""
    t, params = rec.t, rec.params
    chk = rep.check('truth topic: no violation under admitted setpoints')
    for i in range(len(t.get('step', ()))):
        if t['cert'][i] == '':
            continue
        chk.checked += 1
        viol = bool(t['violation'][i]) or not (t['u_min'][i] <= t['u_mag'][i] <= t['u_max'][i])
        vg = float(t['vg'][i])
        outside = params is not None and not (params.vg_min <= vg <= params.vg_max)
        if outside:
            rep.outside_bounds += 1
            rep.outside_bounds_violations += int(viol)
        elif viol:
            chk.failures.append(f'run {t["run_id"][i]} step {t["step"][i]}: U = {t["u_mag"][i]:.6f} V '
                                f'outside [{t["u_min"][i]:g}, {t["u_max"][i]:g}] V with V_G = '
                                f'{vg:.4f} V under {t["cert"][i]}')


def _check_law(rep, rec: _Recorded, in_force: _InForce) -> None:
    """2. Every command: its own U field is |u|/V_G of its measurement, it serves the
    setpoint in force, and it is the control law from its measurement."""
    m, c, mi, params, rtol = rec.m, rec.c, rec.mi, rec.params, rec.rtol
    chk_law = rep.check('commands match the control law')
    chk_claim = rep.check("each command's own U field = |u|/V_G of its measurement")
    missing = 0
    for i in range(len(c.get('step', ()))):
        key = (int(c['run_id'][i]), int(c['step'][i]))
        j = mi.get(key)
        if j is None:
            missing += 1
            continue
        vg = float(m['vg'][j])
        u_p, u_q = float(c['u_p'][i]), float(c['u_q'][i])
        where = f'run {key[0]} step {key[1]}'
        chk_claim.checked += 1
        u_mag = math.hypot(u_p, u_q) / vg if vg > 0 else math.inf
        if not math.isclose(u_mag, float(c['u_mag'][i]), rel_tol=rtol):
            chk_claim.failures.append(f'{where}: |u|/V_G = {u_mag:.9f} V, the command says '
                                      f'{float(c["u_mag"][i]):.9f} V')
        p_ref, q_ref, cid, g = in_force.at(*key)
        # the law
        if c['cert'][i] != cid or not (math.isclose(c['p_ref'][i], p_ref, rel_tol=1e-12, abs_tol=1e-9)
                                       and math.isclose(c['q_ref'][i], q_ref, rel_tol=1e-12,
                                                        abs_tol=1e-9)):
            chk_law.checked += 1
            chk_law.failures.append(
                f'{where}: the command serves [{c["p_ref"][i]:g}, {c["q_ref"][i]:g}] '
                f'({c["cert"][i] or "hold"}), the setpoint in force is [{p_ref:g}, {q_ref:g}] '
                f'({cid or "hold"})')
            continue
        if params is None or g is None:
            continue
        chk_law.checked += 1
        u = control_input(params, (float(m['p'][j]), float(m['q'][j])), (p_ref, q_ref),
                          vg * vg, g)
        err = math.hypot(u_p - u[0], u_q - u[1])
        if err > rtol * math.hypot(u[0], u[1]):
            chk_law.failures.append(f'{where}: command u = ({u_p:.6f}, {u_q:.6f}) V^2, the law '
                                    f'gives ({u[0]:.6f}, {u[1]:.6f}) V^2 (|diff| {err:.3g})')
    if missing:
        rep.notes.append(f'{missing} commands have no recorded measurement of their step '
                         '(not checked)')


def _check_start_steps(rep, rec: _Recorded, in_force: _InForce) -> dict:
    """3. Every scheduled setpoint took effect at its certificate's start_step, or, applied
    later, is certified from the recorded measurement of the step it took effect. Returns
    the first acknowledgement of every id (for :func:`_note_foreign_setpoints`)."""
    run, m, c, ci, mi = rec.run, rec.m, rec.c, rec.ci, rec.mi
    params, gain = rec.params, rec.gain
    chk_s = rep.check('applied setpoints took effect at their start_step')
    acks = {}
    for a in run.acks:
        acks.setdefault(a['id'], a)
    sp_run = {sp['cert_id']: sp['run_id'] for sp in run.setpoints if sp.get('certificate')}
    last_step = {}
    for r, s in zip(m.get('run_id', ()), m.get('step', ())):
        last_step[int(r)] = max(last_step.get(int(r), -1), int(s))
    for d in run.decisions:
        if not d.get('scheduled') or not d.get('certificate'):
            continue
        cid, start = d.get('cert_id', ''), int(d.get('start_step', -1))
        chk_s.checked += 1
        a = acks.get(cid)
        if a is None:
            rid = sp_run.get(cid)
            if rid is not None and last_step.get(int(rid), -1) < start:
                rep.notes.append(f'{cid}: the recording ends before its start_step {start}')
            else:
                chk_s.failures.append(f'{cid} (start_step {start}): no acknowledgement from the '
                                      'controller recorded')
            continue
        if not a['accepted']:
            rep.notes.append(f'{cid} (start_step {start}) was refused by the controller: '
                             f'{a["reason"]}')
            continue
        if a.get('plan_phase') and int(a['step']) != start:
            why = plan_recertify(a, in_force.plan_segs.get(cid, ()),
                                  in_force.schedules.get((int(a['run_id']), cid), ()),
                                  mi, m, params, gain, only_start=True)
            if why:
                chk_s.failures.append(f'{cid}: plan planned for step {start}, started at step '
                                      f'{a["step"]}: {why}')
            else:
                rep.notes.append(f'{cid}: plan planned for step {start}, started late at step '
                                 f'{a["step"]}; re-certified here from the recorded '
                                 'measurement of that step: verified')
            continue
        cert = a.get('certificate')
        if getattr(cert, 'window', None) is not None and getattr(cert, 'delay', 0):
            # a device's write under a delay: re-proved from its poll and the command in force
            why = late_application(a, int(a['step']), mi, m, params, gain, rec.polls)
            (chk_s.failures if why else rep.notes).append(
                f'{cid}: a device write under a delay, re-verified from the poll of step '
                f'{a["step"]}: ' + (why or f're-proved here over its window of {cert.window[0]} '
                                    'periods from the recorded poll and its command in force '
                                    '(write_window): admitted, the same worst-case U'))
            continue
        if int(a['step']) != start:
            # applied late: the controller re-verified it from its measured state then; inside
            # the proof if a re-certification from the recorded measurement admits it too
            why = late_application(a, int(a['step']), mi, m, params, gain, rec.polls)
            if why:
                chk_s.failures.append(f'{cid}: planned for step {start}, applied at step '
                                      f'{a["step"]}: {why}')
            else:
                rep.notes.append(f'{cid}: planned for step {start}, applied late at step '
                                 f'{a["step"]}; re-certified here from the recorded '
                                 'measurement of that step: admitted')
            continue
        rid = int(a['run_id'])
        for step, want in ((start - 1, False), (start, True)):
            i = ci.get((rid, step))
            if i is not None and (c['cert'][i] == cid) != want:
                chk_s.failures.append(f'{cid}: the command of step {step} '
                                      f'{"does not carry" if want else "already carries"} it')
    return acks


def _check_plans(rep, rec: _Recorded, in_force: _InForce) -> None:
    """4. Every started plan: the remaining plan re-proved from the recorded measurement
    at its start and at every switch (only when the run has plans)."""
    if not in_force.schedules:
        return
    chk_p = rep.check('plans re-certified from the recorded state at their start and '
                      'every switch')
    for a in rec.run.acks:
        if not (a['accepted'] and a.get('plan_phase') == 'started'):
            continue
        key = (int(a['run_id']), str(a['id']))
        sched = in_force.schedules.get(key, ())
        chk_p.checked += len(sched)
        why = plan_recertify(a, in_force.plan_segs.get(key[1], ()), sched, rec.mi, rec.m,
                              rec.params, rec.gain)
        if why:
            chk_p.failures.append(f'{key[1]}: {why}')


def _note_foreign_setpoints(rep, run, acks: dict) -> None:
    """A note for setpoints on the topic that no recorded decision made (and how many of
    them the controller accepted after its own re-verification)."""
    known = {d['cert_id'] for d in run.decisions if d.get('certificate')}
    foreign = [sp for sp in run.setpoints if sp['cert_id'] not in known]
    if foreign:
        acc = [sp for sp in foreign if acks.get(sp['cert_id'], {}).get('accepted')]
        rep.notes.append(f'{len(foreign)} setpoints on /inverter/setpoint match no recorded '
                         f'decision; the controller accepted {len(acc)} of them after '
                         're-verifying them itself')


# --------------------------------------------------------------------------- grid envelope

def envelope_flags(run, *, tol: float = 1e-9) -> list:
    """Ids of the scheduled certificates whose grid envelope the recorded V_G broke.

    Recomputed from the bag alone, as the admission node's grid monitor does it
    (``inv_admission.grid_monitor``): for each scheduled decision whose certificate
    states an envelope ``(vg_measured, rate, j, e)`` and switches at ``start_step``, every
    recorded measurement of step ``s`` in ``[start_step - j, start_step + box_step)`` must
    satisfy ``|V_G - vg_measured| <= e + rate (s - start_step + j) ts + e + tol`` (the
    second ``e``: the error of that measurement itself). A device's certificate (a write
    window, ``j = W``) is anchored at its poll instead: the latest recorded measurement of
    its window's state and V_G before the decision. In order of decision.
    """
    meas = run.meas
    steps = np.asarray(meas.get('step', []), dtype=np.int64)
    vgs = np.asarray(meas.get('vg', []), dtype=float)
    flagged = []
    for d in run.decisions:
        c = d.get('certificate')
        if not d.get('scheduled') or c is None or not getattr(c, 'envelope', None):
            continue
        env = assumptions_of(c)['envelope']
        start = int(d['start_step'])
        at = poll_of(meas, c, d.get('log_ns'))           # a device: at its poll
        start = start if at is None else int(steps[at]) + env.steps_since_measurement
        measured = start - env.steps_since_measurement
        box = start + env.box_step(c.params, float(c.ts))
        sel = (steps >= measured) & (steps < box)
        hw = env.measurement_error + env.rate * ((steps[sel] - measured) * float(c.ts))
        if np.any(np.abs(vgs[sel] - env.vg_measured) > hw + env.measurement_error + tol):
            flagged.append(str(d.get('cert_id', '')))
    return flagged

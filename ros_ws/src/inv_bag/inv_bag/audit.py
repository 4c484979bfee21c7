"""Re-certification and audit of a recorded run (ROS-free, over decoded data).

Input is a :class:`inv_bag.bagdata.RunData` (decoded with ``mcap_ros2``, see
:func:`inv_bag.bagdata.load_run`); nothing here trusts the nodes' code paths
beyond the shared model and law of ``inv_core`` and the certificate.

* :func:`recertify`: every recorded admission decision (``/inverter/decisions``)
  run through :func:`inv_certificate.certificate.certify` again, with the
  certificate's own x0, x_ref, gain, period, plant parameters and mode; the
  decision and the worst-case U range must agree (1e-6 V), and the certificate
  must be for the setpoint that was requested.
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
     plan: ``plan_certificate`` of the whole plan from there), the controller's rule;
  4. every started plan: the remaining plan re-proved (``plan_certificate``, exact,
     holds included) from the recorded measurement at its start and at every switch,
     the switches placed by the controller's rule (:func:`plan_schedule`: a switch due
     at a step the controller did not compute takes effect at the next one it did).

  Steps whose measured V_G lies outside the certified bounds [vg_min, vg_max]
  break the certificate's premise: violations there are reported apart
  (``outside_bounds``) and do not fail the audit.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from inv_core import PlantParams, control_input

__all__ = ['RecertifyItem', 'RecertifyReport', 'recertify', 'Check', 'AuditReport', 'audit',
           'envelope_flags', 'plan_schedule']

#: Modes whose admission is applied by the suite (see inv_admission.admission.SOUND_MODES).
_SOUND = ('sampled',)


def _same(a, b, tol: float) -> bool:
    a, b = float(a), float(b)
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= tol


# --------------------------------------------------------------------------- recertify

@dataclass(frozen=True)
class RecertifyItem:
    """One recorded decision and its re-certification."""

    seq: int
    request: tuple            # (P_ref, Q_ref) requested
    mode: str
    cert_id: str
    recorded_admitted: bool
    recorded_range: tuple     # (u_min_worst, u_max_worst), V
    admitted: bool | None     # re-certification (None: it raised)
    u_range: tuple | None
    problems: tuple           # sentences; empty = match

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class RecertifyReport:
    items: list = field(default_factory=list)
    refused: list = field(default_factory=list)     # (seq, request, error): no certificate
    tol: float = 1e-6

    @property
    def mismatches(self) -> list:
        return [i for i in self.items if not i.ok]

    @property
    def ok(self) -> bool:
        return not self.mismatches

    def lines(self) -> list[str]:
        out = [f'recertify: {len(self.items)} certified decisions re-run, '
               f'{len(self.mismatches)} mismatches (tolerance {self.tol:g} V); '
               f'{len(self.refused)} refused requests carry no certificate']
        for i in self.items:
            rec = f'[{i.recorded_range[0]:.6f}, {i.recorded_range[1]:.6f}]'
            new = '-' if i.u_range is None else f'[{i.u_range[0]:.6f}, {i.u_range[1]:.6f}]'
            word = {True: 'admitted', False: 'rejected', None: 'error'}
            out.append(f'  #{i.seq:<4d} [{i.request[0]:9.2f}, {i.request[1]:9.2f}] {i.mode:10s} '
                       f'recorded {word[i.recorded_admitted]:8s} {rec}  re-run '
                       f'{word[i.admitted]:8s} {new}  {"OK" if i.ok else "MISMATCH"}')
            for p in i.problems:
                out.append(f'          {p}')
        for seq, req, err in self.refused:
            out.append(f'  #{seq:<4d} [{req[0]:9.2f}, {req[1]:9.2f}] refused: {err}')
        out.append(f'recertify: {"PASSED" if self.ok else "FAILED"}')
        return out

    def __str__(self) -> str:
        return '\n'.join(self.lines())


def recertify(decisions, *, tol: float = 1e-6) -> RecertifyReport:
    """Re-run every recorded decision's certificate (see the module docstring).

    Parameters
    ----------
    decisions : list of dict
        ``RunData.decisions`` (each with ``certificate``, an inv_certificate.Certificate).
    tol : float
        Tolerance on the worst-case U bounds, V.
    """
    from inv_certificate.certificate import CertificateError, certify
    from inv_certificate.envelope import assumptions_of

    rep = RecertifyReport(tol=tol)
    for d in decisions:
        req = (float(d['p']), float(d['q']))
        c = d.get('certificate')
        if d.get('refused') or not c:
            rep.refused.append((int(d['seq']), req, d.get('error', '')))
            continue
        problems = []
        rec_adm = bool(c.admitted)
        rec_rng = (float(c.u_min_worst), float(c.u_max_worst))
        if bool(d.get('admitted')) != rec_adm:
            problems.append(f'the decision says admitted={bool(d.get("admitted"))} but its '
                            f'certificate says {rec_adm}')
        x_ref = list(c.x_ref) if len(c.x_ref) == 2 else [math.nan, math.nan]
        if not all(_same(a, b, 1e-9 * max(1.0, abs(b))) for a, b in zip(x_ref, req)):
            problems.append(f'the certificate is for setpoint {list(x_ref)}, the request was '
                            f'{list(req)}')
        if d.get('scheduled') and not (rec_adm and c.mode in _SOUND and not d.get('dry_run')):
            problems.append('scheduled although its certificate is no admission proof '
                            f'(admitted={rec_adm}, mode={c.mode!r}, '
                            f'dry_run={d.get("dry_run")})')
        adm, rng = None, None
        segs = tuple(d.get('segments') or ())
        try:
            if d.get('plan_status') == 'planned' and segs:
                # a plan's certificate is re-checked as a plan: trajectory, tail and holds
                from inv_certificate.plan import plan_certificate
                cert = plan_certificate(c.params, segs, c.x0, c.gain, float(c.ts),
                                        **assumptions_of(c))
                if tuple(segs[-1][1]) != tuple(x_ref):
                    problems.append(f'the plan ends at {list(segs[-1][1])}, its certificate is '
                                    f'for {list(x_ref)}')
                adm = bool(cert.verified)
            else:
                cert = certify(c.params, x_ref, c.x0, c.gain, ts=float(c.ts), mode=c.mode,
                               **assumptions_of(c))   # the grid envelope / noise it states
                adm = bool(cert.admitted)
            rng = (float(cert.u_min_worst), float(cert.u_max_worst))
        except (CertificateError, ValueError, KeyError, TypeError) as exc:
            problems.append(f're-certification failed: {exc}')
        if adm is not None:
            if adm != rec_adm:
                problems.append(f'decision differs: recorded {"admitted" if rec_adm else "rejected"}, '
                                f're-certified {"admitted" if adm else "rejected"}')
            for name, a, b in (('u_min_worst', rec_rng[0], rng[0]),
                               ('u_max_worst', rec_rng[1], rng[1])):
                if not _same(a, b, tol):
                    problems.append(f'{name} differs: recorded {a:.9f} V, re-certified {b:.9f} V '
                                    f'(|diff| {abs(a - b):.3g} V > {tol:g} V)')
        rep.items.append(RecertifyItem(int(d['seq']), req, str(c.mode),
                                       str(d.get('cert_id', '')), rec_adm, rec_rng, adm, rng,
                                       tuple(problems)))
    return rep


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


def _applied_commands(rep, m, c, t, mi, params, u_lo, u_hi, rtol) -> None:
    """Per truth step: which recorded command the simulator applied, and its true U.

    In lockstep the simulator applies the command of the step's own measurement; in
    real time it applies, at each tick, the latest command it has received (zero-order
    hold), which is an older one when the command of the step arrived late. The applied
    command of truth step k is the newest recorded command j <= k of the same run whose
    ``|u_j| / V_G(k)`` (V_G(k) from the recorded measurement of step k) reproduces the
    truth's U within ``rtol`` and whose certificate id matches. j = k: on time, inside
    the proof. j < k: late by k - j steps, a loop no certificate mode models, counted
    apart as outside the proof. Either way the true U must lie within the limits under an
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
        pos = bisect.bisect_right(steps, step) - 1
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
        late = step - j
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


def audit(run, *, rtol: float = 1e-6, hold_ref=None, params: PlantParams | None = None,
          gain=None) -> AuditReport:
    """Audit a decoded run (see the module docstring).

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
    m, c, t = run.meas, run.cmd, run.truth
    if hold_ref is None:
        hold_ref = _recorded_hold(c) or (0.0, 0.0)
        if tuple(hold_ref) != (0.0, 0.0):
            rep.notes.append(f'hold setpoint [{hold_ref[0]:g}, {hold_ref[1]:g}] (before any '
                             'certificate) as the first such command serves it: the bag does '
                             "not record the controller's hold_ref")
    mi = _index(m)
    ti = _index(t)
    ci = _index(c)
    if params is None:
        rep.notes.append('no certificate in the bag: plant parameters and gain unknown, the '
                         'law check used the truth topic\'s limits only')

    # -- setpoint in force, from the controller's accepted acknowledgements
    in_force: dict = {}     # run_id -> sorted [(applied_step, p, q, cert_id, gain)]
    plan_segs = {sp['cert_id']: tuple(sp.get('segments') or ()) for sp in run.setpoints}
    stopped = {(int(a['run_id']), str(a['id'])): int(a['step']) for a in run.acks
               if a.get('plan_phase') == 'stopped'}
    seen: dict = {}         # run_id -> sorted steps the controller computed a command for
    for r, k in zip(c.get('run_id', ()), c.get('step', ())):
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
                    in_force.setdefault(rid, []).append((k, float(p), float(q), cid, g))
                continue
            if a.get('plan_phase') == 'completed':
                continue                  # the last segment, already in force from the plan
            if _fallback_id(a):
                continue                  # the controller's own fallback plan: below
            in_force.setdefault(rid, []).append(
                (int(a['step']), float(a['p']), float(a['q']), cid, g))
    for v in in_force.values():
        v.sort(key=lambda e: e[0])
    # the controller's proved fallback (its stop rule, docs/plans.md): not on the setpoint
    # topic, so re-derived here from the recorded state at the step it started and the
    # reference in force then, as the controller derives it (fallback_plan is deterministic)
    for a in run.acks:
        fid = _fallback_id(a)
        if not fid:
            continue
        rid, k = int(a['run_id']), int(a['step'])
        got = _rederive_fallback(run, a, fid, rid, k, mi, m, params, gain, hold_ref,
                                 in_force.get(rid, ()), seen.get(rid, ()))
        if isinstance(got, str):
            rep.notes.append(got)
            continue
        g = gain if gain is not None else None
        for step_, p_, q_ in got:
            in_force.setdefault(rid, []).append((step_, p_, q_, fid, g))
        in_force[rid].sort(key=lambda e: e[0])

    def setpoint_at(run_id: int, step: int):
        ref = (float(hold_ref[0]), float(hold_ref[1]), '', gain)
        for s, p, q, cid, g in in_force.get(run_id, ()):
            if s <= step:
                # a controller gain change (its ack id 'gain-change-N') changes K only
                ref = (ref[0], ref[1], ref[2], g) if cid.startswith('gain-change-') \
                    else (p, q, cid, g)
        return ref

    # -- 1. truth: no violation under an admitted setpoint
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

    # -- 1b. what really happened: the command each truth step applied, its true U
    u_lo = params.u_min if params is not None else None
    u_hi = params.u_max if params is not None else None
    _applied_commands(rep, m, c, t, mi, params, u_lo, u_hi, rtol)
    _timing_policy(rep, run)

    # -- 2. the control law, per command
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
        p_ref, q_ref, cid, g = setpoint_at(*key)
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

    # -- 3. applied setpoints took effect at their start_step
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
            why = _plan_recertify(a, plan_segs.get(cid, ()), schedules.get((int(a['run_id']),
                                                                               cid), ()),
                                  mi, m, params, gain, only_start=True)
            if why:
                chk_s.failures.append(f'{cid}: plan planned for step {start}, started at step '
                                      f'{a["step"]}: {why}')
            else:
                rep.notes.append(f'{cid}: plan planned for step {start}, started late at step '
                                 f'{a["step"]}; re-certified here from the recorded '
                                 'measurement of that step: verified')
            continue
        if int(a['step']) != start:
            # applied late (the setpoint reached the controller after its start step): the
            # controller re-verified it from its measured state at the step it applied it;
            # that is inside the proof if an independent re-certification from the recorded
            # measurement of that step admits it too
            why = _late_application(a, int(a['step']), mi, m, params, gain)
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
    # -- 4. plans: the remaining plan re-proved from the recorded state at every switch
    if schedules:
        chk_p = rep.check('plans re-certified from the recorded state at their start and '
                          'every switch')
        for a in run.acks:
            if not (a['accepted'] and a.get('plan_phase') == 'started'):
                continue
            key = (int(a['run_id']), str(a['id']))
            sched = schedules.get(key, ())
            chk_p.checked += len(sched)
            why = _plan_recertify(a, plan_segs.get(key[1], ()), sched, mi, m, params, gain)
            if why:
                chk_p.failures.append(f'{key[1]}: {why}')
    known = {d['cert_id'] for d in run.decisions if d.get('certificate')}
    foreign = [sp for sp in run.setpoints if sp['cert_id'] not in known]
    if foreign:
        acc = [sp for sp in foreign if acks.get(sp['cert_id'], {}).get('accepted')]
        rep.notes.append(f'{len(foreign)} setpoints on /inverter/setpoint match no recorded '
                         f'decision; the controller accepted {len(acc)} of them after '
                         're-verifying them itself')
    return rep


def _fallback_id(ack) -> str:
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


def _rederive_fallback(run, ack, fid, rid, k, mi, m, params, gain, hold_ref, entries, seen):
    """``[(step, P_ref, Q_ref)]`` of the fallback ``fid`` started at step ``k``, or a note why
    it could not be re-derived."""
    from inv_certificate.certificate import CertificateError
    from inv_certificate.plan import fallback_plan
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


def _plan_recertify(ack, segments, sched, mi, m, params, gain, only_start=False) -> str:
    """'' if the plan of ``ack`` verifies (``plan_certificate``, exact, trajectory, tail and
    holds) from the recorded measurement at its start and at every switch of ``sched``
    (the remaining segments re-based there, the controller's rule), else why not."""
    from inv_certificate.certificate import CertificateError
    from inv_certificate.envelope import assumptions_of
    from inv_certificate.plan import plan_certificate
    cert = ack.get('certificate')
    if cert is None or params is None or gain is None or not segments:
        return 'no re-verification certificate (or plan) recorded with the acknowledgement'
    kw = assumptions_of(cert)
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


def _late_application(ack, step, mi, m, params, gain) -> str:
    """'' if a setpoint applied at ``step`` (later than planned) is certified from the recorded
    measurement of that step (mode sampled, the recorded certificate's assumptions), else why
    not."""
    from inv_certificate.certificate import CertificateError, certify
    from inv_certificate.envelope import assumptions_of
    cert = ack.get('certificate')
    if cert is None or params is None or gain is None:
        return 'no re-verification certificate recorded with the acknowledgement'
    if ack.get('plan_phase'):
        return 'a plan applied late is not re-checked by the audit'
    i = mi.get((int(ack['run_id']), int(step)))
    if i is None:
        return f'no recorded measurement of step {step} to re-certify from'
    x = (float(m['p'][i]), float(m['q'][i]))
    try:
        c = certify(params, tuple(cert.x_ref), x, gain, ts=cert.ts, mode='sampled',
                    **assumptions_of(cert))
    except CertificateError as exc:
        return f'cannot be re-certified from the state of step {step}: {exc}'
    return '' if c.admitted else f'not certified from the state of step {step}: {c.reason}'


# --------------------------------------------------------------------------- grid envelope

def envelope_flags(run, *, tol: float = 1e-9) -> list:
    """Ids of the scheduled certificates whose grid envelope the recorded V_G broke.

    Recomputed from the bag alone, as the admission node's grid monitor does it
    (``inv_admission.grid_monitor``): for each scheduled decision whose certificate
    states an envelope ``(vg_measured, rate, j, e)`` and switches at ``start_step``, every
    recorded measurement of step ``s`` in ``[start_step - j, start_step + box_step)`` must
    satisfy ``|V_G - vg_measured| <= e + rate (s - start_step + j) ts + e + tol`` (the
    second ``e``: the error of that measurement itself). In order of decision.
    """
    from inv_certificate.envelope import assumptions_of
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
        measured = start - env.steps_since_measurement
        box = start + env.box_step(c.params, float(c.ts))
        sel = (steps >= measured) & (steps < box)
        hw = env.measurement_error + env.rate * ((steps[sel] - measured) * float(c.ts))
        if np.any(np.abs(vgs[sel] - env.vg_measured) > hw + env.measurement_error + tol):
            flagged.append(str(d.get('cert_id', '')))
    return flagged

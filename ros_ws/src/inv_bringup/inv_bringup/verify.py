"""Checks of a run against the ground truth (ROS-free).

* :func:`violation_summary`: from the recorded truth topic, the steps run under
  admitted setpoints and the violations among them (must be zero).
* :func:`replay_witness`: a rejection's witness replayed in the simulator core
  (:class:`inv_sim.simulator.Simulator`, the plant the node runs) with V_G held
  at the witness value, under the law of inv_core: the named limit must be
  crossed at the witness step, with the U the certificate predicted.
* :func:`verify_run`: the demo's verification (both of the above, plus every
  published message recorded and nothing recorded that the suite did not
  publish); PASSED only if every check holds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import math
from typing import Callable

import numpy as np

from inv_core import ControlLaw, PlantParams
from inv_bag.bagdata import load_run
from inv_sim.grid import GridProfileConfig
from inv_sim.simulator import Simulator

__all__ = ['ViolationSummary', 'violation_summary', 'WitnessReplay', 'replay_witness',
           'count_lines', 'verify_run']


@dataclass(frozen=True)
class ViolationSummary:
    steps_admitted: int        # truth steps whose command served an admitted setpoint
    violations_admitted: int   # ... of which U left [u_min, u_max]
    steps_hold: int            # steps under the hold setpoint (no certificate)
    violations_hold: int
    first_violation_step: int | None


def violation_summary(run) -> ViolationSummary:
    t = run.truth
    if len(t.get('step', ())) == 0:
        return ViolationSummary(0, 0, 0, 0, None)
    admitted = t['cert'] != ''
    viol = t['violation'] | (t['u_mag'] < t['u_min']) | (t['u_mag'] > t['u_max'])
    bad = np.flatnonzero(admitted & viol)
    return ViolationSummary(int(admitted.sum()), int(bad.size), int((~admitted).sum()),
                            int((~admitted & viol).sum()),
                            int(t['step'][bad[0]]) if bad.size else None)


@dataclass(frozen=True)
class WitnessReplay:
    step: int
    vg: float
    limit: str
    u_certificate: float      # U the certificate predicted, V
    u_simulated: float        # U the simulator produced, V
    violated: bool            # the named limit was crossed at that step


def replay_witness(cert: dict) -> WitnessReplay | None:
    """Replay ``cert['witness']`` (a certificate dict, see Certificate.to_dict): the law with
    the certificate's nominal plant, the simulated plant the witness's own (``plant``:
    R, L, omega of a robust certificate's witness; else the nominal one)."""

    w = cert.get('witness')
    if not w or w.get('step') is None or w['step'] < 0:
        return None
    params = PlantParams(**cert['params'])
    k = np.asarray(cert['gain'], dtype=float).reshape(2, 2)
    law = ControlLaw(params, k)             # the law computes with the nominal plant
    step, vg = int(w['step']), float(w['vg'])
    true = params                           # a robust certificate's witness: its own plant
    if w.get('plant'):
        r, l, om = (float(v) for v in w['plant'])
        true = dataclasses.replace(params, r=r, l=l, omega=om)
    sim = Simulator(true, float(cert['ts']), cert['x0'],
                    GridProfileConfig(kind='constant', vg=vg, hold=((step, vg),)))
    p_ref, q_ref = (float(v) for v in cert['x_ref'])
    truth = None
    for _ in range(step + 1):
        u_p, u_q = law(sim.p, sim.q, p_ref, q_ref, sim.vg * sim.vg)
        truth = sim.apply(u_p, u_q)
    crossed = truth.u_mag > params.u_max if w['limit'] == 'upper' else truth.u_mag < params.u_min
    return WitnessReplay(step, vg, w['limit'], float(w['u']), float(truth.u_mag), bool(crossed))


def count_lines(published: dict, recorded: dict) -> tuple[bool, list]:
    """(all equal, table lines) comparing messages published and recorded per topic.

    Fewer recorded than published is a loss; more recorded than published means the
    recorder took messages from a publisher outside this suite (another suite on the
    same ROS domain): both fail.
    """
    ok = True
    lines = [f'{"topic":26} {"published":>10} {"recorded":>10}']
    for t in sorted(set(published) | set(recorded)):
        n_pub, n_rec = published.get(t, 0), recorded.get(t, 0)
        if n_rec < n_pub:
            flag = f'   <-- LOST {n_pub - n_rec}'
        elif n_rec > n_pub:
            flag = (f'   <-- {n_rec - n_pub} EXTRA: recorded from a publisher outside this '
                    'suite (another suite on this ROS domain?)')
        else:
            flag = ''
        ok &= n_rec == n_pub
        lines.append(f'{t:26} {n_pub:10d} {n_rec:10d}{flag}')
    return ok, lines


def verify_run(run, rejections, published: dict | None = None, recorded: dict | None = None,
               *, log: Callable[[str], None] = print) -> bool:
    """The demo's verification of a recorded run; True when it PASSED.

    Parameters
    ----------
    run : inv_bag.bagdata.RunData
        The recorded run (its ``truth`` columns are used).
    rejections : iterable of (p, q, cert)
        Every rejected request: P_ref (W), Q_ref (var) and its certificate as a dict
        (:meth:`inv_certificate.Certificate.to_dict` layout).
    published, recorded : dict, optional
        Messages per topic published by the suite and recorded in the bag; when given,
        they must be equal.
    log : callable
        Where the report lines go.

    Fails on: a lost or foreign message, any violation under an admitted setpoint, a
    truth topic without steps, a witness that does not cross its limit in the simulator
    core or crosses it with another U than the certificate's (1e-6 V).
    """
    ok = True
    if published is not None and recorded is not None:
        good, lines = count_lines(published, recorded)
        ok &= good
        for line in lines:
            log(line)
    log('\nverification (from the recorded bag, decoded with mcap_ros2):')
    vs = violation_summary(run)
    if vs.steps_admitted + vs.steps_hold == 0:
        ok = False
        log('  no truth recorded: nothing to verify: FAIL')
    good = vs.violations_admitted == 0
    ok &= good
    log(f'  steps under admitted setpoints: {vs.steps_admitted}, violations: '
        f'{vs.violations_admitted} '
        f'{"OK" if good else "FAIL (first at step %s)" % vs.first_violation_step}')
    log(f'  steps under the hold setpoint (before any admission): {vs.steps_hold}, '
        f'violations: {vs.violations_hold}')
    for p, q, cert in rejections:
        try:
            rep = replay_witness(cert)
        except (KeyError, TypeError, ValueError) as exc:
            ok = False
            log(f'  witness of [{p:.1f}, {q:.1f}]: cannot be replayed ({exc!r}): FAIL')
            continue
        if rep is None:
            log(f'  [{p:.1f}, {q:.1f}] ({cert.get("mode")}): no step witness to replay '
                f'({str(cert.get("reason", ""))[:60]}...)')
            continue
        match = rep.violated and math.isclose(rep.u_simulated, rep.u_certificate, abs_tol=1e-6)
        ok &= match
        if match:
            verdict = 'crossed: OK'
        elif rep.violated:
            verdict = 'crossed, but not with the certificate\'s U: FAIL'
        else:
            verdict = 'NOT crossed: FAIL'
        log(f'  witness of [{p:.1f}, {q:.1f}]: step {rep.step}, V_G held at {rep.vg:.2f} V -> '
            f'simulated U = {rep.u_simulated:.4f} V (certificate {rep.u_certificate:.4f} V), '
            f'{rep.limit} limit {verdict}')
    ok &= verify_plans(run, log=log)
    return bool(ok)


def verify_plans(run, *, log: Callable[[str], None] = print, after: int = 50) -> bool:
    """Every scheduled plan of the run was executed as planned; True when it PASSED.

    For each decision with ``plan_status == 'planned'`` that was scheduled: the
    controller's ``started`` ack accepted it and its final ack says ``completed``;
    every recorded command from the start to ``after`` steps past the last switch
    was computed for the segment in force at its step (the segments shifted to the
    applied start step); no truth step of that span violates. A plan stopped by
    the controller is reported (its reason), not failed: stopping is a safe outcome.
    """
    ok = True
    cmd, truth = run.cmd, run.truth
    for d in run.decisions:
        segs = tuple(d.get('segments') or ())
        if d.get('plan_status') != 'planned' or not d.get('scheduled') or not segs:
            continue
        cid = d.get('cert_id', '')
        phases = {a.get('plan_phase'): a for a in run.acks if a['id'] == cid}
        st, done, stop = phases.get('started'), phases.get('completed'), phases.get('stopped')
        where = f'  plan {cid} to [{d["p"]:.1f}, {d["q"]:.1f}] ({len(segs)} segments)'
        if st is None or not st['accepted']:
            ok = False
            log(f'{where}: not started by the controller'
                f'{": " + st["reason"] if st else " (no ack)"}: FAIL')
            continue
        if done is None:
            log(f'{where}: stopped by the controller: '
                f'{stop["reason"] if stop else "no final ack in the bag"}')
            ok &= stop is not None
            continue
        rid, k0 = int(st['run_id']), int(st['step'])
        end = k0 + segs[-1][0] + after
        starts = [s for s, _ in segs]
        wrong = checked = 0
        for i in range(len(cmd.get('step', ()))):
            k = int(cmd['step'][i])
            if int(cmd['run_id'][i]) != rid or not k0 <= k < end:
                continue
            j = max(0, sum(1 for s in starts if k0 + s <= k) - 1)
            v = segs[j][1]
            checked += 1
            wrong += int(not (math.isclose(cmd['p_ref'][i], v[0], abs_tol=1e-9)
                              and math.isclose(cmd['q_ref'][i], v[1], abs_tol=1e-9)))
        viol = sum(1 for i in range(len(truth.get('step', ())))
                   if int(truth['run_id'][i]) == rid and k0 <= int(truth['step'][i]) < end
                   and bool(truth['violation'][i]))
        good = checked == end - k0 and wrong == 0 and viol == 0 and int(done['step']) == \
            k0 + segs[-1][0]
        ok &= good
        log(f'{where}: started at step {k0}, completed at step {done["step"]}; '
            f'{checked} commands checked against the segment in force, {wrong} differ; '
            f'{viol} violations {"OK" if good else "FAIL"}')
    return bool(ok)


def verify_bag(path, *, log: Callable[[str], None] = print) -> bool:
    """:func:`verify_run` on a recorded bag: its truth and its rejections' certificates
    (from the decisions topic). True when it PASSED."""
    run = load_run(path)
    rejections = []
    for d in run.decisions:
        c = d['certificate']
        if not d['refused'] and not d['admitted'] and c is not None:
            rejections.append((d['p'], d['q'], c.to_dict() if hasattr(c, 'to_dict') else c))
    return verify_run(run, rejections, log=log)


def main(argv=None) -> int:
    """``python -m inv_bringup.verify BAG``: exit 0 PASSED, 1 FAILED, 2 unreadable bag."""
    import argparse
    import sys
    ap = argparse.ArgumentParser(prog='python -m inv_bringup.verify',
                                 description='verify a recorded demo run (the demo\'s checks)')
    ap.add_argument('bag')
    args = ap.parse_args(argv)
    try:
        ok = verify_bag(args.bag)
    except Exception as exc:      # an unreadable bag: one line, never a traceback
        print(f'error: {args.bag}: {exc}', file=sys.stderr)
        return 2
    print(f'\nverification: {"PASSED" if ok else "FAILED"}')
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())

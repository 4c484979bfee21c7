"""./run demo [SCENARIO.yaml]: the suite end to end on a scripted scenario.

Simulator (lockstep), controller, admission and recorder in one process and
one executor; a scripted operator holds the simulator at each request's step,
asks the admission service, and lets it run on. Then, from the recorded bag
(decoded with mcap_ros2, not with our writer): a decision table, two figures,
and a verification summary (violations under admitted setpoints must be 0;
every rejection's witness replayed in the simulator core must violate the
named limit). Exit status 0 only if the verification passes.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

__all__ = ['main', 'run_scenario']


def _fmt_range(c) -> str:
    return f'[{c.u_min_worst:7.2f}, {c.u_max_worst:7.2f}] V'


def _decision(resp) -> str:
    if resp.refused:
        return 'REFUSED'
    if resp.admitted:
        return 'ADMITTED' + (' (scheduled)' if resp.scheduled else ' (not scheduled)')
    return 'REJECTED'


def run_scenario(scn, bag_path: Path, *, executor: str = 'events', log=print):
    """Run ``scn`` with recording to ``bag_path``; returns (rows, published, recorded)."""
    from inv_bringup.suite import Suite, SuiteConfig
    cfg = SuiteConfig(params=scn.params, gain=scn.gain, ts=scn.ts, mode='lockstep', x0=scn.x0,
                      grid=scn.grid, lead_steps=scn.lead_steps, stop_at_step=0,
                      record=str(bag_path), executor=executor,
                      max_measurement_age=3600.0)   # lockstep holds: age is not wall time here
    rows = []
    last = None
    t0 = time.monotonic()
    with Suite(cfg) as suite:
        suite.run_to(0)
        for i, r in enumerate(scn.requests):
            suite.run_to(r.at_step)
            p, q = r.p, r.q
            if p == 'suggestion' or q == 'suggestion':
                if last is None or not last.has_suggestion:
                    log(f'  request {i + 1}: no suggestion to follow, skipped')
                    continue
                p, q = last.suggested_p, last.suggested_q
            resp = suite.request(p, q, r.mode, r.dry_run)
            last = resp
            rows.append((r, float(p), float(q), resp))
            log(f'  step {r.at_step:5d}: [{p:8.1f}, {q:8.1f}] {r.mode or "sampled":10s} '
                f'-> {_decision(resp)}')
        suite.run_to(scn.steps - 1)
        # let the last messages reach the recorder before it closes (bounded)
        published = suite.published()
        deadline = time.monotonic() + 10.0
        while suite.recorder is not None and time.monotonic() < deadline:
            rec = suite.recorder.counts()
            if all(rec.get(t, 0) >= n for t, n in published.items()):
                break
            time.sleep(0.01)
        recorded = suite.recorder.counts() if suite.recorder is not None else {}
        steps_per_s = scn.steps / (time.monotonic() - t0)
    return rows, published, recorded, steps_per_s


def print_table(rows, out=sys.stdout) -> None:
    print(f'\n{"#":>2} {"step":>5} {"request [P, Q]":>22} {"mode":10} {"decision":22} '
          f'{"worst-case U":24} reason / suggestion', file=out)
    for i, (r, p, q, resp) in enumerate(rows, 1):
        c = resp.certificate
        if resp.refused:
            rng, why = '-', resp.error
        else:
            rng = _fmt_range(c)
            why = c.reason
            if not resp.admitted and c.mode in ('sampled', 'continuous'):
                lo, hi = c.steady_u_min, c.steady_u_max
                ok = lo >= c.params.u_min and hi <= c.params.u_max
                why += f' (steady state [{lo:.3f}, {hi:.3f}] V: {"admissible" if ok else "violates"})'
            if resp.error:
                why += f' [{resp.error}]'
            if resp.has_suggestion:
                why += f' | suggestion: [{resp.suggested_p:.1f}, {resp.suggested_q:.1f}]'
        req = f'[{p:9.1f}, {q:9.1f}]'
        print(f'{i:2d} {r.at_step:5d} {req:>22} {(r.mode or "sampled"):10} {_decision(resp):22} '
              f'{rng:24} {why}', file=out)
        if r.note:
            print(f'{"":32}({r.note})', file=out)


def main(argv=None) -> int:
    from inv_bringup.scenario import default_scenario_path, load_scenario
    ap = argparse.ArgumentParser(prog='./run demo', description=__doc__.splitlines()[0])
    ap.add_argument('scenario', nargs='?', help='scenario YAML (default: the shipped default)')
    ap.add_argument('--bag', help='output .mcap (default: bags/demo_<UTC time>.mcap)')
    ap.add_argument('--executor', default='events', choices=('events', 'single'),
                    help='events: rclpy EventsExecutor (fast); single: SingleThreadedExecutor')
    args = ap.parse_args(argv)

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    try:
        scn = load_scenario(args.scenario or default_scenario_path())
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    stamp = datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')
    bag = Path(args.bag or Path('bags') / f'demo_{stamp}.mcap')
    bag.parent.mkdir(parents=True, exist_ok=True)
    k = scn.gain
    print(f'scenario {scn.name!r} ({scn.source}): {scn.steps} steps at {scn.ts * 1e3:g} ms, '
          f'K=[[{k[0]:g}, {k[1]:g}], [{k[2]:g}, {k[3]:g}]], grid {scn.grid.get("kind", "constant")}, '
          f'{len(scn.requests)} requests')
    rows, published, recorded, sps = run_scenario(scn, bag, executor=args.executor)
    print_table(rows)
    return report(scn, bag, rows, published, recorded, sps)


def report(scn, bag: Path, rows, published, recorded, steps_per_s) -> int:
    import numpy as np

    from inv_bag.bagdata import load_run
    from inv_analysis.plots import plot_region, plot_timeseries
    from inv_bringup.verify import replay_witness, violation_summary
    from inv_ros.conversions import certificate_from_msg

    ok = True
    print(f'\nrecording: {bag} ({bag.stat().st_size / 1e6:.2f} MB), lockstep '
          f'{steps_per_s:.0f} steps/s wall (real-time factor {steps_per_s * scn.ts:.1f})')
    print(f'{"topic":26} {"published":>10} {"recorded":>10}')
    for t in sorted(published):
        n_rec = recorded.get(t, 0)
        flag = '' if n_rec == published[t] else '   <-- LOST'
        ok &= n_rec == published[t]
        print(f'{t:26} {published[t]:10d} {n_rec:10d}{flag}')

    run = load_run(bag)
    print('\nverification (from the recorded bag, decoded with mcap_ros2):')
    vs = violation_summary(run)
    good = vs.violations_admitted == 0
    ok &= good
    print(f'  steps under admitted setpoints: {vs.steps_admitted}, violations: '
          f'{vs.violations_admitted} {"OK" if good else "FAIL (first at step %s)" % vs.first_violation_step}')
    print(f'  steps under the hold setpoint (before any admission): {vs.steps_hold}, '
          f'violations: {vs.violations_hold}')
    n_rej = 0
    for r, p, q, resp in rows:
        if resp.refused or resp.admitted:
            continue
        cert = certificate_from_msg(resp.certificate).to_dict()
        rep = replay_witness(cert)
        if rep is None:
            print(f'  [{p:.1f}, {q:.1f}] ({cert["mode"]}): no step witness to replay '
                  f'({cert["reason"][:60]}...)')
            continue
        n_rej += 1
        match = rep.violated and math.isclose(rep.u_simulated, rep.u_certificate, abs_tol=1e-6)
        ok &= match
        print(f'  witness of [{p:.1f}, {q:.1f}]: step {rep.step}, V_G held at {rep.vg:.2f} V -> '
              f'simulated U = {rep.u_simulated:.4f} V (certificate {rep.u_certificate:.4f} V), '
              f'{rep.limit} limit {"crossed: OK" if rep.violated else "NOT crossed: FAIL"}')
    kinds = {'admitted': any(not r[3].refused and r[3].scheduled for r in rows),
             'rejected with witness': n_rej > 0,
             'refused (invalid)': any(r[3].refused for r in rows)}
    for kname, present in kinds.items():
        if not present:
            print(f'  note: the scenario produced no {kname} request')

    # figures
    stem = bag.with_suffix('')
    region_png = Path(f'{stem}_region.png')
    ts_png = Path(f'{stem}_timeseries.png')
    transient = next((row for row in rows if not row[3].refused and not row[3].admitted
                      and row[3].certificate.mode == 'sampled'
                      and row[3].certificate.margin_upper > -1e9), None)
    x0 = tuple(transient[3].certificate.x0) if transient else scn.x0
    marks = [(p, q, (not resp.refused) and resp.admitted, f'{i}') for i, (_, p, q, resp)
             in enumerate(rows, 1)]
    n_ok, n_all = plot_region(region_png, scn.params, np.reshape(scn.gain, (2, 2)), scn.ts, x0,
                              marks, title=f'Achievable setpoints from x0=[{x0[0]:.0f}, {x0[1]:.0f}] '
                              '(sampled certificate)\nrequests numbered as in the table')
    plot_timeseries(ts_png, run, scn.params, scn.ts,
                    events=[(r.at_step, str(i)) for i, (r, *_rest) in enumerate(rows, 1)])
    print(f'\nfigures: {region_png} ({n_ok} of {n_all} paper-domain setpoints admitted from x0), '
          f'{ts_png}')
    print(f'\nverification: {"PASSED" if ok else "FAILED"}')
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())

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
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from inv_core.waiting import wait_until
from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
from inv_bringup.scenario import default_scenario_path, load_scenario, scenario_kind
from inv_core import loop_model_from
from inv_core.model_params import describe_model

__all__ = ['main', 'run_scenario']

#: How long the lockstep demo waits for one admission answer (s).
REQUEST_TIMEOUT_S = 120.0


def _fmt_range(c) -> str:
    return f'[{c.u_min_worst:7.2f}, {c.u_max_worst:7.2f}] V'


def _decision(resp, dry_run: bool = False) -> str:
    if resp.refused:
        return 'REFUSED'
    if resp.admitted:
        if dry_run:
            return 'ADMITTED (dry run)'
        return 'ADMITTED (scheduled)' if resp.scheduled else 'ADMITTED (not applied)'
    return 'REJECTED'


def run_scenario(scn, bag_path: Path, *, executor: str = 'events', log=print,
                 namespace: str = '/inverter'):
    """Run ``scn`` with recording to ``bag_path``; returns (rows, published, recorded)."""
    # on demand: rclpy and the nodes (about 1 s), only for a run
    from inv_bringup.suite import Suite, SuiteConfig
    cfg = SuiteConfig(params=scn.params, gain=scn.gain, ts=scn.ts, mode='lockstep', x0=scn.x0,
                      grid=scn.grid, lead_steps=scn.lead_steps, stop_at_step=0,
                      envelope=scn.envelope, noise=scn.noise,
                      true_params=scn.true_params,
                      model={**scn.uncertainty, **({'control.delay': scn.delay} if scn.delay
                                                   else {})},
                      record=str(bag_path), executor=executor,
                      max_measurement_age=3600.0)   # lockstep holds: age is not wall time here
    rows = []
    last = None
    t0 = time.monotonic()
    with Suite(cfg, namespace=namespace) as suite:
        log(f'  scripted operator signs with a throw-away key set ({suite.keys.paths.keys_dir}, '
            'removed at the end; docs/security.md)')
        suite.run_to(0)
        for i, r in enumerate(scn.requests):
            suite.run_to(r.at_step)
            p, q = r.p, r.q
            if p == 'suggestion' or q == 'suggestion':
                if last is None or not last.has_suggestion:
                    log(f'  request {i + 1}: no suggestion to follow, skipped')
                    continue
                p, q = last.suggested_p, last.suggested_q
            # lockstep: the simulation waits for the answer, so a slow proof (a robust one on
            # a loaded machine takes seconds) only delays the run; a generous bound
            resp = suite.request(p, q, r.mode, r.dry_run, plan=getattr(r, 'plan', False),
                                 timeout=REQUEST_TIMEOUT_S)
            last = resp
            rows.append((r, float(p), float(q), resp))
            log(f'  step {r.at_step:5d}: [{p:8.1f}, {q:8.1f}] {r.mode or "sampled":10s} '
                f'-> {_decision(resp, r.dry_run)}')
        suite.run_to(scn.steps - 1)
        # let the last messages reach the recorder before it closes (bounded)
        published = suite.published()
        if suite.recorder is not None:
            wait_until(lambda: all(suite.recorder.counts().get(t, 0) >= n
                                   for t, n in published.items()), timeout=10.0, period=0.01)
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
        print(f'{i:2d} {r.at_step:5d} {req:>22} {(r.mode or "sampled"):10} {_decision(resp, r.dry_run):22} '
              f'{rng:24} {why}', file=out)
        if r.note:
            print(f'{"":32}({r.note})', file=out)


def main(argv=None) -> int:
    args_ = sys.argv[1:] if argv is None else list(argv)
    kind = scenario_kind(args_[0]) if args_ and not args_[0].startswith('-') else 'suite'
    if kind == 'fleet_demo':
        from inv_bringup.fleet_suite import main as fleet_main    # on demand: the fleet's nodes
        return fleet_main(args_)
    if kind == 'feeder_demo':
        from inv_bringup.feeder_demo import main as feeder_main   # on demand: pandapower
        return feeder_main(args_)
    ap = argparse.ArgumentParser(prog='./run demo', description=__doc__.splitlines()[0])
    ap.add_argument('scenario', nargs='?', help='scenario YAML (default: the shipped default)')
    ap.add_argument('--bag', help='output .mcap (default: bags/demo_<UTC time>.mcap)')
    ap.add_argument('--executor', default='events', choices=('events', 'single'),
                    help='events: rclpy EventsExecutor (fast); single: SingleThreadedExecutor')
    ap.add_argument('--domain', type=int, default=None, metavar='N',
                    help='ROS domain id to run on (default: a free one, reserved while the '
                         'demo runs)')
    ap.add_argument('--namespace', default='/inverter', metavar='NS',
                    help='namespace of the suite (default /inverter)')
    args = ap.parse_args(argv)

    try:
        scn = load_scenario(args.scenario or default_scenario_path())
        reservation = DomainReservation(args.domain)
        domain = reservation.acquire()
    except (ValueError, DomainBusy, RuntimeError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        isolate_env(domain)
        return _run(args, scn, domain)
    finally:
        reservation.release()


def _run(args, scn, domain: int) -> int:
    # on demand: as above: rclpy and the nodes
    from inv_bringup.suite import SuiteTimeout
    stamp = datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')
    bag = Path(args.bag or Path('bags') / f'demo_{stamp}_{os.getpid()}.mcap')
    bag.parent.mkdir(parents=True, exist_ok=True)
    k = scn.gain
    print(f'scenario {scn.name!r} ({scn.source}): {scn.steps} steps at {scn.ts * 1e3:g} ms, '
          f'K=[[{k[0]:g}, {k[1]:g}], [{k[2]:g}, {k[3]:g}]], grid {scn.grid.get("kind", "constant")}, '
          f'{len(scn.requests)} requests')
    if scn.uncertainty or scn.true_params is not None:
        tp = scn.true_params or scn.params
        print(f'plant model proved by the admission node and the controller: '
              f'{describe_model(*loop_model_from(scn.uncertainty, scn.params))}; simulated '
              f'(true) plant: R {tp.r:g} ohm, L {tp.l * 1e3:g} mH, omega {tp.omega:g} rad/s')
    print(f'ROS domain {domain} (reserved for this demo), namespace {args.namespace}, '
          'discovery localhost only')
    try:
        rows, published, recorded, sps = run_scenario(scn, bag, executor=args.executor,
                                                      namespace=args.namespace)
    except (SuiteTimeout, RuntimeError, ValueError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        print('\nverification: FAILED (the run did not complete)')
        return 1
    print_table(rows)
    return report(scn, bag, rows, published, recorded, sps)


def _figures(scn, bag: Path, rows, run):
    """The two PNGs beside the bag; (region path, time-series path, region panels)."""
    import numpy as np

    # on demand: matplotlib, only when figures are drawn
    from inv_analysis.plots import RegionRequest, plot_region, plot_timeseries, zoom_for
    from inv_ros.conversions import params_from_msg
    from inv_view.derive import verdict

    stem = bag.with_suffix('')
    region_png, ts_png = Path(f'{stem}_region.png'), Path(f'{stem}_timeseries.png')
    marks, zooms = [], []
    for i, (r, p, q, resp) in enumerate(rows, 1):
        c = resp.certificate
        v = verdict(refused=resp.refused, admitted=resp.admitted,
                    applied=bool(getattr(resp, 'scheduled', getattr(resp, 'applied', False))),
                    dry_run=r.dry_run)
        marks.append(RegionRequest(i, p, q, None if resp.refused else tuple(c.x0), v,
                                   c.mode or 'sampled', plan=bool(getattr(r, 'plan', False))))
        if resp.refused or c.mode not in ('sampled', 'continuous'):
            continue
        args = (params_from_msg(c.params), tuple(c.x0), tuple(c.x_ref), tuple(c.gain), c.ts,
                c.start_step)
        if v == 'applied':
            # a plan: its own envelope, segment after segment (what its certificate proved)
            segs = tuple((int(g.start_step), (float(g.p_ref), float(g.q_ref)))
                         for g in getattr(resp, 'segments', ())) \
                if getattr(resp, 'plan_status', '') == 'planned' else ()
            zooms.append(zoom_for(i, 'switch', *args, c.binding_limit,
                                  segments=segs if len(segs) > 1 else None))
        elif v == 'rejected' and c.has_witness and c.witness_step >= 0:
            zooms.append(zoom_for(i, 'witness', *args, c.witness_limit,
                                  (c.witness_time, c.witness_u, c.witness_limit),
                                  steps=max(int(c.witness_step) + 12, 20)))
    panels = plot_region(region_png, scn.params, np.reshape(scn.gain, (2, 2)), scn.ts, marks)
    plot_timeseries(ts_png, run, scn.params, scn.ts,
                    events=[(r.at_step, str(i)) for i, (r, *_rest) in enumerate(rows, 1)],
                    zooms=zooms)
    return region_png, ts_png, len(panels)


def report(scn, bag: Path, rows, published, recorded, steps_per_s) -> int:

    # on demand: the bag decoders, only to verify a recorded run
    from inv_bag.bagdata import load_run
    from inv_bringup.verify import replay_witness, verify_run
    from inv_ros.conversions import certificate_from_msg

    print(f'\nrecording: {bag} ({bag.stat().st_size / 1e6:.2f} MB), lockstep '
          f'{steps_per_s:.0f} steps/s wall (real-time factor {steps_per_s * scn.ts:.1f})')
    run = load_run(bag)
    rejections = []
    for r, p, q, resp in rows:
        if resp.refused or resp.admitted:
            continue
        cert = certificate_from_msg(resp.certificate).to_dict()
        rejections.append((p, q, cert))
    ok = verify_run(run, rejections, published, recorded)
    # the controller's final word on every scheduled setpoint (its SetpointAck)
    acks = {a['id']: a for a in run.acks}
    for i, (r, p, q, resp) in enumerate(rows, 1):
        if resp.refused or not resp.scheduled:
            continue
        a = acks.get(resp.certificate.id)
        if a is None:
            ok = False
            print(f'  request {i} [{p:.1f}, {q:.1f}]: scheduled, but no ack from the '
                  'controller in the bag: FAIL')
        elif a['accepted'] and a.get('plan_phase') == 'completed':
            print(f'  request {i} [{p:.1f}, {q:.1f}]: plan of {len(resp.segments)} segments '
                  f'started at step {resp.certificate.start_step}, completed by the controller '
                  f'at step {a["step"]} (the target in force from there)')
        elif a['accepted']:
            print(f'  request {i} [{p:.1f}, {q:.1f}]: applied by the controller at step '
                  f'{a["step"]} (scheduled for {resp.certificate.start_step})')
        else:
            print(f'  request {i} [{p:.1f}, {q:.1f}]: refused by the controller: {a["reason"]}')
    n_rej = sum(replay_witness(c) is not None for _p, _q, c in rejections)
    kinds = {'admitted': any(not r[3].refused and r[3].scheduled for r in rows),
             'rejected with witness': n_rej > 0,
             'refused (invalid)': any(r[3].refused for r in rows)}
    for kname, present in kinds.items():
        if not present:
            print(f'  note: the scenario produced no {kname} request')

    # figures (inv_analysis.plots): each request against the region from its own state
    region_png, ts_png, n_panels = _figures(scn, bag, rows, run)
    print(f'\nfigures: {region_png} (one panel per certifying state: {n_panels}), {ts_png}')
    print(f'\nverification: {"PASSED" if ok else "FAILED"}')
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())

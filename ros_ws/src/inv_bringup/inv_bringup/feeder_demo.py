"""A fleet on a feeder in one process (lockstep), and ``./run demo scenarios/feeder_cigre_lv.yaml``.

A feeder scenario::

    feeder_demo:
      name: feeder-cigre-lv
      feeder: ../../inv_feeder/feeders/cigre_lv.yaml   # relative to this file
      period_steps: 100          # a power-flow solve every 100 steps (0.1 s at 1 ms)
      steps: 600
      switch_steps: 30
      requests:
        - {at_step: 50, p: 6000, q: 0, note: ...}

The fleet file is written from the feeder (:func:`inv_feeder.fleet_file.fleet_document`):
every inverter's plant carries its feeder V_G bounds, its simulator ``grid.kind: feeder``.
The grid node (:class:`inv_grid.grid_node.GridNode`) runs beside the fleet's suites and
dispatcher (:class:`inv_bringup.fleet_suite.FleetSuite`) in one context. The verification is
the fleet's (:func:`inv_bringup.fleet_suite.report`: 0 violations under admitted setpoints,
every message recorded, the grid node's bus voltages included) and the feeder's, from the
bag: at every solve step ``k`` (at most ``MAX_CHECKS`` of them, evenly spaced) pandapower's
own power flow at the recorded P, Q of step ``k`` and the profile's load factors gives each
inverter's V_G of step ``k + 1`` within ``TOL_V`` of the recorded one and every bus voltage
the grid node published at that solve (``/feeder/bus_voltages``, decoded with the bag's own
schema) within ``TOL_PU``, the recorded V_G is held between solves, and every bus is within
the feeder's band.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import yaml

from inv_bag.bagdata import load_run, topic_messages
from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
from inv_core.waiting import wait_until
from inv_core.yamlfile import read_yaml
from inv_ros.spin import SpinThread
from inv_ros.topics import feeder_topics

__all__ = ['load_feeder_scenario', 'verify_feeder', 'main']

TOL_V = 1e-3
TOL_PU = 1e-5
MAX_CHECKS = 12


def load_feeder_scenario(path):
    """(scenario dict with resolved ``feeder`` path, FleetScenario-shaped requests); one-line
    ValueError naming the key."""
    # on demand: the fleet nodes (rclpy), only for a run
    from inv_bringup.fleet_suite import load_fleet_scenario
    path = Path(path)
    data = read_yaml(path, ValueError)
    d = data.get('feeder_demo') if isinstance(data, dict) else None
    where = f'{path}: feeder_demo'
    if not isinstance(d, dict):
        raise ValueError(f'{where}: missing (a mapping)')
    if not isinstance(d.get('feeder'), str):
        raise ValueError(f'{where}.feeder must be the feeder file (a path)')
    m = d.get('period_steps', 100)
    if isinstance(m, bool) or not isinstance(m, int) or m < 1:
        raise ValueError(f'{where}.period_steps must be an integer >= 1, got {m!r}')
    feeder = (path.parent / d['feeder']).resolve()
    rest = {k: v for k, v in d.items() if k not in ('feeder', 'period_steps')}
    rest['fleet'] = 'unused.yaml'
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / path.name
        f.write_text(yaml.safe_dump({'fleet_demo': rest}))
        try:
            scn = load_fleet_scenario(f)
        except ValueError as exc:          # the fleet scenario's checks, named for this file
            raise ValueError(str(exc).replace(str(f), str(path)).replace(
                'fleet_demo', 'feeder_demo')) from None
    return feeder, int(m), scn


def _fleet_file(fn, out: Path) -> Path:
    # on demand: pandapower (about 3 s to import), only for a feeder run
    from inv_feeder.bounds import inverter_bounds
    from inv_feeder.fleet_file import fleet_document
    doc = fleet_document(fn, inverter_bounds(fn), on_feeder=True)
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def run(feeder_file, period_steps, scn, bag: Path, fleet_file: Path, *, log=print):
    """Run the scenario; (fleet, rows, published, recorded, rate)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    # on demand: the fleet nodes (rclpy), only for a run
    from inv_bringup.fleet_suite import FleetSuite, _outcome
    # on demand: pandapower (about 3 s to import), only for a feeder run
    from inv_grid.grid_node import GridNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    grid = spin = None
    try:
        grid = GridNode(context=ctx, parameter_overrides=[
            Parameter('feeder', value=str(feeder_file)),
            Parameter('period_steps', value=int(period_steps))])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(grid)
        spin = SpinThread(ex, name='feeder-grid').start()
        rows = []
        with FleetSuite(fleet_file, record=bag, switch_steps=scn.switch_steps, context=ctx,
                        dispatcher_params=[Parameter('feeder', value=str(feeder_file))],
                        extra_topics=feeder_topics()) as fs:
            t0 = time.perf_counter()
            for rq in scn.requests:
                fs.run_to(rq.at_step)
                r = fs.request(rq.p, rq.q, dry_run=rq.dry_run, plan=rq.plan)
                rows.append((rq, r))
                log(f'  step {rq.at_step}: [{rq.p:g}, {rq.q:g}]'
                    f'{" dry run" if rq.dry_run else ""}: {_outcome(r)}')
            fs.run_to(scn.steps)
            dt = time.perf_counter() - t0
            grid.diagnostics_timer.cancel()      # its /diagnostics are in the fleet's bag
            published = fs.quiesce()
            published['/diagnostics'] = (published.get('/diagnostics', 0)
                                         + grid.diagnostics_published)
            (bus_topic,) = feeder_topics()
            published[bus_topic] = grid.bus_voltages_published
            if fs.recorder is not None:      # the bag has every bus-voltage message too
                wait_until(lambda: fs.recorder.counts().get(bus_topic, 0)
                           >= grid.bus_voltages_published, timeout=10.0, period=0.01)
            rate = len(fs.fleet) * scn.steps / dt if dt > 0 else float('nan')
            fleet = fs.fleet
        recorded = fs.recorder.counts() if hasattr(fs.recorder, 'counts') else None
        log(f'  grid: {grid.grid.diagnostics()["solves"]} solves, mean '
            f'{1e3 * grid.grid.diagnostics()["solve_mean_s"]:.3f} ms')
        return fleet, rows, published, recorded, rate
    finally:
        if spin is not None:
            spin.stop()
        if grid is not None:
            grid.destroy_node()
        rclpy.try_shutdown(context=ctx)


def verify_feeder(fn, fleet, bag, steps: int, period_steps: int, *, out=sys.stdout) -> bool:
    """The feeder's verification (module docstring); True when it holds."""
    # on demand: pandapower (about 3 s to import), only for a feeder run
    from inv_feeder.network import load_factors, pandapower_flow
    p = lambda *a: print(*a, file=out)          # noqa: E731
    names = fn.feeder.names
    rec = {}
    for s in fleet.inverters:
        m = load_run(bag, s.namespace).meas
        rec[s.name] = {int(k): (pp, qq, v) for k, pp, qq, v in zip(m['step'], m['p'], m['q'],
                                                                   m['vg'])}
    (bus_topic,) = feeder_topics()
    buses = {int(m.step): m for m in topic_messages(bag, bus_topic)}
    solves = list(range(0, steps, period_steps))
    pick = sorted(set(solves[int(i)] for i in np.linspace(0, len(solves) - 1,
                                                          min(MAX_CHECKS, len(solves)))))
    factors = load_factors(fn.feeder, len(solves), fn.load_bus.size)
    lo, hi = fn.feeder.limits.vm_pu
    p('\nfeeder (pandapower recomputed at the recorded P, Q, independently of the grid node):')
    p(f'  {"step":>5} {"max |V_G rec - pandapower| V":>29} {"buses rec - pandapower pu":>26} '
      f'{"bus vm min..max pu":>19}  within')
    # a solve at every period_steps-th step (the last one too, if the grid node reached it)
    ok = set(solves) <= set(buses) and all(k % period_steps == 0 for k in buses)
    if not ok:
        p(f'  bus voltages in the bag at steps {sorted(buses)}, solves at {solves}')
    for k in pick:
        if not all(k in rec[n] and k + 1 in rec[n] for n in names) or k not in buses:
            p(f'  {k:>5} not in the bag')
            ok = False
            continue
        pq = np.array([rec[n][k][:2] for n in names])
        ref = pandapower_flow(fn, pq, factors[k // period_steps])
        got = np.array([rec[n][k + 1][2] for n in names])
        err = float(np.max(np.abs(got - ref['inverter_vg'])))
        bus_err = float(max(abs(b.vm_pu - ref['vm_pu'][b.name]) for b in buses[k].buses))
        vm = np.array([v for b, v in ref['vm_pu'].items()
                       if fn.bus_of[int(fn.net.bus.index[fn.net.bus.name == b][0])] != fn.ref])
        inside = bool(vm.min() >= lo and vm.max() <= hi)
        good = err <= TOL_V and bus_err <= TOL_PU and inside
        ok &= good
        p(f'  {k:>5} {err:>29.2e} {bus_err:>26.2e} {f"{vm.min():.4f}..{vm.max():.4f}":>19}  '
          f'{"yes" if good else "NO"}')
    # between solves the grid node holds V_G (rate inf): every recorded step is explained
    moved = [(n, k) for n in names for k in range(1, steps + 1)
             if k in rec[n] and k - 1 in rec[n] and (k - 1) % period_steps != 0
             and rec[n][k][2] != rec[n][k - 1][2]]
    if moved:
        ok = False
        p(f'  V_G changed between solves at {len(moved)} steps, first {moved[0]}')
    p(f'feeder verification: {"PASSED" if ok else "FAILED"} (recorded V_G = pandapower within '
      f'{TOL_V:g} V and recorded bus voltages within {TOL_PU:g} pu at {len(pick)} solves, V_G '
      f'held between solves, every bus in {lo:g}-{hi:g} pu)')
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run demo FEEDER_SCENARIO.yaml',
                                 description=__doc__.splitlines()[0])
    ap.add_argument('scenario')
    ap.add_argument('--bag', help='output .mcap (default bags/feeder_demo_<UTC time>.mcap)')
    ap.add_argument('--domain', type=int, default=None, metavar='N')
    args = ap.parse_args(argv)
    # on demand: the fleet nodes (rclpy), only for a run
    from inv_bringup.fleet_suite import report
    # on demand: pandapower (about 3 s to import), only for a feeder run
    from inv_feeder.feeder import FeederError, load_feeder
    from inv_feeder.network import build
    try:
        feeder_file, m, scn = load_feeder_scenario(args.scenario)
        fn = build(load_feeder(feeder_file))
        reservation = DomainReservation(args.domain)
        domain = reservation.acquire()
    except (ValueError, FeederError, DomainBusy, RuntimeError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        isolate_env(domain)
        stamp = datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')
        bag = Path(args.bag or Path('bags') / f'feeder_demo_{stamp}_{os.getpid()}.mcap')
        bag.parent.mkdir(parents=True, exist_ok=True)
        fleet_file = _fleet_file(fn, bag.with_suffix('.fleet.yaml'))
        print(f'feeder scenario {scn.name!r} ({args.scenario}): {fn.feeder.network}, '
              f'{len(fn.feeder.inverters)} inverters, a solve every {m} steps, {scn.steps} '
              f'lockstep steps, {len(scn.requests)} requests; fleet file {fleet_file}; ROS '
              f'domain {domain} (reserved), discovery localhost only')
        try:
            fleet, rows, published, recorded, rate = run(feeder_file, m, scn, bag, fleet_file)
        except (TimeoutError, RuntimeError, ValueError) as exc:
            print(f'error: {exc}', file=sys.stderr)
            print('\nverification: FAILED (the run did not complete)')
            return 1
        print(f'bag: {bag}')
        code = report(scn, fleet, bag, rows, published, recorded, rate)
        good = verify_feeder(fn, fleet, bag, scn.steps, m)
        return code if good else 1
    finally:
        reservation.release()


if __name__ == '__main__':
    raise SystemExit(main())

"""Benchmark of the real-time fleet over DDS (issue 13, item 5). Not a test.

Run: ``./run bench fleet --realtime [--n 1 2 4 8 16] [--seconds S] [--requests R]``
(``./run exec python bench/bench_fleet_realtime.py ...``). For every N: a fleet of
N inverters at 1 kHz (default plants, different grid seeds) started as
``./run up --fleet --record`` does (3N node processes, the dispatcher, one
recorder) on a reserved domain; measured:

* discovery: from the first process start to every suite ready and the
  dispatcher serving (:func:`inv_bringup.fleet_up.start_fleet`);
* over a window of S seconds of the running fleet: CPU use of all fleet
  processes (utime + stime from /proc, % of one core), and per inverter per
  second the steps whose command was missed (a measurement step with no truth:
  the simulator applies a command only if it came in time) -- from the bag;
* dispatch latency p50 / p99 of R dry runs (``/fleet/request_fleet``, wall
  time of the service call);
* recorded == published: every measurement step the simulator published is
  in the bag (the simulator publishes one per step, so the distinct steps from
  the first to the last must all be there), per inverter.

Lockstep throughput (``--lockstep``): the in-process fleet
(:class:`inv_bringup.fleet_suite.FleetSuite`) run through 2000 steps, in
inverter-steps/s. The machine is shared: the load average is printed with
every row; compare rows of one run only.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml


def _fleet_file(n, ts, directory) -> Path:
    invs = [{'name': f'inv{i + 1}', 'grid': {'kind': 'random_walk', 'vg': 110.0, 'sigma': 0.05,
                                             'seed': i + 1}} for i in range(n)]
    f = Path(directory) / f'fleet{n}.yaml'
    f.write_text(yaml.safe_dump({'fleet': {'name': f'bench-{n}', 'ts': ts, 'inverters': invs}}))
    return f


def _cpu_ticks(pids) -> int:
    total = 0
    for pid in pids:
        try:
            fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
            total += int(fields[11]) + int(fields[12])        # utime, stime
        except (OSError, IndexError, ValueError):
            pass
    return total


def _load() -> str:
    return '/'.join(f'{v:.1f}' for v in os.getloadavg())


def realtime(n, seconds, requests, ts, directory) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from inv_bringup.fleet_up import fleet_commands, start_fleet, stop_fleet
    from inv_fleet import load_fleet
    from inv_interfaces.srv import RequestFleet
    from inv_ros.spin import SpinThread
    ff = _fleet_file(n, ts, directory)
    fleet = load_fleet(ff)
    bag = Path(directory) / f'fleet{n}.mcap'
    cmds = fleet_commands(fleet, ff, record=str(bag),
                          dispatcher_params=[('max_measurement_age', 5.0)])
    t0 = time.monotonic()
    try:
        procs = start_fleet(fleet, cmds, record_path=str(bag), timeout=300.0)
    except RuntimeError as exc:
        return {'n': n, 'error': f'did not start: {exc}'}
    discovery = time.monotonic() - t0
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_fleet', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    lat, reasons = [], []
    try:
        hz = os.sysconf('SC_CLK_TCK')
        pids = [p.pid for p in procs.values()]
        c0, w0 = _cpu_ticks(pids), time.monotonic()
        w0_ns = time.time_ns()
        cli = node.create_client(RequestFleet, '/fleet/request_fleet')
        cli.wait_for_service(timeout_sec=30.0)
        gap = seconds / max(1, requests)
        for _ in range(requests):
            done = threading.Event()
            t = time.perf_counter()
            fut = cli.call_async(RequestFleet.Request(p_total=400.0 * n, q_total=-30.0 * n,
                                                      dry_run=True))
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(30.0):
                reasons.append('no answer within 30 s')
            elif fut.result().refused:
                reasons.append(fut.result().error)
            else:
                lat.append(time.perf_counter() - t)
            time.sleep(max(0.0, gap - (time.perf_counter() - t)))
        rest = seconds - (time.monotonic() - w0)
        if rest > 0:
            time.sleep(rest)
        cpu = (_cpu_ticks(pids) - c0) / hz / (time.monotonic() - w0) * 100.0
        w1_ns = time.time_ns()
        alive = all(p.poll() is None for p in procs.values())
    finally:
        spin.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        stop_fleet(procs)
    from inv_bag.bagdata import load_run
    missed, lost = [], []
    for s in fleet.inverters:
        run = load_run(bag, s.namespace)
        ms, ml = run.meas['step'], run.meas['log_ns']
        win = (ml >= w0_ns) & (ml <= w1_ns)
        steps = np.unique(ms[win])
        truth = set(run.truth['step'].tolist())
        miss = sum(1 for k in steps.tolist() if k not in truth)
        missed.append(miss / ((w1_ns - w0_ns) * 1e-9))
        allsteps = np.unique(ms)
        lost.append(int(allsteps[-1] - allsteps[0] + 1 - len(allsteps)) if len(allsteps) else -1)
    return {'n': n, 'discovery_s': discovery, 'cpu_pct': cpu, 'alive': alive,
            'missed_per_s': missed, 'lost_meas': lost,
            'p50_ms': float(np.percentile(lat, 50)) * 1e3 if lat else float('nan'),
            'p99_ms': float(np.percentile(lat, 99)) * 1e3 if lat else float('nan'),
            'answered': len(lat), 'requests': requests, 'refusals': reasons}


def lockstep(n, steps, directory) -> float:
    from inv_bringup.fleet_suite import FleetSuite
    ff = _fleet_file(n, 0.001, directory)
    with FleetSuite(ff) as fs:
        fs.run_to(10)
        t = time.perf_counter()
        fs.run_to(10 + steps)
        return n * steps / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, nargs='+', default=[1, 2, 4, 8, 16])
    ap.add_argument('--seconds', type=float, default=10.0, help='measured window per N')
    ap.add_argument('--requests', type=int, default=10, help='dry-run dispatches per N')
    ap.add_argument('--ts', type=float, default=0.001)
    ap.add_argument('--lockstep', action='store_true', help='also lockstep throughput')
    ap.add_argument('--lockstep-only', action='store_true')
    args = ap.parse_args(argv)
    from inv_bringup.isolation import DomainReservation, isolate_env
    res = DomainReservation(None)
    domain = res.acquire()
    try:
        isolate_env(domain)
        print(f'ROS domain {domain}; {os.cpu_count()} cores; load average {_load()} '
              '(the machine is shared: compare rows of one run only)')
        with tempfile.TemporaryDirectory(prefix='bench_fleet_') as d:
            if not args.lockstep_only:
                print(f'{"N":>3} {"procs":>5} {"discovery s":>11} {"CPU %":>7} '
                      f'{"missed/s per inverter (max, mean)":>34} {"dispatch p50/p99 ms":>20} '
                      f'{"meas lost":>9} {"load":>14}')
                for n in args.n:
                    r = realtime(n, args.seconds, args.requests, args.ts, d)
                    if 'error' in r:
                        print(f'{n:>3}  {r["error"]}  (load {_load()})')
                        continue
                    m = r['missed_per_s']
                    print(f'{n:>3} {3 * n + 2:>5} {r["discovery_s"]:>11.1f} {r["cpu_pct"]:>7.0f} '
                          f'{max(m):>17.1f} {np.mean(m):>16.1f} '
                          f'{r["p50_ms"]:>9.0f}/{r["p99_ms"]:<9.0f} '
                          f'{sum(r["lost_meas"]):>9} {_load():>14}'
                          + ('' if r['alive'] else '  (a process died)'), flush=True)
                    if r['refusals']:
                        print(f'    {len(r["refusals"])} dispatch(es) not answered or refused, '
                              f'first: {r["refusals"][0]}', flush=True)
            if args.lockstep or args.lockstep_only:
                for n in args.n:
                    print(f'lockstep N={n}: {lockstep(n, 2000, d):,.0f} inverter-steps/s '
                          f'(load {_load()})', flush=True)
    finally:
        res.release()
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Benchmark of the real-time fleet over DDS (issue 13, item 5). Not a test.

Run: ``./run bench fleet --realtime [--n 1 2 4 8 16] [--seconds S] [--requests R]``
(``./run exec python bench/bench_fleet_realtime.py ...``). For every N: a fleet of
N inverters at 1 kHz (default plants, different grid seeds) started as
``./run up --fleet --record`` does (one process per inverter, its nodes composed, or
with ``--processes node`` 3N node processes; the dispatcher, one recorder) on a
reserved domain; measured:

* discovery: from the first process start to every suite ready and the
  dispatcher serving (:func:`inv_bringup.fleet_up.start_fleet`);
* over a window of S seconds of the running fleet: CPU use of all fleet
  processes (utime + stime from /proc, % of one core), and per inverter per
  second the steps whose command was late or missed -- from the bag: the
  simulator's own counts on ``/diagnostics`` (a stale command held, a period
  dropped from its schedule; ``inv_sim.sim_node``) plus measurement steps with no
  truth (nothing applied); and the real-time factor (steps per period of wall
  time);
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

from inv_core.waiting import wait_until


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


def _kind(key: str) -> str:
    """Process key of fleet_commands -> kind (sim, controller, admission, dispatcher, ...;
    ``inverter`` for a composed inverter process)."""
    if key in ('dispatcher', 'recorder', 'view'):
        return key
    return key.rsplit('/', 1)[-1] if '/' in key else 'inverter'


def _call(cli, req, timeout):
    """(response or None, wall seconds) of one service call."""
    done = threading.Event()
    t = time.perf_counter()
    fut = cli.call_async(req)
    fut.add_done_callback(lambda _f: done.set())
    if not done.wait(timeout):
        cli.remove_pending_request(fut)
        return None, time.perf_counter() - t
    return fut.result(), time.perf_counter() - t


def _command_stamp(bag, namespace, cert_id, log_ns):
    """Header stamp (ns) of the first command under ``cert_id`` recorded at ``log_ns``
    (decoded with mcap_ros2, only the second of commands before it)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from inv_bag.split_bag import bag_files
    for f_path in bag_files(bag):
        with open(f_path, 'rb') as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _sc, _ch, _msg, m in reader.iter_decoded_messages(
                    topics=[f'{namespace}/command'], start_time=int(log_ns) - 1_000_000_000,
                    end_time=int(log_ns) + 1):
                if m.certificate_id == cert_id:
                    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
    return None


def realtime(n, seconds, requests, ts, directory, commit=True, processes='inverter') -> dict:
    """One real-time fleet of ``n`` at period ``ts``: the figures of the module docstring."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from inv_bringup.fleet_up import fleet_commands, start_fleet, stop_fleet
    from inv_fleet import load_fleet
    from inv_interfaces.srv import RequestFleet
    from inv_ros.spin import SpinThread
    from _floor import cpu_gaps
    gaps = cpu_gaps(2.0)            # the machine itself, before this fleet starts
    ff = _fleet_file(n, ts, directory)
    fleet = load_fleet(ff)
    bag = Path(directory) / f'fleet{n}.mcap'
    cmds = fleet_commands(fleet, ff, record=str(bag), processes=processes,
                          dispatcher_params=[('max_measurement_age', 5.0)])
    from inv_auth.signed import FleetRequestFields, sign_message
    from inv_auth.keys import ephemeral_keyset
    # a throw-away key set: the admissions accept the dispatcher's signed reservations and
    # the commit below is signed by the operator key (docs/security.md 4b)
    keyset = ephemeral_keyset(Path(directory) / f'keys{n}')
    env = {**os.environ, **keyset.env()}
    t0 = time.monotonic()
    try:
        procs = start_fleet(fleet, cmds, env, record_path=str(bag), timeout=300.0)
    except RuntimeError as exc:
        return {'n': n, 'error': f'did not start: {exc}'}
    discovery = time.monotonic() - t0
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    node = rclpy.create_node('bench_fleet', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    lat, core, reasons = [], [], []
    from inv_interfaces.msg import SetpointAck
    acked = set()
    for s in fleet.inverters:
        node.create_subscription(SetpointAck, f'{s.namespace}/setpoint_ack',
                                 lambda m: m.accepted and acked.add(m.certificate_id), 100)
    committed, commit_note = None, ''
    try:
        # the window starts when every simulator runs (they hold the plant at x0 until
        # their readers are matched, then start_grace longer): a held plant is not a
        # missed period
        from inv_interfaces.msg import Measurement
        from inv_ros.cdr import MEASUREMENT
        steps = {}
        subs = [node.create_subscription(
            Measurement, f'{s.namespace}/measurement',
            lambda d, name=s.name: steps.__setitem__(name, MEASUREMENT.decode(d)[2][0]), 10,
            raw=True) for s in fleet.inverters]
        wait_until(lambda: len(steps) == len(fleet) and all(k > 0 for k in steps.values()),
                   timeout=60.0, period=0.05)
        for sub in subs:
            node.destroy_subscription(sub)
        time.sleep(1.5)          # one more diagnostics period of every simulator
        hz = os.sysconf('SC_CLK_TCK')
        pids = {k: p.pid for k, p in procs.items()}
        c0 = {k: _cpu_ticks([pid]) for k, pid in pids.items()}
        w0 = time.monotonic()
        w0_ns = time.time_ns()
        cli = node.create_client(RequestFleet, '/fleet/request_fleet')
        cli.wait_for_service(timeout_sec=30.0)
        gap = seconds / max(1, requests + (1 if commit else 0))
        for _ in range(requests):
            t = time.perf_counter()
            r, dt = _call(cli, RequestFleet.Request(p_total=400.0 * n, q_total=-30.0 * n,
                                                    dry_run=True), 30.0)
            if r is None:
                reasons.append('no answer within 30 s')
            elif r.refused:
                reasons.append(r.error)
            else:
                lat.append(dt)
                core.append(r.compute_time_s)
            time.sleep(max(0.0, gap - (time.perf_counter() - t)))
        if commit:
            r, _dt = _call(cli, sign_message(
                RequestFleet.Request(p_total=500.0 * n, q_total=-40.0 * n, dry_run=False),
                keyset.operator, FleetRequestFields, '/fleet'), 60.0)
            if r is None:
                commit_note = 'commit: no answer within 60 s'
            elif not r.applied:
                commit_note = f'commit not applied: {r.error or r.reason}'
            else:
                committed = {s.name: s.certificate.id for s in r.shares}
                # until every controller applied its share (the switch is commit_lead,
                # 3.5 s, after the start; a loaded simulator may lag real time), bounded
                if not wait_until(lambda: set(committed.values()) <= acked, timeout=30.0,
                                  period=0.05):
                    commit_note = 'committed, but not every controller acknowledged in 30 s'
        rest = seconds - (time.monotonic() - w0)
        if rest > 0:
            time.sleep(rest)
        span = time.monotonic() - w0
        cpu_by = {k: (_cpu_ticks([pid]) - c0[k]) / hz / span * 100.0 for k, pid in pids.items()}
        w1_ns = time.time_ns()
        alive = all(p.poll() is None for p in procs.values())
    finally:
        spin.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        stop_fleet(procs)
    from inv_bag.bagdata import load_run
    missed, late_pct, lost, first, rtf, timing = [], [], [], {}, [], []
    for s in fleet.inverters:
        run = load_run(bag, s.namespace)
        ms, ml = run.meas['step'], run.meas['log_ns']
        win = (ml >= w0_ns) & (ml <= w1_ns)
        steps = np.unique(ms[win])
        truth = set(run.truth['step'].tolist())
        # a step without truth: a measurement the simulator repeated without applying
        # anything (it had no command at all)
        miss = sum(1 for k in steps.tolist() if k not in truth)
        tm = _sim_timing(run.diagnostics, s.namespace, w0_ns, w1_ns)
        timing.append(tm)
        if tm is not None:
            # the simulator's own counts: a stale command held (late) or a period dropped
            miss += tm['late'] + tm['missed_periods']
        missed.append(miss / ((w1_ns - w0_ns) * 1e-9))
        late_pct.append(100.0 * miss / max(1, len(steps)))
        # steps the simulator took in the window against the periods of wall time: a
        # simulator timer that cannot keep 1 kHz skips ticks, which the late count above
        # (commands missing for the steps that were taken) does not see
        rtf.append(len(steps) / max(1e-9, (w1_ns - w0_ns) * 1e-9 / ts))
        allsteps = np.unique(ms)
        lost.append(int(allsteps[-1] - allsteps[0] + 1 - len(allsteps)) if len(allsteps) else -1)
        if committed is not None:
            cmd = run.cmd
            hit = np.flatnonzero(np.asarray(cmd['cert']) == committed[s.name])
            if hit.size:
                first[s.name] = (int(cmd['step'][hit[0]]), int(cmd['log_ns'][hit[0]]))
    skew = None
    if committed is not None and len(first) == len(fleet):
        # the controllers' wall stamps (header) of the first commands under the new shares
        walls = [_command_stamp(bag, fleet.get(name).namespace, committed[name], log_ns)
                 for name, (_step, log_ns) in first.items()]
        if all(w is not None for w in walls):
            skew = (max(walls) - min(walls)) * 1e-9 / ts          # periods
    by_kind: dict = {}
    for k, v in cpu_by.items():
        by_kind.setdefault(_kind(k), []).append(v)
    pct = lambda xs, q: float(np.percentile(xs, q)) * 1e3 if xs else float('nan')  # noqa: E731
    return {'n': n, 'discovery_s': discovery, 'cpu_pct': sum(cpu_by.values()),
            'cpu_by_kind': {k: (float(np.mean(v)), len(v)) for k, v in by_kind.items()},
            'alive': alive, 'missed_per_s': missed, 'late_pct': late_pct, 'lost_meas': lost,
            'realtime_factor': rtf, 'timing': timing,
            'p50_ms': pct(lat, 50), 'p99_ms': pct(lat, 99), 'lat_ms': [v * 1e3 for v in lat],
            'core_p50_ms': pct(core, 50), 'core_p99_ms': pct(core, 99),
            'answered': len(lat), 'requests': requests, 'refusals': reasons,
            'skew_periods': skew, 'commit_note': commit_note,
            'first_steps': {k: v[0] for k, v in first.items()}, 'processes': len(procs),
            'layout': processes, 'gaps': gaps}


_TIMING_KEYS = ('steps', 'on_time', 'waited', 'late', 'missed_periods')


def _sim_timing(diagnostics, namespace, w0_ns, w1_ns):
    """The simulator's real-time counts over [w0, w1] from its 1 Hz ``/diagnostics``
    (``<ns>/sim: real time``): differences of its counters between the last status at or
    before each end, and the largest lag behind its schedule in between; None if absent."""
    name = f'{namespace.rstrip("/")}/sim: real time'
    rows = [d for d in diagnostics if d['name'] == name]
    before = [d for d in rows if d['log_ns'] <= w0_ns]
    upto = [d for d in rows if d['log_ns'] <= w1_ns]
    if not upto:
        return None
    b = upto[-1]['values']
    if before and before[-1]['values'].get('run_id') == b.get('run_id'):
        a = before[-1]['values']
    elif not before:
        a = {k: 0 for k in _TIMING_KEYS}      # the simulator started within the window
    else:
        return None                           # restarted within the window
    out = {k: int(b[k]) - int(a[k]) for k in _TIMING_KEYS}
    inside = [float(d['values']['max_lag_s']) for d in rows if w0_ns < d['log_ns'] <= w1_ns]
    out['max_lag_s'] = max(inside, default=float('nan'))
    return out


def lockstep(n, steps, directory) -> float:
    from inv_bringup.fleet_suite import FleetSuite
    ff = _fleet_file(n, 0.001, directory)
    with FleetSuite(ff) as fs:
        fs.run_to(10)
        t = time.perf_counter()
        fs.run_to(10 + steps)
        return n * steps / (time.perf_counter() - t)


#: Targets of issue 13 (printed against every row).
TARGET_LATE_PCT = 0.1            # % of steps with a late/missed command, per inverter
TARGET_P99_MS = 50.0             # dispatch dry run, p99
TARGET_SKEW_PERIODS = 2.0        # spread of the first commands under the new shares


def _mark(ok) -> str:
    return 'ok' if ok else 'MISSED'


def print_row(r, ts, out=sys.stdout) -> bool:
    """Print one N's figures against the targets; True when all are met."""
    p = lambda *a: print(*a, file=out, flush=True)      # noqa: E731
    n = r['n']
    if 'error' in r:
        p(f'N={n}: {r["error"]} (load {_load()})')
        return False
    late = max(r['late_pct'])
    ok_late = late < TARGET_LATE_PCT
    ok_p99 = r['p99_ms'] <= TARGET_P99_MS
    sk = r['skew_periods']
    ok_skew = sk is not None and sk <= TARGET_SKEW_PERIODS
    rec_ok = sum(r['lost_meas']) == 0
    rtf = min(r['realtime_factor'])
    ok_rtf = rtf >= 1.0 - TARGET_LATE_PCT / 100.0
    p(f'N={n}: {r["processes"]} processes (one per {r["layout"]}), discovery {r["discovery_s"]:.1f} s, CPU '
      f'{r["cpu_pct"]:.0f} % of one core, load {_load()}' + ('' if r['alive'] else
                                                               ', A PROCESS DIED'))
    p(f'  late/missed commands per inverter: max {late:.3f} % ({max(r["missed_per_s"]):.1f}/s),'
      f' mean {np.mean(r["late_pct"]):.3f} %   target < {TARGET_LATE_PCT:g} %: '
      f'{_mark(ok_late)}')
    p(f'  simulator steps per period of wall time (real-time factor), per inverter: min '
      f'{rtf:.4f}, each {", ".join(f"{v:.4f}" for v in r["realtime_factor"])}   target >= '
      f'{1.0 - TARGET_LATE_PCT / 100.0:g} (skipped ticks are missed periods): {_mark(ok_rtf)}')
    tms = [t for t in r.get('timing', ()) if t is not None]
    if tms:
        tot = {k: sum(t[k] for t in tms) for k in _TIMING_KEYS}
        lag = max(t['max_lag_s'] for t in tms)
        p(f'  simulator steps (its /diagnostics, all inverters): {tot["steps"]} = '
          f'{tot["on_time"]} on time + {tot["waited"]} waited for their command (the tick '
          f'came first, or catching up after a stall) + {tot["late"]} late (stale command '
          f'held); {tot["missed_periods"]} periods dropped; largest lag behind the 1 kHz '
          f'schedule {lag * 1e3:.1f} ms')
    else:
        p('  simulator timing diagnostics: not in the bag')
    p(f'  dispatch dry run (service round trip) p50 / p99: {r["p50_ms"]:.1f} / '
      f'{r["p99_ms"]:.1f} ms ({r["answered"]}/{r["requests"]} answered)   target p99 <= '
      f'{TARGET_P99_MS:g} ms: {_mark(ok_p99)}')
    p(f'    each (ms): {", ".join(f"{v:.0f}" for v in r["lat_ms"])}')
    p(f'    of which the dispatcher\'s own compute (search + certify + bound) p50 / p99: '
      f'{r["core_p50_ms"]:.1f} / {r["core_p99_ms"]:.1f} ms; the rest is the round trips '
      'to the admissions and the operator')
    p(f'  skew of the applied shares (controllers\' stamps of the first commands): '
      + (f'{sk:.2f} periods, switch steps {sorted(set(r["first_steps"].values()))}'
         if sk is not None else f'not measured ({r["commit_note"] or "no commit"})')
      + f'   target <= {TARGET_SKEW_PERIODS:g} periods: {_mark(ok_skew)}')
    p('  recorded == published (every measurement step in the bag): '
      + ('yes' if rec_ok else f'NO, {sum(r["lost_meas"])} lost'))
    if r.get('gaps'):
        from _floor import format_gaps
        p(f'  the machine before this N (bench/_floor.py): {format_gaps(r["gaps"])}')
    kinds = ', '.join(f'{k} {v:.0f} %' + (f' (x{c})' if c > 1 else '')
                      for k, (v, c) in sorted(r['cpu_by_kind'].items()))
    p(f'  CPU per process (mean of each kind, % of one core): {kinds}')
    if r['refusals']:
        p(f'  {len(r["refusals"])} dispatch(es) not answered or refused, first: '
          f'{r["refusals"][0]}')
    return ok_late and ok_rtf and ok_p99 and ok_skew and rec_ok


def run(ns, seconds, requests, ts, lockstep_steps=2000, do_realtime=True,
        do_lockstep=True, processes='inverter') -> int:
    """The real-time table for every N in ``ns`` (and lockstep throughput)."""
    from inv_bringup.isolation import DomainReservation, isolate_env
    res = DomainReservation(None)
    domain = res.acquire()
    best = None
    try:
        isolate_env(domain)
        print(f'ROS domain {domain}; {os.cpu_count()} cores; load average {_load()} '
              f'(the machine is shared: compare rows of one run only); {seconds:g} s per N '
              f'at {1 / ts:g} Hz')
        with tempfile.TemporaryDirectory(prefix='bench_fleet_') as d:
            if do_realtime:
                for n in ns:
                    r = realtime(n, seconds, requests, ts, d, processes=processes)
                    if print_row(r, ts) and (best is None or n > best):
                        best = n
                print(f'largest N meeting every target in this run: '
                      f'{best if best is not None else "none"} (of {list(ns)}); '
                      'what bounds it: see the CPU per process (every node is Python woken '
                      'at 1 kHz per inverter) and the load average', flush=True)
            if do_lockstep:
                for n in ns:
                    print(f'lockstep N={n}: {lockstep(n, lockstep_steps, d):,.0f} '
                          f'inverter-steps/s (one process, load {_load()})', flush=True)
    finally:
        res.release()
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench fleet --realtime', description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, nargs='+', default=[1, 2, 4, 8, 16])
    ap.add_argument('--seconds', type=float, default=10.0, help='measured window per N')
    ap.add_argument('--requests', type=int, default=10, help='dry-run dispatches per N')
    ap.add_argument('--ts', type=float, default=0.001)
    ap.add_argument('--lockstep', action='store_true', help='also lockstep throughput')
    ap.add_argument('--lockstep-only', action='store_true')
    ap.add_argument('--processes', choices=('inverter', 'node'), default='inverter',
                    help='one process per inverter, its nodes composed (default), or one per node')
    args = ap.parse_args(argv)
    return run(args.n, args.seconds, args.requests, args.ts, processes=args.processes,
               do_realtime=not args.lockstep_only, do_lockstep=args.lockstep or
               args.lockstep_only)


if __name__ == '__main__':
    sys.exit(main())

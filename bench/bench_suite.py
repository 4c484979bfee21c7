#!/usr/bin/env python3
"""./run bench suite: node-suite benchmarks (a benchmark, not a test).

Prints, each measured in this one process:

1. lockstep steps/s of the whole suite (simulator, controller, admission,
   recorder writing MCAP) on rclpy's EventsExecutor, the real-time factor at
   a 1 kHz control rate, and as ratios: against the same suite on the
   SingleThreadedExecutor, and against a bare two-node ping-pong of the same
   executor (the floor rclpy itself sets);
2. admission-service round trip p50/p99 at a steady 100 requests/s from one
   client (the suite running its simulator in real time at 1 kHz);
3. load: several concurrent clients at >= 200 requests/s in total for 10 s:
   lost, malformed and inconsistent responses, p50/p99 latency.

Targets (issue 4): real-time factor >= 10 at 1 kHz lockstep with recording,
p99 <= 10 ms at 100 requests/s.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

from inv_core.waiting import wait_until


def _lockstep_rate(executor: str, steps: int, record: bool) -> tuple[float, dict, dict]:
    from inv_bringup.suite import Suite, SuiteConfig
    with tempfile.TemporaryDirectory() as d:
        cfg = SuiteConfig(stop_at_step=0, executor=executor,
                          grid={'kind': 'random_walk', 'sigma': 0.3, 'seed': 1},
                          record=str(Path(d) / 'bench.mcap') if record else None)
        with Suite(cfg) as suite:
            suite.run_to(0)
            t0 = time.perf_counter()
            suite.run_to(steps)
            dt = time.perf_counter() - t0
            published = suite.published()
            if suite.recorder is not None:
                wait_until(lambda: all(suite.recorder.counts().get(t, 0) >= n
                                       for t, n in published.items()), timeout=10.0,
                           period=0.01)
            recorded = suite.recorder.counts() if suite.recorder is not None else {}
    return steps / dt, published, recorded


def _pingpong_rate(executor: str, n: int) -> float:
    """Two nodes bouncing one message n times (the executor's own floor)."""
    import rclpy
    from std_msgs.msg import UInt64

    from inv_ros.spin import SpinThread
    from inv_bringup.suite import make_executor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    a = rclpy.create_node('ping', context=ctx)
    b = rclpy.create_node('pong', context=ctx)
    done = threading.Event()
    pub_a = a.create_publisher(UInt64, 'bench_ping', 10)
    pub_b = b.create_publisher(UInt64, 'bench_pong', 10)
    b.create_subscription(UInt64, 'bench_ping', lambda m: pub_b.publish(m), 10)

    def on_pong(m):
        if m.data >= n:
            done.set()
        else:
            pub_a.publish(UInt64(data=m.data + 1))
    a.create_subscription(UInt64, 'bench_pong', on_pong, 10)
    ex = make_executor(executor, ctx)
    ex.add_node(a)
    ex.add_node(b)
    spin = SpinThread(ex).start()
    try:
        if not wait_until(lambda: pub_a.get_subscription_count() >= 1
                          and pub_b.get_subscription_count() >= 1, timeout=10, period=0.01):
            raise TimeoutError('ping-pong discovery')
        t0 = time.perf_counter()
        pub_a.publish(UInt64(data=0))
        if not done.wait(60):
            raise TimeoutError('ping-pong did not finish')
        return n / (time.perf_counter() - t0)
    finally:
        spin.stop()
        a.destroy_node()
        b.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _realtime_suite():
    from inv_bringup.suite import Suite, SuiteConfig
    return Suite(SuiteConfig(mode='realtime', executor='events',
                             grid={'kind': 'random_walk', 'sigma': 0.05, 'seed': 2}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench suite', description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=20000, help='lockstep steps per run')
    ap.add_argument('--latency-s', type=float, default=10.0, help='seconds at 100 requests/s')
    ap.add_argument('--load-clients', type=int, default=4)
    ap.add_argument('--load-rate', type=float, default=240.0, help='requests/s in total')
    ap.add_argument('--load-s', type=float, default=10.0)
    ap.add_argument('--domain', type=int, default=None, metavar='N',
                    help='ROS domain id (default: a free one, reserved while it runs)')
    args = ap.parse_args(argv)
    from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env
    try:
        with DomainReservation(args.domain) as domain:
            isolate_env(domain)
            print(f'bench suite (ROS domain {domain}, reserved for this run; localhost '
                  f'discovery; {os.cpu_count()} cores)', flush=True)
            return _bench(args)
    except (DomainBusy, RuntimeError, ValueError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2


def _bench(args) -> int:

    print('\n1. lockstep throughput (1 kHz control: real-time factor = steps/s / 1000)')
    # the baseline first, then with the recorder, then both again: the best of two each
    # (the machine is shared; the ratio of the best runs is the recorder's own cost)
    rate_ev_norec, _, _ = _lockstep_rate('events', args.steps, record=False)
    rate_ev, pub, rec = _lockstep_rate('events', args.steps, record=True)
    rate_ev_norec = max(rate_ev_norec, _lockstep_rate('events', args.steps, record=False)[0])
    rate2, pub2, rec2 = _lockstep_rate('events', args.steps, record=True)
    lost = {t: pub[t] - rec.get(t, 0) for t in pub if pub[t] != rec.get(t, 0)}
    lost.update({t: pub2[t] - rec2.get(t, 0) for t in pub2 if pub2[t] != rec2.get(t, 0)})
    rate_ev = max(rate_ev, rate2)
    print(f'   suite without recorder, EventsExecutor:  {rate_ev_norec:8.0f} steps/s  (baseline)')
    print(f'   suite + recorder, EventsExecutor:        {rate_ev:8.0f} steps/s  '
          f'RTF {rate_ev / 1000:5.1f}  (target >= 10)  recorded == published: '
          f'{"yes" if not lost else lost}')
    cost = 1 - rate_ev / rate_ev_norec
    print(f'   recording costs {100 * cost:.0f} % of lockstep '
          'throughput (target <= 25 %; best of two runs each)')
    if cost > 0.25 or rate_ev < 10000:
        print('   target missed: the floor is rclpy\'s executor, not the writing: the recorder\'s '
              '3 raw subscriptions and 3 DDS deliveries per step cost most of it (a recorder '
              'that discards every message was measured; docs/recording.md "The hot path")')
    rate_st, _, _ = _lockstep_rate('single', max(2000, args.steps // 4), record=True)
    print(f'   suite + recorder, SingleThreadedExecutor:{rate_st:8.0f} steps/s  '
          f'-> EventsExecutor is {rate_ev / rate_st:.1f}x faster')
    pp = _pingpong_rate('events', args.steps)
    print(f'   bare two-node ping-pong, EventsExecutor:  {pp:8.0f} round trips/s  '
          f'-> a suite step costs {pp / rate_ev:.1f} ping-pong round trips '
          '(3 messages, 6 deliveries per step)')

    print('\n2. service round trip at a steady 100 requests/s (1 client, simulator in real time)')
    from inv_bringup.load import run_load
    with _realtime_suite() as suite:
        time.sleep(1.0)
        st = run_load(clients=1, rate_hz=100.0, duration_s=args.latency_s)
    print(f'   {st.summary()}')
    print(f'   p50 {st.p50_ms:.2f} ms, p99 {st.p99_ms:.2f} ms (target p99 <= 10 ms), '
          f'max {st.max_ms:.2f} ms')

    print(f'\n3. load: {args.load_clients} clients, {args.load_rate:g} requests/s in total, '
          f'{args.load_s:g} s')
    # unsigned (the baseline), then every request signed with the operator key and
    # verified by the admission (signature, window, nonce store), in the same suite
    with _realtime_suite() as suite:
        time.sleep(1.0)
        ld = run_load(clients=args.load_clients, rate_hz=args.load_rate, duration_s=args.load_s)
        ls = run_load(clients=args.load_clients, rate_hz=args.load_rate, duration_s=args.load_s,
                      sign_key=suite.keys.operator, namespace=suite.namespace)
    for name, x in (('unsigned (baseline)', ld), ('signed (operator key)', ls)):
        print(f'   {name}: {x.summary()}')
        print(f'   {name}: p50 {x.p50_ms:.2f} ms, p99 {x.p99_ms:.2f} ms, max {x.max_ms:.2f} ms, '
              f'achieved {x.achieved_rate_hz:.0f} requests/s')
    print(f'   signing: p99 {ls.p99_ms:.2f} ms vs {ld.p99_ms:.2f} ms unsigned '
          f'({ls.p99_ms / max(ld.p99_ms, 1e-9):.2f}x; target p99 <= 10 ms)')
    ok = not lost and st.ok and ld.ok and ls.ok
    print(f'\nall responses well-formed and consistent, nothing lost: {"yes" if ok else "NO"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())

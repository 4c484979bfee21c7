"""./run bench view: the live view's cost: its CPU per message, and late commands of the
real-time suite with and without it, interleaved.

1. In-process (CPU time, ``time.thread_time``; valid on a loaded machine): the view's
   callbacks on the 1 kHz topics (decode, decimation, forwarding to the server), the
   region (two batched masks), the plan map (planned region).
2. Real time: ``./run up``'s processes (simulator at 1 kHz, controller, admission) in a
   domain of their own, under conditions run *interleaved* (every repeat runs each
   condition once, the order rotated), several repeats: no view; the view with a
   Foxglove protocol client subscribed to every channel (so it forwards every message);
   the same with the planned region off (``plan_rate 0``); the view forwarding every n-th
   1 kHz message (``forward_every``). A probe node counts a command *late* when it arrived
   after the next measurement (the simulator then applies the previous command one more
   step). Reported per run: late fraction, latency p50/p99, the CPU (utime + stime from
   /proc, % of one core) of the view, simulator and controller processes; then per
   condition the ratio of late fractions against no view, pooled over the repeats and as
   the median of the per-repeat ratios.

  ./run bench view [--seconds 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from inv_core.waiting import wait_until


def _probe(ctx, stop, out):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from inv_interfaces.msg import Command, Measurement
    from inv_ros.cdr import COMMAND, MEASUREMENT
    node = rclpy.create_node(f'bench_view_probe_{os.getpid()}', context=ctx)
    q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    meas, cmd = out['meas'], out['cmd']

    def on_meas(data):
        step = MEASUREMENT.decode(data)[2][0]
        meas.setdefault(step, time.monotonic())

    def on_cmd(data):
        step = COMMAND.decode(data)[2][0]
        cmd.setdefault(step, time.monotonic())
    node.create_subscription(Measurement, '/inverter/measurement', on_meas, q, raw=True)
    node.create_subscription(Command, '/inverter/command', on_cmd, q, raw=True)
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    while not stop.is_set():
        ex.spin_once(timeout_sec=0.05)
    ex.shutdown()
    node.destroy_node()


def _client(port, stop, counts):
    from websockets.sync.client import connect
    got = {}

    def listening() -> bool:
        try:
            got['cm'] = connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'])
        except OSError as exc:
            got['error'] = exc
            return False
        return True
    if not wait_until(listening, timeout=20, period=0.2):
        raise got['error']
    cm = got['cm']
    with cm as ws:
        channels = {}
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, str):
                j = json.loads(m)
                if j['op'] == 'advertise':
                    channels.update({c['id']: c['topic'] for c in j['channels']})
        ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': cid, 'channelId': cid} for cid in channels]}))
        while not stop.is_set():
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, bytes):
                sub = int.from_bytes(m[1:5], 'little')
                counts[channels.get(sub, sub)] = counts.get(channels.get(sub, sub), 0) + 1


def _cpu(pid) -> float:
    """utime + stime of process ``pid`` so far, s (NaN if it is gone)."""
    try:
        f = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return float('nan')


def _run(view: bool, seconds: float, port: int, extra=()) -> dict:
    import rclpy
    from inv_bringup.scenario import config_gain
    from inv_bringup.up import node_commands, start, stop
    gain, ts = config_gain()
    cmds = node_commands(gain=gain, ts=ts, grid={'kind': 'random_walk'},
                         view=port if view else None)
    if view:
        cmds['view'] += [x for kv in extra for x in ('-p', kv)]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    out = {'meas': {}, 'cmd': {}}
    halt = threading.Event()
    probe = threading.Thread(target=_probe, args=(ctx, halt, out), daemon=True)
    probe.start()
    procs = start(cmds)
    counts = {}
    client = None
    try:
        if view:
            client = threading.Thread(target=_client, args=(port, halt, counts), daemon=True)
            client.start()
        # warm-up: until commands flow (and the client subscribed), then measure
        wait_until(lambda: len(out['cmd']) >= 500, timeout=60, period=0.1)
        if view:
            time.sleep(3.5)          # the client's advertise window before it subscribes
        first = max(out['meas']) if out['meas'] else 0
        c0 = {k: _cpu(p.pid) for k, p in procs.items()}
        w0 = time.monotonic()
        time.sleep(seconds)
        cpu = {k: (_cpu(p.pid) - c0[k]) / (time.monotonic() - w0) for k, p in procs.items()}
        last = max(out['meas'])
    finally:
        halt.set()
        probe.join(5)
        if client is not None:
            client.join(5)
        codes = stop(procs)
        rclpy.try_shutdown(context=ctx)
    steps = [k for k in range(first, last) if k in out['meas'] and k + 1 in out['meas']]
    late = lat = 0
    lats = []
    for k in steps:
        c = out['cmd'].get(k)
        if c is None or c > out['meas'][k + 1]:
            late += 1
        if c is not None:
            lats.append(c - out['meas'][k])
            lat += 1
    lats = np.array(lats) * 1e3
    return {'steps': len(steps), 'late': late, 'late_fraction': late / max(1, len(steps)),
            'missing': len(steps) - lat, 'p50_ms': float(np.percentile(lats, 50)) if lat else None,
            'p99_ms': float(np.percentile(lats, 99)) if lat else None, 'codes': codes,
            'client_messages': sum(counts.values()), 'client_topics': len(counts), 'cpu': cpu}


def in_process(n: int = 5000) -> dict:
    """CPU time (this thread) of the view's own work, without ROS transport: per message of
    each 1 kHz topic through the node's subscription callback (decode, decimation,
    forwarding to a running server), one region message, one plan map."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from inv_interfaces.msg import Command, Measurement, VoltageTruth
    from inv_view.view_node import ViewNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = ViewNode(context=ctx, parameter_overrides=[Parameter('port', value=0),
                                                      Parameter('plan_rate', value=0.0)])
    try:
        cbs = {sub.topic_name.rsplit('/', 1)[-1]: sub.callback for sub in node.subscriptions}
        make = {'measurement': lambda k: Measurement(step=k, run_id=1, ts=1e-3, p=2400.0 + k % 7,
                                                     q=-350.0, vg=110.0),
                'command': lambda k: Command(step=k, run_id=1, u_p=12100.0, u_q=-40.0),
                'truth': lambda k: VoltageTruth(step=k, run_id=1, vg=110.0, u_mag=110.0 + k % 3,
                                                u_min=104.5, u_max=115.5)}
        out = {}
        for topic, f in make.items():
            data = [serialize_message(f(k)) for k in range(n)]
            cb = cbs[topic]
            t0 = time.thread_time()
            for d in data:
                cb(d)
            out[topic] = (time.thread_time() - t0) / n
        u = node.units[0]
        t0 = time.thread_time()
        for _ in range(10):
            node._publish_region(u)
        out['region'] = (time.thread_time() - t0) / 10
        from inv_view import derive
        pm = derive.plan_map(u.params, u.grid, (u.x[2], u.x[3]), u.gain, node._ts,
                             evaluate=u.plan_eval, max_steps=int(node._v['plan_max_steps']))
        out['plan_map'] = pm.compute_time_s
        out['plan_points'] = (int(pm.evaluated.sum()), pm.plans_run, int(pm.planned.sum()))
        out['region_rate'] = float(node._v['region_rate'])
        out['plan_rate'] = float(node._v['plan_rate']) or 0.5
        out['plan_duty'] = float(node._v['plan_duty'])
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench view', description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=10.0, help='measured seconds per run')
    ap.add_argument('--repeats', type=int, default=3, help='runs of every condition')
    ap.add_argument('--port', type=int, default=18765, help='Foxglove port of the view runs')
    ap.add_argument('--every', type=int, default=10, help='forward_every of the last condition')
    args = ap.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from domain_coordinator import domain_id
    with domain_id() as dom:
        os.environ['ROS_DOMAIN_ID'] = str(dom)
        ip = in_process()
        per_step = ip['measurement'] + ip['command'] + ip['truth']
        plan_def = min(ip['plan_map'] * ip['plan_rate'], ip['plan_duty'])
        print(f'ROS_DOMAIN_ID={dom}\n1. the view\'s own CPU (thread_time, in-process, no ROS '
              'transport):')
        for t in ('measurement', 'command', 'truth'):
            print(f'   {t:12s} callback: {1e6 * ip[t]:7.2f} us/message')
        print(f'   1 kHz topics together: {1e6 * per_step:.1f} us per step = '
              f'{100 * per_step * 1000:.2f} % of one core at 1 kHz')
        print(f'   view/region: {1e3 * ip["region"]:.2f} ms per message = '
              f'{100 * ip["region"] * ip["region_rate"]:.2f} % of one core at '
              f'{ip["region_rate"]:g} Hz')
        ev, runs, npl = ip['plan_points']
        print(f'   plan map: {ip["plan_map"]:.3f} s CPU ({ev} points decided, {runs} '
              f'plan_transition calls, {npl} planned) -> at most {100 * plan_def:.1f} % of '
              f'one core (plan_rate {ip["plan_rate"]:g} Hz, plan_duty {ip["plan_duty"]:g}; one '
              f'map every {max(1 / ip["plan_rate"], ip["plan_map"] / ip["plan_duty"]):.1f} s)')
        conds = [('no view', False, ()),
                 ('view + client', True, ()),
                 ('view + client, no plans', True, ('plan_rate:=0.0',)),
                 (f'view + client, forward_every {args.every}', True,
                  (f'forward_every:={args.every}',))]
        print(f'2. real time (1 kHz), {args.seconds:g} s per run, {args.repeats} repeat(s), '
              'conditions interleaved (loaded machine: wall-clock figures)', flush=True)
        res = {c[0]: [] for c in conds}
        for i in range(args.repeats):
            for j in range(len(conds)):
                name, view, extra = conds[(i + j) % len(conds)]
                r = _run(view, args.seconds, args.port, extra)
                res[name].append(r)
                cpu = r['cpu']
                extra_txt = (f', view CPU {100 * cpu["view"]:.1f} %, client got '
                             f'{r["client_messages"]} msgs' if view else '')
                print(f'   [{i + 1}] {name:34s}: {r["steps"]:6d} steps, late '
                      f'{100 * r["late_fraction"]:5.2f} %, p50 {r["p50_ms"]:.3f} ms p99 '
                      f'{r["p99_ms"]:.2f} ms, CPU sim {100 * cpu["sim"]:.0f} % controller '
                      f'{100 * cpu["controller"]:.0f} %{extra_txt}', flush=True)
    base = res['no view']
    b_pool = sum(r['late'] for r in base) / max(1, sum(r['steps'] for r in base))
    print('3. late commands against no view (pooled over the repeats; median of the '
          'per-repeat ratios). No stated target: the view must not be what makes commands '
          'late; a quiet machine is the reference measurement')
    print(f'   {"no view":34s}: {100 * b_pool:.2f} % late')
    for name, _v, _e in conds[1:]:
        rs = res[name]
        pool = sum(r['late'] for r in rs) / max(1, sum(r['steps'] for r in rs))
        pairs = [a['late_fraction'] / b['late_fraction'] for a, b in zip(rs, base)
                 if b['late_fraction'] > 0]
        med = float(np.median(pairs)) if pairs else float('nan')
        vcpu = float(np.mean([r['cpu']['view'] for r in rs]))
        print(f'   {name:34s}: {100 * pool:.2f} % late, ratio {pool / b_pool if b_pool else float("nan"):.2f} '
              f'pooled, {med:.2f} median of {len(pairs)} paired; view process CPU '
              f'{100 * vcpu:.1f} % of one core')
    return 0


if __name__ == '__main__':
    sys.exit(main())
